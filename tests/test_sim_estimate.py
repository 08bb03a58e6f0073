"""The emulator reports (and flies on) truth + estimate error; its ground-truth log.

In-process checks use EmulatedVehicle directly (it binds the UDP ports of instances 45-49, no
GCS link); one test runs the real `sim-bridge vehicle` CLI with a pymavlink client.
"""

from __future__ import annotations

import json
import math
import select
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from companion.config import parse_mission
from companion.errors import UserError
from sim_bridge.ports import api_target_port
from sim_bridge.vehicle import EmulatedVehicle
from tests.conftest import REPO_ROOT, cli_env
from tests.test_config import MINIMAL
from tests.test_sim_mavlink import sigterm

DT = 0.004  # the emulator's default tick (250 Hz)


def hover(v: EmulatedVehicle, seconds: float, settle_s: float = 15.0):
    """Arm, take off (PX4 TAKEOFF / ArduCopter GUIDED takeoff), hold; sample at 50 Hz after
    ``settle_s``: returns (truth (K, 6), estimate (K, 6)) ENU pos+vel, and the final mode."""
    t = 0.0
    ap = v.autopilot
    for _ in range(int(10.0 / DT)):  # boot until the autopilot is armable (bounded)
        v.tick(t, DT)
        t += DT
        if ap.arm(t).ok:
            break
    assert ap.armed
    if ap.flavour == "ardupilot":
        assert ap.set_mode(t, 1, 4).ok  # GUIDED
    assert ap.takeoff(t, math.nan if ap.flavour == "px4" else 3.0).ok
    truth, est = [], []
    t_takeoff = t
    for k in range(int((settle_s + seconds) / DT)):
        v.tick(t, DT)
        t += DT
        if t > t_takeoff + settle_s and k % 5 == 0:
            truth.append(np.concatenate(v.true_enu()))
            est.append(np.concatenate(v.estimate_enu()))
    return np.array(truth), np.array(est), ap.mode


def test_ideal_response_reports_the_truth_exactly() -> None:
    v = EmulatedVehicle(45, "px4", response="ideal", gcs_port=0)
    try:
        assert v.estimate_params.name == "none"
        truth, est, mode = hover(v, 5.0, settle_s=8.0)
        assert mode == "HOLD"
        np.testing.assert_array_equal(truth, est)
        k = v.kinematics()
        (x, y, z), (vx, vy, vz) = v.true_enu()
        assert k.pos_ned_m == (y, x, -z) and k.vel_ned_mps == (vy, vx, -vz)
        assert np.ptp(truth[:, :3], axis=0).max() < 1e-4  # perfectly still hover
    finally:
        v.close()


def test_realistic_px4_hover_wanders_on_its_ekf() -> None:
    v = EmulatedVehicle(45, "px4", response="realistic", gcs_port=0, seed=1)
    try:
        assert v.estimate_params.name == "px4_ekf2"
        truth, est, mode = hover(v, 30.0)
        assert mode == "HOLD"
        err = est - truth
        # telemetry (what a companion reads) is not the truth: position error 0.1-0.25 m class
        pos_std = err[:, :2].std(axis=0)
        assert np.all((pos_std > 0.08) & (pos_std < 0.35)), pos_std
        assert 0.15 < abs(err[:, 2].mean()) < 0.45  # the vertical offset
        # REAL_SITL.md: in HOLD the estimated velocity wanders 0.1-0.3 m/s
        wander = np.sqrt(np.mean(est[:, 3:5] ** 2, axis=0))
        assert np.all((wander > 0.08) & (wander < 0.38)), wander
        # the autopilot holds its ESTIMATE, so the true vehicle moves
        assert truth[:, :2].std(axis=0).min() > 0.05
        assert np.sqrt(np.mean(truth[:, 3:5] ** 2)) > 0.05
        # the kinematics the endpoint sends are the estimate (NED)
        k = v.kinematics()
        (x, y, z), (vx, vy, vz) = v.estimate_enu()
        np.testing.assert_allclose(k.pos_ned_m, (y, x, -z))
        np.testing.assert_allclose(k.vel_ned_mps, (vy, vx, -vz))
    finally:
        v.close()


