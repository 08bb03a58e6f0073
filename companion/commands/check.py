"""`companion check MISSION`: validate a mission file and print a human summary.

Exit status 0 when the mission (file, agents, formation) is valid; a bad mission raises
:class:`companion.errors.UserError` (one line on stderr, exit status 2). It also linearises
the flown loop about the target for the mission's ``[vehicle]`` response
(:func:`check_flight_stability`): unstable gains exit 2, thinly damped ones warn.
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from companion.config import Mission, load_mission


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``check`` sub-command."""
    p = subparsers.add_parser(
        "check",
        help="validate a mission file and print its summary",
        description="Validate a mission file (schema, agents, formation: rigidity, "
        "realisability, gains) and print a summary. Exit 0 when valid, 2 otherwise.",
    )
    p.add_argument("mission", help="mission file (TOML), e.g. configs/paper_tetrahedron.toml")
    p.add_argument("--quiet", "-q", action="store_true", help="print only the verdict line")
    p.set_defaults(func=handle)


def handle(args: argparse.Namespace) -> int:
    """Load and validate ``args.mission``; print the summary; return 0 (valid)."""
    mission = load_mission(args.mission)
    spec = mission.formation_spec()
    report = mission.validation_report()
    console = Console(highlight=False)
    if not console.is_terminal:
        console = Console(highlight=False, width=120)
    if not args.quiet:
        print_summary(console, mission, spec, report)
    flight_warnings = check_flight_stability(console, mission, quiet=args.quiet)
    flight_warnings += check_estimate_clearance(console, mission, spec, quiet=args.quiet)
    warnings = mission.warnings + list(getattr(report, "warnings", [])) + flight_warnings
    console.print(
        f"[bold green]valid[/]: {mission.path}: {spec.n} agents, {len(spec.edges)} edges, "
        f"{len(spec.volumes)} volume tuples"
        + (f", {len(warnings)} warning(s)" if warnings else "")
    )
    return 0


#: below this damping ratio of the worst mode the flown loop is called thin (a warning)
THIN_DAMPING = 0.2


def check_flight_stability(console: Console, mission: Mission, quiet: bool = False
                           ) -> list[str]:
    """Linearise the flown loop about the target for the mission's ``[vehicle]`` response
    (:mod:`companion.control.stability`): print the worst mode's damping ratio; UserError
    (exit 2) if it is unstable, a warning (returned) when the damping is thin."""
    from companion.control.setup import flight_setup
    from companion.errors import UserError

    fs = flight_setup(mission)
    v = mission.vehicle
    c = mission.controller
    st = fs.stability
    if st is None:
        if not quiet:
            console.print("flight stability: not computed (the formation has no target shape)")
        return []
    where = f"[vehicle] response {v.response!r} on {v.autopilot}"
    g = fs.gains
    if not quiet:
        console.print(
            f"flight stability ({escape(where)}, law {c.law}): worst mode damping ratio "
            f"{st.zeta:.2f} at {st.omega_radps:.2f} rad/s, slowest decay "
            f"{st.slowest_rate_per_s:.3f} 1/s; size scale {fs.scale:.3g}, schedule factor "
            f"{fs.kappa:.2f} -> flown "
            f"k_a={g.k_a:.3g} k_r={g.k_r:.3g} k_v={g.k_v:.3g} k_d={g.k_d:.3g}"
        )
    if st.zeta > THIN_DAMPING:
        return []
    from companion.control.stability import schedule, stiffness_matrix

    suggestion = ""
    if fs.params.flight and not c.schedule:
        suggestion = "set [controller] schedule = true"
    else:
        best = schedule(stiffness_matrix(mission.formation_spec(), g), fs.loop, 0.3)
        if best.zeta > st.zeta:
            k = best.kappa
            suggestion = (f"scale k_a, k_r, k_v by {k:g} (k_a = {c.k_a * k:.3g}, "
                          f"k_r = {c.k_r * k:.3g}, k_v = {c.k_v * k:.3g})")
        if c.law == "paper":
            suggestion = 'use [controller] law = "flight"' + (
                f", or {suggestion}" if suggestion else "")
        suggestion = suggestion or "raise [controller] k_d or lower k_a and k_v"
    msg = (f"{mission.path}: controller: the flown loop is "
           f"{'unstable' if st.zeta <= 0 else 'thinly damped'} with the {where} (worst mode "
           f"damping ratio {st.zeta:.2f} at {st.omega_radps:.2f} rad/s); {suggestion}")
    if st.zeta <= 0.0:
        raise UserError(msg)
    if not quiet:
        console.print(f"[yellow]warning[/]: {escape(msg)}")
    return [msg]


