"""`companion simulate MISSION --model flight`: the deployed loop over many runs, on 2 cores.

See :mod:`companion.commands.simulate` (options, report fields). The runs are cut into chunks
of ``--chunk`` runs; each chunk is one :func:`companion.control.flightsim.simulate_flight` call
with ``first_run`` = its first run's index, so every run gets its own biases and estimate
errors from ``--seed`` and its index alone: the result is the same for any ``--chunk`` and
``--workers``. Chunks run in ``--workers`` spawned processes (one BLAS thread each).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from cliutil.jsonio import write_json_atomic
from companion.errors import UserError

#: per-run fields of FlightResult that are merged over chunks (the rest: first chunk's)
_PER_RUN = (
    "dist_err_est_m", "dist_err_true_m", "converged_series", "min_margin_true_m",
    "min_alt_true_m", "converged", "convergence_time_s", "wrong_orientation",
    "final_dist_err_true_m", "final_dist_err_est_m", "final_vol_err_true_m3",
    "final_speed_rms_mps", "tail_amplitude_m", "formation_start_s", "start_failed",
    "min_margin_start_true_m",
)
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass(frozen=True)
class FlightJob:
    """Everything a worker needs to simulate runs ``first_run .. first_run + len(q0) - 1``."""

    mission_path: str
    response: str
    autopilot: str
    estimate: str
    duration_s: float
    seed: int
    first_run: int
    q0_m: np.ndarray  # (R, N, 3) ENU m
    keep_runs: int


def run_job(job: FlightJob) -> Any:
    """Simulate one chunk (in a worker or in this process); returns its FlightResult."""
    from companion.config import load_mission
    from companion.control.flightsim import FlightSimConfig, simulate_flight
    from companion.control.setup import flight_setup
    from companion.convergence import ConvergenceRule
    from flightmodel.estimate import estimate_params
    from flightmodel.response import response_params

    mission = load_mission(job.mission_path)
    spec = mission.formation_spec()
    fs = flight_setup(mission, job.response, job.autopilot)
    ph = mission.phases
    cfg = FlightSimConfig(rate_hz=float(mission.mission.rate_hz), duration_s=job.duration_s,
                          keep_runs=job.keep_runs,
                          max_speed_mps=float(mission.limits.max_speed_mps),
                          start_tolerance_m=float(ph.start_tolerance_m),
                          start_settle_s=float(ph.start_settle_s),
                          start_timeout_s=float(ph.takeoff_timeout_s))
    return simulate_flight(
        spec, fs.gains, fs.params, job.q0_m, fs.anchor_m,
        response_params(job.response, job.autopilot),
        estimate_params(job.estimate, job.autopilot, job.response), cfg,
        seed=job.seed, rule=ConvergenceRule.from_phases(mission.phases),
        z_min_m=float(mission.limits.geofence_min_alt_m),
        z_max_m=float(mission.limits.geofence_max_alt_m),
        first_run=job.first_run, safety=fs.safety, start_safety=fs.start_safety,
        takeoff_m=takeoff_points(mission, job.q0_m),
    )


def takeoff_points(mission: Any, q0_m: np.ndarray) -> np.ndarray:
    """Where each agent's take-off ends (R, N, 3) ENU m, for formation starts ``q0_m``
    (R, N, 3): above its spawn point at ``phases.takeoff_alt_m``, or at its start's altitude
    when that is 0 (as ``companion run`` climbs: :class:`companion.step.StepConfig`)."""
    q0 = np.asarray(q0_m, dtype=float)
    spawn = np.asarray(mission.spawns_enu_m(), dtype=float)  # (N, 3)
    alt = float(mission.phases.takeoff_alt_m)
    out = np.broadcast_to(spawn, q0.shape).copy()
    out[..., 2] = alt if alt > 0 else q0[..., 2]
    return out


def run_jobs(jobs: list[FlightJob], workers: int, done: Any = None) -> list[Any]:
    """Results of ``jobs`` in order, over ``workers`` spawned processes (1: this process).
    ``done(k)`` is called as job ``k`` finishes."""
    if workers <= 1 or len(jobs) <= 1:
        out = []
        for k, job in enumerate(jobs):
            out.append(run_job(job))
            if done is not None:
                done(k)
        return out
    saved = {v: os.environ.get(v) for v in _THREAD_VARS}
    os.environ.update({v: "1" for v in _THREAD_VARS})  # inherited by the spawned workers
    try:
        results: list[Any] = [None] * len(jobs)
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as ex:
            futs = {ex.submit(run_job, job): k for k, job in enumerate(jobs)}
            for f in as_completed(futs):
                k = futs[f]
                results[k] = f.result()
                if done is not None:
                    done(k)
        return results
    finally:
        for v, old in saved.items():
            if old is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = old


def merge(results: list[Any]) -> Any:
    """One FlightResult from per-chunk ones (trajectories of the first chunk)."""
    if len(results) == 1:
        return results[0]
    merged = {f.name: getattr(results[0], f.name) for f in dataclasses.fields(results[0])}
    for name in _PER_RUN:
        merged[name] = np.concatenate([getattr(r, name) for r in results])
    return type(results[0])(**merged)


def _pct(x: np.ndarray, p: float) -> float:
    return float(np.percentile(x, p))


def _opt(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def summary(res: Any) -> dict[str, Any]:
    """The report's run figures of a merged FlightResult (JSON-ready)."""
    conv = res.converged
    ct = res.convergence_time_s[conv]
    margin = res.min_margin_true_m
    return {
        "runs": int(len(conv)),
        "converged": int(conv.sum()),
        "wrong_orientation": int(res.wrong_orientation.sum()),
        "collisions": int((margin <= 0.0).sum()),
        "median_convergence_time_s": float(np.median(ct)) if len(ct) else None,
        "p10_convergence_time_s": float(np.percentile(ct, 10)) if len(ct) else None,
        "p90_convergence_time_s": float(np.percentile(ct, 90)) if len(ct) else None,
        "max_convergence_time_s": float(ct.max()) if len(ct) else None,
        "max_final_distance_error_m": float(res.final_dist_err_true_m.max()),
        "max_final_volume_error_m3": float(res.final_vol_err_true_m3.max()),
        "min_margin_m": float(margin.min()),
        "min_margin_p1_m": _pct(margin, 1),
        "min_margin_p5_m": _pct(margin, 5),
        "min_margin_p50_m": _pct(margin, 50),
        "max_final_distance_error_est_m": float(res.final_dist_err_est_m.max()),
        "median_final_distance_error_true_m": float(np.median(res.final_dist_err_true_m)),
        "median_final_distance_error_est_m": float(np.median(res.final_dist_err_est_m)),
        "min_altitude_m": float(res.min_alt_true_m.min()),
        "max_tail_amplitude_m": float(res.tail_amplitude_m.max()),
        "max_final_speed_mps": float(res.final_speed_rms_mps.max()),
        "start_failed": int(res.start_failed.sum()),
        "median_formation_start_s": float(np.median(res.formation_start_s)),
        # GOTO_START and READY (from the end of the take-off to the run's barrier), truth
        "min_margin_start_m": _opt(float(res.min_margin_start_true_m.min())),
        "min_margin_start_p5_m": _opt(_pct(res.min_margin_start_true_m, 5)),
        "start_collisions": int((res.min_margin_start_true_m <= 0.0).sum()),
    }


