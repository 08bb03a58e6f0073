"""`sim-bridge vehicle` / `swarm` judged by real, unmodified clients over real UDP on loopback:
MAVSDK-Python 4.1 (libcmavsdk in-process), pymavlink's mavutil and MAVProxy.

Ports: emulator tests use instances 0-7 and GCS ports 14450-14459 (tests/ contract).
"""

from __future__ import annotations

import math
import select
import signal
import socket
import struct
import subprocess
import sys
import time

import pytest
from pymavlink import mavutil

from tests.conftest import REPO_ROOT, cli_env

TAU = 2.0 / 15.0  # horizontal lag of the ideal linearization [s] (sim_bridge.linearization)
MAV = mavutil.mavlink


def wait_ready(proc: subprocess.Popen, timeout_s: float = 15.0) -> str:
    """Read the vehicle's stdout until its "ready" line (bounded)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        r, _, _ = select.select([proc.stdout], [], [], 0.2)
        if r:
            line = proc.stdout.readline()
            if "ready" in line:
                return line
            if line == "" and proc.poll() is not None:
                break
    raise AssertionError(f"vehicle not ready: rc={proc.poll()} err={proc.stderr.read()[:500]}")


def start_vehicle(spawn, instance: int, *extra: str, gcs: str = "14450") -> subprocess.Popen:
    proc = spawn("sim-bridge", "vehicle", "--instance", str(instance), "--gcs-port", gcs, *extra)
    wait_ready(proc)
    return proc


def sigterm(proc: subprocess.Popen, timeout_s: float = 10.0) -> tuple[int, str]:
    """SIGTERM by PID; returns (exit status, rest of stdout)."""
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=timeout_s)
    return proc.returncode, out


def pm_connect(instance: int) -> mavutil.mavfile:
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{14540 + instance}", source_system=255,
                                   source_component=190)
    hb = m.wait_heartbeat(timeout=5)
    assert hb is not None, "no HEARTBEAT"
    return m


def pm_ack(m: mavutil.mavfile, cmd: int, *params: float, timeout_s: float = 2.0) -> int:
    p = list(params) + [0.0] * (7 - len(params))
    m.mav.command_long_send(m.target_system, 1, cmd, 0, *p)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
        if ack is not None and ack.command == cmd:
            assert (ack.target_system, ack.target_component) == (255, 190)  # to the sender
            return ack.result
    raise AssertionError(f"no COMMAND_ACK for {cmd}")


def pm_wait(m: mavutil.mavfile, cond, timeout_s: float, mtype: str | None = None):
    """First message (of ``mtype``) satisfying ``cond`` within ``timeout_s``, else None."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = m.recv_match(type=mtype, blocking=True, timeout=0.2)
        if msg is not None and cond(msg):
            return msg
    return None


def pm_fresh(m: mavutil.mavfile, mtype: str, timeout_s: float = 1.0):
    """The next ``mtype`` message after discarding everything already queued."""
    while m.recv_match(blocking=False) is not None:
        pass
    return pm_wait(m, lambda x: True, timeout_s, mtype)


def pm_mode(m: mavutil.mavfile, name: str, timeout_s: float):
    return pm_wait(m, lambda h: h.get_srcSystem() == m.target_system and m.flightmode == name,
                   timeout_s, "HEARTBEAT")


def pm_param(m: mavutil.mavfile, name: str, timeout_s: float = 2.0):
    m.mav.param_request_read_send(m.target_system, 1, name.encode(), -1)
    return pm_wait(m, lambda p: p.param_id == name, timeout_s, "PARAM_VALUE")


# ---------------------------------------------------------------------------- MAVSDK


