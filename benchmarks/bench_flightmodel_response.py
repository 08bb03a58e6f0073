"""CPU cost of flightmodel.response: the vectorised response and point mass per substep, for
batch shapes of (runs, agents), and the emulator's plain-float path per call.

Usage: python3 benchmarks/bench_flightmodel_response.py [--steps 300]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from flightmodel.response import (  # noqa: E402
    ARDUCOPTER,
    PX4_SIH,
    PointMassBatch,
    ResponseBatch,
    ScalarResponse,
)


def per_call_us(fn, n: int) -> float:
    """Best of 3 of the mean CPU time of ``fn()`` over ``n`` calls [us]."""
    best = float("inf")
    for _ in range(3):
        t0 = time.process_time()
        for _ in range(n):
            fn()
        best = min(best, (time.process_time() - t0) / n)
    return best * 1e6


def main() -> int:
    """Print a Markdown table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300, help="substeps per measurement")
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f}; CPU time, best of 3; substep h = 2 ms")
    print("| response | shape | ResponseBatch.command us | PointMassBatch.step us | "
          "PointMassBatch.step ns per vehicle |")
    print("|---|---|---|---|---|")
    rng = np.random.default_rng(0)
    for params in (PX4_SIH, ARDUCOPTER):
        for shape in ((1,), (100, 4), (1000, 4)):
            a = rng.normal(size=shape + (3,))
            r = ResponseBatch(params, shape)
            m = PointMassBatch(params, shape)
            c = per_call_us(lambda r=r, a=a: r.command(a, 0.002), args.steps)
            s = per_call_us(lambda m=m, a=a: m.step(a, 0.002), args.steps)
            n = int(np.prod(shape))
            print(f"| {params.name} | {shape} | {c:.1f} | {s:.1f} | {1e3 * s / n:.0f} |")
    for params in (PX4_SIH, ARDUCOPTER):
        sr = ScalarResponse(params, (0.1, -0.2, 0.03))
        c = per_call_us(lambda sr=sr: sr.shape(1.0, -0.5, 0.2, 0.002), 20 * args.steps)
        print(f"\nScalarResponse.shape ({params.name}, the emulator's per-substep path): "
              f"{c:.2f} us per call")
    return 0


if __name__ == "__main__":
    sys.exit(main())
