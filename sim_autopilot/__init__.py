"""Software-in-the-loop Aerosonde: 6-DOF dynamics, autopilot and a MAVLink endpoint."""

__version__ = "0.1.0"
