"""Mission phases and health flags shared by the agent loop, the Zenoh state message and logs."""

from __future__ import annotations

from enum import IntEnum, IntFlag


class Phase(IntEnum):
    """Mission phase of one companion (carried as one byte in the Zenoh state message)."""

    INIT = 0
    CONNECT = 1
    WAIT_HEALTHY = 2
    ARM = 3
    TAKEOFF = 4
    GOTO_START = 5
    READY = 6  # at the start point, waiting at the barrier for every agent
    FORMATION = 7
    HOLD = 8  # formation reached, holding before landing
    LAND = 9
    LANDED = 10  # on the ground and disarmed: mission complete for this agent
    ABORTED = 11
    FAILSAFE = 12  # the companion stopped commanding; the autopilot's own failsafe is in charge


class Health(IntFlag):
    """Health bits of one companion, published with its state."""

    NONE = 0
    LINK_OK = 1  # MAVLink telemetry is fresh
    POSITION_OK = 2  # global/local position valid
    ARMED = 4
    OFFBOARD = 8  # the autopilot is in offboard (PX4) / guided (ArduPilot) under our control
    NEIGHBOURS_OK = 16  # every needed neighbour is alive and fresh
    BARRIER_FAULT = 32  # some pair at or inside its collision distance plus margin
    GEOFENCE = 64  # outside the mission geofence
    CONVERGED = 128  # its own edges and volume tuples are within the convergence tolerances
