"""Write the lattice missions configs/lattice16.toml, lattice32.toml and lattice64.toml.

The N points of the regular tetrahedral (FCC) lattice of ``benchmarks/bench_sitl_scale.py``
(edge 2 m, at most 4 layers), with:

* edges = every pair at 2 m (lattice neighbours) AND at 2 sqrt(2) = 2.83 m (the diagonals of
  the lattice's octahedra). The 2 m graph alone is minimally rigid around each octahedron
  (12 edges on its 6 agents, none of its 4-subsets a clique), so the octahedra can fold:
  the 8-agent lattice of the benchmark settled in a folded local minimum (docs/benchmarks.md,
  "The 8-agent lattice"). With the diagonals every octahedron is a complete graph.
* volumes = "auto": with those edges every agent lies in a tetrahedron whose 6 pairs are edges.
* starts = the target turned 20 deg about z, scaled by 1.3 about its centroid, lifted to
  z >= 3 m, with a seeded +-0.1 m perturbation (the first seed from --seed for which every
  start pair is >= 0.3 m beyond its d_ij (edges) or R_ij (non-neighbours)), so no repulsion
  acts while the agents go to their starts (as configs/pyramid10.toml).
* spawns on a 2.5 m ground grid (columns of ceil(sqrt(N))), centred.

Run:  python3 benchmarks/lattice_configs.py [--out configs] [--sizes 16 32 64]
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_sitl_scale import D, lattice  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
#: rate_hz per size: the issue-12 targets (32 agents at 50 Hz, 64 at 25 Hz); 16 at 25 Hz.
RATE_HZ = {16: 25.0, 32: 50.0, 64: 25.0}
EDGE_MAX_M = D * math.sqrt(2.0) + 1e-6
START_CLEARANCE_M = 0.3


def mission(n: int, rate_hz: float, seed: int = 0) -> str:
    """The TOML text of the ``n``-agent lattice mission (see the module docstring)."""
    rng = np.random.default_rng(seed)
    shape = lattice(n)
    shape -= shape.mean(axis=0) * np.array([1.0, 1.0, 0.0])
    pairs = list(itertools.combinations(range(n), 2))
    dist = {p: float(np.linalg.norm(shape[p[1]] - shape[p[0]])) for p in pairs}
    edges = [p for p in pairs if dist[p] <= EDGE_MAX_M]
    a = math.radians(20.0)
    rot = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0],
                    [0.0, 0.0, 1.0]])  # fmt: skip
    centre = shape.mean(axis=0)
    starts = (shape - centre) @ rot.T * 1.3 + centre
    starts[:, 2] += 3.1 - starts[:, 2].min()
    starts += rng.uniform(-0.1, 0.1, starts.shape)
    for p in pairs:  # the target distance is d_ij for an edge and R_ij for a non-neighbour
        r = float(np.linalg.norm(starts[p[1]] - starts[p[0]]))
        if r < dist[p] + START_CLEARANCE_M:
            raise ValueError(f"lattice{n}: start pair {p} only {r:.2f} m apart (seed {seed})")
    cols = math.ceil(math.sqrt(n))
    rows = math.ceil(n / cols)
    grid = [((c - (cols - 1) / 2) * 2.5, (r - (rows - 1) / 2) * 2.5)
            for r in range(rows) for c in range(cols)][:n]  # fmt: skip
    non = len(pairs) - len(edges)
    lines = [
        f"# {n} agents on the regular tetrahedral (FCC) lattice, edge 2 m (the points of",
        "# benchmarks/bench_sitl_scale.py). Written by benchmarks/lattice_configs.py; see its",
        "# docstring. Edges: every pair at 2 m and at 2.83 m (the octahedra's diagonals: without",
        "# them the octahedra can fold, docs/benchmarks.md \"The 8-agent lattice\"); "
        f"{len(edges)} edges,",
        f"# {non} non-neighbour pairs (>= 3.46 m apart in the target) kept apart by the repulsion.",
        "# Volumes \"auto\": one lattice tetrahedron (all 6 pairs edges) per uncovered agent.",
        "# Starts: the target turned 20 deg, scaled by 1.3, lifted to z >= 3 m, +-0.1 m noise:",
        "# every start pair >= 0.3 m beyond its d_ij or R_ij. Spawns on a 2.5 m ground grid.",
        "",
        "[mission]",
        f'name = "lattice{n}"',
        "duration_s = 90.0",
        f"rate_hz = {rate_hz}",
        "",
        "[phases]",
        "hold_s = 3.0",
        "",
        "[controller]",
        "k_a = 1.0",
        "k_r = 1.0",
        "k_v = 2.0",
        "k_d = 2.0",
    ]
    for k in range(n):
        lines += [
            "",
            "[[agents]]",
            f"id = {k + 1}",
            "start = [" + ", ".join(f"{v:.2f}" for v in starts[k]) + "]",
            f"spawn = [{grid[k][0]:.2f}, {grid[k][1]:.2f}, 0.0]",
        ]
    shape_items = ", ".join(
        f'"{k + 1}" = [' + ", ".join(f"{v:.7f}" for v in shape[k]) + "]" for k in range(n)
    )
    lines += [
        "",
        "[formation]",
        f"shape = {{ {shape_items} }}",
        "edges = [" + ", ".join(f"[{i + 1}, {j + 1}]" for i, j in edges) + "]",
        'volumes = "auto"',
    ]
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=REPO / "configs")
    ap.add_argument("--sizes", type=int, nargs="+", default=sorted(RATE_HZ))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    for n in args.sizes:
        path = args.out / f"lattice{n}.toml"
        for seed in range(args.seed, args.seed + 100):  # the first seed whose starts are clear
            try:
                text = mission(n, RATE_HZ.get(n, 25.0), seed)
                break
            except ValueError as e:
                print(e)
        path.write_text(text)
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
