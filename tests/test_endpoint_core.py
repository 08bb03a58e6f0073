"""The emulator's MAVLink endpoint in memory: pymavlink-encoded frames in, decoded replies out.

The endpoint core (:class:`sim_bridge.endpoint.Endpoint`) takes bytes with the sender's peer
key and the time, and queues the frames it sends with their destinations; here a GCS and a
companion talk to a whole emulated vehicle (``EmulatedVehicle(udp=False)``: airframe,
autopilot, endpoint, no socket) on a simulated clock. The serial transport is checked over a
pty pair. The real clients over real UDP (MAVSDK, pymavlink, MAVProxy) are in
test_sim_mavlink.py. Ports: none bound, except the pty CLI check (instance 11).
"""

from __future__ import annotations

import math
import os
import select
import socket
import struct
import subprocess
import sys
import time
import tty
from collections import Counter

import pytest
from pymavlink.dialects.v20 import ardupilotmega as apm
from pymavlink.dialects.v20 import common

from sim_bridge.endpoint import Endpoint, Kinematics, LinkSpec
from sim_bridge.transport import parse_serial_url
from sim_bridge.vehicle import EmulatedVehicle, RealTimeLoop
from tests.conftest import REPO_ROOT, cli_env

INSTANCE = 11  # sysid 12; nothing is bound in memory, the CLI check binds instance 11's ports
SYSID = INSTANCE + 1
API_TARGET = ("127.0.0.1", 14540 + INSTANCE)  # where the API link sends before anyone spoke
GCS_TARGET = ("127.0.0.1", 14550)
COMPANION = ("127.0.0.1", 40111)  # a client's address: a peer key as a UDP transport gives it
DT = 0.02  # simulated tick [s]
MAV = common
# PX4 custom_mode on the wire: main mode << 16 | sub mode << 24
PX4_HOLD = (4 << 16) | (3 << 24)
PX4_TAKEOFF = (4 << 16) | (2 << 24)
PX4_OFFBOARD = 6 << 16


class Client:
    """A MAVLink client (sysid 255, component 190 by default) that encodes frames."""

    def __init__(self, dialect=common, sysid: int = 255, compid: int = 190) -> None:
        self.mav = dialect.MAVLink(None, srcSystem=sysid, srcComponent=compid)

    def frame(self, name: str, *args) -> bytes:
        """The packed MAVLink 2 frame of message ``name`` (e.g. "heartbeat")."""
        return getattr(self.mav, f"{name}_encode")(*args).pack(self.mav)

    def command(self, cmd: int, *params: float, target: int = SYSID) -> bytes:
        p = list(params) + [0.0] * (7 - len(params))
        return self.frame("command_long", target, 1, cmd, 0, *p)


class Sim:
    """One emulated vehicle on a simulated clock; what it sends is decoded per link."""

    def __init__(self, autopilot: str = "px4", **kw) -> None:
        self.v = EmulatedVehicle(INSTANCE, autopilot, udp=False, **kw)
        self.ep = self.v.endpoint
        self.dialect = common if autopilot == "px4" else apm
        self.parsers = {lk.name: self.dialect.MAVLink(None) for lk in self.ep.links}
        self.t = 0.0
        self.sent: list[tuple[float, str, tuple, object]] = []  # (t, link, peers, message)
        self.v.tick(0.0, DT)  # the autopilot's first update (fast timing: healthy at once)

    def _collect(self) -> list[tuple[str, tuple, object]]:
        out = []
        for o in self.ep.outgoing():
            msgs = self.parsers[o.link].parse_buffer(o.data) or []
            assert len(msgs) == 1, "one frame per queued write"
            out.append((o.link, o.peers, msgs[0]))
            self.sent.append((self.t, o.link, o.peers, msgs[0]))
        return out

    def send(self, data: bytes, link: str = "api", peer=COMPANION) -> list:
        """Hand ``data`` to the endpoint now; the (link, peers, message) it answered at once."""
        self.ep.receive(link, data, peer, self.t)
        return self._collect()

    def run(self, seconds: float, physics: bool = True) -> list:
        """Advance the clock; everything sent meanwhile as (link, peers, message)."""
        out = []
        for _ in range(round(seconds / DT)):
            if physics:
                self.v.tick(self.t, DT)
            self.t += DT
            self.v.service(self.t)
            out.extend(self._collect())
        return out

    def run_until(self, cond, limit_s: float, mtype: str | None = None):
        """First message (of ``mtype``) satisfying ``cond`` within ``limit_s`` simulated s."""
        t_end = self.t + limit_s
        while self.t < t_end:
            for _, _, m in self.run(DT):
                if (mtype is None or m.get_type() == mtype) and cond(m):
                    return m
        return None


