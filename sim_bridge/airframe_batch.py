"""Many airframes stepped at once: the RK4 substeps and the linearization in numpy over vehicles.

:func:`step_airframes` advances a list of :class:`sim_bridge.airframe.Airframe` by one tick,
each under its own command, and gives the same result as calling :meth:`Airframe.step` on each
one: the vectorised expressions are those of :mod:`sim_bridge.dynamics` and
:mod:`sim_bridge.linearization`, written in the same order, so each IEEE operation is the same
(numpy's float64 ``sin``/``cos`` round as ``math``'s; ``atan`` is taken from ``math`` element
by element because numpy's differs in the last bit for some arguments). The result is
bit-identical to the per-vehicle model (``tests/test_airframe_batch.py``).

Only the common case is batched: an airborne vehicle (not on the ground, motors on) with the
ideal response (the command passes unchanged, no drag), a finite command and a height that it
cannot lose within the tick (so no touchdown happens inside the batch). Every other vehicle
(on the ground, taking off from it, landing, disarmed, another response, a non-finite command)
goes through its own :meth:`Airframe.step`, so its behaviour is unchanged by construction.

Frames and units as in :mod:`sim_bridge.airframe`: ENU (z up), FLU body, m, s, rad.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from sim_bridge.airframe import Airframe
from sim_bridge.dynamics import PSI
from sim_bridge.linearization import _MIN_COS_TILT, SAT_LIFT, SAT_THRUST, SAT_TILT, SAT_TORQUE
from sim_bridge.response import IdealResponse

#: A command of one vehicle for one tick: (ax, ay, az ENU m/s^2, yaw ENU rad, motors_on, shaped).
Command = tuple[float, float, float, float, bool, bool]

_PI = math.pi
_TWO_PI = 2.0 * math.pi
_MIN_BATCH = 2  # fewer eligible vehicles than this: step them one by one


def _wrap_pi(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi) [rad], as :func:`sim_bridge.linearization.wrap_pi`."""
    return (a + _PI) % _TWO_PI - _PI


def _atan(x: np.ndarray) -> np.ndarray:
    """Element-wise ``math.atan`` (numpy's arctan can differ from it in the last bit)."""
    return np.fromiter(map(math.atan, x.tolist()), float, len(x))


def _eligible(af: Airframe, cmd: Command, dt_s: float) -> bool:
    """True if ``af`` can be stepped in the batch under ``cmd`` (see the module docstring)."""
    if af._on_ground or not cmd[4] or type(af._response) is not IdealResponse:
        return False
    ax, ay, az, yaw = cmd[0], cmd[1], cmd[2], cmd[3]
    if not (math.isfinite(ax) and math.isfinite(ay) and math.isfinite(az)
            and math.isfinite(yaw)):
        return False
    s = af._s
    # cannot reach z = 0 within the tick: the speed now, plus a fall at 2 g, with margin
    return s[2] > 0.05 + 2.0 * dt_s * max(0.0, -s[5]) + 2.0 * af._g * dt_s * dt_s


def step_airframes(airframes: Sequence[Airframe], commands: Sequence[Command],
                   dt_s: float) -> int:
    """Advance each airframe by ``dt_s`` seconds under its command (as ``Airframe.step``);
    returns how many were stepped in the numpy batch (the rest one by one)."""
    batch: list[int] = []
    ref = None
    for k, (af, cmd) in enumerate(zip(airframes, commands, strict=True)):
        if dt_s > 0.0 and _eligible(af, cmd, dt_s) and (ref is None or af.params is ref.params
                                                  or af.params == ref.params):
            ref = ref or af
            batch.append(k)
    if len(batch) < _MIN_BATCH:
        batch = []
    chosen = set(batch)
    for k, (af, cmd) in enumerate(zip(airframes, commands, strict=True)):
        if k not in chosen:
            af.step(dt_s, cmd[0:3], cmd[3], cmd[4], cmd[5])
    if batch:
        _step_batch([airframes[k] for k in batch], [commands[k] for k in batch], dt_s)
    return len(batch)


