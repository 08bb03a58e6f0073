"""Agent step: the split observe -> decide -> act against the old one-piece step, lock-step.

Runs the agent of ``companion/agent.py`` at a git revision (``--against``, default 44ff31e:
the last commit with the one-piece ``Agent._step``) and the agent of this tree side by side,
step for step, on the same scripted inputs: the vehicle link and the mesh are the in-memory
stand-ins of ``tests/test_agent_step.py`` (the neighbour table inside is the real one), the
step times are synthetic (20 ms apart). It checks that both send the same setpoints (bit for
bit), publish the same states, call the same link methods and write the same flight-log lines
(times, compute times and neighbour ages aside), and times every step (wall clock and the
thread's CPU time), old and new interleaved so that both see the same machine load.

Scenarios (paper mission, agent 1): ``a`` formation with a moving neighbour, a stale one, a link
event, refused setpoints, a close pass (collision risk), a lost neighbour (hold, land), landed
but armed (disarm); ``b`` converge, hold, controlled descent, landed; ``c`` law = "paper" with a
motion reference, hold, then offboard lost (failsafe).

Run:  python benchmarks/bench_agent_step.py [--against REV] [--scenarios a,b,c]
"""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from companion.agent import Agent as NewAgent  # noqa: E402
from companion.config import parse_mission  # noqa: E402
from companion.flightlog import read_log  # noqa: E402
from companion.status import Health, Phase  # noqa: E402
from tests.test_agent_step import FakeLink, FakeMesh  # noqa: E402

PAPER = ROOT / "configs" / "paper_tetrahedron.toml"
_VOLATILE = ("t", "compute_ms", "pid", "loop_compute_ms_p50", "loop_compute_ms_p99",
             "neighbour_age_ms_p50", "neighbour_age_ms_p99", "period_jitter_ms_p99",
             "control_rate_hz")


class OldMesh(FakeMesh):
    """The one-piece step also asked the mesh for r_ij (now formed from the table snapshot)."""

    def relative_positions(self, own, ids, now_ns=None, stale_after_ns=None):
        return self.neighbours.relative_positions(own, ids, now_ns, stale_after_ns)


def load_old_agent(rev: str, tmp: Path):
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:companion/agent.py"],
                         check=True, capture_output=True, text=True).stdout
    path = tmp / "old_agent.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("old_agent", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def script_a(k, s, q, agent):
    s["ev"] = []
    if agent.phase in (Phase.FORMATION, Phase.HOLD, Phase.LAND):
        s["phase"] = Phase.FORMATION
    if 30 <= k < 60:
        q[2] = q[2] + 0.01 * np.array([np.sin(k / 5), np.cos(k / 7), 0.3])
        s["vel"] = np.array([0.1, -0.05, 0.02])
    if k == 60:
        s["stale"] = {3: 0.4}
    if k == 70:
        s["stale"] = {}
    if k == 75:
        s["ev"] = ["stale_setpoint"]
    s["refuse"] = 80 <= k < 83
    if k == 90:  # agent 2 pushed close to agent 1: collision risk
        q["saved"] = q[2].copy()
        q[2] = q[1] + (q[2] - q[1]) * 0.22
    if k == 96:
        q[2] = q["saved"]
    if k == 110:
        s["stale"] = {4: 1.5}  # lost: hold, then land
    if k == 150:
        s["stale"] = {}
    if k == 300:
        s["dpos"] = np.array([0.0, 0.0, -0.05])
    if k == 380:
        s["dpos"] = np.zeros(3)
        s["landed"] = True


def script_b(k, s, q, agent):
    if agent.phase in (Phase.FORMATION, Phase.HOLD):
        s["phase"] = Phase.FORMATION
        s["health"] = Health.LINK_OK | Health.CONVERGED
    if agent.phase == Phase.LAND:
        s["dpos"] = np.array([0.0, 0.0, -0.05])
        if s["z"] < 0.3:
            s["dpos"] = np.zeros(3)
            s["landed"] = True


def script_c(k, s, q, agent):
    script_b(k, s, q, agent)
    if agent.phase == Phase.HOLD and k > 40:
        q[2] = q[2] + np.array([0.002, 0.0, 0.0])
    if k == 100:
        s["fault"] = "offboard_lost: mode changed"


SCENARIOS = {
    "a": (script_a, 700, {}),
    "b": (script_b, 900, {}),
    "c": (script_c, 400, {"law": "paper", "motion": "[0.1, 0.0, 0.0]"}),
}


def mission_text(opts: dict) -> str:
    text = PAPER.read_text()
    if "law" in opts:
        text = text.replace("[controller]\n", f'[controller]\nlaw = "{opts["law"]}"\n')
    if "motion" in opts:
        text = text.replace("velocity_mps = [0.0, 0.0, 0.0]", f"velocity_mps = {opts['motion']}")
    return text


