"""`companion simulate MISSION`: the formation loop simulated over many runs at once.

Two models (``--model``):

* ``paper`` (default): the paper's double-integrator closed loop (below);
* ``flight``: the deployed loop (:func:`companion.control.flightsim.simulate_flight`): the
  companion's own command path (:func:`companion.control.setup.flight_setup`, the observer,
  the law from each agent's view, anchor, priority saturation, safety filter with floor and
  ceiling), zero-order hold at ``rate_hz``, one control period of neighbour delay, the
  emulator's vehicle response (``--response``, default the mission's ``[vehicle] response``;
  ``--autopilot`` flavour, default the mission's) and estimate-error model (``--estimate``,
  default the mission's ``[vehicle] estimate``). Margins, collisions (true pair margin
  r - c_ij <= 0), altitude and final errors are on the TRUTH; convergence is judged on the
  estimates with :mod:`companion.convergence` (the companion's criterion). Runs are split into
  chunks over ``--workers`` processes (default: both cores); every run's biases and noise come
  from its run index, so the result does not depend on ``--chunk`` or ``--workers``. Extra
  report fields: ``model``, ``response``, ``autopilot``, ``estimate``, ``law``, ``kappa``,
  ``worst_damping`` / ``worst_mode_omega_radps`` (the schedule's worst mode),
  ``min_margin_p1_m`` / ``p5`` / ``p50`` (per-run smallest true margin),
  ``max_final_distance_error_est_m`` and median final errors (true and estimated),
  ``min_altitude_m``, ``max_tail_amplitude_m``, ``rate_hz``, ``physics_hz``,
  ``neighbour_delay_steps``, ``workers``, ``chunk`` and the convergence rule
  (``distance_tolerance_m``, ``convergence_rule``, ...).

The paper model: runs :func:`companion.formation.batch.simulate` (vectorised over runs; by
default adaptive Dormand-Prince 5(4) with a step per run and the guarded RK4 near contact,
``--integrator rk4`` for the fixed-step RK4 with barrier step guarding; report field
``integrator``) in chunks, prints a rich summary table and writes ``DIR/report.json``; with one
run it also writes PNG plots (``companion.plots``).

Initial conditions (ENU m, zero velocity):
* ``--runs 1`` (or ``--starts configured``): the mission's configured ``start`` points (with
  ``--model flight`` and ``--runs N`` each run draws its own biases and estimate errors);
* ``--runs N > 1`` (or ``--starts random``): seeded uniform random positions in a cube of half-width
  ``--half-width`` (default 3 m x max(1, (N_agents/4)^(1/3)), the paper's S1 cube for four
  agents) centred on the configured starts' centroid, every pair > c_ij + 0.1 m apart;
* ``--mirror``: the mirror image of the target shape (every distance right, every volume sign
  wrong), centred on the starts' centroid, plus a seeded Gaussian 1 cm perturbation per
  coordinate (an exactly symmetric mirror sits on a saddle, RECONSTRUCTION S2).

Exact re-check (default on, ``--no-recheck`` to skip): the batch's barrier force is capped
below r = c + barrier_epsilon (pitfall 7.1), so near contact it is not the paper's law and a
touch it reports can be an artefact. Every run whose batch min margin is <= the barrier epsilon
used (or ``--recheck-below``) is re-simulated by :mod:`companion.formation.recheck` (the exact,
uncapped law; scipy ``solve_ivp`` LSODA, rtol 1e-10, pair-minimum events). Report fields:
``collisions_fixed_step`` (runs the batch saw at r <= c_ij), ``collisions`` (runs in which any
pair came within its collision distance under the EXACT law: the re-check's touches; equal to
``collisions_fixed_step`` with ``--no-recheck``), ``rechecked_runs``, ``below_resolution_runs``
(gap below what the integrator resolves; E14 certifies them), ``min_margin_exact_m``,
``min_e14_bound_m`` / ``min_e14_log10_bound`` (E14 certified clearance, smallest over the
re-checked runs) and ``recheck`` (one entry per re-checked run).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from datetime import datetime
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from cliutil.jsonio import write_json_atomic
from companion.config import Mission, load_mission
from companion.errors import UserError

DEFAULT_CHUNK = 1000
MIRROR_PERTURBATION_M = 0.01


MODELS = ("paper", "flight")
FLIGHT_CHUNK_MAX = 500


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``simulate`` sub-command."""
    p = subparsers.add_parser(
        "simulate",
        help="simulate a mission over many runs: the paper's loop or the flown one "
        "(--model flight); report.json, plots",
        description="Simulate the paper's double-integrator closed loop for a mission file "
        "(--model paper, the default), or the deployed loop with the emulator's vehicle "
        "response and estimate errors (--model flight: the companion's own command path, "
        "zero-order hold, neighbour delay; runs split over --workers processes). "
        "One run starts from the configured starts; N > 1 runs from seeded random starts; "
        "--mirror from the mirrored target plus a 1 cm perturbation. Runs that come within the "
        "barrier epsilon of contact are re-simulated with the exact (uncapped) law by an "
        "adaptive stiff integrator: report 'collisions' counts runs where the exact law brings "
        "a pair to r <= c_ij, 'collisions_fixed_step' those the fixed-step batch saw.",
    )
    p.add_argument("mission", help="mission file (TOML)")
    p.add_argument("--model", default="paper", metavar="{paper,flight}",
                   help="paper: the paper's double-integrator loop (default); flight: the "
                   "deployed loop with the emulator's vehicle response and estimate errors")
    p.add_argument("--response", default=None, metavar="NAME",
                   help="--model flight: vehicle response, ideal, realistic, px4_sih or "
                   "arducopter (default: the mission's [vehicle] response)")
    p.add_argument("--autopilot", default=None, metavar="{px4,ardupilot}",
                   help="--model flight: autopilot flavour (default: the mission's)")
    p.add_argument("--estimate", default=None, metavar="NAME",
                   help="--model flight: estimate errors, auto, none, px4_ekf2 or "
                   "ardupilot_ekf3 (default: the mission's [vehicle] estimate)")
    p.add_argument("--workers", type=int, default=None,
                   help="--model flight: worker processes (default: min(2, CPUs, chunks))")
    p.add_argument("--runs", type=int, default=1, help="number of runs (default 1)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--mirror", action="store_true",
                   help="start from the mirror image of the target (+ seeded 1 cm noise)")
    p.add_argument("--starts", default="auto", metavar="{auto,configured,random}",
                   help="where the runs start: configured = every run from the mission's "
                   "starts (with --model flight each run draws its own biases and estimate "
                   "errors: the spread one flight of `sim-bridge fly` is a draw from); random "
                   "= uniform in a cube (--half-width); auto (default) = configured for "
                   "--runs 1, random otherwise")
    p.add_argument("--duration", type=float, default=None,
                   help="simulated seconds per run (default: mission.duration_s)")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default: a fresh folder under runs/)")
    p.add_argument("--dt", type=float, default=None,
                   help="sampling grid of the figures and step of the fixed-step integrator "
                   "(and of its guarded substeps near contact), s (default 0.01; --model paper "
                   "only)")
    p.add_argument("--integrator", choices=("adaptive", "rk4"), default=None,
                   help="--model paper: adaptive = Dormand-Prince 5(4) with a step per run "
                   "(rtol 1e-8), the guarded RK4 near contact (default); rk4 = fixed-step RK4 "
                   "at --dt everywhere")
    p.add_argument("--half-width", type=float, default=None,
                   help="half-width of the random start cube, m (default 3 x (N/4)^(1/3))")
    p.add_argument("--saturate", action="store_true",
                   help="limit |u| to limits.max_accel_mps2 (priority saturation, repulsion "
                   "first); default: the unsaturated law, as in the paper")
    p.add_argument("--chunk", type=int, default=None,
                   help=f"runs simulated at once (default {DEFAULT_CHUNK}; --model flight: "
                   f"runs / workers, at most {FLIGHT_CHUNK_MAX})")
    p.add_argument("--no-plots", action="store_true", help="do not write PNG plots")
    p.add_argument("--no-recheck", action="store_true",
                   help="skip the exact-law re-check of near-contact runs (faster; then "
                   "'collisions' counts the fixed-step batch's touches)")
    p.add_argument("--recheck-below", type=float, default=None, metavar="M",
                   help="re-check runs whose batch min margin r - c is <= M metres (default: "
                   "the barrier epsilon used, below which the batch's force is capped)")
    p.set_defaults(func=handle)


