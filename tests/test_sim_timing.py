"""Timing and protocol of the emulator like the real autopilots (REAL_SITL.md section 2).

In-process checks of the mechanisms (estimator warm-up, take-off and landing profiles, land
detectors, float32 PX4 home) and wire checks against the real emulator process over UDP with
MAVSDK and pymavlink (instances 50-59). The wire flights use ``benchmarks/bench_timing.py``'s
probe, the one that fills docs/benchmarks.md.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from benchmarks.bench_timing import probe, start_vehicle, stop
from companion.errors import UserError
from sim_bridge.flavours.ardupilot import AP_WARMUP
from sim_bridge.flavours.px4 import PX4_WARMUP
from sim_bridge.ports import api_target_port
from sim_bridge.vehicle import EmulatedVehicle, resolve_timing

DT = 1.0 / 250.0
# This file's emulator instances are BASE..BASE+9 (the range assigned to this work). Note that
# instance I >= 40 binds 16500+I and sends to 15500+I (sim_bridge.ports).
BASE = 50


class Sim:
    """One emulated vehicle stepped in process (no wall clock), ports of instance ``inst``."""

    def __init__(self, inst: int, autopilot: str, timing: str, **kw) -> None:
        self.v = EmulatedVehicle(inst, autopilot, gcs_port=0, timing=timing, **kw)
        self.a = self.v.autopilot
        self.t = 0.0

    def run_until(self, cond, limit_s: float) -> float:
        t0 = self.t
        while not cond():
            assert self.t - t0 < limit_s, "condition not reached"
            self.v.tick(self.t, DT)
            self.t += DT
        return self.t - t0

    def height(self) -> float:
        return -float(self.v.state_ned().pos_ned_m[2])

    def healthy(self) -> bool:
        h = self.a.health()
        return h.position and h.armable

    def takeoff(self, alt: float = 5.0) -> float:
        """Arm and take off to ``alt``; seconds from the command to 4 m."""
        self.run_until(self.healthy, 60.0)
        assert self.a.arm(self.t).ok
        if self.a.flavour == "ardupilot":
            assert self.a.set_mode(self.t, 1, 4).ok
            assert self.a.takeoff(self.t, alt).ok
        else:
            assert self.a.takeoff(self.t, 488.0 + alt).ok
        return self.run_until(lambda: self.height() >= 4.0, 20.0)

    def close(self) -> None:
        self.v.close()


# ------------------------------------------------------------------ in process: mechanisms


def test_resolve_timing() -> None:
    assert resolve_timing("auto", "ideal") == "fast"
    for response in ("realistic", "px4_sih", "arducopter"):
        assert resolve_timing("auto", response) == "real"
    assert resolve_timing("fast", "realistic") == "fast"
    assert resolve_timing("real", "ideal") == "real"
    with pytest.raises(ValueError, match="auto, real or fast"):
        resolve_timing("slow", "ideal")


def test_warmup_stages_ordered_as_measured() -> None:
    """PX4 healthy at ~4 s; ArduCopter armable (~23 s) well before its position (~41 s)."""
    px4_ready = min(s.at_s for s in PX4_WARMUP if s.position and s.armable)
    assert 3.5 <= px4_ready <= 5.5
    ap_armable = min(s.at_s for s in AP_WARMUP if s.armable)
    ap_position = min(s.at_s for s in AP_WARMUP if s.position)
    assert 21.0 <= ap_armable <= 24.0 and 39.0 <= ap_position <= 42.0
    times = [s.at_s for s in AP_WARMUP]
    assert times == sorted(times)


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_arming_refused_until_armable(autopilot: str) -> None:
    s = Sim(BASE + 0, autopilot, "real")
    try:
        s.run_until(lambda: s.t > 1.0, 2.0)
        r = s.a.arm(s.t)
        assert not r.ok and r.text  # says why
        s.run_until(lambda: s.a.health().armable, 30.0)
        assert s.a.arm(s.t).ok
    finally:
        s.close()


def test_fast_timing_is_ready_at_once() -> None:
    s = Sim(BASE + 0, "ardupilot", "fast")
    try:
        assert s.run_until(s.healthy, 1.0) < 0.01
    finally:
        s.close()


def test_px4_takeoff_profile_real_and_its_parameters() -> None:
    """TAKEOFF to 5 m crosses 4 m in 7.2-8.0 s on PX4 SIH (within 10 %), then HOLD; the time
    comes from COM_SPOOLUP_TIME, MPC_TKO_RAMP_T and MPC_TKO_SPEED (halving the ramp and
    doubling the speed shortens it)."""
    s = Sim(BASE + 0, "px4", "real")
    try:
        t4 = s.takeoff()
        assert 0.9 * 7.2 <= t4 <= 1.1 * 8.0, t4
        assert s.a.mode == "TAKEOFF"
        s.run_until(lambda: s.a.mode == "HOLD", 5.0)
    finally:
        s.close()
    s = Sim(BASE + 1, "px4", "real")
    try:
        s.v.params.set("MPC_TKO_SPEED", 3.0)
        s.v.params.set("MPC_TKO_RAMP_T", 1.5)
        assert s.takeoff() < 0.8 * t4
    finally:
        s.close()
    s = Sim(BASE + 2, "px4", "fast")
    try:
        assert s.takeoff() < 0.6 * t4  # fast keeps the old, quicker take-off
    finally:
        s.close()


def test_ardupilot_takeoff_profile_real() -> None:
    """GUIDED take-off to 5 m crosses 4 m in ~6.1 s on ArduCopter (within 12 %), stays GUIDED."""
    s = Sim(BASE + 0, "ardupilot", "real")
    try:
        t4 = s.takeoff()
        assert 0.88 * 6.1 <= t4 <= 1.12 * 6.1, t4
        assert s.a.mode == "GUIDED"
    finally:
        s.close()


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_landing_detector_and_disarm_delay(autopilot: str) -> None:
    """Touchdown -> landed: PX4 LNDMC_TRIG_TIME x 5/3, ArduCopter 1 s; landed -> disarmed:
    PX4 COM_DISARM_LAND (2 s), ArduCopter MOT_SPOOL_TIME (0.5 s) in LAND; the descent has
    PX4's final crawl (MPC_LAND_CRWL below MPC_LAND_ALT3)."""
    s = Sim(BASE + 0, autopilot, "real")
    try:
        s.takeoff()
        s.run_until(lambda: abs(s.v.state_ned().vel_ned_mps[2]) < 0.05 and s.height() > 4.5,
                    15.0)
        assert s.a.land(s.t).ok
        t_land = s.t
        if autopilot == "px4":
            s.run_until(lambda: s.height() < 0.6, 20.0)
            assert s.v.state_ned().vel_ned_mps[2] == pytest.approx(0.3, abs=0.05)
        s.run_until(lambda: s.v.state_ned().on_ground, 30.0)
        contact = s.t - t_land
        landed = s.run_until(lambda: s.a.landed_state() == 1, 5.0)
        disarmed = s.run_until(lambda: not s.a.armed, 5.0)
        if autopilot == "px4":
            assert landed == pytest.approx(5.0 / 3.0, abs=0.05)
            assert disarmed == pytest.approx(2.0, abs=0.02)
            assert 9.0 <= contact + landed <= 18.0
        else:
            assert landed == pytest.approx(1.0, abs=0.02)
            assert disarmed == pytest.approx(0.5, abs=0.02)
            assert contact == pytest.approx(5.0 / 0.5, rel=0.1)  # LAND_SPEED 50 cm/s
    finally:
        s.close()


