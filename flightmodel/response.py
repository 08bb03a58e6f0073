"""How an autopilot realises an accel-only setpoint (SET_POSITION_TARGET_LOCAL_NED, type mask
3135): the one definition used by the emulator (``sim_bridge``) and the companion's flight-model
simulator. Pure numpy: no I/O, no clock. Frame: local ENU (x east, y north, z up), m, s;
accelerations are *kinematic* (0 = hover, no gravity term).

The model (per substep of ``h`` seconds, the command held over the substep)
--------------------------------------------------------------------------
1. limits on the command: horizontal norm <= ``min(accel_max_hor, g tan(tilt_max))`` (direction
   kept), ``-accel_max_down <= a_z <= accel_max_up``;
2. first-order lag ``lag_s`` (exact step: ``f += (1 - exp(-h / lag_s)) (a - f)``; 0 = none);
3. jerk limit on the change of ``f``: horizontal norm <= ``jerk_max_hor * h`` and vertical
   <= ``jerk_max_vert * h`` (ArduPilot's ``shape_accel_xy`` / ``shape_accel``);
4. the per-vehicle realisation bias ``b`` is added: ``command = f + b`` is what the vehicle's
   attitude/thrust loop is asked to produce;
5. linear drag on the airframe: the realised kinematic acceleration is ``(f + b) - drag v``
   (after the attitude loop, for a rigid body).

:class:`ResponseBatch` does 1-4 on arrays of any batch shape ``(..., 3)``;
:meth:`ResponseBatch.command` returns ``f + b`` (no drag: the emulator's rigid body applies
``-drag v`` inside its RK4 step), :meth:`ResponseBatch.step` returns ``f + b - drag v`` (for a
body without attitude dynamics). :class:`ScalarResponse` is the same arithmetic on plain floats
for the emulator's per-substep hot path (tested equal to the batch to 1e-9).
:class:`PointMassBatch` adds the emulator's attitude-tracking lag, the linearization of its
rigid body (``sim_bridge.linearization``): a critically damped second-order filter
``omega_n^2 / (s^2 + 2 zeta omega_n s + omega_n^2)`` (15 rad/s, zeta 1) on the horizontal
components, the vertical exact; so a point mass reproduces the emulator's vehicle.

Named responses (:data:`RESPONSES`, resolved by :func:`response_params`)
------------------------------------------------------------------------
- ``ideal``: passthrough (no lag, limits, drag or bias): the paper's double integrator.
- ``px4_sih``: PX4 accel-only OFFBOARD on the SIH quadcopter. PX4 has no velocity or position
  loop in this mode, so the SIH airframe's linear drag ``-SIH_KDV v / SIH_MASS`` = 1 N/(m/s) on
  1 kg = **1 /s** acts unopposed; the command passes PX4's attitude and SIH's motor dynamics
  (SIH_T_TAU 0.05 s) as a short lag; limits MPC_TILTMAX_AIR 45 deg, MPC_ACC_HOR_MAX 5,
  MPC_ACC_UP_MAX 4, MPC_ACC_DOWN_MAX 3 m/s^2; no jerk limit (offboard setpoints bypass the
  trajectory generator). The realised acceleration differs from the command by steady biases
  (EKF2 tilt and hover-thrust estimate errors): REAL_SITL.md measured 0.16-0.42 m/s^2
  horizontally and 0.03-0.07 m/s^2 vertically, so every vehicle gets a seeded constant bias:
  horizontal magnitude uniform in ``bias_hor_mps2``, uniform direction, vertical magnitude
  uniform in ``bias_vert_mps2`` with a random sign.
- ``arducopter``: ArduCopter GUIDED accel-only (``ModeGuided::accel_control_run``):
  ``input_accel_NE/U`` jerk-limit the command (``shape_accel``, PSC_JERK_XY/Z, default 5 m/s^3)
  into a kinematic path that its position and velocity loops then track, so the vehicle is near
  ideal: the jerk limit, little drag (the loops absorb SITL's airframe drag), no bias (the
  loops' integrators absorb it), the lean-angle limit ANGLE_MAX 30 deg.
- ``realistic``: "like the flavour's real autopilot": ``px4_sih`` on the px4 flavour,
  ``arducopter`` on the ardupilot flavour.

Fitted constants (``python3 benchmarks/fit_response.py``)
---------------------------------------------------------
The free constants were fitted on the three probes of REAL_SITL.md §1 run on
:class:`PointMassBatch` (which reproduces the emulator's vehicle, see
``tests/test_flightmodel_response.py``), by least squares over every figure in units of its
tolerance (20 % of the real value, at least 0.1 m/s or 0.2 m). The model's parameters are
physical (drag, lag, jerk, limits); the probe table is only the fit's target.

- ``px4_sih``: drag and lag on a grid, and the probe vehicle's own bias (the figures are linear
  in it) by linear least squares. The best drag is 1.0 /s, SIH's own value, with lag 0.2 s; the
  bias of REAL_SITL's probe vehicle comes out as :data:`PX4_SIH_PROBE_BIAS_ENU`
  (0.28 m/s^2 horizontally, 0.03 m/s^2 vertically, inside the independently measured ranges).
  How the probe figures relate to the bias: below the limits the model is linear, so a
  vehicle with bias ``b`` moves like the unbiased one plus the response to a constant ``b``
  (after ``t`` s at drag 1 /s, about ``b (1 - exp(-t))`` m/s more velocity along ``b``).
  REAL_SITL's PX4 truth figures are the probe vehicle's, with *its* bias: without it, drag
  1 /s and lag 0.2 s travel 1.19 m instead of 0.59 m on probe (a) and keep 0.34 m/s instead of
  0.09 at 4 s on (b); with the fitted bias every figure is within 0.30 of its tolerance. The
  emulator reproduces the real figures with that bias (``sim-bridge vehicle --response-bias``);
  every other vehicle gets its own seeded bias (a different probe result: e.g. instance 40's
  bias makes (a) travel 0.34 m).
- ``arducopter``: jerk limit, lag and drag on a grid: jerk 6.5 m/s^3 (ArduCopter's default is
  5; the fit's higher value makes up for the emulator's attitude lag, which ArduCopter's
  tracking loops would correct), lag 0.05 s, drag 0. All eight figures within 0.14 of their
  tolerance; jerk 5 gives 0.56 (the reversal on (a) comes late).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

ResponseName = Literal["ideal", "realistic", "px4_sih", "arducopter"]
RESPONSES: tuple[str, ...] = get_args(ResponseName)
"""Names accepted by :func:`response_params` (``realistic``: by autopilot flavour)."""

AUTOPILOTS = ("px4", "ardupilot")

G_MPS2 = 9.81

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class ResponseParams:
    """Constants of the response model (module docstring). ENU, m, s; ``inf`` = no limit."""

    name: str
    lag_s: float = 0.0
    """time constant of the first-order lag on the command [s] (0 = none)"""
    jerk_max_hor_mps3: float = math.inf
    """limit on the rate of change of the horizontal shaped acceleration (norm) [m/s^3]"""
    jerk_max_vert_mps3: float = math.inf
    """limit on the rate of change of the vertical shaped acceleration [m/s^3]"""
    accel_max_hor_mps2: float = math.inf
    """horizontal acceleration limit (norm) [m/s^2]"""
    accel_max_up_mps2: float = math.inf
    """upward acceleration limit [m/s^2]"""
    accel_max_down_mps2: float = math.inf
    """downward acceleration limit (positive number) [m/s^2]"""
    tilt_max_rad: float = math.pi / 2.0
    """tilt limit: horizontal acceleration <= g tan(tilt_max_rad) [rad]"""
    drag_per_s: float = 0.0
    """linear drag of the airframe: acceleration -drag_per_s * v [1/s]"""
    bias_hor_mps2: tuple[float, float] = (0.0, 0.0)
    """range of the per-vehicle horizontal bias magnitude [m/s^2] (uniform, random direction)"""
    bias_vert_mps2: tuple[float, float] = (0.0, 0.0)
    """range of the per-vehicle vertical bias magnitude [m/s^2] (uniform, random sign)"""
    g_mps2: float = G_MPS2
    """gravity, for the tilt limit [m/s^2]"""

    def __post_init__(self) -> None:
        """Raise ValueError on a constant out of its physical range."""
        checks = {
            "lag_s": self.lag_s >= 0.0,
            "jerk_max_hor_mps3": self.jerk_max_hor_mps3 > 0.0,
            "jerk_max_vert_mps3": self.jerk_max_vert_mps3 > 0.0,
            "accel_max_hor_mps2": self.accel_max_hor_mps2 > 0.0,
            "accel_max_up_mps2": self.accel_max_up_mps2 > 0.0,
            "accel_max_down_mps2": self.accel_max_down_mps2 > 0.0,
            "tilt_max_rad": 0.0 < self.tilt_max_rad <= math.pi / 2.0,
            "drag_per_s": self.drag_per_s >= 0.0,
            "bias_hor_mps2": 0.0 <= self.bias_hor_mps2[0] <= self.bias_hor_mps2[1],
            "bias_vert_mps2": 0.0 <= self.bias_vert_mps2[0] <= self.bias_vert_mps2[1],
            "g_mps2": self.g_mps2 > 0.0,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"ResponseParams {self.name!r}: out of range: {', '.join(bad)}")

    @property
    def accel_hor_limit_mps2(self) -> float:
        """The horizontal limit in force: min(accel_max_hor, g tan(tilt_max)) [m/s^2]."""
        tilt = math.inf if self.tilt_max_rad >= math.pi / 2.0 else math.tan(self.tilt_max_rad)
        return min(self.accel_max_hor_mps2, self.g_mps2 * tilt)

    @property
    def passthrough(self) -> bool:
        """True when the shaping is the identity (no lag, jerk or acceleration limit)."""
        return (
            self.lag_s == 0.0
            and math.isinf(self.jerk_max_hor_mps3)
            and math.isinf(self.jerk_max_vert_mps3)
            and math.isinf(self.accel_hor_limit_mps2)
            and math.isinf(self.accel_max_up_mps2)
            and math.isinf(self.accel_max_down_mps2)
        )

    @property
    def has_bias(self) -> bool:
        """True when vehicles draw a non-zero bias."""
        return self.bias_hor_mps2[1] > 0.0 or self.bias_vert_mps2[1] > 0.0


IDEAL = ResponseParams("ideal")
"""The paper's double integrator: the command passes unchanged."""

