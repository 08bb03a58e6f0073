"""Saturation modes on the flip starts: clip / priority / safety filter (double integrator).

Usage (from the repository root):
    python3 benchmarks/bench_saturation.py                 # 20 s, 4 m/s^2, rho = 1
    python3 benchmarks/bench_saturation.py --duration 30 --max-accel 3

Scenario: RECONSTRUCTION S5 starts M- and B- (flips), K4, d = 2 m, rho = 1 m (c = 1 m),
default gains. Two integrations:
1. the batch simulator (RK4, dt = 0.01 s, substeps near contact): unlimited, and limited with
   saturation = "clip", "priority", "safety";
2. a 50 Hz zero-order hold (each agent's command held for 20 ms, as the companion sends it),
   same modes; the safety mode there uses the single-agent ``safe_command`` per agent.
Prints, per start and mode: min over the run of r_ij - c_ij (m), converged (1 % / 2 %),
settle time (s), final volume sign, max |u| (m/s^2), and the safety filter's parameters;
3. the cost of one ``safe_command`` call (K4 agent, 3 neighbours) when inactive and active.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from companion.formation import (  # noqa: E402
    FormationSpec,
    Gains,
    all_control_parts,
    clip_norm,
    saturate_parts,
    signed_volume,
)
from companion.formation.batch import simulate  # noqa: E402
from companion.formation.safety import DEFAULT_SAFETY, safe_command  # noqa: E402

S3 = np.sqrt(3.0)
H = 2.0 * np.sqrt(2.0 / 3.0)
TETRA = np.array([[0, 0, 0], [2, 0, 0], [1, S3, 0], [1, S3 / 3, H]], float)
M_PLUS = np.array([(0, 0, 5), (0.5, 2.6, 5.2), (2.6, 0.4, 4.8), (1, 1, 3.6)], float)
B_PLUS = np.array([(0, 0, 5), (3.5, 0.5, 5.5), (1, 3, 4.5), (1.5, 1.2, 7)], float)
STARTS = {"M-": M_PLUS[[0, 2, 1, 3]], "B-": B_PLUS[[0, 2, 1, 3]]}
MODES = ("none", "clip", "priority", "safety")


def zoh_run(spec: FormationSpec, q0: np.ndarray, mode: str, amax: float, duration: float,
            rate_hz: float = 50.0) -> dict[str, float]:
    """Double integrators with each command held for 1/rate_hz s (exact integration)."""
    gains = Gains()
    dt = 1.0 / rate_hz
    q, p = q0.astype(float).copy(), np.zeros_like(q0, dtype=float)
    c = spec.collision_distance_m
    iu, ju = np.triu_indices(spec.n, 1)
    min_m, umax = np.inf, 0.0
    for _ in range(int(round(duration / dt))):
        rep, oth = all_control_parts(spec, gains, q, p)
        if mode == "none":
            u = rep + oth
        elif mode == "clip":
            u = clip_norm(rep + oth, amax)
        else:
            u = saturate_parts(rep, oth, amax)
            if mode == "safety":
                u = np.array([safe_command(u[i], i, q - q[i], p[i], p, c[i], amax)
                              for i in range(spec.n)])
        umax = max(umax, float(np.linalg.norm(u, axis=-1).max()))
        q = q + dt * p + 0.5 * dt * dt * u
        p = p + dt * u
        r = np.linalg.norm(q[ju] - q[iu], axis=-1)
        min_m = min(min_m, float((r - c[iu, ju]).min()))
    r = np.linalg.norm(q[spec.edges[:, 1]] - q[spec.edges[:, 0]], axis=-1)
    alpha = signed_volume(*q)
    ok = bool(np.all(np.abs(r - spec.distances_m) <= 0.01 * spec.distances_m)
              and abs(alpha - spec.volumes_m3[0]) <= 0.02 * abs(spec.volumes_m3[0]))
    return {"min_margin_m": min_m, "converged": ok, "alpha": alpha, "umax": umax}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--max-accel", type=float, default=4.0)
    ap.add_argument("--rho", type=float, default=1.0)
    a = ap.parse_args()
    spec = FormationSpec.from_shape([1, 2, 3, 4], [a.rho] * 4, TETRA)
    print(f"K4, d = 2 m, rho = {a.rho} m, default gains, limit {a.max_accel} m/s^2, "
          f"{a.duration} s; safety filter: {DEFAULT_SAFETY}")
    q0 = np.stack(list(STARTS.values()))
    print("\n1. batch simulator (RK4 dt = 0.01 s, substeps near contact)")
    print(f"{'start':6s} {'mode':9s} {'min r-c (m)':>12s} {'converged':>9s} {'settle (s)':>10s} "
          f"{'sign ok':>7s} {'max|u|':>7s}")
    for mode in MODES:
        kw = {} if mode == "none" else {"max_accel_mps2": a.max_accel, "saturation": mode}
        for k, name in enumerate(STARTS):
            res = simulate(spec, Gains(), q0[k], duration_s=a.duration, record_run=0,
                           record_every=1, **kw)
            umax = float(np.linalg.norm(res.trajectory.u_mps2, axis=-1).max())
            print(f"{name:6s} {mode:9s} {res.min_margin_m[0]:12.4f} {bool(res.converged[0])!s:>9s} "
                  f"{res.convergence_time_s[0]:10.2f} {bool(res.final_volume_sign_ok[0])!s:>7s} "
                  f"{umax:7.2f}", flush=True)
    print("\n2. 50 Hz zero-order hold (as the companion sends its setpoints)")
    print(f"{'start':6s} {'mode':9s} {'min r-c (m)':>12s} {'converged':>9s} {'alpha end':>10s} "
          f"{'max|u|':>7s}")
    for mode in MODES:
        for name, q in STARTS.items():
            z = zoh_run(spec, q, mode, a.max_accel, a.duration)
            print(f"{name:6s} {mode:9s} {z['min_margin_m']:12.4f} {z['converged']!s:>9s} "
                  f"{z['alpha']:10.4f} {z['umax']:7.2f}", flush=True)
    print("\n3. safe_command cost per call (one K4 agent, 3 neighbours)")
    c = spec.collision_distance_m
    rng = np.random.default_rng(0)
    far = TETRA + rng.normal(0, 0.05, TETRA.shape)
    near = STARTS["B-"].copy()
    near[1] = near[0] + np.array([1.3, 0.0, 0.0])
    for label, q, vel in (("inactive (target shape, at rest)", far, np.zeros((4, 3))),
                          ("active (pair 0.3 m off contact, closing 3 m/s)", near,
                           np.array([[1.5, 0, 0], [-1.5, 0, 0], [0, 0, 0], [0, 0, 0]]))):
        u = np.array([a.max_accel, 0.0, 0.0])
        times = []
        for _ in range(2000):
            t0 = time.perf_counter()
            safe_command(u, 0, q - q[0], vel[0], vel, c[0], a.max_accel)
            times.append(time.perf_counter() - t0)
        us = np.array(times) * 1e6
        p50, p99 = np.percentile(us, [50, 99])
        print(f"{label:48s} p50 {p50:6.1f} us  p99 {p99:6.1f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
