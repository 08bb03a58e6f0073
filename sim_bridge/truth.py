"""Ground-truth log of an emulated vehicle (JSON lines), for the flight report.

The emulator knows what no companion can: where the vehicle really is. With ``--truth-log PATH``
it writes, at ``rate_hz`` (20 Hz by default):

- a first line ``{"type": "truth_start", "instance", "sysid", "autopilot", "response",
  "estimate", "seed", "home": [lat deg, lon deg, alt m AMSL], "frame": "ENU m from home",
  "rate_hz"}``;
- then ``{"type": "truth", "t": UNIX time s, "sim_t": vehicle clock s, "pos": [e, n, u] m,
  "vel": [ve, vn, vu] m/s, "est_pos": [...], "est_vel": [...]}``: true position and velocity
  (ENU from the vehicle's home) and what the autopilot's estimate reported at that moment
  (same frame), plus, when the vehicle gives them, ``"armed"`` (bool), ``"mode"`` (the
  autopilot's mode name) and ``"landed"`` (its land detector's verdict): the fault tests and the
  fault campaign read "landed and disarmed" from here, not from the companion.

Positions are relative to the vehicle's own home; the header's geodetic home converts them to
any frame (``sitl.report`` converts them to the mission's ENU about its origin). ``t`` is
the wall clock, the time base of the companions' flight logs.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import IO, Any

import numpy as np

TRUTH_HZ = 20.0
FLUSH_S = 1.0


def _r(v: Any) -> list[float]:
    return [round(float(x), 4) for x in v]


class TruthLog:
    """Writes one vehicle's truth lines (open at construction; OSError if it cannot)."""

    def __init__(self, path: str | Path, header: dict[str, Any], rate_hz: float = TRUTH_HZ,
                 clock: Any = time.time) -> None:
        self.path = Path(path)
        self._f: IO[str] | None = open(self.path, "w", encoding="utf-8")  # noqa: SIM115
        self.period_s = 1.0 / rate_hz
        self._next_s = 0.0
        self._next_flush = 0.0
        self._clock = clock
        self.lines = 0
        self._write({"type": "truth_start", **header, "frame": "ENU m from home",
                     "rate_hz": rate_hz})

    def _write(self, rec: dict[str, Any]) -> None:
        if self._f is not None:
            self._f.write(json.dumps(rec, separators=(",", ":")) + "\n")

    def due(self, sim_t: float) -> bool:
        """True when a line is due at vehicle time ``sim_t`` s."""
        return self._f is not None and sim_t >= self._next_s

    def write(self, sim_t: float, pos_enu: np.ndarray, vel_enu: np.ndarray,
              est_pos_enu: np.ndarray, est_vel_enu: np.ndarray,
              status: dict[str, Any] | None = None) -> None:
        """Write one line (ENU m, m/s from home; ``status``: armed / mode / landed) and
        schedule the next one."""
        if self._f is None:
            return
        now = self._clock()
        self._next_s += self.period_s
        if self._next_s <= sim_t:  # fell behind (skipped ticks): restart the schedule
            self._next_s = sim_t + self.period_s
        self._write({"type": "truth", "t": round(now, 4), "sim_t": round(sim_t, 4),
                     "pos": _r(pos_enu), "vel": _r(vel_enu), "est_pos": _r(est_pos_enu),
                     "est_vel": _r(est_vel_enu), **(status or {})})
        self.lines += 1
        if now >= self._next_flush:
            self._f.flush()
            self._next_flush = now + FLUSH_S

    def close(self) -> None:
        """Flush and close (idempotent)."""
        if self._f is not None:
            self._f.close()
            self._f = None