class Mavsdk:
    """A MAVSDK-Python 4.1 client (GCS config) listening on udpin://127.0.0.1:14540+i."""

    def __init__(self, instance: int) -> None:
        from mavsdk import ComponentType, Configuration
        from mavsdk import Mavsdk as _Mavsdk

        self.m = _Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        self.m.add_any_connection(f"udpin://127.0.0.1:{14540 + instance}")
        self.system = self.m.first_autopilot(10.0)
        assert self.system is not None, "MAVSDK: no autopilot"
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.offboard import Offboard
        from mavsdk.plugins.telemetry import Telemetry

        self.tel = Telemetry(self.system)
        self.action = Action(self.system)
        self.offboard = Offboard(self.system)

    def wait(self, cond, timeout_s: float, what: str) -> float:
        t0 = time.monotonic()
        while not cond():
            assert time.monotonic() - t0 < timeout_s, f"timeout: {what}"
            time.sleep(0.05)
        return time.monotonic() - t0

    def healthy(self) -> bool:
        h = self.tel.health()
        return all((h.is_gyrometer_calibration_ok, h.is_accelerometer_calibration_ok,
                    h.is_magnetometer_calibration_ok, h.is_local_position_ok,
                    h.is_global_position_ok, h.is_home_position_ok, h.is_armable))

    def mode(self) -> str:
        return self.tel.flight_mode().name

    def ned(self):
        return self.tel.position_velocity_ned()

    def takeoff_to_hold(self) -> None:
        self.wait(self.healthy, 8.0, "health all ok")
        self.action.arm()
        self.action.takeoff()
        self.wait(lambda: self.ned().position.down_m < -2.4 and self.mode() == "HOLD", 12.0,
                  "takeoff to MIS_TAKEOFF_ALT then HOLD")
        # settled: an accel-only setpoint of 0 keeps whatever velocity is present
        self.wait(lambda: abs(self.ned().velocity.down_m_s) < 0.02, 5.0, "settled in HOLD")

    def accel_phases(self, phases: list[tuple[float, float]]) -> list[tuple]:
        """Stream north accelerations [(a, s)] at 50 Hz; samples (t, sent a, n, vn, d, vd)."""
        from mavsdk.plugins.offboard import AccelerationNed

        samples = []
        for a, dur in phases:
            t_end = time.monotonic() + dur
            while time.monotonic() < t_end:
                self.offboard.set_acceleration_ned(AccelerationNed(a, 0.0, 0.0))
                pv = self.ned()
                samples.append((time.monotonic(), a, pv.position.north_m,
                                pv.velocity.north_m_s, pv.position.down_m,
                                pv.velocity.down_m_s))
                time.sleep(0.02)
        return samples

    def close(self) -> None:
        self.m.destroy()


def double_integrator(samples: list[tuple], lag_s: float) -> list[tuple[float, float]]:
    """(n, vn) of a double integrator driven by the sent accelerations, delayed by lag_s."""
    t0, _, n0, v0 = samples[0][:4]
    out = []
    n, v, t = n0, v0, t0
    k = 0
    dt = 0.001
    for ts, *_ in samples:
        while t < ts:
            while k + 1 < len(samples) and samples[k + 1][0] <= t - lag_s:
                k += 1
            a = samples[k][1] if t - lag_s >= t0 else 0.0
            n += v * dt + 0.5 * a * dt * dt
            v += a * dt
            t += dt
        out.append((n, v))
    return out


