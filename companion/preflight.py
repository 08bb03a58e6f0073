"""Preflight checks of ``companion doctor`` as pure functions (no sockets, no clock).

The command (``companion/commands/doctor.py``) gathers what the autopilot and the peers say;
the functions here judge it and say what to do. Each returns :class:`Check` lines: PASS, WARN
(flyable, but look at it) or FAIL (do not arm). This module also holds the ONE definition of the
autopilot parameters the companion needs (:data:`REQUIRED_PARAMS`): the doctor checks them,
``sim-bridge fly`` boots its emulated vehicles with their recommended values
(:func:`deployment_failsafe_params`) and docs/deploy.md cites them.

Units: metres, seconds, nanoseconds for clock stamps; positions in the mission ENU frame.
"""

from __future__ import annotations

import enum
import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from companion.guidance import POINT_KP


class Status(enum.IntEnum):
    """Outcome of one check; the worst one decides the exit status."""

    PASS = 0
    WARN = 1
    FAIL = 2


@dataclass(frozen=True)
class Check:
    """One line of the doctor's report: ``STATUS name: detail``."""

    name: str
    status: Status
    detail: str

    def line(self) -> str:
        """The printed line, e.g. ``PASS link: HEARTBEAT from system 1 after 0.2 s``."""
        return f"{self.status.name:<4} {self.name}: {self.detail}"


def worst(checks: Sequence[Check]) -> Status:
    """The worst status of ``checks`` (PASS for none)."""
    return max((c.status for c in checks), default=Status.PASS)


# ---- the autopilot parameters the companion needs -----------------------------------------


@dataclass(frozen=True)
class ParamRule:
    """A parameter the companion needs: the accepted values and what to set.

    ``allowed``: the accepted values (exact, for enumerations) or None; ``low``/``high``: an
    accepted closed range for a number; ``recommended``: what ``sim-bridge fly`` sets and the
    doctor proposes; ``failsafe``: True if a wrong value is a FAIL (the vehicle's own failsafe
    when the companion dies depends on it), False for a WARN; ``why``: the reason, one line.
    """

    name: str
    recommended: float
    why: str
    allowed: tuple[float, ...] | None = None
    low: float = -math.inf
    high: float = math.inf
    failsafe: bool = True

    def accepts(self, value: float) -> bool:
        """True if ``value`` is an accepted value of this parameter."""
        if not math.isfinite(value):
            return False
        if self.allowed is not None:
            return any(abs(value - a) < 1e-6 for a in self.allowed)
        return self.low <= value <= self.high

    def wanted(self) -> str:
        """The accepted values as text, e.g. ``4 or 5`` or ``0.5..1``."""
        if self.allowed is not None:
            return " or ".join(f"{a:g}" for a in self.allowed)
        return f"{self.low:g}..{self.high:g}"


#: The parameters checked by ``companion doctor``, per autopilot flavour (docs/deploy.md,
#: "Autopilot settings the companion needs", cites this table). The failsafe rules' recommended
#: values are what ``sim-bridge fly`` boots its vehicles with (sitl.launcher imports them).
REQUIRED_PARAMS: dict[str, tuple[ParamRule, ...]] = {
    "px4": (
        ParamRule(
            "COM_OF_LOSS_T", 1.0, low=0.5, high=1.0,
            why="offboard-loss timeout: how long a dead companion leaves the vehicle on its "
            "last setpoint",
        ),
        ParamRule(
            "COM_OBL_RC_ACT", 4, allowed=(4, 5),
            why="after offboard loss Land (4) or Hold (5); 0 gives the vehicle to absent RC "
            "sticks and Return (3) climbs through the swarm",
        ),
    ),
    "ardupilot": (
        ParamRule(
            "FS_GCS_ENABLE", 5, allowed=(5, 7),
            why="GCS failsafe Land (5) or Brake-or-Land (7) when the companion's HEARTBEAT "
            "stops; 0 leaves a hovering vehicle, RTL paths of a swarm cross",
        ),
        ParamRule(
            "FS_GCS_TIMEOUT", 5, low=2.0, high=5.0,
            why="seconds without the companion's HEARTBEAT before that failsafe",
        ),
        ParamRule(
            "SYSID_MYGCS", 1, allowed=(1,),
            why="the GCS failsafe watches this system id: the companion's MAVSDK id is 1",
        ),
        ParamRule(
            "GUID_TIMEOUT", 1.0, low=0.5, high=1.0, failsafe=False,
            why="GUIDED stops after this long without a target (default 3 s on the last "
            "acceleration)",
        ),
    ),
}


