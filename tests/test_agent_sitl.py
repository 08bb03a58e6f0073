"""Multi-process flights on loopback: real `sim-bridge vehicle` processes (instances 30-33),
real `companion run` processes, real Zenoh (ports 17600-17699), real MAVSDK.

Each test flies a copy of configs/paper_tetrahedron.toml with shorter timeouts (hold 2 s) and
checks what a user would check in the flight logs.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from companion.config import load_mission
from companion.flightlog import read_log
from companion.vehicle.frames import enu_to_geodetic
from tests.conftest import REPO_ROOT, cli_command, cli_env

pytestmark = pytest.mark.slow

PAPER = REPO_ROOT / "configs" / "paper_tetrahedron.toml"
INSTANCE_BASE = 30
FLIGHT_TIMEOUT_S = 120.0


def write_mission(tmp_path: Path, autopilot: str = "px4", hold_s: float = 2.0) -> Path:
    """A copy of the paper mission with short timeouts (bounded test time)."""
    text = PAPER.read_text()
    text = text.replace("hold_s = 5.0", f"hold_s = {hold_s}")
    text = text.replace("duration_s = 60.0", "duration_s = 45.0")
    text = text.replace(
        "[phases]\n",
        "[phases]\nconnect_timeout_s = 15.0\nhealthy_timeout_s = 15.0\n"
        "takeoff_timeout_s = 20.0\nbarrier_timeout_s = 20.0\nland_timeout_s = 30.0\n"
        # the emulator's estimate is exact: RTK-grade absolute tolerances (the 0.3 m default
        # is for a GPS-grade estimate), so the held formation is within 1 % as checked below
        "converged_distance_tol_m = 0.02\nconverged_volume_tol_m = 0.02\n",
    )
    text = text.replace('autopilot = "px4"', f'autopilot = "{autopilot}"')
    path = tmp_path / "mission.toml"
    path.write_text(text)
    return path


class Fleet:
    """4 vehicles + 4 companions started with the `spawn` fixture, outputs in files."""

    def __init__(self, spawn, tmp_path: Path, mission_path: Path, zenoh_port: int, autopilot: str):
        self.spawn = spawn
        self.dir = tmp_path / "logs"
        self.dir.mkdir()
        self.mission_path = mission_path
        self.mission = load_mission(mission_path)
        self.ids = [a.id for a in self.mission.agents]
        self.zenoh_port = zenoh_port
        self.autopilot = autopilot
        self.vehicles: list[subprocess.Popen] = []
        self.companions: dict[int, subprocess.Popen] = {}

    def _out(self, name: str):
        return open(self.dir / name, "w")  # noqa: SIM115 - closed with the process

    def start(self) -> None:
        origin = self.mission.mission.origin
        for i, a in enumerate(self.mission.agents):
            lat, lon, alt = enu_to_geodetic(np.array(a.spawn), origin)
            f = self._out(f"vehicle_{a.id}.log")
            self.vehicles.append(
                self.spawn(
                    "sim-bridge",
                    "vehicle",
                    "--instance",
                    str(INSTANCE_BASE + i),
                    "--autopilot",
                    self.autopilot,
                    "--home",
                    f"{lat:.9f},{lon:.9f},{alt:.3f}",
                    "--gcs-port",
                    "0",
                    stdout=f,
                    stderr=subprocess.STDOUT,
                )  # fmt: skip
            )
        for i, a in enumerate(self.mission.agents):
            f = self._out(f"companion_{a.id}.err")
            self.companions[a.id] = self.spawn(
                "companion", "run", str(self.mission_path), "--agent", str(a.id),
                "--mavlink", f"udpin://127.0.0.1:{14540 + INSTANCE_BASE + i}",
                "--log", str(self.dir), "--zenoh-base-port", str(self.zenoh_port),
                stdout=f, stderr=subprocess.STDOUT,
            )  # fmt: skip

    def wait(self, ids=None, timeout_s: float = FLIGHT_TIMEOUT_S) -> dict[int, int]:
        deadline = time.monotonic() + timeout_s
        out = {}
        for aid in ids or self.ids:
            p = self.companions[aid]
            out[aid] = p.wait(timeout=max(0.1, deadline - time.monotonic()))
        return out

    def log(self, aid: int) -> list[dict]:
        return read_log(self.dir / f"agent_{aid}.jsonl")

    def wait_for_phase(self, phase: str, timeout_s: float = 60.0) -> None:
        """Until every companion's log shows it entered ``phase``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            seen = 0
            for aid in self.ids:
                p = self.dir / f"agent_{aid}.jsonl"
                if p.exists() and f"-> {phase}" in p.read_text():
                    seen += 1
            if seen == len(self.ids):
                return
            for aid, c in self.companions.items():
                assert c.poll() is None, f"companion {aid} exited early: {self.stderr(aid)}"
            time.sleep(0.2)
        raise AssertionError(f"not every agent reached {phase} within {timeout_s} s")

    def stderr(self, aid: int) -> str:
        return (self.dir / f"companion_{aid}.err").read_text()[-2000:]