def of_type(sent: list, mtype: str, link: str | None = None) -> list:
    return [m for lk, _, m in sent if m.get_type() == mtype and (link is None or lk == link)]


def acks(sent: list) -> list:
    return of_type(sent, "COMMAND_ACK")


def heartbeat(sim: Sim):
    return sim.run_until(lambda h: True, 1.5, "HEARTBEAT")


# ------------------------------------------------------------------ heartbeats and peers


def test_gcs_heartbeat_is_counted_and_its_sender_gets_the_streams() -> None:
    sim = Sim()
    assert sim.send(Client().frame("heartbeat", 6, 8, 0, 0, 4)) == []  # no answer
    assert sim.ep.counters["peer_heartbeats"] == 1
    sent = sim.run(1.0, physics=False)
    api = [peers for lk, peers, m in sent if lk == "api"]
    assert api and all(peers == (API_TARGET, COMPANION) for peers in api)  # learnt the peer
    gcs = [peers for lk, peers, m in sent if lk == "gcs"]
    assert gcs and all(peers == (GCS_TARGET,) for peers in gcs)
    hb = of_type(sent, "HEARTBEAT", "api")
    assert len(hb) == 1 and hb[0].get_srcSystem() == SYSID and hb[0].autopilot == 12


def test_peers_are_capped_and_the_configured_target_kept() -> None:
    sim = Sim()
    hb = Client().frame("heartbeat", 6, 8, 0, 0, 4)
    for port in range(41000, 41012):
        sim.send(hb, peer=("127.0.0.1", port))
    peers = sim.ep.link("api").peers
    assert len(peers) == 8 and peers[0] == API_TARGET and ("127.0.0.1", 41011) in peers
    assert ("127.0.0.1", 41000) not in peers  # oldest learnt peer dropped


# ------------------------------------------------------------------ commands


def test_arm_is_acked_to_the_sender_on_its_link_only() -> None:
    sim = Sim()
    sent = sim.send(Client(sysid=250, compid=191).command(400, 1), link="gcs",
                    peer=("127.0.0.1", 40222))
    ack = acks(sent)
    assert len(ack) == 1
    assert (ack[0].command, ack[0].result) == (400, MAV.MAV_RESULT_ACCEPTED)
    assert (ack[0].target_system, ack[0].target_component) == (250, 191)  # to the sender
    (link, peers, _), = [s for s in sent if s[2].get_type() == "COMMAND_ACK"]
    assert link == "gcs" and ("127.0.0.1", 40222) in peers
    assert heartbeat(sim).base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED
    assert sim.v.autopilot.armed


def test_command_for_another_system_is_not_answered() -> None:
    sim = Sim()
    assert acks(sim.send(Client().command(400, 1, target=SYSID + 1))) == []
    assert sim.ep.counters["not_for_us"] == 1 and not sim.v.autopilot.armed
    # broadcast (target 0) is for everyone
    assert acks(sim.send(Client().command(400, 1, target=0)))[0].result == 0


def test_unknown_command_is_unsupported() -> None:
    sim = Sim()
    assert acks(sim.send(Client().command(31999)))[0].result == MAV.MAV_RESULT_UNSUPPORTED
    assert sim.ep.counters["commands_unsupported"] == 1


def test_takeoff_climbs_to_the_takeoff_altitude_then_holds() -> None:
    sim = Sim()
    c = Client()
    assert acks(sim.send(c.command(22, *[math.nan] * 7)))[0].result == \
        MAV.MAV_RESULT_TEMPORARILY_REJECTED  # not armed
    assert acks(sim.send(c.command(400, 1)))[0].result == MAV.MAV_RESULT_ACCEPTED
    assert acks(sim.send(c.command(22, *[math.nan] * 7)))[0].result == MAV.MAV_RESULT_ACCEPTED
    assert heartbeat(sim).custom_mode == PX4_TAKEOFF
    lp = sim.run_until(lambda m: m.z < -2.4, 15.0, "LOCAL_POSITION_NED")
    assert lp is not None and lp.get_srcSystem() == SYSID
    assert sim.run_until(lambda h: h.custom_mode == PX4_HOLD, 5.0, "HEARTBEAT") is not None
    ess = sim.run_until(lambda m: True, 1.0, "EXTENDED_SYS_STATE")
    assert ess.landed_state == MAV.MAV_LANDED_STATE_IN_AIR


