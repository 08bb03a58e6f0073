"""Fuzzing MAVLink (hypothesis): frames into the emulator's sans-I/O endpoint core
(:meth:`sim_bridge.endpoint.Endpoint.receive`) of an in-memory vehicle (no socket bound), and
telemetry samples into the companion's sanitiser (``MavsdkLink``'s MAVSDK callbacks, no MAVSDK
server).

Into the endpoint: random datagrams and byte-stream chunks; valid pymavlink frames mutated (bit
flips, truncation, extension, splices, several frames in one datagram); valid frames with
extreme field values (NaN/inf/1e38 setpoints and command parameters, any type mask, huge or
negative parameter indices, parameter values NaN or out of range, unknown message ids, the
wrong target system), on a vehicle on the ground and on one flying offboard / guided (PX4 and
ArduPilot flavours). Allowed: nothing raised, no handler error, the vehicle's state and every
position it reports finite, queues, peers and stream rates bounded, parameters finite and in
range, frames for another system without effect.

Into the sanitiser: a genuine track with fuzzed samples mixed in (NaN/inf, lat = lon = 0,
positions 1e308 away, absurd speeds, jumps): the estimate stays finite, every sample that must
be rejected is counted, and the estimate returns to the track by itself.

Bounded: a fixed number of examples per test, no per-example deadline, < 30 s in all.
"""

from __future__ import annotations

import copy
import math
import struct
import time
from types import SimpleNamespace as NS

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as apm
from pymavlink.dialects.v20 import common

from sim_bridge.endpoint import MAX_PEERS, MAX_QUEUED, MAX_RATE_HZ, Endpoint
from sim_bridge.vehicle import DEFAULT_HOME, EmulatedVehicle

FUZZ = settings(max_examples=60, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.filter_too_much])
INSTANCE = 5  # sysid 6; in memory: nothing is bound
SYSID = INSTANCE + 1
PEER = ("127.0.0.1", 40105)  # a client's address as the UDP transport would give it
DT = 0.02
FLAVOURS = ("px4", "ardupilot")
CLIENT = {"px4": common.MAVLink(None, srcSystem=255, srcComponent=190),
          "ardupilot": apm.MAVLink(None, srcSystem=255, srcComponent=190)}

EXTREME_FLOATS = [math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e30, -1e30, 1.4e-45, -0.0,
                  1e6, -1e6, 0.5]
# the commands and messages the endpoint handles (and a few it does not)
COMMANDS = [16, 20, 21, 22, 176, 192, 246, 400, 410, 510, 511, 512, 520, 0, 65535]
MESSAGES = ["heartbeat", "command_long", "command_int", "set_mode",
            "set_position_target_local_ned", "param_request_list", "param_request_read",
            "param_set", "ping", "timesync", "request_data_stream", "file_transfer_protocol",
            "set_attitude_target", "manual_control", "mission_count"]


# ------------------------------------------------------------------------ the vehicle
def run(v: EmulatedVehicle, t: list[float], seconds: float, out: list | None = None) -> None:
    """Advance the vehicle ``seconds`` of simulated time; its frames go to ``out``."""
    for _ in range(max(1, round(seconds / DT))):
        v.tick(t[0], DT)
        t[0] += DT
        v.service(t[0])
        for lk in v.endpoint.links:
            assert len(lk.outbox) <= MAX_QUEUED
        sent = v.endpoint.outgoing()
        if out is not None:
            out.extend(sent)


def send(v: EmulatedVehicle, t: list[float], ap: str, name: str, *fields) -> None:
    mav = CLIENT[ap]
    v.endpoint.receive("api", getattr(mav, f"{name}_encode")(*fields).pack(mav), PEER, t[0])


def command(v, t, ap, cmd: int, *p: float) -> None:
    send(v, t, ap, "command_long", SYSID, 1, cmd, 0, *(list(p) + [0.0] * (7 - len(p))))


