"""Companion-computer application: one process per drone (Zenoh mesh, formation law, MAVLink)."""

__version__ = "0.1.0"
