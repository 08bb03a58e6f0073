"""MAVLink-speaking quadcopter emulator and multi-process SITL launcher."""

__version__ = "0.1.0"
