"""The emulated quadcopter as the autopilot sees it: acceleration + yaw in, state out.

:class:`Airframe` couples the rigid body (:mod:`sim_bridge.dynamics`), the paper's
input-output linearization (:mod:`sim_bridge.linearization`) and the selected response
(:mod:`flightmodel.response` via :mod:`sim_bridge.response`). The autopilot calls
:meth:`Airframe.step` once per tick with a kinematic acceleration command (ENU, m/s^2,
0 = hover) and a yaw command; the airframe runs fixed RK4 substeps at
``params.physics_rate_hz`` (default 500 Hz), re-evaluating the linearization at every substep
(inputs held over a substep).

Frames: local ENU from the vehicle's home (z up), body FLU, yaw from east CCW. The MAVLink
views (:meth:`attitude_ned`, :meth:`quaternion_ned`, :meth:`angular_velocity_frd`) use NED and
FRD: n = y, e = x, d = -z; body x same, y and z negated; roll same, pitch negated,
yaw_ned = pi/2 - yaw_enu.

Ground contact (z = 0 is the ground at home altitude): on the ground the vehicle is held at
z = 0, at rest and level (yaw kept), until the thrust exceeds its weight. A substep that ends
below z = 0 is a touchdown: z = 0, velocities and body rates zeroed, attitude levelled (no
bounce); the impact speed is kept in :attr:`Airframe.touchdown_speed_mps`.

Non-finite command components are replaced by 0 (hover) and counted in
:attr:`Airframe.nonfinite_commands`; a non-finite yaw command keeps the previous one.
"""

from __future__ import annotations

import math

import numpy as np

from sim_bridge.dynamics import PSI, QuadParams, State, Z, hover_state, rk4_step
from sim_bridge.linearization import Linearization, wrap_pi
from sim_bridge.response import make_response


