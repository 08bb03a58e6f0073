"""The vehicle link API: telemetry in the mission ENU frame, setpoints out, bounded calls.

One link per vehicle (one companion process per drone). Everything is asyncio; every call
returns or raises :class:`LinkError` within its time bound. Implementations:

- :class:`companion.vehicle.mavsdk_link.MavsdkLink` (MAVSDK-Python 4.x, PX4 and ArduPilot).

What the agent must do (the contract of the setpoint path):

- Call :meth:`VehicleLink.set_acceleration_enu` once per control step. MAVSDK re-sends the last
  setpoint every 50 ms *forever*; so the link runs its own watchdog thread: if no new
  acceleration arrives for ``stale_setpoint_s`` (0.3 s default), it replaces the stale
  acceleration by a zero-velocity setpoint (the vehicle brakes and holds), reports
  ``"stale_setpoint"`` in :meth:`VehicleLink.events`, and counts it.
- Call :meth:`VehicleLink.neutralise` itself whenever it knowingly stops commanding accelerations
  (leaving the formation phase, a failsafe, a pause): zero velocity, offboard kept.
- Check :meth:`VehicleLink.fault` every step (cheap, non-blocking). ``"link_lost: ..."`` (no
  telemetry for ``link_timeout_s``) or ``"offboard_lost: ..."`` (the autopilot left offboard on
  its own: RC override, failsafe, an operator) mean: stop commanding, do not fight it; the
  setpoint calls then raise :class:`LinkLost` / :class:`OffboardLost`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "LinkError",
    "LinkLost",
    "OffboardLost",
    "Telemetry",
    "VehicleLink",
    "open_link",
    "parse_mavlink_url",
    "parse_udp_url",
]


class LinkError(Exception):
    """A vehicle-link call failed or timed out; the message says which call and why."""


class LinkLost(LinkError):
    """No telemetry from the vehicle for longer than the link timeout."""


class OffboardLost(LinkError):
    """The autopilot left offboard (PX4) / GUIDED (ArduPilot) without being asked."""


@dataclass(frozen=True)
class Telemetry:
    """Latest vehicle state, in the mission frame.

    Times are ``time.monotonic_ns()`` receive times in this process.
    """

    t_ns: int  # receive time of the position sample the fields below come from
    pos_enu_m: np.ndarray  # (3,) mission ENU metres from the mission origin
    vel_enu_mps: np.ndarray  # (3,) ENU m/s
    attitude_rad: tuple[float, float, float]  # roll, pitch, yaw as MAVLink reports them:
    # body FRD relative to NED, yaw from north clockwise (rad); ENU yaw is ``yaw_enu_rad``
    armed: bool
    flight_mode: str  # MAVSDK FlightMode name: "OFFBOARD", "HOLD", "LAND", "TAKEOFF", ...
    in_air: bool
    landed: bool  # on the ground (EXTENDED_SYS_STATE ON_GROUND)
    health_ok: bool  # local and global position ok and armable
    offboard: bool  # flight mode is OFFBOARD (PX4) / GUIDED (ArduPilot)
    geodetic: tuple[float, float, float] = (float("nan"),) * 3  # lat deg, lon deg, alt m AMSL
    yaw_enu_rad: float = float("nan")  # heading in ENU (from east, counter-clockwise)
    local_position_ok: bool = False
    global_position_ok: bool = False
    armable: bool = False
    last_rx_ns: int = 0  # receive time of the newest message of any kind
    health_flags: dict[str, bool] = field(default_factory=dict)

    def age_s(self, now_ns: int) -> float:
        """Age of the position sample at ``now_ns`` (monotonic ns), in seconds."""
        return (now_ns - self.t_ns) * 1e-9


@runtime_checkable
class VehicleLink(Protocol):
    """One MAVLink vehicle, seen in the mission ENU frame. All calls bounded in time.

    The agent (:mod:`companion.agent`) uses exactly these members; every one is required
    (``disarm``, ``events`` and ``counters`` included: a link without an event source returns
    ``[]``, one without counters ``{}``)."""

    autopilot: str  # "px4" | "ardupilot" (known after connect)
    counters: dict[str, int]  # e.g. accel_setpoints, stale_replaced (the flight log's summary)

    async def connect(self, timeout_s: float = 30.0) -> None:
        """Wait for the vehicle's heartbeat and start telemetry; LinkError on timeout."""

    async def wait_healthy(self, timeout_s: float = 30.0) -> None:
        """Wait until local/global position are ok and the vehicle is armable."""

    async def arm(self) -> None:
        """Arm; LinkError with the autopilot's refusal reason."""

    async def disarm(self) -> None:
        """Disarm (accepted on the ground only); LinkError if refused."""

    async def takeoff(self, alt_m: float) -> None:
        """Take off to ``alt_m`` metres above home (autopilot takeoff); returns once accepted."""

    async def start_offboard(self) -> None:
        """Send a zero-velocity setpoint, switch to offboard/GUIDED, confirm the mode."""

    async def set_acceleration_enu(self, a_enu_mps2: Any) -> None:
        """Send an ENU acceleration (m/s^2) as LOCAL_NED accel-only (type mask 3135)."""

    async def set_velocity_enu(self, v_enu_mps: Any) -> None:
        """Send an ENU velocity setpoint (m/s)."""

    async def neutralise(self) -> None:
        """Replace the current setpoint by zero velocity (stop; offboard kept)."""

    async def hold(self) -> None:
        """Leave offboard into the autopilot's hold/loiter mode."""

    async def land(self) -> None:
        """Command a landing (autopilot land mode)."""

    async def wait_landed_disarmed(self, timeout_s: float = 60.0) -> None:
        """Wait until on the ground and disarmed; LinkError on timeout."""

    async def close(self) -> None:
        """Release the connection (idempotent, bounded)."""

    def telemetry(self) -> Telemetry | None:
        """Latest telemetry sample, or None before the first position (non-blocking)."""

    def fault(self) -> str | None:
        """None if healthy, else ``"link_lost: ..."`` or ``"offboard_lost: ..."``."""

    def events(self) -> list[str]:
        """Drain the link's events since the last call (e.g. "stale_setpoint", "offboard_lost")."""


