"""`sim-bridge fly` end to end: real emulated vehicles, real companions, real Zenoh and MAVLink.

The flights are slow (multi-process); the option and mission checks at the end are fast.
Ports: emulator instances 12-19, Zenoh 17700-17799 only.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest
from conftest import REPO_ROOT, cli_command, cli_env, run_cli

INSTANCE_BASE = 12


def fly_args(mission: str, out: Path, zenoh_port: int, *extra: str) -> list[str]:
    return [
        "fly", mission, "--out", str(out), "--instance-base", str(INSTANCE_BASE),
        "--zenoh-base-port", str(zenoh_port), "--no-progress", *extra,
    ]  # fmt: skip


def alive(pid: int) -> bool:
    """True if ``pid`` is a live (non-zombie) process."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False


def run_processes(out: Path) -> list[str]:
    """Command lines of live processes that belong to the run in ``out``: its companions (they
    carry ``--log out``) and emulated vehicles on this test's instances."""
    found = []
    vehicle_marks = [f"--instance {INSTANCE_BASE + k} " for k in range(8)]
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) == os.getpid():
            continue
        try:
            raw = Path(f"/proc/{entry}/cmdline").read_bytes()
        except OSError:
            continue
        cmd = raw.replace(b"\0", b" ").decode(errors="replace") + " "
        if not alive(int(entry)):
            continue
        if str(out) in cmd and "companion" in cmd:
            found.append(cmd)
        elif "sim_bridge vehicle" in cmd and any(m in cmd for m in vehicle_marks):
            found.append(cmd)
    return found


def assert_nothing_left(out: Path, expected_processes: int) -> dict:
    """Every process in pids.json has exited, and no process of the run shows in /proc."""
    pids = json.loads((out / "pids.json").read_text())
    procs = pids["processes"]
    assert len(procs) == expected_processes, procs
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and any(alive(p["pid"]) for p in procs):
        time.sleep(0.1)
    assert [p for p in procs if alive(p["pid"])] == []
    assert all(p["exit_code"] is not None for p in procs), procs
    assert run_processes(out) == []
    return pids


def check_success(report: dict, n_agents: int, autopilot: str, rate_hz: float) -> None:
    """What a user checks in report.json after a good flight."""
    assert report["success"] is True, report["reason"]
    assert report["agents"] == n_agents and report["autopilot"] == autopilot
    assert report["converged"] is True and report["convergence_time_s"] is not None
    assert report["volume_signs_ok"] is True
    assert report["landed_disarmed"] is True
    assert report["collision"] is False and report["min_margin_m"] > 0.0
    # within the criterion the report says it used (tolerance_ij = max(abs, rel * d_ij); the
    # exit factor is the hysteresis the formation may use while it holds); d <= 2 m here
    tol = max(report["distance_tolerance_m"], report["distance_tolerance"] * 2.0)
    assert report["max_final_distance_error_m"] <= tol * report["convergence_exit_factor"] + 1e-9
    assert report["max_final_volume_error_m3"] is not None
    for agent, fig in report["per_agent"].items():
        assert fig["exit_code"] == 0, agent
        assert fig["setpoints_sent"] > 0, agent
        # loop rate held within a sane margin on a shared 2-core machine
        assert fig["control_rate_hz"] >= 0.8 * rate_hz, (agent, fig["control_rate_hz"])
        assert fig["neighbour_age_ms_p99"] is not None and fig["neighbour_age_ms_p99"] < 250.0
        assert isinstance(fig["events"], dict)