def test_px4_home_is_float32_with_real_timing() -> None:
    """PX4 keeps its home in float32 SIH_LOC_LAT0/LON0: ~0.4 m steps in latitude."""
    lat, lon = 47.3977421234, 8.5455941234
    real = EmulatedVehicle(BASE + 0, "px4", home=(lat, lon, 488.0), gcs_port=0, timing="real")
    fast = EmulatedVehicle(BASE + 1, "px4", home=(lat, lon, 488.0), gcs_port=0, timing="fast")
    ardu = EmulatedVehicle(BASE + 2, "ardupilot", home=(lat, lon, 488.0), gcs_port=0, timing="real")
    try:
        h = real.endpoint.home
        assert h[0] == float(np.float32(lat)) and h[1] == float(np.float32(lon))
        err_m = abs(h[0] - lat) * 111_200.0
        assert 0.0 < err_m <= 0.22  # half of the 0.42 m float32 step at 47 deg
        assert real.params.get("SIH_LOC_LAT0") == pytest.approx(lat)
        assert fast.endpoint.home[:2] == (lat, lon)
        assert ardu.endpoint.home[:2] == (lat, lon)
    finally:
        for v in (real, fast, ardu):
            v.close()


# ------------------------------------------------------------------ over the wire


def _pm(instance: int) -> mavutil.mavfile:
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{api_target_port(instance)}",
                                   source_system=255, source_component=190)
    assert m.wait_heartbeat(timeout=5) is not None
    return m