@pytest.mark.slow
def test_mavsdk_full_flight_follows_the_double_integrator(spawn) -> None:
    proc = start_vehicle(spawn, 0)
    c = Mavsdk(0)
    try:
        assert c.system.autopilot_type().name == "PX4"
        c.wait(c.healthy, 8.0, "health all ok")
        assert abs(c.ned().position.down_m) < 0.05  # reads position: on the ground at home
        home = c.tel.home()
        assert abs(home.latitude_deg - 47.397742) < 1e-6
        assert abs(home.absolute_altitude_m - 488.0) < 0.1
        assert c.action.get_takeoff_altitude() == pytest.approx(2.5)
        c.takeoff_to_hold()
        from mavsdk.plugins.offboard import AccelerationNed

        c.offboard.set_acceleration_ned(AccelerationNed(0.0, 0.0, 0.0))
        c.offboard.start()
        samples = c.accel_phases([(0.0, 0.5), (1.0, 2.0), (0.0, 1.0), (-1.0, 2.0), (0.0, 0.5)])
        assert c.mode() == "OFFBOARD"
        # Tolerance: the ideal double integrator of the SENT accelerations, horizontally
        # delayed by the attitude-loop lag TAU + one 20 ms send period; telemetry age (50 Hz
        # stream) and Python scheduling give the rest: 0.15 m, 0.15 m/s.
        pred = double_integrator(samples, TAU + 0.02)
        err_n = max(abs(s[2] - p[0]) for s, p in zip(samples, pred, strict=True))
        err_v = max(abs(s[3] - p[1]) for s, p in zip(samples, pred, strict=True))
        assert err_n < 0.15 and err_v < 0.15, (err_n, err_v)
        travelled = samples[-1][2] - samples[0][2]
        assert travelled > 3.5  # 2 m/s for a few seconds: a real motion, not a stand-still
        # z: accel 0 -> constant vertical velocity (whatever was left from the takeoff)
        t0, d0, vd0 = samples[0][0], samples[0][4], samples[0][5]
        assert max(abs(s[4] - d0 - vd0 * (s[0] - t0)) for s in samples) < 0.05
        c.offboard.stop()
        c.wait(lambda: c.mode() == "HOLD", 3.0, "HOLD after offboard.stop()")
        c.action.land()
        c.wait(lambda: not c.tel.armed(), 20.0, "land and auto-disarm")
        assert not c.tel.in_air()
    finally:
        c.close()
    rc, out = sigterm(proc)
    assert rc == 0 and "stopped" in out


# ---------------------------------------------------------------------------- pymavlink