def test_set_mode_command_and_set_mode_message() -> None:
    sim = Sim()
    c = Client()
    # offboard without a setpoint stream is refused, with its STATUSTEXT
    sent = sim.send(c.command(176, 1, 6))
    assert acks(sent)[0].result == MAV.MAV_RESULT_TEMPORARILY_REJECTED
    assert any("Offboard" in s.text for s in of_type(sent, "STATUSTEXT"))
    # an unknown PX4 mode likewise
    assert acks(sim.send(c.command(176, 1, 9, 9)))[0].result == \
        MAV.MAV_RESULT_TEMPORARILY_REJECTED
    # SET_MODE (the legacy message) is acked as DO_SET_MODE by PX4
    sent = sim.send(c.frame("set_mode", SYSID, 1, PX4_HOLD))
    assert [(a.command, a.result) for a in acks(sent)] == [(176, MAV.MAV_RESULT_ACCEPTED)]
    assert heartbeat(sim).custom_mode == PX4_HOLD


def test_position_setpoints_allow_offboard_and_move_the_vehicle() -> None:
    sim = Sim()
    c = Client()
    sim.send(c.command(400, 1))
    sim.send(c.command(22, *[math.nan] * 7))
    assert sim.run_until(lambda h: h.custom_mode == PX4_HOLD, 20.0, "HEARTBEAT") is not None

    def velocity_north(vx: float, target: int = SYSID) -> bytes:  # type_mask: velocity only
        return c.frame("set_position_target_local_ned", 0, target, 1,
                       MAV.MAV_FRAME_LOCAL_NED, 0b0000_1001_1100_0111, 0, 0, 0, vx, 0, 0,
                       0, 0, 0, 0, 0)

    assert sim.send(velocity_north(1.0, target=SYSID + 1)) == []
    assert sim.ep.counters["setpoints"] == 0 and sim.ep.counters["not_for_us"] == 1
    for _ in range(5):
        sim.send(velocity_north(1.0))
        sim.run(0.1)
    assert sim.ep.counters["setpoints"] == 5
    assert acks(sim.send(c.command(176, 1, 6)))[0].result == MAV.MAV_RESULT_ACCEPTED
    for _ in range(20):
        sim.send(velocity_north(1.0))
        sim.run(0.1)
    assert heartbeat(sim).custom_mode == PX4_OFFBOARD
    lp = of_type(sim.run(0.1), "LOCAL_POSITION_NED", "api")[-1]
    assert abs(lp.vx - 1.0) < 0.05 and lp.x > 1.0


# ------------------------------------------------------------------ parameters


def test_param_request_list_sends_every_parameter_once_on_the_asking_link() -> None:
    sim = Sim()
    n = len(sim.v.params)
    assert sim.send(Client().frame("param_request_list", SYSID, 1)) == []  # queued, not sent
    first_tick = of_type(sim.run(DT, physics=False), "PARAM_VALUE")
    assert len(first_tick) == min(n, 16)  # at most 16 per tick
    values = first_tick + of_type(sim.run(n / 16 * DT + 0.1, physics=False), "PARAM_VALUE")
    assert sorted(p.param_index for p in values) == list(range(n))
    assert {p.param_count for p in values} == {n}
    assert not of_type([s[1:] for s in sim.sent], "PARAM_VALUE", "gcs")


def test_param_read_by_name_and_index_unknown_is_silent() -> None:
    sim = Sim()
    c = Client()
    (p,) = of_type(sim.send(c.frame("param_request_read", SYSID, 1, b"MIS_TAKEOFF_ALT", -1)),
                   "PARAM_VALUE")
    assert p.param_value == pytest.approx(2.5) and p.param_type == MAV.MAV_PARAM_TYPE_REAL32
    (q,) = of_type(sim.send(c.frame("param_request_read", SYSID, 1, b"", p.param_index)),
                   "PARAM_VALUE")
    assert q.param_id == "MIS_TAKEOFF_ALT"
    (s,) = of_type(sim.send(c.frame("param_request_read", SYSID, 1, b"MAV_SYS_ID", -1)),
                   "PARAM_VALUE")  # int32 sent byte-wise, as PX4 does
    assert s.param_type == MAV.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", s.param_value))[0] == SYSID
    assert sim.send(c.frame("param_request_read", SYSID, 1, b"NO_SUCH_PARAM", -1)) == []
    assert sim.ep.counters["param_unknown"] == 1


