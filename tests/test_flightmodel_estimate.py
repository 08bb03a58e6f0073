"""Statistics of the estimate-error model (flightmodel.estimate) over long seeded runs.

The reference figures are REAL_SITL.md §1 (PX4 EKF2 on SIH against SIH ground truth,
ArduCopter EKF3): each figure within 25 % of the measured value (centre of the measured range).
"""

from __future__ import annotations

import numpy as np
import pytest

from flightmodel.estimate import (
    ARDUPILOT_EKF3,
    ESTIMATES,
    NONE,
    PX4_EKF2,
    EstimateBatch,
    derive_seed,
    drift_rate_mps,
    estimate_params,
    expected_figures,
)

DT = 0.02  # the flight-model simulator's and the emulator's estimate rate (50 Hz)


def run_errors(params, shape, seed, duration_s, dt=DT, keys=None):
    """(pos_err, vel_err) of shape (T, *shape, 3) sampled every dt."""
    b = EstimateBatch(params, shape, seed, keys=keys)
    n = int(round(duration_s / dt))
    pe = np.empty((n, *shape, 3))
    ve = np.empty((n, *shape, 3))
    for k in range(n):
        b.advance(dt)
        pe[k] = b.pos_err_m
        ve[k] = b.vel_err_mps
    return pe, ve


@pytest.fixture(scope="module")
def px4_run():
    return run_errors(PX4_EKF2, (100,), 3, 120.0)


@pytest.fixture(scope="module")
def ap_run():
    return run_errors(ARDUPILOT_EKF3, (100,), 4, 120.0)


def within(value, target, rel=0.25):
    return abs(value - target) <= rel * abs(target)


def test_px4_velocity_error_rms_per_axis(px4_run):
    _, ve = px4_run
    rms = np.sqrt(np.mean(ve**2, axis=(0, 1)))
    # measured 0.32-0.36 east, 0.15-0.22 north, 0.09-0.16 up
    for got, target in zip(rms, (0.34, 0.185, 0.125), strict=True):
        assert within(got, target), rms


def test_px4_position_error_std_and_vertical_offset(px4_run):
    pe, _ = px4_run
    std = pe.std(axis=0).mean(axis=0)  # per vehicle, about its own mean (the offset)
    assert within(std[0], 0.23) and within(std[1], 0.13), std
    offsets = np.abs(pe[..., 2].mean(axis=0))
    # measured: a 0.2-0.4 m vertical offset; over 120 s the correlated part of each vehicle's
    # vertical error averages to within +-0.05 m (3 sigma), hence the wider bounds per vehicle
    assert np.all((offsets > 0.15) & (offsets < 0.45)), offsets
    assert within(offsets.mean(), 0.3), offsets.mean()
    # one sign for every vehicle of the model (vert_bias_sign), horizontally no offset: the
    # relative height offset of two vehicles is at most 0.2 m
    assert np.all(pe[..., 2].mean(axis=0) > 0)
    rel = pe[..., 2].mean(axis=0)
    assert rel.max() - rel.min() < 0.3
    assert np.all(np.abs(pe[..., :2].mean(axis=(0, 1))) < 0.03)


def test_px4_position_drifts_from_integrated_velocity(px4_run):
    pe, ve = px4_run
    # the truth cancels out of p_est - int v_est; a moving vehicle gives the same figure
    t = np.arange(len(pe))[:, None, None] * DT
    true_v = np.array([1.0, -0.5, 0.2]) * np.sin(0.3 * t)
    true_p = np.cumsum(true_v, axis=0) * DT
    true_v = np.concatenate([true_v[:1], 0.5 * (true_v[1:] + true_v[:-1])])  # trapezoid-exact
    d = drift_rate_mps(true_p + pe, true_v + ve, DT)
    d0 = drift_rate_mps(pe, ve, DT)
    np.testing.assert_allclose(d, d0, rtol=0.05)
    # measured 0.1-0.25 m/s: both horizontal axes in that range (not consistent estimates)
    assert 0.1 <= d0[1] < d0[0] <= 0.25, d0


def test_px4_position_error_stays_bounded(px4_run):
    pe, _ = px4_run
    half = len(pe) // 2
    first, second = pe[:half, :, :2].std(axis=0), pe[half:, :, :2].std(axis=0)
    assert np.all(np.abs(pe[..., :2]) < 1.5)  # no random walk: GPS anchors it (6+ sigma)
    np.testing.assert_allclose(second.mean(axis=0), first.mean(axis=0), rtol=0.15)


def test_px4_velocity_error_is_correlated_not_white(px4_run):
    _, ve = px4_run
    lag = int(round(0.5 / DT))
    x = ve[:, :, 0]
    rho = np.mean(x[lag:] * x[:-lag]) / np.mean(x * x)
    # Gauss-Markov tau_v = 0.9 s: exp(-0.5 / 0.9) = 0.57 (times the GM share of the variance)
    assert 0.4 < rho < 0.7