def test_realistic_ardupilot_estimate_is_small() -> None:
    v = EmulatedVehicle(46, "ardupilot", response="realistic", gcs_port=0)
    try:
        assert v.estimate_params.name == "ardupilot_ekf3"
        truth, est, _ = hover(v, 20.0)
        err = est - truth
        assert 0.005 < err[:, :2].std(axis=0).max() < 0.05
        assert np.sqrt(np.mean(est[:, 3:5] ** 2)) < 0.06
    finally:
        v.close()


def test_estimate_is_seeded_per_vehicle() -> None:
    def errors(instance: int, seed: int, estimate: str = "px4_ekf2") -> np.ndarray:
        v = EmulatedVehicle(instance, "px4", response="ideal", gcs_port=0, estimate=estimate,
                            seed=seed)
        try:
            out = []
            for k in range(200):
                v.tick(k * DT, DT)
                out.append(np.concatenate(v.estimate_enu()))
            return np.array(out)
        finally:
            v.close()

    a, b = errors(47, 3), errors(47, 3)
    np.testing.assert_array_equal(a, b)  # reproducible
    assert not np.allclose(a, errors(47, 4))  # seed matters
    assert not np.allclose(a, errors(48, 3))  # each instance its own noise
    assert np.any(a != 0.0)  # explicit px4_ekf2 applies with the ideal response too


def test_truth_log_in_process(tmp_path: Path) -> None:
    path = tmp_path / "truth.jsonl"
    home = (47.4, 8.5, 500.0)
    v = EmulatedVehicle(45, "px4", home, response="realistic", gcs_port=0, seed=2,
                        truth_log=path)
    try:
        for k in range(int(2.0 / DT)):
            v.tick(k * DT, DT)
            v.service((k + 1) * DT)
    finally:
        v.close()
    lines = [json.loads(x) for x in path.read_text().splitlines()]
    head, rows = lines[0], lines[1:]
    assert head["type"] == "truth_start" and head["home"] == list(home)
    assert head["estimate"] == "px4_ekf2" and head["frame"] == "ENU m from home"
    assert 38 <= len(rows) <= 42  # 20 Hz over 2 s
    sim_t = [r["sim_t"] for r in rows]
    assert np.allclose(np.diff(sim_t), 0.05, atol=DT + 1e-9)
    # on the ground: truth at home, the estimate is off
    assert all(r["pos"] == [0.0, 0.0, 0.0] for r in rows)
    assert all(abs(r["est_pos"][2]) > 0.1 for r in rows)


def test_truth_log_unwritable_is_one_line_exit_2(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "sim_bridge", "vehicle", "--instance", "45",
                        "--gcs-port", "0", "--truth-log", str(tmp_path / "no" / "t.jsonl")],
                       cwd=REPO_ROOT, env=cli_env(), capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "--truth-log" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize(
    "args, field",
    [
        (["vehicle", "--instance", "45", "--estimate", "ekf"], "--estimate"),
        (["vehicle", "--instance", "45", "--seed", "x"], "--seed"),
        (["vehicle", "--instance", "45", "--seed", "-1"], "--seed"),
        (["swarm", "--count", "2", "--instance-base", "45", "--truth-log", "a.jsonl"],
         "--truth-log"),
    ],
)
def test_bad_estimate_options_give_one_line_and_exit_2(args: list[str], field: str) -> None:
    r = subprocess.run([sys.executable, "-m", "sim_bridge", *args, "--gcs-port", "0"],
                       cwd=REPO_ROOT, env=cli_env(), capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0] and "Traceback" not in r.stderr


def test_mission_vehicle_estimate_and_seed_fields() -> None:
    m = parse_mission(MINIMAL, "m.toml")
    assert m.vehicle.estimate == "auto" and m.vehicle.seed == 0
    m = parse_mission(MINIMAL + '\n[vehicle]\nestimate = "ardupilot_ekf3"\nseed = 12\n', "m.toml")
    assert m.vehicle.estimate == "ardupilot_ekf3" and m.vehicle.seed == 12
    for extra, want in [
        ('estimate = "ekf"', "m.toml: vehicle.estimate: 'ekf' is not allowed; use 'auto', "
         "'none', 'px4_ekf2' or 'ardupilot_ekf3'"),
        ("seed = -1", "m.toml: vehicle.seed: -1 is out of range; use 0 <= seed <= 999999"),
        ("seed = 1.5", "m.toml: vehicle.seed: expected an integer"),
    ]:
        with pytest.raises(UserError) as exc:
            parse_mission(MINIMAL + f"\n[vehicle]\n{extra}\n", "m.toml")
        assert str(exc.value).startswith(want) and "\n" not in str(exc.value)


