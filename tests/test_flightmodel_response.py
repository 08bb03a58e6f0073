"""flightmodel.response: named responses, the vectorised model, its plain-float twin, and the
point mass that stands for the emulator's rigid body."""

from __future__ import annotations

import math

import numpy as np
import pytest

from benchmarks.probe_figures import FIGURES, airframe_figures, point_mass_figures
from flightmodel.response import (
    ARDUCOPTER,
    IDEAL,
    PX4_SIH,
    PX4_SIH_PROBE_BIAS_ENU,
    RESPONSES,
    PointMassBatch,
    ResponseBatch,
    ResponseParams,
    ScalarResponse,
    draw_bias,
    response_params,
)
from sim_bridge.airframe import Airframe


def test_names_resolve_per_flavour_and_bad_names_are_refused():
    assert RESPONSES == ("ideal", "realistic", "px4_sih", "arducopter")
    assert response_params("realistic", "px4") is PX4_SIH
    assert response_params("realistic", "ardupilot") is ARDUCOPTER
    assert response_params("px4_sih", "ardupilot") is PX4_SIH
    assert response_params("ideal", "ardupilot") is IDEAL and IDEAL.passthrough
    with pytest.raises(ValueError, match="ideal, realistic, px4_sih, arducopter"):
        response_params("fast")
    with pytest.raises(ValueError, match="autopilot"):
        response_params("realistic", "inav")
    with pytest.raises(ValueError, match="drag_per_s"):
        ResponseParams("x", drag_per_s=-1.0)
    # the physics behind the names
    assert PX4_SIH.drag_per_s == 1.0  # SIH_KDV 1 N/(m/s) on SIH_MASS 1 kg
    assert PX4_SIH.accel_hor_limit_mps2 == 5.0  # MPC_ACC_HOR_MAX < g tan(45 deg)
    assert ARDUCOPTER.accel_hor_limit_mps2 == pytest.approx(9.81 * math.tan(math.radians(30)))
    assert not ARDUCOPTER.has_bias and PX4_SIH.has_bias


@pytest.mark.parametrize("params", [PX4_SIH, ARDUCOPTER, IDEAL], ids=lambda p: p.name)
def test_scalar_path_equals_the_vectorised_step(params):
    rng = np.random.default_rng(7)
    n = 6
    bias = draw_bias(PX4_SIH, 3, np.arange(n))
    batch = ResponseBatch(params, (n,), bias_enu=bias)
    scalars = [ScalarResponse(params, tuple(b)) for b in bias]
    for k in range(1500):
        h = (0.002, 0.004, 0.0025)[k % 3]
        a = rng.normal(scale=4.0, size=(n, 3)) if k % 50 < 25 else np.zeros((n, 3))
        if k % 300 == 299:  # the autopilot's own loops take over for a moment
            batch.track(a)
            for s, ai in zip(scalars, a, strict=True):
                s.track(*ai)
            continue
        got = batch.command(a, h)
        for s, ai, gi in zip(scalars, a, got, strict=True):
            np.testing.assert_allclose(s.shape(*ai, h), gi, rtol=0, atol=1e-9)
    v = rng.normal(size=(n, 3))
    out = ResponseBatch(params, (n,), bias_enu=bias).step(np.ones(3), v, 0.002)
    ref = ResponseBatch(params, (n,), bias_enu=bias).command(np.ones(3), 0.002)
    np.testing.assert_allclose(out, ref - params.drag_per_s * v)