def _armed_heartbeat_timing(instance: int, autopilot: str, timing: str) -> tuple[float, float]:
    """(ACK -> first armed HEARTBEAT, interval from the previous HEARTBEAT) in seconds."""
    proc = start_vehicle(instance, autopilot, timing)
    try:
        m = _pm(instance)
        deadline = time.monotonic() + 50.0
        while True:  # wait until armable (SYS_STATUS PREARM_CHECK health)
            assert time.monotonic() < deadline, "never armable"
            st = m.recv_match(type="SYS_STATUS", blocking=True, timeout=6.0)
            if st is not None and st.onboard_control_sensors_health & (1 << 28):
                break
        last_hb = None
        while m.recv_match(blocking=False) is not None:
            pass
        hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=2.0)
        last_hb = time.monotonic()
        assert hb is not None
        m.mav.command_long_send(m.target_system, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        t_ack = None
        while time.monotonic() - last_hb < 5.0:
            msg = m.recv_match(type=["COMMAND_ACK", "HEARTBEAT"], blocking=True, timeout=2.0)
            if msg is None:
                continue
            now = time.monotonic()
            if msg.get_type() == "COMMAND_ACK" and msg.command == 400:
                assert msg.result == 0
                t_ack = now
            elif msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
                if msg.base_mode & 128:
                    assert t_ack is not None
                    return now - t_ack, now - last_hb
                last_hb = now
        raise AssertionError("no armed HEARTBEAT")
    finally:
        stop(proc)


@pytest.mark.slow
def test_px4_armed_flag_rides_the_1hz_heartbeat() -> None:
    """Real PX4: the armed flag shows 0-1 s after the ACK, on the HEARTBEAT's own 1 Hz
    schedule (not an extra HEARTBEAT); fast timing sends it at once."""
    delay, interval = _armed_heartbeat_timing(BASE + 3, "px4", "real")
    assert 0.0 <= delay <= 1.1 and 0.85 <= interval <= 1.15, (delay, interval)
    delay, interval = _armed_heartbeat_timing(BASE + 4, "px4", "fast")
    assert delay < 0.1 and interval < 0.95, (delay, interval)


@pytest.mark.slow
def test_px4_real_flight_over_mavsdk() -> None:
    """MAVSDK sees PX4 SIH's timing: healthy 4-6 s after start, armed 0-1 s after the ACK,
    take-off to 4 m in 7.2-8.0 s (+-10 %) then HOLD, LAND seen within 1 s, disarmed 2 s after
    on-ground (COM_DISARM_LAND + the 1 Hz HEARTBEAT), no STATUSTEXT, imu/health/raw_imu accepted."""
    r = probe("px4", "real", BASE + 5)
    # from the first HEARTBEAT (process start-up cost excluded: it depends on the machine load)
    assert 3.5 <= r.healthy_s - r.connect_s <= 5.5, r
    assert 0.0 <= r.armed_seen_s <= 1.1, r
    assert 0.9 * 7.2 <= r.takeoff_4m_s <= 1.1 * 8.0, r
    assert r.mode_after_takeoff == "HOLD"
    assert r.land_mode_seen_s <= 1.1
    assert 9.0 <= r.on_ground_s <= 18.0, r
    assert 1.9 <= r.disarm_after_s <= 3.2, r
    assert r.statustexts == 0, r.texts
    assert all(r.rates[k] == "ACCEPTED" for k in ("imu", "health", "raw_imu")), r.rates


@pytest.mark.slow
def test_ardupilot_real_flight_over_mavsdk() -> None:
    """MAVSDK sees ArduCopter SITL's timing: armable at ~23 s, position (so healthy) only at
    ~41 s, take-off to 4 m in ~6.1 s staying GUIDED (MAVSDK: OFFBOARD), LAND seen at once,
    disarmed ~1 s after on-ground, many STATUSTEXTs (24 measured), rates accepted."""
    r = probe("ardupilot", "real", BASE + 6)
    assert 21.0 <= r.armable_s - r.connect_s <= 25.0, r
    assert 39.0 <= r.healthy_s - r.connect_s <= 44.0, r
    assert r.local_ok_s - r.connect_s >= 39.0, r  # no position before the EKF origin is set
    assert 0.0 <= r.armed_seen_s <= 1.1, r
    assert 0.85 * 6.1 <= r.takeoff_4m_s <= 1.15 * 6.1, r
    assert r.mode_after_takeoff == "OFFBOARD"
    assert r.land_mode_seen_s <= 0.1, r
    assert 9.0 <= r.on_ground_s <= 18.0, r
    assert 0.4 <= r.disarm_after_s <= 1.6, r
    assert 15 <= r.statustexts <= 30, r.texts
    assert any("EKF3" in t for t in r.texts)
    assert all(r.rates[k] == "ACCEPTED" for k in ("imu", "health", "raw_imu")), r.rates


@pytest.mark.slow
@pytest.mark.parametrize(("autopilot", "inst"), [("px4", BASE + 7), ("ardupilot", BASE + 8)])
def test_fast_timing_healthy_in_about_a_second(autopilot: str, inst: int) -> None:
    r = probe(autopilot, "fast", inst, fly=False)
    assert r.healthy_s - r.connect_s <= 1.0, r
    assert all(r.rates[k] == "ACCEPTED" for k in ("imu", "health", "raw_imu")), r.rates


# ------------------------------------------------------------------ options


def test_vehicle_cli_rejects_unknown_timing(spawn) -> None:
    proc = spawn("sim-bridge", "vehicle", "--instance", str(BASE + 9), "--timing", "slow")
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 2
    assert err.strip().count("\n") == 0 and "--timing" in err and "auto, real or fast" in err
    assert "Traceback" not in err


def test_mission_timing_field() -> None:
    from companion.config import parse_mission

    base = _paper_text()
    m = parse_mission(base)
    assert m.vehicle.timing == "auto" and m.phases.healthy_timeout_s == 60.0
    m = parse_mission(base.replace('response = "ideal"', 'response = "ideal"\ntiming = "real"'))
    assert m.vehicle.timing == "real"
    with pytest.raises(UserError) as exc:
        parse_mission(base.replace('response = "ideal"', 'response = "ideal"\ntiming = "slow"'),
                      "m.toml")
    msg = str(exc.value)
    assert "\n" not in msg and "vehicle.timing" in msg and "'fast'" in msg


def _paper_text() -> str:
    return (Path(__file__).resolve().parent.parent / "configs" / "paper_tetrahedron.toml"
            ).read_text()


def test_default_run_bound_covers_ardupilot_start() -> None:
    """`sim-bridge fly`'s default whole-run bound covers the default 60 s healthy timeout (a
    real ArduCopter's 41 s EKF start-up) besides the formation phases."""
    from companion.config import load_mission
    from sitl.launcher import default_timeout_s

    m = load_mission("configs/paper_tetrahedron.toml")
    assert default_timeout_s(m) >= 41.0 + m.mission.duration_s + m.phases.hold_s
    assert m.phases.healthy_timeout_s >= 41.0 + 10.0
    assert not math.isnan(default_timeout_s(m))


@pytest.mark.slow
def test_fly_paper_tetrahedron_ardupilot_real_timing(tmp_path, monkeypatch) -> None:
    """`sim-bridge fly` of the paper mission on ArduCopter with real timing (41 s EKF start-up,
    real take-off/landing) succeeds with the default phase timeouts (~80 s wall). Instances
    BASE..BASE+3 (the launcher's 0..39 rule is lifted for this test's private range only)."""
    from sitl import launcher

    monkeypatch.setattr(launcher, "MAX_INSTANCE", max(launcher.MAX_INSTANCE, BASE + 9))
    res = launcher.fly(launcher.FlyOptions(
        mission_path=Path("configs/paper_tetrahedron.toml"), out_dir=tmp_path / "run",
        autopilot="ardupilot", response="ideal", timing="real", instance_base=BASE,
        zenoh_base_port=18200, progress="off", plots=False), echo=lambda s: None)
    rep = res.report
    assert res.exit_code == 0 and rep["success"], rep.get("reason")
    assert rep["timing"] == "real"
    events = [json.loads(x) for x in (tmp_path / "run" / "agent_1.jsonl").read_text().splitlines()]
    phases = {e["detail"].split(":")[0]: e["t"] for e in events if e.get("event") == "phase"}
    t_connect = phases["CONNECT -> WAIT_HEALTHY"]
    # the companion really waited for the emulated EKF (armable at 23 s, position at 41 s)
    assert phases["WAIT_HEALTHY -> ARM"] - t_connect > 25.0