def wait_ready(proc: subprocess.Popen, timeout_s: float = 30.0) -> str:
    """The vehicle's "ready" line (bounded; on timeout the vehicle is killed, then reported)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        r, _, _ = select.select([proc.stdout], [], [], 0.2)
        if r:
            line = proc.stdout.readline()
            if "ready" in line:
                return line
            if line == "" and proc.poll() is not None:
                break
    proc.kill()
    _, err = proc.communicate(timeout=10)
    raise AssertionError(f"vehicle not ready: rc={proc.returncode} err={err[:500]}")


def _positions(m: mavutil.mavfile, seconds: float) -> np.ndarray:
    out = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        msg = m.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.2)
        if msg is not None:
            out.append((msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.time_boot_ms / 1e3))
    return np.array(out)


@pytest.mark.slow
def test_cli_telemetry_carries_the_error_only_when_realistic(spawn, tmp_path: Path) -> None:
    """Two real emulators over UDP (pymavlink): realistic reports truth + EKF error, ideal the
    truth; the realistic one writes its truth log."""
    truth_path = tmp_path / "truth_46.jsonl"
    # fast timing: position from the first tick (the real timing's estimator warm-up is
    # tested with the timing)
    real = spawn("sim-bridge", "vehicle", "--instance", "46", "--gcs-port", "0",
                 "--response", "realistic", "--seed", "5", "--truth-log", str(truth_path),
                 "--timing", "fast")
    ideal = spawn("sim-bridge", "vehicle", "--instance", "47", "--gcs-port", "0",
                  "--timing", "fast")
    assert "estimate auto" in wait_ready(real)
    wait_ready(ideal)
    links = {}
    try:
        for inst in (46, 47):
            m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{api_target_port(inst)}",
                                           source_system=255, source_component=190)
            assert m.wait_heartbeat(timeout=5) is not None
            links[inst] = m
        got = {inst: _positions(m, 2.0) for inst, m in links.items()}
    finally:
        for m in links.values():
            m.close()
    assert sigterm(real)[0] == 0 and sigterm(ideal)[0] == 0
    r, i = got[46], got[47]
    assert len(r) > 50 and len(i) > 50  # 50 Hz stream
    # disarmed on the ground: ideal reports exactly home and zero velocity
    assert np.all(i[:, :6] == 0.0)
    # realistic: noise on every axis, a vertical offset, velocity error of the EKF class
    assert np.all(r[:, :2].std(axis=0) > 0.03)
    assert abs(r[:, 2].mean()) > 0.05  # 0.2-0.4 m offset + the correlated part over 2 s
    assert 0.05 < np.sqrt(np.mean(r[:, 3:5] ** 2)) < 0.6
    lines = [json.loads(x) for x in truth_path.read_text().splitlines()]
    assert lines[0]["type"] == "truth_start" and lines[0]["instance"] == 46
    rows = lines[1:]
    assert len(rows) >= 30  # 20 Hz while the vehicle ran (> 2 s)
    assert all(row["pos"] == [0.0, 0.0, 0.0] for row in rows)  # truth: on the ground at home
    # what it logged as its estimate is what it sent at that moment (LOCAL_POSITION_NED is
    # NED: x north = ENU y, z = -up); time_boot_ms counts from the endpoint's first
    # activity, a few ticks after the vehicle clock's 0
    matched = 0
    overlap = [row for row in rows if r[0, 6] + 0.1 < row["sim_t"] < r[-1, 6] - 0.1]
    for row in overlap:
        near = r[np.abs(r[:, 6] - row["sim_t"]) < 0.05]
        e, n, u = row["est_pos"]
        if np.any(np.all(np.abs(near[:, :3] - (n, e, -u)) < 2e-3, axis=1)):
            matched += 1
    assert len(overlap) >= 30 and matched >= 0.9 * len(overlap)
