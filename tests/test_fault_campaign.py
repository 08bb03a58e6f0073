"""The fault campaign's 10-run slice (issue 11.6): randomised SITL flights of the shipped
missions, each with injected faults (companion killed or frozen, vehicle killed, 20 % loss,
200 ms delay, NaN/zero telemetry, spoofing node, token flood, malformed flood), must end with
no collision, every surviving vehicle landed and disarmed, nothing left running and every
flight log complete. Runs `benchmarks/fault_campaign.py` as a user would (emulator instances
24-27 and 34-37, Zenoh ports 19150-19249); about 5 min on a quiet 2-core machine."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SEED = 2  # its first 10 runs: all 11 fault kinds, 3 runs with two faults


@pytest.mark.slow
def test_ten_run_fault_campaign_meets_the_targets(tmp_path: Path) -> None:
    out = tmp_path / "campaign"
    res = subprocess.run(
        [sys.executable, str(REPO / "benchmarks/fault_campaign.py"), "--runs", "10", "--seed",
         str(SEED), "--parallel", "2", "--out", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=900, check=False,
    )  # fmt: skip
    assert (out / "campaign.json").is_file(), res.stdout[-3000:] + res.stderr[-3000:]
    data = json.loads((out / "campaign.json").read_text())
    recs = data["records"]
    assert len(recs) == 10
    kinds = {f["kind"] for r in recs for f in r["faults"]}
    assert len(kinds) == 11, kinds  # every fault kind of the campaign
    for r in recs:
        where = f"run {r['index']} ({r['faults']}): {r['misses']}"
        assert all(f["injected_t"] is not None for f in r["faults"]), where
        assert r["collision"] is False, where
        assert r["survivors_landed"], where
        assert r["processes_left"] == [], where
        assert r["data_lost"] == [], where
        assert r["targets_met"], where
    assert res.returncode == 0, res.stderr[-2000:]
