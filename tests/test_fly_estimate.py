"""`sim-bridge fly` passes the estimate options and a truth log to every emulated vehicle;
`sim-bridge swarm` writes one truth log per vehicle. Command lines are checked without
processes; one short real swarm (instances 45-46) writes the logs."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion.config import load_mission
from sim_bridge.commands.vehicle import truth_log_paths
from sitl import launcher as launcher_mod
from sitl.launcher import FlyOptions, Launcher
from tests.conftest import REPO_ROOT, cli_env, run_cli
from tests.test_sim_estimate import wait_ready
from tests.test_sim_mavlink import sigterm

MISSION = REPO_ROOT / "configs" / "paper_tetrahedron.toml"


def vehicle_commands(tmp_path: Path, monkeypatch, mission_text: str | None = None,
                     **opts) -> tuple[Launcher, list[list[str]]]:
    path = MISSION
    if mission_text is not None:
        path = tmp_path / "m.toml"
        path.write_text(mission_text)
    mission = load_mission(path)
    la = Launcher(mission, FlyOptions(mission_path=path, **opts), tmp_path)
    cmds: list[list[str]] = []
    def record(role, agent, cmd, out, err):
        cmds.append(cmd)
        return type("FakeChild", (), {"pid": -1})()

    monkeypatch.setattr(la, "_start", record)
    monkeypatch.setattr(launcher_mod, "boost_priority", lambda pid, nice: None)
    la.start_vehicles()
    return la, cmds


def opt(cmd: list[str], name: str) -> str:
    return cmd[cmd.index(name) + 1]


def test_fly_gives_every_vehicle_the_estimate_seed_and_a_truth_log(tmp_path, monkeypatch):
    la, cmds = vehicle_commands(tmp_path, monkeypatch, response="realistic")
    assert len(cmds) == len(la.ids) == 4
    for agent, cmd in zip(la.ids, cmds, strict=True):
        assert opt(cmd, "--estimate") == "auto" and opt(cmd, "--seed") == "0"
        assert opt(cmd, "--truth-log") == str(tmp_path / f"truth_{agent}.jsonl")
        assert opt(cmd, "--response") == "realistic"
    # options override the mission
    _, cmds = vehicle_commands(tmp_path, monkeypatch, estimate="none", seed=7)
    assert all(opt(c, "--estimate") == "none" and opt(c, "--seed") == "7" for c in cmds)


def test_fly_takes_estimate_and_seed_from_the_mission(tmp_path, monkeypatch):
    text = MISSION.read_text()
    assert text.count("[vehicle]") == 1
    text = text.replace("[vehicle]", '[vehicle]\nestimate = "px4_ekf2"\nseed = 42')
    la, cmds = vehicle_commands(tmp_path, monkeypatch, mission_text=text)
    assert (la.estimate, la.seed) == ("px4_ekf2", 42)
    assert all(opt(c, "--estimate") == "px4_ekf2" and opt(c, "--seed") == "42" for c in cmds)


def test_fly_swarm_mode_lists_one_truth_log_per_vehicle(tmp_path, monkeypatch):
    la, cmds = vehicle_commands(tmp_path, monkeypatch, vehicles_in_one_process=True)
    (cmd,) = cmds
    assert "swarm" in cmd
    paths = truth_log_paths(opt(cmd, "--truth-log"), list(range(4)))
    assert paths == [str(tmp_path / f"truth_{a}.jsonl") for a in la.ids]


def test_fly_bad_seed_is_one_line_exit_2(tmp_path):
    r = run_cli("sim-bridge", "fly", str(MISSION), "--seed", "1000000", "--out", str(tmp_path),
                timeout=60)
    assert r.returncode == 2 and "--seed 1000000" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_swarm_writes_a_truth_log_per_vehicle(spawn, tmp_path):
    proc = spawn("sim-bridge", "swarm", "--count", "2", "--instance-base", "45", "--gcs-port",
                 "0", "--response", "realistic", "--truth-log",
                 str(tmp_path / "truth_i{instance}.jsonl"))
    wait_ready(proc)
    time.sleep(1.5)
    assert sigterm(proc)[0] == 0
    ests = []
    for inst in (45, 46):
        lines = [json.loads(x) for x in (tmp_path / f"truth_i{inst}.jsonl").read_text()
                 .splitlines()]
        assert lines[0]["type"] == "truth_start" and lines[0]["instance"] == inst
        assert lines[0]["estimate"] == "px4_ekf2"
        assert len(lines) >= 20  # 20 Hz for more than 1.5 s
        ests.append(lines[5]["est_pos"])
    assert ests[0] != ests[1]  # each vehicle its own noise


def test_swarm_truth_log_count_mismatch_is_one_line_exit_2():
    r = subprocess.run([sys.executable, "-m", "sim_bridge", "swarm", "--count", "2",
                        "--instance-base", "45", "--gcs-port", "0", "--truth-log", "a;b;c"],
                       cwd=REPO_ROOT, env=cli_env(), capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "--truth-log: 3 paths for 2 vehicles" in r.stderr