@pytest.mark.slow
def test_pymavlink_modes_commands_params_failsafe(spawn) -> None:
    inst = 2
    proc = start_vehicle(spawn, inst)
    m = pm_connect(inst)
    try:
        assert m.target_system == inst + 1 and m.flightmode == "LOITER"
        hb = pm_wait(m, lambda h: True, 2.0, "HEARTBEAT")
        assert (hb.type, hb.autopilot, hb.base_mode, hb.system_status) == (2, 12, 29, 3)
        # parameters
        p = pm_param(m, "MIS_TAKEOFF_ALT")
        assert p is not None and p.param_value == pytest.approx(2.5) and p.param_type == 9
        p = pm_param(m, "MAV_SYS_ID")  # int32, byte-wise as PX4
        assert p.param_type == 6
        assert struct.unpack("<i", struct.pack("<f", p.param_value))[0] == inst + 1
        m.mav.param_request_list_send(m.target_system, 1)
        names = set()
        first = pm_wait(m, lambda p: names.add(p.param_id) or len(names) >= p.param_count, 5.0,
                        "PARAM_VALUE")
        assert first is not None and {"COM_OF_LOSS_T", "RTL_RETURN_ALT", "MPC_ACC_HOR"} <= names
        # unknown command, refused offboard (no setpoint stream)
        assert pm_ack(m, 31999) == MAV.MAV_RESULT_UNSUPPORTED
        assert pm_ack(m, 176, 1, 6) == MAV.MAV_RESULT_TEMPORARILY_REJECTED
        assert pm_wait(m, lambda s: "Offboard" in s.text, 2.0, "STATUSTEXT") is not None
        # auto-disarm after arming without takeoff, with COM_DISARM_PRFLT set to 2 s
        m.mav.param_set_send(m.target_system, 1, b"COM_DISARM_PRFLT", 2.0, 9)
        assert pm_wait(m, lambda p: p.param_id == "COM_DISARM_PRFLT" and p.param_value == 2.0,
                       2.0, "PARAM_VALUE")
        t_arm = time.monotonic()
        assert pm_ack(m, 400, 1) == MAV.MAV_RESULT_ACCEPTED
        assert pm_wait(m, lambda h: h.base_mode & 128, 1.0, "HEARTBEAT") is not None
        assert pm_wait(m, lambda h: not h.base_mode & 128, 4.0, "HEARTBEAT") is not None
        assert 1.9 < time.monotonic() - t_arm < 3.5
        m.mav.param_set_send(m.target_system, 1, b"COM_DISARM_PRFLT", 10.0, 9)
        # PING answered
        m.mav.ping_send(123456, 7, 0, 0)
        assert pm_wait(m, lambda p: p.seq == 7 and p.target_system == 255, 2.0, "PING")
        # offboard loss -> Hold: PX4's default without RC is Return (NAV_RCL_ACT = 2), a user
        # who wants Hold sets COM_OBL_RC_ACT = 5 (tests/test_faults_offboard.py: the others)
        five = struct.unpack("<f", struct.pack("<i", 5))[0]  # PX4: int32 bytes in the float
        m.mav.param_set_send(m.target_system, 1, b"COM_OBL_RC_ACT", five, 6)
        assert pm_wait(m, lambda p: p.param_id == "COM_OBL_RC_ACT" and struct.unpack(
            "<i", struct.pack("<f", p.param_value))[0] == 5, 2.0, "PARAM_VALUE")
        # arm, take off, offboard with a velocity stream, then the stream stops
        assert pm_ack(m, 400, 1) == MAV.MAV_RESULT_ACCEPTED
        assert pm_ack(m, 22, *[math.nan] * 7) == MAV.MAV_RESULT_ACCEPTED
        assert pm_mode(m, "TAKEOFF", 2.0) is not None
        assert pm_wait(m, lambda lp: lp.z < -2.4, 10.0, "LOCAL_POSITION_NED") is not None
        assert pm_mode(m, "LOITER", 3.0) is not None
        ess = pm_fresh(m, "EXTENDED_SYS_STATE")
        assert ess.landed_state == MAV.MAV_LANDED_STATE_IN_AIR

        def velocity_setpoint() -> None:
            m.mav.set_position_target_local_ned_send(0, m.target_system, 1, 1, 2503, 0, 0, 0,
                                                     0.5, 0, 0, 0, 0, 0, 0, 0)

        for _ in range(5):
            velocity_setpoint()
            time.sleep(0.02)
        assert pm_ack(m, 176, 1, 6) == MAV.MAV_RESULT_ACCEPTED
        assert pm_mode(m, "OFFBOARD", 1.5) is not None
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            velocity_setpoint()
            time.sleep(0.05)
        lp = pm_fresh(m, "LOCAL_POSITION_NED")
        assert abs(lp.vx - 0.5) < 0.1
        t_stop = time.monotonic()
        assert pm_mode(m, "LOITER", 3.0) is not None  # COM_OF_LOSS_T 1 s -> COM_OBL_RC_ACT: Hold
        assert 0.9 < time.monotonic() - t_stop < 2.5
        lp = pm_wait(m, lambda lp: abs(lp.vx) < 0.05, 5.0, "LOCAL_POSITION_NED")
        assert lp is not None and lp.z < -2.3  # stopped and holding
        assert pm_ack(m, 21, 0, 0, 0, math.nan) == MAV.MAV_RESULT_ACCEPTED
        assert pm_mode(m, "LAND", 2.0) is not None
        assert pm_wait(m, lambda h: not h.base_mode & 128, 15.0, "HEARTBEAT") is not None
    finally:
        m.close()
    rc, out = sigterm(proc)
    assert rc == 0


def _mavlink2_frame(msgid: int, payload: bytes, crc: int = 0) -> bytes:
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, 200, 1, msgid & 0xFFFF,
                      msgid >> 16)
    return hdr + payload + struct.pack("<H", crc)


def test_malformed_and_unknown_messages_are_ignored_and_counted(spawn) -> None:
    inst = 3
    proc = start_vehicle(spawn, inst)
    m = pm_connect(inst)
    bad = [
        b"\x00garbage\xff" * 5,  # no MAVLink prefix
        b"\xfd\x09",  # truncated header
        _mavlink2_frame(0, b"\x00" * 9, crc=0xBEEF),  # HEARTBEAT with a wrong CRC
        _mavlink2_frame(77, b"\x01" * 3, crc=0x1234)[:-1],  # truncated COMMAND_ACK
        _mavlink2_frame(60123, b"\x01\x02\x03"),  # unknown message id
        _mavlink2_frame(9999, b""),  # unknown message id, empty payload
    ]
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for datagram in bad * 3:
            s.sendto(datagram, ("127.0.0.1", 14580 + inst))
        time.sleep(0.3)
        assert proc.poll() is None  # still running
        assert pm_ack(m, 400, 1) == MAV.MAV_RESULT_ACCEPTED  # and still answering
        assert pm_ack(m, 400, 0) == MAV.MAV_RESULT_ACCEPTED
    finally:
        s.close()
        m.close()
    rc, out = sigterm(proc)
    assert rc == 0
    counted = int(out.rsplit("malformed/unknown messages", 1)[1].split()[0])
    assert counted >= len(bad) * 3
    # sockets closed: the ports can be bound again
    for port in (14580 + inst, 18570 + inst):
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("127.0.0.1", port))
        probe.close()


