"""The paper's quadcopter rigid body (RECONSTRUCTION.md §3, Q1-Q3), fixed-step RK4.

Frames: world = local ENU with its origin at the vehicle's home (x east, y north, z up);
body = FLU (x forward, y left, z up). Attitude: Euler ZYX angles eta = (phi roll, theta pitch,
psi yaw), R(eta) = Rz(psi) Ry(theta) Rx(phi) maps body FLU to world ENU. With these
conventions a positive pitch tilts the nose DOWN and the thrust towards body +x; a positive
roll lowers the right side and tilts the thrust towards body -y (right); psi is measured from
east, counter-clockwise.

State (12 plain floats, in this order): x, y, z [m], vx, vy, vz [m/s], phi, theta, psi [rad],
p, q, r [rad/s] (body rates about FLU x, y, z).

- Q1: m xi'' = T R(eta) e3 - m g e3 (- m drag_per_s * xi', linear drag, 0 in the paper model)
- Q2: eta' = W(eta) omega
- Q3: I omega' = tau - omega x I omega, I = diag(Ix, Iy, Iz)

The hot path (:func:`derivatives`, :func:`rk4_step`) works on tuples of Python floats: for a
12-element state this is several times faster than small numpy arrays (see
``benchmarks/bench_emulator_step.py``). :func:`derivatives_reference` is a readable numpy
matrix version of the same equations, used to cross-check the fast one in the tests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

State = tuple[float, float, float, float, float, float, float, float, float, float, float, float]

#: index of each state component
X, Y, Z, VX, VY, VZ, PHI, THETA, PSI, P, Q, R = range(12)


@dataclass(frozen=True)
class QuadParams:
    """Physical parameters of the emulated quadcopter and of its attitude loop.

    Defaults: the representative small quadrotor of RECONSTRUCTION.md §3 (Luukkonen 2011,
    plus configuration): m = 0.468 kg, I = diag(4.856e-3, 4.856e-3, 8.801e-3) kg m^2, arm
    0.225 m, rotor thrust and drag coefficients k = 2.98e-6, b = 1.14e-7. Thrust-to-weight 2.
    """

    mass_kg: float = 0.468
    """vehicle mass m"""
    inertia_kgm2: tuple[float, float, float] = (4.856e-3, 4.856e-3, 8.801e-3)
    """principal moments of inertia (Ix, Iy, Iz) about the FLU body axes"""
    g_mps2: float = 9.81
    """gravity"""
    thrust_to_weight: float = 2.0
    """maximum total thrust divided by m g"""
    min_thrust_n: float = 0.0
    """minimum total thrust with the motors on"""
    arm_length_m: float = 0.225
    """centre-to-rotor distance l (plus configuration)"""
    rotor_drag_to_thrust_m: float = 1.14e-7 / 2.98e-6
    """b/k: rotor reaction torque per newton of rotor thrust (yaw authority)"""
    max_tilt_rad: float = 0.6
    """safeguard of Q7: |phi_d|, |theta_d| <= max_tilt_rad"""
    min_lift_fraction: float = 0.2
    """safeguard of Q7: a_z + g >= min_lift_fraction * g"""
    attitude_omega_n_radps: float = 15.0
    """natural frequency of the attitude error dynamics (Q6: Kp = omega_n^2)"""
    attitude_zeta: float = 1.0
    """damping ratio of the attitude error dynamics (Q6: Kd = 2 zeta omega_n)"""
    max_yaw_rate_radps: float = 1.0
    """the yaw reference slews to a new yaw command at most this fast (like PX4
    MPC_YAWRAUTO_MAX), so that yaw steps do not saturate the small yaw authority"""
    drag_per_s: float = 0.0
    """linear drag: acceleration -drag_per_s * velocity (ENU); 0 = the paper's model"""
    physics_rate_hz: float = 500.0
    """RK4 substep rate used by :class:`sim_bridge.airframe.Airframe` (>= 250 Hz)"""

    @property
    def weight_n(self) -> float:
        """m g [N]."""
        return self.mass_kg * self.g_mps2

    @property
    def max_thrust_n(self) -> float:
        """Maximum total thrust [N]."""
        return self.thrust_to_weight * self.weight_n

    @property
    def max_torque_rp_nm(self) -> float:
        """Roll/pitch torque limit [N m]: l times one rotor at full thrust (plus layout)."""
        return self.arm_length_m * self.max_thrust_n / 4.0

    @property
    def max_torque_yaw_nm(self) -> float:
        """Yaw torque limit [N m]: b/k times two rotors at full thrust."""
        return self.rotor_drag_to_thrust_m * self.max_thrust_n / 2.0

    def validate(self) -> None:
        """Raise ValueError if a parameter is out of its physical range."""
        ix, iy, iz = self.inertia_kgm2
        checks = {
            "mass_kg": self.mass_kg > 0,
            "inertia_kgm2": min(ix, iy, iz) > 0,
            "g_mps2": self.g_mps2 > 0,
            "thrust_to_weight": self.thrust_to_weight > 1.0,
            "min_thrust_n": 0.0 <= self.min_thrust_n < self.weight_n,
            "arm_length_m": self.arm_length_m > 0,
            "max_tilt_rad": 0.0 < self.max_tilt_rad < 1.2,
            "min_lift_fraction": 0.0 < self.min_lift_fraction <= 1.0,
            "attitude_omega_n_radps": self.attitude_omega_n_radps > 0,
            "attitude_zeta": self.attitude_zeta > 0,
            "max_yaw_rate_radps": self.max_yaw_rate_radps > 0,
            "drag_per_s": self.drag_per_s >= 0,
            "physics_rate_hz": self.physics_rate_hz >= 250.0,
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"QuadParams: out of range: {', '.join(bad)}")