def deployment_failsafe_params(autopilot: str) -> tuple[str, ...]:
    """``NAME=VALUE`` of the failsafe rules of ``autopilot`` (``px4`` / ``ardupilot``) at
    their recommended values: what a deployment sets and ``sim-bridge fly`` boots with."""
    return tuple(
        f"{r.name}={r.recommended:g}" for r in REQUIRED_PARAMS.get(autopilot, ()) if r.failsafe
    )


def check_params(autopilot: str, values: Mapping[str, float | None]) -> list[Check]:
    """Judge the parameters of :data:`REQUIRED_PARAMS` for ``autopilot`` from ``values``
    (name -> value read from the autopilot; None or absent = not answered)."""
    out: list[Check] = []
    for r in REQUIRED_PARAMS.get(autopilot, ()):
        bad = Status.FAIL if r.failsafe else Status.WARN
        v = values.get(r.name)
        if v is None:
            out.append(Check(f"param {r.name}", bad,
                             f"not answered by the autopilot (unknown on this firmware?); "
                             f"it must be {r.wanted()}: {r.why}"))
        elif r.accepts(float(v)):
            out.append(Check(f"param {r.name}", Status.PASS, f"= {float(v):g}"))
        else:
            out.append(Check(f"param {r.name}", bad,
                             f"= {float(v):g}, must be {r.wanted()}: set {r.name} = "
                             f"{r.recommended:g} ({r.why})"))
    return out


