"""Benchmark of the flight log's per-line cost: a state line (write + flush) and an event line
(write + flush + fsync), in microseconds.

Usage (from the repository root):
    python3 benchmarks/bench_flightlog.py [--lines 5000] [--dir /tmp]

The state line is what the 50 Hz control loop writes every step; events (phase changes,
faults) are rare. ``--dir`` chooses the file system (the fsync cost depends on it).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from companion.flightlog import FlightLog  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--lines", type=int, default=5000)
    ap.add_argument("--dir", default=None)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(dir=args.dir) as d:
        log = FlightLog(d, 1)
        state_us, event_us = [], []
        for k in range(args.lines):
            t0 = time.perf_counter()
            log.state(phase="FORMATION", pos=[1.0, 2.0, 3.0], vel=[0.1, 0.2, 0.3],
                      u=[0.0, 0.1, -0.1], min_margin_m=0.8, nbr_age_ms={2: 12.0, 3: 15.0},
                      period_ms=20.0, compute_ms=1.2)
            state_us.append((time.perf_counter() - t0) * 1e6)
            if k % 10 == 0:
                t0 = time.perf_counter()
                log.event("phase", "FORMATION -> HOLD", "HOLD")
                event_us.append((time.perf_counter() - t0) * 1e6)
        log.close()
    for name, v in (("state line (flush)", state_us), ("event line (flush + fsync)", event_us)):
        a = np.asarray(v)
        print(f"{name:28s} n={len(a):5d}  p50 {np.percentile(a, 50):8.1f} us  "
              f"p99 {np.percentile(a, 99):8.1f} us  max {a.max():8.1f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
