"""Selectable response of the emulated vehicle to an acceleration command.

``"ideal"``: the command goes straight into the paper's linearization (Q4-Q7), so the vehicle
behaves like the double integrator the formation law assumes (up to the attitude lag
2 zeta / omega_n = 0.133 s). This is the default: the paper's results reproduce.

``"realistic"``: a PX4-like vehicle. Real autopilots realise an acceleration setpoint much
more slowly; on the MAVSDK probe of MAVLINK.md §10.1 (hover, accel-only offboard, +1 m/s^2
north for 3 s, then -1 m/s^2 for 3 s) real PX4 SITL (SIH) reached vN = 1.20 m/s, then -0.84
m/s, where an ideal point mass reaches 2.93 m/s. The realistic model, applied before the
linearization, is (per RK4 substep, ENU):

1. acceleration limits on the command: horizontal norm <= g tan(max_tilt_rad) and
   <= max_accel_hor_mps2 (direction kept), -max_accel_down_mps2 <= a_z <= max_accel_up_mps2;
2. first-order lag: a_f' = (a_lim - a_f) / lag_s,
3. jerk limit: |a_f'| <= max_jerk_mps3 (norm, direction kept);
4. linear drag on the airframe: -drag_per_s * v (a force in the dynamics, not compensated by
   the linearization, as an accel-only PX4 setpoint is not).

The defaults below were calibrated on that probe with this emulator (``tests/
test_sim_dynamics.py::test_realistic_probe_matches_px4`` asserts the result):
vN = 1.21 m/s after +1 m/s^2 for 3 s (PX4: 1.20) and -0.83 m/s after -1 m/s^2 for 3 s
(PX4: -0.84); a grid search over lag_s in 0.3..1.0 s and drag_per_s in 0.3..1.0 1/s put the
best fit of both figures at (0.6 s, 0.6 1/s). The limits are PX4's defaults
(MPC_TILTMAX_AIR 45 deg, MPC_ACC_HOR_MAX 5, MPC_ACC_UP_MAX 4, MPC_ACC_DOWN_MAX 3 m/s^2,
MPC_JERK_AUTO 4 m/s^3); none of them engages on the 1 m/s^2 probe (the lag alone keeps the
jerk below 3.4 m/s^3 there). The drag gives a terminal speed of a / drag_per_s (e.g. 3.3 m/s
for 2 m/s^2).

The autopilot's own position/velocity loops (takeoff, hold, land) may bypass the lag and the
limits (``Airframe.step(..., shaped=False)``: drag still acts, being physical); the lag then
tracks the command, so switching back is bumpless.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

RESPONSES = ("ideal", "realistic")


class ResponseModel(Protocol):
    """Shapes the commanded acceleration before the linearization."""

    drag_per_s: float
    """linear drag coefficient [1/s] the airframe adds to its dynamics"""

    def reset(self) -> None:
        """Forget the internal state (e.g. on the ground, disarmed)."""

    def shape(self, ax: float, ay: float, az: float, h: float) -> tuple[float, float, float]:
        """Acceleration [ENU m/s^2] to feed the linearization for this substep of ``h`` s."""

    def track(self, ax: float, ay: float, az: float) -> None:
        """Set the internal state to a command passed through unshaped (bumpless switch)."""


class IdealResponse:
    """The paper's linearization: the command passes straight through, no drag."""

    drag_per_s = 0.0

    def reset(self) -> None:
        """Nothing to forget."""

    def track(self, ax: float, ay: float, az: float) -> None:
        """Nothing to track."""

    def shape(self, ax: float, ay: float, az: float, h: float) -> tuple[float, float, float]:
        """Return the command unchanged."""
        return ax, ay, az


@dataclass
class RealisticConstants:
    """Constants of the PX4-like response (see the module docstring for the calibration)."""

    lag_s: float = 0.6
    """time constant of the first-order lag on the commanded acceleration"""
    drag_per_s: float = 0.6
    """linear drag coefficient (SIH-like airframe drag), acceleration -drag_per_s * v"""
    max_tilt_rad: float = math.radians(45.0)
    """horizontal acceleration limit g tan(max_tilt_rad) (PX4 MPC_TILTMAX_AIR)"""
    max_accel_hor_mps2: float = 5.0
    """horizontal acceleration limit (PX4 MPC_ACC_HOR_MAX)"""
    max_accel_up_mps2: float = 4.0
    """upward acceleration limit (PX4 MPC_ACC_UP_MAX)"""
    max_accel_down_mps2: float = 3.0
    """downward acceleration limit (PX4 MPC_ACC_DOWN_MAX)"""
    max_jerk_mps3: float = 4.0
    """limit on the rate of change of the realised acceleration (PX4 MPC_JERK_AUTO)"""


class RealisticResponse:
    """First-order lag, jerk and acceleration limits on the command; linear drag."""

    __slots__ = ("c", "drag_per_s", "fx", "fy", "fz", "_a_hor", "_g")

    def __init__(self, constants: RealisticConstants | None = None, g_mps2: float = 9.81) -> None:
        """Use ``constants`` (default: the PX4 calibration); ``g_mps2`` sets the tilt limit."""
        self.c = constants or RealisticConstants()
        self.drag_per_s = self.c.drag_per_s
        self._g = g_mps2
        self._a_hor = min(g_mps2 * math.tan(self.c.max_tilt_rad), self.c.max_accel_hor_mps2)
        self.fx = self.fy = self.fz = 0.0

    def reset(self) -> None:
        """Zero the lagged acceleration."""
        self.fx = self.fy = self.fz = 0.0

    def track(self, ax: float, ay: float, az: float) -> None:
        """Make the lagged acceleration equal to ``(ax, ay, az)`` [ENU m/s^2]."""
        self.fx, self.fy, self.fz = ax, ay, az

    def shape(self, ax: float, ay: float, az: float, h: float) -> tuple[float, float, float]:
        """Limit, lag and jerk-limit the command over one substep of ``h`` seconds."""
        c = self.c
        hor = math.hypot(ax, ay)
        if hor > self._a_hor:
            k = self._a_hor / hor
            ax *= k
            ay *= k
        if az > c.max_accel_up_mps2:
            az = c.max_accel_up_mps2
        elif az < -c.max_accel_down_mps2:
            az = -c.max_accel_down_mps2
        inv_tau = 1.0 / c.lag_s
        jx = (ax - self.fx) * inv_tau
        jy = (ay - self.fy) * inv_tau
        jz = (az - self.fz) * inv_tau
        jn = math.sqrt(jx * jx + jy * jy + jz * jz)
        if jn > c.max_jerk_mps3:
            k = c.max_jerk_mps3 / jn
            jx *= k
            jy *= k
            jz *= k
        # exact step of the lag when the jerk limit is not active would be 1 - exp(-h/tau);
        # at h <= 4 ms and tau = 0.6 s explicit Euler differs by < 0.4 % of one step
        self.fx += h * jx
        self.fy += h * jy
        self.fz += h * jz
        return self.fx, self.fy, self.fz


def make_response(name: str, g_mps2: float = 9.81) -> ResponseModel:
    """The response model called ``name`` ("ideal" or "realistic"); ValueError otherwise."""
    if name == "ideal":
        return IdealResponse()
    if name == "realistic":
        return RealisticResponse(g_mps2=g_mps2)
    raise ValueError(f"response: unknown {name!r}; use one of {', '.join(RESPONSES)}")
