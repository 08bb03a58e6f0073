"""MAVLink vehicle link: telemetry in the mission ENU frame, setpoints out (see link.py)."""

from companion.vehicle.frames import (
    Origin,
    as_origin,
    enu_to_geodetic,
    enu_to_ned,
    geodetic_to_enu,
    ned_to_enu,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
)
from companion.vehicle.link import (
    LinkError,
    LinkLost,
    OffboardLost,
    Telemetry,
    VehicleLink,
    open_link,
)

__all__ = [
    "LinkError",
    "LinkLost",
    "OffboardLost",
    "Origin",
    "Telemetry",
    "VehicleLink",
    "as_origin",
    "enu_to_geodetic",
    "enu_to_ned",
    "geodetic_to_enu",
    "ned_to_enu",
    "open_link",
    "yaw_enu_to_ned",
    "yaw_ned_to_enu",
]
