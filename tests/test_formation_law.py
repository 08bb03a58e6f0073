"""The control law: locality, invariances, zero sum, NaN rows, saturation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.formation import (
    Gains,
    agent_control,
    all_control_parts,
    all_controls,
    clip_norm,
    saturate,
    saturate_parts,
)
from tests._formation_fixtures import BIPYRAMID, TETRA, bipyramid, tetra

seeds = st.integers(0, 2**31 - 1)


def random_config(spec, seed, spread=2.5):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-spread, spread, (spec.n, 3))
    return q, rng.normal(size=q.shape)


def rotation(seed):
    a = np.random.default_rng(seed).normal(size=(3, 3))
    qm, r = np.linalg.qr(a)
    qm = qm * np.sign(np.diag(r))
    if np.linalg.det(qm) < 0:
        qm[:, 0] *= -1
    return qm


@pytest.mark.parametrize("make", [tetra, bipyramid])
@settings(max_examples=30, deadline=None)
@given(seed=seeds)
def test_agent_control_equals_all_controls(make, seed):
    spec = make()
    gains = Gains(k_r=1.5)
    q, p = random_config(spec, seed)
    u = all_controls(spec, gains, q, p)
    rep, oth = all_control_parts(spec, gains, q, p)
    for i in range(spec.n):
        t = agent_control(spec, gains, i, q - q[i], p[i])
        np.testing.assert_allclose(t.total, u[i], atol=1e-9)
        np.testing.assert_allclose(t.repulsive, rep[i], atol=1e-9)
        np.testing.assert_allclose(
            t.total, t.edge_attraction + t.edge_repulsion + t.nonneighbour_repulsion + t.volume
            + t.damping, atol=1e-12)
        assert t.missing == ()


def test_all_controls_vectorised_over_runs():
    spec = tetra()
    rng = np.random.default_rng(3)
    q = rng.uniform(-3, 3, (5, 7, 4, 3))
    p = rng.normal(size=q.shape)
    u = all_controls(spec, Gains(), q, p)
    assert u.shape == q.shape
    np.testing.assert_allclose(u[2, 5], all_controls(spec, Gains(), q[2, 5], p[2, 5]), atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(seed=seeds, shift=st.tuples(*[st.floats(-50, 50)] * 3))
def test_translation_and_rotation_invariance(seed, shift):
    """u(Rq + b, Rp) = R u(q, p) for proper rotations; a reflection does NOT commute (7.3)."""
    spec = bipyramid()
    gains = Gains()
    q, p = random_config(spec, seed)
    u = all_controls(spec, gains, q, p)
    np.testing.assert_allclose(all_controls(spec, gains, q + np.array(shift), p), u, atol=1e-8)
    R = rotation(seed)
    np.testing.assert_allclose(all_controls(spec, gains, q @ R.T, p @ R.T), u @ R.T, atol=1e-8)


def test_reflection_changes_the_law():
    spec = tetra()
    gains = Gains()
    q, p = random_config(spec, 11)
    F = np.diag([1.0, 1.0, -1.0])
    diff = all_controls(spec, gains, q @ F, p @ F) - all_controls(spec, gains, q, p) @ F
    assert np.abs(diff).max() > 0.1
    # and with the volume term off, the law is reflection-equivariant again
    g0 = Gains(k_v=0.0)
    np.testing.assert_allclose(all_controls(spec, g0, q @ F, p @ F),
                               all_controls(spec, g0, q, p) @ F, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(seed=seeds)
def test_interaction_terms_sum_to_zero(seed):
    """E15: sum_i of the pairwise and volume terms is zero (only damping moves the centroid)."""
    spec = bipyramid()
    gains = Gains(k_r=2.0)
    q, p = random_config(spec, seed)
    u = all_controls(spec, gains, q, p)
    np.testing.assert_allclose(u.sum(axis=0), -gains.k_d * p.sum(axis=0), atol=1e-8)


def test_zero_at_target_and_nan_rows_are_skipped_and_listed():
    spec = bipyramid()
    gains = Gains()
    u = all_controls(spec, gains, BIPYRAMID, np.zeros((5, 3)))
    np.testing.assert_allclose(u, 0.0, atol=1e-9)
    q, p = random_config(spec, 5)
    rel = q - q[0]
    rel[4] = np.nan  # agent index 4 (id 5) unknown: neighbour of 0 and member of tuple (0,1,2,4)
    t = agent_control(spec, gains, 0, rel, p[0])
    assert t.missing == (4,)
    assert np.all(np.isfinite(t.total))
    # the 4 <-> 5 pair is a non-neighbour: agent 3 does not "need" agent 4
    rel3 = q - q[3]
    rel3[4] = np.nan
    assert agent_control(spec, gains, 3, rel3, p[3]).missing == ()
    # row i itself is ignored even when garbage
    rel0 = q - q[0]
    rel0[0] = np.nan
    np.testing.assert_allclose(agent_control(spec, gains, 0, rel0, p[0]).total,
                               all_controls(spec, gains, q, p)[0], atol=1e-9)


def test_nonneighbour_repulsion_only_inside_R():
    spec = bipyramid()
    gains = Gains()
    q = BIPYRAMID.copy()
    t = agent_control(spec, gains, 3, q - q[3], np.zeros(3))
    assert np.all(t.nonneighbour_repulsion == 0.0)
    q[4] = q[3] + np.array([0.0, 0.0, -1.0])  # apexes 1 m apart, R = 3.27
    t = agent_control(spec, gains, 3, q - q[3], np.zeros(3))
    assert t.nonneighbour_repulsion[2] > 0  # pushed up, away from the other apex


@settings(max_examples=100, deadline=None)
@given(st.tuples(*[st.floats(-50, 50)] * 3), st.tuples(*[st.floats(-50, 50)] * 3),
       st.floats(0.5, 10.0))
def test_saturate_keeps_repulsion_first_and_respects_limit(rep, oth, amax):
    rep, oth = np.array(rep), np.array(oth)
    u = saturate_parts(rep, oth, amax)
    assert np.linalg.norm(u) <= amax * (1 + 1e-9) + 1e-12
    nr = np.linalg.norm(rep)
    if nr >= amax:
        np.testing.assert_allclose(u, rep * amax / nr, atol=1e-9)
    else:
        # u = rep + s * oth with s in [0, 1]: the whole repulsion is still there
        resid = u - rep
        if np.linalg.norm(oth) > 1e-9:
            s = np.dot(resid, oth) / np.dot(oth, oth)
            assert -1e-9 <= s <= 1 + 1e-9
            np.testing.assert_allclose(resid, s * oth, atol=1e-7)
        if np.linalg.norm(rep + oth) <= amax:
            np.testing.assert_allclose(u, rep + oth, atol=1e-9)


def test_saturate_vs_plain_clip_on_a_near_contact():
    """Near contact with a large attractive/volume pull, plain clipping scales the repulsion
    down with everything else; priority saturation keeps all of it."""
    spec = tetra(0.5)
    gains = Gains(k_v=20.0)
    q = TETRA.copy() * 1.6
    q[1] = q[0] + np.array([0.6, 0.0, 0.0])  # pair (1, 2) 0.1 m from contact
    t = agent_control(spec, gains, 0, q - q[0], np.zeros(3))
    amax = 12.0
    assert np.linalg.norm(t.total) > amax  # the limit is active
    pri = saturate(t, amax)
    clip = clip_norm(t.total, amax)
    axis = np.array([1.0, 0.0, 0.0])
    rep_mag = -np.dot(t.repulsive, axis)
    assert rep_mag < amax
    assert -np.dot(pri, axis) >= -np.dot(clip, axis)
    assert np.linalg.norm(pri) <= amax + 1e-9
    s = np.dot(pri - t.repulsive, t.other) / np.dot(t.other, t.other)
    np.testing.assert_allclose(pri, t.repulsive + s * t.other, atol=1e-9)
    assert 0.0 <= s < 1.0


def test_tetra_rotated_target_is_equilibrium():
    R = rotation(7)
    spec = tetra()
    u = all_controls(spec, Gains(), TETRA @ R.T + 3.0, np.zeros((4, 3)))
    np.testing.assert_allclose(u, 0.0, atol=1e-9)