def parse_udp_url(url: str) -> tuple[str, str, int]:
    """Split ``udpin://HOST:PORT`` / ``udpout://HOST:PORT`` into (scheme, host, port).

    Raises ValueError with the accepted form if the URL is not one of those."""
    scheme, sep, rest = url.partition("://")
    host, _, port = rest.rpartition(":")
    if not sep or scheme not in ("udpin", "udpout") or not host or not port.isdigit():
        raise ValueError(f"MAVLink URL {url!r}: expected udpin://HOST:PORT or udpout://HOST:PORT")
    p = int(port)
    if not 0 < p < 65536:
        raise ValueError(f"MAVLink URL {url!r}: port {p} out of range 1..65535")
    return scheme, host, p


def parse_mavlink_url(url: str) -> tuple[str, str, int]:
    """Split a companion MAVLink URL into (scheme, host or device path, port or baud).

    ``udpin://HOST:PORT`` / ``udpout://HOST:PORT`` (see :func:`parse_udp_url`) or
    ``serial:///dev/DEVICE:BAUD`` (MAVSDK's form: a companion computer wired to the autopilot's
    TELEM port, e.g. ``serial:///dev/ttyAMA0:921600``). Raises ValueError with the accepted
    forms otherwise."""
    if url.startswith("serial:"):
        rest = url[len("serial://"):] if url.startswith("serial://") else ""
        path, _, baud = rest.rpartition(":")
        if not path.startswith("/") or len(path) < 2 or not baud.isdigit():
            raise ValueError(
                f"MAVLink URL {url!r}: expected serial:///dev/DEVICE:BAUD, "
                "e.g. serial:///dev/ttyAMA0:921600"
            )
        if not 50 <= int(baud) <= 4_000_000:
            raise ValueError(f"MAVLink URL {url!r}: baud rate {baud} out of range 50..4000000")
        return "serial", path, int(baud)
    try:
        return parse_udp_url(url)
    except ValueError:
        raise ValueError(
            f"MAVLink URL {url!r}: expected udpin://HOST:PORT, udpout://HOST:PORT or "
            "serial:///dev/DEVICE:BAUD"
        ) from None


def open_link(url: str, origin: Any, autopilot: str = "auto", **options: Any) -> VehicleLink:
    """Create (not yet connected) the link to the vehicle at ``url``.

    ``url``: MAVSDK connection URL, ``udpin://HOST:PORT`` (listen, PX4 convention),
    ``udpout://HOST:PORT`` or ``serial:///dev/DEVICE:BAUD``. ``origin``: the mission origin
    (see ``frames.as_origin``).
    ``autopilot``: ``"auto"`` (from the HEARTBEAT autopilot field at connect), ``"px4"`` or
    ``"ardupilot"``; with an explicit value, connect fails if the vehicle says otherwise.
    ``options`` go to the implementation (e.g. ``link_timeout_s``, ``stale_setpoint_s``).
    """
    if autopilot not in ("auto", "px4", "ardupilot"):
        raise ValueError(f"autopilot {autopilot!r}: expected 'auto', 'px4' or 'ardupilot'")
    parse_mavlink_url(url)
    from companion.vehicle.mavsdk_link import MavsdkLink

    return MavsdkLink(url, origin, autopilot=autopilot, **options)
