"""Benchmark of `companion check` on large formations: wall time and peak memory.

Usage (from the repository root):
    python3 benchmarks/bench_check_scale.py                     # N = 50, 100, 200
    python3 benchmarks/bench_check_scale.py --sizes 200 --repeat 3 --markdown
    python3 benchmarks/bench_check_scale.py --sizes 200 --root /tmp/old --root .   # A/B

For each N it writes a mission (a jittered 3 m cubic lattice shape, edges = "all", spawns on a
2.5 m ground grid) with ``volumes = []`` and with ``volumes = "auto"``, runs
``python3 -m companion check -q FILE`` in a fresh process (what a user runs: imports included)
``--repeat`` times and prints the best wall time, the peak resident memory of that process
(ru_maxrss of the child, from ``os.wait4``) and the verdict line. The machine load (1-min
average) is printed with each row: on a shared machine the wall times scale with it; the
CPU time of the process (user + system, ru_utime + ru_stime of the child) much less, so it is
printed too.
``--root DIR`` (repeatable): check with the code of that source tree (PYTHONPATH=DIR, e.g. an
``git archive`` of an older commit), the trees interleaved run by run so that they share the
machine's load.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

# the same lattice mission the test of the bound on "auto" volumes checks
from tests.test_mission_limits import lattice_mission  # noqa: E402


def run_check(path: Path, root: Path = ROOT) -> tuple[float, float, float, int, str]:
    """(wall s, CPU s, peak RSS MB, exit status, last output line) of one
    `companion check -q` with the code of ``root``."""
    env = dict(os.environ, PYTHONPATH=str(root))
    t0 = time.perf_counter()
    p = subprocess.Popen([sys.executable, "-m", "companion", "check", "-q", str(path)],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, cwd=root)
    assert p.stdout is not None
    text = p.stdout.read().decode(errors="replace")
    _, status, ru = os.wait4(p.pid, 0)  # this child's own rusage (CPU, peak RSS)
    p.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    out = text.strip().splitlines()
    return (wall, ru.ru_utime + ru.ru_stime, ru.ru_maxrss / 1024.0, p.returncode,
            out[-1] if out else "")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[50, 100, 200])
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--markdown", action="store_true")
    ap.add_argument("--root", type=Path, action="append", default=None,
                    help="source tree whose code checks (repeatable; default this one)")
    args = ap.parse_args()
    roots = [r.resolve() for r in (args.root or [ROOT])]
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for n in args.sizes:
            for label, vol in (("none", "[]"), ("auto", '"auto"')):
                path = Path(d) / f"lattice{n}_{label}.toml"
                path.write_text(lattice_mission(n, vol), encoding="utf-8")
                runs: dict[Path, list] = {r: [] for r in roots}
                for _ in range(args.repeat):
                    for r in roots:  # interleaved: the trees share the load
                        runs[r].append(run_check(path, r))
                for r in roots:
                    rr = runs[r]
                    wall = min(x[0] for x in rr)
                    cpu = min(x[1] for x in rr)
                    peak = max(x[2] for x in rr)
                    tree = "" if len(roots) == 1 else r.name
                    rows.append((tree, n, label, wall, cpu, peak, rr[0][3], os.getloadavg()[0]))
                    if not args.markdown:
                        print(f"{tree + ' ' if tree else ''}N={n:4d} volumes={label:4s} "
                              f"{wall:6.2f} s  cpu {cpu:6.2f} s  peak {peak:6.0f} MB  "
                              f"exit {rr[0][3]}  load {rows[-1][7]:.1f}  {rr[0][4][:60]}",
                              flush=True)
    if args.markdown:
        print("| tree | N | volumes | wall s (best) | CPU s (best) | peak RSS MB | exit | load |")
        print("|---|---|---|---|---|---|---|---|")
        for tree, n, label, wall, cpu, peak, code, load in rows:
            print(f"| {tree or '.'} | {n} | {label} | {wall:.2f} | {cpu:.2f} | {peak:.0f} "
                  f"| {code} | {load:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
