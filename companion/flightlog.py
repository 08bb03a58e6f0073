"""The companion's JSON-lines flight log: ``DIR/agent_<id>.jsonl``, one object per line.

Every line is written with one ``write`` of a complete line followed by ``flush``, so a killed
process leaves only complete lines behind (at most the line being written is lost); every
``event`` line (phase changes, faults) and the close are also fsynced, so a power cut or a
kernel crash loses at most the state lines since the last event. Line types
(every line has ``t``, UNIX time in s, and ``type``): ``start``, ``state``, ``event``, ``summary``
(the last line on a clean exit). Field lists are in the contract (docs) and in the methods
below. Non-finite floats are written as ``null`` (strict JSON).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from enum import Enum
from pathlib import Path
from typing import IO, Any

import numpy as np


def _clean(value: Any) -> Any:
    """JSON-safe copy: numpy -> python, NaN/inf -> None, enums -> names."""
    if isinstance(value, float | np.floating):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, np.ndarray):
        return [_clean(v) for v in value.tolist()]
    if isinstance(value, Mapping):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    if hasattr(value, "name") and hasattr(value, "value"):  # Enum
        return value.name
    return value


def vec(v: Sequence[float] | np.ndarray | None) -> list[float | None] | None:
    """A 3-vector as a list of floats (None entries for non-finite), or None."""
    if v is None:
        return None
    return [_clean(float(x)) for x in np.asarray(v, dtype=float).reshape(-1)]


_isfinite = math.isfinite


def _fvec(v: Any) -> list[float | None] | None:
    """:func:`vec` for the state line's hot path: a flat list of Python floats (None for a
    non-finite entry), without the recursive :func:`_clean`."""
    if v is None:
        return None
    xs = v.reshape(-1).tolist() if isinstance(v, np.ndarray) else [float(x) for x in v]
    return [float(x) if _isfinite(x) else None for x in xs]


def _fnum(v: Any) -> Any:
    """A scalar for the state line: finite float/int as is (numpy -> Python), else None."""
    if v is None or isinstance(v, bool):
        return v
    if isinstance(v, int | np.integer | np.bool_):
        return _clean(v)  # IntEnum / IntFlag -> int, as _clean
    if isinstance(v, float):
        return v if _isfinite(v) else None
    if isinstance(v, Enum):
        return v.name
    if isinstance(v, str):
        return v
    f = float(v)
    return f if _isfinite(f) else None


def percentile(values: Iterable[float], q: float) -> float | None:
    """The ``q``-th percentile (0..100) of the finite values, or None if there are none."""
    a = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if a.size == 0:
        return None
    return float(np.percentile(a, q))


_dumps = json.JSONEncoder(allow_nan=False, separators=(",", ":")).encode


class FlightLog:
    """Append-only JSON-lines writer with the summary statistics of the run.

    ``FlightLog(directory, agent_id)`` creates ``directory`` if needed and opens
    ``agent_<id>.jsonl`` for appending (line-buffered, flushed after every line).
    """

    def __init__(self, directory: str | os.PathLike, agent_id: int) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.path = self.directory / f"agent_{agent_id}.jsonl"
        self._fh: IO[str] | None = open(self.path, "a", encoding="utf-8", buffering=1)  # noqa: SIM115
        self.agent_id = agent_id
        self.event_counts: Counter[str] = Counter()
        self.periods_ms: list[float] = []
        self.compute_ms: list[float] = []
        self.nbr_age_ms: list[float] = []
        self.lines = 0

    def write(self, obj: Mapping[str, Any]) -> None:
        """Write one object as one line (``t`` added if missing) and flush it."""
        if self._fh is None:
            return
        rec = {"t": time.time()}
        rec.update(obj)
        line = json.dumps(_clean(rec), allow_nan=False, separators=(",", ":")) + "\n"
        self._fh.write(line)
        self._fh.flush()
        self.lines += 1

    def start(
        self, *, mission: str, index: int, rate_hz: float, mavlink: str, **extra: Any
    ) -> None:
        """The first line: who is flying what."""
        self.write(
            {
                "type": "start",
                "agent": self.agent_id,
                "mission": mission,
                "index": index,
                "rate_hz": rate_hz,
                "mavlink": mavlink,
                "pid": os.getpid(),
                **extra,
            }
        )

    def state(
        self,
        *,
        phase: str,
        pos: Any,
        vel: Any,
        u: Any,
        min_margin_m: float | None,
        nbr_age_ms: Mapping[int, float | None],
        period_ms: float | None,
        compute_ms: float | None,
        record_timing: bool = True,
        **extra: Any,
    ) -> None:
        """One control step: own state (ENU m, m/s), command ``u`` (ENU m/s^2, or None), timing.

        With ``record_timing`` the step's period, compute time and the age of the oldest
        neighbour sample used count in the summary percentiles (formation phases)."""
        if record_timing:
            if period_ms is not None:
                self.periods_ms.append(float(period_ms))
            if compute_ms is not None:
                self.compute_ms.append(float(compute_ms))
            ages = [a for a in nbr_age_ms.values() if a is not None]
            if ages:
                self.nbr_age_ms.append(max(ages))
        if self._fh is None:
            return
        # The hot path (every 50 Hz step): the line built from plain Python values and encoded
        # by the C JSON encoder directly, without the recursive _clean of write(); the same
        # line (keys, order, values) as write() gives. Any other value type takes write().
        try:
            rec = {
                "t": time.time(),
                "type": "state",
                "phase": phase,
                "pos": _fvec(pos),
                "vel": _fvec(vel),
                "u": _fvec(u),
                "min_margin_m": _fnum(min_margin_m),
                "nbr_age_ms": {str(k): _fnum(v) for k, v in nbr_age_ms.items()},
                "period_ms": _fnum(period_ms),
                "compute_ms": _fnum(compute_ms),
            }
            for k, v in extra.items():
                rec[k] = _fnum(v) if not isinstance(v, list | tuple | dict | np.ndarray) \
                    else _clean(v)
            line = _dumps(rec) + "\n"
        except (TypeError, ValueError):
            self.write({"type": "state", "phase": phase, "pos": vec(pos), "vel": vec(vel),
                        "u": vec(u), "min_margin_m": min_margin_m,
                        "nbr_age_ms": {str(k): v for k, v in nbr_age_ms.items()},
                        "period_ms": period_ms, "compute_ms": compute_ms, **extra})
            return
        self._fh.write(line)
        self._fh.flush()
        self.lines += 1

    def sync(self) -> None:
        """Flush and fsync the file: what was written survives a power cut or a kernel crash."""
        if self._fh is None:
            return
        self._fh.flush()
        try:
            os.fsync(self._fh.fileno())
        except OSError:
            pass

    def event(self, event: str, detail: str, phase: str) -> None:
        """Something happened (phase change, failsafe, command...); the line is fsynced
        (events are rare: phase changes, faults; ``benchmarks/bench_flightlog.py``)."""
        self.event_counts[event] += 1
        self.write({"type": "event", "event": event, "detail": detail, "phase": phase})
        self.sync()

    def summary(
        self,
        *,
        ok: bool,
        reason: str,
        setpoints_sent: int,
        nominal_rate_hz: float,
        **extra: Any,
    ) -> dict[str, Any]:
        """The last line of a clean exit; returns what it wrote."""
        p = self.periods_ms
        mean_period = float(np.mean(p)) if p else None
        jitter = [abs(x - 1e3 / nominal_rate_hz) for x in p]
        rec = {
            "type": "summary",
            "agent": self.agent_id,
            "ok": bool(ok),
            "reason": reason,
            "setpoints_sent": int(setpoints_sent),
            "control_rate_hz": (1e3 / mean_period) if mean_period else None,
            "neighbour_age_ms_p50": percentile(self.nbr_age_ms, 50),
            "neighbour_age_ms_p99": percentile(self.nbr_age_ms, 99),
            "loop_compute_ms_p50": percentile(self.compute_ms, 50),
            "loop_compute_ms_p99": percentile(self.compute_ms, 99),
            "period_jitter_ms_p99": percentile(jitter, 99),
            "events": dict(self.event_counts),
            **extra,
        }
        self.write(rec)
        return rec

    def close(self) -> None:
        """Fsync and close the file (idempotent)."""
        if self._fh is not None:
            self.sync()
            self._fh.close()
            self._fh = None


def read_log(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Parse a flight log; raises ValueError naming the line that is not valid JSON."""
    out = []
    with open(path, encoding="utf-8") as fh:
        for n, line in enumerate(fh, 1):
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise ValueError(f"{path}:{n}: not valid JSON: {exc}") from None
    return out
