"""Flight-model simulation: the deployed loop, vectorised over runs (numpy, ENU m, s).

What ``companion run`` flies in its formation phase, per agent and control step of
1 / ``rate_hz`` seconds, with the same functions:

1. its estimate of its own state: the vehicle's estimate-error model
   (:mod:`flightmodel.estimate`, the emulator's own definition);
2. :func:`companion.control.command.observer_step` on that estimate;
3. the others' states as it last received them: what they published (their estimate and
   observed velocity) ``delay_steps`` control steps earlier (the neighbour delay);
4. the law from that view, the anchor, the flown command:
   :func:`companion.control.command.view_formation_command` (the companion's step calls it);
5. the braking-distance safety filter from each agent's view
   (:func:`companion.formation.safety.safe_commands_view`, floor and ceiling included);
6. the command held for the whole step (zero-order hold) and realised by the vehicle model
   (:class:`flightmodel.response.PointMassBatch`: the autopilot's lag, limits, drag and
   biases, and the emulator's attitude-tracking lag), integrated at ``physics_hz``.

It starts where ``companion run`` starts its formation phase: every agent hovering at its
start point, the observer warm (``warmup_s`` of READY hover with the go-to-start point PD).
Every figure is computed on the TRUTH (margins, collisions, altitude) and on the ESTIMATES the
companions see (convergence, judged with :mod:`companion.convergence`, the companion's and
the SITL report's criterion).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from companion.control.command import (
    CommandState,
    FlightParams,
    observer_step,
    sent,
    view_formation_command,
)
from companion.convergence import ConvergenceRule, converged_series, volume_gradient_m2
from companion.formation.law import _batch_table
from companion.formation.safety import DEFAULT_SAFETY, SafetyParams, safe_commands_view
from companion.formation.spec import FormationSpec, Gains
from companion.formation.volume import cross
from companion.guidance import point_pd_accel
from flightmodel.estimate import EstimateBatch, EstimateParams, derive_seed
from flightmodel.response import PointMassBatch, ResponseParams


@dataclass(frozen=True)
class FlightSimConfig:
    """How the flown loop is simulated (see the module docstring)."""

    rate_hz: float = 50.0
    duration_s: float = 60.0
    physics_hz: float = 250.0
    delay_steps: int = 1
    """control steps between an agent's publication and its use by the others (>= 0)"""
    record_hz: float = 10.0
    """rate of the recorded error series (and of the convergence judgement)"""
    keep_runs: int = 1
    """runs whose full trajectory (true and estimated positions, commands) is kept"""
    warmup_s: float = 3.0
    """hover at the starts before the formation phase, as ``companion run`` waits at its start
    point (READY) with the same point PD (:func:`companion.guidance.point_pd_accel`) and the
    observer running: the formation phase then begins with a warm bias estimate"""
    max_speed_mps: float = 3.0
    """the point PD's speed limit during the warm-up (the mission's limits.max_speed_mps)"""


@dataclass
class FlightResult:
    """Outcome of :func:`simulate_flight`: arrays over runs (R,) unless stated."""

    t_s: np.ndarray  # (T,) record times, s from the start of the formation phase
    dist_err_est_m: np.ndarray  # (R, T) max |r - d| over the edges, on the estimates
    dist_err_true_m: np.ndarray  # (R, T) the same on the truth
    converged_series: np.ndarray  # (R, T) the convergence criterion's state (estimates)
    min_margin_true_m: np.ndarray  # (R,) smallest pair margin r - c_ij over the run (truth)
    min_alt_true_m: np.ndarray  # (R,) lowest altitude of any agent (truth)
    converged: np.ndarray  # (R,) bool: converged at the end
    convergence_time_s: np.ndarray  # (R,) from when it stayed converged; NaN if not
    wrong_orientation: np.ndarray  # (R,) bool: some volume sign wrong at the end (truth)
    final_dist_err_true_m: np.ndarray  # (R,)
    final_dist_err_est_m: np.ndarray  # (R,)
    final_vol_err_true_m3: np.ndarray  # (R,) max |alpha - alpha*| at the end (truth)
    final_speed_rms_mps: np.ndarray  # (R,) RMS true speed over the last 10 s
    tail_amplitude_m: np.ndarray  # (R,) peak-to-peak of the true error over the last 10 s
    q_true_m: np.ndarray  # (K, T, N, 3) trajectories of the first K runs (truth)
    q_est_m: np.ndarray  # (K, T, N, 3) (estimates)
    u_mps2: np.ndarray  # (K, T, N, 3) commands sent


