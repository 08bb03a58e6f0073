"""How many emulated vehicles run in real time: one process for all, or one process each.

Every vehicle is a full ``sim_bridge.vehicle.EmulatedVehicle`` (airframe at 500 Hz RK4 substeps,
autopilot at the 250 Hz tick, MAVLink endpoint streaming its PX4 default rates over UDP on
loopback), armed and hovering at 2.5 m in HOLD (its own position loops running) after a warm-up.
Ports are a private range (bind 24000+k, send to 25000+k; GCS link off) so the benchmark never
meets a test's vehicles.

A run "sustains real time" when the loop never had to skip ahead (no overrun: the clock never
lagged wall time by 0.1 s) and fewer than 1 % of its ticks started more than 10 ms late (ticks
a few ms late are caught up at once and invisible at the 50 Hz telemetry rate).

    python benchmarks/bench_emulator_vehicles.py                 # all three measurements
    python benchmarks/bench_emulator_vehicles.py --seconds 10 --in-process 1,10,20,30,40,60 \
        --processes 1,4,8,16
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sim_bridge.vehicle import EmulatedVehicle, RealTimeLoop  # noqa: E402

WARMUP_S = 4.0


def run_vehicles(count: int, seconds: float, port_base: int) -> dict:
    """Run ``count`` hovering vehicles in THIS process; real-time statistics as a dict."""
    vehicles = [EmulatedVehicle(k, gcs_port=0, api_bind_port=port_base + k,
                                api_target_port=port_base + 1000 + k) for k in range(count)]
    loop = RealTimeLoop(vehicles)
    try:
        for v in vehicles:
            v.autopilot.update(0.0, v.state_ned())
            assert v.autopilot.arm(0.0).ok and v.autopilot.takeoff(0.0, math.nan).ok
        loop.run(lambda: False, duration_s=WARMUP_S)
        flying = sum(1 for v in vehicles if not v.airframe.on_ground)
        loop.stats = type(loop.stats)()
        cpu0, t0 = time.process_time(), time.monotonic()
        st = loop.run(lambda: False, duration_s=seconds)
        cpu, wall = time.process_time() - cpu0, time.monotonic() - t0
    finally:
        loop.close()
    expected_ticks = wall / loop.dt
    return {
        "vehicles": count,
        "flying": flying,
        "cpu_percent": round(100.0 * cpu / wall, 1),
        "ticks": st.ticks,
        "tick_ratio": round(st.ticks / expected_ticks, 4),
        "overruns": st.overruns,
        "skipped_s": round(st.skipped_s, 3),
        "late_tick_fraction": round(st.late_ticks / max(1, st.ticks), 4),
        "late_10ms_fraction": round(st.late_10ms_ticks / max(1, st.ticks), 4),
        "max_lag_ms": round(st.max_lag_s * 1000.0, 1),
        "real_time": st.overruns == 0 and st.late_10ms_ticks < 0.01 * max(1, st.ticks),
    }


def one_process_each(processes: int, seconds: float) -> dict:
    """``processes`` worker processes with one vehicle each, run at the same time."""
    procs = [subprocess.Popen([sys.executable, __file__, "--worker", "--count", "1", "--seconds",
                               str(seconds), "--port-base", str(24000 + 10 * k)],
                              stdout=subprocess.PIPE, text=True) for k in range(processes)]
    results = []
    for p in procs:
        out, _ = p.communicate(timeout=seconds + WARMUP_S + 60)
        results.append(json.loads(out.strip().splitlines()[-1]))
    return {
        "processes": processes,
        "cpu_percent_each_mean": round(sum(r["cpu_percent"] for r in results) / processes, 1),
        "cpu_percent_total": round(sum(r["cpu_percent"] for r in results), 1),
        "all_real_time": all(r["real_time"] for r in results),
        "overruns_total": sum(r["overruns"] for r in results),
        "late_10ms_fraction_max": max(r["late_10ms_fraction"] for r in results),
        "max_lag_ms": max(r["max_lag_ms"] for r in results),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="measured time per run [s]")
    ap.add_argument("--in-process", default="1,10,20,30,40,50,60,80",
                    help="vehicle counts for the one-process runs")
    ap.add_argument("--processes", default="1,4,8,12,16,24",
                    help="process counts for the one-process-each runs")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--count", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--port-base", type=int, default=24000, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(run_vehicles(args.count, args.seconds, args.port_base)), flush=True)
        return 0
    print("# one vehicle, one process (hovering, PX4 streams):")
    print(json.dumps(run_vehicles(1, args.seconds, 24000)), flush=True)
    print("# N vehicles in one process (one real-time loop):")
    for n in (int(x) for x in args.in_process.split(",") if x):
        print(json.dumps(run_vehicles(n, args.seconds, 24000)), flush=True)
    print("# one process per vehicle, K processes at once:")
    for k in (int(x) for x in args.processes.split(",") if x):
        print(json.dumps(one_process_each(k, args.seconds)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
