"""What an autopilot's state estimator (an EKF on GPS) gives a companion: truth + error.

Pure numpy, no clock, no I/O. Vectorised over any batch shape: positions and velocities are
arrays ``(..., 3)`` in ENU (x east, y north, z up), metres and m/s. The emulator runs one
vehicle (shape ``()``); the companion's flight-model simulator runs ``(runs, agents)``.

Why this model
--------------
Measured on real PX4 SIH (EKF2) and ArduCopter SITL (EKF3) against ground truth
(``REAL_SITL.md`` §1): the velocity error is not white (it wanders for about a second, and in
HOLD the estimated velocity wanders 0.1-0.3 m/s); the position error stays bounded (GPS anchors
it: std 0.1-0.25 m) but is *not* the integral of the velocity error: the estimated position
drifts from the integral of the estimated velocity by 0.1-0.25 m/s (PX4) or 2-3 cm/s
(ArduCopter). White noise alone would give none of that, and an unanchored random walk would
grow without bound. The smallest model with those three properties, per axis, is:

* velocity error ``x_v``: first-order Gauss-Markov, stationary std ``sigma_v`` [m/s],
  correlation time ``tau_v`` [s]: ``dx_v = -x_v / tau_v dt + sqrt(2 sigma_v^2 / tau_v) dW``;
* position error ``x_p``: the integral of that velocity error, pulled back to GPS with the
  time constant ``tau_a`` [s]: ``dx_p = (x_v - x_p / tau_a) dt``. So the position error is
  bounded (stationary std ``sigma_v tau_a sqrt(tau_v / (tau_v + tau_a))``) and the estimate is
  inconsistent by ``d(x_p)/dt - x_v = -x_p / tau_a``: position drifts from the integral of
  velocity at about ``std(x_p) / tau_a`` m/s, as measured;
* plus white sample noise (each output sample independent, of std ``vel_white`` /
  ``pos_white``), the GPS/EKF-update jitter, and on the vertical axis a constant offset per
  vehicle of magnitude uniform in ``vert_bias_m`` (baro/GPS height offset), of the sign
  ``vert_bias_sign`` for every vehicle of a model (SITL vehicles share one sensor model), or
  of random sign per vehicle when that is 0.

The continuous model is discretised exactly (``scipy.linalg.expm``, Van Loan's method for the
noise covariance), and the state starts from its stationary distribution (an EKF that has
converged before the vehicle reports healthy), so the statistics do not depend on the step
``dt_s`` nor on the run length. Returned errors: ``e_v = x_v + white_v``,
``e_p = x_p + bias + white_p``.

The figures each named model reproduces (computed from the constants, checked over long seeded
runs by ``tests/test_flightmodel_estimate.py``) are in :data:`MODELS`'s docstrings and in
:func:`expected_figures`. "Drift" is :func:`drift_rate_mps`: ``(p_est(t + W) - p_est(t) -
int_t^{t+W} v_est dt) / W`` over consecutive windows ``W = 1 s``, RMS per axis.

Reproducibility
---------------
Noise is a pure function of (element key, step number): a counter-based generator (SplitMix64
hashes, Box-Muller), so element ``e`` of a batch gets the same numbers whatever the batch shape.
numpy's generators cannot give one independent stream per element in a single vectorised call,
hence this small hash. ``seed`` gives element ``e`` (flat index) the key
``derive_seed(seed, e)``; ``keys=`` gives the keys explicitly. A vehicle with
``keys=derive_seed(seed, k)`` (shape ``()``) therefore reproduces element ``k`` of a batch of
shape ``(n,)`` seeded with ``seed``, step for step, if both use the same ``dt_s`` sequence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.special

ESTIMATES = ("auto", "none", "px4_ekf2", "ardupilot_ekf3")
"""Names accepted by :func:`estimate_params` (``auto``: by response and autopilot flavour)."""

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class EstimateParams:
    """Constants of the estimate-error model (see the module docstring). ENU per-axis tuples."""

    name: str
    vel_sigma_mps: Vec3 = (0.0, 0.0, 0.0)
    """stationary std of the Gauss-Markov velocity error x_v [m/s], (east, north, up)"""
    vel_tau_s: float = 1.0
    """correlation time of the velocity error [s]"""
    anchor_tau_s: float = 1.0
    """time constant with which GPS pulls the position error x_p back [s]"""
    vel_white_mps: Vec3 = (0.0, 0.0, 0.0)
    """std of the white (per output sample) velocity noise [m/s]"""
    pos_white_m: Vec3 = (0.0, 0.0, 0.0)
    """std of the white (per output sample) position noise [m]"""
    vert_bias_m: tuple[float, float] = (0.0, 0.0)
    vert_bias_sign: float = 0.0
    """sign of the vertical offset: +1 / -1 = that sign for every vehicle (a SITL's vehicles
    share one airframe and sensor model, so their height offsets agree in sign; REAL_SITL.md
    reports one 0.2-0.4 m range), 0 = random per vehicle (independent real sensors)"""
    """range of |vertical position offset| [m]: per vehicle, uniform, random sign"""

    @property
    def enabled(self) -> bool:
        """False for the perfect estimate (every constant zero)."""
        return any(
            v > 0.0
            for v in (*self.vel_sigma_mps, *self.vel_white_mps, *self.pos_white_m,
                      *self.vert_bias_m)
        )


NONE = EstimateParams("none")
"""Perfect estimate: what the emulator reports is the truth."""

PX4_EKF2 = EstimateParams(
    "px4_ekf2",
    vel_sigma_mps=(0.336, 0.178, 0.115),
    vel_tau_s=0.9,
    anchor_tau_s=1.0,
    vel_white_mps=(0.05, 0.05, 0.05),
    pos_white_m=(0.03, 0.03, 0.03),
    vert_bias_m=(0.2, 0.4),
    vert_bias_sign=1.0,
)
"""PX4 EKF2 on SIH. Velocity error RMS 0.34 / 0.185 / 0.125 m/s (E/N/U; measured 0.32-0.36,
0.15-0.22, 0.09-0.16), position error std 0.233 / 0.126 / 0.087 m (measured 0.22-0.24,
0.11-0.15 E/N), vertical offset 0.2-0.4 m, position-vs-integrated-velocity drift 0.23 / 0.13
m/s (1 s windows; measured 0.1-0.25). tau_v = 0.9 s and tau_a = 1 s: with the measured velocity and
position figures, std(x_p) / std(x_v) = tau_a sqrt(tau_v / (tau_v + tau_a)) = 0.69 fixes
tau_a sqrt(...) and the measured drift std(x_p) / tau_a fixes tau_a near 1 s."""

ARDUPILOT_EKF3 = EstimateParams(
    "ardupilot_ekf3",
    vel_sigma_mps=(0.025, 0.025, 0.02),
    vel_tau_s=2.0,
    anchor_tau_s=1.0,
    vel_white_mps=(0.005, 0.005, 0.005),
    pos_white_m=(0.005, 0.005, 0.005),
    vert_bias_m=(0.02, 0.08),
    vert_bias_sign=1.0,
)
"""ArduCopter EKF3 (SITL GPS). Small errors: velocity error RMS 2.5 cm/s horizontally, position
error std 2.1 cm (the formation's edges settle at 2-5 cm), position-vs-integrated-velocity drift
2.1 cm/s per horizontal axis, 3.0 cm/s as a horizontal norm (measured: 2-3 cm/s
horizontally). The vertical figures were not measured; 2 cm/s and a 2-8 cm offset are chosen
in proportion."""

MODELS: dict[str, EstimateParams] = {p.name: p for p in (NONE, PX4_EKF2, ARDUPILOT_EKF3)}
"""The named models (``none``, ``px4_ekf2``, ``ardupilot_ekf3``)."""

_FLAVOUR_MODEL = {"px4": "px4_ekf2", "ardupilot": "ardupilot_ekf3"}


def estimate_params(name: str, autopilot: str = "px4", response: str = "ideal") -> EstimateParams:
    """The model called ``name``; ``auto`` = ``none`` for the ``ideal`` response, else the
    ``autopilot`` flavour's EKF (px4 -> ``px4_ekf2``, ardupilot -> ``ardupilot_ekf3``): every
    response other than ``ideal`` stands for a real vehicle. ValueError on an unknown name."""
    if name == "auto":
        if response == "ideal":
            return NONE
        if autopilot not in _FLAVOUR_MODEL:
            raise ValueError(f"autopilot: unknown {autopilot!r}; use px4 or ardupilot")
        return MODELS[_FLAVOUR_MODEL[autopilot]]
    if name not in MODELS:
        raise ValueError(f"estimate: unknown {name!r}; use one of {', '.join(ESTIMATES)}")
    return MODELS[name]


# ------------------------------------------------------------------ counter-based noise

_U64 = np.uint64
_GOLDEN = _U64(0x9E3779B97F4A7C15)
_INIT_COUNTER = 1 << 62  # counters of the initial draws (steps count from 0 upwards)
_HASHES_PER_STEP = 6  # 6 x 64 bits -> 12 normals: 4 per axis (x_v, x_p, white v, white p)
_BLOCK_MAX_STEPS = 50  # steps of noise drawn at once (1 s at 50 Hz) ...
_BLOCK_VALUES = 2048  # ... while (steps x batch elements) stays below this


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64 finaliser on a uint64 array (wrapping arithmetic)."""
    z = x + _GOLDEN
    z = (z ^ (z >> _U64(30))) * _U64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> _U64(27))) * _U64(0x94D049BB133111EB)
    return z ^ (z >> _U64(31))


