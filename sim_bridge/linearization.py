"""Input-output linearization of the quadcopter (RECONSTRUCTION.md §3, Q4-Q7).

Outputs y = (z, phi, theta, psi), relative degree (2, 2, 2, 2). A commanded translational
acceleration a = (a_x, a_y, a_z) (ENU, m/s^2, *kinematic*: no gravity term, 0 = hover) plus a
yaw reference is turned into total thrust T [N] and FLU body torques tau [N m]:

- Q7: desired attitude, with the vehicle's current yaw psi:
  A = (c_psi a_x + s_psi a_y) / (a_z + g), B = (s_psi a_x - c_psi a_y) / (a_z + g),
  theta_d = atan(A), phi_d = atan(B cos theta_d), psi_d = the yaw reference.
  Safeguards: a_z + g >= min_lift_fraction * g (0.2 g), |phi_d|, |theta_d| <= max_tilt_rad
  (0.6 rad). With eta = eta_d, Q1 gives exactly xi'' = a.
- Q4: T = m (a_z + g) / (c_phi c_theta), so z'' = a_z exactly (until T hits its limits).
- Q6: v_eta = eta''_d - Kd (eta' - eta'_d) - Kp (eta - eta_d), Kp = omega_n^2, Kd = 2 zeta omega_n.
  For roll and pitch eta'_d = eta''_d = 0, as in the paper's reference simulations (a step in
  the command has no finite derivative); the yaw reference's own rate is fed forward.
- Q5: tau = I W^-1 (v_eta - W' omega) + omega x I omega, so eta'' = v_eta.

Result: z is an exact double integrator, and x, y follow the command through the attitude
loop, i.e. approximately through H(s) = omega_n^2 / (s + omega_n)^2 (zeta = 1), a lag of
2 zeta / omega_n = 0.133 s at the default omega_n = 15 rad/s.

Limits applied after the law (each sets a bit in the returned flags): thrust in
[min_thrust_n, max_thrust_n], roll/pitch and yaw torque limits of the rotor layout.
"""

from __future__ import annotations

import math

from sim_bridge.dynamics import QuadParams, State

SAT_TILT = 1
"""a desired roll or pitch angle was clipped to max_tilt_rad"""
SAT_LIFT = 2
"""a_z + g was raised to min_lift_fraction * g"""
SAT_THRUST = 4
"""the thrust was clipped to [min_thrust_n, max_thrust_n] (or the tilt was near 90 deg)"""
SAT_TORQUE = 8
"""a body torque was clipped to the rotor layout's limit"""

_MIN_COS_TILT = 0.2  # c_phi c_theta below this is treated as saturated (singularity guard)