PX4_SIH = ResponseParams(
    "px4_sih",
    lag_s=0.2,
    accel_max_hor_mps2=5.0,
    accel_max_up_mps2=4.0,
    accel_max_down_mps2=3.0,
    tilt_max_rad=math.radians(45.0),
    drag_per_s=1.0,
    bias_hor_mps2=(0.16, 0.42),
    bias_vert_mps2=(0.03, 0.07),
)
"""PX4 SIH, accel-only OFFBOARD (module docstring; lag fitted, drag = SIH_KDV / SIH_MASS)."""

ARDUCOPTER = ResponseParams(
    "arducopter",
    lag_s=0.05,
    jerk_max_hor_mps3=6.5,
    jerk_max_vert_mps3=6.5,
    tilt_max_rad=math.radians(30.0),
)
"""ArduCopter GUIDED accel-only (module docstring; jerk limit fitted)."""

PX4_SIH_PROBE_BIAS_ENU: Vec3 = (-0.25, -0.12, -0.03)
"""Bias of REAL_SITL.md's PX4 SIH probe vehicle [m/s^2, ENU], fitted with PX4_SIH's drag and
lag by ``benchmarks/fit_response.py`` (horizontal 0.28, vertical 0.03 m/s^2)."""

_NAMED = {p.name: p for p in (IDEAL, PX4_SIH, ARDUCOPTER)}


