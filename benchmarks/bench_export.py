"""Benchmark of `sim-bridge report DIR --export mcap|csv`: wall and CPU time, output size.

Usage (from the repository root):
    python3 benchmarks/bench_export.py --run DIR            # a real run directory
    python3 benchmarks/bench_export.py [--agents 4] [--duration 60]   # a synthetic run

The synthetic run is written with the real writers (companion.flightlog.FlightLog at 50 Hz,
every line a state line as in the formation phases, an event every 5 s; sim_bridge.truth.TruthLog
at 20 Hz) into a temporary folder, with the paper mission's origin. CPU time (process time) is
the figure to compare on a shared machine; the wall time depends on the load.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pymap3d

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from companion import flightlog  # noqa: E402
from companion.config import load_mission  # noqa: E402
from sim_bridge.truth import TruthLog  # noqa: E402
from sitl.export import export_run  # noqa: E402

T0 = 1_797_000_000.0


class _Clock:
    def __init__(self) -> None:
        self.now = T0

    def time(self) -> float:
        return self.now


def synthetic_run(d: Path, agents: int, duration_s: float) -> int:
    """Write ``agents`` flight logs and truth logs of ``duration_s`` s; returns the lines."""
    mission = ROOT / "configs" / "paper_tetrahedron.toml"
    shutil.copy(mission, d / "mission.toml")
    o = load_mission(mission).mission.origin
    rng = np.random.default_rng(1)
    clock = _Clock()
    real_time = flightlog.time
    flightlog.time = clock  # type: ignore[assignment]  # every line's t from the clock
    lines = 0
    try:
        ids = list(range(1, agents + 1))
        for i in ids:
            log = flightlog.FlightLog(d, i)
            clock.now = T0
            log.start(mission="bench", index=i - 1, rate_hz=50.0, mavlink="udpin://x")
            for k in range(int(duration_s * 50)):
                clock.now = T0 + 0.02 * k + 0.001 * i
                if k % 250 == 0:
                    log.event("phase", "FORMATION -> HOLD", "HOLD")
                log.state(phase="FORMATION", pos=rng.normal(size=3), vel=rng.normal(size=3),
                          u=rng.normal(size=3), min_margin_m=0.8,
                          nbr_age_ms={j: float(rng.uniform(0, 40)) for j in ids if j != i},
                          period_ms=20.0, compute_ms=1.2, override="none", health=31,
                          dist_err=0.01, vol_err=0.02, record_timing=False)
            log.summary(ok=True, reason="bench", setpoints_sent=k, nominal_rate_hz=50.0)
            lines += log.lines
            log.close()
            home = pymap3d.enu2geodetic(2.0 * i, 0.0, 0.0, o.lat, o.lon, o.alt)
            ticks = iter(T0 + 0.05 * k for k in range(10**7))
            tl = TruthLog(d / f"truth_{i}.jsonl", {"home": [float(v) for v in home]},
                          clock=lambda c=ticks: next(c))
            for k in range(int(duration_s * 20)):
                p = rng.normal(size=3)
                tl.write(0.05 * k, p, p, p, p, {"armed": True, "mode": "OFFBOARD",
                                                "landed": False})
            lines += tl.lines + 1
            tl.close()
    finally:
        flightlog.time = real_time  # type: ignore[assignment]
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", type=Path, default=None, help="a run directory (else synthetic)")
    ap.add_argument("--agents", type=int, default=4)
    ap.add_argument("--duration", type=float, default=60.0, help="synthetic flight, s")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if args.run is not None:
            run = args.run
            lines = sum(sum(1 for _ in open(p)) for p in run.glob("*_*.jsonl"))
            what = str(run)
        else:
            run = Path(tmp) / "run"
            run.mkdir()
            lines = synthetic_run(run, args.agents, args.duration)
            what = f"synthetic {args.agents} agents x {args.duration:g} s"
        size = sum(p.stat().st_size for p in run.glob("*_*.jsonl"))
        print(f"{what}: {lines} log lines, {size / 1e6:.1f} MB of JSON lines; "
              f"load average {os.getloadavg()[0]:.1f}")
        for fmt in ("mcap", "csv"):
            out = Path(tmp) / f"out.{fmt}"
            c0, w0 = time.process_time(), time.perf_counter()
            res = export_run(run, fmt, out)
            cpu, wall = time.process_time() - c0, time.perf_counter() - w0
            osize = sum(p.stat().st_size for p in res.files)
            unit = "messages" if fmt == "mcap" else "rows"
            print(f"  {fmt:4s}: cpu {cpu:6.2f} s  wall {wall:6.2f} s  {res.messages} {unit}  "
                  f"{osize / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