def derive_seed(seed: int, index: int | np.ndarray) -> np.ndarray:
    """Element key(s) for element ``index`` (int or int array) of a run seeded ``seed``
    (uint64 array of ``index``'s shape)."""
    idx = np.atleast_1d(np.asarray(index, dtype=np.int64)).astype(np.uint64)
    s = np.full(idx.shape, int(seed) & 0xFFFFFFFFFFFFFFFF, dtype=np.uint64)
    out = _splitmix64(_splitmix64(s) ^ (idx * _GOLDEN + _U64(1)))
    return out.reshape(np.shape(index))


def _normals_block(keys: np.ndarray, counter: int, steps: int, count: int) -> np.ndarray:
    """``count`` (even, <= 16) standard normals per key for each of the counters
    ``counter .. counter + steps - 1``: shape (steps, *keys.shape, count). The numbers of one
    (key, counter) do not depend on ``steps`` nor on the other keys."""
    nh = count // 2
    ctr = ((np.arange(steps, dtype=np.uint64)[:, None] + _U64(counter)) * _U64(8)
           + np.arange(nh, dtype=np.uint64)[None, :])  # (steps, nh)
    h = _splitmix64(keys.reshape(1, -1, 1) ^ _splitmix64(ctr)[:, None, :])  # (steps, n, nh)
    u1 = ((h >> _U64(32)).astype(np.float64) + 0.5) * (1.0 / 4294967296.0)
    # the angle in float32: numpy's float32 cos/sin are vectorised (about 15x faster than
    # float64 here) and 1e-7 is plenty for noise
    ang = ((h & _U64(0xFFFFFFFF)).astype(np.float32) + np.float32(0.5)) * np.float32(
        2.0 * math.pi / 4294967296.0)
    r = np.sqrt(-2.0 * np.log(u1))
    out = np.empty((*h.shape[:2], count))
    np.multiply(r, np.cos(ang), out=out[..., :nh])
    np.multiply(r, np.sin(ang), out=out[..., nh:])
    return out.reshape(steps, *keys.shape, count)


