"""Multi-host SITL: neighbour age within a host and across Zenoh routers (`fly --hosts 3`).

Flies each mission once with ``sim-bridge fly MISSION --hosts K`` (K hosts as network
namespaces, one `companion router` each, routers connected to each other, the agents split in
contiguous blocks, companions in client mode under their host's router; sitl/hosts.py), one
flight at a time, and prints per mission: the outcome, the hosts, the neighbour age (ms, the
age of the latest sample of each peer at each control step of the formation phases, pooled
over agents) of peers on the same host (one router) and on another host (two routers), the
control rate and the load average before and after the flight. Needs root.

The vehicle mode is the launcher's automatic one: one emulator process per vehicle below 8
agents, else one ``sim-bridge swarm`` process per host at a 100 Hz tick.

Run:  sudo python3 benchmarks/bench_hosts.py [--hosts 3] [--missions configs/a.toml,...]
      [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_MISSIONS = "configs/paper_tetrahedron.toml,configs/pyramid10.toml"


def fly_once(mission: Path, hosts: int, out: Path, instance_base: int) -> dict:
    """One `sim-bridge fly --hosts` flight; the report plus the load and wall time."""
    import tomllib

    n = len(tomllib.loads(mission.read_text()).get("agents", []))
    cmd = [sys.executable, "-m", "sim_bridge", "fly", str(mission), "--hosts", str(hosts),
           "--instance-base", str(instance_base), "--out", str(out), "--no-progress",
           "--no-plots"]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    load0 = os.getloadavg()
    t0 = time.monotonic()
    res = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    wall = time.monotonic() - t0
    load1 = os.getloadavg()
    report = json.loads((out / "report.json").read_text())
    return {"mission": mission.name, "agents": n, "exit": res.returncode, "wall_s": wall,
            "load_before": load0, "load_after": load1, "report": report,
            "stderr_tail": res.stderr.strip().splitlines()[-1:]}  # fmt: skip


def fmt(v: float | None, spec: str = ".1f") -> str:
    return "-" if v is None else f"{v:{spec}}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hosts", type=int, default=3)
    ap.add_argument("--missions", default=DEFAULT_MISSIONS)
    ap.add_argument("--instance-base", type=int, default=12,
                    help="emulator instance of the first agent (ports private to the hosts)")
    ap.add_argument("--json", type=Path, default=None, help="write the rows here")
    ap.add_argument("--keep", type=Path, default=None, metavar="DIR",
                    help="keep the run directories in DIR (default: a temporary folder)")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_hosts_") as tmp_dir:
        tmp = args.keep or tmp_dir
        for k, m in enumerate(args.missions.split(",")):
            mission = (ROOT / m) if not Path(m).is_absolute() else Path(m)
            row = fly_once(mission, args.hosts, Path(tmp) / f"run{k}", args.instance_base)
            rows.append(row)
            r = row["report"]
            rates = [a.get("control_rate_hz") for a in r["per_agent"].values()
                     if a.get("control_rate_hz") is not None]  # fmt: skip
            print(f"{row['mission']}: {row['agents']} agents on {args.hosts} hosts "
                  f"{r.get('hosts')}: {'SUCCESS' if r['success'] else 'FAILED: ' + r['reason']}")
            print(f"  neighbour age within a host  p50 "
                  f"{fmt(r.get('neighbour_age_ms_within_host_p50'))} ms, p99 "
                  f"{fmt(r.get('neighbour_age_ms_within_host_p99'))} ms "
                  f"({r.get('neighbour_age_samples_within_host')} samples)")
            print(f"  neighbour age across routers p50 "
                  f"{fmt(r.get('neighbour_age_ms_across_routers_p50'))} ms, p99 "
                  f"{fmt(r.get('neighbour_age_ms_across_routers_p99'))} ms "
                  f"({r.get('neighbour_age_samples_across_routers')} samples)")
            print(f"  control rate {fmt(min(rates) if rates else None)}-"
                  f"{fmt(max(rates) if rates else None)} Hz; converged "
                  f"{r.get('converged')} in {fmt(r.get('convergence_time_s'))} s; min margin "
                  f"{fmt(r.get('min_margin_m'), '.3f')} m; wall {row['wall_s']:.0f} s; load "
                  f"average {row['load_before'][0]:.1f} before, {row['load_after'][0]:.1f} after "
                  f"(1 min); namespaces removed {r.get('namespaces_removed')}")
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2, default=str) + "\n")
    return 0 if all(row["report"]["success"] for row in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
