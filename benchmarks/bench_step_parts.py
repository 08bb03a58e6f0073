"""The step's own-convergence bookkeeping, this tree against a git revision, interleaved.

``companion.step.decide`` judges the agent's own edges and volume tuples every FORMATION/HOLD
step (``guidance.own_errors`` for ``own_convergence`` and the convergence tracker). This times
one step's worth of that work, thread CPU time, for each mission in ``configs/`` given, with
the revision's ``companion/guidance.py`` + ``companion/convergence.py`` (loaded from git; the
revision computed ``own_errors`` twice per step, once per user) against this tree's (once,
batched), checks both give the same errors (rtol 1e-12), and prints the medians.

Run:  python benchmarks/bench_step_parts.py [--against 1c1583e] [--repeat 2000]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from companion import guidance  # noqa: E402
from companion.config import load_mission  # noqa: E402

MISSIONS = ("paper_tetrahedron.toml", "octahedron6.toml", "pyramid10.toml")


def load_old(rev: str, tmp: Path):
    """The revision's guidance module, its own_errors using the revision's convergence."""
    mods = {}
    for name in ("convergence", "guidance"):
        src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:companion/{name}.py"],
                             check=True, capture_output=True, text=True).stdout
        src = src.replace("from companion.convergence import", "from old_convergence import")
        path = tmp / f"old_{name}.py"
        path.write_text(src)
    sys.path.insert(0, str(tmp))
    for name in ("convergence", "guidance"):
        spec = importlib.util.spec_from_file_location(f"old_{name}", tmp / f"old_{name}.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[f"old_{name}"] = mod
        spec.loader.exec_module(mod)
        mods[name] = mod
    return mods["guidance"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--against", default="1c1583e")
    ap.add_argument("--repeat", type=int, default=2000)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as d:
        old = load_old(args.against, Path(d))
        print(f"own-convergence work per step, thread CPU us (median of {args.repeat}); "
              f"load {os.getloadavg()[0]:.1f}")
        for name in MISSIONS:
            m = load_mission(ROOT / "configs" / name)
            spec, n = m.formation_spec(), len(m.agents)
            q = rng.normal(size=(n, 3)) * 2.0
            rel = q - q[0]
            for a, b in zip(old.own_errors(spec, 0, rel), guidance.own_errors(spec, 0, rel),
                            strict=True):
                assert np.allclose(a, b, rtol=1e-12, atol=1e-14)
            t_old, t_new = [], []
            for _ in range(args.repeat):
                t0 = time.thread_time_ns()
                old.own_convergence(spec, 0, rel, 0.01, 0.01)
                old.own_errors(spec, 0, rel)
                t1 = time.thread_time_ns()
                errs = guidance.own_errors(spec, 0, rel)
                guidance.own_convergence(spec, 0, rel, 0.01, 0.01, errors=errs)
                t2 = time.thread_time_ns()
                t_old.append((t1 - t0) / 1e3)
                t_new.append((t2 - t1) / 1e3)
            print(f"  {name:24s} N={n:2d}  {args.against}: {np.median(t_old):6.0f}  "
                  f"this tree: {np.median(t_new):6.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