def _check_args(args: argparse.Namespace) -> None:
    if args.model not in MODELS:
        raise UserError(f"--model: unknown {args.model!r}; use --model paper or --model flight")
    if args.model == "paper":
        for opt in ("response", "autopilot", "estimate", "workers"):
            if getattr(args, opt) is not None:
                raise UserError(f"--{opt}: only with --model flight; add --model flight")
    if args.runs < 1:
        raise UserError(f"--runs: {args.runs} is not a run count; use --runs 1 or more")
    if args.duration is not None and not (0.0 < args.duration <= 3600.0):
        raise UserError(f"--duration: {args.duration:g} s is out of range; use 0 < T <= 3600")
    if args.model == "flight":
        for opt, given in (("dt", args.dt is not None), ("saturate", args.saturate),
                           ("integrator", args.integrator is not None),
                           ("no-recheck", args.no_recheck),
                           ("recheck-below", args.recheck_below is not None)):
            if given:
                raise UserError(f"--{opt}: only with --model paper (the flight model steps at "
                                "the mission's rate_hz and always saturates); drop it")
    if args.dt is None:
        args.dt = 0.01
    if args.integrator is None:
        args.integrator = "adaptive"
    if not (1e-4 <= args.dt <= 0.1):
        raise UserError(f"--dt: {args.dt:g} s is out of range; use 0.0001 <= dt <= 0.1")
    if args.chunk is not None and args.chunk < 1:
        raise UserError(f"--chunk: {args.chunk} is not a run count; use --chunk 1 or more")
    if args.recheck_below is not None and not (0.0 <= args.recheck_below <= 100.0):
        raise UserError(f"--recheck-below: {args.recheck_below:g} m is out of range; "
                        "use 0 .. 100")
    if args.half_width is not None and not (0.5 <= args.half_width <= 1000.0):
        raise UserError(f"--half-width: {args.half_width:g} m is out of range; use 0.5 .. 1000")