def _step_batch(afs: list[Airframe], cmds: list[Command], dt_s: float) -> None:
    """The batched substeps of ``afs`` (all eligible, same parameters)."""
    ref = afs[0]
    lin = ref._lin
    n = max(1, math.ceil(dt_s / ref._h_max - 1e-9))
    h = dt_s / n
    inv_m, g, drag = ref._inv_m, ref._g, ref._drag
    ix, iy, iz = ref._ix, ref._iy, ref._iz
    max_yaw_step = ref._max_yaw_step * h
    c = np.array(cmds, dtype=float).T  # rows: ax, ay, az, yaw, motors_on, shaped
    ax, ay, az = c[0], c[1], c[2]
    for af, cmd in zip(afs, cmds, strict=True):
        af._yaw_cmd = float(cmd[3])
    yaw_cmd = c[3]
    yaw_ref = np.array([af._yaw_ref for af in afs])
    s = np.array([af._s for af in afs]).T.copy()  # (12, k)
    k = s.shape[1]
    flags = np.zeros(k, dtype=np.int64)
    thrust = tx = ty = tz = None
    for _ in range(n):
        err = _wrap_pi(yaw_cmd - yaw_ref)
        err = np.where(err > max_yaw_step, max_yaw_step,
                       np.where(err < -max_yaw_step, -max_yaw_step, err))
        yaw_ref = yaw_ref + err
        thrust, tx, ty, tz, f = _evaluate(lin, s, ax, ay, az, yaw_ref, err / h)
        flags |= f
        s = _rk4(s, h, thrust, tx, ty, tz, inv_m, g, drag, ix, iy, iz)
    wrap = np.abs(s[PSI]) > 100.0
    if wrap.any():
        s[PSI] = np.where(wrap, _wrap_pi(s[PSI]), s[PSI])
        yaw_ref = np.where(wrap, _wrap_pi(yaw_ref), yaw_ref)
    rows = s.T.tolist()
    yr, th, t0, t1, t2, fl = (yaw_ref.tolist(), thrust.tolist(), tx.tolist(), ty.tolist(),
                              tz.tolist(), flags.tolist())
    for j, af in enumerate(afs):
        af._s = tuple(rows[j])
        af._yaw_ref = yr[j]
        af._thrust = th[j]
        af._torque = (t0[j], t1[j], t2[j])
        af._flags = fl[j]
        af.time_s += dt_s


