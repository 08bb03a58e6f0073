"""The emulator's physics: rigid body, linearization, response models, Airframe facade.

Double-integrator claim and its bound. With the Q4-Q7 linearization, z is an exact double
integrator and roll/pitch follow their references through eta'' = -Kd eta' - Kp (eta - eta_d),
i.e. H(s) = omega_n^2 / (s + omega_n)^2 (zeta = 1). To first order the horizontal
acceleration therefore reaches the command through H, whose low-frequency part is a pure delay
tau = 2 zeta / omega_n = 0.133 s: 1 - H(s) = tau s - (3/4) tau^2 s^2 + ..., so the position
error against an ideal double integrator of the same command, started from the same state, is
e(t) = tau v_DI(t) - (3/4) tau^2 a(t) + ... and stays below tau max|v_DI| + tau^2 max|a| plus
a few centimetres of nonlinear (tilt) effects. Against the double integrator delayed by tau it
stays at millimetres for a step, centimetres for a sinusoid. The tests assert exactly that.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from benchmarks.probe_figures import (
    ARDUCOPTER,
    FIGURES,
    PX4_TRUTH,
    airframe_figures,
    tolerance,
)
from flightmodel.response import ARDUCOPTER as AC_PARAMS
from flightmodel.response import PX4_SIH, PX4_SIH_PROBE_BIAS_ENU, ScalarResponse
from sim_bridge.airframe import Airframe
from sim_bridge.dynamics import QuadParams, derivatives, derivatives_reference
from sim_bridge.linearization import (
    SAT_LIFT,
    SAT_THRUST,
    SAT_TILT,
    Linearization,
    desired_attitude,
)
from sim_bridge.response import IdealResponse, make_response

TAU = 2.0 * 1.0 / 15.0  # attitude-loop delay 2 zeta / omega_n [s]
DT = 0.02  # autopilot tick used by the tests [s] (50 Hz, the slowest tick the facade serves)


def fly(cmd, duration_s: float, start=(0.0, 0.0, 5.0), response: str = "ideal", dt: float = DT):
    """Step an Airframe hovering at ``start`` under ``cmd(t)`` (ENU m/s^2, sampled mid-tick)."""
    a = Airframe(response=response)
    a.reset(start)
    ts, pos, vel = [], [], []
    for k in range(int(round(duration_s / dt))):
        a.step(dt, cmd((k + 0.5) * dt), 0.0, True)
        ts.append((k + 1) * dt)
        pos.append(a.position_enu_m)
        vel.append(a.velocity_enu_mps)
    return a, np.array(ts), np.array(pos), np.array(vel)


# ---------------------------------------------------------------- model equations


def test_fast_derivatives_match_the_matrix_form_of_q1_q3():
    p = QuadParams(drag_per_s=0.3)
    rng = np.random.default_rng(1)
    for _ in range(200):
        s = rng.normal(size=12)
        s[6:8] = rng.uniform(-1.2, 1.2, size=2)
        thrust = rng.uniform(0, p.max_thrust_n)
        tau = rng.normal(scale=0.3, size=3)
        fast = derivatives(
            tuple(s), thrust, *tau, 1 / p.mass_kg, p.g_mps2, p.drag_per_s, *p.inertia_kgm2
        )
        ref = derivatives_reference(s, thrust, tau, p)
        np.testing.assert_allclose(fast, ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.5])
def test_desired_attitude_gives_exactly_the_commanded_acceleration(yaw):
    # Q7 check: with eta = eta_d and the Q4 thrust, Q1 gives xi'' = a
    p = QuadParams()
    lin = Linearization(p)
    for a in ([1.0, 0.0, 0.0], [0.0, -2.0, 1.0], [1.5, 1.2, -3.0]):
        phi_d, theta_d, _, flags = desired_attitude(*a, yaw, p)
        assert flags == 0
        s = (0.0, 0.0, 5.0, 0.0, 0.0, 0.0, phi_d, theta_d, yaw, 0.0, 0.0, 0.0)
        thrust, tx, ty, tz, flags = lin.evaluate(s, *a, yaw)
        assert flags == 0
        d = derivatives(s, thrust, tx, ty, tz, 1 / p.mass_kg, p.g_mps2, 0.0, *p.inertia_kgm2)
        np.testing.assert_allclose(d[3:6], a, atol=1e-12)
        np.testing.assert_allclose(d[9:12], 0.0, atol=1e-9)  # attitude already at its target


# ---------------------------------------------------------------- double integrator


def test_hover_holds_altitude_and_position():
    a, _, pos, vel = fly(lambda t: (0.0, 0.0, 0.0), 10.0)
    assert np.abs(pos - [0.0, 0.0, 5.0]).max() < 1e-9
    assert np.abs(vel).max() < 1e-9
    assert not a.on_ground and not a.saturated
    assert a.thrust_n == pytest.approx(QuadParams().weight_n)


def test_step_command_tracks_the_double_integrator_within_the_attitude_lag():
    acc = np.array([1.0, 0.5, 0.3])
    _, t, pos, vel = fly(lambda t: acc, 3.0)
    start = np.array([0.0, 0.0, 5.0])
    di = start + 0.5 * acc * t[:, None] ** 2
    v_di = acc * t[:, None]
    err = pos - di
    # z is an exact double integrator (up to the thrust being held over an RK4 substep)
    assert np.abs(err[:, 2]).max() < 1e-3
    # x, y lag by tau: error tau |v_DI| (0.45 m at 3 s), never more
    bound = TAU * np.linalg.norm(v_di[:, :2], axis=1) + 0.01
    assert np.all(np.linalg.norm(err[:, :2], axis=1) <= bound)
    assert np.linalg.norm(err[-1, :2]) > 0.3  # the lag is real (this is not a point mass)
    # ... and the double integrator delayed by tau matches to millimetres
    td = np.clip(t - TAU, 0.0, None)
    di_delayed = start[:2] + 0.5 * acc[:2] * td[:, None] ** 2
    assert np.abs(pos[:, :2] - di_delayed).max() < 0.01
    # final velocity: the commanded one minus the lag, tau |a|
    np.testing.assert_allclose(vel[-1, :2], acc[:2] * (3.0 - TAU), atol=0.01)


def test_sinusoidal_command_tracks_the_double_integrator_within_the_attitude_lag():
    w = 2 * math.pi * 0.25  # 0.25 Hz, a formation-like manoeuvre

    def cmd(t):
        return (1.5 * math.sin(w * t), 1.0 * math.sin(2 * w * t), 0.5 * math.sin(w * t))

    _, t, pos, _ = fly(cmd, 8.0)

    def di(t, amp, om):  # double integrator of amp sin(om t) from rest: position, velocity
        return amp / om * (t - np.sin(om * t) / om), amp / om * (1 - np.cos(om * t))

    px, vx = di(t, 1.5, w)
    py, vy = di(t, 1.0, 2 * w)
    pz, vz = di(t, 0.5, w)
    di_pos = np.stack([px, py, 5.0 + pz], axis=1)
    v_max = np.linalg.norm(np.stack([vx, vy, vz], axis=1), axis=1).max()
    err = np.linalg.norm(pos - di_pos, axis=1)
    bound = TAU * v_max + TAU**2 * 1.8 + 0.05  # 0.35 m over 8 s, 15 m of travel
    assert err.max() < bound
    assert np.abs(pos[:, 2] - di_pos[:, 2]).max() < 0.005  # z exact
    # against the delayed double integrator: a few centimetres
    td = np.clip(t - TAU, 0.0, None)
    delayed = np.stack([di(td, 1.5, w)[0], di(td, 1.0, 2 * w)[0]], axis=1)
    assert np.linalg.norm(pos[:, :2] - delayed, axis=1).max() < 0.12


def test_tick_length_does_not_change_the_trajectory():
    # fixed 500 Hz substeps: a 250 Hz or a 50 Hz autopilot sees the same vehicle
    acc = (0.8, -0.6, 0.4)
    _, _, p50, _ = fly(lambda t: acc, 2.0, dt=0.02)
    _, _, p250, _ = fly(lambda t: acc, 2.0, dt=0.004)
    np.testing.assert_allclose(p50[-1], p250[-1], atol=1e-3)


# ---------------------------------------------------------------- ground contact


def test_sits_on_the_ground_until_thrust_exceeds_weight_then_takes_off():
    a = Airframe()
    assert a.on_ground
    for motors, acc in ((False, 0.0), (True, 0.0), (True, -3.0)):
        for _ in range(100):
            a.step(DT, np.array([0.5, 0.0, acc]), 1.0, motors)
        assert a.on_ground
        assert a.position_enu_m.tolist() == [0.0, 0.0, 0.0]
        assert a.velocity_enu_mps.tolist() == [0.0, 0.0, 0.0]
        assert a.euler_enu_rad == (0.0, 0.0, 0.0)  # level, heading kept on the ground
    a.step(DT, np.array([0.0, 0.0, 0.05]), 0.0, True)  # thrust just above the weight
    assert not a.on_ground
    for _ in range(50):
        a.step(DT, np.array([0.0, 0.0, 0.05]), 0.0, True)
    assert a.position_enu_m[2] == pytest.approx(0.5 * 0.05 * 1.02**2, rel=0.02)


def test_lands_softly_and_stays_landed():
    a = Airframe()
    a.reset((1.0, 2.0, 3.0))
    zmin = math.inf
    for _ in range(400):  # descend at 0.5 m/s with a velocity loop, keep pushing down after
        vz = a.velocity_enu_mps[2]
        a.step(DT, np.array([0.0, 0.0, -2.0 * (vz + 0.5)]), 0.0, True)
        zmin = min(zmin, a.position_enu_m[2])
    assert a.on_ground
    assert zmin >= 0.0
    assert a.touchdown_speed_mps == pytest.approx(0.5, abs=0.05)
    np.testing.assert_allclose(a.position_enu_m, [1.0, 2.0, 0.0], atol=1e-9)
    assert a.velocity_enu_mps.tolist() == [0.0, 0.0, 0.0]


def test_free_fall_never_goes_below_ground_and_does_not_bounce():
    a = Airframe()
    a.reset((0.0, 0.0, 2.0))
    zs = []
    for _ in range(150):
        a.step(DT, np.zeros(3), 0.0, False)  # motors off in the air
        zs.append(a.position_enu_m[2])
    assert min(zs) == 0.0 and zs[-1] == 0.0
    assert a.on_ground
    assert a.touchdown_speed_mps == pytest.approx(math.sqrt(2 * 9.81 * 2.0), rel=0.02)
    landed = zs.index(0.0)
    assert all(z == 0.0 for z in zs[landed:])  # no bounce


# ---------------------------------------------------------------- saturation


def test_tilt_saturation_engages_and_stays_bounded():
    a, _, pos, _ = fly(lambda t: (25.0, -25.0, 0.0), 3.0)
    assert a.saturated and a.saturation_flags & SAT_TILT
    roll, pitch, _ = a.euler_enu_rad
    assert abs(pitch) == pytest.approx(0.6, abs=0.01) and abs(roll) == pytest.approx(0.6, abs=0.01)
    # while tilted the vertical channel is still exact: altitude held
    assert np.abs(pos[:, 2] - 5.0).max() < 0.02


def test_tilt_never_overshoots_far_beyond_the_limit():
    a = Airframe()
    a.reset((0.0, 0.0, 20.0))
    worst = 0.0
    for k in range(300):  # bang-bang horizontal commands
        sign = 1.0 if (k // 25) % 2 == 0 else -1.0
        a.step(DT, np.array([30.0 * sign, -30.0 * sign, 0.0]), 0.0, True)
        worst = max(worst, abs(a.euler_enu_rad[0]), abs(a.euler_enu_rad[1]))
    # critically damped attitude loop (zeta = 1): it reaches the limit and does not overshoot
    assert 0.55 < worst < 0.62


def test_thrust_saturation_up_and_lift_floor_down():
    p = QuadParams()
    a, _, _, vel = fly(lambda t: (0.0, 0.0, 30.0), 1.0)
    assert a.saturation_flags & SAT_THRUST
    assert a.thrust_n == pytest.approx(p.max_thrust_n)
    assert a.acceleration_enu_mps2[2] == pytest.approx((p.thrust_to_weight - 1) * p.g_mps2)
    a, _, _, vel = fly(lambda t: (0.0, 0.0, -30.0), 0.5, start=(0.0, 0.0, 20.0))
    assert a.saturation_flags & SAT_LIFT
    assert a.acceleration_enu_mps2[2] == pytest.approx(-0.8 * p.g_mps2)
    assert a.thrust_n == pytest.approx(0.2 * p.weight_n)


# ---------------------------------------------------------------- MAVLink conventions

ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
FRD_TO_FLU = np.diag([1.0, -1.0, -1.0])


def quat_to_matrix(w, x, y, z):
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def test_nose_north_accelerating_north_pitches_nose_down_in_mavlink_terms():
    a = Airframe(yaw_rad=math.pi / 2)  # ENU yaw pi/2 = nose north
    a.reset((0.0, 0.0, 5.0), yaw_rad=math.pi / 2)
    for _ in range(25):
        a.step(DT, np.array([0.0, 2.0, 0.0]), math.pi / 2, True)  # north
    roll, pitch, yaw = a.attitude_ned()
    assert pitch < -0.15  # MAVLink: negative pitch = nose down
    assert abs(roll) < 1e-6 and abs(yaw) < 1e-9  # heading north = yaw 0 in NED
    assert a.velocity_enu_mps[1] > 0.5
    for _ in range(50):
        a.step(DT, np.array([2.0, 0.0, 0.0]), math.pi / 2, True)  # east = to the right
    roll, pitch, _ = a.attitude_ned()
    assert roll > 0.15  # MAVLink: positive roll = right wing down
    assert abs(pitch) < 0.01


def test_yawing_clockwise_seen_from_above_is_positive_yawspeed_in_frd():
    a = Airframe()
    a.reset((0.0, 0.0, 5.0), yaw_rad=0.0)  # nose east = NED yaw +pi/2
    a.step(DT, np.zeros(3), -1.0, True)  # ENU yaw decreasing = clockwise
    assert a.body_rates_flu_radps[2] < 0
    assert a.angular_velocity_frd()[2] > 0
    assert a.attitude_ned()[2] > math.pi / 2


def test_attitude_and_quaternion_agree_with_the_frame_change_of_the_rotation_matrix():
    from sim_bridge.dynamics import rotation_enu_flu

    rng = np.random.default_rng(3)
    a = Airframe()
    for _ in range(100):
        phi, theta = rng.uniform(-0.6, 0.6, size=2)
        psi = rng.uniform(-math.pi, math.pi)
        a._s = (0.0, 0.0, 5.0, 0.0, 0.0, 0.0, phi, theta, psi, 0.1, 0.2, 0.3)
        r_ned_frd = ENU_TO_NED @ rotation_enu_flu(phi, theta, psi) @ FRD_TO_FLU
        roll, pitch, yaw = a.attitude_ned()
        assert roll == pytest.approx(math.atan2(r_ned_frd[2, 1], r_ned_frd[2, 2]))
        assert pitch == pytest.approx(-math.asin(r_ned_frd[2, 0]))
        assert yaw == pytest.approx(math.atan2(r_ned_frd[1, 0], r_ned_frd[0, 0]), abs=1e-9)
        q = a.quaternion_ned()
        assert q[0] >= 0 and sum(c * c for c in q) == pytest.approx(1.0)
        np.testing.assert_allclose(quat_to_matrix(*q), r_ned_frd, atol=1e-12)
        assert a.angular_velocity_frd() == (0.1, -0.2, -0.3)


# ---------------------------------------------------------------- response fidelity


def probe(response: str) -> tuple[float, float]:
    """MAVLINK.md §10.1: hover, +1 m/s^2 north for 3 s, then -1 m/s^2 for 3 s: vN after each."""
    a = Airframe(response=response)
    a.reset((0.0, 0.0, 4.0))
    for _ in range(150):
        a.step(DT, np.array([0.0, 1.0, 0.0]), 0.0, True)
    v3 = float(a.velocity_enu_mps[1])
    for _ in range(150):
        a.step(DT, np.array([0.0, -1.0, 0.0]), 0.0, True)
    return v3, float(a.velocity_enu_mps[1])


def assert_figures_within(got: np.ndarray, ref: np.ndarray) -> None:
    bad = [f"{n}: {g:+.3f} vs {r:+.3f}" for n, g, r, t in
           zip(FIGURES, got, ref, tolerance(ref), strict=True) if abs(g - r) > t]
    assert not bad, bad


def test_realistic_px4_probe_matches_px4_sih_truth():
    # REAL_SITL.md §1 with the probe vehicle's bias (fitted by benchmarks/fit_response.py)
    got = airframe_figures(lambda: Airframe(response="realistic", autopilot="px4",
                                            bias_enu_mps2=PX4_SIH_PROBE_BIAS_ENU))
    assert_figures_within(got, PX4_TRUTH)
    # without a bias, SIH's 1 /s drag alone keeps moving after (b): the bias matters
    unbiased = airframe_figures(lambda: Airframe(response="px4_sih", bias_enu_mps2=(0, 0, 0)))
    assert unbiased[4] > PX4_TRUTH[4] + tolerance(PX4_TRUTH)[4]
    # after the step of (b) PX4 stops within 1-2 s: far below the old realistic model's 1.11
    assert abs(got[4]) < 0.2


def test_realistic_ardupilot_probe_matches_arducopter():
    got = airframe_figures(lambda: Airframe(response="realistic", autopilot="ardupilot"))
    assert_figures_within(got, ARDUCOPTER)
    same = airframe_figures(lambda: Airframe(response="arducopter", autopilot="px4"))
    np.testing.assert_array_equal(got, same)  # the name picks the model, whatever the flavour


def test_ideal_probe_is_the_point_mass_up_to_the_attitude_lag():
    v3, v6 = probe("ideal")
    assert v3 == pytest.approx(3.0 - TAU, abs=0.02)  # point mass 3.0; emulator prototype 2.93
    assert v6 == pytest.approx(TAU, abs=0.02)  # v_DI(6 - tau): the reversal is late by tau
    assert isinstance(Airframe(response="ideal", autopilot="ardupilot")._response,
                      IdealResponse)  # bit-identical to the paper's linearization


def test_px4_response_limits_tilt_and_accel_and_arducopter_limits_jerk():
    r = ScalarResponse(PX4_SIH)
    h = 0.002
    for _ in range(5000):
        out = r.shape(50.0, 0.0, 50.0, h)
    assert out[0] == pytest.approx(PX4_SIH.accel_max_hor_mps2, rel=1e-6)  # 5 < g tan 45 deg
    assert out[2] == pytest.approx(PX4_SIH.accel_max_up_mps2, rel=1e-6)
    r = ScalarResponse(AC_PARAMS)
    prev = (0.0, 0.0, 0.0)
    for _ in range(2000):
        out = r.shape(3.0, 4.0, -2.0, h)
        assert math.hypot(out[0] - prev[0], out[1] - prev[1]) / h <= AC_PARAMS.jerk_max_hor_mps3 \
            + 1e-9
        assert abs(out[2] - prev[2]) / h <= AC_PARAMS.jerk_max_vert_mps3 + 1e-9
        prev = out
    assert out == pytest.approx((3.0, 4.0, -2.0))  # 5 m/s^2 < g tan 30 deg: reached
    with pytest.raises(ValueError, match="unknown"):
        make_response("sporty")


def test_unshaped_commands_bypass_the_lag_and_bias_but_not_the_drag():
    a = Airframe(response="realistic", bias_enu_mps2=(0.0, 0.0, 0.3))
    a.reset((0.0, 0.0, 5.0))
    for _ in range(100):
        a.step(DT, np.array([1.0, 0.0, 0.0]), 0.0, True, shaped=False)
    ideal = Airframe()
    ideal.reset((0.0, 0.0, 5.0))
    for _ in range(100):
        ideal.step(DT, np.array([1.0, 0.0, 0.0]), 0.0, True)
    v, vi = a.velocity_enu_mps, ideal.velocity_enu_mps
    assert 0.4 * vi[0] < v[0] < 0.95 * vi[0]  # drag 1 /s: slower than ideal
    assert abs(v[2]) < 1e-3  # no bias on the autopilot's own loops (0.3 m/s^2 x 2 s: 0.6)


def test_seeded_bias_per_instance_in_the_documented_range():
    hor, vert = [], []
    for inst in range(40):
        b = Airframe(response="realistic", bias_key=inst).response_bias_enu_mps2
        assert b == Airframe(response="px4_sih", bias_key=inst).response_bias_enu_mps2
        hor.append(math.hypot(b[0], b[1]))
        vert.append(abs(b[2]))
    assert 0.16 <= min(hor) and max(hor) <= 0.42 and max(hor) - min(hor) > 0.15
    assert 0.03 <= min(vert) and max(vert) <= 0.07
    assert Airframe(response="realistic", autopilot="ardupilot",
                    bias_key=3).response_bias_enu_mps2 == (0.0, 0.0, 0.0)


# ---------------------------------------------------------------- robustness

command = st.tuples(
    st.floats(-60, 60),
    st.floats(-60, 60),
    st.floats(-60, 60),
    st.floats(-10, 10),
    st.booleans(),
    st.sampled_from([1 / 250, 1 / 100, 1 / 50]),
)


@settings(max_examples=100, deadline=None)
@given(st.lists(command, min_size=1, max_size=60),
       st.sampled_from(["ideal", "px4_sih", "arducopter"]))
def test_random_commands_never_produce_nan_or_go_underground(cmds, response):
    a = Airframe(response=response)
    a.reset((0.0, 0.0, 3.0))
    for ax, ay, az, yaw, motors, dt in cmds:
        a.step(dt, np.array([ax, ay, az]), yaw, motors)
        s = np.array(a.state)
        assert np.all(np.isfinite(s))
        assert s[2] >= 0.0
        if motors:
            assert abs(s[6]) < 1.0 and abs(s[7]) < 1.0
        assert 0.0 <= a.thrust_n <= QuadParams().max_thrust_n
        assert np.all(np.isfinite(a.quaternion_ned()))


def test_nonfinite_commands_are_replaced_by_hover_and_counted():
    a = Airframe()
    a.reset((0.0, 0.0, 5.0))
    for _ in range(50):
        a.step(DT, np.array([math.nan, math.inf, 0.0]), math.nan, True)
    assert a.nonfinite_commands == 50
    np.testing.assert_allclose(a.position_enu_m, [0.0, 0.0, 5.0], atol=1e-9)


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="physics_rate_hz"):
        Airframe(QuadParams(physics_rate_hz=100.0))
    with pytest.raises(ValueError, match="unknown"):
        Airframe(response="fast")


# ---------------------------------------------------------------- paper S5 with the formation law

S5_STARTS = {  # RECONSTRUCTION.md §4, S5; expected (settle s, min gap m, max tilt rad) of §5.4
    "M+": ([(0, 0, 5), (0.5, 2.6, 5.2), (2.6, 0.4, 4.8), (1, 1, 3.6)], (10.51, 1.007, 0.151)),
    "B+": ([(0, 0, 5), (3.5, 0.5, 5.5), (1, 3, 4.5), (1.5, 1.2, 7)], (16.81, 0.256, 0.528)),
}


@pytest.mark.parametrize("case", sorted(S5_STARTS))
def test_paper_s5_quadcopters_reproduce_with_the_formation_law(case):
    import itertools

    formation = pytest.importorskip("companion.formation.spec")
    from companion.formation.law import all_controls
    from companion.formation.volume import signed_volume

    ids = [1, 2, 3, 4]
    alpha = 8.0 / (6.0 * math.sqrt(2.0))
    spec = formation.FormationSpec.from_constraints(
        ids, [0.5] * 4, [((i, j), 2.0) for i, j in itertools.combinations(ids, 2)],
        [((1, 2, 3, 4), alpha)],
    )  # fmt: skip
    gains = formation.Gains(k_a=1.0, k_v=2.0, k_d=2.0)
    start, (settle_ref, gap_ref, tilt_ref) = S5_STARTS[case]
    fleet = [Airframe() for _ in ids]
    for a, s in zip(fleet, start, strict=True):
        a.reset(s)
    pairs = list(itertools.combinations(range(4), 2))
    dt, settle, gap, tilt = 0.01, None, math.inf, 0.0
    for k in range(2000):  # 20 s, formation law at 100 Hz
        q = np.array([a.position_enu_m for a in fleet])
        p = np.array([a.velocity_enu_mps for a in fleet])
        u = all_controls(spec, gains, q, p)
        for a, ui in zip(fleet, u, strict=True):
            a.step(dt, ui, 0.0, True)
            tilt = max(tilt, abs(a.euler_enu_rad[0]), abs(a.euler_enu_rad[1]))
        q = np.array([a.position_enu_m for a in fleet])
        r = np.array([np.linalg.norm(q[i] - q[j]) for i, j in pairs])
        gap = min(gap, float((r - 0.5).min()))
        ok = np.abs(r - 2.0).max() < 0.02 and abs(signed_volume(*q) - alpha) < 0.01
        settle = (settle or (k + 1) * dt) if ok else None
    assert settle is not None  # converged and stayed converged
    assert settle == pytest.approx(settle_ref, abs=1.0)
    assert gap == pytest.approx(gap_ref, abs=0.05)
    assert tilt == pytest.approx(tilt_ref, abs=0.03) and tilt <= 0.6


def test_realistic_takeoff_is_not_delayed_by_pushing_down_on_the_ground():
    a = Airframe(response="realistic")
    for _ in range(100):  # 2 s pushing down while landed
        a.step(DT, np.array([0.0, 0.0, -3.0]), 0.0, True)
    assert a.on_ground
    a.step(DT, np.array([0.0, 0.0, 2.0]), 0.0, True)
    assert not a.on_ground  # lifts off within one tick, the lag starts from rest