def response_params(name: str, autopilot: str = "px4") -> ResponseParams:
    """The constants of response ``name`` (one of :data:`RESPONSES`) for ``autopilot``
    ("px4" | "ardupilot"; it only matters for ``realistic``). ValueError on a bad name."""
    if autopilot not in AUTOPILOTS:
        raise ValueError(f"autopilot: unknown {autopilot!r}; use one of {', '.join(AUTOPILOTS)}")
    if name == "realistic":
        return PX4_SIH if autopilot == "px4" else ARDUCOPTER
    if name not in _NAMED:
        raise ValueError(f"response: unknown {name!r}; use one of {', '.join(RESPONSES)}")
    return _NAMED[name]


def draw_bias(params: ResponseParams, seed: int, keys: np.ndarray | int) -> np.ndarray:
    """Per-vehicle realisation biases, ENU m/s^2, shape ``np.shape(keys) + (3,)``.

    Element with key ``k`` gets its bias from ``numpy.random.default_rng([seed, k])`` alone, so
    a vehicle reproduces element ``k`` of any batch with the same seed. Horizontal magnitude
    uniform in ``params.bias_hor_mps2``, direction uniform; vertical magnitude uniform in
    ``params.bias_vert_mps2``, sign random. Zero for responses without bias.
    """
    k = np.asarray(keys, dtype=np.int64)
    out = np.zeros(k.shape + (3,))
    if not params.has_bias:
        return out
    flat = out.reshape(-1, 3)
    for i, key in enumerate(k.reshape(-1)):
        if key < 0:
            raise ValueError(f"draw_bias: keys must be >= 0, got {int(key)}")
        rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, int(key)])
        mag, ang, vmag, sign = rng.random(4)
        lo, hi = params.bias_hor_mps2
        m = lo + (hi - lo) * mag
        a = 2.0 * math.pi * ang
        vlo, vhi = params.bias_vert_mps2
        flat[i] = (m * math.cos(a), m * math.sin(a),
                   (vlo + (vhi - vlo) * vmag) * (1.0 if sign < 0.5 else -1.0))
    return out


