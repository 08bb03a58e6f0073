"""Unit tests of the failsafes (pure supervisor) and the pure guidance helpers."""

from __future__ import annotations

import math

import numpy as np

from companion.guidance import (
    emergency_accel,
    min_margin_m,
    obstacle_repulsion,
    point_pd_accel,
    signed_volume,
    with_repulsion,
)
from companion.status import Health, Phase
from companion.supervisor import (
    Override,
    PeerInfo,
    Supervisor,
    SupervisorConfig,
    SupervisorInputs,
    stall_threshold_s,
)

CFG = SupervisorConfig(
    rate_hz=50,
    collision_margin_m=0.05,
    geofence_radius_m=10,
    geofence_min_alt_m=0.5,
    geofence_max_alt_m=20,
    lost_hold_s=2.0,
    geofence_hold_s=1.0,
    stall_s=0.2,
)
P = np.array([1.0, 2.0, 5.0])


def _fresh(*ids, phase=Phase.FORMATION):
    return {i: PeerInfo("fresh", np.array([float(i), 0, 5]), phase) for i in ids}


def _x(t, phase=Phase.FORMATION, peers=None, **kw):
    return SupervisorInputs(t_s=t, phase=phase, pos_enu_m=P, peers=peers or _fresh(2, 3), **kw)


def test_all_nominal_no_override():
    s = Supervisor(1, (1, 2, 3), CFG)
    v = s.step(_x(0.0, min_margin_m=1.0, period_s=0.02))
    assert v.override == Override.NONE and v.request is None and v.events == ()
    assert v.health & Health.NEIGHBOURS_OK


def test_stale_then_fresh_only_logs():
    s = Supervisor(1, (1, 2, 3), CFG)
    s.step(_x(0.0))
    peers = {**_fresh(2), 3: PeerInfo("stale", np.array([3.0, 0, 5]), Phase.FORMATION)}
    v = s.step(_x(0.1, peers=peers))
    assert v.override == Override.NONE and [e[0] for e in v.events] == ["neighbour_stale"]
    assert not v.health & Health.NEIGHBOURS_OK
    v = s.step(_x(0.2))
    assert [e[0] for e in v.events] == ["neighbour_fresh"]


def test_lost_agent_holds_with_its_last_position_as_obstacle_then_lands():
    s = Supervisor(1, (1, 2, 3), CFG)
    s.step(_x(0.0))
    last = np.array([3.0, 1.0, 5.0])
    peers = {**_fresh(2), 3: PeerInfo("lost", last, Phase.FORMATION)}
    v = s.step(_x(1.0, peers=peers))
    assert v.override == Override.HOLD and "neighbour_lost" in [e[0] for e in v.events]
    assert v.failure == "agent 3 lost"  # the mission is doomed from this step
    np.testing.assert_array_equal(v.hold_point, P)
    np.testing.assert_array_equal(v.obstacles[3], last)
    v = s.step(_x(2.9, peers=peers))
    assert v.override == Override.HOLD and v.request is None
    v = s.step(_x(3.01, peers=peers))
    assert v.request == "fault_land" and "agent 3 lost" in s.failed_reason
    v = s.step(_x(3.1, peers=peers))
    assert v.request is None  # asked once


def test_agent_that_left_is_not_a_fault():
    s = Supervisor(1, (1, 2, 3), CFG)
    s.step(_x(0.0))
    peers = {**_fresh(2), 3: PeerInfo("lost", np.zeros(3), Phase.LANDED)}
    v = s.step(_x(1.0, peers=peers))
    assert v.override == Override.NONE and [e[0] for e in v.events] == ["neighbour_gone"]


def test_link_lost_and_offboard_lost_stop_commanding():
    s = Supervisor(1, (1, 2, 3), CFG)
    v = s.step(_x(0.0, link_fault="link_lost: no telemetry for 1.0 s"))
    assert v.override == Override.STOP and v.request == "fault_failsafe"
    assert [e[0] for e in v.events] == ["link_lost"]
    v = s.step(_x(0.1))
    assert v.override == Override.STOP and v.request is None
    s = Supervisor(1, (1, 2, 3), CFG)
    # offboard lost is only a fault while we command offboard
    v = s.step(_x(0.0, phase=Phase.TAKEOFF, link_fault="offboard_lost: mode HOLD"))
    assert v.override == Override.NONE and v.request is None
    v = s.step(_x(0.1, link_fault="offboard_lost: mode POSCTL"))
    assert v.override == Override.STOP and v.request == "fault_failsafe"


