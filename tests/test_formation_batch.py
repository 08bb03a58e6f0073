"""Batch double-integrator simulator: the paper's claims (RECONSTRUCTION 5.1, 5.4)."""

from __future__ import annotations

import numpy as np
import pytest

from companion.formation import Gains, mirror_start, random_starts, signed_volume, simulate
from tests._formation_fixtures import B_MINUS, B_PLUS, M_MINUS, M_PLUS, bipyramid, tetra


def test_random_starts_respect_clearance_and_seed():
    spec = tetra(0.5)
    q = random_starts(spec, 200, seed=4)
    r = np.linalg.norm(q[:, :, None] - q[:, None], axis=-1) + 10 * np.eye(4)
    assert r.min() > 0.5 + 0.1
    assert np.all(np.abs(q - q.mean()) <= 3.0 + 3.0)
    np.testing.assert_array_equal(q, random_starts(spec, 200, seed=4))


def test_paper_scenario_s1_prime_converges_right_handed_without_collision():
    """S1' (d = 2, rho = 0.5, default gains): every run reaches alpha = +0.9428, no contact;
    settle times in the reconstruction's range (median 18.0 s, max 23.0 s over its 50 runs).

    The exact law is simulated: barrier_epsilon_m = 1e-6. Some random starts come within
    ~1e-4 m of contact under the exact law (E14 allows it); with the on-board default
    barrier_epsilon_m = 0.01 the barrier force is capped at ~99 m/s^2 and such a run touches
    (see test_default_barrier_cap_can_let_a_fast_pair_touch).
    """
    spec = tetra(0.5)
    exact = Gains(barrier_epsilon_m=1e-6)
    res = simulate(spec, exact, random_starts(spec, 12, seed=2), duration_s=40.0)
    assert res.converged.all() and not res.wrong_orientation.any()
    assert not res.collision.any() and res.min_margin_m.min() > 0
    assert res.min_margin_m[9] < 0.01  # the near-contact run used below
    assert res.final_volume_sign_ok.all()
    assert 10.0 < np.median(res.convergence_time_s) < 30.0
    assert res.final_max_distance_error_m.max() < 0.02 and res.final_speed_mps.max() < 0.05
    # the centroid does not drift (E15): p(0) = 0 -> final centroid = initial centroid
    q0 = random_starts(spec, 12, seed=2)
    np.testing.assert_allclose(res.final_q_m.mean(axis=1), q0.mean(axis=1), atol=1e-6)


def test_default_barrier_cap_can_let_a_fast_pair_touch():
    """Run 9 of seed 2 comes within ~1e-4 m of contact under the exact law (previous test);
    with the default 0.01 m barrier cap (force held at its r = c + 0.01 value, ~99 m/s^2) the
    same start ends in contact. Documented behaviour of the guard, not a simulator artefact:
    the run stays finite and still converges."""
    spec = tetra(0.5)
    q0 = random_starts(spec, 12, seed=2)[9]
    capped = simulate(spec, Gains(), q0, duration_s=30.0)
    assert capped.collision[0] and np.isfinite(capped.final_q_m).all()
    assert capped.converged[0]


def test_mirrored_start_is_flipped_by_the_volume_term():
    spec = tetra(0.5)
    q0 = mirror_start(spec, 1, seed=0, perturbation_m=0.01)
    assert signed_volume(*q0[0]) < 0
    res = simulate(spec, Gains(), q0, duration_s=35.0, record_run=0)
    assert res.converged[0] and res.final_volume_sign_ok[0] and not res.collision[0]
    vols = res.trajectory.volumes_m3[:, 0]
    assert vols[0] < 0 < vols[-1]


def test_without_volume_terms_a_mirrored_start_stays_mirrored():
    spec = tetra(0.5)
    q0 = mirror_start(spec, 2, seed=1, perturbation_m=0.01)
    res = simulate(spec, Gains(k_v=0.0), q0, duration_s=30.0)
    assert res.wrong_orientation.all() and not res.converged.any()
    assert res.final_max_distance_error_m.max() < 0.02  # distances right, chirality wrong


