"""The paper model (`companion simulate`, default `--model paper`) side by side with scipy.

Usage (from the repository root):
    python3 benchmarks/bench_paper_vs_solve_ivp.py                  # 1000 runs, seed 1
    python3 benchmarks/bench_paper_vs_solve_ivp.py --runs 200 --ivp-runs 50

Same seeded random starts as `companion simulate configs/paper_tetrahedron.toml --runs N
--seed S` (cube of half-width 3 m around the configured starts' centroid), in ONE process:
1. the batch simulator (:func:`companion.formation.batch.simulate`, the default adaptive
   integrator, all runs at once), and, for comparison, the fixed-step RK4 integrator of before
   (``--rk4``);
2. scipy ``solve_ivp`` (LSODA, rtol 1e-6, atol 1e-6 = scipy's default, ``--ivp-atol``) on the
   exact law of :mod:`companion.formation.recheck` (uncapped barrier), one run at a time, with
   ``t_eval`` on the batch's 0.01 s grid so that the convergence time is defined the same way
   (first grid time after which every edge is within 1 % and every volume within 2 %).

Prints, per run: wall ms and CPU ms (``time.process_time``, less sensitive to other users of
the machine) for each, their ratio, the load average, and the agreement of the verdicts
(converged, wrong orientation) and convergence times between the batch and solve_ivp.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from companion.config import load_mission  # noqa: E402
from companion.formation import batch  # noqa: E402
from companion.formation.recheck import _ExactLaw  # noqa: E402


def ivp_run(law: _ExactLaw, spec, q0: np.ndarray, duration: float, dt: float, atol: float,
            dist_tol: float, vol_tol: float) -> dict:
    """One solve_ivp LSODA run on the exact law; verdicts sampled on the grid k * dt."""
    n3 = 3 * spec.n
    grid = np.arange(round(duration / dt) + 1) * dt
    y0 = np.concatenate([q0.reshape(-1), np.zeros(n3)])
    law.evaluations = 0
    with np.errstate(over="ignore", invalid="ignore"):
        sol = solve_ivp(law.rhs, (0.0, duration), y0, method="LSODA", rtol=1e-6, atol=atol,
                        t_eval=grid)
    q = sol.y[:n3].T.reshape(-1, spec.n, 3)
    e = spec.edges.reshape(-1, 2)
    d = np.asarray(spec.distances_m, float)
    r = np.linalg.norm(q[:, e[:, 1]] - q[:, e[:, 0]], axis=-1)
    tup = spec.volumes.reshape(-1, 4)
    qa, qb, qc, qm = (q[:, tup[:, v]] for v in range(4))
    al = np.einsum("tlk,tlk->tl", qb - qa, np.cross(qc - qa, qm - qa)) / 6.0
    a_star = np.asarray(spec.volumes_m3, float)
    dist_ok = np.all(np.abs(r - d) <= dist_tol * d, axis=1)
    vol_ok = np.all(np.abs(al - a_star) <= vol_tol * np.abs(a_star), axis=1)
    good = dist_ok & vol_ok
    bad = np.flatnonzero(~good)
    complete = sol.status == 0 and len(sol.t) == len(grid)
    conv = bool(complete and good[-1])
    return {
        "converged": conv,
        "time": (grid[bad[-1] + 1] if len(bad) else 0.0) if conv else np.nan,
        "wrong": bool(complete and dist_ok[-1] and not np.all(al[-1] * a_star > 0)),
        "evaluations": law.evaluations,
        "complete": complete,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mission", default="configs/paper_tetrahedron.toml")
    ap.add_argument("--runs", type=int, default=1000, help="batch runs (default 1000)")
    ap.add_argument("--ivp-runs", type=int, default=None,
                    help="runs given to solve_ivp: the first K of the same starts (default all)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--ivp-atol", type=float, default=1e-6)
    ap.add_argument("--rk4", action="store_true", help="also time the fixed-step RK4 batch")
    a = ap.parse_args()

    mission = load_mission(Path(a.mission))
    spec, gains = mission.formation_spec(), mission.gains()
    duration = a.duration if a.duration is not None else mission.mission.duration_s
    dtol = mission.phases.converged_distance_tol
    vtol = mission.phases.converged_volume_tol
    hw = 3.0 * max(1.0, (spec.n / 4.0) ** (1 / 3))
    q0 = batch.random_starts(spec, a.runs, seed=a.seed, half_width_m=hw,
                             center_m=mission.starts_enu_m().mean(axis=0))
    k = a.runs if a.ivp_runs is None else min(a.ivp_runs, a.runs)
    print(f"{mission.mission.name}: {a.runs} batch runs, {k} solve_ivp runs, {duration:g} s, "
          f"seed {a.seed}; load average before {os.getloadavg()[0]:.2f}")

    kw = dict(duration_s=duration, distance_tol=dtol, volume_tol=vtol)
    t0, c0 = time.perf_counter(), time.process_time()
    res = batch.simulate(spec, gains, q0, **kw)
    bw, bc = time.perf_counter() - t0, time.process_time() - c0
    print(f"batch (adaptive): wall {1e3 * bw / a.runs:.2f} ms/run, CPU {1e3 * bc / a.runs:.2f} "
          f"ms/run (total {bw:.2f} s wall, {bc:.2f} s CPU); steps/run mean "
          f"{res.accepted_steps.mean():.0f}, max {res.accepted_steps.max()}")
    if a.rk4:
        t0, c0 = time.perf_counter(), time.process_time()
        fx = batch.simulate(spec, gains, q0, integrator="rk4", **kw)
        fw, fc = time.perf_counter() - t0, time.process_time() - c0
        dct = np.abs(fx.convergence_time_s - res.convergence_time_s)
        print(f"batch (fixed-step RK4, before): wall {1e3 * fw / a.runs:.2f} ms/run, CPU "
              f"{1e3 * fc / a.runs:.2f} ms/run; adaptive vs RK4: same verdict "
              f"{int((fx.converged == res.converged).sum())}/{a.runs}, |dt_conv| max "
              f"{np.nanmax(dct):.3f} s, p99 {np.nanpercentile(dct, 99):.3f} s")

    law = _ExactLaw(spec, gains)
    out = []
    t0, c0 = time.perf_counter(), time.process_time()
    cpu_i = np.empty(k)
    for i in range(k):
        ci = time.process_time()
        out.append(ivp_run(law, spec, q0[i], duration, res.dt_s, a.ivp_atol, dtol, vtol))
        cpu_i[i] = time.process_time() - ci
    iw, ic = time.perf_counter() - t0, time.process_time() - c0
    evals = np.array([o["evaluations"] for o in out])
    print(f"solve_ivp LSODA rtol 1e-6 atol {a.ivp_atol:g} (t_eval on the {res.dt_s:g} s grid): "
          f"wall {1e3 * iw / k:.2f} ms/run, CPU {1e3 * ic / k:.2f} ms/run (total {iw:.1f} s); "
          f"CPU per run median {1e3 * np.median(cpu_i):.1f} ms, p90 "
          f"{1e3 * np.percentile(cpu_i, 90):.1f} ms, max {1e3 * cpu_i.max():.0f} ms; "
          f"evaluations/run mean {evals.mean():.0f}, median {np.median(evals):.0f}, max "
          f"{evals.max()}; incomplete {sum(not o['complete'] for o in out)}")
    print(f"ratio per run: wall {(iw / k) / (bw / a.runs):.1f}x, CPU "
          f"{(ic / k) / (bc / a.runs):.1f}x; load average after {os.getloadavg()[0]:.2f}")

    conv_i = np.array([o["converged"] for o in out])
    wrong_i = np.array([o["wrong"] for o in out])
    t_i = np.array([o["time"] for o in out])
    conv_b, wrong_b, t_b = res.converged[:k], res.wrong_orientation[:k], res.convergence_time_s[:k]
    both = conv_i & conv_b
    dt = np.abs(t_b[both] - t_i[both])
    near = res.min_margin_m[:k] <= res.barrier_epsilon_used_m
    print(f"agreement on {k} runs: converged batch {int(conv_b.sum())} / solve_ivp "
          f"{int(conv_i.sum())}, same verdict {int((conv_b == conv_i).sum())}; wrong orientation "
          f"batch {int(wrong_b.sum())} / solve_ivp {int(wrong_i.sum())}")
    if len(dt):
        far = ~near[both]
        print(f"  convergence time |batch - solve_ivp|: median {np.median(dt):.3f} s, p99 "
              f"{np.percentile(dt, 99):.3f} s, max {dt.max():.3f} s; runs away from the "
              f"barrier cap (batch margin > {res.barrier_epsilon_used_m:g} m, "
              f"{int(far.sum())}): max {dt[far].max() if far.any() else float('nan'):.3f} s; "
              f"medians batch {np.median(t_b[both]):.2f} s / solve_ivp {np.median(t_i[both]):.2f}"
              f" s, p90 {np.percentile(t_b[both], 90):.2f} / {np.percentile(t_i[both], 90):.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