@pytest.mark.slow
def test_paper_tetrahedron_px4_flies_to_success(tmp_path: Path) -> None:
    out = tmp_path / "run"
    res = run_cli("sim-bridge", *fly_args("configs/paper_tetrahedron.toml", out, 17700),
                  timeout=400)  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    assert "SUCCESS" in res.stdout
    report = json.loads((out / "report.json").read_text())
    check_success(report, 4, "px4", 50.0)
    assert report["mission"] == "paper-tetrahedron"
    for name in ("trajectories.png", "distance_errors.png", "volumes.png", "margin.png"):
        assert (out / name).stat().st_size > 10_000
    for agent in (1, 2, 3, 4):
        assert (out / f"agent_{agent}.jsonl").stat().st_size > 0
        assert (out / f"vehicle_{agent}.log").exists()
        assert (out / f"companion_{agent}.stderr").exists()
    assert_nothing_left(out, 8)
    # The report can be redrawn from the logs alone, with the same verdict.
    first = report
    (out / "report.json").unlink()
    (out / "margin.png").unlink()
    res = run_cli("sim-bridge", "report", str(out), timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    again = json.loads((out / "report.json").read_text())
    assert again["converged"] and again["success"] and (out / "margin.png").exists()
    assert again["min_margin_m"] == pytest.approx(first["min_margin_m"])


@pytest.mark.slow
def test_tetrahedron_4m_flies_on_the_realistic_response(tmp_path: Path) -> None:
    """Issue 9: a formation of another size on the realistic PX4 vehicle (PX4 SIH response,
    EKF2-like estimate errors, real timing): the flown command converges by the mission's
    GPS-grade criterion, and the TRUE pair margin never drops below 0.2 m."""
    out = tmp_path / "run"
    res = run_cli("sim-bridge", *fly_args("configs/tetrahedron_4m.toml", out, 17740,
                  "--response", "realistic", "--no-plots"), timeout=500)  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    report = json.loads((out / "report.json").read_text())
    check_success(report, 4, "px4", 50.0)
    assert report["response"] == "realistic" and report["margin_source"] == "truth"
    assert report["min_margin_m"] >= 0.2, report["min_margin_m"]
    assert_nothing_left(out, 8)


ARDUPILOT_MISSION = "configs/bipyramid5.toml"


@pytest.mark.slow
def test_other_mission_ardupilot_flies_to_success(tmp_path: Path) -> None:
    import tomllib

    out = tmp_path / "run"
    res = run_cli("sim-bridge", *fly_args(ARDUPILOT_MISSION, out, 17710, "--autopilot",
                  "ardupilot"), timeout=500)  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    mission = tomllib.loads((REPO_ROOT / ARDUPILOT_MISSION).read_text())
    n = len(mission["agents"])
    report = json.loads((out / "report.json").read_text())
    check_success(report, n, "ardupilot", float(mission["mission"].get("rate_hz", 50.0)))
    assert_nothing_left(out, 2 * n)


@pytest.mark.slow
def test_companion_that_cannot_start_fails_the_run_with_its_reason(tmp_path: Path) -> None:
    """Agent 1's Zenoh listen port is taken: its companion cannot open the mesh and exits;
    the run stops everything, exits non-zero, names the agent, and still writes the report."""
    out = tmp_path / "run"
    blocker = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    blocker.bind(("127.0.0.1", 17720))
    blocker.listen(1)
    try:
        t0 = time.monotonic()
        res = run_cli("sim-bridge", *fly_args("configs/paper_tetrahedron.toml", out, 17720,
                      "--timeout", "90"), timeout=200)  # fmt: skip
        took = time.monotonic() - t0
    finally:
        blocker.close()
    assert res.returncode == 1, res.stdout + res.stderr
    last = res.stderr.strip().splitlines()[-1]
    assert last.startswith("sim-bridge fly: agent 1: companion exited"), res.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["success"] is False and report["reason"] in last
    assert report["per_agent"]["1"]["exit_code"] not in (0, None)
    assert took < 80.0  # failed fast, not by the run's timeout
    assert_nothing_left(out, 8)


@pytest.mark.slow
def test_ctrl_c_stops_everything(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = subprocess.Popen(
        cli_command("sim-bridge", *fly_args("configs/paper_tetrahedron.toml", out, 17730)),
        cwd=REPO_ROOT, env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        # Wait until the companions fly (state lines in every flight log), then Ctrl-C.
        deadline = time.monotonic() + 90.0
        logs = [out / f"agent_{i}.jsonl" for i in (1, 2, 3, 4)]
        while time.monotonic() < deadline and proc.poll() is None:
            if all(p.exists() and '"type":"state"' in p.read_text() for p in logs):
                break
            time.sleep(0.5)
        assert proc.poll() is None, proc.communicate()
        pids = json.loads((out / "pids.json").read_text())["processes"]
        assert len(pids) == 8 and all(alive(p["pid"]) for p in pids)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, stdout + stderr
    assert "interrupted by SIGINT" in stderr
    report = json.loads((out / "report.json").read_text())
    assert report["success"] is False and report["reason"] == "interrupted by SIGINT"
    assert_nothing_left(out, 8)


# ------------------------------------------------------------------ fast: input checks, homes


def test_bad_mission_file_is_one_line_and_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[mission]\nname = "x"\nrate_hz = "fast"\n')
    res = run_cli("sim-bridge", "fly", str(bad), "--out", str(tmp_path / "run"), timeout=60)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and str(bad) in lines[0] and "Traceback" not in res.stderr
    assert not (tmp_path / "run").exists()  # nothing started
    res = run_cli("sim-bridge", "fly", str(tmp_path / "missing.toml"), timeout=60)
    assert res.returncode == 2 and "missing.toml" in res.stderr


def test_instance_range_is_checked(tmp_path: Path) -> None:
    # instances 0..254 exist (sim_bridge.ports); 4 agents from 252 would need 252..255
    res = run_cli("sim-bridge", "fly", "configs/paper_tetrahedron.toml", "--instance-base", "252",
                  "--out", str(tmp_path / "run"), timeout=60)  # fmt: skip
    assert res.returncode == 2 and "--instance-base 252" in res.stderr, res.stderr


def test_vehicle_homes_are_the_spawn_points_about_the_origin() -> None:
    from companion.config import load_mission
    from companion.vehicle.frames import geodetic_to_enu
    from sitl.launcher import default_timeout_s, vehicle_homes

    m = load_mission(REPO_ROOT / "configs/paper_tetrahedron.toml")
    homes = vehicle_homes(m)
    assert len(homes) == len(m.agents)
    for (lat, lon, alt), agent in zip(homes, m.agents, strict=True):
        back = geodetic_to_enu(lat, lon, alt, m.mission.origin)
        assert back == pytest.approx(agent.spawn, abs=1e-3)
    p = m.phases
    assert default_timeout_s(m) > m.mission.duration_s + p.hold_s + p.land_timeout_s