def test_bipyramid_with_nonneighbour_repulsion():
    """S4 with k_v = 2: converges, the 4-5 non-neighbour pair never touches."""
    spec = bipyramid(0.5)
    res = simulate(spec, Gains(), random_starts(spec, 4, seed=3), duration_s=40.0)
    assert res.converged.all() and not res.collision.any()


def test_double_integrator_matches_reconstruction_s5_numbers():
    """5.4, DI brackets for rho = 1: M+ 5.19 s gap 0.618, B- 7.83 s gap 0.041."""
    spec = tetra(1.0)
    res = simulate(spec, Gains(), np.stack([M_PLUS, B_MINUS]), duration_s=30.0)
    assert res.converged.all()
    np.testing.assert_allclose(res.convergence_time_s, [5.19, 7.83], atol=0.15)
    np.testing.assert_allclose(res.min_margin_m, [0.618, 0.041], atol=0.005)


@pytest.mark.parametrize("saturation", ["clip", "priority"])
def test_acceleration_limit_on_flip_starts(saturation):
    """Plain clipping vs priority saturation at 4 m/s^2, flip starts with rho = 1 (5.4).

    What the double integrator shows (honestly, not forced): from M- both limits keep the
    margin positive (priority 0.077 m, clipping 0.074 m vs 0.095 m unlimited). From B- BOTH
    touch (margin about -0.05 m): the flip builds a closing speed that 4 m/s^2 of pure
    repulsion cannot stop in the distance where the barrier's force exceeds 4 m/s^2
    (priority saturation outputs the repulsion alone there, clipped to the limit). So keeping
    repulsion first is necessary but NOT sufficient under an acceleration limit: any
    saturation voids the clearance guarantee E14. The reconstruction saw the same contact on
    quadcopters with clipping. Unlimited, the double integrator stays clear from both. The
    braking-distance safety filter (saturation="safety", tests/test_formation_safety.py) is
    what keeps these starts clear under the limit; the companion uses it.
    """
    spec = tetra(1.0)
    q0 = np.stack([M_MINUS, B_MINUS, M_PLUS, B_PLUS])
    free = simulate(spec, Gains(), q0, duration_s=20.0)
    lim = simulate(spec, Gains(), q0, duration_s=20.0, max_accel_mps2=4.0, saturation=saturation)
    assert (free.min_margin_m > 0).all()
    assert lim.min_margin_m[0] > 0.05  # M-
    assert lim.min_margin_m[1] < 0.0 and lim.collision[1]  # B-: contact, see docstring
    assert (lim.min_margin_m[2:] > 0.15).all()  # starts that need no flip stay clear
    assert lim.converged.all()


def test_priority_never_worse_than_clip_for_m_minus():
    spec = tetra(1.0)
    kw = dict(duration_s=15.0, max_accel_mps2=4.0)
    pri = simulate(spec, Gains(), M_MINUS, saturation="priority", **kw)
    clip = simulate(spec, Gains(), M_MINUS, saturation="clip", **kw)
    assert pri.min_margin_m[0] >= clip.min_margin_m[0]


def test_trajectory_record_and_summary():
    spec = tetra(0.5)
    res = simulate(spec, Gains(), random_starts(spec, 3, seed=9), duration_s=5.0,
                   record_run=1, record_every=10)
    tr = res.trajectory
    assert tr.run == 1 and tr.t_s[0] == 0.0 and tr.t_s[-1] == pytest.approx(5.0)
    assert tr.q_m.shape == (len(tr.t_s), 4, 3) and tr.distances_m.shape == (len(tr.t_s), 6)
    assert tr.volumes_m3.shape == (len(tr.t_s), 1)
    s = res.summary()
    assert s["runs"] == 3 and set(s) >= {"converged", "wrong_orientation", "collisions",
                                         "median_convergence_time_s", "min_margin_m",
                                         "max_final_distance_error_m", "max_final_volume_error_m3"}