def states(log: list[dict]) -> list[dict]:
    return [r for r in log if r["type"] == "state" and r["pos"] is not None]


def events(log: list[dict], name: str | None = None) -> list[dict]:
    return [r for r in log if r["type"] == "event" and (name is None or r["event"] == name)]


def positions_at(logs: dict[int, list[dict]], t: float) -> dict[int, np.ndarray]:
    """Each agent's logged position nearest to UNIX time ``t``."""
    out = {}
    for aid, log in logs.items():
        st = states(log)
        k = int(np.argmin([abs(r["t"] - t) for r in st]))
        out[aid] = np.array(st[k]["pos"])
    return out


def min_pair_gap(logs: dict[int, list[dict]], c_m: float) -> float:
    """Min over logged instants (agent 1's state times) and pairs of r_ij - c_ij."""
    ids = sorted(logs)
    series = {}
    for aid in ids:
        st = [r for r in states(logs[aid]) if r["phase"] not in ("TAKEOFF", "LAND")]
        series[aid] = (np.array([r["t"] for r in st]), np.array([r["pos"] for r in st]))
    t_ref = series[ids[0]][0]
    gap = math.inf
    for t in t_ref[::2]:
        pts = []
        for aid in ids:
            ts, ps = series[aid]
            if len(ts) == 0 or abs(ts[np.argmin(abs(ts - t))] - t) > 0.05:
                break
            pts.append(ps[np.argmin(abs(ts - t))])
        else:
            for a in range(len(pts)):
                for b in range(a + 1, len(pts)):
                    gap = min(gap, float(np.linalg.norm(pts[a] - pts[b])) - c_m)
    return gap


def check_formation(fleet: Fleet, logs: dict[int, list[dict]]) -> None:
    spec = fleet.mission.formation_spec()
    # the last instant every agent was still in HOLD: the formation they converged to
    t_end = min(max(r["t"] for r in states(log) if r["phase"] == "HOLD") for log in logs.values())
    q = positions_at(logs, t_end)
    for (i, j), d in zip(spec.edges, spec.distances_m, strict=True):
        r = float(np.linalg.norm(q[spec.ids[j]] - q[spec.ids[i]]))
        assert abs(r - d) <= 0.02 * d, f"edge {spec.ids[i]}-{spec.ids[j]}: {r:.3f} m, want {d}"
    (a, b, c, m), target = spec.volumes[0], spec.volumes_m3[0]
    qa, qb, qc, qm = (q[spec.ids[k]] for k in (a, b, c, m))
    alpha = float(np.dot(qb - qa, np.cross(qc - qa, qm - qa)) / 6.0)
    assert np.sign(alpha) == np.sign(target) and abs(alpha - target) <= 0.05 * abs(target), alpha
    gap = min_pair_gap(logs, float(spec.collision_distance_m[0, 1]))
    assert gap > 0.0, f"a pair came within its collision distance (gap {gap:.3f} m)"
    for log in logs.values():
        margins = [r["min_margin_m"] for r in states(log) if r["min_margin_m"] is not None]
        assert min(margins) > 0.0


@pytest.mark.parametrize(("autopilot", "zenoh_port"), [("px4", 17600), ("ardupilot", 17610)])
def test_four_agents_fly_the_paper_mission(spawn, tmp_path, autopilot, zenoh_port):
    fleet = Fleet(spawn, tmp_path, write_mission(tmp_path, autopilot), zenoh_port, autopilot)
    fleet.start()
    codes = fleet.wait()
    assert codes == dict.fromkeys(fleet.ids, 0), {a: fleet.stderr(a) for a in fleet.ids}
    logs = {aid: fleet.log(aid) for aid in fleet.ids}
    for aid, log in logs.items():
        s = log[-1]
        assert s["type"] == "summary" and s["ok"] is True, s
        assert s["final_phase"] == "LANDED"
        assert s["control_rate_hz"] >= 0.95 * 50.0
        assert s["setpoints_sent"] > 100
        phases = [e["detail"].split(" -> ")[1].split(":")[0] for e in events(log, "phase")]
        for p in ("READY", "FORMATION", "HOLD", "LAND", "LANDED"):
            assert p in phases, (aid, phases)
        # landed and disarmed: the last telemetry shows it on the ground
        last = states(log)[-1]
        assert last["pos"][2] < 0.3 and not last["health"] & 4  # Health.ARMED clear
    check_formation(fleet, logs)