def _lag_gain(params: ResponseParams, h: float) -> float:
    """Exact step gain of the first-order lag over ``h`` s (1 without a lag)."""
    return 1.0 if params.lag_s == 0.0 else -math.expm1(-h / params.lag_s)


class ResponseBatch:
    """The shaping state of a batch of vehicles, arrays of shape ``shape + (3,)`` ENU.

    ``seed``/``keys``: per-vehicle biases by :func:`draw_bias` (default keys: the flat index of
    each element); ``bias_enu``: explicit biases (m/s^2 ENU, broadcast to the batch) instead.
    """

    def __init__(
        self,
        params: ResponseParams,
        shape: tuple[int, ...] = (),
        seed: int = 0,
        keys: np.ndarray | None = None,
        bias_enu: np.ndarray | None = None,
    ) -> None:
        self.params = params
        self.shape = tuple(shape)
        n = int(np.prod(self.shape, dtype=np.int64))
        if bias_enu is not None:
            self.bias = np.broadcast_to(np.asarray(bias_enu, float), self.shape + (3,)).copy()
        else:
            k = np.arange(n).reshape(self.shape) if keys is None else np.broadcast_to(
                np.asarray(keys), self.shape)
            self.bias = draw_bias(params, seed, k)
        self.f = np.zeros(self.shape + (3,))
        """the shaped acceleration (lag/jerk state, without the bias), ENU m/s^2"""
        self._h = math.nan
        self._k = 1.0

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Zero the shaped acceleration (all elements, or where ``mask`` of ``shape`` is True)."""
        if mask is None:
            self.f[...] = 0.0
        else:
            self.f[np.asarray(mask, bool)] = 0.0

    def track(self, a_enu: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Set the shaped acceleration to ``a_enu`` (a command passed through unshaped, so that
        switching back to shaped commands is bumpless)."""
        a = np.broadcast_to(np.asarray(a_enu, float), self.f.shape)
        if mask is None:
            self.f[...] = a
        else:
            m = np.asarray(mask, bool)
            self.f[m] = a[m]

    def command(self, a_cmd_enu: np.ndarray, h: float) -> np.ndarray:
        """Advance one substep of ``h`` s under ``a_cmd_enu`` (..., 3) [m/s^2 ENU]; returns the
        acceleration the attitude/thrust loop must produce, ``f + bias`` (no drag)."""
        p = self.params
        a = np.array(np.broadcast_to(np.asarray(a_cmd_enu, float), self.f.shape))
        if p.passthrough:
            self.f[...] = a
            return a + self.bias
        lim = p.accel_hor_limit_mps2
        if math.isfinite(lim):
            hor = np.hypot(a[..., 0], a[..., 1])
            k = np.where(hor > lim, lim / np.maximum(hor, 1e-300), 1.0)
            a[..., 0] *= k
            a[..., 1] *= k
        np.clip(a[..., 2], -p.accel_max_down_mps2, p.accel_max_up_mps2, out=a[..., 2])
        if h != self._h:
            self._h, self._k = h, _lag_gain(p, h)
        d = self._k * (a - self.f)
        jh = p.jerk_max_hor_mps3 * h
        if math.isfinite(jh):
            n = np.hypot(d[..., 0], d[..., 1])
            k = np.where(n > jh, jh / np.maximum(n, 1e-300), 1.0)
            d[..., 0] *= k
            d[..., 1] *= k
        jv = p.jerk_max_vert_mps3 * h
        if math.isfinite(jv):
            np.clip(d[..., 2], -jv, jv, out=d[..., 2])
        self.f += d
        return self.f + self.bias

    def step(self, a_cmd_enu: np.ndarray, v_enu: np.ndarray, h: float) -> np.ndarray:
        """:meth:`command` minus the airframe drag ``drag_per_s * v_enu``: the realised kinematic
        acceleration [m/s^2 ENU] of a body without attitude dynamics at velocity ``v_enu``."""
        return self.command(a_cmd_enu, h) - self.params.drag_per_s * np.asarray(v_enu, float)


