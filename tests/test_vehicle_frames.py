"""Frame conversions at the MAVLink boundary (companion/vehicle/frames.py): both ways, round
trips, geographic meaning of the axes, and chirality."""

from __future__ import annotations

import math

import numpy as np
import pymap3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.vehicle.frames import (
    Origin,
    as_origin,
    enu_to_geodetic,
    enu_to_ned,
    geodetic_to_enu,
    ned_to_enu,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
)

ZURICH = Origin(47.397742, 8.545594, 488.0)  # PX4 SITL default home
MEXICO = Origin(19.3326, -99.1840, 2240.0)
SOUTH = Origin(-33.8688, 151.2093, 20.0)
ORIGINS = [ZURICH, MEXICO, SOUTH]

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite)


def signed_volume(p: np.ndarray) -> float:
    """Signed volume of tetrahedron p (4, 3): det of edge vectors / 6."""
    return float(np.linalg.det(np.stack([p[1] - p[0], p[2] - p[0], p[3] - p[0]])) / 6.0)


def test_up_acceleration_becomes_negative_down() -> None:
    assert enu_to_ned([0.0, 0.0, 1.0]).tolist() == [0.0, 0.0, -1.0]


def test_axis_swap_each_axis() -> None:
    assert enu_to_ned([1.0, 0.0, 0.0]).tolist() == [0.0, 1.0, 0.0]  # east -> e
    assert enu_to_ned([0.0, 1.0, 0.0]).tolist() == [1.0, 0.0, 0.0]  # north -> n
    assert ned_to_enu([1.0, 2.0, 3.0]).tolist() == [2.0, 1.0, -3.0]


def test_axis_swap_batched_and_shape_checked() -> None:
    v = np.arange(12.0).reshape(4, 3)
    out = enu_to_ned(v)
    assert out.shape == (4, 3)
    assert np.array_equal(out[2], enu_to_ned(v[2]))
    with pytest.raises(ValueError):
        enu_to_ned([1.0, 2.0])


@given(vec3)
def test_axis_swap_round_trip(v: tuple[float, float, float]) -> None:
    assert np.array_equal(ned_to_enu(enu_to_ned(v)), np.asarray(v))
    assert np.array_equal(enu_to_ned(ned_to_enu(v)), np.asarray(v))


def test_axis_swap_is_a_proper_rotation() -> None:
    """ENU -> NED keeps handedness (det +1), so signed volumes keep their sign."""
    m = np.stack([enu_to_ned(e) for e in np.eye(3)], axis=1)
    assert np.linalg.det(m) == pytest.approx(1.0)
    tet = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    assert signed_volume(enu_to_ned(tet)) == pytest.approx(signed_volume(tet))


@pytest.mark.parametrize("origin", ORIGINS)
def test_origin_maps_to_zero(origin: Origin) -> None:
    p = geodetic_to_enu(origin.lat_deg, origin.lon_deg, origin.alt_m, origin)
    assert p.shape == (3,)
    assert np.allclose(p, 0.0, atol=1e-6)


@pytest.mark.parametrize("origin", ORIGINS)
def test_axes_have_geographic_meaning(origin: Origin) -> None:
    """North of the origin is +y, east is +x, above is +z (metres, roughly the arc length)."""
    dlat = 10.0 / 111_320.0  # ~10 m of latitude
    north = geodetic_to_enu(origin.lat_deg + dlat, origin.lon_deg, origin.alt_m, origin)
    assert north[1] == pytest.approx(10.0, rel=0.01) and abs(north[0]) < 1e-6
    dlon = 10.0 / (111_320.0 * math.cos(math.radians(origin.lat_deg)))
    east = geodetic_to_enu(origin.lat_deg, origin.lon_deg + dlon, origin.alt_m, origin)
    assert east[0] == pytest.approx(10.0, rel=0.01) and abs(east[1]) < 1e-3
    up = geodetic_to_enu(origin.lat_deg, origin.lon_deg, origin.alt_m + 7.0, origin)
    assert up == pytest.approx([0.0, 0.0, 7.0], abs=1e-6)


