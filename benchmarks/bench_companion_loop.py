"""Companion loop benchmark: compute time per step, neighbour publish -> setpoint-on-wire latency.

Part A (compute, 4 real agents): 4 `sim-bridge vehicle` + 4 `companion run` processes fly
configs/paper_tetrahedron.toml at 50 Hz on loopback; the figures come from the companions' flight
logs (``compute_ms`` of every FORMATION/HOLD step, period jitter, age of the oldest neighbour
sample used, as in each summary line).

Part B (latency, 4 agents in the mesh): one real companion (agent 1) with its real emulated
vehicle, and agents 2-4 published from this process through real Zenoh sessions (liveliness,
phases, positions at 50 Hz, placed at agent 1's target formation). A UDP relay between the
vehicle and the companion timestamps every SET_POSITION_TARGET_LOCAL_NED on the wire. Every
~0.3 s (random phase) agent 2's published position steps by +-0.3 m; the latency is the time
from that put() to the first setpoint on the wire whose acceleration changed by more than
``--threshold`` m/s^2 (normal step-to-step change near equilibrium is ~100x smaller).

Run:  python benchmarks/bench_companion_loop.py [--steps 100] [--skip-a] [--skip-b]
Ports: emulator instances 30-33, Zenoh 17640-17659 (the agent-test ranges).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import select
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from companion.config import load_mission  # noqa: E402
from companion.flightlog import read_log  # noqa: E402
from companion.vehicle.frames import enu_to_geodetic  # noqa: E402

PAPER = ROOT / "configs" / "paper_tetrahedron.toml"
INSTANCE = 30
ENV = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")


def _pct(a, q):
    return float(np.percentile(np.asarray(a, float), q)) if len(a) else float("nan")


def _mission_copy(tmp: Path, duration_s: float = 45.0, hold_s: float = 2.0) -> Path:
    text = PAPER.read_text()
    text = text.replace("duration_s = 60.0", f"duration_s = {duration_s}")
    text = text.replace("hold_s = 5.0", f"hold_s = {hold_s}")
    p = tmp / "mission.toml"
    p.write_text(text)
    return p


def _vehicle(i: int, spawn, origin, out: Path) -> subprocess.Popen:
    lat, lon, alt = enu_to_geodetic(np.array(spawn), origin)
    return subprocess.Popen(
        [sys.executable, "-m", "sim_bridge", "vehicle", "--instance", str(INSTANCE + i),
         "--home", f"{lat:.9f},{lon:.9f},{alt:.3f}", "--gcs-port", "0"],
        cwd=ROOT, env=ENV, stdout=open(out, "w"), stderr=subprocess.STDOUT,
    )  # fmt: skip


def _companion(mission: Path, aid: int, url: str, logdir: Path, port: int) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "companion", "run", str(mission), "--agent", str(aid),
         "--mavlink", url, "--log", str(logdir), "--zenoh-base-port", str(port)],
        cwd=ROOT, env=ENV, stdout=open(logdir / f"companion_{aid}.err", "w"),
        stderr=subprocess.STDOUT,
    )  # fmt: skip


def _stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


def part_a(tmp: Path) -> dict:
    """4 real agents: per-step compute time and timing from the flight logs."""
    mpath = _mission_copy(tmp)
    m = load_mission(mpath)
    logdir = tmp / "a"
    logdir.mkdir()
    vehicles = [_vehicle(i, a.spawn, m.mission.origin, logdir / f"vehicle_{a.id}.log")
                for i, a in enumerate(m.agents)]  # fmt: skip
    comps = []
    try:
        time.sleep(0.3)
        comps = [_companion(mpath, a.id, f"udpin://127.0.0.1:{14540 + INSTANCE + i}", logdir, 17640)
                 for i, a in enumerate(m.agents)]  # fmt: skip
        codes = [c.wait(timeout=150) for c in comps]
    finally:
        _stop(comps + vehicles)
    compute, period, age = [], [], []
    summaries = []
    for a in m.agents:
        log = read_log(logdir / f"agent_{a.id}.jsonl")
        for r in log:
            if r["type"] == "state" and r["phase"] in ("FORMATION", "HOLD"):
                compute.append(r["compute_ms"])
                period.append(r["period_ms"])
                ages = [v for v in r["nbr_age_ms"].values() if v is not None]
                if ages:
                    age.append(max(ages))
        summaries.append(log[-1])
    return {
        "exit_codes": codes,
        "steps": len(compute),
        "compute_ms_p50": _pct(compute, 50),
        "compute_ms_p99": _pct(compute, 99),
        "period_ms_p50": _pct(period, 50),
        "period_jitter_ms_p99": _pct(np.abs(np.asarray(period) - 20.0), 99),
        "oldest_neighbour_age_ms_p50": _pct(age, 50),
        "oldest_neighbour_age_ms_p99": _pct(age, 99),
        "control_rate_hz": [round(s.get("control_rate_hz") or 0, 2) for s in summaries],
    }


class WireTap(threading.Thread):
    """UDP relay vehicle <-> companion that timestamps the companion's setpoints."""

    def __init__(self, vehicle_port: int, listen_port: int, companion_port: int) -> None:
        super().__init__(daemon=True)
        from pymavlink.dialects.v20 import common as mavlink2

        self.mav = mavlink2.MAVLink(None)
        self.mav.robust_parsing = True
        self.v_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.v_sock.bind(("127.0.0.1", listen_port))  # the vehicle sends here (14540+I)
        self.c_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.c_sock.bind(("127.0.0.1", 0))
        self.vehicle = ("127.0.0.1", vehicle_port)
        self.companion = ("127.0.0.1", companion_port)
        self.setpoints: list[tuple[float, tuple[float, float, float]]] = []
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            r, _, _ = select.select([self.v_sock, self.c_sock], [], [], 0.1)
            for s in r:
                data, _addr = s.recvfrom(65535)
                if s is self.v_sock:
                    self.c_sock.sendto(data, self.companion)
                    continue
                t = time.monotonic()
                self.v_sock.sendto(data, self.vehicle)
                try:
                    msgs = self.mav.parse_buffer(data) or []
                except Exception:  # noqa: BLE001
                    continue
                for msg in msgs:
                    if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and msg.type_mask == 3135:
                        self.setpoints.append((t, (msg.afx, msg.afy, msg.afz)))


