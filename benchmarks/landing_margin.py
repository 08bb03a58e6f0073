"""Smallest pair margin r_ij - c_ij (m) while a `sim-bridge fly` run lands, from its flight logs.

Usage: python3 benchmarks/landing_margin.py RUN_DIR MISSION.toml

Landing window: from the first state line of any agent in LAND to the end of the logs (every
agent on the ground). Positions are the companions' logged estimates (ENU m), resampled at
0.02 s. Also prints the smallest margin before the landing, each agent's handover event time
(controlled descent -> autopilot LAND) and the landing duration.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from companion.config import load_mission  # noqa: E402
from sitl import report as rpt  # noqa: E402


def main(run_dir: str, mission_path: str) -> int:
    mission = load_mission(Path(mission_path))
    geom = rpt.Geometry.from_spec(mission.formation_spec())
    run = rpt.load_run(Path(run_dir), geom)
    starts = [log.t[k] for log in run.logs for k, p in enumerate(log.phases) if p == "LAND"]
    if not starts or not len(run.t):
        print("no LAND state line in the logs")
        return 1
    t_land = min(starts)
    margins = rpt.pair_margins(run.q, geom.collision_m)
    during = run.t >= t_land
    print(f"landing from t = {t_land - run.t[0]:.1f} s for {run.t[-1] - t_land:.1f} s")
    print(f"smallest pair margin before landing: {margins[~during].min():.3f} m")
    print(f"smallest pair margin during landing: {margins[during].min():.3f} m")
    for log in run.logs:
        hand = [e for e in log.events if e.get("event") == "land_handover"]
        when = f"{hand[0]['t'] - t_land:.1f} s ({hand[0].get('detail')})" if hand else "none"
        print(f"agent {log.agent}: handover {when}, final z {log.pos[-1, 2]:.2f} m")
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 3:
        print(__doc__)
        raise SystemExit(2)
    raise SystemExit(main(sys.argv[1], sys.argv[2]))