def velocity_setpoint(v, t, ap, vx: float = 0.5) -> None:
    send(v, t, ap, "set_position_target_local_ned", 0, SYSID, 1, 1, 0b0000_1001_1100_0111,
         0, 0, 0, vx, 0, 0, 0, 0, 0, 0, 0)


_SNAPSHOTS: dict[str, tuple] = {}


def flying_snapshot(ap: str) -> tuple:
    """(airframe, autopilot, params, estimator, time) of a vehicle flying offboard (PX4) or
    guided (ArduPilot) at 0.5 m/s north, built once per flavour with real commands."""
    if ap not in _SNAPSHOTS:
        v = EmulatedVehicle(INSTANCE, ap, udp=False)
        t = [0.0]
        run(v, t, 0.1)
        if ap == "px4":
            command(v, t, ap, 400, 1)
            command(v, t, ap, 22, *[math.nan] * 7)
            run(v, t, 8.0)
            for _ in range(10):
                velocity_setpoint(v, t, ap)
                run(v, t, 0.1)
            command(v, t, ap, 176, 1, 6)  # offboard
        else:
            command(v, t, ap, 176, 1, 4)  # guided
            command(v, t, ap, 400, 1)
            command(v, t, ap, 22, 0, 0, 0, 0, 0, 0, 5.0)
            run(v, t, 8.0)
        for _ in range(10):
            velocity_setpoint(v, t, ap)
            run(v, t, 0.1)
        pos, vel = v.true_enu()
        assert pos[2] > 2.0 and vel[1] > 0.3, (pos, vel)  # airborne, moving north
        _SNAPSHOTS[ap] = copy.deepcopy((v.airframe, v.autopilot, v.params, v.estimator, t[0]))
    return _SNAPSHOTS[ap]


def vehicle(ap: str, flying: bool) -> tuple[EmulatedVehicle, list[float]]:
    """A fresh in-memory vehicle on the ground, or one restored from the flying snapshot (its
    airframe, autopilot, parameters and estimator copied into a new vehicle and endpoint)."""
    v = EmulatedVehicle(INSTANCE, ap, udp=False)
    if not flying:
        t = [0.0]
        run(v, t, DT)
        return v, t
    airframe, autopilot, params, estimator, t0 = copy.deepcopy(flying_snapshot(ap))
    v.airframe, v.autopilot, v.params, v.estimator = airframe, autopilot, params, estimator
    v.endpoint = Endpoint(INSTANCE, autopilot, params, DEFAULT_HOME)
    return v, [t0]


def assert_sane(v: EmulatedVehicle, sent: list) -> None:
    """What must hold whatever was received."""
    ep = v.endpoint
    handler_errors = {k: n for k, n in ep.counters.items() if k.startswith("handler_error")}
    assert not handler_errors, handler_errors  # a message raised in its handler: a bug
    pos, vel = v.true_enu()
    assert np.all(np.isfinite(pos)) and np.all(np.isfinite(vel)), (pos, vel)
    assert float(np.linalg.norm(vel)) < 50.0, vel  # no setpoint drives it beyond physics
    k = v.kinematics()
    assert all(math.isfinite(x) for x in (*k.pos_ned_m, *k.vel_ned_mps, *k.attitude_ned_rad))
    for lk in ep.links:
        assert len(lk.peers) <= MAX_PEERS and len(lk.outbox) <= MAX_QUEUED
        # parameter lists in progress: at most one per peer, each at most the parameter count
        assert len(lk.param_lists) <= MAX_PEERS
        assert all(len(q) <= len(v.params) for q in lk.param_lists.values())
        assert set(lk.interval_s) <= set(ep.streamable) | set(lk.default_rates)
        assert all(math.isfinite(iv) and iv >= 1.0 / MAX_RATE_HZ for iv in lk.interval_s.values())
    for i in range(len(v.params)):
        p = v.params.by_index(i)
        assert math.isfinite(float(p.value)) and p.minimum <= p.value <= p.maximum, p
    # what a companion receives: finite positions and velocities
    parser = (common if v.autopilot.flavour == "px4" else apm).MAVLink(None)
    parser.robust_parsing = True
    for o in sent:
        for m in parser.parse_buffer(o.data) or []:
            if m.get_type() == "LOCAL_POSITION_NED":
                assert all(math.isfinite(x) for x in (m.x, m.y, m.z, m.vx, m.vy, m.vz)), m
            elif m.get_type() == "GLOBAL_POSITION_INT":
                assert -90e7 <= m.lat <= 90e7 and -180e7 <= m.lon <= 180e7, m