@pytest.mark.slow
def test_four_instances_each_on_its_ports_with_its_sysid(spawn) -> None:
    procs = [spawn("sim-bridge", "vehicle", "--instance", str(i), "--gcs-port", "14450")
             for i in range(4, 8)]
    for p in procs:
        wait_ready(p)
    for i in range(4, 8):
        m = pm_connect(i)
        try:
            assert m.target_system == i + 1
            lp = pm_wait(m, lambda lp: True, 2.0, "LOCAL_POSITION_NED")
            assert lp.get_srcSystem() == i + 1
            assert pm_ack(m, 400, 1) == MAV.MAV_RESULT_ACCEPTED
            assert pm_wait(m, lambda h: h.base_mode & 128, 1.5, "HEARTBEAT")
        finally:
            m.close()
    for p in procs:
        assert sigterm(p)[0] == 0


def test_swarm_runs_several_vehicles_in_one_process(spawn) -> None:
    proc = spawn("sim-bridge", "swarm", "--count", "3", "--instance-base", "5", "--gcs-port", "0",
                 "--homes", "47.3977,8.5456,488;47.3978,8.5456,488;47.3979,8.5456,489")
    wait_ready(proc)
    for k, i in enumerate(range(5, 8)):
        m = pm_connect(i)
        try:
            assert m.target_system == i + 1
            gp = pm_wait(m, lambda g: True, 2.0, "GLOBAL_POSITION_INT")
            assert abs(gp.lat / 1e7 - (47.3977 + 0.0001 * k)) < 1e-6
            assert gp.relative_alt == 0 and abs(gp.alt - (488000 + 1000 * (k == 2))) < 2
        finally:
            m.close()
    rc, out = sigterm(proc)
    assert rc == 0 and "swarm: 3 vehicles stopped" in out


@pytest.mark.slow
def test_mavproxy_sees_the_vehicle_and_its_mode(spawn, tmp_path) -> None:
    inst = 3
    start_vehicle(spawn, inst, gcs="14451")
    cmd = [sys.executable, "-m", "MAVProxy.mavproxy", "--master=udpin:127.0.0.1:14451",
           "--non-interactive", f"--state-basedir={tmp_path}", "--default-modules=param,ftp",
           f"--logfile={tmp_path / 'mav.tlog'}"]
    proxy = subprocess.Popen(cmd, cwd=tmp_path, env=cli_env(), stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True)
    seen = ""
    try:
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and not (
            "online system 4" in seen and "LOITER" in seen and "parameters" in seen
        ):
            r, _, _ = select.select([proxy.stdout], [], [], 0.5)
            if r:
                line = proxy.stdout.readline()
                if not line:
                    break
                seen += line
    finally:
        proxy.kill()  # by PID
        proxy.wait(timeout=5)
    assert "Detected vehicle 4:1" in seen, seen[-2000:]
    assert "online system 4" in seen and "LOITER" in seen, seen[-2000:]
    assert "Received" in seen and "parameters" in seen, seen[-2000:]