def default_out_dir(mission: Mission, root: Path = Path("runs")) -> Path:
    """A fresh folder ``runs/simulate-<name>-<YYYYmmdd-HHMMSS>[-k]``."""
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    base = root / f"simulate-{mission.mission.name}-{stamp}"
    out, k = base, 1
    while out.exists():
        k += 1
        out = base.with_name(f"{base.name}-{k}")
    return out


def initial_positions(mission: Mission, spec, runs: int, seed: int, mirror: bool,
                      half_width_m: float | None = None,
                      min_gap_m: float = 0.1, starts: str = "auto") -> tuple[np.ndarray, str]:
    """(runs, N, 3) start positions (ENU m) and a short description of how they were made.

    ``starts``: ``configured`` (every run from the mission's starts), ``random`` or ``auto``
    (configured for one run, random otherwise). Random starts keep every pair more than
    c_ij + ``min_gap_m`` apart."""
    from companion.formation import batch

    if starts not in ("auto", "configured", "random"):
        raise UserError(f"--starts: unknown {starts!r}; use auto, configured or random")
    configured = mission.starts_enu_m()
    centre = configured.mean(axis=0)
    if mirror:
        try:
            q0 = batch.mirror_start(spec, runs=runs, seed=seed,
                                    perturbation_m=MIRROR_PERTURBATION_M)
        except ValueError as exc:
            raise UserError(f"{mission.path}: formation: {exc}; --mirror needs a shape") from None
        q0 = q0 - q0.reshape(-1, 3).mean(axis=0) + centre
        return q0, f"mirror of the target + N(0, {MIRROR_PERTURBATION_M} m) (seed {seed})"
    if starts == "configured" or (starts == "auto" and runs == 1):
        how = "configured starts" + (f" (x {runs} runs)" if runs > 1 else "")
        return np.repeat(configured[None], runs, axis=0), how
    hw = half_width_m if half_width_m is not None else 3.0 * max(1.0, (spec.n / 4.0) ** (1 / 3))
    try:
        q0 = batch.random_starts(spec, runs, seed=seed, half_width_m=hw, center_m=centre,
                                 min_gap_m=min_gap_m)
    except ValueError as exc:
        raise UserError(f"--half-width: {exc}; use a larger --half-width") from None
    gap = f", pairs > c + {min_gap_m:.2f} m" if min_gap_m != 0.1 else ""
    return q0, f"uniform random in a cube of half-width {hw:.2f} m (seed {seed}{gap})"


