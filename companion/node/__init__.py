"""The running companion process of one helicopter."""