def test_param_set_is_applied_and_broadcast_on_every_link() -> None:
    sim = Sim()
    c = Client()
    sent = sim.send(c.frame("param_set", SYSID, 1, b"MIS_TAKEOFF_ALT", 4.0,
                            MAV.MAV_PARAM_TYPE_REAL32))
    values = [(lk, m.param_id, m.param_value) for lk, _, m in sent]
    assert values == [("api", "MIS_TAKEOFF_ALT", 4.0), ("gcs", "MIS_TAKEOFF_ALT", 4.0)]
    (p,) = of_type(sim.send(c.frame("param_request_read", SYSID, 1, b"MIS_TAKEOFF_ALT", -1),
                            link="gcs"), "PARAM_VALUE")
    assert p.param_value == 4.0
    # the autopilot uses it: take-off to 4 m
    sim.send(c.command(400, 1))
    sim.send(c.command(22, *[math.nan] * 7))
    assert sim.run_until(lambda m: m.z < -3.9, 20.0, "LOCAL_POSITION_NED") is not None


# ------------------------------------------------------------------ stream rates


def count(sent: list, mtype: str, link: str = "api") -> int:
    return len(of_type(sent, mtype, link))


def test_set_message_interval_sets_the_rate_in_simulated_time() -> None:
    sim = Sim()
    c = Client()
    lpn, imu = 32, 105  # LOCAL_POSITION_NED, HIGHRES_IMU
    sent = sim.run(2.0, physics=False)
    assert count(sent, "LOCAL_POSITION_NED") == 100  # PX4 onboard default 50 Hz
    assert count(sent, "LOCAL_POSITION_NED", "gcs") == 10  # normal profile 5 Hz
    assert count(sent, "HIGHRES_IMU") == 0
    assert acks(sim.send(c.command(511, lpn, 100_000)))[0].result == MAV.MAV_RESULT_ACCEPTED
    assert acks(sim.send(c.command(511, imu, 50_000)))[0].result == MAV.MAV_RESULT_ACCEPTED
    sent = sim.run(2.0, physics=False)  # (+-1: where the 2 s window cuts the schedule)
    assert abs(count(sent, "LOCAL_POSITION_NED") - 20) <= 1  # 10 Hz
    assert abs(count(sent, "HIGHRES_IMU") - 40) <= 1  # 20 Hz
    assert count(sent, "LOCAL_POSITION_NED", "gcs") == 10  # the other link is untouched
    sent = sim.send(c.command(510, lpn))  # GET_MESSAGE_INTERVAL: ACK then MESSAGE_INTERVAL
    assert [m.get_type() for _, _, m in sent] == ["COMMAND_ACK", "MESSAGE_INTERVAL"]
    assert (sent[1][2].message_id, sent[1][2].interval_us) == (lpn, 100_000)
    sim.send(c.command(511, lpn, -1))  # off
    assert count(sim.run(1.0, physics=False), "LOCAL_POSITION_NED") == 0
    sim.send(c.command(511, lpn, 0))  # back to the default
    assert abs(count(sim.run(1.0, physics=False), "LOCAL_POSITION_NED") - 50) <= 1
    assert acks(sim.send(c.command(511, 77, 100_000)))[0].result == MAV.MAV_RESULT_DENIED


def test_request_message_sends_it_once() -> None:
    sim = Sim()
    sent = sim.send(Client().command(512, 148))  # AUTOPILOT_VERSION
    assert [m.get_type() for _, _, m in sent] == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    assert sent[1][2].capabilities & MAV.MAV_PROTOCOL_CAPABILITY_MAVLINK2


