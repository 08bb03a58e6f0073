"""Flight-model simulation: the deployed loop, vectorised over runs (numpy, ENU m, s).

What ``companion run`` flies, per agent and per control step of 1 / ``rate_hz`` seconds:
its estimate of its own state (the vehicle's estimate-error model), the others' states as it
last received them (published one control step earlier: the neighbour delay), the law
evaluated from that view (:func:`companion.formation.law.view_control_parts`, equal to the
companion's :func:`agent_control` row by row), the flown command
(:func:`companion.control.command.flight_command`, the same function the companion calls),
the braking-distance safety filter, held for the whole step (zero-order hold), realised by
the vehicle response model (:mod:`flightmodel.response`: the autopilot's lag, limits, drag and
biases, and the attitude-tracking lag of the emulator's linearization) at ``physics_hz``.

Every figure is computed on the TRUTH (margins, collisions) and on the ESTIMATES the
companions see (convergence, as the companion and the SITL report judge it).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from companion.control.command import (
    CommandState,
    FlightParams,
    anchor_accel,
    formation_command,
    observer_step,
    sent,
)
from companion.formation.law import _batch_table, view_control_parts
from companion.formation.safety import (
    DEFAULT_SAFETY,
    SafetyParams,
    filter_command,
    pair_constraints,
)
from companion.formation.spec import FormationSpec, Gains
from companion.formation.volume import cross
from flightmodel.estimate import EstimateBatch, EstimateParams
from flightmodel.response import PointMassBatch, ResponseParams


@dataclass(frozen=True)
class FlightSimConfig:
    """How the flown loop is simulated (see the module docstring)."""

    rate_hz: float = 50.0
    duration_s: float = 60.0
    physics_hz: float = 250.0
    delay_steps: int = 1
    """control steps between an agent's publication and its use by the others (>= 0)"""
    record_every: int = 5
    """record the (decimated) trajectory every this many control steps"""


@dataclass
class FlightResult:
    """Outcome of :func:`simulate_flight`, arrays over runs (R,) unless stated."""

    t_s: np.ndarray  # (T,) record times
    q_true_m: np.ndarray  # (R, T, N, 3)
    q_est_m: np.ndarray  # (R, T, N, 3)
    u_mps2: np.ndarray  # (R, T, N, 3)
    dist_err_est_m: np.ndarray  # (R, T) max |r - d| over edges (estimates)
    dist_err_true_m: np.ndarray  # (R, T) (truth)
    vol_err_est: np.ndarray  # (R, T) max relative volume error (estimates), sign wrong = 1+
    vol_sign_ok_true: np.ndarray  # (R, T) every volume sign right (truth)
    min_margin_true_m: np.ndarray  # (R,) smallest pair margin r - c over the whole run (truth)
    min_alt_true_m: np.ndarray  # (R,) lowest altitude of any agent (truth)
    converged: np.ndarray  # (R,) bool
    convergence_time_s: np.ndarray  # (R,) NaN if not converged
    final_dist_err_true_m: np.ndarray  # (R,)
    final_dist_err_est_m: np.ndarray  # (R,)
    final_speed_rms_mps: np.ndarray  # (R,) RMS true speed over the last 10 s
    limit_cycle: np.ndarray  # (R,) bool: error oscillation amplitude in the last 10 s large
    extras: dict = field(default_factory=dict)


def _edge_err(q: np.ndarray, spec: FormationSpec) -> np.ndarray:
    t = _batch_table(spec)
    if not len(t.ei):
        return np.zeros(q.shape[:-2])
    r = np.linalg.norm(q[..., t.ej, :] - q[..., t.ei, :], axis=-1)
    return np.abs(r - t.ed)


def _volumes(q: np.ndarray, spec: FormationSpec) -> np.ndarray:
    t = _batch_table(spec)
    if not len(t.tup):
        return np.zeros(q.shape[:-2] + (0,))
    qa, qb, qc, qm = (q[..., t.tup[:, v], :] for v in range(4))
    return np.einsum("...k,...k->...", qb - qa, cross(qc - qa, qm - qa)) / 6.0