# ---- link, flavour, firmware ---------------------------------------------------------------

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
#: MAV_TYPE of multicopters: quadrotor, coaxial, hexarotor, octorotor, tricopter, dodecarotor,
#: decarotor
MULTICOPTER_TYPES = frozenset({2, 3, 13, 14, 15, 29, 36})
#: MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
CAP_SET_POSITION_TARGET_LOCAL_NED = 128
#: first versions whose offboard/guided mode takes the companion's accel-only setpoints:
#: PX4 1.12 lists accel-only SET_POSITION_TARGET_LOCAL_NED for multicopters in its offboard
#: documentation; ArduCopter takes GUIDED acceleration targets from 4.2 on
MIN_VERSION = {"px4": (1, 12), "ardupilot": (4, 2)}
_FLAVOUR = {MAV_AUTOPILOT_PX4: "px4", MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot"}
_FW_TYPE = {0: "dev", 64: "alpha", 128: "beta", 192: "rc", 255: "official"}


def flavour_of(mav_autopilot: int) -> str | None:
    """``px4`` / ``ardupilot`` from a HEARTBEAT's autopilot field, None for anything else."""
    return _FLAVOUR.get(int(mav_autopilot))


def decode_sw_version(sw: int) -> tuple[int, int, int, str]:
    """AUTOPILOT_VERSION.flight_sw_version (major<<24 | minor<<16 | patch<<8 | type) as
    (major, minor, patch, type name)."""
    sw = int(sw) & 0xFFFFFFFF
    t = sw & 0xFF
    return sw >> 24, (sw >> 16) & 0xFF, (sw >> 8) & 0xFF, _FW_TYPE.get(t, f"type {t}")


def check_link(heartbeat: Mapping[str, Any] | None, url: str, timeout_s: float,
               expected: str | None = None) -> list[Check]:
    """The HEARTBEAT check and the flavour check. ``heartbeat``: ``autopilot``, ``type``,
    ``sysid``, ``after_s`` (seconds until it came) or None (none within ``timeout_s``);
    ``expected``: the mission's ``[vehicle] autopilot`` (the flown gain schedule's)."""
    if heartbeat is None:
        return [Check("link", Status.FAIL,
                      f"no HEARTBEAT on {url} within {timeout_s:g} s: check the cable/URL, the "
                      "baud rate, the autopilot's MAVLink port (docs/deploy.md)")]
    out = [Check("link", Status.PASS,
                 f"HEARTBEAT from system {heartbeat['sysid']} after {heartbeat['after_s']:.1f} s "
                 f"on {url}")]
    fl = flavour_of(heartbeat["autopilot"])
    vtype = int(heartbeat["type"])
    if fl is None:
        out.append(Check("autopilot", Status.FAIL,
                         f"MAV_AUTOPILOT {heartbeat['autopilot']} is neither PX4 (12) nor "
                         "ArduPilot (3): the companion flies only those"))
    elif vtype not in MULTICOPTER_TYPES:
        out.append(Check("autopilot", Status.FAIL,
                         f"{fl}, MAV_TYPE {vtype} is not a multicopter: the companion flies "
                         "multicopters only"))
    elif expected is not None and expected != fl:
        out.append(Check("autopilot", Status.WARN,
                         f"{fl} multicopter, but the mission's [vehicle] autopilot is {expected}: "
                         f"the flown gains assume {expected}; set autopilot = \"{fl}\""))
    else:
        out.append(Check("autopilot", Status.PASS, f"{fl} multicopter (MAV_TYPE {vtype})"))
    return out


def check_firmware(flavour: str | None, version: Mapping[str, int] | None) -> Check:
    """Whether the firmware takes the companion's setpoints. ``version``: AUTOPILOT_VERSION's
    ``flight_sw_version`` and ``capabilities``, or None (not answered)."""
    what = {"px4": "accel-only OFFBOARD setpoints (SET_POSITION_TARGET_LOCAL_NED, type mask "
                   "3135)",
            "ardupilot": "GUIDED acceleration targets"}.get(flavour or "", "offboard setpoints")
    if flavour not in MIN_VERSION:
        return Check("firmware", Status.FAIL, "unknown autopilot: cannot fly the companion")
    need = MIN_VERSION[flavour]
    if version is None:
        return Check("firmware", Status.WARN,
                     f"no AUTOPILOT_VERSION: assuming {flavour} >= {need[0]}.{need[1]} with "
                     f"{what}; check the version on the ground station")
    major, minor, patch, kind = decode_sw_version(version["flight_sw_version"])
    text = f"{flavour} {major}.{minor}.{patch} {kind}"
    if (major, minor) == (0, 0):
        return Check("firmware", Status.WARN,
                     f"{flavour} reports no version: assuming >= {need[0]}.{need[1]} with {what}")
    if (major, minor) < need:
        return Check("firmware", Status.FAIL,
                     f"{text} is older than {need[0]}.{need[1]}, the first with {what}: update "
                     "the firmware")
    if not int(version.get("capabilities", 0)) & CAP_SET_POSITION_TARGET_LOCAL_NED:
        return Check("firmware", Status.FAIL,
                     f"{text} does not advertise SET_POSITION_TARGET_LOCAL_NED (capability bit "
                     "128): it cannot take the companion's setpoints")
    return Check("firmware", Status.PASS, f"{text}: {what} (>= {need[0]}.{need[1]})")


# ---- GPS, origin, geofence, start ----------------------------------------------------------

GPS_FIX_NAMES = {0: "no GPS", 1: "no fix", 2: "2D fix", 3: "3D fix", 4: "DGPS", 5: "RTK float",
                 6: "RTK fixed", 7: "static", 8: "PPP"}


def check_gps(gps: Mapping[str, Any] | None) -> Check:
    """GPS_RAW_INT: ``fix_type`` and ``satellites_visible`` (None: not received)."""
    if gps is None:
        return Check("gps", Status.FAIL,
                     "no GPS_RAW_INT: the autopilot reports no GPS; check the receiver")
    fix = int(gps["fix_type"])
    sats = int(gps.get("satellites_visible", 255))
    name = GPS_FIX_NAMES.get(fix, f"fix type {fix}")
    sat_text = "" if sats == 255 else f", {sats} satellites"
    if fix < 3:
        return Check("gps", Status.FAIL, f"{name}{sat_text}: wait for a 3D fix (open sky)")
    return Check("gps", Status.PASS, f"{name}{sat_text}")


def check_origin(origin: tuple[float, float, float] | None,
                 home: tuple[float, float, float] | None, local_position: bool) -> Check:
    """The EKF origin: GPS_GLOBAL_ORIGIN (``origin``, geodetic deg, deg, m), else HOME_POSITION
    (``home``) with a LOCAL_POSITION_NED stream (``local_position``): the companion itself
    places the vehicle from GLOBAL_POSITION_INT and LOCAL_POSITION_NED, so either will do."""
    if origin is not None:
        return Check("ekf origin", Status.PASS,
                     f"GPS_GLOBAL_ORIGIN {origin[0]:.7f}, {origin[1]:.7f}, {origin[2]:.1f} m")
    if home is not None and local_position:
        return Check("ekf origin", Status.PASS,
                     "set (HOME_POSITION and LOCAL_POSITION_NED; no GPS_GLOBAL_ORIGIN sent)")
    return Check("ekf origin", Status.FAIL,
                 "not set (no GPS_GLOBAL_ORIGIN, no home with a local position): wait for the "
                 "GPS fix and the EKF to align")


def check_home(home_enu: Sequence[float] | None, spawn_enu: Sequence[float],
               geofence_radius_m: float, geofence_max_alt_m: float,
               spawn_warn_m: float = 5.0) -> list[Check]:
    """Home (ENU m from the mission origin) inside the geofence cylinder (radius about the
    origin, below its ceiling), and how far it is from the agent's spawn point."""
    if home_enu is None:
        return [Check("home", Status.FAIL,
                      "no HOME_POSITION: the autopilot has no home yet; wait for the GPS fix")]
    e, n, u = (float(x) for x in home_enu)
    r = math.hypot(e, n)
    out: list[Check] = []
    if r > geofence_radius_m or u > geofence_max_alt_m:
        out.append(Check("home", Status.FAIL,
                         f"at E {e:.1f} N {n:.1f} U {u:.1f} m, {r:.1f} m from the mission origin: "
                         f"outside the geofence (radius {geofence_radius_m:g} m, ceiling "
                         f"{geofence_max_alt_m:g} m); move the vehicle or check [mission] origin"))
    else:
        out.append(Check("home", Status.PASS,
                         f"at E {e:.1f} N {n:.1f} U {u:.1f} m, {r:.1f} m from the origin, inside "
                         f"the geofence ({geofence_radius_m:g} m)"))
    gap = math.hypot(e - float(spawn_enu[0]), n - float(spawn_enu[1]))
    if gap > spawn_warn_m:
        out.append(Check("spawn", Status.WARN,
                         f"the vehicle is {gap:.1f} m from its mission spawn point: is this the "
                         "right drone for this agent id, and its place on the field?"))
    return out


def goto_start_time_s(distance_m: float, max_speed_mps: float, start_tolerance_m: float,
                      start_settle_s: float, kp: float = POINT_KP) -> float:
    """Time (s) GOTO_START needs over ``distance_m``: at ``max_speed_mps`` while the
    speed-limited PD (``v = kp * error``, companion.guidance) saturates, then its exponential
    tail down to ``start_tolerance_m``, then the settle."""
    d = max(0.0, float(distance_m))
    sat = max_speed_mps / kp  # the error below which the PD no longer saturates
    t = max(0.0, d - sat) / max_speed_mps
    tail_from = min(d, sat)
    if tail_from > start_tolerance_m:
        t += math.log(tail_from / start_tolerance_m) / kp
    return t + float(start_settle_s)


def check_start(start_enu: Sequence[float], home_enu: Sequence[float] | None, climb_to_m: float,
                limits: Any, phases: Any) -> Check:
    """This agent's start: inside the geofence, above the floor (``geofence_min_alt_m`` above
    this vehicle's home), and reachable within ``takeoff_timeout_s`` (GOTO_START's bound) from
    above home at the take-off altitude ``climb_to_m`` (ENU z). WARN above 70 % of it."""
    s = [float(x) for x in start_enu]
    r = math.hypot(s[0], s[1])
    if r > limits.geofence_radius_m or not (
        limits.geofence_min_alt_m <= s[2] <= limits.geofence_max_alt_m
    ):
        return Check("start", Status.FAIL,
                     f"start {s} is outside the geofence; fix the mission's agents start")
    if home_enu is None:
        return Check("start", Status.FAIL, "no home: cannot tell whether the start is reachable")
    h = [float(x) for x in home_enu]
    above = s[2] - h[2]
    if above < limits.geofence_min_alt_m:
        return Check("start", Status.FAIL,
                     f"the start is {above:.1f} m above this vehicle's home, below the floor "
                     f"geofence_min_alt_m {limits.geofence_min_alt_m:g} m: the ground here is "
                     "higher than the mission assumes; raise the start or move the vehicle")
    d = math.dist((h[0], h[1], climb_to_m), s)
    t = goto_start_time_s(d, limits.max_speed_mps, phases.start_tolerance_m,
                          phases.start_settle_s)
    bound = float(phases.takeoff_timeout_s)
    text = (f"{d:.1f} m from above home, about {t:.1f} s at {limits.max_speed_mps:g} m/s "
            f"(takeoff_timeout_s {bound:g} s)")
    if t > bound:
        return Check("start", Status.FAIL,
                     f"{text}: not reachable in time; move the vehicle nearer its start or raise "
                     "phases.takeoff_timeout_s")
    if t > 0.7 * bound:
        return Check("start", Status.WARN, f"{text}: little time left; move the vehicle nearer")
    return Check("start", Status.PASS, text)


# ---- the mission hash and the peers -------------------------------------------------------

DOCTOR_PROTOCOL = 1
CLOCK_WARN_MS = 50.0


def mission_sha256(mission: Any) -> str:
    """SHA-256 (hex) of the mission's canonical content: the validated mission (every field,
    defaults filled in) as JSON with sorted keys and no spaces. Comments, layout and the order
    of tables do not change it; any value that changes the flight does."""
    data = mission.model_dump(mode="json")
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode("ascii")).hexdigest()