def test_ardupilot_streams_nothing_until_asked() -> None:
    sim = Sim("ardupilot")
    c = Client(apm)
    sent = sim.run(5.0, physics=False)
    assert {m.get_type() for _, _, m in sent} == {"HEARTBEAT", "SYS_STATUS"}
    assert count(sent, "SYS_STATUS") == 1  # 0.2 Hz
    assert of_type(sent, "HEARTBEAT")[0].autopilot == 3
    sim.send(c.frame("request_data_stream", SYSID, 1, 6, 10, 1))  # POSITION group at 10 Hz
    sent = sim.run(2.0, physics=False)
    assert abs(count(sent, "LOCAL_POSITION_NED") - 20) <= 1
    assert abs(count(sent, "GLOBAL_POSITION_INT") - 20) <= 1
    sent = sim.send(c.frame("set_mode", SYSID, 1, 4))  # GUIDED, acked as SET_MODE (11)
    assert [(a.command, a.result) for a in acks(sent)] == [(11, MAV.MAV_RESULT_ACCEPTED)]


# ------------------------------------------------------------------ bad input


def _frame2(msgid: int, payload: bytes, crc: int = 0) -> bytes:
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, 200, 1, msgid & 0xFFFF,
                      msgid >> 16)
    return hdr + payload + struct.pack("<H", crc)


BAD = {
    "garbage": b"\x00garbage\xff" * 5,
    "truncated header": b"\xfd\x09",
    "bad crc": _frame2(0, b"\x00" * 9, crc=0xBEEF),
    "truncated": Client().command(400, 1)[:-3],
}


@pytest.mark.parametrize("name", list(BAD))
def test_malformed_datagram_is_counted_and_never_answered(name: str) -> None:
    sim = Sim()
    assert sim.send(BAD[name]) == []
    assert sim.ep.counters["malformed"] >= 1 and sim.ep.counters["messages"] == 0
    assert not sim.v.autopilot.armed
    # the parser is clean again: the next datagram is handled
    assert acks(sim.send(Client().command(400, 1)))[0].result == MAV.MAV_RESULT_ACCEPTED


def test_unknown_message_ids_and_unhandled_messages_are_counted() -> None:
    sim = Sim()
    assert sim.send(_frame2(60123, b"\x01\x02\x03")) == []
    assert sim.ep.counters["unknown"] == 1
    assert sim.send(Client().frame("system_time", 0, 0)) == []
    assert sim.ep.unhandled_types["SYSTEM_TIME"] == 1


def test_a_good_frame_before_garbage_in_one_datagram_is_handled() -> None:
    sim = Sim()
    c = Client()
    sent = sim.send(c.command(400, 1) + b"\xfd\x20\x00garbage")
    assert acks(sent)[0].result == MAV.MAV_RESULT_ACCEPTED
    assert sim.ep.counters["malformed"] == 1  # the leftover


def test_a_datagram_split_in_two_is_two_bad_datagrams() -> None:
    sim = Sim()
    f = Client().command(400, 1)
    assert sim.send(f[:10]) == [] and sim.send(f[10:]) == []
    assert not sim.v.autopilot.armed and sim.ep.counters["malformed"] >= 2


# ------------------------------------------------------------------ stream (serial) links


def _stream_core() -> tuple[Endpoint, common.MAVLink]:
    """A bare endpoint core (PX4, fast timing, on the ground) with one stream link "serial"."""
    import numpy as np

    from sim_bridge.autopilot import Autopilot, VehicleState
    from sim_bridge.params import ParamTable

    params = ParamTable.for_autopilot("px4", SYSID)
    autopilot = Autopilot("px4", params, home_alt_amsl_m=488.0, timing="fast")
    autopilot.update(0.0, VehicleState(np.zeros(3), np.zeros(3)))
    core = Endpoint(INSTANCE, autopilot, params, (47.397742, 8.545594, 488.0),
                    [LinkSpec("serial", peer="tty", stream=True)])
    return core, common.MAVLink(None)


