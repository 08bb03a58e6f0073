"""The batch simulator's adaptive integrator (Dormand-Prince 5(4), a step per run) against the
fixed-step RK4 it replaced as default: same verdicts and figures within integration accuracy."""

from __future__ import annotations

import numpy as np
import pytest

from companion.formation import Gains, all_controls, random_starts, simulate
from companion.formation.batch import _lean_accel_cm
from tests._formation_fixtures import B_MINUS, M_PLUS, bipyramid, tetra


@pytest.fixture(scope="module")
def paper_pair():
    """12 random paper-mission starts (d = 2, rho = 0.5, default gains, eps 0.01), 30 s, both
    integrators."""
    spec = tetra(0.5)
    q0 = random_starts(spec, 12, seed=5)
    kw = dict(duration_s=30.0)
    return spec, q0, simulate(spec, Gains(), q0, **kw), simulate(spec, Gains(), q0,
                                                                  integrator="rk4", **kw)


def test_adaptive_reports_what_the_fixed_step_rk4_reports(paper_pair):
    _, _, ad, fx = paper_pair
    assert ad.integrator == "adaptive" and fx.integrator == "rk4"
    np.testing.assert_array_equal(ad.converged, fx.converged)
    np.testing.assert_array_equal(ad.wrong_orientation, fx.wrong_orientation)
    np.testing.assert_array_equal(ad.collision, fx.collision)
    assert ad.converged.all()
    # convergence times on the same 0.01 s grid: equal, or one grid step apart
    assert np.abs(ad.convergence_time_s - fx.convergence_time_s).max() <= 0.0100001
    np.testing.assert_allclose(ad.min_margin_m, fx.min_margin_m, atol=2e-3)
    np.testing.assert_allclose(ad.final_max_distance_error_m, fx.final_max_distance_error_m,
                               rtol=0.05, atol=1e-8)
    assert ad.final_max_volume_error_m3.max() < 1e-6


def test_adaptive_takes_far_fewer_steps_than_the_fixed_grid(paper_pair):
    _, _, ad, fx = paper_pair
    assert (fx.accepted_steps == 3000).all()
    # calm runs take long steps: under a fifth of the steps (6 law evaluations each vs 4,
    # so under a third of the law evaluations)
    assert np.median(ad.accepted_steps) < 3000 / 5
    assert (ad.rejected_steps >= 0).all()


def test_convergence_time_is_a_grid_time(paper_pair):
    _, _, ad, _ = paper_pair
    k = ad.convergence_time_s / ad.dt_s
    np.testing.assert_allclose(k, np.round(k), atol=1e-6)


def test_each_run_is_independent_of_the_others_in_the_batch(paper_pair):
    """A step size per run: a run simulated alone reports what it reports inside the batch."""
    spec, q0, ad, _ = paper_pair
    for k in (0, 7):
        one = simulate(spec, Gains(), q0[k], duration_s=30.0)
        assert one.convergence_time_s[0] == ad.convergence_time_s[k]
        np.testing.assert_allclose(one.final_q_m[0], ad.final_q_m[k], atol=1e-9)
        assert one.min_margin_m[0] == pytest.approx(ad.min_margin_m[k], abs=1e-9)


def test_near_contact_keeps_the_guard_and_matches_rk4():
    """S5 B- at rho = 1 comes within 0.041 m of contact: the guarded substeps near contact
    give the fixed-step figures (gap and settle time), and a start that hits the capped barrier
    still touches in both (pitfall 7.1: no step jumps across r = c unnoticed)."""
    spec = tetra(1.0)
    q0 = np.stack([M_PLUS, B_MINUS])
    ad = simulate(spec, Gains(), q0, duration_s=30.0)
    fx = simulate(spec, Gains(), q0, duration_s=30.0, integrator="rk4")
    np.testing.assert_allclose(ad.min_margin_m, fx.min_margin_m, atol=1e-3)
    np.testing.assert_allclose(ad.convergence_time_s, fx.convergence_time_s, atol=0.02)
    assert ad.refined_steps > 0
    # seed 2 run 9 touches under the default 0.01 m cap (tests/test_formation_batch.py)
    p = tetra(0.5)
    hit = random_starts(p, 12, seed=2)[9]
    a = simulate(p, Gains(), hit, duration_s=10.0)
    f = simulate(p, Gains(), hit, duration_s=10.0, integrator="rk4")
    assert a.collision[0] and f.collision[0]
    assert a.min_margin_m[0] == pytest.approx(f.min_margin_m[0], abs=0.02)


