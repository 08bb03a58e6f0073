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

from companion.flightlog import FlightLog, vec  # noqa: E402

# the line the agent writes every step (companion/step.py log_state): numpy vectors and scalars
STEP = dict(phase="FORMATION", pos=np.array([1.0, 2.0, 3.0]), vel=np.array([0.1, 0.2, 0.3]),
            u=np.array([0.0, 0.1, -0.1]), min_margin_m=np.float64(0.8),
            nbr_age_ms={2: 12.0, 3: 15.0, 4: 9.5}, period_ms=20.1, compute_ms=1.2,
            record_timing=True, override="none", health=3, dist_err=np.float64(0.012),
            vol_err=np.float64(0.03))


def generic_line(log: FlightLog, a: dict) -> None:
    """The state line through the generic write() (recursive clean + json.dumps), as every
    state line was written before the hot path."""
    extra = {k: v for k, v in a.items() if k not in (
        "phase", "pos", "vel", "u", "min_margin_m", "nbr_age_ms", "period_ms", "compute_ms",
        "record_timing")}
    log.write({"type": "state", "phase": a["phase"], "pos": vec(a["pos"]), "vel": vec(a["vel"]),
               "u": vec(a["u"]), "min_margin_m": a["min_margin_m"],
               "nbr_age_ms": {str(k): v for k, v in a["nbr_age_ms"].items()},
               "period_ms": a["period_ms"], "compute_ms": a["compute_ms"], **extra})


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
        # the agent's real state line: the hot path of FlightLog.state vs the generic write(),
        # interleaved (same load); thread CPU time per line
        hot_us, gen_us = [], []
        for _ in range(args.lines):
            t0 = time.thread_time()
            log.state(**STEP)
            hot_us.append((time.thread_time() - t0) * 1e6)
            t0 = time.thread_time()
            generic_line(log, STEP)
            gen_us.append((time.thread_time() - t0) * 1e6)
        lines = log.path.read_text().splitlines()[-2:]
        assert lines[0].split(",", 1)[1] == lines[1].split(",", 1)[1], lines  # same line
        log.close()
    for name, v in (("state line (flush)", state_us), ("event line (flush + fsync)", event_us),
                    ("agent state line, hot (CPU)", hot_us),
                    ("agent state line, generic (CPU)", gen_us)):
        a = np.asarray(v)
        print(f"{name:32s} n={len(a):5d}  p50 {np.percentile(a, 50):8.1f} us  "
              f"p99 {np.percentile(a, 99):8.1f} us  max {a.max():8.1f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