def test_stream_link_reassembles_split_frames_and_resyncs_after_garbage() -> None:
    core, rx = _stream_core()
    c = Client()
    data = c.command(400, 1) + b"\x00noise\xff\x01" + c.command(400, 0)
    for k in range(0, len(data), 3):  # 3-byte reads, as a slow serial line gives them
        core.receive("serial", data[k:k + 3], None, 0.0)
    out = core.outgoing()
    replies = [rx.parse_buffer(o.data)[0] for o in out]
    ack = [(m.command, m.result, m.target_system) for m in replies
           if m.get_type() == "COMMAND_ACK"]
    assert ack == [(400, 0, 255), (400, 0, 255)]  # arm, then disarm: both frames decoded
    assert core.counters["malformed"] >= 1 and core.counters["stream_reads"] == -(-len(data) // 3)
    assert {(o.link, o.peers) for o in out} == {("serial", ("tty",))}


def test_core_uses_no_socket_and_no_clock(monkeypatch) -> None:
    core, rx = _stream_core()
    c = Client()  # (pymavlink's codec reads the clock once, when it is created)

    def forbidden(*a, **k):
        raise AssertionError("the endpoint core touched a socket or a clock")

    for name in ("time", "monotonic", "perf_counter", "sleep", "process_time"):
        monkeypatch.setattr(time, name, forbidden)
    monkeypatch.setattr(socket, "socket", forbidden)
    core.receive("serial", c.command(400, 1) + c.frame("param_request_list", SYSID, 1), None,
                 0.5)
    kin = Kinematics((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0),
                     (0.0, 0.0, 0.0))
    for k in range(100):
        core.service(0.5 + k * 0.01, lambda: kin)
    monkeypatch.undo()
    types = Counter(rx.parse_buffer(o.data)[0].get_type() for o in core.outgoing())
    assert types["COMMAND_ACK"] == 1 and types["LOCAL_POSITION_NED"] == 50
    assert types["PARAM_VALUE"] == len(core.params)


# ------------------------------------------------------------------ serial transport, pty pair


@pytest.fixture
def pty_pair():
    master, slave = os.openpty()
    tty.setraw(master)
    yield master, os.ttyname(slave)
    os.close(master)
    os.close(slave)


def _read_frames(fd: int, parser, seconds: float) -> list:
    out, t_end = [], time.monotonic() + seconds
    while time.monotonic() < t_end:
        r, _, _ = select.select([fd], [], [], 0.05)
        if r:
            out.extend(parser.parse_buffer(os.read(fd, 65536)) or [])
        elif out:
            break
    return out


def test_serial_transport_over_a_pty(pty_pair) -> None:
    master, path = pty_pair
    sim = Sim(gcs_port=0, serial=f"serial://{path}:115200")
    (transport,) = sim.v.transports  # udp=False: the serial link only
    rx = common.MAVLink(None)
    try:
        sim.v.service(0.0)
        hb = [m for m in _read_frames(master, rx, 1.0) if m.get_type() == "HEARTBEAT"]
        assert hb and hb[0].get_srcSystem() == SYSID
        f = Client().command(400, 1)
        os.write(master, f[:7])  # a frame in two writes
        os.write(master, f[7:])
        assert select.select([transport], [], [], 1.0)[0]
        assert transport.receive(sim.ep, 0.01) >= 1
        sim.v.flush()
        ack = [m for m in _read_frames(master, rx, 1.0) if m.get_type() == "COMMAND_ACK"]
        assert [(a.command, a.result, a.target_system) for a in ack] == [(400, 0, 255)]
    finally:
        sim.v.close()
    assert transport.closed


def test_serial_backlog_drops_whole_frames_when_nobody_reads(pty_pair) -> None:
    master, path = pty_pair
    sim = Sim(gcs_port=0, serial=f"serial://{path}")
    (transport,) = sim.v.transports
    try:
        for msgid in (105, 31, 30, 32, 33):  # five streams at 250 Hz: ~50 kB/s
            sim.send(Client().command(511, msgid, 4000), link="serial", peer=None)
        sim.v.flush()
        for _ in range(500):  # 2 s: more than the pty and the backlog hold
            sim.t += 0.004
            sim.v.service(sim.t)
        assert transport.dropped > 0
        frames = _read_frames(master, common.MAVLink(None), 1.0)
        assert len(frames) > 100 and all(m.get_type() != "BAD_DATA" for m in frames)
    finally:
        sim.v.close()


def test_serial_hang_up_closes_the_transport_and_the_loop_stops_waiting_on_it() -> None:
    master, slave = os.openpty()
    path = os.ttyname(slave)
    v = EmulatedVehicle(INSTANCE, udp=False, gcs_port=0, serial=path)
    os.close(slave)
    (transport,) = v.transports
    loop = RealTimeLoop([v], tick_hz=50.0)
    try:
        os.close(master)  # the other end goes away: the device reads EIO from now on
        stats = loop.run(lambda: False, duration_s=0.3)
        assert transport.closed  # (EOF or EIO, as the kernel reports it)
        assert len(loop._sel.get_map()) == 0  # no longer waited on (no busy loop)
        assert stats.ticks >= 5
    finally:
        loop.close()


@pytest.mark.parametrize("url,expect", [
    ("serial:///dev/ttyUSB0:57600", ("/dev/ttyUSB0", 57600)),
    ("/dev/ttyACM0:921600", ("/dev/ttyACM0", 921600)),
    ("serial:///dev/pts/3", ("/dev/pts/3", 57600)),
])
def test_parse_serial_url(url: str, expect: tuple[str, int]) -> None:
    assert parse_serial_url(url) == expect


@pytest.mark.parametrize("url", ["serial://dev/ttyUSB0", "/dev/ttyUSB0:fast",
                                 "/dev/ttyUSB0:10"])
def test_parse_serial_url_rejects(url: str) -> None:
    with pytest.raises(ValueError):
        parse_serial_url(url)


def test_serial_option_of_the_cli_over_a_pty(pty_pair) -> None:
    master, path = pty_pair
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge", "vehicle", "--instance", str(INSTANCE),
         "--gcs-port", "0", "--serial", f"serial://{path}:115200"],
        cwd=REPO_ROOT, env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        r, _, _ = select.select([proc.stdout], [], [], 15.0)
        assert r, "no ready line"
        line = proc.stdout.readline()
        assert "ready" in line and f"serial {path} 115200 baud" in line, line
        rx = common.MAVLink(None)
        frames = _read_frames(master, rx, 2.0)
        assert any(m.get_type() == "HEARTBEAT" and m.get_srcSystem() == SYSID for m in frames)
        os.write(master, Client().command(400, 1))
        t_end, ack = time.monotonic() + 3.0, []
        while not ack and time.monotonic() < t_end:
            ack = [m for m in _read_frames(master, rx, 0.5) if m.get_type() == "COMMAND_ACK"]
        assert [(a.command, a.result, a.target_system) for a in ack] == [(400, 0, 255)]
    finally:
        proc.terminate()  # by PID
        out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0 and "stopped" in out, err