def _normals(keys: np.ndarray, counter: int, count: int) -> np.ndarray:
    """``count`` (even) standard normals per key for ``counter``: shape keys.shape + (count,)."""
    return _normals_block(keys, counter, 1, count)[0]


# ------------------------------------------------------------------ discretisation


def _continuous(p: EstimateParams) -> np.ndarray:
    """A of the unit-variance 2-state model [x_v, x_p]."""
    return np.array([[-1.0 / p.vel_tau_s, 0.0], [1.0, -1.0 / p.anchor_tau_s]])


def _unit_q(p: EstimateParams) -> np.ndarray:
    """Continuous noise intensity for sigma_v = 1: only x_v is driven, 2 / tau_v."""
    return np.array([[2.0 / p.vel_tau_s, 0.0], [0.0, 0.0]])


def stationary_cov(p: EstimateParams) -> np.ndarray:
    """Stationary covariance of [x_v, x_p] for sigma_v = 1 (2, 2): scale by sigma_v^2."""
    a = _continuous(p)
    return scipy.linalg.solve_continuous_lyapunov(a, -_unit_q(p))


def discrete(p: EstimateParams, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(Phi, L) of one step of ``dt_s`` s for sigma_v = 1: x' = Phi x + L n, n ~ N(0, I2)
    (Van Loan: exact transition and noise covariance Q = L L^T)."""
    a = _continuous(p)
    m = np.zeros((4, 4))
    m[:2, :2] = -a
    m[:2, 2:] = _unit_q(p)
    m[2:, 2:] = a.T
    e = scipy.linalg.expm(m * dt_s)
    phi = e[2:, 2:].T
    q = phi @ e[:2, 2:]
    q = 0.5 * (q + q.T)
    return phi, _chol2(q)


def _chol2(q: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor of a 2x2 PSD matrix, tolerant of a (numerically) singular one."""
    l00 = math.sqrt(max(q[0, 0], 0.0))
    l10 = q[1, 0] / l00 if l00 > 0.0 else 0.0
    l11 = math.sqrt(max(q[1, 1] - l10 * l10, 0.0))
    return np.array([[l00, 0.0], [l10, l11]])


def expected_figures(p: EstimateParams) -> dict[str, np.ndarray]:
    """Stationary figures implied by ``p`` (ENU per axis): ``vel_rms_mps`` (RMS of e_v),
    ``pos_std_m`` (std of e_p, bias excluded) and ``drift_inst_mps`` (RMS of the instantaneous
    inconsistency x_p / tau_a; the 1 s-window drift of :func:`drift_rate_mps` averages it a
    little and adds the white position noise, sqrt(2) pos_white / W)."""
    sv = np.asarray(p.vel_sigma_mps, dtype=float)
    cov = stationary_cov(p)
    xp_std = sv * math.sqrt(cov[1, 1])
    return {
        "vel_rms_mps": np.hypot(sv, np.asarray(p.vel_white_mps)),
        "pos_std_m": np.hypot(xp_std, np.asarray(p.pos_white_m)),
        "drift_inst_mps": xp_std / p.anchor_tau_s,
    }


def relative_position_sigma_m(p: EstimateParams) -> float:
    """1-sigma error (m) of the relative position of two vehicles with independent estimates
    of model ``p``: sqrt 2 x the worst horizontal position std (0 for a perfect estimate)."""
    if not p.enabled:
        return 0.0
    return float(math.sqrt(2.0) * np.max(expected_figures(p)["pos_std_m"][:2]))


# ------------------------------------------------------------------ the batch


class EstimateBatch:
    """Estimate errors of a batch of vehicles of shape ``shape`` (one per element).

    ``seed``: element ``e`` of the flattened batch gets the key ``derive_seed(seed, e)``;
    ``keys`` (integers broadcastable to ``shape``, e.g. from :func:`derive_seed`) gives the keys
    explicitly instead. Call :meth:`step` (truth in, estimate out) or :meth:`advance` then read
    :attr:`pos_err_m` / :attr:`vel_err_mps`.
    """

    def __init__(self, params: EstimateParams, shape: tuple[int, ...] = (), seed: int = 0,
                 keys: np.ndarray | int | None = None) -> None:
        self.params = params
        self.shape = tuple(int(n) for n in shape)
        if keys is not None:
            keys = np.broadcast_to(np.asarray(keys).astype(np.uint64), self.shape).copy()
        else:
            n = int(np.prod(self.shape, dtype=np.int64))
            keys = derive_seed(int(seed), np.arange(n)).reshape(self.shape)
        self.keys = keys
        self.steps = 0
        # noise is drawn for several steps at once (same numbers as one by one: counter-based),
        # which makes small batches (one emulated vehicle) several times cheaper
        self._block_steps = max(1, min(_BLOCK_MAX_STEPS, _BLOCK_VALUES // max(1, keys.size)))
        self._block: np.ndarray | None = None
        self._block_start = 0
        self._cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        full = (*self.shape, 3)
        self.pos_err_m = np.zeros(full)
        """current position error e_p (..., 3) ENU m"""
        self.vel_err_mps = np.zeros(full)
        """current velocity error e_v (..., 3) ENU m/s"""
        self._xv = np.zeros(full)
        self._xp = np.zeros(full)
        self._bias = np.zeros(full)
        self._sv = np.asarray(params.vel_sigma_mps, dtype=float)
        self._wv = np.asarray(params.vel_white_mps, dtype=float)
        self._wp = np.asarray(params.pos_white_m, dtype=float)
        if not params.enabled:
            return
        n0 = _normals(keys, _INIT_COUNTER, 8)  # 2 per axis (state) + 2 (bias)
        lc = _chol2(stationary_cov(params))
        z1, z2 = n0[..., 0:3], n0[..., 3:6]
        self._xv = self._sv * (lc[0, 0] * z1)
        self._xp = self._sv * (lc[1, 0] * z1 + lc[1, 1] * z2)
        lo, hi = params.vert_bias_m
        u = scipy.special.ndtr(n0[..., 6])  # uniform in (0, 1)
        sign = np.where(n0[..., 7] >= 0.0, 1.0, -1.0)
        if params.vert_bias_sign != 0.0:
            sign = np.full(sign.shape, math.copysign(1.0, params.vert_bias_sign))
        self._bias[..., 2] = sign * (lo + (hi - lo) * u)
        self._output(_normals(keys, _INIT_COUNTER + 1, 6))

    def _output(self, n: np.ndarray) -> None:
        self.vel_err_mps = self._xv + self._wv * n[..., 0:3]
        self.pos_err_m = self._xp + self._bias + self._wp * n[..., 3:6]

    def _discrete(self, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        got = self._cache.get(dt_s)
        if got is None:
            got = discrete(self.params, dt_s)
            if len(self._cache) > 64:
                self._cache.clear()
            self._cache[dt_s] = got
        return got

    def advance(self, dt_s: float) -> None:
        """Advance the error processes by ``dt_s`` s (> 0) and draw new white samples."""
        if not self.params.enabled:
            return
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
        phi, lq = self._discrete(float(dt_s))
        k = self.steps - self._block_start
        if self._block is None or k >= len(self._block):
            self._block = _normals_block(self.keys, self.steps, self._block_steps,
                                         2 * _HASHES_PER_STEP)
            self._block_start, k = self.steps, 0
        n = self._block[k]
        self.steps += 1
        n1, n2 = n[..., 0:3], n[..., 3:6]
        xv, xp, sv = self._xv, self._xp, self._sv
        self._xv = phi[0, 0] * xv + phi[0, 1] * xp + sv * (lq[0, 0] * n1)
        self._xp = phi[1, 0] * xv + phi[1, 1] * xp + sv * (lq[1, 0] * n1 + lq[1, 1] * n2)
        self._output(n[..., 6:12])

    def step(self, true_pos_enu: np.ndarray, true_vel_enu: np.ndarray,
             dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Advance by ``dt_s`` s and return (estimated position ENU m, estimated velocity ENU
        m/s) for the true ones (arrays ``shape + (3,)``)."""
        self.advance(dt_s)
        return (np.asarray(true_pos_enu, dtype=float) + self.pos_err_m,
                np.asarray(true_vel_enu, dtype=float) + self.vel_err_mps)


# ------------------------------------------------------------------ figures


def drift_rate_mps(est_pos: np.ndarray, est_vel: np.ndarray, dt_s: float,
                   window_s: float = 1.0) -> np.ndarray:
    """RMS over consecutive windows of ``(p(t+W) - p(t) - int v dt) / W`` [m/s] per axis:
    how fast the estimated position drifts from the integral of the estimated velocity.
    ``est_pos``, ``est_vel``: (T, ..., 3) sampled every ``dt_s`` s (trapezoidal integral)."""
    p = np.asarray(est_pos, dtype=float)
    v = np.asarray(est_vel, dtype=float)
    k = max(1, int(round(window_s / dt_s)))
    integ = np.concatenate([np.zeros_like(v[:1]),
                            np.cumsum(0.5 * (v[1:] + v[:-1]) * dt_s, axis=0)])
    idx = np.arange(0, len(p) - k, k)
    d = (p[idx + k] - p[idx] - (integ[idx + k] - integ[idx])) / (k * dt_s)
    return np.sqrt(np.mean(d * d, axis=tuple(range(d.ndim - 1))))
