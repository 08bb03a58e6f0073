"""MAVLink-speaking quadcopter emulator (PX4 or ArduPilot flavour, PX4 SITL ports).

The multi-process SITL runs that start it next to companions are :mod:`sitl`.
"""

__version__ = "0.1.0"
