"""The flight log's state line (the 50 Hz hot path) is the same line the generic writer gives."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from companion.flightlog import FlightLog, vec
from companion.status import Phase


def generic(log: FlightLog, **a) -> None:
    keys = ("phase", "pos", "vel", "u", "min_margin_m", "nbr_age_ms", "period_ms", "compute_ms")
    log.write({"type": "state", "phase": a["phase"], "pos": vec(a["pos"]), "vel": vec(a["vel"]),
               "u": vec(a["u"]), "min_margin_m": a["min_margin_m"],
               "nbr_age_ms": {str(k): v for k, v in a["nbr_age_ms"].items()},
               "period_ms": a["period_ms"], "compute_ms": a["compute_ms"],
               **{k: v for k, v in a.items() if k not in keys}})


def test_state_line_equals_the_generic_line_for_numpy_and_non_finite_values(
    tmp_path: Path,
) -> None:
    cases = [
        dict(phase="FORMATION", pos=np.array([1.0, np.nan, 3.0]), vel=[0.1, 0.2, np.float64(0.3)],
             u=None, min_margin_m=np.float64(0.8), nbr_age_ms={2: 12.0, 3: None, 4: np.inf},
             period_ms=20.0, compute_ms=1.2, override="none", health=np.int64(3),
             dist_err=np.float64(np.inf), vol_err=0.01, ph=Phase.HOLD, lst=[1, np.nan],
             flag=np.bool_(True)),
        dict(phase="HOLD", pos=np.zeros(3), vel=np.ones(3), u=np.array([0.0, -0.5, 2.0]),
             min_margin_m=None, nbr_age_ms={}, period_ms=None, compute_ms=np.float32(0.5),
             health=7, dist_err=None, vol_err=np.float64(-np.nan)),
    ]
    log = FlightLog(tmp_path, 1)
    for a in cases:
        log.state(**a)
        generic(log, **a)
    log.close()
    lines = (tmp_path / "agent_1.jsonl").read_text().splitlines()
    assert len(lines) == 2 * len(cases)
    for hot, ref in zip(lines[::2], lines[1::2], strict=True):
        assert hot.split(",", 1)[1] == ref.split(",", 1)[1]  # all but the time: same bytes
        rec = json.loads(hot)  # strict JSON: NaN / inf written as null
        assert rec["type"] == "state"
    assert json.loads(lines[0])["pos"] == [1.0, None, 3.0]
    assert json.loads(lines[0])["health"] == 3 and json.loads(lines[0])["ph"] == int(Phase.HOLD)
    assert len(log.periods_ms) == 1 and len(log.compute_ms) == 2  # the summary's statistics