@pytest.mark.parametrize("origin", ORIGINS)
@settings(max_examples=50, deadline=None)
@given(p=vec3)
def test_enu_geodetic_round_trip(origin: Origin, p: tuple[float, float, float]) -> None:
    lat, lon, alt = enu_to_geodetic(p, origin)
    back = geodetic_to_enu(lat, lon, alt, origin)
    assert np.allclose(back, p, atol=1e-6)


@pytest.mark.parametrize("origin", ORIGINS)
def test_geodetic_enu_round_trip_batched(origin: Origin) -> None:
    rng = np.random.default_rng(1)
    lat = origin.lat_deg + rng.uniform(-1e-3, 1e-3, 20)
    lon = origin.lon_deg + rng.uniform(-1e-3, 1e-3, 20)
    alt = origin.alt_m + rng.uniform(-50, 50, 20)
    p = geodetic_to_enu(lat, lon, alt, origin)
    assert p.shape == (20, 3)
    lat2, lon2, alt2 = enu_to_geodetic(p, origin)
    assert np.allclose(lat2, lat, atol=1e-10)
    assert np.allclose(lon2, lon, atol=1e-10)
    assert np.allclose(alt2, alt, atol=1e-6)


@pytest.mark.parametrize("origin", ORIGINS)
def test_chirality_geodetic_to_enu(origin: Origin) -> None:
    """A tetrahedron (origin, east, north, up) is right-handed in ECEF (an independent,
    right-handed frame); its signed volume keeps the sign and the magnitude in mission ENU."""
    d = 20.0 / 111_320.0
    lat = np.array([0.0, 0.0, d, 0.0]) + origin.lat_deg
    lon = np.array([0.0, d, 0.0, 0.0]) + origin.lon_deg
    alt = np.array([0.0, 0.0, 0.0, 15.0]) + origin.alt_m
    ecef = np.stack(pymap3d.geodetic2ecef(lat, lon, alt), axis=-1)
    enu = geodetic_to_enu(lat, lon, alt, origin)
    v_ecef, v_enu = signed_volume(ecef), signed_volume(enu)
    assert v_ecef > 0.0 and v_enu > 0.0
    assert v_enu == pytest.approx(v_ecef, rel=1e-6)
    # the mirror image (swap two vertices) is left-handed in both
    mirror = enu[[0, 2, 1, 3]]
    assert signed_volume(mirror) < 0.0
    # and through ENU -> NED the sign is kept
    assert signed_volume(enu_to_ned(enu)) == pytest.approx(v_enu, rel=1e-9)


def test_yaw_conversions() -> None:
    assert yaw_ned_to_enu(0.0) == pytest.approx(math.pi / 2)  # facing north
    assert yaw_ned_to_enu(math.pi / 2) == pytest.approx(0.0)  # facing east
    assert yaw_enu_to_ned(math.pi / 2) == pytest.approx(0.0)
    assert abs(yaw_enu_to_ned(-math.pi / 2)) == pytest.approx(math.pi)  # facing south
    for y in np.linspace(-3.1, 3.1, 13):
        assert yaw_enu_to_ned(yaw_ned_to_enu(y)) == pytest.approx(y)
        assert -math.pi <= yaw_enu_to_ned(y) < math.pi


def test_as_origin_forms() -> None:
    assert as_origin((1.0, 2.0, 3.0)) == Origin(1.0, 2.0, 3.0)
    assert as_origin({"lat": 1.0, "lon": 2.0, "alt": 3.0}) == Origin(1.0, 2.0, 3.0)

    class ModelOrigin:
        lat, lon, alt = 1.0, 2.0, 3.0

    assert as_origin(ModelOrigin()) == Origin(1.0, 2.0, 3.0)
    with pytest.raises(ValueError):
        Origin(91.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        Origin(0.0, 0.0, math.nan)