def test_recorded_trajectory_on_the_grid_matches_rk4():
    spec = tetra(0.5)
    q0 = random_starts(spec, 3, seed=9)
    ad = simulate(spec, Gains(), q0, duration_s=8.0, record_run=1, record_every=10)
    fx = simulate(spec, Gains(), q0, duration_s=8.0, record_run=1, record_every=10,
                  integrator="rk4")
    ta, tf = ad.trajectory, fx.trajectory
    np.testing.assert_allclose(ta.t_s, tf.t_s, atol=1e-9)
    np.testing.assert_allclose(ta.q_m, tf.q_m, atol=1e-4)
    np.testing.assert_allclose(ta.p_mps, tf.p_mps, atol=1e-3)
    np.testing.assert_allclose(ta.distances_m, tf.distances_m, atol=1e-4)
    np.testing.assert_allclose(ta.volumes_m3, tf.volumes_m3, atol=1e-4)
    np.testing.assert_allclose(ta.u_mps2, tf.u_mps2, atol=1e-2)


@pytest.mark.parametrize("gains", [Gains(), Gains(volume_potential="pseudo_huber", k_v=6.0),
                                   Gains(k_r=0.0)])
@pytest.mark.parametrize("shape", ["tetra", "bipyramid"])
def test_lean_law_equals_the_law(gains, shape):
    """The adaptive integrator's law evaluation equals all_controls (to rounding), including
    coincident agents and pairs inside the barrier epsilon."""
    spec = tetra(0.5) if shape == "tetra" else bipyramid(0.5)
    q = random_starts(spec, 40, seed=3)
    q[0, 1] = q[0, 0]
    q[1, 1] = q[1, 0] + [0.5005, 0.0, 0.0]
    p = np.random.default_rng(1).normal(size=q.shape)
    ref = all_controls(spec, gains, q, p)
    cm = _lean_accel_cm(spec, gains)(np.ascontiguousarray(q.transpose(2, 1, 0)),
                                     np.ascontiguousarray(p.transpose(2, 1, 0)))
    np.testing.assert_allclose(cm.transpose(2, 1, 0), ref, rtol=1e-12, atol=1e-12)


def test_unknown_integrator_is_refused():
    with pytest.raises(ValueError, match="integrator"):
        simulate(tetra(0.5), Gains(), M_PLUS, duration_s=1.0, integrator="euler")


def test_cli_integrator_option_and_report_field(tmp_path):
    """`companion simulate --integrator rk4` runs the fixed-step integrator (report field
    'integrator'); the option belongs to the paper model only (one-line error, exit 2)."""
    import json

    from tests.conftest import run_cli

    paper = "configs/paper_tetrahedron.toml"
    out = tmp_path / "rk4"
    proc = run_cli("companion", "simulate", paper, "--runs", "2", "--seed", "3", "--duration",
                   "5", "--no-recheck", "--integrator", "rk4", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert json.loads((out / "report.json").read_text())["integrator"] == "rk4"
    bad = run_cli("companion", "simulate", paper, "--model", "flight", "--integrator", "rk4",
                  "--out", str(tmp_path / "x"))
    lines = [ln for ln in bad.stderr.splitlines() if ln.strip()]
    assert bad.returncode == 2 and len(lines) == 1 and "--integrator" in lines[0]
    assert "Traceback" not in bad.stderr
