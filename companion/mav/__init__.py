"""The MAVLink wire, shared by all three programs: codec, signing, addresses, heliform's message use."""
