"""The flown command path: the view law equals the companion's law, the observer, the
priority saturation, the linearised loop and its gain schedule (pure numpy, fast)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from companion.config import load_mission
from companion.control.command import (
    CommandState,
    FlightParams,
    formation_command,
    formation_scale,
    normalised_gains,
    observe,
    saturate_levels,
)
from companion.control.stability import LoopModel, loop_stability, schedule, stiffness_matrix
from companion.formation.law import agent_control, view_control_parts
from companion.formation.spec import FormationSpec

CONFIGS = ["configs/paper_tetrahedron.toml", "configs/bipyramid5.toml",
           "configs/pyramid10.toml"]


@pytest.mark.parametrize("cfg", CONFIGS)
def test_view_law_equals_agent_control_row_by_row(cfg: str) -> None:
    m = load_mission(cfg)
    spec, g = m.formation_spec(), m.gains()
    rng = np.random.default_rng(3)
    q_own = rng.uniform(-3, 3, (2, spec.n, 3))
    q_seen = q_own + rng.normal(0, 0.3, q_own.shape)  # delayed, noisy views of the others
    rep, res = view_control_parts(spec, g, q_own, q_seen)
    for r in range(2):
        for i in range(spec.n):
            rel = q_seen[r] - q_own[r, i]
            t = agent_control(spec, g, i, rel, np.zeros(3))
            np.testing.assert_allclose(rep[r, i], t.repulsive, atol=1e-12)
            np.testing.assert_allclose(res[r, i], t.edge_attraction + t.volume, atol=1e-12)


def test_normalised_gains_make_a_scaled_formation_behave_like_the_paper() -> None:
    """E12 in a formation s times larger, with the normalised gains, is s times the paper's
    command at the paper's size (so every size has the paper's time constants)."""
    m = load_mission("configs/paper_tetrahedron.toml")
    spec, g = m.formation_spec(), m.gains()
    rng = np.random.default_rng(1)
    q = rng.uniform(-3, 3, (spec.n, 3))
    s = 4.0
    big = FormationSpec.from_shape(spec.ids, s * np.asarray(spec.diameters_m),
                                   s * np.asarray(spec.target_enu_m), edges="all",
                                   volumes=[tuple(spec.ids[k] for k in v) for v in spec.volumes])
    g = replace(g, barrier_epsilon_m=1e-6)
    rep1, res1 = view_control_parts(spec, g, q, q)
    rep4, res4 = view_control_parts(big, normalised_gains(g, formation_scale(big)), s * q, s * q)
    np.testing.assert_allclose(rep4 + res4, s * (rep1 + res1), rtol=1e-6, atol=1e-6)


def test_saturate_levels_keeps_first_levels_first() -> None:
    rep = np.array([3.0, 0.0, 0.0])
    damp = np.array([0.0, 3.0, 0.0])
    drive = np.array([0.0, 0.0, 5.0])
    u, s_last = saturate_levels((rep, damp, drive), 4.0)
    assert np.linalg.norm(u) == pytest.approx(4.0)
    assert u[0] == pytest.approx(3.0)  # repulsion untouched
    assert u[1] == pytest.approx(np.sqrt(16 - 9))  # damping takes what is left
    assert u[2] == pytest.approx(0.0) and s_last == pytest.approx(0.0)
    u2, s2 = saturate_levels((rep * 0.1, damp * 0.1, drive * 0.1), 4.0)
    np.testing.assert_allclose(u2, 0.1 * (rep + damp + drive))
    assert s2 == 1.0


def test_observer_estimates_a_constant_bias_and_filters_noise() -> None:
    """A vehicle whose realised acceleration is the command + a steady bias: the observer
    finds the bias within 0.05 m/s^2 in 30 s (its time constant is about 2 bias_filter_s =
    6 s), and its velocity is less noisy than the measurement."""
    p = FlightParams(lag_s=0.02, velocity_filter_s=0.5)
    st = CommandState.zeros()
    rng = np.random.default_rng(0)
    dt, v, bias = 0.02, np.zeros(3), np.array([0.3, -0.2, 0.05])
    errs = []
    for k in range(1500):
        u = np.array([0.5 * np.sin(0.5 * k * dt), 0.0, 0.0])
        st.last_u = u
        v = v + dt * (u + bias)
        vf, b = observe(st, v + rng.normal(0, 0.1, 3), dt, p)
        st.started[...] = True
        errs.append(vf - v)
    np.testing.assert_allclose(b, bias, atol=0.05)
    assert np.std(np.array(errs[750:])) < 0.1


def test_formation_command_cancels_the_bias_and_keeps_damping_under_saturation() -> None:
    p = FlightParams(max_accel_mps2=4.0)
    z = np.zeros((2, 3))
    u = formation_command(z, z, z, np.array([[0.3, 0.0, 0.0]] * 2), None, p)
    np.testing.assert_allclose(u, [[-0.3, 0.0, 0.0]] * 2)  # pushes against the bias
    fast = np.array([[0.0, 1.5, 0.0]] * 2)  # 1.5 m/s: damping demand 3 m/s^2
    big = formation_command(z, np.full((2, 3), 10.0), fast, z, None, p)
    assert np.all(np.linalg.norm(big, axis=-1) <= 4.0 + 1e-9)
    rest = big - np.array([0.0, -3.0, 0.0])  # the damping went through whole ...
    scale = rest / 10.0  # ... and the drive was scaled to fit what was left
    np.testing.assert_allclose(scale, scale[:, :1] * np.ones(3), atol=1e-12)
    assert np.all((0.0 < scale) & (scale < 1.0))


def test_stiffness_matrix_has_the_rigid_zeros_and_the_paper_spectrum() -> None:
    m = load_mission("configs/paper_tetrahedron.toml")
    K = stiffness_matrix(m.formation_spec(), m.gains())
    ev = np.sort(np.linalg.eigvalsh(-(K + K.T) / 2))
    np.testing.assert_allclose(ev[:6], 0.0, atol=1e-6)  # 3 translations, 3 rotations
    assert ev[6] == pytest.approx(4 / 9, rel=1e-4)  # k_a / (d - c)^2 with d = 2, c = 0.5
    assert ev[-1] > 5.0  # the stiff volume mode


def test_a_lagged_autopilot_destabilises_the_paper_gains_and_the_schedule_fixes_it() -> None:
    m = load_mission("configs/paper_tetrahedron.toml")
    K = stiffness_matrix(m.formation_spec(), m.gains())
    lagged = LoopModel(lag_s=0.3, velocity_filter_s=0.3, k_i=0.0)
    assert not loop_stability(K, lagged).stable
    st = schedule(K, lagged, min_zeta=0.3)
    assert st.kappa < 1.0 and st.zeta >= 0.3
    assert loop_stability(K, LoopModel(lag_s=0.0, velocity_filter_s=1e-3, k_i=0.0)).stable