# ------------------------------------------------------------------------ frame strategies
_INT_RANGES = {"int8_t": (-2**7, 2**7 - 1), "uint8_t": (0, 2**8 - 1),
               "int16_t": (-2**15, 2**15 - 1), "uint16_t": (0, 2**16 - 1),
               "int32_t": (-2**31, 2**31 - 1), "uint32_t": (0, 2**32 - 1),
               "int64_t": (-2**63, 2**63 - 1), "uint64_t": (0, 2**64 - 1)}
floats32 = st.sampled_from(EXTREME_FLOATS) | st.floats(width=32, allow_nan=True,
                                                       allow_infinity=True)


def field_value(name: str, ftype: str, length: int) -> st.SearchStrategy:
    """A value of one MAVLink field: extremes for numbers, interesting ids for targets and
    commands, any bytes for char arrays."""
    if ftype == "char":
        return st.binary(max_size=length) | st.sampled_from(
            [b"MPC_XY_VEL_MAX", b"COM_OF_LOSS_T", b"WPNAV_SPEED", b"\xff" * length])
    if ftype in ("float", "double"):
        one = floats32 if ftype == "float" else st.floats()
    else:
        lo, hi = _INT_RANGES[ftype]
        one = st.integers(lo, hi) | st.sampled_from([lo, hi, 0, 1])
        if name == "target_system":
            one = st.sampled_from([SYSID, SYSID, 0, SYSID + 1, 255])
        elif name == "command":
            one = st.sampled_from(COMMANDS) | one
        elif name == "param_index":
            one = st.sampled_from([-1, -2, 0, 1, 10**4, lo, hi]) | one
    return st.lists(one, min_size=length, max_size=length) if length else one


def fields_of(cls) -> list[tuple[str, str, int]]:
    """(name, type, array length) of a pymavlink message class, in constructor order (its
    ``array_lengths`` are in wire order, ``fieldtypes`` in constructor order)."""
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    return [(f, ft, lengths[f]) for f, ft in zip(cls.fieldnames, cls.fieldtypes, strict=True)]


@st.composite
def frames(draw, ap: str, names: list[str] | None = None) -> bytes:
    """One valid MAVLink 2 frame (pymavlink-packed) with drawn field values."""
    dialect = common if ap == "px4" else apm
    name = draw(st.sampled_from(names or MESSAGES))
    cls = getattr(dialect, f"MAVLink_{name}_message")
    vals = [draw(field_value(f, ft, n)) for f, ft, n in fields_of(cls)]
    return cls(*vals).pack(CLIENT[ap])


@st.composite
def unknown_frame(draw) -> bytes:
    """A MAVLink 2 frame of a message id no dialect defines (its CRC can only be guessed)."""
    msgid = draw(st.sampled_from([0xFFFFFF, 60000, 12345, 499]) | st.integers(0, 2**24 - 1))
    payload = draw(st.binary(max_size=40))
    hdr = struct.pack("<BBBBBBB", 0xFD, len(payload), 0, 0, draw(st.integers(0, 255)), 255, 190)
    return hdr + msgid.to_bytes(3, "little") + payload + draw(st.binary(min_size=2, max_size=2))