def _choice(value: str | None, default: str, allowed: tuple[str, ...], opt: str) -> str:
    v = default if value is None else value
    if v not in allowed:
        raise UserError(f"--{opt}: unknown {v!r}; use one of {', '.join(allowed)}")
    return v


def handle_flight(args: argparse.Namespace) -> int:
    """``companion simulate --model flight``: run, print the summary, write report.json."""
    from rich.console import Console

    from companion.commands.simulate import FLIGHT_CHUNK_MAX, default_out_dir, initial_positions
    from companion.config import load_mission
    from companion.control.setup import flight_setup
    from companion.convergence import ConvergenceRule
    from flightmodel.estimate import ESTIMATES, estimate_params
    from flightmodel.response import RESPONSES

    mission = load_mission(args.mission)
    veh = mission.vehicle
    response = _choice(args.response, veh.response, RESPONSES, "response")
    autopilot = _choice(args.autopilot, veh.autopilot, ("px4", "ardupilot"), "autopilot")
    estimate = _choice(args.estimate, veh.estimate, ESTIMATES, "estimate")
    if args.workers is not None and not (1 <= args.workers <= 64):
        raise UserError(f"--workers: {args.workers} is out of range; use 1 .. 64")
    spec = mission.formation_spec()
    fs = flight_setup(mission, response, autopilot)
    est = estimate_params(estimate, autopilot, response)
    duration = args.duration if args.duration is not None else mission.mission.duration_s
    # random starts the companions can tell apart: every pair further apart than 3 sigma of
    # the relative error of two of the vehicles' estimates (a real mission starts so)
    from flightmodel.estimate import relative_position_sigma_m

    gap = max(0.1, 3.0 * relative_position_sigma_m(est))
    q0, how = initial_positions(mission, spec, args.runs, args.seed, args.mirror,
                                args.half_width, min_gap_m=gap, starts=args.starts)
    out = args.out if args.out is not None else default_out_dir(mission)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out: cannot create {out} ({exc.strerror}); choose another folder") \
            from None
    runs = args.runs
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    want = args.workers if args.workers is not None else min(2, cpus or 1)
    chunk = args.chunk if args.chunk is not None else min(FLIGHT_CHUNK_MAX,
                                                          math.ceil(runs / want))
    bounds = [(a, min(a + chunk, runs)) for a in range(0, runs, chunk)]
    workers = max(1, min(want, len(bounds)))
    keep = 1 if (runs == 1 and not args.no_plots) else 0
    jobs = [FlightJob(str(mission.path), response, autopilot, estimate, float(duration),
                      int(args.seed), a, q0[a:b], keep if a == 0 else 0) for a, b in bounds]
    console = Console(highlight=False, stderr=False)
    if not console.is_terminal:
        console = Console(highlight=False, width=120)
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    t0 = time.perf_counter()
    with Progress(
        TextColumn("[bold]simulate --model flight[/] {task.description}"), BarColumn(),
        TextColumn("{task.completed}/{task.total} chunks"), TimeElapsedColumn(),
        console=Console(stderr=True), transient=True, disable=runs * duration < 200.0,
    ) as progress:
        task = progress.add_task(f"{runs} run(s) x {duration:g} s on {workers} worker(s)",
                                 total=len(jobs))
        results = run_jobs(jobs, workers, lambda _k: progress.advance(task))
    wall = time.perf_counter() - t0
    res = merge(results)
    rule = ConvergenceRule.from_phases(mission.phases)
    st = fs.stability
    report: dict[str, Any] = {
        **summary(res),
        "model": "flight",
        "response": response,
        "autopilot": autopilot,
        "estimate": est.name,
        "law": fs.params.law,
        "kappa": float(fs.kappa),
        "worst_damping": None if st is None else _opt(st.zeta),
        "worst_mode_omega_radps": None if st is None else _opt(st.omega_radps),
        "mission": mission.mission.name,
        "mission_file": str(mission.path),
        "agents": spec.n,
        "seed": args.seed,
        "mirror": bool(args.mirror),
        "start": how + "; from hover above the spawns (take-off altitude) through GOTO_START, "
                 "the start settle and the READY barrier",
        "duration_s": float(duration),
        "rate_hz": float(mission.mission.rate_hz),
        "physics_hz": 250.0,
        "neighbour_delay_steps": 1,
        "gains": dataclasses.asdict(fs.gains),
        "flight_params": dataclasses.asdict(fs.params),
        "anchor_m": [float(x) for x in fs.anchor_m],
        **rule.report_fields(),
        "failed_runs": [int(i) for i in np.flatnonzero(~res.converged)[:100]],
        "collision_runs": [int(i) for i in np.flatnonzero(res.min_margin_true_m <= 0)[:100]],
        "workers": workers,
        "chunk": chunk,
        "wall_time_s": round(wall, 3),
        "load_average": [round(x, 2) for x in os.getloadavg()],
    }
    if keep and len(res.q_true_m):
        from companion.plots import plot_run

        traj = _trajectory(res, spec)
        title = f"{mission.mission.name} (flight model, {response}, {autopilot})"
        plots = plot_run(traj, spec, out, title=title)
        report["plots"] = [p.name for p in plots]
    write_json_atomic(out / "report.json", report)  # strict JSON: non-finite -> null
    print_flight_summary(console, report, out)
    return 0