def wrap_pi(angle_rad: float) -> float:
    """Angle wrapped to [-pi, pi) [rad]."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def desired_attitude(
    ax: float, ay: float, az: float, psi: float, params: QuadParams
) -> tuple[float, float, float, int]:
    """Q7 with its safeguards: (phi_d, theta_d, a_z + g after the lift floor, flags).

    ``ax, ay, az``: commanded ENU acceleration [m/s^2] (0 = hover); ``psi``: current yaw [rad].
    """
    g = params.g_mps2
    flags = 0
    lift = az + g
    floor = params.min_lift_fraction * g
    if not lift >= floor:  # also catches NaN
        lift = floor
        flags |= SAT_LIFT
    cps = math.cos(psi)
    sps = math.sin(psi)
    theta_d = math.atan((cps * ax + sps * ay) / lift)
    phi_d = math.atan((sps * ax - cps * ay) / lift * math.cos(theta_d))
    tilt = params.max_tilt_rad
    if theta_d > tilt:
        theta_d = tilt
        flags |= SAT_TILT
    elif theta_d < -tilt:
        theta_d = -tilt
        flags |= SAT_TILT
    if phi_d > tilt:
        phi_d = tilt
        flags |= SAT_TILT
    elif phi_d < -tilt:
        phi_d = -tilt
        flags |= SAT_TILT
    return phi_d, theta_d, lift, flags


class Linearization:
    """The Q4-Q7 controller with its constants unpacked into floats (hot path)."""

    __slots__ = (
        "params",
        "m",
        "g",
        "ix",
        "iy",
        "iz",
        "kp",
        "kd",
        "t_min",
        "t_max",
        "tau_rp",
        "tau_yaw",
    )

    def __init__(self, params: QuadParams) -> None:
        """Precompute the gains and limits of ``params``."""
        self.params = params
        self.m = params.mass_kg
        self.g = params.g_mps2
        self.ix, self.iy, self.iz = params.inertia_kgm2
        wn = params.attitude_omega_n_radps
        self.kp = wn * wn
        self.kd = 2.0 * params.attitude_zeta * wn
        self.t_min = params.min_thrust_n
        self.t_max = params.max_thrust_n
        self.tau_rp = params.max_torque_rp_nm
        self.tau_yaw = params.max_torque_yaw_nm

    def evaluate(
        self, s: State, ax: float, ay: float, az: float, psi_d: float, dpsi_d: float = 0.0
    ) -> tuple[float, float, float, float, int]:
        """Thrust [N], FLU torques [N m] and saturation flags for an ENU acceleration command.

        ``s``: the 12-float state of :mod:`sim_bridge.dynamics`; ``ax, ay, az``: commanded
        kinematic acceleration, ENU m/s^2; ``psi_d`` [rad], ``dpsi_d`` [rad/s]: yaw reference
        and its rate (ENU yaw, from east, CCW).
        """
        phi, theta, psi, p, q, r = s[6], s[7], s[8], s[9], s[10], s[11]
        phi_d, theta_d, lift, flags = desired_attitude(ax, ay, az, psi, self.params)
        cph = math.cos(phi)
        sph = math.sin(phi)
        cth = math.cos(theta)
        sth = math.sin(theta)
        # Q4: thrust
        cc = cph * cth
        if cc < _MIN_COS_TILT:
            cc = _MIN_COS_TILT
            flags |= SAT_THRUST
        thrust = self.m * lift / cc
        if thrust > self.t_max:
            thrust = self.t_max
            flags |= SAT_THRUST
        elif thrust < self.t_min:
            thrust = self.t_min
            flags |= SAT_THRUST
        # Euler rates eta' = W omega (Q2); guard cos(theta) away from 0
        if abs(cth) < 1e-3:
            cth = math.copysign(1e-3, cth)
        tth = sth / cth
        sq_cr = sph * q + cph * r
        dphi = p + sq_cr * tth
        dtheta = cph * q - sph * r
        dpsi = sq_cr / cth
        # Q6: desired Euler accelerations
        kp = self.kp
        kd = self.kd
        v_phi = -kd * dphi - kp * (phi - phi_d)
        v_theta = -kd * dtheta - kp * (theta - theta_d)
        v_psi = -kd * (dpsi - dpsi_d) - kp * wrap_pi(psi - psi_d)
        # W' omega
        inv_c2 = 1.0 / (cth * cth)
        cq_sr = cph * q - sph * r
        wd0 = dphi * cq_sr * tth + dtheta * sq_cr * inv_c2
        wd1 = -dphi * sq_cr
        wd2 = dphi * cq_sr / cth + dtheta * sth * sq_cr * inv_c2
        e0 = v_phi - wd0
        e1 = v_theta - wd1
        e2 = v_psi - wd2
        # omega' = W^-1 (v_eta - W' omega), W^-1 = [[1, 0, -s_th], [0, c_ph, s_ph c_th],
        # [0, -s_ph, c_ph c_th]]
        dp = e0 - sth * e2
        dq = cph * e1 + sph * cth * e2
        dr = -sph * e1 + cph * cth * e2
        ix, iy, iz = self.ix, self.iy, self.iz
        # Q5: tau = I omega' + omega x I omega
        tx = ix * dp + (iz - iy) * q * r
        ty = iy * dq + (ix - iz) * r * p
        tz = iz * dr + (iy - ix) * p * q
        lim = self.tau_rp
        if tx > lim:
            tx = lim
            flags |= SAT_TORQUE
        elif tx < -lim:
            tx = -lim
            flags |= SAT_TORQUE
        if ty > lim:
            ty = lim
            flags |= SAT_TORQUE
        elif ty < -lim:
            ty = -lim
            flags |= SAT_TORQUE
        lim = self.tau_yaw
        if tz > lim:
            tz = lim
            flags |= SAT_TORQUE
        elif tz < -lim:
            tz = -lim
            flags |= SAT_TORQUE
        return thrust, tx, ty, tz, flags
