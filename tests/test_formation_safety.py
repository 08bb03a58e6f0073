"""Braking-distance safety filter (companion.formation.safety) and the batch "safety" mode.

The finding it fixes (RECONSTRUCTION 5.4, double integrator, rho = 1 i.e. c = 1, d = 2, at
4 m/s^2): from the B- start both plain clipping and priority saturation let a pair touch.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from companion.formation import Gains, all_control_parts, saturate_parts, simulate
from companion.formation.safety import (
    DEFAULT_SAFETY,
    SafetyParams,
    altitude_constraints,
    filter_command,
    pair_constraints,
    safe_command,
    safe_commands,
    vertical_brake_mps2,
)
from tests._formation_fixtures import B_MINUS, M_MINUS, M_PLUS, TETRA, tetra

AMAX = 4.0


def test_safety_mode_keeps_the_flip_starts_clear_where_clip_and_priority_touch():
    """B-: clip and priority touch (margin < 0) within the first seconds; the safety mode keeps
    every (sub)step at least the filter's margin (0.1 m) clear, from M- and B-, and the
    formation still converges to the right-handed tetrahedron."""
    spec = tetra(1.0)
    q0 = np.stack([M_MINUS, B_MINUS])
    for mode in ("clip", "priority"):
        lim = simulate(spec, Gains(), q0, duration_s=4.0, max_accel_mps2=AMAX, saturation=mode)
        assert lim.min_margin_m[1] < -0.03 and lim.collision[1], mode  # B-: contact
        assert 0.0 < lim.min_margin_m[0] < 0.1, mode  # M-: clear but closer than the filter
    safe = simulate(spec, Gains(), q0, duration_s=20.0, max_accel_mps2=AMAX, saturation="safety",
                    record_run=1, record_every=1)
    assert not safe.collision.any()
    assert (safe.min_margin_m > DEFAULT_SAFETY.margin_m).all(), safe.min_margin_m
    assert safe.converged.all() and safe.final_volume_sign_ok.all()
    assert not safe.wrong_orientation.any()
    assert (safe.convergence_time_s < 15.0).all()
    assert safe.final_max_distance_error_m.max() < 0.02
    # the command that was flown never exceeds the limit
    u = np.linalg.norm(safe.trajectory.u_mps2, axis=-1)
    assert u.max() <= AMAX * (1 + 1e-9)
    # the volume changed sign (a real flip): alpha(0) < 0, alpha(end) = +0.9428
    v = safe.trajectory.volumes_m3[:, 0]
    assert v[0] < -3.0 and v[-1] == pytest.approx(0.9428, abs=0.02)


def test_filter_inactive_far_from_contact_reproduces_the_law():
    """From M+ (no flip) at 4 m/s^2 the filter never binds: the safety mode flies exactly the
    priority-saturated law; and at the target shape (at rest or slow) the filtered command of
    every agent equals the unfiltered law bit for bit."""
    spec = tetra(1.0)
    kw = dict(duration_s=10.0, max_accel_mps2=AMAX)
    pri = simulate(spec, Gains(), M_PLUS, saturation="priority", **kw)
    saf = simulate(spec, Gains(), M_PLUS, saturation="safety", **kw)
    np.testing.assert_array_equal(saf.final_q_m, pri.final_q_m)
    np.testing.assert_array_equal(saf.min_margin_m, pri.min_margin_m)
    rng = np.random.default_rng(3)
    q = TETRA[None] + rng.normal(0, 0.1, (50, 4, 3))
    p = rng.normal(0, 0.3, (50, 4, 3))
    rep, oth = all_control_parts(spec, Gains(), q, p)
    u = saturate_parts(rep, oth, AMAX)
    np.testing.assert_array_equal(
        safe_commands(q, p, u, spec.collision_distance_m, AMAX), u
    )


def _head_on(filtered: tuple[bool, bool], v0: tuple[float, float], dt: float = 0.02,
             params: SafetyParams = DEFAULT_SAFETY, x1: float = 5.0):
    """Two agents (c = 0.5) on the x axis, nominal commands pushing them together at the
    limit, zero-order hold at 1/dt Hz (as the companion sends them), for 6 s. Returns (min gap
    r - c, gap change over the last second (m), max |closing speed| over the last second)."""
    c = np.array([[0.0, 0.5], [0.5, 0.0]])
    q = np.array([[0.0, 0.0, 5.0], [x1, 0.0, 5.0]])
    p = np.array([[v0[0], 0.0, 0.0], [v0[1], 0.0, 0.0]])
    nominal = np.array([[AMAX, 0.0, 0.0], [-AMAX, 0.0, 0.0]])
    gaps, closing = [], []
    for _ in range(int(6.0 / dt)):
        u = nominal.copy()
        for i in range(2):
            if not filtered[i]:
                u[i] = 0.0  # the unfiltered agent coasts (does not accelerate towards i)
                continue
            u[i] = safe_command(nominal[i], i, q - q[i], p[i], p, c[i], AMAX, params)
            assert np.linalg.norm(u[i]) <= AMAX * (1 + 1e-9)
        if filtered == (False, False):
            u = nominal
        q = q + dt * p + 0.5 * dt * dt * u
        p = p + dt * u
        gaps.append(float(np.linalg.norm(q[1] - q[0]) - 0.5))
        closing.append(float(p[0, 0] - p[1, 0]))
    last = int(1.0 / dt)
    return min(gaps), gaps[-1] - gaps[-last], float(np.abs(closing[-last:]).max())


def test_head_on_pair_at_speed_stops_before_contact():
    """4 m/s closing, both commanded towards each other at the limit: without the filter they
    collide; with it (both agents, 50 Hz hold) they stop clear (within 12 mm of the 0.1 m
    filter margin: the 50 Hz hold) and stay there: the gap no longer changes; the closing
    speed chatters by less than 0.25 m/s (about 1.5 steps of the limit at 50 Hz) as the nominal
    commands keep pushing them together at the limit."""
    gap, _, _ = _head_on((False, False), (2.0, -2.0))
    assert gap < 0.0
    gap, drift, chatter = _head_on((True, True), (2.0, -2.0))
    assert gap > DEFAULT_SAFETY.margin_m - 0.012
    assert abs(drift) < 0.005 and chatter < 0.25


def test_one_agent_alone_stops_a_coasting_intruder():
    """Only agent 0 runs the filter; agent 1 coasts towards it at 2 m/s (does not brake). Agent
    0, closing at 2 m/s itself and commanded forward, brakes, reverses and keeps clear."""
    gap, drift, chatter = _head_on((True, False), (2.0, -2.0), x1=6.0)
    assert gap > DEFAULT_SAFETY.margin_m - 0.012
    assert abs(drift) < 0.005 and chatter < 0.25


def test_constraint_law_values():
    """One approaching pair: b follows a_b (gamma h / v - 1), halved when positive, floored at
    -max; separating or unknown pairs give no constraint."""
    prm = SafetyParams(margin_m=0.1, brake_fraction=0.5, gamma_per_s=5.0)
    rel = np.array([[3.0, 0, 0], [2.0, 0, 0], [0.62, 0, 0], [3.0, 0, 0], [np.nan, 0, 0]])
    w = np.array([[-1.0, 0, 0], [-3.0, 0, 0], [-1.0, 0, 0], [1.0, 0, 0], [-1.0, 0, 0]])
    n, b = pair_constraints(rel, w, np.full(5, 0.5), AMAX, prm)
    a_b = 2.0
    h0 = 3.0 - 0.6 - 1.0 / (2 * a_b)
    assert b[0] == pytest.approx(0.5 * a_b * (5.0 * h0 / 1.0 - 1.0))
    h1 = 2.0 - 0.6 - 9.0 / (2 * a_b)
    assert b[1] == pytest.approx(max(a_b * (5.0 * h1 / 3.0 - 1.0), -AMAX))
    assert b[2] == -AMAX  # inside the braking distance: full braking
    assert np.isinf(b[3]) and np.isinf(b[4])
    np.testing.assert_allclose(n[:4], np.tile([1.0, 0, 0], (4, 1)))


def test_single_agent_form_matches_the_vectorised_form():
    spec = tetra(1.0)
    rng = np.random.default_rng(7)
    q = B_MINUS[None] + rng.normal(0, 0.3, (20, 4, 3))
    p = rng.normal(0, 2.0, (20, 4, 3))
    rep, oth = all_control_parts(spec, Gains(), q, p)
    u = saturate_parts(rep, oth, AMAX)
    out = safe_commands(q, p, u, spec.collision_distance_m, AMAX)
    assert not np.array_equal(out, u)  # fast random states: the filter does act
    for r in range(20):
        for i in range(4):
            one = safe_command(u[r, i], i, q[r] - q[r, i], p[r, i], p[r],
                               spec.collision_distance_m[i], AMAX)
            np.testing.assert_allclose(one, out[r, i], atol=1e-12)


def test_invalid_parameters_and_mode_are_rejected():
    with pytest.raises(ValueError, match="brake_fraction"):
        SafetyParams(brake_fraction=0.0)
    with pytest.raises(ValueError, match="needs max_accel_mps2"):
        simulate(tetra(1.0), Gains(), M_PLUS, duration_s=0.1, saturation="safety")


_vec = arrays(np.float64, 3, elements=st.floats(-50, 50, allow_nan=False))


@settings(max_examples=200, deadline=None)
@given(
    u=arrays(np.float64, 3, elements=st.floats(-1e3, 1e3)),
    rel=arrays(np.float64, (5, 3), elements=st.floats(-5, 5) | st.just(np.nan)),
    vel=arrays(np.float64, (5, 3), elements=st.floats(-10, 10) | st.just(np.nan)),
    own=_vec,
    c=arrays(np.float64, 5, elements=st.floats(0.0, 2.0)),
    amax=st.floats(0.1, 20.0),
    i=st.integers(0, 4),
)
def test_random_cases_are_finite_and_within_the_limit(u, rel, vel, own, c, amax, i):
    out = safe_command(u, i, rel, own, vel, c, amax)
    assert out.shape == (3,) and np.isfinite(out).all()
    assert np.linalg.norm(out) <= amax * (1 + 1e-9)
    # nothing to do -> unchanged
    sign = np.delete(np.where(np.arange(5) > i, 1.0, -1.0), i)
    n, b = pair_constraints(np.delete(rel, i, 0), np.nan_to_num(np.delete(vel, i, 0)) - own,
                            np.delete(c, i), amax, coincident_sign=sign)
    inside = np.linalg.norm(u) <= amax
    if inside and np.all(np.nan_to_num(n @ u) <= b):
        np.testing.assert_array_equal(out, u)


@settings(max_examples=50, deadline=None)
@given(
    u=arrays(np.float64, (3, 3), elements=st.floats(-1e3, 1e3)),
    b=arrays(np.float64, 3, elements=st.floats(-30, 30)),
    amax=st.floats(0.1, 20.0),
)
def test_filter_command_random_half_spaces(u, b, amax):
    rng = np.random.default_rng(0)
    n = rng.normal(size=(3, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    out = filter_command(u, n, np.maximum(b, -amax), amax)
    assert np.isfinite(out).all()
    assert (np.linalg.norm(out, axis=-1) <= amax * (1 + 1e-9)).all()


# ---------------------------------------------------------------- ground and ceiling
Z_MIN, Z_MAX = 0.5, 40.0


def _fly_vertical(z0: float, vz0: float, u_of, steps: int, filtered: bool = True,
                  dt: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """One agent alone, double integrator at a 50 Hz hold; ``u_of(z, vz)`` the nominal
    command (3,). Returns (z (steps,), vz (steps,))."""
    q = np.array([0.0, 0.0, z0])
    p = np.array([0.0, 0.0, vz0])
    zs, vs = [], []
    for _ in range(steps):
        u = u_of(q[2], p[2])
        if filtered:
            u = safe_command(u, 0, np.zeros((1, 3)), p, p[None], np.zeros(1), AMAX,
                             z_m=q[2], z_min_m=Z_MIN, z_max_m=Z_MAX)
        q = q + p * dt + 0.5 * u * dt * dt
        p = p + u * dt
        zs.append(q[2])
        vs.append(p[2])
    return np.array(zs), np.array(vs)


def test_agent_diving_at_the_floor_at_3_mps_stops_above_it():
    """Diving at 3 m/s from 4 m and still commanded down at the limit: unfiltered it goes
    through the floor within a second; filtered it stops above the floor (within 2 cm of the
    0.2 m altitude margin: the 50 Hz hold) and stays there."""
    down = lambda z, vz: np.array([0.0, 0.0, -AMAX])  # noqa: E731
    z, _ = _fly_vertical(4.0, -3.0, down, 50, filtered=False)
    assert z.min() < Z_MIN
    z, vz = _fly_vertical(4.0, -3.0, down, 500)
    assert z.min() > Z_MIN + DEFAULT_SAFETY.alt_margin_m - 0.02
    assert abs(vz[-100:]).max() < 0.1 and abs(z[-1] - z[-100]) < 0.01


def test_ceiling_stops_a_climb():
    up = lambda z, vz: np.array([1.0, 0.0, AMAX])  # noqa: E731
    z, _ = _fly_vertical(36.0, 3.0, up, 500)
    assert z.max() < Z_MAX - DEFAULT_SAFETY.alt_margin_m + 0.02


def test_formation_target_below_the_floor_is_not_followed_below_it():
    """Vectorised over (runs, agents, 3): a PD to targets 1.5 m BELOW the floor (a formation
    whose lowest vertex is under the ground). Every agent ends at the floor plus margin, never
    below it; the horizontal part of the command is left alone."""
    rng = np.random.default_rng(3)
    runs, n = 8, 4
    q = np.zeros((runs, n, 3))
    q[..., :2] = rng.uniform(-20, 20, (runs, n, 2))
    q[..., 2] = rng.uniform(1.0, 6.0, (runs, n))
    p = rng.normal(0, 1.0, (runs, n, 3))
    target = q.copy()
    target[..., 2] = Z_MIN - 1.5
    target[..., 0] += 1.0
    c = np.full((n, n), 0.5)
    dt, zmin_seen = 0.02, np.inf
    for _ in range(1000):
        u = 1.0 * (target - q) - 2.0 * p
        u *= np.minimum(1.0, AMAX / np.linalg.norm(u, axis=-1, keepdims=True))
        out = safe_commands(q, p, u, c, AMAX, z_min_m=Z_MIN, z_max_m=Z_MAX)
        q = q + p * dt + 0.5 * out * dt * dt
        p = p + out * dt
        zmin_seen = min(zmin_seen, q[..., 2].min())
    assert zmin_seen > Z_MIN
    np.testing.assert_allclose(q[..., 2], Z_MIN + DEFAULT_SAFETY.alt_margin_m, atol=0.03)
    np.testing.assert_allclose(q[..., 0], target[..., 0], atol=0.05)


def test_altitude_limits_inactive_far_from_them():
    rng = np.random.default_rng(5)
    for _ in range(100):
        u = rng.normal(0, 1.5, 3)
        u *= min(1.0, AMAX / np.linalg.norm(u))
        vel = rng.normal(0, 2.0, 3)
        out = safe_command(u, 0, np.zeros((1, 3)), vel, vel[None], np.zeros(1), AMAX,
                           z_m=rng.uniform(8.0, 30.0), z_min_m=Z_MIN, z_max_m=Z_MAX)
        np.testing.assert_array_equal(out, u)


def test_ground_wins_over_a_pair_pushing_down():
    """Agent 0 sits at its floor band; agent 1 comes down on it from 0.9 m above at 2 m/s: the
    pair constraint asks agent 0 to go down, the floor forbids it. The floor wins (no downward
    acceleration), the command stays within the limit, and it moves sideways if told to."""
    rel = np.array([[0.0, 0, 0], [0.0, 0.0, 0.9]])
    vel = np.array([[0.0, 0, 0], [0.0, 0.0, -2.0]])
    u = np.array([1.0, 0.0, -3.0])
    out = safe_command(u, 0, rel, vel[0], vel, np.array([0.0, 0.5]), AMAX,
                       z_m=Z_MIN + 0.1, z_min_m=Z_MIN)
    assert out[2] >= -1e-9
    assert np.linalg.norm(out) <= AMAX * (1 + 1e-9)
    assert out[0] > 0.5


@settings(max_examples=300, deadline=None)
@given(
    u=arrays(np.float64, 3, elements=st.floats(-1e3, 1e3)),
    rel=arrays(np.float64, (4, 3), elements=st.floats(-3, 3) | st.just(np.nan)),
    vel=arrays(np.float64, (4, 3), elements=st.floats(-10, 10) | st.just(np.nan)),
    own=_vec,
    z=st.floats(-5.0, 50.0),
    amax=st.floats(0.1, 20.0),
)
def test_output_never_violates_the_altitude_barrier(u, rel, vel, own, z, amax):
    """Whatever the pairs ask: the output satisfies the floor and ceiling conditions
    n . a <= b (h' >= -gamma h while closing, no push towards a limit inside the band) and
    the limit; the vectorised form gives the same result."""
    c = np.full(4, 0.5)
    out = safe_command(u, 0, rel, own, vel, c, amax, z_m=z, z_min_m=Z_MIN, z_max_m=Z_MAX)
    n, b = altitude_constraints(np.array(z), np.array(own[2]), Z_MIN, Z_MAX, amax)
    assert np.all(n @ out <= b + 1e-9), (n @ out, b)
    assert np.linalg.norm(out) <= amax * (1 + 1e-9)
    q = np.where(np.isfinite(rel), rel, 1e3)  # unknown rows: far away
    q = q + np.array([0.0, 0.0, z])
    q[0] = [0.0, 0.0, z]
    p = np.nan_to_num(vel)
    p[0] = own
    uu = np.zeros((4, 3))
    uu[0] = u
    many = safe_commands(q, p, uu, np.full((4, 4), 0.5), amax, z_min_m=Z_MIN, z_max_m=Z_MAX)
    assert np.all(n @ many[0] <= b + 1e-9)


def test_altitude_constraint_values():
    """Floor: descending at v, b = a_z (gamma h / v - 1) (full allowance), floored at -max, with
    a_z = 0.5 * min(max, 0.3 g); inside the band at rest b = 0; far up and climbing: no floor,
    a loose ceiling."""
    prm = SafetyParams()
    a_z = 0.5 * min(AMAX, 0.3 * 9.80665)
    assert vertical_brake_mps2(AMAX) == pytest.approx(a_z)
    n, b = altitude_constraints(np.array([5.0, 0.6, 10.0]), np.array([-2.0, 0.0, 1.0]),
                                Z_MIN, Z_MAX, AMAX, prm)
    h = 5.0 - Z_MIN - prm.alt_margin_m - 4.0 / (2 * a_z)
    assert b[0, 0] == pytest.approx(a_z * (prm.gamma_per_s * h / 2.0 - 1.0))
    assert b[1, 0] == 0.0 and np.isinf(b[1, 1])
    assert np.isinf(b[2, 0]) and b[2, 1] > AMAX  # climbing far below the ceiling: not binding
    np.testing.assert_array_equal(n[0], [[0, 0, -1.0], [0, 0, 1.0]])


def test_a_pair_inside_the_gap_is_driven_apart_not_left_there() -> None:
    """Two agents 0.3 m inside the clearance, not closing, the nominal command pulling agent 0
    slowly towards agent 1: the filtered command separates them (a user's check: the filter
    gives the clearance back, it does not only stop the approach)."""
    prm = SafetyParams(margin_m=0.66)
    c = np.array([0.5, 0.5])
    rel = np.array([[np.nan] * 3, [0.5 + 0.66 - 0.3, 0.0, 0.0]])  # 0.3 m inside the gap
    u = np.array([0.3, 0.2, 0.0])  # towards the other agent, and sideways
    out = safe_command(u, 0, rel, np.zeros(3), np.zeros((2, 3)), c, AMAX, prm)
    assert out[0] < 0.0  # away from agent 1
    assert out[1] == pytest.approx(0.2, abs=1e-6)  # the sideways part is left alone
    # once the pair separates at s* = min(1/s * 0.3 m, 0.5 m/s) = 0.3 m/s the command is free
    vel = np.array([[0.0, 0.0, 0.0], [0.31, 0.0, 0.0]])
    out2 = safe_command(u, 0, rel, vel[0], vel, c, AMAX, prm)
    np.testing.assert_allclose(out2, u)
    # outside the gap a pair that does not close gets no constraint (unchanged behaviour)
    rel_out = np.array([[np.nan] * 3, [0.5 + 0.66 + 0.05, 0.0, 0.0]])
    np.testing.assert_allclose(safe_command(u, 0, rel_out, np.zeros(3), np.zeros((2, 3)), c,
                                            AMAX, prm), u)