def _edge_vectors(q: np.ndarray, spec: FormationSpec) -> np.ndarray:
    t = _batch_table(spec)
    r = np.linalg.norm(q[..., t.ej, :] - q[..., t.ei, :], axis=-1)
    return r - t.ed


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
    rule: ConvergenceRule | None = None,
    safety: SafetyParams = DEFAULT_SAFETY,
    z_min_m: float = -np.inf,
    z_max_m: float = np.inf,
    progress: Callable[[int, int], None] | None = None,
    first_run: int = 0,
) -> FlightResult:
    """Simulate the flown loop from hover at ``q0_m`` (R, N, 3) (ENU m, zero velocity).

    ``gains``, ``params``, ``anchor_m``: as :func:`companion.control.setup.flight_setup`
    gives them (the companion's own); ``response`` / ``estimate``: the vehicle models;
    ``rule``: the convergence criterion (default :class:`ConvergenceRule`); ``z_min_m`` /
    ``z_max_m``: the safety filter's floor and ceiling; ``seed``: the vehicles' biases and
    estimate errors. ``progress(step, steps)`` is called every control step.
    ``first_run``: the index of run 0 of this batch in a larger one: run ``first_run + r``
    gets the biases and estimate errors of run ``first_run + r`` of one batch started at run 0
    (per-element keys from the run index), so a batch split into chunks (e.g. over worker
    processes) gives the result of the whole batch.
    """
    q0 = np.asarray(q0_m, dtype=float)
    R, N, _ = q0.shape
    t = _batch_table(spec)
    rule = rule or ConvergenceRule()
    dt = 1.0 / cfg.rate_hz
    sub = max(1, int(round(cfg.physics_hz / cfg.rate_hz)))
    steps = int(round(cfg.duration_s * cfg.rate_hz))
    every = max(1, int(round(cfg.rate_hz / cfg.record_hz)))
    keep = min(R, max(0, cfg.keep_runs))
    if first_run < 0:
        raise ValueError(f"simulate_flight: first_run must be >= 0, got {first_run}")
    rng = np.random.default_rng(seed)
    # element keys = flat index in the whole batch (the batches' defaults when first_run = 0)
    flat = np.arange(first_run * N, (first_run + R) * N, dtype=np.int64).reshape(R, N)
    veh = PointMassBatch(response, (R, N), seed=int(rng.integers(2**31)), keys=flat)
    veh.reset(q0)
    est_seed = int(rng.integers(2**31))
    est = EstimateBatch(estimate, (R, N),
                        keys=derive_seed(est_seed, flat.reshape(-1)).reshape(R, N))
    cs = CommandState.zeros((R, N))
    c = np.asarray(spec.collision_distance_m, float)
    iu, ju = np.triu_indices(N, 1)
    c_pairs = c[iu, ju]
    anchor = np.asarray(anchor_m, float)
    hist: list[tuple[np.ndarray, np.ndarray]] = []
    rec_t: list[float] = []
    e_est, e_true, v_est, g_est, v_true = [], [], [], [], []
    traj_t, traj_e, traj_u = [], [], []
    min_margin = np.full(R, np.inf)
    min_alt = np.full(R, np.inf)
    u = np.zeros((R, N, 3))
    warm = int(round(max(0.0, cfg.warmup_s) * cfg.rate_hz)) if params.flight else 0
    h = dt / sub
    for _ in range(warm):  # READY: hold the start point, observer running
        qe, ve = est.step(veh.p, veh.v, dt)
        v_own, bias = observer_step(cs, qe, ve, dt, params)
        u = point_pd_accel(q0, qe, v_own, cfg.max_speed_mps, params.max_accel_mps2) - bias
        u = safe_commands_view(qe, qe, v_own, v_own, u, c, params.max_accel_mps2, safety,
                               z_min_m, z_max_m)
        sent(cs, u)
        for _ in range(sub):
            veh.step(u, h)
    for k in range(steps + 1):
        qe, ve = est.step(veh.p, veh.v, dt)
        if params.flight:
            v_own, bias = observer_step(cs, qe, ve, dt, params)
        else:
            v_own, bias = ve, np.zeros_like(ve)
        if not hist:  # before the formation phase: everyone has published its hover state
            hist = [(qe.copy(), np.array(v_own, float))] * (cfg.delay_steps + 1)
        qs, vs = hist[0]
        # the law, the anchor on each agent's own view, the flown command: the companion's
        # own function (companion.step calls it for its row)
        u = view_formation_command(spec, gains, params, qe, qs, v_own, vs, bias, anchor)
        u = safe_commands_view(qe, qs, v_own, vs, u, c, params.max_accel_mps2, safety,
                               z_min_m, z_max_m)
        sent(cs, u)
        hist = hist[1:] + [(qe.copy(), np.array(v_own, float))]
        if k % every == 0 or k == steps:
            rec_t.append(k * dt)
            e_est.append(_edge_vectors(qe, spec))
            e_true.append(_edge_vectors(veh.p, spec))
            v_est.append(_volumes(qe, spec) - t.alpha)
            v_true.append(_volumes(veh.p, spec) - t.alpha)
            if len(t.tup):
                g_est.append(volume_gradient_m2(qe[:, t.tup, :]))
            else:
                g_est.append(np.zeros((R, 0)))
            if keep:
                traj_t.append(veh.p[:keep].copy())
                traj_e.append(qe[:keep].copy())
                traj_u.append(u[:keep].copy())
        if k == steps:
            break
        h = dt / sub
        for _ in range(sub):
            veh.step(u, h)
            d = np.linalg.norm(veh.p[:, ju, :] - veh.p[:, iu, :], axis=-1) - c_pairs
            np.minimum(min_margin, d.min(axis=-1, initial=np.inf), out=min_margin)
            np.minimum(min_alt, veh.p[..., 2].min(axis=-1), out=min_alt)
        if progress is not None:
            progress(k + 1, steps)

    tr = np.asarray(rec_t)
    E_est = np.stack(e_est)  # (T, R, E)
    E_true = np.stack(e_true)
    V_est = np.stack(v_est)  # (T, R, L)
    V_true = np.stack(v_true)
    conv = converged_series(rule, tr, E_est, t.ed, V_est, t.alpha, np.stack(g_est))  # (T, R)
    T = len(tr)
    conv_end = conv[-1]
    last_bad = np.where((~conv).any(axis=0), T - 1 - np.argmax((~conv)[::-1], axis=0), -1)
    conv_t = np.where(conv_end, tr[np.minimum(last_bad + 1, T - 1)], np.nan)
    derr_true = np.abs(E_true).max(axis=-1, initial=0.0).T  # (R, T)
    derr_est = np.abs(E_est).max(axis=-1, initial=0.0).T
    tail = tr >= tr[-1] - 10.0
    amp = derr_true[:, tail].max(axis=1) - derr_true[:, tail].min(axis=1)
    sign_ok = (np.sign(V_true[-1] + t.alpha) == np.sign(t.alpha)).all(axis=-1)
    if keep:
        qt = np.stack(traj_t, axis=1)
        qe_k = np.stack(traj_e, axis=1)
        uk = np.stack(traj_u, axis=1)
    else:
        qt = qe_k = uk = np.zeros((0, T, N, 3))
    # the true speed in the last 10 s from the recorded (estimate-free) error series is not
    # enough: measure it on the vehicles' own velocity at the end and on the kept runs
    speed = np.linalg.norm(veh.v, axis=-1)
    return FlightResult(
        t_s=tr,
        dist_err_est_m=derr_est,
        dist_err_true_m=derr_true,
        converged_series=conv.T,
        min_margin_true_m=min_margin,
        min_alt_true_m=min_alt,
        converged=conv_end,
        convergence_time_s=conv_t,
        wrong_orientation=~sign_ok,
        final_dist_err_true_m=derr_true[:, -1],
        final_dist_err_est_m=derr_est[:, -1],
        final_vol_err_true_m3=np.abs(V_true[-1]).max(axis=-1, initial=0.0),
        final_speed_rms_mps=np.sqrt((speed**2).mean(axis=-1)),
        tail_amplitude_m=amp,
        q_true_m=qt,
        q_est_m=qe_k,
        u_mps2=uk,
    )