def simulate_flight(
    spec: FormationSpec,
    gains: Gains,
    params: FlightParams,
    q0_m: np.ndarray,
    anchor_m: np.ndarray,
    response: ResponseParams,
    estimate: EstimateParams,
    cfg: FlightSimConfig = FlightSimConfig(),
    *,
    seed: int = 0,
    safety: SafetyParams = DEFAULT_SAFETY,
    distance_tol_m: np.ndarray | None = None,
    volume_tol: float = 0.02,
    floor_m: float = -np.inf,
    on_step: Callable[[int], None] | None = None,
) -> FlightResult:
    """Simulate the flown loop from hover at ``q0_m`` (R, N, 3) (ENU m, zero velocity).

    ``gains``: the law's gains as the companion evaluates them (already normalised for
    ``law = "flight"``); ``anchor_m`` (3,): the anchor point c*. ``distance_tol_m`` (E,): the
    tolerance of each edge (default 1 % of d_ij); ``volume_tol``: relative volume tolerance.
    Convergence: every edge and volume within tolerance on the companions' estimates from a
    record time to the end. ``seed`` seeds the vehicles' biases and estimate errors.
    """
    q0 = np.asarray(q0_m, dtype=float)
    R, N, _ = q0.shape
    t = _batch_table(spec)
    dt = 1.0 / cfg.rate_hz
    sub = max(1, int(round(cfg.physics_hz / cfg.rate_hz)))
    steps = int(round(cfg.duration_s * cfg.rate_hz))
    rng = np.random.default_rng(seed)
    veh = PointMassBatch(response, (R, N), seed=int(rng.integers(2**31)))
    veh.reset(q0)
    est = EstimateBatch(estimate, (R, N), seed=int(rng.integers(2**31)))
    cs = CommandState.zeros((R, N))
    c = np.asarray(spec.collision_distance_m, float)
    c_self = c.copy()
    c_self[np.eye(N, dtype=bool)] = np.nan
    sign = np.where(np.arange(N)[None, :] > np.arange(N)[:, None], 1.0, -1.0)
    amax = params.max_accel_mps2
    anchor = np.asarray(anchor_m, float)
    dtol = (0.01 * t.ed) if distance_tol_m is None else np.asarray(distance_tol_m, float)
    a_star = np.asarray(t.alpha, float)
    iu, ju = np.triu_indices(N, 1)
    c_pairs = c[iu, ju]

    qe, ve = est.step(veh.p, veh.v, dt)
    hist_q = [qe.copy() for _ in range(cfg.delay_steps + 1)]
    hist_v = [ve.copy() for _ in range(cfg.delay_steps + 1)]
    rec_t, rec_qt, rec_qe, rec_u = [], [], [], []
    bad_d, derr_e, derr_t, verr_e, vsign_t = [], [], [], [], []
    min_margin = np.full(R, np.inf)
    min_alt = np.full(R, np.inf)
    eye = np.eye(N, dtype=bool)[None, :, :, None]
    for k in range(steps + 1):
        qe, ve = est.step(veh.p, veh.v, dt) if k else (qe, ve)
        qs, vs = hist_q[-1 - cfg.delay_steps], hist_v[-1 - cfg.delay_steps]
        # each agent: own estimate for itself, delayed states of the others
        if params.flight:
            v_own, bias = observer_step(cs, qe, ve, dt, params)
        else:
            v_own, bias = ve, 0.0
        rep, res = view_control_parts(spec, gains, qe, qs, v_own, vs)
        if params.flight and params.anchor == "centroid":
            seen = (qs.sum(axis=1, keepdims=True) - qs + qe) / N  # (R, N, 3) per agent
            anc = anchor_accel(seen, anchor, params.k_anchor)
        else:
            anc = None
        u = formation_command(rep, res, v_own, bias, anc, params)
        # what every agent publishes: its estimate and its observed velocity
        hist_q.append(qe.copy())
        hist_v.append(np.array(v_own, dtype=float))
        hist_q.pop(0)
        hist_v.pop(0)
        # safety filter on each agent's view
        x = np.where(eye, 0.0, qs[:, None, :, :] - qe[:, :, None, :])
        w = np.where(eye, 0.0, vs[:, None, :, :] - np.asarray(v_own)[:, :, None, :])
        nrm, bnd = pair_constraints(x, w, np.broadcast_to(c_self, (R, N, N)), amax, safety,
                                    sign)
        u = filter_command(u, nrm, bnd, amax, safety)
        sent(cs, u)
        if k % cfg.record_every == 0 or k == steps:
            de = _edge_err(qe, spec)
            dtr = _edge_err(veh.p, spec)
            ve_ = _volumes(qe, spec)
            vt_ = _volumes(veh.p, spec)
            rec_t.append(k * dt)
            rec_qt.append(veh.p.copy())
            rec_qe.append(qe.copy())
            rec_u.append(u.copy())
            bad_d.append((de > dtol).any(axis=-1))
            derr_e.append(de.max(axis=-1, initial=0.0))
            derr_t.append(dtr.max(axis=-1, initial=0.0))
            rel_v = np.abs(ve_ - a_star) / np.maximum(np.abs(a_star), 1e-12)
            ok_v = (rel_v <= volume_tol) & (np.sign(ve_) == np.sign(a_star))
            verr_e.append(~ok_v.all(axis=-1))
            vsign_t.append((np.sign(vt_) == np.sign(a_star)).all(axis=-1))
        if k == steps:
            break
        h = dt / sub
        for _ in range(sub):
            veh.step(u, h)
            d = np.linalg.norm(veh.p[:, ju, :] - veh.p[:, iu, :], axis=-1) - c_pairs
            np.minimum(min_margin, d.min(axis=-1, initial=np.inf), out=min_margin)
            np.minimum(min_alt, veh.p[..., 2].min(axis=-1), out=min_alt)
        if on_step is not None:
            on_step(k)

    t_rec = np.asarray(rec_t)
    bad = np.stack(bad_d, axis=1) | np.stack(verr_e, axis=1)  # (R, T) out of tolerance
    derr_true = np.stack(derr_t, axis=1)
    derr_est = np.stack(derr_e, axis=1)
    # converged from the first record after which nothing is bad
    T = len(t_rec)
    last_bad = np.where(bad.any(axis=1), T - 1 - np.argmax(bad[:, ::-1], axis=1), -1)
    converged = last_bad < T - 1
    conv_t = np.where(converged, t_rec[np.minimum(last_bad + 1, T - 1)], np.nan)
    q_true = np.stack(rec_qt, axis=1)
    tail = t_rec >= t_rec[-1] - 10.0
    if len(t_rec) > 1:
        v_rec = np.diff(q_true, axis=1) / np.diff(t_rec)[None, :, None, None]
        speed = np.linalg.norm(v_rec[:, tail[1:]], axis=-1)
        speed_rms = np.sqrt((speed**2).mean(axis=(1, 2)))
    else:
        speed_rms = np.zeros(R)
    err_tail = derr_true[:, tail]
    amp = err_tail.max(axis=1) - err_tail.min(axis=1)
    limit_cycle = amp > np.maximum(0.1, 0.05 * float(np.median(t.ed)) if len(t.ed) else 0.1)
    return FlightResult(
        t_s=t_rec,
        q_true_m=q_true,
        q_est_m=np.stack(rec_qe, axis=1),
        u_mps2=np.stack(rec_u, axis=1),
        dist_err_est_m=derr_est,
        dist_err_true_m=derr_true,
        vol_err_est=np.stack(verr_e, axis=1),
        vol_sign_ok_true=np.stack(vsign_t, axis=1),
        min_margin_true_m=min_margin,
        min_alt_true_m=min_alt,
        converged=converged,
        convergence_time_s=conv_t,
        final_dist_err_true_m=derr_true[:, -1],
        final_dist_err_est_m=derr_est[:, -1],
        final_speed_rms_mps=speed_rms,
        limit_cycle=limit_cycle & ~converged | (amp > 0.5),
    )
