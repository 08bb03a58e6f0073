"""Benchmark of `companion check` on large formations: wall time and peak memory.

Usage (from the repository root):
    python3 benchmarks/bench_check_scale.py                     # N = 50, 100, 200
    python3 benchmarks/bench_check_scale.py --sizes 200 --repeat 3 --markdown

For each N it writes a mission (a jittered 3 m cubic lattice shape, edges = "all", spawns on a
2.5 m ground grid) with ``volumes = []`` and with ``volumes = "auto"``, runs
``python3 -m companion check -q FILE`` in a fresh process (what a user runs: imports included)
``--repeat`` times and prints the best wall time, the peak resident memory of that process
(ru_maxrss of the child) and the verdict line. The machine load (1-min average) is printed
with each row: on a shared machine the times scale with it.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

# the same lattice mission the test of the bound on "auto" volumes checks
from tests.test_mission_limits import lattice_mission  # noqa: E402


def run_check(path: Path) -> tuple[float, float, int, str]:
    """(wall s, peak RSS MB, exit status, last output line) of one `companion check -q`."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "companion", "check", "-q", str(path)],
                       capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    out = (r.stdout + r.stderr).strip().splitlines()
    # ru_maxrss of children is the max over all children so far: report it only if it grew
    return wall, max(peak, before) / 1024.0, r.returncode, out[-1] if out else ""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[50, 100, 200])
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for n in args.sizes:
            for label, vol in (("none", "[]"), ("auto", '"auto"')):
                path = Path(d) / f"lattice{n}_{label}.toml"
                path.write_text(lattice_mission(n, vol), encoding="utf-8")
                runs = [run_check(path) for _ in range(args.repeat)]
                wall = min(r[0] for r in runs)
                peak = max(r[1] for r in runs)
                rows.append((n, label, wall, peak, runs[0][2], os.getloadavg()[0], runs[0][3]))
                if not args.markdown:
                    print(f"N={n:4d} volumes={label:4s} {wall:6.2f} s  peak {peak:6.0f} MB  "
                          f"exit {runs[0][2]}  load {rows[-1][5]:.1f}  {runs[0][3][:70]}",
                          flush=True)
    if args.markdown:
        print("| N | volumes | wall s (best) | peak RSS MB | exit | load |")
        print("|---|---|---|---|---|---|")
        for n, label, wall, peak, code, load, _ in rows:
            print(f"| {n} | {label} | {wall:.2f} | {peak:.0f} | {code} | {load:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
