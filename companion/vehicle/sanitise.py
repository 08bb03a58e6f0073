"""Telemetry sanitiser and local->mission offset estimator (pure: no I/O, no clock).

Every telemetry sample passes :class:`TelemetrySanitiser` before it enters an estimate; a
rejected sample is *skipped* (the last good one stays), counted by reason, and never blended.
The caller (:class:`companion.vehicle.mavsdk_link.MavsdkLink`) passes the sample's time: its
receive time (``time.monotonic_ns()``), because MAVSDK's ``PositionVelocityNed`` / ``Position``
structs do not carry the message's ``time_boot_ms``.

Checks, in order (the first failure is the reason; reason names are the counter suffixes):

- ``nonfinite``: a NaN/inf field (position, velocity, lat, lon, alt);
- ``null_island``: lat = lon = 0 (a GNSS receiver without fix, an uninitialised message);
- ``implausible``: |velocity| above ``max_speed_mps`` (the mission's max speed times
  ``margin``), a geodetic position farther than ``max_range_m`` from the mission origin, or a
  local position farther than ``max_range_m`` from the EKF origin;
- ``time_backwards``: a sample time not after the last accepted one of the same stream;
- ``jump``: a position farther from the last accepted one than any vehicle can fly in the
  elapsed time: ``|dp| > v_max dt + a_max dt^2 / 2 + jump_margin_m`` with ``v_max``, ``a_max``
  the mission limits times ``margin``. The bound grows with the time since the last accepted
  sample, so a genuine step (EKF reset, new GNSS fix) is accepted after a bounded time; sooner,
  if ``reseed_after`` consecutive rejected jump samples agree with each other (each within the
  jump bound of the previous one): the stream then re-seeds on the new track (``reseeds``).

:class:`OffsetEstimator` low-pass filters the ENU offset ``global - local`` from sanitised
pairs; a sample farther than ``reseed_m`` from the estimate is an outlier (skipped, counted)
unless ``confirm`` consecutive outliers agree with each other (an EKF reset or a new origin):
then the estimate re-seeds on them. A single bad pair therefore never moves the offset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "REASONS",
    "OffsetEstimator",
    "Plausibility",
    "StreamCheck",
    "TelemetrySanitiser",
]

#: rejection reasons (counter names are ``rejected_<reason>``)
REASONS = ("nonfinite", "null_island", "implausible", "time_backwards", "jump", "zeroed")

#: a local sample of exactly zero position and velocity is a defaulted or zeroed message, not
#: an estimate, once the last accepted position is farther than this from the EKF origin (m)
ZEROED_AWAY_M = 1.0


@dataclass(frozen=True)
class Plausibility:
    """Physical bounds of a vehicle (m, s). ``max_speed_mps`` / ``max_accel_mps2``: the
    mission's limits; ``margin``: factor applied to both (an autopilot may overshoot the
    companion's limits, gusts, estimator noise); ``jump_margin_m``: position noise allowance
    between two samples (GNSS ~ metres); ``max_range_m``: distance from the mission origin
    (geodetic) or the EKF origin (local) beyond which a position is implausible;
    ``reseed_after``: consecutive mutually consistent jump samples that re-seed a stream."""

    max_speed_mps: float = 3.0
    max_accel_mps2: float = 4.0
    margin: float = 3.0
    jump_margin_m: float = 3.0
    max_range_m: float = 20_000.0
    reseed_after: int = 5

    @classmethod
    def from_mission(cls, mission: Any) -> Plausibility:
        """Bounds from a loaded mission's ``[limits]``: max speed and acceleration, and a range
        of ten geofence radii (at least 2 km) around the origin."""
        lim = mission.limits
        return cls(
            max_speed_mps=float(lim.max_speed_mps),
            max_accel_mps2=float(lim.max_accel_mps2),
            max_range_m=max(2000.0, 10.0 * float(lim.geofence_radius_m)),
        )

    @property
    def v_max(self) -> float:
        """Speed bound (m/s) with the margin, at least 20 m/s (a vehicle pushed by wind, or
        falling after a failure, moves faster than the mission's own limit: its telemetry must
        still be believed)."""
        return max(20.0, self.max_speed_mps * self.margin)

    @property
    def a_max(self) -> float:
        """Acceleration bound (m/s^2) with the margin, at least 20 m/s^2 (2 g)."""
        return max(20.0, self.max_accel_mps2 * self.margin)

    def jump_bound_m(self, dt_s: float) -> float:
        """Largest plausible position change (m) in ``dt_s`` seconds."""
        dt = max(0.0, dt_s)
        return self.v_max * dt + 0.5 * self.a_max * dt * dt + self.jump_margin_m


@dataclass
class StreamCheck:
    """Per-stream state: the last accepted sample and the candidate track of rejected jumps."""

    name: str
    last_t_ns: int | None = None
    last_pos: np.ndarray | None = None
    cand_t_ns: int | None = None
    cand_pos: np.ndarray | None = None
    cand_n: int = 0


@dataclass
class TelemetrySanitiser:
    """Checks the local (LOCAL_POSITION_NED) and global (GLOBAL_POSITION_INT) samples.

    :meth:`check_local` / :meth:`check_global` return None (accepted: the caller may use the
    sample) or the rejection reason (one of :data:`REASONS`; the caller skips the sample).
    ``counters``: ``telemetry_rejected``, ``rejected_<reason>``, ``telemetry_reseeds``."""

    limits: Plausibility = field(default_factory=Plausibility)
    counters: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for k in ("telemetry_rejected", *(f"rejected_{r}" for r in REASONS), "telemetry_reseeds"):
            self.counters.setdefault(k, 0)
        self._local = StreamCheck("local")
        self._global = StreamCheck("global")

    def check_local(self, t_ns: int, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray) -> str | None:
        """A LOCAL_POSITION_NED sample (NED m and m/s from the EKF origin, ``t_ns`` ns)."""
        p = np.asarray(pos_ned_m, dtype=float)
        v = np.asarray(vel_ned_mps, dtype=float)
        lim = self.limits
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
            return self._reject("nonfinite")
        if float(np.linalg.norm(v)) > lim.v_max or float(np.linalg.norm(p)) > lim.max_range_m:
            return self._reject("implausible")
        last = self._local.last_pos
        if (not np.any(p) and not np.any(v) and last is not None
                and float(np.linalg.norm(last)) > ZEROED_AWAY_M):
            # exact zeros away from the origin: never an estimate, and never a track to re-seed
            # on (a burst of them would otherwise pass as an EKF reset after reseed_after)
            return self._reject("zeroed")
        return self._track(self._local, t_ns, p)

    def check_global(self, t_ns: int, lat_deg: float, lon_deg: float, alt_m: float,
                     enu_m: np.ndarray | None = None) -> str | None:
        """A GLOBAL_POSITION_INT sample (deg, deg, m AMSL). ``enu_m``: the same position in the
        mission ENU frame (m; the caller converts, this module has no geodesy); without it only
        the finiteness and null-island checks run."""
        if not all(math.isfinite(x) for x in (lat_deg, lon_deg, alt_m)):
            return self._reject("nonfinite")
        if lat_deg == 0.0 and lon_deg == 0.0:
            return self._reject("null_island")
        if not (-90.0 <= lat_deg <= 90.0 and -180.0 <= lon_deg <= 180.0):
            return self._reject("implausible")
        if enu_m is None:
            return None
        e = np.asarray(enu_m, dtype=float)
        if not np.all(np.isfinite(e)):
            return self._reject("nonfinite")
        if float(np.linalg.norm(e)) > self.limits.max_range_m:
            return self._reject("implausible")
        return self._track(self._global, t_ns, e)

    def _reject(self, reason: str) -> str:
        self.counters["telemetry_rejected"] += 1
        self.counters[f"rejected_{reason}"] += 1
        return reason

    def _track(self, s: StreamCheck, t_ns: int, p: np.ndarray) -> str | None:
        lim = self.limits
        if s.last_t_ns is None or s.last_pos is None:
            s.last_t_ns, s.last_pos = t_ns, p.copy()
            return None
        if t_ns <= s.last_t_ns:
            return self._reject("time_backwards")
        dt = (t_ns - s.last_t_ns) * 1e-9
        if float(np.linalg.norm(p - s.last_pos)) <= lim.jump_bound_m(dt):
            s.last_t_ns, s.last_pos = t_ns, p.copy()
            s.cand_n = 0
            return None
        # a jump: does it continue a consistent candidate track?
        if (s.cand_n > 0 and s.cand_t_ns is not None and s.cand_pos is not None
                and t_ns > s.cand_t_ns
                and float(np.linalg.norm(p - s.cand_pos))
                <= lim.jump_bound_m((t_ns - s.cand_t_ns) * 1e-9)):
            s.cand_n += 1
        else:
            s.cand_n = 1
        s.cand_t_ns, s.cand_pos = t_ns, p.copy()
        if s.cand_n >= lim.reseed_after:
            s.last_t_ns, s.last_pos = t_ns, p.copy()
            s.cand_n = 0
            self.counters["telemetry_reseeds"] += 1
            return None
        return self._reject("jump")


@dataclass
class OffsetEstimator:
    """Low-pass estimate of the ENU offset (m) from the EKF's local frame to the mission frame.

    :meth:`update` takes one offset sample ``global_enu - local_enu`` (m, ENU) and returns
    True if it was used. ``alpha``: low-pass weight of a new sample; ``reseed_m``: distance
    from the estimate beyond which a sample is an outlier; ``confirm``: consecutive outliers
    within ``reseed_m`` of each other that re-seed the estimate (EKF reset, new origin).
    ``counters``: ``offset_outliers``, ``offset_reseeds``."""

    alpha: float = 0.2
    reseed_m: float = 2.0
    confirm: int = 3
    counters: dict[str, int] = field(default_factory=dict)
    value: np.ndarray | None = field(default=None, init=False)
    _cand: list[np.ndarray] = field(default_factory=list, init=False, repr=False)

    def __post_init__(self) -> None:
        self.counters.setdefault("offset_outliers", 0)
        self.counters.setdefault("offset_reseeds", 0)

    def update(self, sample_enu_m: np.ndarray) -> bool:
        """Fold one offset sample (ENU m) into the estimate; False if it was skipped."""
        s = np.asarray(sample_enu_m, dtype=float).reshape(3)
        if not np.all(np.isfinite(s)):
            self.counters["offset_outliers"] += 1
            return False
        if self.value is None:
            self.value = s.copy()
            return True
        if float(np.linalg.norm(s - self.value)) <= self.reseed_m:
            self.value = self.value + self.alpha * (s - self.value)
            self._cand.clear()
            return True
        if self._cand and float(np.linalg.norm(s - self._cand[-1])) > self.reseed_m:
            self._cand.clear()
        self._cand.append(s)
        if len(self._cand) >= self.confirm:
            self.value = np.mean(self._cand, axis=0)
            self._cand.clear()
            self.counters["offset_reseeds"] += 1
            return True
        self.counters["offset_outliers"] += 1
        return False
