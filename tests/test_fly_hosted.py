"""`sim-bridge fly --companions-per-process K`: K companions in one OS process (SITL only).

Real emulated vehicles, real companions (each with its own Zenoh session and MAVLink link),
real Zenoh on loopback. Ports: emulator instances 36-39, Zenoh 19700-19749 only.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
from conftest import REPO_ROOT, cli_command, cli_env, run_cli

INSTANCE_BASE = 36
PAPER = "configs/paper_tetrahedron.toml"


def fly_args(out: Path, zenoh_port: int, *extra: str) -> list[str]:
    return [
        "fly", PAPER, "--out", str(out), "--instance-base", str(INSTANCE_BASE),
        "--zenoh-base-port", str(zenoh_port), "--no-progress", "--no-plots", *extra,
    ]  # fmt: skip


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def assert_nothing_left(out: Path) -> list[dict]:
    procs = json.loads((out / "pids.json").read_text())["processes"]
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and any(alive(p["pid"]) for p in procs):
        time.sleep(0.1)
    assert [p for p in procs if alive(p["pid"])] == []
    left = []
    for entry in os.listdir("/proc"):
        if entry.isdigit() and int(entry) != os.getpid():
            try:
                cmd = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if str(out) in cmd and alive(int(entry)):
                left.append(cmd)
    assert left == []
    return procs


def hosted_groups(procs: list[dict]) -> dict[int, list[int]]:
    """Companion process pid -> the agents it flew (from pids.json)."""
    out: dict[int, list[int]] = {}
    for p in procs:
        if p["role"] == "companion":
            out.setdefault(p["pid"], []).append(p["agent"])
    return out


@pytest.mark.slow
def test_two_companions_per_process_fly_the_paper_mission_like_one_per_process(
    tmp_path: Path,
) -> None:
    """K = 2: two processes fly the four agents to success, each agent with its own Zenoh
    session (its own listen port) and MAVLink link; the report has the same fields as K = 1."""
    hosted = tmp_path / "k2"
    res = run_cli("sim-bridge", *fly_args(hosted, 19700, "--companions-per-process", "2"),
                  timeout=400)  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    rep2 = json.loads((hosted / "report.json").read_text())
    assert rep2["success"] is True and rep2["converged"] is True, rep2["reason"]
    assert rep2["landed_disarmed"] is True and rep2["collision"] is False
    assert rep2["companions_per_process"] == 2
    for agent, fig in rep2["per_agent"].items():
        assert fig["exit_code"] == 0, agent
        assert fig["setpoints_sent"] > 0 and fig["control_rate_hz"] >= 0.6 * 50.0, (agent, fig)
    procs = assert_nothing_left(hosted)
    groups = hosted_groups(procs)
    assert sorted(groups.values()) == [[1, 2], [3, 4]]
    assert all(p["exit_code"] == 0 for p in procs if p["role"] == "companion")
    for pid, agents in groups.items():
        for agent in agents:
            log = records(hosted / f"agent_{agent}.jsonl")
            assert log[0]["type"] == "start" and log[0]["pid"] == pid  # flown in that process
            assert log[-1]["type"] == "summary" and log[-1]["ok"] is True
            # its own Zenoh session: it saw every other agent, its host mate included
            assert set(log[-1]["mesh"]) and log[-1]["mesh"].get("accepted", 0) > 0
    assert (hosted / "companion_host1.stderr").exists()

    # the same mission, one process per drone: the same report fields (its success is
    # test_fly.py's matter; here only the shape of the report is compared)
    single = tmp_path / "k1"
    res = run_cli("sim-bridge", *fly_args(single, 19710), timeout=400)
    assert res.returncode in (0, 1), res.stdout + res.stderr
    rep1 = json.loads((single / "report.json").read_text())
    assert rep1["companions_per_process"] == 1
    assert set(rep1) == set(rep2)
    assert {a: set(f) for a, f in rep1["per_agent"].items()} == {
        a: set(f) for a, f in rep2["per_agent"].items()
    }
    assert len(set(hosted_groups(assert_nothing_left(single)))) == 4  # one process per drone


@pytest.mark.slow
def test_ctrl_c_holds_every_hosted_agent(tmp_path: Path) -> None:
    """SIGINT to `sim-bridge fly` in FORMATION: the launcher sends one SIGTERM per host
    process, and every hosted agent puts its airborne vehicle in Hold (LAND if it was already
    landing) and says so: one signal event each (a second SIGTERM would exit at once)."""
    out = tmp_path / "run"
    proc = subprocess.Popen(
        cli_command("sim-bridge", *fly_args(out, 19720, "--companions-per-process", "2")),
        cwd=REPO_ROOT, env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120.0
        logs = [out / f"agent_{i}.jsonl" for i in (1, 2, 3, 4)]
        while time.monotonic() < deadline and proc.poll() is None:
            if all(p.exists() and "-> FORMATION" in p.read_text() for p in logs):
                break
            time.sleep(0.3)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, stdout + stderr
    for agent in (1, 2, 3, 4):
        log = records(out / f"agent_{agent}.jsonl")
        sig = [r for r in log if r.get("event") == "signal"]
        assert len(sig) == 1, (agent, sig)
        # Hold (the mission's on_signal), or LAND for an agent already landing
        m = re.fullmatch(r"SIGTERM: airborne in (\w+): (HOLD|LAND) commanded and confirmed; exit",
                         sig[0]["detail"])
        assert m is not None, sig
        assert m.group(2) == ("LAND" if m.group(1) == "LAND" else "HOLD"), sig
        assert log[-1]["type"] == "summary" and f"vehicle in {m.group(2)}" in log[-1]["reason"]
    assert_nothing_left(out)


def test_companions_per_process_below_one_is_a_one_line_error(tmp_path: Path) -> None:
    res = run_cli("sim-bridge", *fly_args(tmp_path / "run", 19730, "--companions-per-process",
                                          "0"), timeout=60)  # fmt: skip
    assert res.returncode == 2, res.stdout + res.stderr
    line = res.stderr.strip().splitlines()
    assert len(line) == 1 and "--companions-per-process 0" in line[0], res.stderr
    assert "Traceback" not in res.stderr


def test_host_process_bad_agent_is_a_one_line_error(tmp_path: Path) -> None:
    res = subprocess.run(
        [*cli_command("companion")[:2], "sitl.host", PAPER, "--agent", "9=udpin://127.0.0.1:1",
         "--log", str(tmp_path)],
        cwd=REPO_ROOT, env=cli_env(), capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert res.returncode == 2, res.stdout + res.stderr
    assert "Traceback" not in res.stderr and "9" in res.stderr
    assert not list(tmp_path.glob("agent_*.jsonl"))
