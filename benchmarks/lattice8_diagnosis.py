"""Why the 8-agent lattice of bench_sitl_scale.py can end away from its target.

Writes that mission (``bench_sitl_scale.mission_toml(8, ...)``), simulates R runs of the
paper model from seeded random starts (``companion.formation.batch``, the defaults of
``companion simulate``), then re-integrates every run not converged at ``duration_s`` for
``--long`` more seconds with LSODA (exact law) and classifies its end: converged late (a slow
mode) or a stable wrong equilibrium (|grad P| ~ 0, P > 0, Hessian of P positive semidefinite
with only the 6 rigid-motion zeros). For each wrong equilibrium it prints the volume-tuple
signs of the 4-subsets whose sign changed (the folded hinges).

Run:  python3 benchmarks/lattice8_diagnosis.py [--runs 50] [--seed 1] [--long 300] [--mission F]
"""

from __future__ import annotations

import argparse
import itertools
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))
from bench_sitl_scale import mission_toml  # noqa: E402

from companion.config import load_mission  # noqa: E402
from companion.formation import batch, law  # noqa: E402
from companion.formation.volume import signed_volume  # noqa: E402


def hessian(spec, gains, q: np.ndarray, h: float = 1e-5) -> np.ndarray:  # noqa: ANN001
    """Hessian of P at q (3N x 3N) by central differences of u = -grad P (p = 0)."""
    n = spec.n
    x = q.reshape(-1)
    H = np.zeros((3 * n, 3 * n))
    zero = np.zeros((n, 3))
    for k in range(3 * n):
        e = np.zeros(3 * n)
        e[k] = h
        up = law.all_controls(spec, gains, (x + e).reshape(n, 3), zero).reshape(-1)
        um = law.all_controls(spec, gains, (x - e).reshape(n, 3), zero).reshape(-1)
        H[:, k] = -(up - um) / (2 * h)
    return (H + H.T) / 2


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--half-width", type=float, default=3.0)
    ap.add_argument("--long", type=float, default=300.0)
    ap.add_argument("--mission", type=Path, default=None, help="default: the benchmark's")
    args = ap.parse_args()
    from scipy.integrate import solve_ivp

    path = args.mission
    if path is None:
        path = Path(tempfile.mkdtemp()) / "lattice8.toml"
        path.write_text(mission_toml(8, 50.0, 15.0))
    m = load_mission(path)
    spec, gains = m.formation_spec(), m.gains()
    n = spec.n
    q0 = batch.random_starts(spec, args.runs, seed=args.seed, half_width_m=args.half_width)
    r = batch.simulate(spec, gains, q0, duration_s=m.mission.duration_s)
    s = r.summary()
    print(f"{path.name}: {s['converged']}/{s['runs']} converged in {m.mission.duration_s:g} s, "
          f"median {s['median_convergence_time_s']}, collisions {s['collisions']}")
    shape = np.asarray(spec.target_enu_m)

    def rhs(_t: float, y: np.ndarray) -> np.ndarray:
        q, p = y[: 3 * n].reshape(n, 3), y[3 * n:].reshape(n, 3)
        return np.concatenate([p.reshape(-1), law.all_controls(spec, gains, q, p).reshape(-1)])

    late = stuck = 0
    for k in np.flatnonzero(~r.converged):
        y0 = np.concatenate([r.final_q_m[k].reshape(-1), r.final_p_mps[k].reshape(-1)])
        sol = solve_ivp(rhs, (0.0, args.long), y0, method="LSODA", rtol=1e-9, atol=1e-10)
        q = sol.y[: 3 * n, -1].reshape(n, 3)
        err = np.abs(np.linalg.norm(q[spec.edges[:, 1]] - q[spec.edges[:, 0]], axis=1)
                     - spec.distances_m).max()  # fmt: skip
        if err < 0.02:
            late += 1
            continue
        stuck += 1
        ev = np.linalg.eigvalsh(hessian(spec, gains, q))
        grad = np.abs(law.all_controls(spec, gains, q, np.zeros((n, 3)))).max()
        flips = [
            tuple(spec.ids[v] for v in t) for t in itertools.combinations(range(n), 4)
            if abs(signed_volume(*(shape[v] for v in t))) > 0.1
            and np.sign(signed_volume(*(q[v] for v in t))) != np.sign(
                signed_volume(*(shape[v] for v in t)))
        ]  # fmt: skip
        pot = float(law.potential(spec, gains, q))
        print(f"run {k}: stuck, max edge error {err:.3f} m, P = {pot:.3f}, |grad P| {grad:.1e}, "
              f"Hessian eigenvalues (lowest 8) {np.round(ev[:8], 4).tolist()}, "
              f"{len(flips)} 4-subsets with flipped sign, e.g. {flips[:4]}")
    print(f"not converged at {m.mission.duration_s:g} s: {late} converge later "
          f"(within {args.long:g} s more), {stuck} stay at a wrong equilibrium")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