def part_b(tmp: Path, n_steps: int, threshold: float) -> dict:
    """1 real companion + 3 synthetic Zenoh agents: publish -> wire latency."""
    from companion.mesh.mesh import Mesh, mesh_config_for
    from companion.status import Health, Phase

    mpath = _mission_copy(tmp, duration_s=3600.0, hold_s=3600.0)
    m = load_mission(mpath)
    logdir = tmp / "b"
    logdir.mkdir()
    port = 17650
    spec = m.formation_spec()
    target = np.asarray(spec.target_enu_m)
    a1 = m.agents[0]
    offset = np.array(a1.start) - target[0]
    peers = {a.id: target[i] + offset for i, a in enumerate(m.agents) if i > 0}
    meshes = {aid: Mesh(mesh_config_for(m, aid, port), watch_ids=[a1.id]) for aid in peers}
    comp_port = 14640  # the companion's own UDP port behind the relay
    tap = WireTap(14580 + INSTANCE, 14540 + INSTANCE, comp_port)
    tap.start()
    veh = _vehicle(0, a1.spawn, m.mission.origin, logdir / "vehicle_1.log")
    comp = None
    stop = threading.Event()
    steps: list[float] = []
    delta = np.zeros(3)
    lock = threading.Lock()

    def publish_loop() -> None:
        nxt = time.monotonic()
        while not stop.is_set():
            for aid, q in peers.items():
                with lock:
                    pos = q + (delta if aid == m.agents[1].id else 0.0)
                    state = meshes[aid].next_state(
                        pos, np.zeros(3), Phase.FORMATION, Health.LINK_OK
                    )
                    meshes[aid].publish(state)
            nxt += 0.02
            time.sleep(max(0.0, nxt - time.monotonic()))

    pub = threading.Thread(target=publish_loop, daemon=True)
    pub.start()
    try:
        time.sleep(0.3)
        comp = _companion(mpath, a1.id, f"udpin://127.0.0.1:{comp_port}", logdir, port)
        deadline = time.monotonic() + 60
        log = logdir / f"agent_{a1.id}.jsonl"
        while time.monotonic() < deadline:
            if log.exists() and "-> FORMATION" in log.read_text():
                break
            time.sleep(0.2)
        else:
            raise RuntimeError("agent 1 did not reach FORMATION: " + log.read_text()[-800:])
        time.sleep(3.0)  # settle near the formation
        sign = 1.0
        for _ in range(n_steps):
            time.sleep(0.25 + random.random() * 0.1)
            # the step is put at once, at a random phase of the 50 Hz schedules (the periodic
            # publisher then repeats the new position)
            with lock:
                delta = np.array([0.3 * sign, 0.0, 0.0]) if sign > 0 else np.zeros(3)
                mover = m.agents[1].id
                st = meshes[mover].next_state(
                    peers[mover] + delta, np.zeros(3), Phase.FORMATION, Health.LINK_OK
                )
                steps.append(time.monotonic())
                meshes[mover].publish(st)
            sign = -sign
        time.sleep(0.5)
    finally:
        stop.set()
        pub.join(2.0)
        _stop([c for c in (comp,) if c is not None] + [veh])
        tap.stop.set()
        tap.join(2.0)
        for mm in meshes.values():
            mm.close()
    t_sp = np.array([t for t, _ in tap.setpoints])
    a_sp = np.array([a for _, a in tap.setpoints])
    lat = []
    for t_c in steps:
        k0 = int(np.searchsorted(t_sp, t_c))
        if k0 == 0 or k0 >= len(t_sp):
            continue
        base = a_sp[k0 - 1]
        for k in range(k0, min(len(t_sp), k0 + 50)):
            if np.linalg.norm(a_sp[k] - base) > threshold:
                lat.append((t_sp[k] - t_c) * 1e3)
                break
    return {
        "steps": len(steps),
        "detected": len(lat),
        "setpoints_on_wire": len(t_sp),
        "latency_ms_p50": _pct(lat, 50),
        "latency_ms_p99": _pct(lat, 99),
        "latency_ms_max": float(np.max(lat)) if lat else float("nan"),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=100, help="position steps in part B")
    ap.add_argument("--threshold", type=float, default=0.05, help="setpoint change, m/s^2")
    ap.add_argument("--skip-a", action="store_true")
    ap.add_argument("--skip-b", action="store_true")
    args = ap.parse_args()
    out = {}
    with tempfile.TemporaryDirectory(prefix="bench_companion_") as d:
        tmp = Path(d)
        if not args.skip_a:
            out["compute_4_agents"] = part_a(tmp)
            print(json.dumps({"compute_4_agents": out["compute_4_agents"]}, indent=1), flush=True)
        if not args.skip_b:
            out["latency"] = part_b(tmp, args.steps, args.threshold)
            print(json.dumps({"latency": out["latency"]}, indent=1), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