class ScalarResponse:
    """:class:`ResponseBatch` for one vehicle on plain floats (the emulator's hot path).

    ``bias_enu``: this vehicle's bias [m/s^2 ENU] (e.g. ``draw_bias(params, seed, key)``).
    """

    __slots__ = ("params", "drag_per_s", "bias", "fx", "fy", "fz", "_pass", "_lim", "_up",
                 "_down", "_jh", "_jv", "_h", "_k", "_hj", "_vj")

    def __init__(self, params: ResponseParams, bias_enu: Vec3 = (0.0, 0.0, 0.0)) -> None:
        self.params = params
        self.drag_per_s = params.drag_per_s
        self.bias = tuple(float(b) for b in bias_enu)
        self._pass = params.passthrough
        self._lim = params.accel_hor_limit_mps2
        self._up = params.accel_max_up_mps2
        self._down = -params.accel_max_down_mps2
        self._jh = params.jerk_max_hor_mps3
        self._jv = params.jerk_max_vert_mps3
        self._h = math.nan
        self._k = self._hj = self._vj = 1.0
        self.fx = self.fy = self.fz = 0.0

    def reset(self) -> None:
        """Zero the shaped acceleration (e.g. on the ground, disarmed)."""
        self.fx = self.fy = self.fz = 0.0

    def track(self, ax: float, ay: float, az: float) -> None:
        """Set the shaped acceleration to ``(ax, ay, az)`` [ENU m/s^2] (bumpless switch)."""
        self.fx, self.fy, self.fz = ax, ay, az

    def shape(self, ax: float, ay: float, az: float, h: float) -> Vec3:
        """:meth:`ResponseBatch.command` for one vehicle: ``f + bias`` [ENU m/s^2]."""
        bx, by, bz = self.bias
        if self._pass:
            self.fx, self.fy, self.fz = ax, ay, az
            return ax + bx, ay + by, az + bz
        hor = math.hypot(ax, ay)
        if hor > self._lim:
            k = self._lim / hor
            ax *= k
            ay *= k
        if az > self._up:
            az = self._up
        elif az < self._down:
            az = self._down
        if h != self._h:
            self._h, self._k = h, _lag_gain(self.params, h)
            self._hj, self._vj = self._jh * h, self._jv * h
        k = self._k
        dx = k * (ax - self.fx)
        dy = k * (ay - self.fy)
        dz = k * (az - self.fz)
        n = math.hypot(dx, dy)
        if n > self._hj:
            s = self._hj / n
            dx *= s
            dy *= s
        if dz > self._vj:
            dz = self._vj
        elif dz < -self._vj:
            dz = -self._vj
        self.fx += dx
        self.fy += dy
        self.fz += dz
        return self.fx + bx, self.fy + by, self.fz + bz


def _expm(m: np.ndarray) -> np.ndarray:
    """Matrix exponential of a small square matrix (scaling and squaring, Taylor order 18)."""
    norm = float(np.abs(m).sum(axis=1).max())
    s = max(0, math.ceil(math.log2(norm)) + 1) if norm > 0.5 else 0
    a = m / (2.0**s)
    out = np.eye(m.shape[0])
    term = np.eye(m.shape[0])
    for i in range(1, 19):
        term = term @ a / i
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


