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


def _campaign_module():  # noqa: ANN202
    import importlib.util

    spec = importlib.util.spec_from_file_location("fault_campaign",
                                                  REPO / "benchmarks/fault_campaign.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["fault_campaign"] = mod  # dataclasses look their module up
    assert spec.loader is not None
    spec.loader.exec_module(mod)
    return mod


def test_plan_is_reproducible_and_covers_every_fault() -> None:
    fc = _campaign_module()
    a = fc.make_plan(22, 5, fc.MISSIONS, fc.FAULTS)
    b = fc.make_plan(22, 5, fc.MISSIONS, fc.FAULTS)
    assert a == b
    assert a != fc.make_plan(22, 6, fc.MISSIONS, fc.FAULTS)
    for block in (a[:11], a[11:]):  # every kind once per len(FAULTS) runs (first faults)
        assert sorted(r.faults[0].kind for r in block) == sorted(fc.FAULTS)
    for r in a:
        assert len({f.agent for f in r.faults}) == len(r.faults)  # distinct targets
        assert all(fc.FORMATION_DELAY_S[0] <= f.delay_s <= fc.FORMATION_DELAY_S[1]
                   for f in r.faults)


def test_fly_vehicle_args_bad_input_is_one_line_and_exit_2(tmp_path: Path) -> None:
    from conftest import run_cli

    for args, msg in [(["--vehicle-args", "9=--link-loss 0.2"], "agent 9 is not in the mission"),
                      (["--vehicle-args", "2"], "is not ID=ARGS"),
                      (["--vehicle-args", "2=--link-loss 0.2", "--vehicles-in-one-process"],
                       "one emulator process per vehicle")]:
        res = run_cli("sim-bridge", "fly", "configs/paper_tetrahedron.toml", "--out",
                      str(tmp_path / "run"), *args, timeout=60)
        assert res.returncode == 2, res.stderr
        assert msg in res.stderr and "Traceback" not in res.stderr
        assert len(res.stderr.strip().splitlines()) == 1