def ntp_offset_rtt(t0_ns: int, t1_ns: int, t2_ns: int, t3_ns: int) -> tuple[float, float]:
    """NTP's clock offset and round trip (both ms) from the four stamps: ``t0`` query sent
    and ``t3`` reply received (this clock), ``t1`` query received and ``t2`` reply sent (the
    peer's clock). Offset > 0: the peer's clock is ahead."""
    offset = ((t1_ns - t0_ns) + (t2_ns - t3_ns)) / 2.0
    rtt = (t3_ns - t0_ns) - (t2_ns - t1_ns)
    return offset / 1e6, rtt / 1e6


def check_peer(peer_id: int, key: str, replies: Sequence[Mapping[str, Any]], own_hash: str,
               mission_name: str, timeout_s: float) -> Check:
    """One peer: ``replies`` are its decoded answers, each with ``agent``, ``mission``,
    ``mission_sha256``, ``role`` and the measured ``offset_ms`` / ``rtt_ms``; the one with the
    smallest round trip is used (NTP's choice). FAIL: no answer, another mission version; WARN:
    round trip or clock offset above :data:`CLOCK_WARN_MS`."""
    name = f"peer {peer_id}"
    good = [r for r in replies if int(r.get("agent", -1)) == peer_id]
    if not good:
        return Check(name, Status.FAIL,
                     f"no answer on {key} within {timeout_s:g} s: start its companion (or "
                     "`companion doctor`), check its network and [transport]")
    best = min(good, key=lambda r: float(r["rtt_ms"]))
    role = best.get("role", "?")
    text = (f"{role}, round trip {best['rtt_ms']:.1f} ms, clock offset {best['offset_ms']:+.1f} "
            "ms")
    if best.get("mission") != mission_name or best.get("mission_sha256") != own_hash:
        theirs = str(best.get("mission_sha256", ""))[:12]
        return Check(name, Status.FAIL,
                     f"{text}; flies another version of the mission (sha256 {theirs}..., here "
                     f"{own_hash[:12]}...): copy the same mission file to every drone")
    if abs(best["offset_ms"]) > CLOCK_WARN_MS:
        return Check(name, Status.WARN,
                     f"{text}; clocks disagree by more than {CLOCK_WARN_MS:g} ms: sync them "
                     "(NTP/chrony, GNSS time)")
    if best["rtt_ms"] > CLOCK_WARN_MS:
        return Check(name, Status.WARN,
                     f"{text}; round trip above {CLOCK_WARN_MS:g} ms: check the radio link")
    return Check(name, Status.PASS, f"{text}; same mission")