def run(name: str, old_mod, tmp: Path) -> dict:
    script, max_steps, opts = SCENARIOS[name]
    m = parse_mission(mission_text(opts))
    a1 = m.agents[0]
    ids = tuple(a.id for a in m.agents)
    sides = []
    for side, cls in (("old", old_mod.Agent), ("new", NewAgent)):
        link = FakeLink(np.array(a1.start, float))
        mesh = OldMesh(a1.id, ids[1:], m)
        d = tmp / name / side
        sides.append((side, cls(m, a1.id, log_dir=d, link=link, mesh=mesh), link, mesh,
                      d / f"agent_{a1.id}.jsonl"))
    tgt = np.asarray(m.formation_spec().target_enu_m, float)
    start = np.array(a1.start, float)
    q = {a.id: start + tgt[i] - tgt[0] for i, a in enumerate(m.agents)}
    s = dict(phase=Phase.READY, health=Health.LINK_OK, stale={}, refuse=False, ev=[],
             vel=np.zeros(3), dpos=np.zeros(3), fault=None, landed=None, z=start[2])
    wall = {"old": [], "new": []}
    cpu = {"old": [], "new": []}
    t0 = 5000.0

    async def one_step() -> list:
        out = []
        for side, ag, link, mesh, _ in sides:
            for pid in ids[1:]:
                mesh.put(pid, q[pid], s["phase"], s["health"], age_s=s["stale"].get(pid, 0.0))
            link.refuse_setpoints = s["refuse"]
            link.pending_events = list(s["ev"])
            link.fault_text = s["fault"]
            if link.in_air:
                link.vel = s["vel"].copy()
                link.pos = link.pos + s["dpos"]
            if s["landed"] is not None:
                link.landed, link.in_air = s["landed"], not s["landed"]
            step = getattr(ag, "_step", None) or ag.step
            w0, c0 = time.perf_counter(), time.thread_time()
            done = await step(t0, 0.02)
            cpu[side].append(time.thread_time() - c0)
            wall[side].append(time.perf_counter() - w0)
            for _ in range(5):  # the one-shot actions
                await asyncio.sleep(0)
            if side == "old":
                ag.steps += 1
            else:
                ag.state.steps += 1
            out.append(done)
        return out

    k = 0
    for k in range(max_steps):
        script(k, s, q, sides[1][1])
        dones = asyncio.run(one_step())
        s["z"] = float(sides[1][2].pos[2])
        t0 += 0.02
        if dones[0] != dones[1]:
            raise AssertionError(f"{name}: step {k}: outcome {dones[0]} != {dones[1]}")
        if dones[0] is not None:
            break
    (_, ao, lo, mo, po), (_, an, ln, mn, pn) = sides
    if lo.calls != ln.calls:
        raise AssertionError(f"{name}: link calls {lo.calls} != {ln.calls}")
    same_u = len(lo.setpoints) == len(ln.setpoints) and all(
        np.array_equal(a, b) for a, b in zip(lo.setpoints, ln.setpoints, strict=True))
    if not same_u:
        raise AssertionError(f"{name}: setpoints differ")
    for a, b in zip(mo.published, mn.published, strict=True):
        if (a.phase, a.health) != (b.phase, b.health) or not (
                np.array_equal(a.pos_enu_m, b.pos_enu_m)
                and np.array_equal(a.vel_enu_mps, b.vel_enu_mps)):
            raise AssertionError(f"{name}: published states differ: {a} != {b}")
    log_o, log_n = read_log(po), read_log(pn)
    for a, b in zip(log_o, log_n, strict=True):
        for r in (a, b):
            for key in _VOLATILE:
                r.pop(key, None)
        ages = a.pop("nbr_age_ms", None), b.pop("nbr_age_ms", None)
        if (ages[0] is None) != (ages[1] is None) or (
                ages[0] is not None and ages[0].keys() != ages[1].keys()):
            raise AssertionError(f"{name}: neighbour ages differ: {ages}")
        if a != b:
            raise AssertionError(f"{name}: flight-log lines differ: {a} != {b}")
    events = sorted({r["event"] for r in log_n if r["type"] == "event"})

    def ms(x, q_):
        return round(float(np.percentile(np.asarray(x) * 1e3, q_)), 3)

    return {
        "steps": k + 1,
        "final_phase": an.phase.name,
        "setpoints": len(ln.setpoints),
        "log_lines": len(log_n),
        "events": events,
        "identical": True,
        "wall_ms_p50": {"old": ms(wall["old"], 50), "new": ms(wall["new"], 50)},
        "wall_ms_p99": {"old": ms(wall["old"], 99), "new": ms(wall["new"], 99)},
        "cpu_ms_p50": {"old": ms(cpu["old"], 50), "new": ms(cpu["new"], 50)},
        "cpu_ms_mean": {"old": round(float(np.mean(cpu["old"])) * 1e3, 3),
                        "new": round(float(np.mean(cpu["new"])) * 1e3, 3)},
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--against", default="44ff31e", help="git revision of the old agent")
    ap.add_argument("--scenarios", default="a,b,c")
    args = ap.parse_args()
    with open("/proc/loadavg") as f:
        load0 = f.read().split()[0]
    out = {}
    with tempfile.TemporaryDirectory(prefix="bench_agent_step_") as d:
        tmp = Path(d)
        old_mod = load_old_agent(args.against, tmp)
        for name in args.scenarios.split(","):
            out[name] = run(name, old_mod, tmp)
            print(json.dumps({name: out[name]}), flush=True)
    with open("/proc/loadavg") as f:
        print(json.dumps({"load_average": [load0, f.read().split()[0]]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
