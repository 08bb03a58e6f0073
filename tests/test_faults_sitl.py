"""Faults in a real multi-process flight (issue 11.4): `sim-bridge fly` of the paper mission
(4 `sim_bridge vehicle` processes on instances 30-33, 4 `companion run`, Zenoh on loopback
19060-19063, MAVSDK), one fault injected by PID from the run directory's ``pids.json``:

- SIGTERM to a companion in the formation phase: its vehicle ends in HOLD (or, with
  ``[phases] on_signal = "land"``, lands and disarms); its flight log has the ``signal`` event
  and its summary line; the others land;
- SIGKILL of a vehicle process mid-formation: every other agent lands and disarms (truth logs),
  no collision, `fly` exits 1 naming that vehicle;
- SIGSTOP of a companion in flight: its vehicle lands and disarms by itself (the offboard-loss
  parameters `fly` sets), the others hold and land (their neighbour is lost).

"Landed and disarmed" is read from the emulator's truth logs (``armed``, ``landed``), never from
the companions. One flight at a time (CPU-heavy).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from tests.conftest import REPO_ROOT, cli_command, cli_env

pytestmark = pytest.mark.slow

PAPER = REPO_ROOT / "configs" / "paper_tetrahedron.toml"
INSTANCE_BASE = 30
ZENOH_PORT = 19060
IDS = (1, 2, 3, 4)
FLY_TIMEOUT_S = 150.0


def write_mission(tmp_path: Path, autopilot: str = "px4", on_signal: str | None = None) -> Path:
    """The paper mission with bounded timeouts and a long hold (the formation phase lasts)."""
    text = PAPER.read_text()
    text = text.replace("hold_s = 5.0", "hold_s = 20.0")
    text = text.replace(
        "[phases]\n",
        "[phases]\nconnect_timeout_s = 15.0\nhealthy_timeout_s = 15.0\n"
        "takeoff_timeout_s = 25.0\nbarrier_timeout_s = 25.0\nland_timeout_s = 40.0\n"
        + (f'on_signal = "{on_signal}"\n' if on_signal else ""),
    )
    text = text.replace('autopilot = "px4"', f'autopilot = "{autopilot}"')
    path = tmp_path / "mission.toml"
    path.write_text(text)
    return path


def records(path: Path) -> list[dict]:
    """The JSON lines of a log written by a live process (a torn last line is skipped)."""
    out = []
    try:
        lines = path.read_text().splitlines()
    except OSError:
        return out
    for line in lines:
        try:
            out.append(json.loads(line))
        except ValueError:
            continue
    return out


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False


class Flight:
    """One `sim-bridge fly` run in the background."""

    def __init__(self, tmp_path: Path, mission: Path) -> None:
        self.out = tmp_path / "run"
        self.proc = subprocess.Popen(
            cli_command(
                "sim-bridge", "fly", str(mission), "--out", str(self.out),
                "--instance-base", str(INSTANCE_BASE), "--zenoh-base-port", str(ZENOH_PORT),
                "--no-progress", "--no-plots", "--timeout", str(FLY_TIMEOUT_S),
            ),
            cwd=REPO_ROOT, env=cli_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        self.stdout = self.stderr = ""

    def pid(self, role: str, agent: int) -> int:
        procs = json.loads((self.out / "pids.json").read_text())["processes"]
        return next(int(p["pid"]) for p in procs if p["role"] == role and p["agent"] == agent)

    def flight_log(self, agent: int) -> list[dict]:
        return records(self.out / f"agent_{agent}.jsonl")

    def truth(self, agent: int) -> list[dict]:
        return [r for r in records(self.out / f"truth_{agent}.jsonl") if r.get("type") == "truth"]

    def wait_phase(self, agent: int, phase: str, timeout_s: float = 90.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, self.finish()
            if any(r.get("event") == "phase" and str(r.get("detail", "")).endswith(f"-> {phase}")
                   for r in self.flight_log(agent)):
                return
            time.sleep(0.3)
        raise AssertionError(f"agent {agent} never reached {phase}")

    def finish(self, timeout_s: float = FLY_TIMEOUT_S + 60.0) -> int:
        try:
            self.stdout, self.stderr = self.proc.communicate(timeout=timeout_s)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.stdout, self.stderr = self.proc.communicate()
        return self.proc.returncode

    @property
    def report(self) -> dict:
        return json.loads((self.out / "report.json").read_text())

    def assert_nothing_left(self) -> None:
        procs = json.loads((self.out / "pids.json").read_text())["processes"]
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and any(alive(p["pid"]) for p in procs):
            time.sleep(0.1)
        assert [p for p in procs if alive(p["pid"])] == []

    def landed_disarmed(self, agent: int) -> bool:
        t = self.truth(agent)
        return bool(t) and t[-1].get("armed") is False and t[-1].get("landed") is True


@pytest.fixture
def flight(tmp_path):
    made: list[Flight] = []

    def start(mission: Path) -> Flight:
        f = Flight(tmp_path, mission)
        made.append(f)
        return f

    yield start
    for f in made:
        if f.proc.poll() is None:
            f.proc.send_signal(signal.SIGINT)  # the launcher stops what it started
            f.finish(60.0)


def _signal_events(log: list[dict]) -> list[str]:
    return [str(r.get("detail")) for r in log if r.get("event") == "signal"]


def test_sigterm_in_formation_leaves_the_vehicle_in_hold(tmp_path, flight):
    f = flight(write_mission(tmp_path))
    f.wait_phase(2, "FORMATION")
    time.sleep(1.0)
    os.kill(f.pid("companion", 2), signal.SIGTERM)
    code = f.finish()
    assert code == 1, f.stdout + f.stderr
    log = f.flight_log(2)
    assert any("SIGTERM: airborne in FORMATION: HOLD commanded and confirmed" in d
               for d in _signal_events(log)), _signal_events(log)
    summary = log[-1]
    assert summary["type"] == "summary" and summary["ok"] is False
    assert summary["reason"] == "stopped by SIGTERM in FORMATION; vehicle in HOLD"
    # the emulator's truth: agent 2's vehicle hovered in HOLD, armed, until the launcher ended
    t2 = f.truth(2)
    assert t2[-1]["mode"] == "HOLD" and t2[-1]["armed"] is True and t2[-1]["pos"][2] > 2.0
    t_sig = next(r["t"] for r in log if r.get("event") == "signal")
    assert all(r["mode"] == "HOLD" for r in t2 if r["t"] > t_sig + 3.0)
    # the others saw it leave (ABORTED / lost) and landed
    for i in (1, 3, 4):
        assert f.landed_disarmed(i), (i, f.truth(i)[-1])
    assert f.report["collision"] is False
    assert f.report["reason"].startswith("agent 2: companion exited 1")
    f.assert_nothing_left()


def test_sigterm_with_on_signal_land_lands_and_disarms(tmp_path, flight):
    f = flight(write_mission(tmp_path, on_signal="land"))
    f.wait_phase(3, "FORMATION")
    time.sleep(1.0)
    os.kill(f.pid("companion", 3), signal.SIGTERM)
    assert f.finish() == 1, f.stdout + f.stderr
    log = f.flight_log(3)
    assert any("LAND commanded and confirmed" in d for d in _signal_events(log))
    assert log[-1]["type"] == "summary"
    assert log[-1]["reason"] == "stopped by SIGTERM in FORMATION; vehicle in LAND"
    for i in IDS:  # agent 3 by its autopilot's LAND and auto-disarm, the others by their own
        assert f.landed_disarmed(i), (i, f.truth(i)[-1])
    assert f.report["collision"] is False
    f.assert_nothing_left()


def test_dead_vehicle_leaves_the_others_landing_and_fly_names_it(tmp_path, flight):
    f = flight(write_mission(tmp_path))
    f.wait_phase(1, "FORMATION")
    time.sleep(1.0)
    os.kill(f.pid("vehicle", 4), signal.SIGKILL)
    code = f.finish()
    assert code == 1, f.stdout + f.stderr
    report = f.report
    assert report["reason"].startswith("vehicle of agent 4 exited -9 during the flight"), report
    assert "vehicle of agent 4" in f.stdout + f.stderr
    for i in (1, 2, 3):  # the survivors flew their failsafe (neighbour lost: hold, land)
        assert f.landed_disarmed(i), (i, f.truth(i)[-1])
        assert f.flight_log(i)[-1]["type"] == "summary"
    assert report["collision"] is False
    f.assert_nothing_left()


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_frozen_companion_its_vehicle_lands_by_itself(tmp_path, flight, autopilot):
    f = flight(write_mission(tmp_path, autopilot=autopilot))
    f.wait_phase(2, "FORMATION")
    time.sleep(1.0)
    pid = f.pid("companion", 2)
    os.kill(pid, signal.SIGSTOP)
    try:
        # its vehicle: PX4 offboard lost after COM_OF_LOSS_T -> LAND (COM_OBL_RC_ACT = 4 from
        # fly); ArduCopter: GUID_TIMEOUT stops it, FS_GCS_TIMEOUT without the companion's
        # HEARTBEAT -> LAND (FS_GCS_ENABLE = 5, SYSID_MYGCS = 1 from fly)
        deadline = time.monotonic() + 90.0
        while time.monotonic() < deadline and not (
            f.landed_disarmed(2) and all(f.flight_log(i)[-1:] and
                                         f.flight_log(i)[-1]["type"] == "summary"
                                         for i in (1, 3, 4))
        ):
            time.sleep(0.5)
        t2 = f.truth(2)
        assert f.landed_disarmed(2), t2[-1]
        assert "LAND" in {r["mode"] for r in t2}
        for i in (1, 3, 4):  # neighbour 2 lost: hold, then land
            assert f.landed_disarmed(i), (i, f.truth(i)[-1])
            assert any("neighbour" in str(r.get("event", "")) or "lost" in str(r.get("detail"))
                       for r in f.flight_log(i)), i
    finally:
        os.kill(pid, signal.SIGKILL)  # the operator removes the frozen process
    f.finish()
    assert f.report["collision"] is False
    f.assert_nothing_left()
