"""Frame conversions at the MAVLink boundary: mission ENU <-> NED, geodetic <-> mission ENU.

Conventions (see DESIGN.md, "Frames and units"):

- **Mission frame**: ENU metres (x east, y north, z up) from the mission origin
  ``(lat_deg, lon_deg, alt_m)`` (alt: metres above mean sea level, treated as ellipsoidal
  height; the origin and every vehicle use the same altitude reference, so the offset cancels).
- **MAVLink local frames** are NED (x north, y east, z down). Velocities and accelerations
  convert by axis swap only: ``n = y_enu, e = x_enu, d = -z_enu``. Positions additionally need
  the vehicle's own origin: use the geodetic functions here instead.
- **Yaw**: NED yaw is measured from north, clockwise seen from above (positive towards east);
  ENU yaw from east, counter-clockwise (positive towards north): ``yaw_ned = pi/2 - yaw_enu``.
  Both are returned wrapped to ``[-pi, pi)``.

This is the one conversion module; every other module goes through it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pymap3d

__all__ = [
    "Origin",
    "as_origin",
    "enu_to_ned",
    "ned_to_enu",
    "geodetic_to_enu",
    "enu_to_geodetic",
    "yaw_enu_to_ned",
    "yaw_ned_to_enu",
    "wrap_pi",
]


@dataclass(frozen=True)
class Origin:
    """Mission origin: latitude and longitude in degrees (WGS-84), altitude in metres AMSL."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lat_deg) and -90.0 <= self.lat_deg <= 90.0):
            raise ValueError(f"origin latitude {self.lat_deg!r} deg is not in [-90, 90]")
        if not (math.isfinite(self.lon_deg) and -180.0 <= self.lon_deg <= 180.0):
            raise ValueError(f"origin longitude {self.lon_deg!r} deg is not in [-180, 180]")
        if not math.isfinite(self.alt_m):
            raise ValueError(f"origin altitude {self.alt_m!r} m is not finite")


def as_origin(origin: Any) -> Origin:
    """Coerce an origin given as :class:`Origin`, a ``(lat, lon, alt)`` sequence, a mapping with
    ``lat``/``lon``/``alt`` keys, or an object with ``lat``/``lon``/``alt`` attributes (the
    mission model's ``m.mission.origin``)."""
    if isinstance(origin, Origin):
        return origin
    if isinstance(origin, dict):
        return Origin(float(origin["lat"]), float(origin["lon"]), float(origin["alt"]))
    if all(hasattr(origin, k) for k in ("lat", "lon", "alt")):
        return Origin(float(origin.lat), float(origin.lon), float(origin.alt))
    lat, lon, alt = origin
    return Origin(float(lat), float(lon), float(alt))


def enu_to_ned(v: Any) -> np.ndarray:
    """ENU vector(s) ``(..., 3)`` (x east, y north, z up) -> NED ``(..., 3)`` (n, e, d).

    Axis swap only (velocities, accelerations, relative positions): ``n = y, e = x, d = -z``.
    Units are unchanged (m, m/s or m/s^2)."""
    a = np.asarray(v, dtype=float)
    if a.shape[-1:] != (3,):
        raise ValueError(f"expected a (..., 3) vector, got shape {a.shape}")
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


def ned_to_enu(v: Any) -> np.ndarray:
    """NED vector(s) ``(..., 3)`` (n, e, d) -> ENU ``(..., 3)``: ``x = e, y = n, z = -d``."""
    a = np.asarray(v, dtype=float)
    if a.shape[-1:] != (3,):
        raise ValueError(f"expected a (..., 3) vector, got shape {a.shape}")
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


def geodetic_to_enu(lat_deg: Any, lon_deg: Any, alt_m: Any, origin: Any) -> np.ndarray:
    """Geodetic position (deg, deg, m AMSL) -> mission ENU metres relative to ``origin``.

    Scalars give shape ``(3,)``; arrays of equal shape ``S`` give ``S + (3,)``."""
    o = as_origin(origin)
    e, n, u = pymap3d.geodetic2enu(
        np.asarray(lat_deg, dtype=float),
        np.asarray(lon_deg, dtype=float),
        np.asarray(alt_m, dtype=float),
        o.lat_deg,
        o.lon_deg,
        o.alt_m,
    )
    return np.stack([np.asarray(e), np.asarray(n), np.asarray(u)], axis=-1).astype(float)


def enu_to_geodetic(p_enu_m: Any, origin: Any) -> tuple[Any, Any, Any]:
    """Mission ENU position(s) ``(..., 3)`` in metres -> ``(lat_deg, lon_deg, alt_m)``.

    Returns floats for a single ``(3,)`` point, arrays of shape ``...`` otherwise."""
    o = as_origin(origin)
    p = np.asarray(p_enu_m, dtype=float)
    if p.shape[-1:] != (3,):
        raise ValueError(f"expected a (..., 3) ENU position, got shape {p.shape}")
    lat, lon, alt = pymap3d.enu2geodetic(
        p[..., 0], p[..., 1], p[..., 2], o.lat_deg, o.lon_deg, o.alt_m
    )
    if p.ndim == 1:
        return float(lat), float(lon), float(alt)
    return np.asarray(lat), np.asarray(lon), np.asarray(alt)


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle in radians to ``[-pi, pi)``."""
    return (float(angle_rad) + math.pi) % (2.0 * math.pi) - math.pi


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """ENU yaw (from east, counter-clockwise, rad) -> NED yaw (from north, clockwise, rad)."""
    return wrap_pi(math.pi / 2.0 - float(yaw_enu_rad))


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """NED yaw (from north, clockwise, rad) -> ENU yaw (from east, counter-clockwise, rad)."""
    return wrap_pi(math.pi / 2.0 - float(yaw_ned_rad))
