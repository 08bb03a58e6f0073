"""Unit tests of the JSON-lines flight log."""

from __future__ import annotations

import json
import math

import numpy as np

from companion.flightlog import FlightLog, read_log


def test_lines_are_complete_json_and_flushed_immediately(tmp_path):
    log = FlightLog(tmp_path / "logs", 3)
    log.start(mission="m", index=2, rate_hz=50.0, mavlink="udpin://127.0.0.1:14542")
    log.state(
        phase="FORMATION",
        pos=np.array([1.0, 2, 3]),
        vel=[0, 0, 0],
        u=None,
        min_margin_m=math.inf,
        nbr_age_ms={1: 12.5, 2: None},
        period_ms=20.1,
        compute_ms=0.4,
    )
    log.event("neighbour_lost", "agent 2 lost", "FORMATION")
    # readable by another process before close: nothing buffered
    lines = (tmp_path / "logs" / "agent_3.jsonl").read_text().splitlines()
    assert len(lines) == 3
    recs = [json.loads(x) for x in lines]
    assert [r["type"] for r in recs] == ["start", "state", "event"]
    assert all(isinstance(r["t"], float) for r in recs)
    assert recs[0]["agent"] == 3 and recs[0]["index"] == 2 and recs[0]["pid"] > 0
    assert recs[1]["pos"] == [1.0, 2.0, 3.0] and recs[1]["u"] is None
    assert recs[1]["min_margin_m"] is None  # inf is not JSON
    assert recs[1]["nbr_age_ms"] == {"1": 12.5, "2": None}
    assert recs[2]["event"] == "neighbour_lost" and recs[2]["phase"] == "FORMATION"
    log.close()


def test_summary_statistics(tmp_path):
    log = FlightLog(tmp_path, 1)
    for k in range(100):
        log.state(
            phase="FORMATION",
            pos=[0, 0, 0],
            vel=[0, 0, 0],
            u=[0, 0, 0],
            min_margin_m=1.0,
            nbr_age_ms={2: float(k), 3: 1.0},
            period_ms=20.0 + (1.0 if k == 50 else 0.0),
            compute_ms=0.5,
        )
    log.event("stall", "x", "FORMATION")
    log.event("stall", "y", "FORMATION")
    rec = log.summary(ok=True, reason="done", setpoints_sent=100, nominal_rate_hz=50.0)
    log.close()
    assert rec["type"] == "summary" and rec["ok"] is True
    assert math.isclose(rec["control_rate_hz"], 1e3 / 20.01, rel_tol=1e-6)
    assert math.isclose(rec["neighbour_age_ms_p50"], 49.5)
    assert rec["loop_compute_ms_p99"] == 0.5
    assert rec["events"] == {"stall": 2}
    recs = read_log(tmp_path / "agent_1.jsonl")
    last = recs[-1]
    assert last.pop("t") > 0 and last == json.loads(json.dumps(rec))
