"""`sim-bridge report DIR`: recompute report.json and redraw the plots from a run's logs;
with ``--export mcap|csv``, write the logs for Foxglove or PlotJuggler instead (sitl.export)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from cliutil import UserError


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``report`` sub-command."""
    p = subparsers.add_parser(
        "report",
        help="redraw report.json and the plots of a `sim-bridge fly` run from its logs",
    )
    p.add_argument("run_dir", type=Path, metavar="DIR", help="run directory of `sim-bridge fly`")
    p.add_argument(
        "--mission", type=Path, default=None,
        help="mission file (default: DIR/mission.toml, the copy the run kept)",
    )  # fmt: skip
    p.add_argument("--no-plots", action="store_true", help="write report.json only")
    p.add_argument(
        "--export", default=None, metavar="mcap|csv",
        help="write the flight logs (and truth logs) instead of the report: mcap = one MCAP file "
             "for Foxglove (default DIR/flight.mcap), csv = a CSV set for PlotJuggler (default "
             "folder DIR/csv/); report.json and the plots are left as they are (docs/logs.md)",
    )  # fmt: skip
    p.add_argument(
        "--export-out", type=Path, default=None, metavar="PATH",
        help="where --export writes: the .mcap file (or a folder to put flight.mcap in), or the "
             "CSV folder",
    )  # fmt: skip
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Handler: 0 if the run in DIR was a success, 1 if not, 2 on bad input."""
    from sitl.launcher import load_for_flight, make_report, summary_lines

    d: Path = args.run_dir
    if args.export is not None:
        return _export(args)
    if args.export_out is not None:
        raise UserError(f"--export-out {args.export_out}: needs --export mcap or --export csv")
    if not d.is_dir():
        raise UserError(f"{d}: not a directory; give the run directory of `sim-bridge fly`")
    mission_path = args.mission or d / "mission.toml"
    if not mission_path.is_file():
        raise UserError(f"{mission_path}: file not found; pass --mission MISSION")
    from sitl.hosts import HOST_REPORT_KEYS

    mission, geometry = load_for_flight(mission_path)
    old: dict = {}
    if (d / "report.json").is_file():
        try:
            old = json.loads((d / "report.json").read_text())
        except ValueError:
            old = {}
    codes: dict[int, int | None] | None = None
    if (d / "pids.json").is_file():
        try:
            procs = json.loads((d / "pids.json").read_text()).get("processes", [])
            codes = {
                int(p["agent"]): (None if p.get("stopped_by_launcher") else p.get("exit_code"))
                for p in procs
                if p.get("role") == "companion" and p.get("agent") is not None
            }
        except (ValueError, KeyError, TypeError):
            codes = None
    # Keep the launcher's own reason (timeout, interrupted, a process died) from the first report.
    launcher_reason = old.get("launcher_reason")
    keep = {
        k: old[k]
        for k in (
            "response",
            "estimate",
            "seed",
            "wall_time_s",
            "timeout_s",
            "instance_base",
            "zenoh_base_port",
            "vehicles_in_one_process",
            *HOST_REPORT_KEYS,  # a --hosts flight (sitl.hosts)
        )
        if k in old
    }
    autopilot = old.get("autopilot") or mission.vehicle.autopilot
    report, plots = make_report(
        d, mission, geometry, autopilot, codes, launcher_reason, plots=not args.no_plots,
        extra={**keep, "out_dir": str(d), "launcher_reason": launcher_reason},
    )  # fmt: skip
    for line in summary_lines(report, d, plots):
        print(line)
    return 0 if report["success"] else 1


def _export(args: argparse.Namespace) -> int:
    """``--export``: write the MCAP file or the CSV set, print what was written; exit 0."""
    from sitl.export import export_run

    res = export_run(args.run_dir, args.export, args.export_out, args.mission)
    for note in res.notes:
        print(f"note: {note}")
    what = "messages" if str(args.export).strip().lower() == "mcap" else "rows"
    print(f"export: {res.path} ({res.agents} agents, {res.truth_agents} truth logs, "
          f"{res.messages} {what}, {res.seconds:.2f} s)")
    return 0
