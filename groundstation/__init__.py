"""The ground station: roles, formation files, SITL flights, live status."""