#: clearance kept against the relative position error of two independent estimates
CLEARANCE_SIGMAS = 3.0


def check_estimate_clearance(console: Console, mission: Mission, spec,
                             quiet: bool = False) -> list[str]:
    """Warn when the target formation's clearance r_ij - c_ij is smaller than
    :data:`CLEARANCE_SIGMAS` x the relative position error of two vehicles' estimates
    (sqrt 2 x the worst horizontal position std of the mission's ``[vehicle] estimate`` model,
    :func:`flightmodel.estimate.expected_figures`): the companions cannot see their true
    positions better than their estimates, so such a formation can touch in truth."""
    from companion.control.setup import relative_position_sigma_m
    from flightmodel.estimate import estimate_params

    v = mission.vehicle
    est = estimate_params(v.estimate, v.autopilot, v.response)
    if not est.enabled or spec.target_enu_m is None:
        return []
    sigma_rel = relative_position_sigma_m(mission)
    q = np.asarray(spec.target_enu_m, float)
    r = np.linalg.norm(q[:, None] - q[None], axis=-1)
    gap = r - np.asarray(spec.collision_distance_m, float)
    np.fill_diagonal(gap, np.inf)
    worst = float(gap.min())
    need = CLEARANCE_SIGMAS * sigma_rel
    if not quiet:
        console.print(f"estimate {est.name}: relative position error ~{sigma_rel:.2f} m (1 sigma); "
                      f"smallest clearance in the target {worst:.2f} m")
    from companion.control.setup import safety_margin_m

    kept = safety_margin_m(mission)
    if worst < kept:
        msg = (f"{mission.path}: formation: the target's smallest clearance r - c = {worst:.2f} m "
               f"is below the {kept:.2f} m the safety filter keeps between two {est.name} "
               f"estimates: the formation cannot converge; widen it to a clearance of at least "
               f"{need:.2f} m or use a better estimate (RTK)")
        if not quiet:
            console.print(f"[yellow]warning[/]: {escape(msg)}")
        return [msg]
    if worst >= need:
        return []
    msg = (f"{mission.path}: formation: the target's smallest clearance r - c = {worst:.2f} m is "
           f"below {CLEARANCE_SIGMAS:g} x the relative error of two {est.name} estimates "
           f"({need:.2f} m): pairs can touch in truth; widen the formation or use a better "
           f"estimate (RTK)")
    if not quiet:
        console.print(f"[yellow]warning[/]: {escape(msg)}")
    return [msg]


def _fmt(v: object, nd: int = 3) -> str:
    return "[" + ", ".join(f"{round(float(x), nd):g}" for x in v) + "]"