def _concat(results: list) -> object:
    """Merge per-chunk BatchResults into one (trajectory of the first chunk)."""
    if len(results) == 1:
        return results[0]
    first = results[0]
    merged = {}
    for f in dataclasses.fields(first):
        vals = [getattr(r, f.name) for r in results]
        if isinstance(vals[0], np.ndarray):
            merged[f.name] = np.concatenate(vals)
        elif f.name == "refined_steps":
            merged[f.name] = int(sum(vals))
        else:
            merged[f.name] = vals[0]
    return type(first)(**merged)


def handle(args: argparse.Namespace) -> int:
    """Run the simulation, print the summary, write report.json (and plots for one run)."""
    from companion.formation import batch

    _check_args(args)
    if args.model == "flight":
        from companion.commands.simulate_flight import handle_flight

        return handle_flight(args)
    if args.chunk is None:
        args.chunk = DEFAULT_CHUNK
    mission = load_mission(args.mission)
    spec = mission.formation_spec()
    gains = mission.gains()
    duration = args.duration if args.duration is not None else mission.mission.duration_s
    q0, how = initial_positions(mission, spec, args.runs, args.seed, args.mirror,
                                args.half_width, starts=args.starts)
    out = args.out if args.out is not None else default_out_dir(mission)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out: cannot create {out} ({exc.strerror}); choose another folder") \
            from None
    console = Console(highlight=False, stderr=False)
    if not console.is_terminal:
        console = Console(highlight=False, width=120)

    kw = dict(
        duration_s=duration,
        dt_s=args.dt,
        max_accel_mps2=mission.limits.max_accel_mps2 if args.saturate else None,
        distance_tol=mission.phases.converged_distance_tol,
        volume_tol=mission.phases.converged_volume_tol,
        integrator=args.integrator,
    )
    runs = args.runs
    chunks = [(a, min(a + args.chunk, runs)) for a in range(0, runs, args.chunk)]
    results = []
    t0 = time.perf_counter()
    with Progress(
        TextColumn("[bold]simulate[/] {task.description}"), BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"), TimeElapsedColumn(), TimeRemainingColumn(),
        console=Console(stderr=True), transient=True, disable=runs * duration < 200.0,
    ) as progress:
        task = progress.add_task(f"{runs} run(s) x {duration:g} s", total=len(chunks) * 1000)
        for k, (a, b) in enumerate(chunks):
            def cb(step: int, steps: int, k: int = k) -> None:
                progress.update(task, completed=k * 1000 + int(1000 * step / max(steps, 1)))

            res = batch.simulate(spec, gains, q0[a:b],
                                 record_run=0 if (runs == 1 and k == 0) else None,
                                 progress=cb, **kw)
            results.append(res)
    wall = time.perf_counter() - t0
    res = _concat(results)
    summary = res.summary()
    failed = np.flatnonzero(~res.converged)
    report = {
        **summary,
        "mission": mission.mission.name,
        "mission_file": str(mission.path),
        "agents": spec.n,
        "seed": args.seed,
        "mirror": bool(args.mirror),
        "start": how,
        "duration_s": float(res.duration_s),
        "dt_s": float(res.dt_s),
        "integrator": res.integrator,
        "saturation_mps2": kw["max_accel_mps2"],
        "gains": dataclasses.asdict(gains),
        "distance_tol": kw["distance_tol"],
        "volume_tol": kw["volume_tol"],
        "max_final_speed_mps": float(res.final_speed_mps.max()),
        "failed_runs": [int(i) for i in failed[:100]],
        "wall_time_s": round(wall, 3),
    }
    report.update(_recheck(args, spec, gains, q0, res, kw, duration))
    plots: list[Path] = []
    if runs == 1 and not args.no_plots and res.trajectory is not None:
        from companion.plots import plot_run

        title = mission.mission.name + (" (mirror start)" if args.mirror else "")
        plots = plot_run(res.trajectory, spec, out, title=title)
        report["plots"] = [p.name for p in plots]
    write_json_atomic(out / "report.json", report)  # strict JSON: non-finite -> null
    print_summary(console, report, out)
    return 0