def _clip_flag(x: np.ndarray, lim: float, flags: np.ndarray, bit: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """``x`` limited to [-lim, lim]; ``bit`` set in ``flags`` where it was limited."""
    hi, lo = x > lim, x < -lim
    out = np.where(hi, lim, np.where(lo, -lim, x))
    return out, flags | np.where(hi | lo, bit, 0)


def _evaluate(lin, s: np.ndarray, ax: np.ndarray, ay: np.ndarray, az: np.ndarray,  # noqa: ANN001
              psi_d: np.ndarray, dpsi_d: np.ndarray) -> tuple:
    """:meth:`sim_bridge.linearization.Linearization.evaluate` over vehicles (columns of s)."""
    phi, theta, psi, p, q, r = s[6], s[7], s[8], s[9], s[10], s[11]
    # desired_attitude (Q7)
    prm = lin.params
    lift = az + lin.g
    floor = prm.min_lift_fraction * lin.g
    low = ~(lift >= floor)
    lift = np.where(low, floor, lift)
    flags = np.where(low, SAT_LIFT, 0)
    cps = np.cos(psi)
    sps = np.sin(psi)
    theta_d = _atan((cps * ax + sps * ay) / lift)
    phi_d = _atan((sps * ax - cps * ay) / lift * np.cos(theta_d))
    tilt = prm.max_tilt_rad
    theta_d, flags = _clip_flag(theta_d, tilt, flags, SAT_TILT)
    phi_d, flags = _clip_flag(phi_d, tilt, flags, SAT_TILT)
    cph = np.cos(phi)
    sph = np.sin(phi)
    cth = np.cos(theta)
    sth = np.sin(theta)
    # Q4: thrust
    cc = cph * cth
    small = cc < _MIN_COS_TILT
    cc = np.where(small, _MIN_COS_TILT, cc)
    flags = flags | np.where(small, SAT_THRUST, 0)
    thrust = lin.m * lift / cc
    hi, lo = thrust > lin.t_max, thrust < lin.t_min
    thrust = np.where(hi, lin.t_max, np.where(lo, lin.t_min, thrust))
    flags = flags | np.where(hi | lo, SAT_THRUST, 0)
    cth = np.where(np.abs(cth) < 1e-3, np.copysign(1e-3, cth), cth)
    tth = sth / cth
    sq_cr = sph * q + cph * r
    dphi = p + sq_cr * tth
    dtheta = cph * q - sph * r
    dpsi = sq_cr / cth
    kp, kd = lin.kp, lin.kd
    v_phi = -kd * dphi - kp * (phi - phi_d)
    v_theta = -kd * dtheta - kp * (theta - theta_d)
    v_psi = -kd * (dpsi - dpsi_d) - kp * _wrap_pi(psi - psi_d)
    inv_c2 = 1.0 / (cth * cth)
    cq_sr = cph * q - sph * r
    wd0 = dphi * cq_sr * tth + dtheta * sq_cr * inv_c2
    wd1 = -dphi * sq_cr
    wd2 = dphi * cq_sr / cth + dtheta * sth * sq_cr * inv_c2
    e0 = v_phi - wd0
    e1 = v_theta - wd1
    e2 = v_psi - wd2
    dp = e0 - sth * e2
    dq = cph * e1 + sph * cth * e2
    dr = -sph * e1 + cph * cth * e2
    ix, iy, iz = lin.ix, lin.iy, lin.iz
    tx = ix * dp + (iz - iy) * q * r
    ty = iy * dq + (ix - iz) * r * p
    tz = iz * dr + (iy - ix) * p * q
    tx, flags = _clip_flag(tx, lin.tau_rp, flags, SAT_TORQUE)
    ty, flags = _clip_flag(ty, lin.tau_rp, flags, SAT_TORQUE)
    tz, flags = _clip_flag(tz, lin.tau_yaw, flags, SAT_TORQUE)
    return thrust, tx, ty, tz, flags


def _derivatives(s: np.ndarray, thrust: np.ndarray, tx: np.ndarray, ty: np.ndarray,
                 tz: np.ndarray, inv_m: float, g: float, drag: float, ix: float, iy: float,
                 iz: float) -> np.ndarray:
    """:func:`sim_bridge.dynamics.derivatives` over vehicles: (12, k) -> (12, k)."""
    vx, vy, vz, phi, theta, psi, p, q, r = s[3], s[4], s[5], s[6], s[7], s[8], s[9], s[10], s[11]
    cph = np.cos(phi)
    sph = np.sin(phi)
    cth = np.cos(theta)
    sth = np.sin(theta)
    cps = np.cos(psi)
    sps = np.sin(psi)
    a = thrust * inv_m
    out = np.empty_like(s)
    out[0] = vx
    out[1] = vy
    out[2] = vz
    out[3] = a * (cps * sth * cph + sps * sph) - drag * vx
    out[4] = a * (sps * sth * cph - cps * sph) - drag * vy
    out[5] = a * (cth * cph) - g - drag * vz
    tth = sth / cth
    out[6] = p + (sph * q + cph * r) * tth
    out[7] = cph * q - sph * r
    out[8] = (sph * q + cph * r) / cth
    out[9] = (tx - (iz - iy) * q * r) / ix
    out[10] = (ty - (ix - iz) * r * p) / iy
    out[11] = (tz - (iy - ix) * p * q) / iz
    return out


def _rk4(s: np.ndarray, h: float, *args: object) -> np.ndarray:
    """:func:`sim_bridge.dynamics.rk4_step` over vehicles (columns of ``s``)."""
    k1 = _derivatives(s, *args)
    hh = 0.5 * h
    k2 = _derivatives(s + hh * k1, *args)
    k3 = _derivatives(s + hh * k2, *args)
    k4 = _derivatives(s + h * k3, *args)
    h6 = h / 6.0
    return s + h6 * (k1 + 2.0 * (k2 + k3) + k4)