def test_collision_emergency_with_hysteresis():
    s = Supervisor(1, (1, 2, 3), CFG)
    v = s.step(_x(0.0, min_margin_m=0.04))
    assert v.override == Override.EMERGENCY and v.health & Health.BARRIER_FAULT
    v = s.step(_x(0.1, min_margin_m=0.08))  # above threshold, below 2x: still emergency
    assert v.override == Override.EMERGENCY
    v = s.step(_x(0.2, min_margin_m=0.11))
    assert v.override == Override.NONE and [e[0] for e in v.events] == ["collision_clear"]


def test_geofence_holds_then_lands():
    s = Supervisor(1, (1, 2, 3), CFG)
    out = np.array([9.0, 6.0, 5.0])  # 10.8 m from the origin
    v = s.step(SupervisorInputs(0.0, Phase.FORMATION, out, _fresh(2, 3)))
    assert v.override == Override.HOLD and v.health & Health.GEOFENCE
    assert [e[0] for e in v.events] == ["geofence"]
    v = s.step(SupervisorInputs(1.05, Phase.FORMATION, out, _fresh(2, 3)))
    assert v.request == "fault_land"
    # min altitude only in formation phases
    s = Supervisor(1, (1, 2, 3), CFG)
    low = np.array([0.0, 0.0, 0.3])
    assert s.step(SupervisorInputs(0.0, Phase.GOTO_START, low, _fresh(2, 3))).override == "none"
    assert s.step(SupervisorInputs(0.1, Phase.READY, low, _fresh(2, 3))).override == "hold"


def test_stall_is_reported():
    s = Supervisor(1, (1, 2, 3), CFG)
    v = s.step(_x(0.0, period_s=0.35))
    assert [e[0] for e in v.events] == ["stall"]
    assert stall_threshold_s(50) == 0.2 and stall_threshold_s(10) == 0.5


# ---- guidance ------------------------------------------------------------------------------


def test_point_pd_is_speed_and_accel_limited():
    a = point_pd_accel(np.array([100.0, 0, 0]), np.zeros(3), np.zeros(3), 3.0, 4.0)
    assert math.isclose(np.linalg.norm(a), 4.0) and a[0] > 0
    # at max speed towards the target: no more acceleration
    a = point_pd_accel(np.array([100.0, 0, 0]), np.zeros(3), np.array([3.0, 0, 0]), 3.0, 4.0)
    assert np.linalg.norm(a) < 1e-9


def test_with_repulsion_keeps_repulsion_first():
    rep = np.array([3.0, 0, 0])
    mot = np.array([-10.0, 0, 0])
    u = with_repulsion(rep, mot, 4.0)
    # the repulsion is never cancelled: the motion gets only what fits
    assert np.linalg.norm(u) <= 4.0 + 1e-9
    u2 = with_repulsion(rep, np.array([0.0, 10.0, 0]), 4.0)
    assert math.isclose(u2[0], 3.0) and math.isclose(np.linalg.norm(u2), 4.0)
    big = with_repulsion(np.array([0.0, 9.0, 0]), np.array([1.0, 0, 0]), 4.0)
    np.testing.assert_allclose(big, [0, 4.0, 0])


def test_emergency_pushes_at_max_away():
    u = emergency_accel(np.array([0.1, 0, 0]), np.array([0, -0.5, 0]), None, 4.0)
    assert u[0] > 3.9 and np.linalg.norm(u) <= 4.0 + 1e-9
    u = emergency_accel(np.zeros(3), np.zeros(3), np.array([0, 0, 1.0]), 4.0)
    assert u[2] > 3.9


def test_obstacle_repulsion_points_away_and_vanishes_beyond_range():
    f = obstacle_repulsion(np.array([[1.0, 0, 0]]), np.array([0.5]), np.array([2.0]), 1.0)
    assert f[0] < 0
    f = obstacle_repulsion(np.array([[2.5, 0, 0]]), np.array([0.5]), np.array([2.0]), 1.0)
    assert np.all(f == 0)


def test_min_margin_and_volume_sign():
    rel = np.array([[0, 0, 0], [2.0, 0, 0], [np.nan] * 3, [0, 0.7, 0]])
    m, j = min_margin_m(rel, np.full(4, 0.5), 0)
    assert j == 3 and math.isclose(m, 0.2)
    q = np.array([[0, 0, 0], [2, 0, 0], [1, 1.732, 0], [1, 0.577, 1.633]])
    assert signed_volume(q) > 0.9
    q[3, 2] *= -1
    assert signed_volume(q) < -0.9
