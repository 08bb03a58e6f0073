"""The convergence criterion (companion.convergence): tolerances, filter, hysteresis, and the
companion's tracker agreeing with the report's series on the same data."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.convergence import (
    ConvergenceRule,
    ConvergenceTracker,
    converged_series,
    distance_tolerance_m,
    volume_gradient_m2,
    volume_tolerance_m3,
)
from companion.formation.volume import signed_volume

A = 2.0
TETRA = np.array([[0, 0, 0], [A, 0, 0], [A / 2, A * math.sqrt(3) / 2, 0],
                  [A / 2, A * math.sqrt(3) / 6, A * math.sqrt(2 / 3)]])
EDGES = np.array([(i, j) for i in range(4) for j in range(i + 1, 4)])
D = np.full(6, A)
ALPHA = np.array([A**3 / (6 * math.sqrt(2))])
DT = 0.02


def _errors(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(T, 4, 3) -> edge errors (T, 6), volume errors (T, 1), gradients (T, 1)."""
    lengths = np.linalg.norm(q[:, EDGES[:, 1]] - q[:, EDGES[:, 0]], axis=-1)
    vol = signed_volume(q[:, 0], q[:, 1], q[:, 2], q[:, 3])[:, None]
    return lengths - D, vol - ALPHA, volume_gradient_m2(q)[:, None]


def _noisy(seconds: float, sigma: float, corr_s: float, seed: int, bias=None) -> np.ndarray:
    """The target tetrahedron seen through a GPS-class estimate: per vehicle and axis a
    first-order (AR(1)) error of std ``sigma`` m and correlation time ``corr_s``."""
    rng = np.random.default_rng(seed)
    n = int(seconds / DT)
    phi = math.exp(-DT / corr_s)
    x = rng.normal(0, sigma, (4, 3))
    out = np.empty((n, 4, 3))
    for k in range(n):
        x = phi * x + math.sqrt(1 - phi * phi) * rng.normal(0, sigma, (4, 3))
        out[k] = x
    q = TETRA + out
    if bias is not None:
        q = q + bias
    return q


def test_tolerance_rule_is_max_of_absolute_and_relative():
    rule = ConvergenceRule(distance_tol=0.01, volume_tol=0.02, distance_tol_m=0.3,
                           volume_tol_m=0.3)
    np.testing.assert_allclose(distance_tolerance_m(rule, [2.0, 100.0]), [0.3, 1.0])
    # regular tetrahedron: g = (face area) / 3 = (sqrt(3)/4 a^2) / 3
    g = volume_gradient_m2(TETRA)
    assert g == pytest.approx(math.sqrt(3) / 4 * A * A / 3)
    assert volume_tolerance_m3(rule, ALPHA, g)[0] == pytest.approx(0.3 * g)
    assert volume_tolerance_m3(ConvergenceRule(volume_tol_m=0.0), ALPHA, g)[0] == pytest.approx(
        0.02 * ALPHA[0])


def test_volume_gradient_is_the_largest_vertex_derivative():
    rng = np.random.default_rng(2)
    q = TETRA + rng.normal(0, 0.3, (4, 3))
    best = 0.0
    for k in range(4):
        grad = np.zeros(3)
        for c in range(3):
            dq = np.zeros((4, 3))
            dq[k, c] = 1e-6
            grad[c] = (signed_volume(*(q + dq)) - signed_volume(*(q - dq))) / 2e-6
        best = max(best, float(np.linalg.norm(grad)))
    assert volume_gradient_m2(q) == pytest.approx(best, rel=1e-6)


def test_gps_grade_estimate_of_a_perfect_formation_converges_with_the_defaults():
    """The formation is exact; the estimate has 0.2 m per-axis noise (0.3 s correlation). The
    default criterion declares it converged within 3 s (the filter settling from the first
    sample) and keeps it for 90 % of a minute in every seed, 30 s or more at a stretch (the
    hold needs 5); the old 1 % rule never holds it 5 s."""
    rule = ConvergenceRule()
    for seed in range(5):
        q = _noisy(60.0, 0.2, 0.3, seed)
        e, v, g = _errors(q)
        t = np.arange(len(q)) * DT
        ok = converged_series(rule, t, e, D, v, ALPHA, g)
        assert ok[: int(3.0 / DT)].any()
        assert ok.mean() > 0.9, (seed, ok.mean())
        runs = np.diff(np.flatnonzero(np.diff(np.r_[0, ok.astype(int), 0])))[::2]
        assert runs.max() * DT >= 30.0
        old = converged_series(ConvergenceRule.relative(0.01, 0.02), t, e, D, v, ALPHA, g)
        old_runs = np.diff(np.flatnonzero(np.diff(np.r_[0, old.astype(int), 0])))[::2]
        assert old_runs.size == 0 or old_runs.max() * DT < 5.0


def test_a_real_error_is_not_converged():
    """One vehicle 0.5 m off its place (a standing error above the 0.3 m tolerance) is not
    converged, with or without estimate noise; nor is a mirrored formation."""
    bias = np.zeros((4, 3))
    bias[3, 2] = 0.5
    for sigma in (0.0, 0.1):
        q = _noisy(20.0, max(sigma, 1e-9), 0.3, 1, bias=bias)
        e, v, g = _errors(q)
        ok = converged_series(ConvergenceRule(), np.arange(len(q)) * DT, e, D, v, ALPHA, g)
        assert not ok[int(3 / DT):].any()
    mirror = TETRA * np.array([1.0, 1.0, -1.0])
    e, v, g = _errors(np.repeat(mirror[None], 100, axis=0))
    assert not converged_series(ConvergenceRule(), np.arange(100) * DT, e, D, v, ALPHA, g).any()


def test_one_noisy_sample_does_not_flip_it():
    """Converged at rest; one sample with a 1 m error on an edge: still converged (filter);
    the unfiltered rule flips on that sample."""
    q = np.repeat(TETRA[None], 300, axis=0)
    q[200, 3] += np.array([0.0, 0.0, 1.0])
    e, v, g = _errors(q)
    t = np.arange(300) * DT
    assert converged_series(ConvergenceRule(), t, e, D, v, ALPHA, g)[10:].all()
    raw = ConvergenceRule(filter_s=0.0, exit_factor=1.0)
    assert not converged_series(raw, t, e, D, v, ALPHA, g)[200]


def test_tracker_agrees_with_the_series():
    """The companion's sample-by-sample tracker and the report's series: the same states."""
    q = _noisy(30.0, 0.25, 0.5, 4)
    e, v, g = _errors(q)
    t = 1000.0 + np.arange(len(q)) * DT
    rule = ConvergenceRule()
    series = converged_series(rule, t, e, D, v, ALPHA, g)
    tr = ConvergenceTracker(rule)
    live = np.array([tr.update(t[k], e[k], D, v[k], ALPHA, g[k]) for k in range(len(t))])
    np.testing.assert_array_equal(live, series)
    assert 0 < series.mean() < 1  # the data does cross the thresholds
    # an unknown neighbour: not converged, the filter restarts
    assert not tr.update(t[-1] + DT, np.full(6, np.nan), D, v[-1], ALPHA, g[-1])
    assert tr.filtered == (None, None)