@pytest.mark.slow
def test_ardupilot_flavour_guided_takeoff_accel_and_guid_timeout(spawn) -> None:
    inst = 0
    proc = start_vehicle(spawn, inst, "--autopilot", "ardupilot")
    m = pm_connect(inst)
    try:
        hb = pm_wait(m, lambda h: True, 2.0, "HEARTBEAT")
        assert hb.autopilot == 3 and m.flightmode == "STABILIZE"
        # streams only when requested
        assert pm_wait(m, lambda x: True, 1.5, "LOCAL_POSITION_NED") is None
        assert pm_ack(m, 511, 32, 20000) == MAV.MAV_RESULT_ACCEPTED  # LOCAL_POSITION_NED 50 Hz
        assert pm_wait(m, lambda x: True, 1.0, "LOCAL_POSITION_NED") is not None
        m.mav.request_data_stream_send(m.target_system, 1, 12, 5, 1)  # EXTRA3: EXT_SYS_STATE
        assert pm_wait(m, lambda x: True, 2.0, "EXTENDED_SYS_STATE") is not None

        def accel(n: float) -> None:
            m.mav.set_position_target_local_ned_send(0, m.target_system, 1, 1, 3135, 0, 0, 0,
                                                     0, 0, 0, n, 0, 0, 0, 0)

        assert pm_ack(m, 176, 1, 4) == MAV.MAV_RESULT_ACCEPTED
        assert pm_mode(m, "GUIDED", 1.5) is not None
        assert pm_ack(m, 400, 1) == MAV.MAV_RESULT_ACCEPTED
        for _ in range(10):  # accel while landed: ignored
            m.mav.set_position_target_local_ned_send(0, m.target_system, 1, 1, 3135, 0, 0, 0,
                                                     0, 0, 0, 0, 0, -3.0, 0, 0)
            time.sleep(0.05)
        lp = pm_fresh(m, "LOCAL_POSITION_NED")
        assert abs(lp.z) < 0.01
        assert pm_ack(m, 22, 0, 0, 0, 0, 0, 0, 3.0) == MAV.MAV_RESULT_ACCEPTED
        assert pm_wait(m, lambda lp: lp.z < -2.9, 10.0, "LOCAL_POSITION_NED") is not None
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            accel(1.0)
            time.sleep(0.02)
        lp = pm_fresh(m, "LOCAL_POSITION_NED")
        assert lp.vx > 1.6  # ~1.87 m/s after 2 s minus the attitude lag
        # stream stops: GUID_TIMEOUT (3 s) -> stop and hover, still GUIDED
        lp = pm_wait(m, lambda lp: abs(lp.vx) < 0.05, 12.0, "LOCAL_POSITION_NED")
        assert lp is not None and lp.z < -2.5
        assert m.flightmode == "GUIDED"
        assert pm_ack(m, 176, 1, 9) == MAV.MAV_RESULT_ACCEPTED  # LAND
        assert pm_wait(m, lambda h: not h.base_mode & 128, 15.0, "HEARTBEAT") is not None
        assert pm_ack(m, 400, 1) == MAV.MAV_RESULT_FAILED  # LAND is not armable
        assert pm_wait(m, lambda s: "not armable" in s.text, 2.0, "STATUSTEXT") is not None
    finally:
        m.close()
    assert sigterm(proc)[0] == 0


@pytest.mark.parametrize(
    "args, field",
    [
        (["--instance", "x"], "--instance"),
        (["--instance", "0", "--home", "47.3,8.5"], "--home"),
        (["--instance", "0", "--autopilot", "apm"], "--autopilot"),
        (["--instance", "0", "--response", "slow"], "--response"),
        (["--instance", "0", "--response-bias", "0.1,x,0"], "--response-bias"),
        (["--instance", "0", "--response-bias=9,0,0"], "--response-bias"),
        (["--instance", "0", "--gcs-port", "70000"], "--gcs-port"),
        (["--instance", "10", "--gcs-port", "14550"], "--gcs-port"),
        ([], "--instance"),
    ],
)
def test_bad_options_give_one_line_and_exit_2(args: list[str], field: str) -> None:
    r = subprocess.run([sys.executable, "-m", "sim_bridge", "vehicle", *args], cwd=REPO_ROOT,
                       env=cli_env(), capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0] and "Traceback" not in r.stderr


def test_port_in_use_is_one_line_exit_1(spawn) -> None:
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blocker.bind(("127.0.0.1", 14580 + 6))
    try:
        r = subprocess.run([sys.executable, "-m", "sim_bridge", "vehicle", "--instance", "6",
                            "--gcs-port", "0"], cwd=REPO_ROOT, env=cli_env(),
                           capture_output=True, text=True, timeout=30)
    finally:
        blocker.close()
    assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1
    assert "instance 6" in r.stderr