def _trajectory(res: Any, spec: Any) -> Any:
    """Run 0's true trajectory in the form :func:`companion.plots.plot_run` takes."""
    from companion.control.flightsim import _edge_vectors, _volumes
    from companion.formation.batch import Trajectory

    q = res.q_true_m[0]  # (T, N, 3)
    c = np.asarray(spec.collision_distance_m, float)
    iu, ju = np.triu_indices(spec.n, 1)
    margin = (np.linalg.norm(q[:, ju] - q[:, iu], axis=-1) - c[iu, ju]).min(axis=-1,
                                                                          initial=np.inf)
    dt = np.gradient(res.t_s) if len(res.t_s) > 1 else np.ones(1)
    return Trajectory(run=0, t_s=res.t_s, q_m=q, p_mps=np.gradient(q, axis=0) / dt[:, None, None],
                      u_mps2=res.u_mps2[0], distances_m=_edge_vectors(q, spec) + spec.distances_m,
                      volumes_m3=_volumes(q, spec), min_margin_m=margin)


def print_flight_summary(console: Any, report: dict[str, Any], out: Path) -> None:
    """Print the flight-model report's main figures as a rich table."""
    from rich.table import Table

    def f(v: Any, fmt: str = "{:.4g}") -> str:
        return "-" if v is None else fmt.format(v)

    runs = report["runs"]
    t = Table(title=f"{report['mission']}: {runs} run(s), flight model, {report['response']} "
              f"response, {report['autopilot']}, estimate {report['estimate']}; "
              f"{report['start']}", title_justify="left")
    t.add_column("figure")
    t.add_column("value", justify="right")
    t.add_row("converged (estimates, companion criterion)", f"{report['converged']}/{runs}")
    t.add_row("wrong orientation (truth)", f"{report['wrong_orientation']}/{runs}")
    t.add_row("collisions (true margin <= 0)", f"{report['collisions']}/{runs}")
    t.add_row("median / max convergence time s",
              f"{f(report['median_convergence_time_s'], '{:.2f}')} / "
              f"{f(report['max_convergence_time_s'], '{:.2f}')}")
    t.add_row("min true margin r - c m", f(report["min_margin_m"], "{:.3f}"))
    t.add_row("per-run min margin p1 / p5 / p50 m",
              f"{report['min_margin_p1_m']:.3f} / {report['min_margin_p5_m']:.3f} / "
              f"{report['min_margin_p50_m']:.3f}")
    if report.get("min_margin_start_m") is not None:
        t.add_row("min true margin before the formation (GOTO_START, READY) m / p5",
                  f"{report['min_margin_start_m']:.3f} / {report['min_margin_start_p5_m']:.3f}")
    t.add_row("max final distance error m, true / est",
              f"{report['max_final_distance_error_m']:.3f} / "
              f"{report['max_final_distance_error_est_m']:.3f}")
    t.add_row("max final volume error m^3 (truth)", f"{report['max_final_volume_error_m3']:.3g}")
    t.add_row("lowest altitude m (truth)", f"{report['min_altitude_m']:.2f}")
    t.add_row("schedule kappa / worst damping",
              f"{report['kappa']:.3g} / {f(report['worst_damping'], '{:.3f}')}")
    t.add_row("convergence tolerances (rel / abs)",
              f"{report['distance_tolerance']:g} / {report['distance_tolerance_m']:g} m")
    t.add_row("simulated s per run / rate Hz", f"{report['duration_s']:g} / {report['rate_hz']:g}")
    t.add_row("wall time s (workers, load)",
              f"{report['wall_time_s']:.2f} ({report['workers']}, "
              f"{'/'.join(str(x) for x in report['load_average'])})")
    console.print(t)
    console.print(f"report: {out / 'report.json'}")
    for p in report.get("plots", []):
        console.print(f"plot: {out / p}")
