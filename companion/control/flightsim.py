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

Before the formation phase it flies what ``companion run`` flies from the end of its take-off
(``takeoff_m``: hovering above the spawn point at the take-off altitude): GOTO_START with the
same speed-limited point PD (:func:`companion.guidance.point_pd_accel`) and the observer
running, the same settle rule (:func:`companion.phases.start_flags`,
:func:`companion.phases.settle_step`: at the start point for ``start_settle_s``, slow at the
last step), READY holding the start point, and the barrier: a run's formation phase begins
when every one of its agents is READY (checked every record period, ``1 / record_hz``; the
flight's barrier waits for the peers' phase messages). So the observer's realisation-bias
estimate is as warm as in the flight (its time constant, about 2 ``bias_filter_s``, is longer
than a short hover: with 3 s of hover at the starts the flown loop converged 2x sooner than
the simulated one on the realistic PX4 response). Without ``takeoff_m``: ``warmup_s`` of READY
hover at the starts.
Every figure is computed on the TRUTH (margins, collisions, altitude) and on the ESTIMATES the
companions see (convergence, judged with :mod:`companion.convergence`, the companion's and
the SITL report's criterion).
"""

from __future__ import annotations

import math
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
from companion.phases import settle_step, start_flags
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
    """without take-off points only: hover at the starts this long before the formation phase
    (READY, the point PD, the observer running)"""
    max_speed_mps: float = 3.0
    """the point PD's speed limit before the formation (the mission's limits.max_speed_mps)"""
    start_tolerance_m: float = 0.3
    """GOTO_START: the start point's tolerance (the mission's phases.start_tolerance_m)"""
    start_settle_s: float = 2.0
    """GOTO_START: time at the start point before READY (phases.start_settle_s)"""
    start_timeout_s: float = 30.0
    """GOTO_START's bound (phases.takeoff_timeout_s): a run with an agent not READY by then
    fails (``start_failed``; the flight lands)"""


@dataclass
class FlightResult:
    """Outcome of :func:`simulate_flight`: arrays over runs (R,) unless stated."""

    t_s: np.ndarray  # (T,) record times, s from the start of the formation phase
    dist_err_est_m: np.ndarray  # (R, T) max |r - d| over the edges, on the estimates
    dist_err_true_m: np.ndarray  # (R, T) the same on the truth
    converged_series: np.ndarray  # (R, T) the convergence criterion's state (estimates)
    min_margin_true_m: np.ndarray  # (R,) smallest pair margin r - c_ij over the run (truth)
    min_margin_start_true_m: np.ndarray  # (R,) the same before the run's barrier (GOTO_START,
    # READY; truth): +inf without a GOTO_START (runs started at the starts)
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
    formation_start_s: np.ndarray  # (R,) s from the end of the take-off to the formation
    start_failed: np.ndarray  # (R,) bool: some agent not READY within start_timeout_s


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
    takeoff_m: np.ndarray | None = None,
    start_safety: SafetyParams | None = None,
) -> FlightResult:
    """Simulate the flown loop of runs whose agents start the formation at ``q0_m`` (R, N, 3)
    (ENU m): from hover at ``takeoff_m`` ((N, 3) or (R, N, 3), ENU m: where the take-off
    ends) through GOTO_START, READY and the barrier, or, without it, from hover at ``q0_m``.

    ``gains``, ``params``, ``anchor_m``: as :func:`companion.control.setup.flight_setup`
    gives them (the companion's own); ``response`` / ``estimate``: the vehicle models;
    ``rule``: the convergence criterion (default :class:`ConvergenceRule`); ``z_min_m`` /
    ``z_max_m``: the safety filter's floor and ceiling; ``seed``: the vehicles' biases and
    estimate errors. ``progress(step, steps)`` is called every control step.
    ``first_run``: the index of run 0 of this batch in a larger one: run ``first_run + r``
    gets the biases and estimate errors of run ``first_run + r`` of one batch started at run 0
    (per-element keys from the run index), so a batch split into chunks (e.g. over worker
    processes) gives the result of the whole batch. Every series, margin and time of the
    result is of each run's formation phase (from its own barrier on, ``duration_s`` long).
    """
    q0 = np.asarray(q0_m, dtype=float)
    R, N, _ = q0.shape
    t = _batch_table(spec)
    rule = rule or ConvergenceRule()
    dt = 1.0 / cfg.rate_hz
    sub = max(1, int(round(cfg.physics_hz / cfg.rate_hz)))
    every = max(1, int(round(cfg.rate_hz / cfg.record_hz)))
    # the formation phase: a whole number of record periods
    steps = every * int(math.ceil(round(cfg.duration_s * cfg.rate_hz) / every))
    n_rec = steps // every + 1
    keep = min(R, max(0, cfg.keep_runs))
    if first_run < 0:
        raise ValueError(f"simulate_flight: first_run must be >= 0, got {first_run}")
    goto = params.flight and takeoff_m is not None
    p_init = np.broadcast_to(np.asarray(takeoff_m, float), q0.shape).copy() if goto else q0
    rng = np.random.default_rng(seed)
    # element keys = flat index in the whole batch (the batches' defaults when first_run = 0)
    flat = np.arange(first_run * N, (first_run + R) * N, dtype=np.int64).reshape(R, N)
    veh = PointMassBatch(response, (R, N), seed=int(rng.integers(2**31)), keys=flat)
    veh.reset(p_init)
    est_seed = int(rng.integers(2**31))
    est = EstimateBatch(estimate, (R, N),
                        keys=derive_seed(est_seed, flat.reshape(-1)).reshape(R, N))
    cs = CommandState.zeros((R, N))
    c = np.asarray(spec.collision_distance_m, float)
    iu, ju = np.triu_indices(N, 1)
    c_pairs = c[iu, ju]
    anchor = np.asarray(anchor_m, float)
    # the global control step at which each run's formation phase begins (-1: not yet)
    start_k = np.full(R, -1, dtype=np.int64)
    if not params.flight:
        start_k[:] = 0
    elif not goto:
        start_k[:] = every * int(math.ceil(max(0.0, cfg.warmup_s) * cfg.rate_hz / every))
    k_timeout = every * int(math.ceil(max(0.0, cfg.start_timeout_s) * cfg.rate_hz / every))
    since = np.full((R, N), np.nan)
    ready = np.zeros((R, N), dtype=bool)
    start_failed = np.zeros(R, dtype=bool)
    hist: list[tuple[np.ndarray, np.ndarray]] = []
    e_est, e_true, v_est, g_est, v_true = [], [], [], [], []
    traj_t, traj_e, traj_u = [], [], []
    min_margin = np.full(R, np.inf)
    min_margin_start = np.full(R, np.inf)
    min_alt = np.full(R, np.inf)
    final_speed = np.full(R, np.nan)
    h = dt / sub
    k = 0
    while True:
        qe, ve = est.step(veh.p, veh.v, dt)
        if params.flight:
            v_own, bias = observer_step(cs, qe, ve, dt, params)
        else:
            v_own, bias = ve, np.zeros_like(ve)
        waiting = start_k < 0
        if goto and waiting.any():
            # GOTO_START's settle (the phase machine's rule), READY for good once settled;
            # the barrier: every agent of the run READY
            near, at, inside = start_flags(qe, ve, q0, cfg.start_tolerance_m)
            since, settled = settle_step(since, k * dt, near, at, cfg.start_settle_s, inside)
            ready |= settled
            if k % every == 0:
                go = waiting & ready.all(axis=1)
                if k >= k_timeout:
                    start_failed |= waiting & ~go
                    go = waiting
                start_k[go] = k
        if not hist:  # everyone has published its state before the first step
            hist = [(qe.copy(), np.array(v_own, float))] * (cfg.delay_steps + 1)
        qs, vs = hist[0]
        form = (start_k >= 0) & (k >= start_k)
        u = np.zeros((R, N, 3))
        if form.all():
            u = view_formation_command(spec, gains, params, qe, qs, v_own, vs, bias, anchor)
        else:
            # READY / GOTO_START: hold or fly to the start point, the observer running
            w = ~form
            u[w] = point_pd_accel(q0[w], qe[w], v_own[w], cfg.max_speed_mps,
                                  params.max_accel_mps2) - bias[w]
            if form.any():
                # the law, the anchor on each agent's own view, the flown command: the
                # companion's own function (companion.step calls it for its row)
                u[form] = view_formation_command(spec, gains, params, qe[form], qs[form],
                                                 v_own[form], vs[form], bias[form], anchor)
        if start_safety is not None and not form.all():
            # runs still in GOTO_START / READY filter with the transit clearance, the others
            # with the formation's (each run filtered once)
            for rows, prm in ((~form, start_safety), (form, safety)):
                if rows.any():
                    u[rows] = safe_commands_view(qe[rows], qs[rows], v_own[rows], vs[rows],
                                                 u[rows], c, params.max_accel_mps2, prm,
                                                 z_min_m, z_max_m)
        else:
            u = safe_commands_view(qe, qs, v_own, vs, u, c, params.max_accel_mps2, safety,
                                   z_min_m, z_max_m)
        sent(cs, u)
        hist = hist[1:] + [(qe.copy(), np.array(v_own, float))]
        if k % every == 0:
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
            ends = (start_k >= 0) & (k == start_k + steps)  # runs at their window's end
            if ends.any():
                sp = np.linalg.norm(veh.v[ends], axis=-1)
                final_speed[ends] = np.sqrt((sp**2).mean(axis=-1))
        if not (start_k < 0).any() and k >= int(start_k.max()) + steps:
            break
        active = form & (k - start_k < steps)  # runs inside their formation phase
        for _ in range(sub):
            veh.step(u, h)
            if active.any():
                d = np.linalg.norm(veh.p[:, ju, :] - veh.p[:, iu, :], axis=-1) - c_pairs
                dmin = np.where(active, d.min(axis=-1, initial=np.inf), np.inf)
                np.minimum(min_margin, dmin, out=min_margin)
                zmin = np.where(active, veh.p[..., 2].min(axis=-1), np.inf)
                np.minimum(min_alt, zmin, out=min_alt)
            pre = ~form  # GOTO_START / READY, before the run's barrier
            if goto and pre.any():
                d = np.linalg.norm(veh.p[:, ju, :] - veh.p[:, iu, :], axis=-1) - c_pairs
                dmin = np.where(pre, d.min(axis=-1, initial=np.inf), np.inf)
                np.minimum(min_margin_start, dmin, out=min_margin_start)
        k += 1
        if progress is not None:
            total = (int(start_k.max()) if not (start_k < 0).any() else k_timeout) + steps
            progress(min(k, total), total)

    # each run's own formation window of the records taken every `every` steps
    idx = start_k[None, :] // every + np.arange(n_rec)[:, None]  # (T, R)

    def window(series: list[np.ndarray]) -> np.ndarray:
        a = np.stack(series)  # (J, R, ...)
        return np.take_along_axis(a, idx.reshape(idx.shape + (1,) * (a.ndim - 2)), axis=0)

    tr = np.arange(n_rec) * every * dt
    E_est = window(e_est)  # (T, R, E)
    E_true = window(e_true)
    V_est = window(v_est)  # (T, R, L)
    V_true = window(v_true)
    conv = converged_series(rule, tr, E_est, t.ed, V_est, t.alpha, window(g_est))  # (T, R)
    conv = conv & ~start_failed[None, :]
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
        kidx = idx[:, :keep]  # (T, K)

        def kept(series: list[np.ndarray]) -> np.ndarray:
            a = np.stack(series)  # (J, K, N, 3)
            return np.swapaxes(np.take_along_axis(a, kidx[:, :, None, None], axis=0), 0, 1)

        qt, qe_k, uk = kept(traj_t), kept(traj_e), kept(traj_u)
    else:
        qt = qe_k = uk = np.zeros((0, T, N, 3))
    return FlightResult(
        t_s=tr,
        dist_err_est_m=derr_est,
        dist_err_true_m=derr_true,
        converged_series=conv.T,
        min_margin_true_m=min_margin,
        min_margin_start_true_m=min_margin_start,
        min_alt_true_m=min_alt,
        converged=conv_end,
        convergence_time_s=conv_t,
        wrong_orientation=~sign_ok,
        final_dist_err_true_m=derr_true[:, -1],
        final_dist_err_est_m=derr_est[:, -1],
        final_vol_err_true_m3=np.abs(V_true[-1]).max(axis=-1, initial=0.0),
        final_speed_rms_mps=final_speed,  # the true speed at the window's end
        tail_amplitude_m=amp,
        q_true_m=qt,
        q_est_m=qe_k,
        u_mps2=uk,
        formation_start_s=start_k * dt,
        start_failed=start_failed,
    )
