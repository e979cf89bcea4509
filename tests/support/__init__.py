"""Helpers shared by the tests: flights, the lossy relay, a MAVLink client."""