@st.composite
def mutated(draw, frame: bytes) -> bytes:
    data = bytearray(frame)
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["flip", "truncate", "extend", "splice"]))
        if kind == "flip" and data:
            for bit in draw(st.lists(st.integers(0, 8 * len(data) - 1), min_size=1, max_size=6)):
                data[bit // 8] ^= 1 << (bit % 8)
        elif kind == "truncate":
            del data[draw(st.integers(0, max(0, len(data) - 1))):]
        elif kind == "extend":
            data += draw(st.binary(min_size=1, max_size=32))
        elif kind == "splice" and data:
            at = draw(st.integers(0, len(data) - 1))
            chunk = draw(st.binary(min_size=1, max_size=12))
            data[at:at + len(chunk)] = chunk
    return bytes(data)


def datagrams(ap: str) -> st.SearchStrategy[bytes]:
    """Random bytes, valid frames, several frames in one datagram, mutated frames, unknown ids."""
    one = frames(ap)
    return st.one_of(
        st.binary(max_size=300),
        one,
        st.lists(one, min_size=2, max_size=4).map(b"".join),
        one.flatmap(mutated),
        unknown_frame(),
        st.tuples(one, unknown_frame()).map(b"".join),
    )


# ------------------------------------------------------------------------ endpoint tests
@settings(FUZZ, max_examples=60)
@given(st.sampled_from(FLAVOURS), st.booleans(), st.data())
def test_any_datagram_is_handled_or_counted_and_the_vehicle_stays_finite(ap, flying, data):
    v, t = vehicle(ap, flying)
    sent: list = []
    before = sum(v.endpoint.counters.values())
    for dgram in data.draw(st.lists(datagrams(ap), min_size=1, max_size=8), label="datagrams"):
        v.endpoint.receive("api", dgram, PEER, t[0])
        sent.extend(v.endpoint.outgoing())
        run(v, t, 0.04, sent)
    run(v, t, 0.3, sent)
    assert sum(v.endpoint.counters.values()) > before  # every datagram was at least counted
    assert_sane(v, sent)


@settings(FUZZ, max_examples=40)
@given(st.sampled_from(FLAVOURS), st.lists(st.binary(min_size=1, max_size=64) | frames("px4")
                                           | frames("px4").flatmap(mutated), max_size=10))
def test_byte_stream_chunks_never_stop_the_parser(ap, chunks):
    """A serial link: garbage and cut frames in any chunking; a valid frame afterwards still
    gets through (the parser resynchronises)."""
    from sim_bridge.transport import serial_link

    v = EmulatedVehicle(INSTANCE, ap, udp=False)
    v.endpoint = ep = Endpoint(INSTANCE, v.autopilot, v.params, DEFAULT_HOME,
                               [serial_link("/dev/fuzz")])  # the device: a peer key only
    t = [0.0]
    for c in chunks:
        ep.receive("serial", c, None, t[0])
    run(v, t, 0.1)
    assert_sane(v, [])
    # after the garbage, a PING (MAVLink 2, pymavlink-packed) is answered: the stream recovers
    mav = CLIENT[ap]
    ping = mav.ping_encode(123, 7, 0, 0).pack(mav)
    ep.receive("serial", b"\x00" * 300 + ping + ping, None, t[0])  # resync on what follows
    replies = [m for o in ep.outgoing()
               for m in ((common if ap == "px4" else apm).MAVLink(None).parse_buffer(o.data)
                         or [])
               if m.get_type() == "PING"]
    assert replies, ep.counters


@settings(FUZZ, max_examples=30)
@given(st.sampled_from(FLAVOURS), st.data())
def test_extreme_setpoints_leave_the_flying_vehicle_finite(ap, data):
    """Valid SET_POSITION_TARGET_LOCAL_NED frames (any frame, type mask, NaN / inf / 3.4e38
    fields) to a vehicle flying offboard / guided, interleaved with 0.5 m/s setpoints."""
    v, t = vehicle(ap, True)
    sent: list = []
    for frame in data.draw(st.lists(frames(ap, ["set_position_target_local_ned"]),
                                    min_size=1, max_size=8)):
        v.endpoint.receive("api", frame, PEER, t[0])
        run(v, t, 0.04, sent)
        if data.draw(st.booleans()):
            velocity_setpoint(v, t, ap)
    run(v, t, 0.3, sent)
    assert_sane(v, sent)


@settings(FUZZ, max_examples=25)
@given(st.sampled_from(FLAVOURS), st.data())
def test_frames_for_another_system_change_nothing(ap, data):
    """Commands, setpoints, mode and parameter changes addressed to another system id."""
    v, t = vehicle(ap, True)
    names = ["command_long", "command_int", "set_mode", "set_position_target_local_ned",
             "param_set", "param_request_list", "param_request_read"]
    dialect = common if ap == "px4" else apm
    before = (v.autopilot.custom_mode(), v.autopilot.base_mode(),
              [v.params.by_index(i).value for i in range(len(v.params))])
    for _ in range(data.draw(st.integers(1, 8))):
        name = data.draw(st.sampled_from(names))
        cls = getattr(dialect, f"MAVLink_{name}_message")
        vals = [data.draw(field_value(f, ft, n)) if f != "target_system"
                else data.draw(st.sampled_from([SYSID + 1, SYSID + 2, 200, 255]))
                for f, ft, n in fields_of(cls)]
        v.endpoint.receive("api", cls(*vals).pack(CLIENT[ap]), PEER, t[0])
    c = v.endpoint.counters
    assert c["setpoints"] == 0 and c["commands"] == 0 and c["acks"] == 0, c
    assert (v.autopilot.custom_mode(), v.autopilot.base_mode(),
            [v.params.by_index(i).value for i in range(len(v.params))]) == before
    assert_sane(v, [])


@settings(FUZZ, max_examples=40)
@given(st.sampled_from(FLAVOURS), st.data())
def test_parameter_and_stream_requests_with_extreme_values(ap, data):
    """PARAM_REQUEST_READ (any index, any id), PARAM_SET (NaN, inf, out of range, any type),
    SET_MESSAGE_INTERVAL / REQUEST_MESSAGE / REQUEST_DATA_STREAM (any id, any interval)."""
    v, t = vehicle(ap, False)
    sent: list = []
    msgs = ["param_request_read", "param_set", "request_data_stream", "command_long",
            "command_int"]
    for frame in data.draw(st.lists(frames(ap, msgs), min_size=1, max_size=10)):
        v.endpoint.receive("api", frame, PEER, t[0])
        run(v, t, 0.02, sent)
    run(v, t, 0.3, sent)
    assert_sane(v, sent)


# ------------------------------------------------------------------------ the sanitiser
ORIGIN = (47.397742, 8.545594, 488.0)


def _pv(p_ned, v_ned) -> NS:
    return NS(position=NS(north_m=p_ned[0], east_m=p_ned[1], down_m=p_ned[2]),
              velocity=NS(north_m_s=v_ned[0], east_m_s=v_ned[1], down_m_s=v_ned[2]))


def _gpos(lat: float, lon: float, alt: float) -> NS:
    return NS(latitude_deg=lat, longitude_deg=lon, absolute_altitude_m=alt)


wild = st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 0.0, 1e5, -3e4, 5e-324])
sample = st.one_of(
    st.tuples(st.just("local"), st.lists(wild | st.floats(-50, 50), min_size=3, max_size=3),
              st.lists(wild | st.floats(-100, 100), min_size=3, max_size=3)),
    st.tuples(st.just("global"), wild | st.floats(-90, 90), wild | st.floats(-180, 180),
              wild | st.floats(-1000, 10000)),
    st.tuples(st.just("null_island"), st.floats(-100, 5000)),
    st.tuples(st.just("genuine")),
)


