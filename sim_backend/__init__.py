"""The SITL: truth plant, MAVLink vehicle emulation and clocks."""
