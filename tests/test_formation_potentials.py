"""Potentials and signed volume: closed forms, finite-difference gradients, barrier guard."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.formation import Gains, agent_control, potential, signed_volume, volume_gradients
from companion.formation.law import all_controls
from companion.formation.potentials import (
    edge_force_magnitude,
    grad_phi_qi,
    grad_psi_qi,
    phi,
    psi,
    repulsion_force_magnitude,
)
from tests._formation_fixtures import TETRA, bipyramid, tetra

coord = st.floats(-3.0, 3.0, allow_nan=False)
vec = st.tuples(coord, coord, coord).map(np.array)
H = 1e-6


def fd_grad(f, x: np.ndarray) -> np.ndarray:
    g = np.zeros_like(x)
    for k in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[k] = H
        g[k] = (f(x + e) - f(x - e)) / (2 * H)
    return g


def test_phi_values_of_fig2():
    """E6: phi for d = 2, c = 1 at the values the reconstruction lists."""
    r = np.array([1.2, 1.5, 2.0, 3.0, 5.0])
    np.testing.assert_allclose(phi(r, 2.0, 1.0), [0.8094, 0.1931, 0.0, 0.3069, 1.6137], atol=1e-4)
    assert np.isinf(phi(1.0, 2.0, 1.0)) and np.isinf(phi(0.5, 2.0, 1.0))


def test_psi_vanishes_beyond_R_and_is_c1():
    assert psi(2.5, 2.0, 1.0) == 0.0 and psi(2.0, 2.0, 1.0) == 0.0
    assert psi(1.5, 2.0, 1.0) > 0.0
    # C^1 at R: one-sided slope -> 0
    assert abs((psi(2.0 - 1e-6, 2.0, 1.0) - psi(2.0, 2.0, 1.0)) / 1e-6) < 1e-5


@settings(max_examples=60, deadline=None)
@given(vec, st.floats(1.2, 4.0), st.floats(0.1, 1.0))
def test_grad_phi_matches_finite_difference(rel, d, c):
    r = np.linalg.norm(rel)
    if r <= c + 0.05:
        return
    qj = rel

    def f(qi):
        return float(phi(np.linalg.norm(qj - qi), d, c))

    num = fd_grad(f, np.zeros(3))
    np.testing.assert_allclose(grad_phi_qi(rel, d, c), num, rtol=1e-5, atol=1e-7)


@settings(max_examples=60, deadline=None)
@given(vec, st.floats(1.2, 4.0), st.floats(0.1, 1.0))
def test_grad_psi_matches_finite_difference(rel, R, c):
    r = np.linalg.norm(rel)
    if r <= c + 0.05 or abs(r - R) < 1e-4:
        return

    def f(qi):
        return float(psi(np.linalg.norm(rel - qi), R, c))

    num = fd_grad(f, np.zeros(3))
    np.testing.assert_allclose(grad_psi_qi(rel, R, c), num, rtol=1e-5, atol=1e-7)
    assert np.dot(grad_psi_qi(rel, R, c), rel) >= 0.0  # -grad points away from j: repulsion


@settings(max_examples=60, deadline=None)
@given(vec, vec, vec, vec)
def test_volume_gradient_each_vertex_matches_finite_difference(a, b, c, m):
    pts = [a, b, c, m]
    grads = volume_gradients(*pts)
    for v in range(4):

        def f(x, v=v):
            p = list(pts)
            p[v] = x
            return float(signed_volume(*p))

        np.testing.assert_allclose(grads[v], fd_grad(f, pts[v]), rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(sum(grads), 0.0, atol=1e-10)


def test_volume_sign_convention_and_reflection():
    """E3/7.3: the regular tetrahedron is right-handed (+0.9428); swapping labels or
    reflecting flips the sign; a proper rotation does not."""
    assert signed_volume(*TETRA) == pytest.approx(8 / (6 * np.sqrt(2)), rel=1e-6)
    assert signed_volume(TETRA[1], TETRA[0], TETRA[2], TETRA[3]) == pytest.approx(-0.942809, 1e-5)
    refl = TETRA * np.array([1, 1, -1])
    assert signed_volume(*refl) == pytest.approx(-0.942809, rel=1e-5)
    th = 0.7
    rot = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    assert signed_volume(*(TETRA @ rot.T)) == pytest.approx(0.942809, rel=1e-5)


@pytest.mark.parametrize("make,vp", [(tetra, "quadratic"), (tetra, "pseudo_huber"),
                                     (bipyramid, "quadratic")])
@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_law_is_minus_gradient_of_total_potential(make, vp, seed):
    """E11/E12: u + k_d p = -grad P (finite differences of P), away from the barrier."""
    spec = make()
    gains = Gains(k_a=1.3, k_r=0.7, k_v=2.5, k_d=2.0, volume_potential=vp)
    rng = np.random.default_rng(seed)
    q = rng.uniform(-2.5, 2.5, (spec.n, 3))
    r = np.linalg.norm(q[:, None] - q[None], axis=-1) + np.eye(spec.n) * 10
    if (r - spec.collision_distance_m).min() < 0.1:
        return
    p = rng.normal(size=q.shape)
    u = all_controls(spec, gains, q, p) + gains.k_d * p
    num = -fd_grad(lambda x: float(potential(spec, gains, x)), q)
    np.testing.assert_allclose(u, num, rtol=1e-4, atol=1e-5)


def test_guarded_force_never_flips_or_overflows():
    """7.1: below c + eps the guarded force is the (finite, repulsive) value at c + eps."""
    d, c, eps = 2.0, 0.5, 0.01
    sat = (c + eps - d) / ((d - c) * eps)
    r = np.array([0.0, 0.2, c - 0.1, c, c + eps / 2, c + eps])
    f = edge_force_magnitude(r, d, c, eps)
    assert np.all(np.isfinite(f))
    np.testing.assert_allclose(f, sat)
    assert sat < 0  # repulsive
    # the raw formula flips to attraction below c: the guard must not
    assert (0.3 - d) / ((d - c) * (0.3 - c)) > 0
    g = repulsion_force_magnitude(r, 2.0, c, eps)
    np.testing.assert_allclose(g, sat)
    assert repulsion_force_magnitude(2.5, 2.0, c, eps) == 0.0


@pytest.mark.parametrize("r", [0.3, 0.5, 0.505, 0.0])
def test_agent_control_at_and_inside_barrier(r):
    """r < c, r = c, r within eps, r = 0: finite, repulsive, saturated, flagged."""
    spec = tetra(0.5)
    gains = Gains(k_v=0.0)
    q = TETRA.copy()
    q[1] = q[0] + np.array([r, 0.0, 0.0])
    p = np.zeros_like(q)
    t0 = agent_control(spec, gains, 0, q - q[0], p[0])
    t1 = agent_control(spec, gains, 1, q - q[1], p[1])
    assert t0.barrier_violation and t1.barrier_violation
    assert np.all(np.isfinite(t0.total)) and np.all(np.isfinite(t1.total))
    axis = np.array([1.0, 0.0, 0.0]) if r > 0 else np.array([1.0, 2.0, 3.0]) / np.sqrt(14)
    sat = (0.51 - 2.0) / (1.5 * 0.01)
    # the pair's own repulsion: the other edges of agent 0 are far from their barriers
    pair_only = gains.k_a * sat * axis
    rest0 = agent_control(spec, gains, 0, np.where(np.arange(4)[:, None] == 1, np.nan, q - q[0]),
                          p[0])
    np.testing.assert_allclose(t0.total - rest0.total, pair_only, atol=1e-9)
    assert np.dot(t0.edge_repulsion, axis) < 0 < np.dot(t1.edge_repulsion, axis)
    assert t0.min_margin_m == pytest.approx(r - 0.5)
