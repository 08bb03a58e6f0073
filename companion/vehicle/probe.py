"""A short read-only MAVLink probe of the autopilot for ``companion doctor`` (pymavlink).

It listens on the companion's MAVLink URL, waits for the autopilot's HEARTBEAT, then asks for
AUTOPILOT_VERSION, HOME_POSITION, GPS_GLOBAL_ORIGIN, GPS_RAW_INT and LOCAL_POSITION_NED
(MAV_CMD_REQUEST_MESSAGE) and reads the named parameters (PARAM_REQUEST_READ), re-asking what
is missing every 0.5 s until the time bound. It never arms, never changes a mode or a
parameter and sends no HEARTBEAT (so an ArduPilot GCS failsafe watching the companion's system
id does not start counting before the companion runs). Which messages the autopilots send:
PX4 and ArduPilot answer REQUEST_MESSAGE for all five; the emulator (``sim-bridge``) sends no
GPS_GLOBAL_ORIGIN (its EKF origin is its home), which the origin check accepts
(:func:`companion.preflight.check_origin`).

pymavlink rather than MAVSDK: the doctor needs raw parameter values and messages MAVSDK does
not expose (AUTOPILOT_VERSION capabilities, GPS_GLOBAL_ORIGIN), and a probe that opens and
closes in a second.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from companion.vehicle.link import parse_mavlink_url

MSG_AUTOPILOT_VERSION = 148
MSG_HOME_POSITION = 242
MSG_GPS_GLOBAL_ORIGIN = 49
MSG_GPS_RAW_INT = 24
MSG_LOCAL_POSITION_NED = 32
CMD_REQUEST_MESSAGE = 512
MAV_AUTOPILOT_INVALID = 8
MAV_AUTOPILOT_PX4 = 12
#: the probe's own ids: the companion's system id (MAVSDK's companion computer, 1) and a
#: component id of its own (MAV_COMP_ID_ONBOARD_COMPUTER4), not the companion's
PROBE_SYSID, PROBE_COMPID = 1, 194
ORIGIN_WAIT_S = 1.0  # extra wait for GPS_GLOBAL_ORIGIN once everything else answered
_INT_TYPES = {1: "B", 2: "b", 3: "H", 4: "h", 5: "I", 6: "i"}  # MAV_PARAM_TYPE -> struct


@dataclass
class VehicleFacts:
    """What the probe heard. None = not received within the bound."""

    heartbeat: dict[str, Any] | None = None  # autopilot, type, sysid, after_s
    version: dict[str, int] | None = None  # flight_sw_version, capabilities
    home: tuple[float, float, float] | None = None  # lat deg, lon deg, alt m AMSL
    origin: tuple[float, float, float] | None = None  # GPS_GLOBAL_ORIGIN, same units
    gps: dict[str, int] | None = None  # fix_type, satellites_visible
    local_position: bool = False
    params: dict[str, float | None] = field(default_factory=dict)


def _connection_string(url: str) -> tuple[str, int | None]:
    scheme, host, port = parse_mavlink_url(url)
    if scheme == "serial":
        return host, port
    return f"{scheme}:{host}:{port}", None


def param_value(raw: float, ptype: int, px4: bool) -> float:
    """A PARAM_VALUE's value: PX4 sends integers byte-wise in the float field, ArduPilot as
    the float of the number."""
    fmt = _INT_TYPES.get(int(ptype))
    if px4 and fmt is not None:
        b = struct.pack("<f", raw)
        size = struct.calcsize("<" + fmt)
        return float(struct.unpack("<" + fmt, b[:size])[0])
    return float(raw)


def probe_vehicle(url: str, param_names: Sequence[str], timeout_s: float = 5.0,
                  sysid: int = 0, heartbeat_timeout_s: float | None = None) -> VehicleFacts:
    """Probe the autopilot at ``url`` (the companion's URL forms): system ``sysid`` (0 = the
    first autopilot heard). Waits up to ``heartbeat_timeout_s`` (default ``timeout_s``) for the
    HEARTBEAT, then up to ``timeout_s`` more for the answers. Raises OSError if the URL cannot
    be opened (port in use, no device)."""
    from pymavlink import mavutil

    conn_str, baud = _connection_string(url)
    kw: dict[str, Any] = {"source_system": PROBE_SYSID, "source_component": PROBE_COMPID,
                          "autoreconnect": False}
    if baud is not None:
        kw["baud"] = baud
    conn = mavutil.mavlink_connection(conn_str, **kw)
    facts = VehicleFacts()
    try:
        t0 = time.monotonic()
        deadline = t0 + (timeout_s if heartbeat_timeout_s is None else heartbeat_timeout_s)
        while time.monotonic() < deadline:
            m = conn.recv_match(type="HEARTBEAT", blocking=True,
                                timeout=max(0.01, deadline - time.monotonic()))
            if (m is not None and int(m.autopilot) != MAV_AUTOPILOT_INVALID
                    and (not sysid or m.get_srcSystem() == sysid)):
                facts.heartbeat = {"autopilot": int(m.autopilot), "type": int(m.type),
                                   "sysid": m.get_srcSystem(), "compid": m.get_srcComponent(),
                                   "after_s": time.monotonic() - t0}
                break
        if facts.heartbeat is None:
            return facts
        _ask(conn, facts, list(param_names), timeout_s)
    finally:
        try:
            conn.close()
        except Exception:  # noqa: BLE001 - best effort
            pass
    return facts


def _ask(conn: Any, facts: VehicleFacts, names: list[str], timeout_s: float) -> None:
    hb = facts.heartbeat
    assert hb is not None
    sysid, compid = int(hb["sysid"]), int(hb["compid"])
    px4 = hb["autopilot"] == MAV_AUTOPILOT_PX4
    wanted_msgs = {MSG_AUTOPILOT_VERSION, MSG_HOME_POSITION, MSG_GPS_GLOBAL_ORIGIN,
                   MSG_GPS_RAW_INT, MSG_LOCAL_POSITION_NED}
    got_msgs: set[int] = set()
    got_params: dict[str, float] = {}
    deadline = time.monotonic() + timeout_s
    next_ask = 0.0
    all_in_at: float | None = None
    while time.monotonic() < deadline:
        now = time.monotonic()
        if now >= next_ask:
            next_ask = now + 0.5
            for msgid in sorted(wanted_msgs - got_msgs):
                conn.mav.command_long_send(sysid, compid, CMD_REQUEST_MESSAGE, 0, msgid,
                                           0, 0, 0, 0, 0, 0)
            for name in names:
                if name not in got_params:
                    conn.mav.param_request_read_send(sysid, compid, name.encode(), -1)
        # GPS_GLOBAL_ORIGIN is optional (the emulator does not send it): once all the rest
        # is in, it gets ORIGIN_WAIT_S more
        if wanted_msgs - {MSG_GPS_GLOBAL_ORIGIN} <= got_msgs and len(got_params) == len(names):
            if all_in_at is None:
                all_in_at = now
            if MSG_GPS_GLOBAL_ORIGIN in got_msgs or now - all_in_at >= ORIGIN_WAIT_S:
                break
        m = conn.recv_match(blocking=True, timeout=0.05)
        if m is None or m.get_srcSystem() != sysid:
            continue
        t = m.get_type()
        if t == "AUTOPILOT_VERSION":
            facts.version = {"flight_sw_version": int(m.flight_sw_version),
                             "capabilities": int(m.capabilities)}
            got_msgs.add(MSG_AUTOPILOT_VERSION)
        elif t == "HOME_POSITION":
            facts.home = (m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)
            got_msgs.add(MSG_HOME_POSITION)
        elif t == "GPS_GLOBAL_ORIGIN":
            facts.origin = (m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)
            got_msgs.add(MSG_GPS_GLOBAL_ORIGIN)
        elif t == "GPS_RAW_INT":
            facts.gps = {"fix_type": int(m.fix_type),
                         "satellites_visible": int(m.satellites_visible)}
            got_msgs.add(MSG_GPS_RAW_INT)
        elif t == "LOCAL_POSITION_NED":
            facts.local_position = True
            got_msgs.add(MSG_LOCAL_POSITION_NED)
        elif t == "PARAM_VALUE":
            name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
            name = name.rstrip("\x00")
            if name in names:
                got_params[name] = param_value(float(m.param_value), int(m.param_type), px4)
    facts.params = {n: got_params.get(n) for n in names}