def print_summary(console: Console, mission: Mission, spec, report) -> None:
    """Print agents, edges (d_ij, c_ij), non-neighbour pairs, volume tuples, checks, warnings."""
    m = mission.mission
    c = mission.controller
    console.print(f"[bold]{m.name}[/]  ({mission.path})")
    console.print(
        f"origin {m.origin.lat:.6f}, {m.origin.lon:.6f}, {m.origin.alt:.1f} m AMSL; "
        f"rate {m.rate_hz:g} Hz; formation phase <= {m.duration_s:g} s; "
        f"autopilot {mission.vehicle.autopilot} ({mission.vehicle.response})"
    )
    console.print(
        f"gains k_a={c.k_a:g} k_r={c.k_r:g} k_v={c.k_v:g} k_d={c.k_d:g}, volume potential "
        f"{c.volume_potential}"
        + (f" (delta {c.huber_delta_m3:g} m^3)" if c.volume_potential == "pseudo_huber" else "")
        + f"; limits {mission.limits.max_accel_mps2:g} m/s^2, {mission.limits.max_speed_mps:g} m/s"
    )

    starts = mission.starts_enu_m()
    t = Table(title="agents (ENU m)", title_justify="left")
    for col in ("id", "index", "diameter m", "start", "spawn", "mavlink"):
        t.add_column(col)
    for i, a in enumerate(mission.agents):
        t.add_row(
            str(a.id), str(i), f"{a.diameter_m:g}", _fmt(a.start, 3), _fmt(a.spawn, 3),
            mission.mavlink_url(i),
        )
    console.print(t)

    cij = spec.collision_distance_m
    t = Table(title="edges", title_justify="left")
    for col in ("edge", "d_ij m", "c_ij m", "d/c", "r at start m"):
        t.add_column(col, justify="right")
    for e, (i, j) in enumerate(spec.edges):
        d = float(spec.distances_m[e])
        r0 = float(np.linalg.norm(starts[j] - starts[i]))
        t.add_row(spec.edge_label(e), f"{d:.4f}", f"{cij[i, j]:.3f}", f"{d / cij[i, j]:.2f}",
                  f"{r0:.3f}")
    console.print(t)

    non = [(i, j) for i, j in itertools.combinations(range(spec.n), 2) if not spec.is_edge[i, j]]
    if non:
        t = Table(title="non-neighbour pairs (repelled when r < R_ij)", title_justify="left")
        for col in ("pair", "R_ij m", "c_ij m", "r in target m", "r at start m"):
            t.add_column(col, justify="right")
        target = spec.target_enu_m
        for i, j in non:
            rt = "-" if target is None else f"{np.linalg.norm(target[j] - target[i]):.3f}"
            t.add_row(
                f"({spec.ids[i]}, {spec.ids[j]})", f"{spec.repulsion_range_m[i, j]:.3f}",
                f"{cij[i, j]:.3f}", rt, f"{np.linalg.norm(starts[j] - starts[i]):.3f}",
            )
        console.print(t)
    else:
        console.print("non-neighbour pairs: none (complete graph)")

    from companion.formation.volume import signed_volume

    if len(spec.volumes):
        t = Table(title="volume tuples (ordered; right-handed ENU)", title_justify="left")
        for col in ("tuple", "alpha* m^3", "alpha at start m^3", "start sign"):
            t.add_column(col, justify="right")
        for s, tup in enumerate(spec.volumes):
            a0 = float(signed_volume(*(starts[v] for v in tup)))
            a = float(spec.volumes_m3[s])
            sign = "right" if np.sign(a0) == np.sign(a) else "[yellow]mirrored[/]"
            t.add_row(spec.tuple_label(s), f"{a:+.4f}", f"{a0:+.4f}", sign)
        console.print(t)
    else:
        console.print("[yellow]volume tuples: none (the chirality is not pinned)[/]")

    def yn(v: object) -> str:
        if v is None:
            return "unknown"
        return "[green]yes[/]" if v else "[red]no[/]"

    console.print(f"rigid in 3-D: {yn(getattr(report, 'rigid', None))}")
    console.print(f"realisable in 3-D: {yn(getattr(report, 'realisable', None))}")
    notes: list[str] = []
    for attr in ("unique_shape_note", "notes"):
        note = getattr(report, attr, None)
        for n in [note] if isinstance(note, str) else list(note or []):
            if n and n not in notes:
                notes.append(n)
    for n in notes:
        console.print(f"note: {n}")
    for w in mission.warnings + list(getattr(report, "warnings", [])):
        console.print(f"[yellow]warning[/]: {escape(w)}")
