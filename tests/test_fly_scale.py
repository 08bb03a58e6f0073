"""`sim-bridge fly` at scale: 16 agents (configs/lattice16.toml) with real emulated vehicles,
real companions, real Zenoh and MAVLink, checked as a user reads report.json.

Slow (one multi-process flight of 16 companions and a 16-vehicle swarm process: `sim-bridge
fly` picks one swarm process from 8 agents). Ports: emulator instances 0-15 and Zenoh
19750-19765 (no other test uses them; CI runs the tests one at a time).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from conftest import REPO_ROOT, run_cli

MISSION = "configs/lattice16.toml"
INSTANCE_BASE = 0
ZENOH_BASE_PORT = 19750
FAILSAFES = ("link_lost", "neighbour_lost", "offboard_lost", "stale_setpoint")


@pytest.mark.slow
@pytest.mark.skipif(
    os.environ.get("FORMATION_SCALE_TESTS") != "1",
    reason="16 agents do not yet fly in real time on a 2-core machine (issue 12: 'agent N lost' "
    "under CPU starvation); run with FORMATION_SCALE_TESTS=1",
)
def test_fly_16_agents_lattice(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = run_cli(
        "sim-bridge", "fly", MISSION, "--out", str(out), "--instance-base", str(INSTANCE_BASE),
        "--zenoh-base-port", str(ZENOH_BASE_PORT), "--no-progress", "--no-plots",
        timeout=600.0,
    )  # fmt: skip
    report = json.loads((out / "report.json").read_text())
    assert proc.returncode == 0, (report.get("reason"), proc.stderr[-2000:])
    assert report["success"] is True, report["reason"]
    assert report["agents"] == 16 and report["converged"] is True
    assert report["volume_signs_ok"] is True
    rate_hz = float((REPO_ROOT / MISSION).read_text().split("rate_hz = ")[1].split()[0])
    per = report["per_agent"]
    assert len(per) == 16
    for agent_id, a in per.items():
        assert a["control_rate_hz"] >= 0.95 * rate_hz, (agent_id, a["control_rate_hz"])
        fired = [e for e in (a.get("events") or {}) if e in FAILSAFES]
        assert fired == [], (agent_id, fired)
    assert report["min_margin_m"] > 0.2, report["min_margin_m"]