class Airframe:
    """One emulated quadcopter: rigid body + linearization + response model."""

    def __init__(
        self,
        params: QuadParams | None = None,
        response: str = "ideal",
        yaw_rad: float = 0.0,
        autopilot: str = "px4",
        bias_enu_mps2: tuple[float, float, float] | None = None,
        bias_key: int = 0,
        bias_seed: int = 0,
    ) -> None:
        """A vehicle at rest on the ground at its home, heading ``yaw_rad`` (ENU, from east, CCW).

        ``response``: a name of :data:`flightmodel.response.RESPONSES` ("ideal": the paper's
        linearization; "realistic": like ``autopilot``'s real autopilot, "px4_sih" or
        "arducopter"). ``bias_enu_mps2``: the vehicle's realisation bias [m/s^2 ENU]; None =
        the response's draw for element ``bias_key`` (the emulator instance) of a run seeded
        ``bias_seed``. Raises ValueError on bad parameters.
        """
        self.params = params or QuadParams()
        self.params.validate()
        self.response_name = response
        self._response = make_response(response, autopilot, bias_enu_mps2, bias_key,
                                       self.params.g_mps2, bias_seed)
        self._lin = Linearization(self.params)
        p = self.params
        self._inv_m = 1.0 / p.mass_kg
        self._g = p.g_mps2
        self._drag = p.drag_per_s + self._response.drag_per_s
        self._ix, self._iy, self._iz = p.inertia_kgm2
        self._h_max = 1.0 / p.physics_rate_hz
        self._weight = p.weight_n
        self._max_yaw_step = p.max_yaw_rate_radps
        self._s: State = hover_state(yaw_rad=yaw_rad)
        self._yaw_ref = yaw_rad
        self._yaw_cmd = yaw_rad
        self._on_ground = True
        self._thrust = 0.0
        self._torque = (0.0, 0.0, 0.0)
        self._flags = 0
        self.time_s = 0.0
        """simulated time since creation [s]"""
        self.touchdown_speed_mps = 0.0
        """downward speed at the last touchdown [m/s] (0 if it never touched down)"""
        self.nonfinite_commands = 0
        """number of step() calls whose command had a NaN/inf component"""

    def reset(
        self, position_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0), yaw_rad: float = 0.0
    ) -> None:
        """Put the vehicle at rest and level at ``position_enu_m`` (ENU m from home) heading
        ``yaw_rad``; on the ground if z <= 0, else hovering (the next step with hover thrust
        keeps it there). Clears the response model's state."""
        x, y, z = (float(c) for c in position_enu_m)
        z = max(0.0, z)
        self._s = hover_state(x, y, z, yaw_rad)
        self._yaw_ref = self._yaw_cmd = yaw_rad
        self._on_ground = z <= 0.0
        self._thrust = 0.0 if self._on_ground else self._weight
        self._torque = (0.0, 0.0, 0.0)
        self._flags = 0
        self._response.reset()

    # ------------------------------------------------------------------ stepping
    def step(
        self,
        dt_s: float,
        accel_cmd_enu_mps2: np.ndarray,
        yaw_cmd_rad: float,
        motors_on: bool,
        shaped: bool = True,
    ) -> None:
        """Advance by ``dt_s`` seconds under a constant command.

        ``accel_cmd_enu_mps2``: kinematic acceleration (ENU m/s^2, 0 = hover, any 3-sequence);
        ``yaw_cmd_rad``: heading command (ENU, from east, CCW; slewed at max_yaw_rate_radps);
        ``motors_on``: False = disarmed, zero thrust and torque; ``shaped``: False bypasses the
        response model's lag, limits and bias (for the autopilot's own position/velocity
        loops; the response's drag still acts).
        """
        if not dt_s > 0.0:
            return
        ax = float(accel_cmd_enu_mps2[0])
        ay = float(accel_cmd_enu_mps2[1])
        az = float(accel_cmd_enu_mps2[2])
        if not (math.isfinite(ax) and math.isfinite(ay) and math.isfinite(az)):
            self.nonfinite_commands += 1
            ax = ax if math.isfinite(ax) else 0.0
            ay = ay if math.isfinite(ay) else 0.0
            az = az if math.isfinite(az) else 0.0
        if math.isfinite(yaw_cmd_rad):
            self._yaw_cmd = float(yaw_cmd_rad)
        n = max(1, math.ceil(dt_s / self._h_max - 1e-9))
        h = dt_s / n
        lin = self._lin
        resp = self._response
        inv_m, g, drag = self._inv_m, self._g, self._drag
        ix, iy, iz = self._ix, self._iy, self._iz
        s = self._s
        flags = 0
        thrust = tx = ty = tz = 0.0
        max_yaw_step = self._max_yaw_step * h
        for _ in range(n):
            if self._on_ground:
                self._yaw_ref = s[PSI]
                if not motors_on:
                    resp.reset()
                    thrust = tx = ty = tz = 0.0
                    continue
            # yaw reference slews towards the command
            err = wrap_pi(self._yaw_cmd - self._yaw_ref)
            if err > max_yaw_step:
                err = max_yaw_step
            elif err < -max_yaw_step:
                err = -max_yaw_step
            self._yaw_ref += err
            if shaped:
                bx, by, bz = resp.shape(ax, ay, az, h)
            else:
                bx, by, bz = ax, ay, az
                resp.track(ax, ay, az)
            if motors_on:
                thrust, tx, ty, tz, f = lin.evaluate(s, bx, by, bz, self._yaw_ref, err / h)
                flags |= f
            else:
                thrust = tx = ty = tz = 0.0
            if self._on_ground:
                if thrust <= self._weight:
                    resp.track(0.0, 0.0, 0.0)  # at rest: the realised acceleration is 0
                    continue  # held on the ground, level, at rest
                self._on_ground = False
            s = rk4_step(s, h, thrust, tx, ty, tz, inv_m, g, drag, ix, iy, iz)
            if s[Z] < 0.0:
                self.touchdown_speed_mps = max(0.0, -s[5])
                s = hover_state(s[0], s[1], 0.0, wrap_pi(s[PSI]))
                self._on_ground = True
                resp.reset()
        if abs(s[PSI]) > 100.0:  # keep the yaw state bounded over long runs
            s = s[:PSI] + (wrap_pi(s[PSI]),) + s[PSI + 1 :]
            self._yaw_ref = wrap_pi(self._yaw_ref)
        self._s = s
        self._thrust = thrust
        self._torque = (tx, ty, tz)
        self._flags = flags
        self.time_s += dt_s

    # ------------------------------------------------------------------ ENU / FLU state
    @property
    def state(self) -> State:
        """The raw 12-float state (x, y, z, vx, vy, vz, roll, pitch, yaw, p, q, r), ENU/FLU."""
        return self._s

    @property
    def position_enu_m(self) -> np.ndarray:
        """Position from home, ENU [m], shape (3,)."""
        return np.array(self._s[0:3])

    @property
    def velocity_enu_mps(self) -> np.ndarray:
        """Velocity, ENU [m/s], shape (3,)."""
        return np.array(self._s[3:6])

    @property
    def acceleration_enu_mps2(self) -> np.ndarray:
        """Kinematic acceleration (0 at hover), ENU [m/s^2], from the last applied thrust."""
        if self._on_ground:
            return np.zeros(3)
        phi, theta, psi = self._s[6:9]
        cph, sph = math.cos(phi), math.sin(phi)
        cth, sth = math.cos(theta), math.sin(theta)
        cps, sps = math.cos(psi), math.sin(psi)
        a = self._thrust * self._inv_m
        vx, vy, vz = self._s[3:6]
        d = self._drag
        return np.array(
            [
                a * (cps * sth * cph + sps * sph) - d * vx,
                a * (sps * sth * cph - cps * sph) - d * vy,
                a * cth * cph - self._g - d * vz,
            ]
        )

    @property
    def response_bias_enu_mps2(self) -> tuple[float, float, float]:
        """The vehicle's realisation bias [m/s^2 ENU] added to shaped commands."""
        return self._response.bias

    @property
    def euler_enu_rad(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) [rad], ZYX Euler angles of the FLU body in ENU; yaw in [-pi, pi)."""
        return (self._s[6], self._s[7], wrap_pi(self._s[8]))

    @property
    def body_rates_flu_radps(self) -> tuple[float, float, float]:
        """Body angular velocity (p, q, r) about the FLU axes [rad/s]."""
        return (self._s[9], self._s[10], self._s[11])

    @property
    def on_ground(self) -> bool:
        """True while the vehicle sits on the ground (landed)."""
        return self._on_ground

    @property
    def thrust_n(self) -> float:
        """Total thrust applied in the last substep [N]."""
        return self._thrust

    @property
    def torque_flu_nm(self) -> tuple[float, float, float]:
        """Body torques applied in the last substep, FLU [N m]."""
        return self._torque

    @property
    def saturated(self) -> bool:
        """True if a tilt, lift, thrust or torque limit was hit during the last step()."""
        return self._flags != 0

    @property
    def saturation_flags(self) -> int:
        """OR of the linearization's SAT_* flags during the last step()."""
        return self._flags

    # ------------------------------------------------------------------ MAVLink views
    def attitude_ned(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) [rad] in the MAVLink convention: FRD body in NED, yaw from north
        clockwise, in [-pi, pi)."""
        return (self._s[6], -self._s[7], wrap_pi(0.5 * math.pi - self._s[8]))

    def quaternion_ned(self) -> tuple[float, float, float, float]:
        """(w, x, y, z) of the rotation FRD body -> NED (MAVLink ATTITUDE_QUATERNION), w >= 0."""
        roll, pitch, yaw = self.attitude_ned()
        cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
        cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
        cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
        w = cr * cp * cy + sr * sp * sy
        x = sr * cp * cy - cr * sp * sy
        y = cr * sp * cy + sr * cp * sy
        z = cr * cp * sy - sr * sp * cy
        if w < 0.0:
            return (-w, -x, -y, -z)
        return (w, x, y, z)

    def angular_velocity_frd(self) -> tuple[float, float, float]:
        """Body angular velocity about the FRD axes [rad/s] (rollspeed, pitchspeed, yawspeed)."""
        return (self._s[9], -self._s[10], -self._s[11])