def test_companion_killed_mid_formation(spawn, tmp_path):
    fleet = Fleet(spawn, tmp_path, write_mission(tmp_path, hold_s=30.0), 17620, "px4")
    fleet.start()
    fleet.wait_for_phase("FORMATION")
    time.sleep(2.0)
    victim = fleet.ids[-1]
    fleet.companions[victim].send_signal(signal.SIGKILL)
    t_kill = time.time()
    others = [a for a in fleet.ids if a != victim]
    codes = fleet.wait(others, timeout_s=60.0)
    assert codes == dict.fromkeys(others, 1), {a: fleet.stderr(a) for a in others}
    for aid in others:
        log = fleet.log(aid)  # every line valid JSON
        lost = events(log, "neighbour_lost")
        assert lost and f"agent {victim}" in lost[0]["detail"], events(log)
        assert lost[0]["t"] - t_kill < 1.5  # liveliness drop, well before lost_after_ms + lease
        # held, then landed: by its own hold timer (failsafe_land) or because a partner's
        # timer fired first and that partner left the formation
        land = [e for e in events(log, "phase") if "-> LAND:" in e["detail"]]
        assert land and land[0]["t"] >= lost[0]["t"]
        holds = [r for r in states(log) if lost[0]["t"] < r["t"] < land[0]["t"]]
        assert holds and all(r["override"] in ("hold", "emergency") for r in holds)
        s = log[-1]
        assert s["type"] == "summary" and s["ok"] is False and s["final_phase"] == "LANDED"
        assert f"agent {victim} lost" in s["reason"]
    killed = fleet.log(victim)  # intact up to the kill: parses, no summary
    assert killed[0]["type"] == "start" and all(r["type"] != "summary" for r in killed)
    assert any(r.get("phase") == "FORMATION" for r in killed)


def _inject(mission, ports: list[int], stop: threading.Event, sent: dict) -> None:
    """A separate Zenoh session that puts malformed states on every agent's key."""
    import struct

    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{p}" for p in ports]))
    base = f"{mission.transport.prefix}/{mission.mission.name}/agent"
    fmt = "<BBHIQq3d3d"
    with zenoh.open(conf) as session:
        k = 0
        while not stop.is_set():
            for a in mission.agents:
                key = f"{base}/{a.id}/state"
                other = mission.agents[0].id if a.id != mission.agents[0].id else a.id + 1
                session.put(key, b"\x01garbage")  # wrong size
                session.put(key, struct.pack(fmt, 1, 7, 0, other, 1, 0, *([0.0] * 6)))  # miskeyed
                nan = struct.pack(fmt, 1, 7, 0, a.id, 10**9 + k, 0, math.nan, 0, 0, 0, 0, 0)
                session.put(key, nan)  # non-finite
                sent["n"] += 3
            k += 1
            time.sleep(0.01)


def test_malformed_samples_are_dropped_and_counted(spawn, tmp_path):
    fleet = Fleet(spawn, tmp_path, write_mission(tmp_path), 17630, "px4")
    fleet.start()
    fleet.wait_for_phase("GOTO_START")
    stop = threading.Event()
    sent = {"n": 0}
    ports = [17630 + i for i in range(len(fleet.ids))]
    th = threading.Thread(target=_inject, args=(fleet.mission, ports, stop, sent), daemon=True)
    th.start()
    try:
        fleet.wait_for_phase("HOLD")
    finally:
        stop.set()
        th.join(timeout=10.0)
    codes = fleet.wait()
    assert sent["n"] > 1000
    assert codes == dict.fromkeys(fleet.ids, 0), {a: fleet.stderr(a) for a in fleet.ids}
    for aid in fleet.ids:
        s = fleet.log(aid)[-1]
        assert s["type"] == "summary" and s["ok"] is True
        assert s["mesh"]["dropped_malformed"] > 100, s["mesh"]
        assert s["mesh"]["dropped_miskeyed"] > 100
        assert s["mesh"]["dropped_nonfinite"] > 100
        assert s["dropped_samples"] >= 300
        assert s["control_rate_hz"] >= 0.95 * 50.0, s


def test_operator_land_command(spawn, tmp_path):
    fleet = Fleet(spawn, tmp_path, write_mission(tmp_path, hold_s=30.0), 17640, "px4")
    fleet.start()
    fleet.wait_for_phase("FORMATION")
    ctl = subprocess.run(
        cli_command(
            "companion", "ctl", str(fleet.mission_path), "land", "--zenoh-base-port", "17640"
        ),
        cwd=REPO_ROOT, env=cli_env(),
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert ctl.returncode == 0, ctl.stderr
    assert "land sent to agents [1, 2, 3, 4]" in ctl.stdout
    codes = fleet.wait(timeout_s=60.0)
    assert codes == dict.fromkeys(fleet.ids, 1)  # cut short: not a completed mission
    for aid in fleet.ids:
        log = fleet.log(aid)
        assert [e["detail"] for e in events(log, "command")] == ["operator land"]
        s = log[-1]
        assert s["ok"] is False and s["reason"] == "operator land"
        assert s["final_phase"] == "LANDED"
