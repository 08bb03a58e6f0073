"""The telemetry sanitiser, the offset estimator and the link's use of them (no I/O).

The link part feeds MAVSDK-shaped samples straight into :class:`MavsdkLink`'s callbacks (the
functions MAVSDK's thread calls) and reads :meth:`MavsdkLink.telemetry` / ``fault`` / ``events``.
"""

from __future__ import annotations

import math
import time
from types import SimpleNamespace as NS

import numpy as np
import pytest

from companion.status import Phase
from companion.step import link_event_name
from companion.supervisor import Supervisor, SupervisorConfig, SupervisorInputs
from companion.vehicle.frames import Origin, enu_to_geodetic
from companion.vehicle.mavsdk_link import MavsdkLink
from companion.vehicle.sanitise import OffsetEstimator, Plausibility, TelemetrySanitiser

ORIGIN = Origin(47.397742, 8.545594, 488.0)
MS = 1_000_000


def test_nan_and_null_island_rejected_and_counted() -> None:
    s = TelemetrySanitiser()
    assert s.check_local(0, np.zeros(3), np.zeros(3)) is None
    assert s.check_local(20 * MS, np.zeros(3), np.array([np.nan, 0, 0])) == "nonfinite"
    assert s.check_local(40 * MS, np.array([np.inf, 0, 0]), np.zeros(3)) == "nonfinite"
    assert s.check_global(0, 0.0, 0.0, 488.0, np.zeros(3)) == "null_island"
    assert s.check_global(0, math.nan, 8.5, 488.0) == "nonfinite"
    assert s.check_global(0, 47.4, 8.5, 488.0, np.zeros(3)) is None
    assert s.counters["telemetry_rejected"] == 4
    assert s.counters["rejected_nonfinite"] == 3 and s.counters["rejected_null_island"] == 1


def test_jump_rejected_then_accepted_when_elapsed_time_allows_it() -> None:
    lim = Plausibility(max_speed_mps=3.0, max_accel_mps2=4.0)
    s = TelemetrySanitiser(lim)
    assert s.check_local(0, np.zeros(3), np.zeros(3)) is None
    far = np.array([50.0, 0.0, 0.0])
    assert s.check_local(20 * MS, far, np.zeros(3)) == "jump"  # 50 m in 20 ms
    assert s.check_local(40 * MS, np.array([0.1, 0, 0]), np.zeros(3)) is None  # good again
    # the same 50 m after 10 s of silence is within v_max * dt: accepted
    assert s.check_local(10_040 * MS, far, np.zeros(3)) is None
    assert s.counters["rejected_jump"] == 1


def test_consistent_new_track_reseeds_after_a_few_samples() -> None:
    """An EKF reset (every later sample 20 m off, consistent) is accepted after reseed_after."""
    s = TelemetrySanitiser(Plausibility(reseed_after=5))
    assert s.check_local(0, np.zeros(3), np.zeros(3)) is None
    out = [s.check_local((k + 1) * 20 * MS, np.array([20.0, 0, 0]), np.zeros(3))
           for k in range(6)]
    assert out[:4] == ["jump"] * 4 and out[4] is None and out[5] is None
    assert s.counters["telemetry_reseeds"] == 1


def test_a_burst_of_zeroed_samples_in_flight_is_rejected_and_never_reseeds() -> None:
    """Found by the fault campaign: a 1 s burst of all-zero LOCAL_POSITION_NED (position and
    velocity exactly 0, the vehicle 5 m up) re-seeded the stream after reseed_after samples, the
    estimate sat on the ground and the altitude floor pushed the vehicle up into its neighbour.
    Zeroed samples are rejected for the whole burst and the genuine track continues after it."""
    s = TelemetrySanitiser(Plausibility(reseed_after=5))
    here = np.array([2.0, 1.0, -5.0])
    assert s.check_local(0, here, np.zeros(3)) is None
    out = [s.check_local((k + 1) * 20 * MS, np.zeros(3), np.zeros(3)) for k in range(50)]
    assert out == ["zeroed"] * 50
    assert s.counters["telemetry_reseeds"] == 0 and s.counters["rejected_zeroed"] == 50
    assert s.check_local(1020 * MS, here + 0.05, np.array([0.1, 0.0, 0.0])) is None
    # on the ground at the EKF origin, exact zeros are an honest sample
    g = TelemetrySanitiser()
    assert g.check_local(0, np.zeros(3), np.zeros(3)) is None
    assert g.check_local(20 * MS, np.zeros(3), np.zeros(3)) is None