def hover_state(x: float = 0.0, y: float = 0.0, z: float = 0.0, yaw_rad: float = 0.0) -> State:
    """A level state at rest at ENU position (x, y, z) [m] with yaw ``yaw_rad`` (from east, CCW)."""
    return (x, y, z, 0.0, 0.0, 0.0, 0.0, 0.0, yaw_rad, 0.0, 0.0, 0.0)


def derivatives(
    s: State,
    thrust_n: float,
    tx: float,
    ty: float,
    tz: float,
    inv_m: float,
    g: float,
    drag: float,
    ix: float,
    iy: float,
    iz: float,
) -> State:
    """Time derivative of the state under thrust [N] and FLU body torques [N m] (Q1-Q3)."""
    _, _, _, vx, vy, vz, phi, theta, psi, p, q, r = s
    cph = math.cos(phi)
    sph = math.sin(phi)
    cth = math.cos(theta)
    sth = math.sin(theta)
    cps = math.cos(psi)
    sps = math.sin(psi)
    a = thrust_n * inv_m
    ax = a * (cps * sth * cph + sps * sph) - drag * vx
    ay = a * (sps * sth * cph - cps * sph) - drag * vy
    az = a * (cth * cph) - g - drag * vz
    tth = sth / cth
    dphi = p + (sph * q + cph * r) * tth
    dtheta = cph * q - sph * r
    dpsi = (sph * q + cph * r) / cth
    dp = (tx - (iz - iy) * q * r) / ix
    dq = (ty - (ix - iz) * r * p) / iy
    dr = (tz - (iy - ix) * p * q) / iz
    return (vx, vy, vz, ax, ay, az, dphi, dtheta, dpsi, dp, dq, dr)