def _recheck(args: argparse.Namespace, spec, gains, q0: np.ndarray, res, kw: dict,
             duration: float) -> dict:
    """Exact-law re-check of the runs near contact (report fields, see the module docstring)."""
    fixed = int(res.collision.sum())
    if args.no_recheck or kw["max_accel_mps2"] is not None:
        why = "--no-recheck" if args.no_recheck else "saturated law (--saturate)"
        return {"collisions_fixed_step": fixed, "collisions": fixed, "recheck": None,
                "recheck_skipped": why, "rechecked_runs": 0}
    from companion.formation import recheck

    thr = args.recheck_below if args.recheck_below is not None else res.barrier_epsilon_used_m
    idx = recheck.runs_to_recheck(res.min_margin_m, thr)
    t0 = time.perf_counter()
    out = recheck.recheck_runs(spec, gains, q0, idx, duration_s=duration,
                               distance_tol=kw["distance_tol"], volume_tol=kw["volume_tol"])
    wall = time.perf_counter() - t0
    rest = np.ones(len(res.min_margin_m), bool)
    rest[idx] = False
    margins = [r.min_margin_m for r in out if np.isfinite(r.min_margin_m)]
    margins += [float(res.min_margin_m[rest].min())] if rest.any() else []
    return {
        "collisions_fixed_step": fixed,
        "collisions": int(sum(r.touches for r in out)),
        "rechecked_runs": len(out),
        "recheck_threshold_m": float(thr),
        "below_resolution_runs": int(sum(r.status == "below_resolution" for r in out)),
        "incomplete_rechecks": int(sum(r.status == "incomplete" for r in out)),
        "rechecked_converged": int(sum(r.converged for r in out)),
        "rechecked_wrong_orientation": int(sum(r.wrong_orientation for r in out)),
        "min_margin_exact_m": min(margins) if margins else None,
        "min_e14_bound_m": min(r.e14.bound_m for r in out) if out else None,
        "min_e14_log10_bound": _finite_or_none(min(r.e14.log10_bound for r in out))
        if out else None,
        "recheck_method": "scipy solve_ivp LSODA rtol 1e-10 atol 1e-13, exact uncapped law",
        "recheck_wall_time_s": round(wall, 3),
        "recheck": [r.as_dict() for r in out],
    }


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def print_summary(console: Console, report: dict, out: Path) -> None:
    """Print the report's main figures as a rich table."""
    def f(v, fmt="{:.4g}"):
        return "-" if v is None else fmt.format(v)

    t = Table(title=f"{report['mission']}: {report['runs']} run(s), {report['start']}",
              title_justify="left")
    t.add_column("figure")
    t.add_column("value", justify="right")
    runs = report["runs"]
    t.add_row("converged", f"{report['converged']}/{runs}")
    t.add_row("wrong orientation (mirror)", f"{report['wrong_orientation']}/{runs}")
    label = ("collisions, exact law (r <= c_ij)" if report.get("recheck") is not None
             else "collisions, fixed step, not re-checked (r <= c_ij)")
    t.add_row(label, f"{report['collisions']}/{runs}")
    t.add_row("touches in the fixed-step batch", f"{report['collisions_fixed_step']}/{runs}")
    if report.get("recheck") is not None:
        t.add_row("re-checked runs (exact law) / below resolution",
                  f"{report['rechecked_runs']} / {report['below_resolution_runs']}")
        t.add_row("min margin, exact law m", f(report["min_margin_exact_m"], "{:.3g}"))
        t.add_row("min E14 bound m (log10)",
                  f"{f(report['min_e14_bound_m'], '{:.3g}')} "
                  f"({f(report['min_e14_log10_bound'], '{:.1f}')})")
    t.add_row("median convergence time s", f(report["median_convergence_time_s"], "{:.2f}"))
    t.add_row("max convergence time s", f(report.get("max_convergence_time_s"), "{:.2f}"))
    t.add_row("max final distance error m", f(report["max_final_distance_error_m"], "{:.2e}"))
    t.add_row("max final volume error m^3", f(report["max_final_volume_error_m3"], "{:.2e}"))
    t.add_row("min margin r - c m (fixed-step batch)", f(report["min_margin_m"], "{:.4f}"))
    t.add_row("simulated s per run / dt s", f"{report['duration_s']:g} / {report['dt_s']:g}")
    t.add_row("wall time s (batch)", f"{report['wall_time_s']:.2f}")
    if report.get("recheck_wall_time_s") is not None:
        t.add_row("wall time s (re-check)", f"{report['recheck_wall_time_s']:.2f}")
    console.print(t)
    console.print(f"report: {out / 'report.json'}")
    for p in report.get("plots", []):
        console.print(f"plot: {out / p}")