@settings(FUZZ, max_examples=60)
@given(st.lists(sample, min_size=1, max_size=25))
def test_sanitised_estimate_stays_finite_counts_bad_samples_and_recovers(samples):
    from companion.vehicle.frames import enu_to_geodetic
    from companion.vehicle.mavsdk_link import MavsdkLink
    from companion.vehicle.sanitise import Plausibility

    lim = Plausibility()
    link = MavsdkLink("udpin://127.0.0.1:14569", ORIGIN, plausibility=lim)
    true_enu = np.array([3.0, 4.0, 2.0])
    ekf_origin = np.array([1.0, 1.0, 0.0])
    local_ned = np.array([true_enu[1] - ekf_origin[1], true_enu[0] - ekf_origin[0],
                          -(true_enu[2] - ekf_origin[2])])
    geo = enu_to_geodetic(true_enu, ORIGIN)

    def feed_genuine(n: int) -> None:
        for _ in range(n):
            link._on_local(_pv(local_ned, (0.0, 0.0, 0.0)))
            link._on_global(_gpos(*geo))
            time.sleep(0.0002)

    feed_genuine(5)
    must_reject = 0
    for s in samples:
        before = link.counters["telemetry_rejected"]
        if s[0] == "local":
            p, vel = np.array(s[1]), np.array(s[2])
            link._on_local(_pv(p, vel))
            bad = (not (np.all(np.isfinite(p)) and np.all(np.isfinite(vel)))
                   or np.linalg.norm(vel) > lim.v_max or np.linalg.norm(p) > lim.max_range_m)
        elif s[0] == "global":
            lat, lon, alt = s[1:]
            link._on_global(_gpos(lat, lon, alt))
            bad = (not all(math.isfinite(x) for x in (lat, lon, alt))
                   or (lat == 0.0 and lon == 0.0) or abs(lat) > 90 or abs(lon) > 180)
        elif s[0] == "null_island":
            link._on_global(_gpos(0.0, 0.0, s[1]))
            bad = True
        else:
            feed_genuine(1)
            bad = False
        if bad:
            must_reject += 1
            assert link.counters["telemetry_rejected"] == before + 1, s  # counted, once
        tel = link.telemetry()
        assert tel is not None
        assert np.all(np.isfinite(tel.pos_enu_m)) and np.all(np.isfinite(tel.vel_enu_mps))
        # never blended with garbage: within the plausible range of the mission origin
        assert float(np.linalg.norm(tel.pos_enu_m)) <= 3 * lim.max_range_m, tel.pos_enu_m
    assert link.counters["telemetry_rejected"] >= must_reject
    # the genuine stream resumes: the estimate comes back to the truth by itself
    feed_genuine(40)
    np.testing.assert_allclose(link.telemetry().pos_enu_m, true_enu, atol=0.05)
    link._pool.shutdown(wait=False)


