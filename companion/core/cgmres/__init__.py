"""The formation NMPC, one piece a module: see ``controller`` for the API."""