def rk4_step(
    s: State,
    h: float,
    thrust_n: float,
    tx: float,
    ty: float,
    tz: float,
    inv_m: float,
    g: float,
    drag: float,
    ix: float,
    iy: float,
    iz: float,
) -> State:
    """One classical RK4 step of length ``h`` [s], inputs held constant over the step."""
    args = (thrust_n, tx, ty, tz, inv_m, g, drag, ix, iy, iz)
    k1 = derivatives(s, *args)
    hh = 0.5 * h
    k2 = derivatives(_axpy(s, hh, k1), *args)
    k3 = derivatives(_axpy(s, hh, k2), *args)
    k4 = derivatives(_axpy(s, h, k3), *args)
    h6 = h / 6.0
    (s0, s1, s2, s3, s4, s5, s6, s7, s8, s9, s10, s11) = s
    (a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11) = k1
    (b0, b1, b2, b3, b4, b5, b6, b7, b8, b9, b10, b11) = k2
    (c0, c1, c2, c3, c4, c5, c6, c7, c8, c9, c10, c11) = k3
    (d0, d1, d2, d3, d4, d5, d6, d7, d8, d9, d10, d11) = k4
    return (
        s0 + h6 * (a0 + 2.0 * (b0 + c0) + d0),
        s1 + h6 * (a1 + 2.0 * (b1 + c1) + d1),
        s2 + h6 * (a2 + 2.0 * (b2 + c2) + d2),
        s3 + h6 * (a3 + 2.0 * (b3 + c3) + d3),
        s4 + h6 * (a4 + 2.0 * (b4 + c4) + d4),
        s5 + h6 * (a5 + 2.0 * (b5 + c5) + d5),
        s6 + h6 * (a6 + 2.0 * (b6 + c6) + d6),
        s7 + h6 * (a7 + 2.0 * (b7 + c7) + d7),
        s8 + h6 * (a8 + 2.0 * (b8 + c8) + d8),
        s9 + h6 * (a9 + 2.0 * (b9 + c9) + d9),
        s10 + h6 * (a10 + 2.0 * (b10 + c10) + d10),
        s11 + h6 * (a11 + 2.0 * (b11 + c11) + d11),
    )


def _axpy(s: State, h: float, k: State) -> State:
    """s + h k for 12-float tuples (unrolled: 3x faster than a zip comprehension)."""
    (s0, s1, s2, s3, s4, s5, s6, s7, s8, s9, s10, s11) = s
    (k0, k1, k2, k3, k4, k5, k6, k7, k8, k9, k10, k11) = k
    return (
        s0 + h * k0, s1 + h * k1, s2 + h * k2, s3 + h * k3, s4 + h * k4, s5 + h * k5,
        s6 + h * k6, s7 + h * k7, s8 + h * k8, s9 + h * k9, s10 + h * k10, s11 + h * k11,
    )  # fmt: skip


def rotation_enu_flu(phi: float, theta: float, psi: float) -> np.ndarray:
    """R(eta) = Rz(psi) Ry(theta) Rx(phi): (3, 3) matrix, FLU body vector -> ENU world vector."""
    cph, sph = math.cos(phi), math.sin(phi)
    cth, sth = math.cos(theta), math.sin(theta)
    cps, sps = math.cos(psi), math.sin(psi)
    rz = np.array([[cps, -sps, 0.0], [sps, cps, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cth, 0.0, sth], [0.0, 1.0, 0.0], [-sth, 0.0, cth]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cph, -sph], [0.0, sph, cph]])
    return rz @ ry @ rx


def euler_rates_matrix(phi: float, theta: float) -> np.ndarray:
    """W(eta) of Q2: (3, 3), body rates (p, q, r) -> Euler angle rates (phi', theta', psi')."""
    cph, sph = math.cos(phi), math.sin(phi)
    cth, tth = math.cos(theta), math.tan(theta)
    return np.array([[1.0, sph * tth, cph * tth], [0.0, cph, -sph], [0.0, sph / cth, cph / cth]])


def derivatives_reference(
    s: np.ndarray, thrust_n: float, torque_flu_nm: np.ndarray, params: QuadParams
) -> np.ndarray:
    """Q1-Q3 written with numpy matrices (slow, readable); same result as :func:`derivatives`."""
    v = s[3:6]
    phi, theta, psi = s[6:9]
    w = s[9:12]
    inertia = np.diag(params.inertia_kgm2)
    e3 = np.array([0.0, 0.0, 1.0])
    acc = (
        thrust_n / params.mass_kg * rotation_enu_flu(phi, theta, psi) @ e3
        - params.g_mps2 * e3
        - params.drag_per_s * v
    )
    deta = euler_rates_matrix(phi, theta) @ w
    dw = np.linalg.solve(inertia, torque_flu_nm - np.cross(w, inertia @ w))
    return np.concatenate([v, acc, deta, dw])
