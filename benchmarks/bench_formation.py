"""Benchmark of the formation core: one agent's law, and the batch simulator.

Usage (from the repository root):
    python3 benchmarks/bench_formation.py                 # law + 1000 runs x 60 s
    python3 benchmarks/bench_formation.py --runs 200 --duration 10

Prints: agent_control time (mean, p50 in microseconds) for an agent with 4 neighbours and 2
volume tuples (S4 bipyramid, agent 1) and for a K4 agent (3 neighbours, 1 tuple); batch
throughput in agent-steps per second (an agent-step = one agent advanced by one grid step
of dt = 0.01 s: 4 law evaluations with the fixed-step RK4; with the default adaptive
integrator a grid step costs far fewer) and the wall time of the whole batch on the
paper mission (K4, d = 2 m, rho = 0.5 m, default gains), with its outcome counts.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from companion.formation import FormationSpec, Gains, agent_control  # noqa: E402
from companion.formation.batch import random_starts, simulate  # noqa: E402

S3 = np.sqrt(3.0)
H = 2.0 * np.sqrt(2.0 / 3.0)
TETRA = np.array([[0, 0, 0], [2, 0, 0], [1, S3, 0], [1, S3 / 3, H]], float)
BIPYRAMID = np.vstack([TETRA, [[1, S3 / 3, -H]]])
BI_EDGES = [(1, 2), (1, 3), (2, 3), (4, 1), (4, 2), (4, 3), (5, 1), (5, 2), (5, 3)]


def bench_agent(spec: FormationSpec, i: int, n: int = 20000) -> tuple[float, float]:
    gains = Gains()
    rng = np.random.default_rng(0)
    q = spec.target_enu_m + rng.normal(0, 0.2, spec.target_enu_m.shape)
    rel = q - q[i]
    v = np.zeros(3)
    agent_control(spec, gains, i, rel, v)  # warm the per-agent tables
    t = np.empty(n)
    for k in range(n):
        t0 = time.perf_counter_ns()
        agent_control(spec, gains, i, rel, v)
        t[k] = time.perf_counter_ns() - t0
    return float(t.mean() / 1e3), float(np.median(t) / 1e3)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--barrier-epsilon", type=float, default=0.01)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()

    bi = FormationSpec.from_shape([1, 2, 3, 4, 5], [0.5] * 5, BIPYRAMID, edges=BI_EDGES)
    k4 = FormationSpec.from_shape([1, 2, 3, 4], [0.5] * 4, TETRA)
    m, p = bench_agent(bi, 0)
    print(f"agent_control, 4 neighbours + 2 tuples (bipyramid agent 1): mean {m:.1f} us, "
          f"p50 {p:.1f} us")
    m, p = bench_agent(k4, 0)
    print(f"agent_control, 3 neighbours + 1 tuple (K4 agent 1):         mean {m:.1f} us, "
          f"p50 {p:.1f} us")

    gains = Gains(barrier_epsilon_m=a.barrier_epsilon)
    q0 = random_starts(k4, a.runs, seed=a.seed)
    t0 = time.perf_counter()
    res = simulate(k4, gains, q0, duration_s=a.duration)
    wall = time.perf_counter() - t0
    steps = round(a.duration / 0.01)
    agent_steps = a.runs * k4.n * steps
    s = res.summary()
    print(f"batch: {a.runs} runs x {a.duration:g} s (dt 0.01 s, barrier_epsilon "
          f"{a.barrier_epsilon:g} m): wall {wall:.1f} s, {agent_steps / wall:.3g} agent-steps/s, "
          f"{s['refined_steps']} refined (run, step) pairs")
    print(f"  converged {s['converged']}/{s['runs']}, wrong orientation "
          f"{s['wrong_orientation']}, collisions {s['collisions']}, median settle "
          f"{s['median_convergence_time_s']} s, p90 {s['p90_convergence_time_s']} s, "
          f"min margin {s['min_margin_m']:.3g} m")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