class PointMassBatch:
    """Point masses that move like the emulator's vehicle under accel-only commands.

    Per element: the response (:class:`ResponseBatch`), then on the horizontal components the
    emulator's attitude-tracking lag ``omega_n^2 / (s^2 + 2 zeta omega_n s + omega_n^2)``
    (the linearization of ``sim_bridge``'s rigid body, default 15 rad/s, zeta 1), then
    ``v' = a - drag v``, ``p' = v``; vertical without the attitude lag. Integrated exactly for
    the command held over each substep (zero-order hold, as the emulator's RK4 substeps).
    State: :attr:`p`, :attr:`v` (ENU m, m/s), shape ``shape + (3,)``; set by :meth:`reset`.
    """

    def __init__(
        self,
        params: ResponseParams,
        shape: tuple[int, ...] = (),
        seed: int = 0,
        keys: np.ndarray | None = None,
        bias_enu: np.ndarray | None = None,
        omega_n_radps: float = 15.0,
        zeta: float = 1.0,
    ) -> None:
        self.response = ResponseBatch(params, shape, seed, keys, bias_enu)
        self.params = params
        self.shape = self.response.shape
        self.omega_n = float(omega_n_radps)
        self.zeta = float(zeta)
        # per horizontal axis (p, v, y, y', u) and vertical (p, v, u): the input in the last
        # column, so one 2-D matrix product (BLAS) advances every vehicle and axis
        self._xh = np.zeros(self.shape + (2, 5))
        self._xv = np.zeros(self.shape + (3,))
        self._cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self._u = np.zeros(self.shape + (3,))

    def reset(
        self,
        p_enu: np.ndarray | None = None,
        v_enu: np.ndarray | None = None,
        mask: np.ndarray | None = None,
    ) -> None:
        """Put elements (all, or where ``mask`` is True) at ``p_enu`` with ``v_enu`` (default
        0), level (no realised acceleration), the response state cleared."""
        m = (slice(None),) if mask is None else np.asarray(mask, bool)
        p = np.zeros(self.shape + (3,)) if p_enu is None else np.broadcast_to(
            np.asarray(p_enu, float), self.shape + (3,))
        v = np.zeros(self.shape + (3,)) if v_enu is None else np.broadcast_to(
            np.asarray(v_enu, float), self.shape + (3,))
        xh = self._xh[m]
        xh[..., 0] = p[m][..., :2]
        xh[..., 1] = v[m][..., :2]
        xh[..., 2:] = 0.0
        self._xh[m] = xh
        self._xv[m] = np.stack((p[m][..., 2], v[m][..., 2], np.zeros_like(v[m][..., 2])), -1)
        self.response.reset(mask)

    def _matrices(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """Exact zero-order-hold transition over ``h`` s, as right factors (5, 4) and (3, 2)
        of the row states (p, v, y, y', u) and (p, v, u)."""
        got = self._cache.get(h)
        if got is not None:
            return got
        w, z, d = self.omega_n, self.zeta, self.params.drag_per_s
        ah = np.zeros((5, 5))
        ah[0, 1] = 1.0
        ah[1, 1], ah[1, 2] = -d, 1.0
        ah[2, 3] = 1.0
        ah[3, 2], ah[3, 3], ah[3, 4] = -w * w, -2.0 * z * w, w * w
        av = np.zeros((3, 3))
        av[0, 1] = 1.0
        av[1, 1], av[1, 2] = -d, 1.0
        got = (_expm(ah * h)[:4, :].T.copy(), _expm(av * h)[:2, :].T.copy())
        if len(self._cache) > 16:
            self._cache.clear()
        self._cache[h] = got
        return got

    def step(self, a_cmd_enu: np.ndarray, h: float) -> None:
        """Advance by ``h`` s (a substep, <= 4 ms recommended) under the command ``a_cmd_enu``
        (..., 3) [m/s^2 ENU], held over the substep."""
        u = self.response.command(a_cmd_enu, h)
        self._u = u
        mh, mv = self._matrices(h)
        xh, xv = self._xh, self._xv
        xh[..., 4] = u[..., :2]
        xh[..., :4] = (xh.reshape(-1, 5) @ mh).reshape(xh.shape[:-1] + (4,))
        xv[..., 2] = u[..., 2]
        xv[..., :2] = (xv.reshape(-1, 3) @ mv).reshape(xv.shape[:-1] + (2,))

    @property
    def p(self) -> np.ndarray:
        """Positions, ENU m, shape ``shape + (3,)`` (a new array)."""
        out = np.empty(self.shape + (3,))
        out[..., :2] = self._xh[..., 0]
        out[..., 2] = self._xv[..., 0]
        return out

    @property
    def v(self) -> np.ndarray:
        """Velocities, ENU m/s, shape ``shape + (3,)`` (a new array)."""
        out = np.empty(self.shape + (3,))
        out[..., :2] = self._xh[..., 1]
        out[..., 2] = self._xv[..., 1]
        return out

    @property
    def acceleration(self) -> np.ndarray:
        """Realised kinematic acceleration at the end of the last substep [m/s^2 ENU]."""
        a = np.empty(self.shape + (3,))
        a[..., :2] = self._xh[..., 2]
        a[..., 2] = self._u[..., 2]
        return a - self.params.drag_per_s * self.v