@pytest.mark.parametrize("value,needle", [
    ("serial:///dev/hB-no-such-tty:57600", "cannot open"),
    ("/dev/ttyUSB0:fast", "baud rate"),
])
def test_bad_serial_option_is_one_line_exit_2(value: str, needle: str) -> None:
    r = subprocess.run([sys.executable, "-m", "sim_bridge", "vehicle", "--instance",
                        str(INSTANCE), "--gcs-port", "0", "--serial", value], cwd=REPO_ROOT,
                       env=cli_env(), capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "--serial" in r.stderr and needle in r.stderr


# ------------------------------------------------------------------ UDP transport, in process


def test_udp_transport_replies_to_the_sender_and_streams_to_the_target() -> None:
    companion = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    companion.bind(API_TARGET)  # where instance 11's API link sends (a MAVSDK udpin)
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # a second client, any port
    v = EmulatedVehicle(INSTANCE, gcs_port=0)
    try:
        (api,) = v.transports
        assert api.bind_port == 14580 + INSTANCE
        v.tick(0.0, DT)
        v.service(0.02)
        rx = common.MAVLink(None)
        first = _read_frames(companion.fileno(), rx, 1.0)
        assert any(m.get_type() == "HEARTBEAT" for m in first)
        other.sendto(Client().command(400, 1), ("127.0.0.1", api.bind_port))
        assert select.select([api], [], [], 1.0)[0]
        v.receive(api, 0.04)  # handled and answered at once
        ack = [m for m in _read_frames(other.fileno(), common.MAVLink(None), 1.0)
               if m.get_type() == "COMMAND_ACK"]
        assert [(a.command, a.result) for a in ack] == [(400, 0)]
        assert api.link.peers == [API_TARGET, ("127.0.0.1", other.getsockname()[1])]
    finally:
        v.close()
        companion.close()
        other.close()


def test_a_taken_port_releases_the_ports_already_bound() -> None:
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blocker.bind(("127.0.0.1", 18570 + INSTANCE))  # the GCS link's port
    try:
        with pytest.raises(OSError):
            EmulatedVehicle(INSTANCE)
    finally:
        blocker.close()
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 14580 + INSTANCE))  # the API port was released
    probe.close()