def test_get_message_interval_for_an_id_beyond_uint16_is_denied_not_raised():
    """Found by the fuzzing: MAV_CMD_GET_MESSAGE_INTERVAL (510, COMMAND_INT, param1 = 4.3e9, NaN
    elsewhere) made the MESSAGE_INTERVAL reply overflow its uint16 message_id inside the handler.
    The command is acknowledged DENIED and nothing raises."""
    v, t = vehicle("px4", False)
    frame = (b"\xfd\x1f\x00\x00\x00\xff\xbeK\x00\x00\x9e\xc9\x7f\x7f\x00\x00\xc0\x7f\x00\x00"
             b"\xc0\x7f\x00\x00\xc0\x7f\x00\x00\x00\x00\x00\x00\x00\x00\x00\x00\xc0\x7f\xfe\x01"
             b"\x06[\x8e")
    sent: list = []
    v.endpoint.receive("api", frame, PEER, t[0])
    run(v, t, 0.1, sent)
    assert_sane(v, sent)
    acks = [m for o in sent for m in (common.MAVLink(None).parse_buffer(o.data) or [])
            if m.get_type() == "COMMAND_ACK" and m.command == 510]
    assert acks and all(a.result == 2 for a in acks)  # GET_MESSAGE_INTERVAL: MAV_RESULT_DENIED