def test_ardupilot_small_errors_and_drift(ap_run):
    pe, ve = ap_run
    d = drift_rate_mps(pe, ve, DT)
    # measured: position drifting from the integral of velocity by 2-3 cm/s horizontally
    assert within(d[0], 0.025) and within(d[1], 0.025), d
    std = pe.std(axis=0).mean(axis=0)
    assert np.all(std[:2] < 0.05) and np.all(std[:2] > 0.01), std  # edges settle at 2-5 cm
    assert np.sqrt(np.mean(ve[..., :2] ** 2)) < 0.05


@pytest.mark.parametrize("params", [PX4_EKF2, ARDUPILOT_EKF3])
def test_stationary_figures_match_the_constants(params):
    pe, ve = run_errors(params, (100,), 11, 80.0)
    fig = expected_figures(params)
    np.testing.assert_allclose(np.sqrt(np.mean(ve**2, axis=(0, 1))), fig["vel_rms_mps"],
                               rtol=0.1)
    np.testing.assert_allclose(pe.std(axis=0).mean(axis=0), fig["pos_std_m"], rtol=0.1)


def test_statistics_do_not_depend_on_the_step():
    _, fast = run_errors(PX4_EKF2, (100,), 5, 20.0, dt=0.004)
    _, slow = run_errors(PX4_EKF2, (100,), 5, 20.0, dt=0.02)
    np.testing.assert_allclose(np.sqrt(np.mean(fast**2, axis=(0, 1))),
                               np.sqrt(np.mean(slow**2, axis=(0, 1))), rtol=0.12)


def test_seeded_reproducible_and_seed_dependent():
    a = run_errors(PX4_EKF2, (3, 4), 42, 5.0)
    b = run_errors(PX4_EKF2, (3, 4), 42, 5.0)
    c = run_errors(PX4_EKF2, (3, 4), 43, 5.0)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.allclose(a[0], c[0])
    # elements differ from each other (independent streams)
    assert not np.allclose(a[1][:, 0, 0], a[1][:, 0, 1])


def test_vectorised_equals_per_element_runs():
    shape = (3, 4)
    pe, ve = run_errors(PX4_EKF2, shape, 9, 3.0)
    keys = derive_seed(9, np.arange(12)).reshape(shape)
    for r in range(3):
        for a in range(4):
            pe1, ve1 = run_errors(PX4_EKF2, (), 0, 3.0, keys=keys[r, a])
            np.testing.assert_array_equal(pe1, pe[:, r, a])
            np.testing.assert_array_equal(ve1, ve[:, r, a])
    # a single vehicle seeded derive_seed(seed, k) is element k of a (n,) batch, also of a
    # batch large enough to draw its noise one step at a time (the single one draws blocks)
    for n in (12, 2500):
        one = EstimateBatch(PX4_EKF2, (), keys=derive_seed(9, 5))
        batch = EstimateBatch(PX4_EKF2, (n,), 9)
        for _ in range(60):
            p1, v1 = one.step(np.zeros(3), np.ones(3), DT)
            pb, vb = batch.step(np.zeros((n, 3)), np.ones((n, 3)), DT)
            np.testing.assert_array_equal(p1, pb[5])
            np.testing.assert_array_equal(v1, vb[5])


def test_none_is_exact():
    rng = np.random.default_rng(0)
    b = EstimateBatch(NONE, (5, 2), 1)
    for _ in range(20):
        p, v = rng.normal(size=(5, 2, 3)) * 10, rng.normal(size=(5, 2, 3))
        ep, ev = b.step(p, v, DT)
        np.testing.assert_array_equal(ep, p)
        np.testing.assert_array_equal(ev, v)
    assert not NONE.enabled and PX4_EKF2.enabled


def test_step_adds_the_error_to_the_truth():
    b = EstimateBatch(PX4_EKF2, (2,), 1)
    p = np.array([[1.0, 2.0, 3.0], [-4.0, 5.0, 6.0]])
    ep, ev = b.step(p, np.zeros((2, 3)), DT)
    np.testing.assert_allclose(ep - p, b.pos_err_m)
    np.testing.assert_allclose(ev, b.vel_err_mps)
    with pytest.raises(ValueError):
        b.advance(0.0)


def test_resolver():
    assert estimate_params("auto", "px4", "ideal") is NONE
    assert estimate_params("auto", "ardupilot", "ideal") is NONE
    for resp in ("realistic", "px4_sih", "arducopter"):  # any non-ideal response: a real one
        assert estimate_params("auto", "px4", resp) is PX4_EKF2
        assert estimate_params("auto", "ardupilot", resp) is ARDUPILOT_EKF3
    assert estimate_params("px4_ekf2", "ardupilot", "ideal") is PX4_EKF2
    assert estimate_params("none", "px4", "realistic") is NONE
    assert set(ESTIMATES) == {"auto", "none", "px4_ekf2", "ardupilot_ekf3"}
    with pytest.raises(ValueError, match="estimate: unknown 'ekf9'"):
        estimate_params("ekf9", "px4", "realistic")


def test_random_sign_vertical_offset_when_the_model_says_so():
    import dataclasses

    from flightmodel.estimate import PX4_EKF2, EstimateBatch

    est = EstimateBatch(dataclasses.replace(PX4_EKF2, vert_bias_sign=0.0), (200,), seed=3)
    off = est.pos_err_m[..., 2]
    assert (off > 0.1).any() and (off < -0.1).any()
