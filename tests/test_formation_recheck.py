"""Exact-law re-check (companion.formation.recheck) of runs the fixed-step batch flags."""

from __future__ import annotations

import math

import numpy as np

from companion.formation import Gains, random_starts, simulate
from companion.formation.law import all_controls
from companion.formation.recheck import _ExactLaw, e14_bound, recheck_run, runs_to_recheck
from tests._formation_fixtures import BIPYRAMID, M_PLUS, bipyramid, tetra


def test_exact_law_equals_the_batch_law_away_from_the_barrier():
    spec = tetra(0.5)
    rng = np.random.default_rng(5)
    for gains in (Gains(), Gains(k_v=6.0, volume_potential="pseudo_huber")):
        law = _ExactLaw(spec, gains)
        for q in random_starts(spec, 5, seed=1):
            p = rng.normal(size=q.shape)
            np.testing.assert_allclose(law.accel(q, p), all_controls(spec, gains, q, p),
                                       atol=1e-12)


def test_fixed_step_touch_is_an_artefact_the_exact_law_stays_clear():
    """Run 66 of `companion simulate configs/paper_tetrahedron.toml --runs 1000 --seed 1`
    touches in the fixed-step batch with the default 0.01 m barrier cap; the exact law
    (adaptive LSODA, no cap) keeps it clear (2.4e-7 m, the same with LSODA 1e-12, Radau and
    DOP853), above its E14 certified clearance, and it still reaches the right tetrahedron."""
    spec = tetra(0.5)
    gains = Gains()
    q0 = random_starts(spec, 100, seed=1, center_m=M_PLUS.mean(axis=0))[66]
    batch = simulate(spec, gains, q0, duration_s=30.0)
    assert batch.collision[0] and batch.min_margin_m[0] <= 0.0
    assert list(runs_to_recheck(batch.min_margin_m, batch.barrier_epsilon_used_m)) == [0]
    res = recheck_run(spec, gains, q0, duration_s=30.0)
    assert res.status == "clear" and not res.touches
    assert 1e-8 < res.min_margin_m < 1e-5  # a near-contact, but no contact
    assert res.e14.unprotected_pairs == 0 and res.e14.bound_m > 0.0
    assert res.min_margin_m >= res.e14.bound_m
    assert res.converged and not res.wrong_orientation
    # the E14 bound is what E14 says: (d - c) exp(-1 - V(0)/k_a) with V(0) = P(q0)
    assert math.isclose(res.e14.bound_m, 1.5 * math.exp(-1.0 - res.e14.v0), rel_tol=1e-9)


def test_gap_below_resolution_is_not_a_touch():
    """Seed 2 run 9 (also a fixed-step touch) comes so close under the exact law that the
    stiff integrator stalls (gap ~1e-10 m at t = 0.21 s): reported as below resolution, not
    as a collision, with the gap seen still above the E14 certified clearance."""
    spec = tetra(0.5)
    q0 = random_starts(spec, 12, seed=2)[9]
    res = recheck_run(spec, Gains(), q0, duration_s=2.0, methods=("Radau",))
    assert res.status == "below_resolution" and not res.touches
    assert 0.0 < res.min_margin_m < 1e-8 and res.min_margin_m >= res.e14.bound_m
    assert 0.1 < res.t_end_s < 1.0


def test_unprotected_pair_really_collides_in_both():
    """Bipyramid without volume terms and without non-neighbour repulsion (k_r = 0): the
    apexes 4 and 5 carry no potential; started on the same side, moving towards each other,
    the edges pull both to the same apex point. Both the batch and the exact re-check touch,
    and E14 certifies nothing (an unprotected pair)."""
    spec = bipyramid(0.5)
    gains = Gains(k_v=0.0, k_r=0.0)
    apex = BIPYRAMID[3]
    q0 = BIPYRAMID.copy()
    q0[3] = apex + [0.4, 0.0, 0.0]
    q0[4] = apex - [0.4, 0.0, 0.0]
    p0 = np.zeros_like(q0)
    p0[3], p0[4] = [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]
    batch = simulate(spec, gains, q0, p0, duration_s=3.0)
    assert batch.collision[0]
    res = recheck_run(spec, gains, q0, p0, duration_s=3.0)
    assert res.status == "touch" and res.touches
    assert res.min_margin_pair == (3, 4) and res.touch_time_s is not None
    assert 0.0 < res.touch_time_s < 1.0
    assert res.e14.unprotected_pairs == 1 and res.e14.log10_bound == -math.inf
    assert res.as_dict()["e14_log10_bound"] is None  # JSON-safe


def test_e14_bound_in_log10_survives_underflow():
    """A start with a huge V(0) (large volume error) has a bound below double precision; the
    log10 form still holds it."""
    spec = tetra(0.5)
    q = np.array([[0, 0, 0], [12.0, 0, 0], [0, 12.0, 0], [0, 0, 12.0]])
    b = e14_bound(spec, Gains(k_v=2.0), q)
    assert b.v0 > 1000 and b.bound_m == 0.0
    assert math.isclose(b.log10_bound, math.log10(1.5) - (1 + b.v0) / math.log(10), rel_tol=1e-12)
