"""CPU cost of the estimate-error model (flightmodel.estimate) and of the emulator with it.

Measures, on this machine, in one Python process (process CPU time):
1. ``EstimateBatch.advance`` at the 50 Hz estimate rate, for batch shapes () (one emulated
   vehicle), (4,) and (1000, 4) (the flight-model simulator's runs x agents): microseconds per
   call, per vehicle-sample, and per simulated second of one vehicle;
2. one emulated vehicle (``EmulatedVehicle``: autopilot + airframe + telemetry, 250 Hz tick,
   realistic response, hovering in HOLD after a take-off) stepped as fast as possible, CPU per
   simulated second with ``--estimate none`` and ``px4_ekf2``, and with the truth log on.

Uses emulator instance 45 (UDP 127.0.0.1:14625, sends to 14585), no GCS link.

Usage: python3 benchmarks/bench_estimate.py [--seconds 20] [--repeat 3]
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from flightmodel.estimate import PX4_EKF2, EstimateBatch  # noqa: E402
from sim_bridge.vehicle import ESTIMATE_HZ, EmulatedVehicle  # noqa: E402

INSTANCE = 45
TICK_HZ = 250.0


def model_cost(shape: tuple[int, ...], sim_seconds: float) -> float:
    """CPU seconds per advance() call at the 50 Hz estimate rate."""
    b = EstimateBatch(PX4_EKF2, shape, seed=0)
    dt = 1.0 / ESTIMATE_HZ
    n = max(50, int(sim_seconds * ESTIMATE_HZ))
    t0 = time.process_time()
    for _ in range(n):
        b.advance(dt)
    return (time.process_time() - t0) / n


def vehicle_cost(estimate: str, sim_seconds: float, truth: bool) -> float:
    """CPU seconds per simulated second of one emulated vehicle hovering (tick + service)."""
    with tempfile.TemporaryDirectory() as d:
        v = EmulatedVehicle(INSTANCE, "px4", response="realistic", gcs_port=0,
                            estimate=estimate, truth_log=Path(d) / "t.jsonl" if truth else None)
        try:
            dt = 1.0 / TICK_HZ
            assert v.autopilot.arm(0.0).ok and v.autopilot.takeoff(0.0, math.nan).ok
            t = 0.0
            for _ in range(int(12.0 * TICK_HZ)):  # climb and settle in HOLD, not timed
                v.tick(t, dt)
                t += dt
                v.service(t)
            n = int(sim_seconds * TICK_HZ)
            t0 = time.process_time()
            for _ in range(n):
                v.tick(t, dt)
                t += dt
                v.service(t)
            return (time.process_time() - t0) / sim_seconds
        finally:
            v.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated seconds per run")
    ap.add_argument("--repeat", type=int, default=3, help="runs per figure (best is kept)")
    args = ap.parse_args()

    print("1. estimate model, EstimateBatch.advance at 50 Hz (px4_ekf2), best of "
          f"{args.repeat}")
    print(f"{'shape':>10} {'us/call':>10} {'us/vehicle-sample':>18} {'us/vehicle-sim-s':>17}")
    for shape in ((), (4,), (1000, 4)):
        n = math.prod(shape)
        secs = args.seconds if n < 100 else args.seconds / 10
        c = min(model_cost(shape, secs) for _ in range(args.repeat))
        print(f"{str(shape):>10} {c * 1e6:10.1f} {c / n * 1e6:18.2f} "
              f"{c / n * ESTIMATE_HZ * 1e6:17.1f}")

    print(f"\n2. one emulated vehicle, {TICK_HZ:.0f} Hz tick, realistic response, HOLD, "
          f"{args.seconds:g} simulated s, best of {args.repeat}")
    base = None
    for estimate, truth in (("none", False), ("px4_ekf2", False), ("px4_ekf2", True)):
        c = min(vehicle_cost(estimate, args.seconds, truth) for _ in range(args.repeat))
        base = c if base is None else base
        label = f"--estimate {estimate}" + (" --truth-log" if truth else "")
        print(f"{label:>32}: {c * 1e3:6.2f} ms CPU per simulated s ({c * 100:4.1f} % of a core)"
              f", +{(c - base) * 1e3:5.2f} ms vs none")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