def test_batches_of_any_shape_masks_and_seeded_biases():
    shape = (5, 4)  # (runs, agents)
    b = ResponseBatch(PX4_SIH, shape, seed=11)
    assert b.bias.shape == (5, 4, 3)
    flat = b.bias.reshape(-1, 3)
    for k in (0, 7, 19):  # element k of a batch == a vehicle with key k
        np.testing.assert_array_equal(flat[k], draw_bias(PX4_SIH, 11, k))
    hor = np.hypot(flat[:, 0], flat[:, 1])
    assert np.all((hor >= 0.16) & (hor <= 0.42)) and np.all(np.abs(flat[:, 2]) >= 0.03)
    assert not np.array_equal(ResponseBatch(PX4_SIH, shape, seed=12).bias, b.bias)
    a = b.command(np.full(shape + (3,), 1.0), 0.1)
    mask = np.zeros(shape, bool)
    mask[1, 2] = True
    b.reset(mask)
    assert np.all(b.f[1, 2] == 0.0) and np.all(b.f[0, 0] == a[0, 0] - b.bias[0, 0])
    np.testing.assert_array_equal(ResponseBatch(ARDUCOPTER, shape).bias, 0.0)


@pytest.mark.parametrize(
    ("name", "autopilot", "bias"),
    [("realistic", "px4", PX4_SIH_PROBE_BIAS_ENU), ("realistic", "ardupilot", None),
     ("ideal", "px4", None)],
)
def test_point_mass_reproduces_the_emulator_airframe_on_the_probes(name, autopilot, bias):
    air = airframe_figures(lambda: Airframe(response=name, autopilot=autopilot,
                                            bias_enu_mps2=bias))
    pm = point_mass_figures(
        lambda: PointMassBatch(response_params(name, autopilot), (), bias_enu=bias))
    for fig, x, y in zip(FIGURES, air, pm, strict=True):
        assert abs(x - y) <= 0.03 * abs(x) + 0.005, (fig, x, y)


def test_point_mass_batch_runs_many_vehicles_at_once():
    m = PointMassBatch(PX4_SIH, (3, 2), seed=1)
    m.reset(np.array([0.0, 0.0, 5.0]))
    for _ in range(500):
        m.step(np.array([1.0, 0.0, 0.0]), 0.002)
    # 1 s of +1 m/s^2 east with drag 1 /s, lag 0.2 s, attitude lag: below 1 - 1/e, positive
    assert np.all((m.v[..., 0] > 0.2) & (m.v[..., 0] < 0.63 + 0.3))
    assert np.all(np.isfinite(m.acceleration))
    single = PointMassBatch(PX4_SIH, (), seed=1, keys=np.array(4))
    single.reset(np.array([0.0, 0.0, 5.0]))
    for _ in range(500):
        single.step(np.array([1.0, 0.0, 0.0]), 0.002)
    np.testing.assert_allclose(single.v, m.v[2, 0], atol=1e-12)  # key 4 = flat index 4


@pytest.mark.slow  # 12 probe runs on the point mass: ~3 s on a free core
def test_committed_constants_are_the_fit_optimum_among_their_neighbours():
    """benchmarks/fit_response.py's result is what flightmodel.response commits: each
    constant's grid neighbours fit REAL_SITL.md's probes worse."""
    from benchmarks.fit_response import arducopter_candidate, px4_candidate

    best, bias, *_ = px4_candidate(PX4_SIH.drag_per_s, PX4_SIH.lag_s)
    np.testing.assert_allclose(bias, PX4_SIH_PROBE_BIAS_ENU, atol=0.006)
    assert 0.16 <= math.hypot(bias[0], bias[1]) <= 0.42 and 0.03 <= abs(bias[2]) <= 0.07
    for drag, lag in ((0.9, 0.2), (1.1, 0.2), (1.0, 0.15), (1.0, 0.25)):
        assert px4_candidate(drag, lag)[0] > best, (drag, lag)
    a = ARDUCOPTER
    best = arducopter_candidate(a.jerk_max_hor_mps3, a.lag_s, a.drag_per_s)[0]
    for jerk, lag, drag in ((5.0, 0.05, 0.0), (6.0, 0.05, 0.0), (7.0, 0.05, 0.0),
                            (6.5, 0.0, 0.0), (6.5, 0.1, 0.0), (6.5, 0.05, 0.02)):
        assert arducopter_candidate(jerk, lag, drag)[0] > best, (jerk, lag, drag)
