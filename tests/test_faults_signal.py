"""SIGTERM / SIGHUP / SIGINT to a companion: hold or land first, then exit 1 (issue 11.4).

The agent with the fake link and mesh of tests/test_agent_step.py (the real agent, phase
machine and flight log), then real ``companion run`` processes for the signals themselves: a
SIGHUP before take-off exits at once with its summary; a second SIGTERM while the hold request
hangs exits at once (exit 1, summary written). The same on the real emulator:
tests/test_faults_sitl.py.
"""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion import agent as agent_mod
from companion.status import Phase
from companion.vehicle.link import LinkError
from tests.conftest import REPO_ROOT, cli_command, cli_env
from tests.test_agent_step import PAPER, Rig, mission  # noqa: F401 - the shared fixture


@pytest.fixture
def rig(mission, tmp_path):  # noqa: F811 - the fixture of test_agent_step, re-bound here
    return Rig(mission, tmp_path)


def _stop(rig: Rig, name: str = "SIGTERM") -> tuple[bool, str]:
    return asyncio.run(rig.agent._stop_on_signal(name))


def test_sigterm_in_formation_commands_hold_and_tells_the_peers(rig):
    rig.fly_to(Phase.FORMATION)
    assert rig.link.in_air
    ok, reason = _stop(rig)
    assert (ok, reason) == (False, "stopped by SIGTERM in FORMATION; vehicle in HOLD")
    assert rig.link.calls[-1] == "hold" and "land" not in rig.link.calls
    assert [s.phase for s in rig.mesh.published[-3:]] == [Phase.ABORTED] * 3
    ev = rig.events("signal")
    assert ev and ev[-1]["detail"] == ("SIGTERM: airborne in FORMATION: HOLD commanded and "
                                       "confirmed; exit")
    assert not rig.agent.state.commanding  # the shutdown does not neutralise afterwards


def test_on_signal_land_commands_land(rig):
    rig.agent.on_signal = "land"
    rig.fly_to(Phase.FORMATION)
    assert _stop(rig, "SIGHUP")[1] == "stopped by SIGHUP in FORMATION; vehicle in LAND"
    assert rig.link.calls[-1] == "land"


def test_signal_on_the_ground_commands_nothing(rig):
    rig.fly_to(Phase.ARM)
    calls = list(rig.link.calls)
    assert _stop(rig)[1] == "stopped by SIGTERM in ARM"
    assert rig.link.calls == calls
    assert "nothing commanded" in rig.events("signal")[-1]["detail"]


def test_a_refused_hold_is_retried_then_reported_within_the_bound(rig, monkeypatch):
    monkeypatch.setattr(agent_mod, "SIGNAL_ACTION_TIMEOUT_S", 1.0)
    rig.fly_to(Phase.FORMATION)
    tries = []

    async def refuse() -> None:
        tries.append(time.monotonic())
        raise LinkError("hold: refused by the autopilot")

    rig.link.hold = refuse
    t0 = time.monotonic()
    ok, reason = _stop(rig)
    assert time.monotonic() - t0 < 2.0 and len(tries) >= 2
    assert reason.startswith("stopped by SIGTERM in FORMATION; HOLD not confirmed: LinkError")
    assert "not confirmed" in rig.events("signal")[-1]["detail"]


# ---- real processes -----------------------------------------------------------------------


def _summary(path: Path) -> dict | None:
    for line in reversed(path.read_text().splitlines() if path.exists() else []):
        rec = json.loads(line)
        if rec.get("type") == "summary":
            return rec
    return None


def _wait_for(pred, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.1)
    return False


def test_sighup_before_takeoff_exits_1_with_its_summary(tmp_path):
    # no vehicle on the port: the companion waits in CONNECT (instance 31's port)
    proc = subprocess.Popen(
        cli_command("companion", "run", str(PAPER), "--agent", "1", "--mavlink",
                    "udpin://127.0.0.1:14571", "--log", str(tmp_path),
                    "--zenoh-base-port", "19070"),
        cwd=REPO_ROOT, env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    log = tmp_path / "agent_1.jsonl"
    try:
        assert _wait_for(lambda: log.exists() and "CONNECT" in log.read_text(), 30.0)
        proc.send_signal(signal.SIGHUP)
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 1, err
    s = _summary(log)
    assert s is not None and s["reason"] == "stopped by SIGHUP in CONNECT"


SCRIPT = """
import asyncio, sys
from pathlib import Path
sys.path.insert(0, {root!r})
from companion.config import load_mission
from tests.test_agent_step import PAPER, Rig

m = load_mission(PAPER)
m.phases = m.phases.model_copy(update={{"start_settle_s": 0.0}})
rig = Rig(m, Path({log_dir!r}))

async def stuck():
    await asyncio.sleep(60.0)  # a hold request on a link that never answers

rig.link.hold = stuck
sys.exit(asyncio.run(rig.agent.run()))
"""


def test_second_signal_exits_at_once_while_the_hold_hangs(tmp_path):
    script = SCRIPT.format(root=str(REPO_ROOT), log_dir=str(tmp_path))
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=REPO_ROOT, env=cli_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = tmp_path / "agent_1.jsonl"
    try:
        # nobody publishes the peers: agent 1 flies to its start and waits in READY, airborne
        assert _wait_for(lambda: log.exists() and "-> READY" in log.read_text(), 30.0)
        proc.send_signal(signal.SIGTERM)
        assert _wait_for(lambda: '"signal"' in log.read_text(), 0.5) is False  # hold pending
        time.sleep(0.5)
        assert proc.poll() is None  # still waiting for the hold (bounded by 6 s)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=5)
        dt = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 1 and dt < 2.0
    s = _summary(log)
    assert s is not None
    assert s["reason"] == "stopped by SIGTERM, then SIGTERM: exit at once in READY"
    assert "second signal SIGTERM: exit at once" in log.read_text()