def test_time_backwards_and_implausible_speed() -> None:
    s = TelemetrySanitiser()
    assert s.check_local(100 * MS, np.zeros(3), np.zeros(3)) is None
    assert s.check_local(90 * MS, np.zeros(3), np.zeros(3)) == "time_backwards"
    assert s.check_local(120 * MS, np.zeros(3), np.array([0.0, 80.0, 0.0])) == "implausible"
    far = np.array([0.0, 1e6, 0.0])
    assert s.check_global(0, 47.4, 8.5, 488.0, far) == "implausible"


def test_offset_estimator_skips_one_outlier_and_reseeds_on_a_confirmed_step() -> None:
    est = OffsetEstimator(alpha=0.2, reseed_m=2.0, confirm=3)
    assert est.update(np.array([1.0, 2.0, 0.0]))
    assert not est.update(np.array([4e6, 0.0, 0.0]))  # lat = lon = 0 style outlier
    assert not est.update(np.array([np.nan, 0.0, 0.0]))
    np.testing.assert_allclose(est.value, [1.0, 2.0, 0.0])
    for _ in range(2):
        assert not est.update(np.array([11.0, 2.0, 0.0]))
    assert est.update(np.array([11.0, 2.0, 0.0]))  # third agreeing sample: an EKF reset
    np.testing.assert_allclose(est.value, [11.0, 2.0, 0.0])
    assert est.counters["offset_outliers"] == 4 and est.counters["offset_reseeds"] == 1


def test_plausibility_from_mission_uses_limits() -> None:
    m = NS(limits=NS(max_speed_mps=10.0, max_accel_mps2=8.0, geofence_radius_m=300.0))
    p = Plausibility.from_mission(m)
    assert p.max_speed_mps == 10.0 and p.max_accel_mps2 == 8.0 and p.max_range_m == 3000.0
    assert p.v_max == 30.0 and p.a_max == 24.0
    assert Plausibility(max_speed_mps=3.0).v_max == 20.0  # the floor


# --------------------------------------------------------------------------- the link itself
def _pv(p_ned, v_ned) -> NS:
    return NS(position=NS(north_m=p_ned[0], east_m=p_ned[1], down_m=p_ned[2]),
              velocity=NS(north_m_s=v_ned[0], east_m_s=v_ned[1], down_m_s=v_ned[2]))


def _gpos(lat: float, lon: float, alt: float) -> NS:
    return NS(latitude_deg=lat, longitude_deg=lon, absolute_altitude_m=alt)


def _fed_link(true_enu=(3.0, 4.0, 0.0), ekf_origin_enu=(1.0, 1.0, 0.0)) -> MavsdkLink:
    """A link (never connected) whose callbacks got a consistent local + global stream."""
    link = MavsdkLink("udpin://127.0.0.1:14569", ORIGIN)
    link._system = object()  # fault() evaluates the link-loss rule only once connected
    link._connected = True
    local_ned = np.array([true_enu[1] - ekf_origin_enu[1], true_enu[0] - ekf_origin_enu[0], 0.0])
    lat, lon, alt = enu_to_geodetic(np.asarray(true_enu, float), ORIGIN)
    for _ in range(5):
        link._on_local(_pv(local_ned, (0, 0, 0)))
        link._on_global(_gpos(lat, lon, alt))
        link._on_mode(NS(name="HOLD"))
        time.sleep(0.002)
    return link


def test_link_skips_nan_velocity_and_null_island_and_reports_once() -> None:
    link = _fed_link()
    before = link.telemetry().pos_enu_m.copy()
    np.testing.assert_allclose(before, [3.0, 4.0, 0.0], atol=0.05)
    link.events()
    link._on_local(_pv((3.0, 2.0, 0.0), (math.nan, 0.0, 0.0)))  # NaN velocity
    link._on_global(_gpos(0.0, 0.0, 0.0))  # null island
    for _ in range(20):  # a burst: one event, every sample counted
        link._on_global(_gpos(0.0, 0.0, 0.0))
    tel = link.telemetry()
    assert np.all(np.isfinite(tel.pos_enu_m)) and np.all(np.isfinite(tel.vel_enu_mps))
    np.testing.assert_allclose(tel.pos_enu_m, before, atol=1e-6)
    np.testing.assert_allclose(tel.geodetic[:2], enu_to_geodetic(before, ORIGIN)[:2])
    assert link.counters["telemetry_rejected"] == 22
    assert link.counters["rejected_nonfinite"] == 1 and link.counters["rejected_null_island"] == 21
    ev = link.events()
    assert [link_event_name(e) for e in ev] == ["link_telemetry_rejected"], ev
    # recovery: good samples keep flowing into the estimate
    lat, lon, alt = enu_to_geodetic(np.array([3.5, 4.0, 0.0]), ORIGIN)
    time.sleep(0.002)
    link._on_local(_pv((3.0, 2.5, 0.0), (0.0, 0.0, 0.0)))
    link._on_global(_gpos(lat, lon, alt))
    np.testing.assert_allclose(link.telemetry().pos_enu_m, [3.5, 4.0, 0.0], atol=0.05)
    assert link.fault() is None


def test_link_loss_rule_needs_telemetry_and_heartbeat_silence() -> None:
    link = _fed_link()
    link._ever_offboard = True  # the 1 s bound
    now = time.monotonic_ns()
    assert link._link_lost(now) is None
    # heartbeats stop (3 missed: MAVSDK reports disconnected) but telemetry flows: not lost
    link._on_connected(False)
    link._hb_rx_ns = now - 5_000 * MS
    assert link._link_lost(now) is None and link.fault() is None
    assert "heartbeat_timeout" in link.events()
    # telemetry silent 1.2 s, a HEARTBEAT 0.5 s ago: alive (the companion is not yet blind)
    link._valid_rx_ns = link._pos_rx_ns = now - 1_200 * MS
    link._hb_rx_ns = now - 500 * MS
    assert link._link_lost(now) is None
    # both silent beyond 1 s: dead
    link._hb_rx_ns = now - 1_100 * MS
    assert (link._link_lost(now) or "").startswith("link_lost: no valid telemetry")
    # heartbeats but no valid position for > 2 s: blind
    link._hb_rx_ns = now
    link._valid_rx_ns = now
    link._pos_rx_ns = now - 2_100 * MS
    assert (link._link_lost(now) or "").startswith("link_lost: no valid position")


def test_rejected_samples_do_not_count_as_telemetry() -> None:
    link = _fed_link()
    t_good = link._pos_rx_ns
    link._on_local(_pv((math.nan, 0.0, 0.0), (0.0, 0.0, 0.0)))
    assert link._pos_rx_ns == t_good and link._valid_rx_ns <= link._last_rx_ns


def test_hold_point_never_from_a_missing_position() -> None:
    """A hold started without a finite position takes its point from the next finite one."""
    sv = Supervisor(1, [2], SupervisorConfig())
    from companion.supervisor import PeerInfo

    fresh = {2: PeerInfo("fresh", np.zeros(3), Phase.FORMATION)}
    sv.step(SupervisorInputs(0.0, Phase.FORMATION, np.array([1.0, 1.0, 5.0]), fresh))
    lost = {2: PeerInfo("lost", np.zeros(3), Phase.FORMATION)}
    v = sv.step(SupervisorInputs(0.1, Phase.FORMATION, None, lost))
    assert v.hold_point is None
    v = sv.step(SupervisorInputs(0.2, Phase.FORMATION, np.array([2.0, 1.0, 5.0]), lost))
    np.testing.assert_allclose(v.hold_point, [2.0, 1.0, 5.0])


@pytest.mark.parametrize("e,name", [
    ("telemetry_rejected: x (nonfinite)", "link_telemetry_rejected"),
    ("stale_setpoint", "link_stale_setpoint"),
    ("link_lost", "link_lost"),
])
def test_link_event_names(e: str, name: str) -> None:
    assert link_event_name(e) == name
