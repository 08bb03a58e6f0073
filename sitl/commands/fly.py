"""`sim-bridge fly MISSION`: N emulated vehicles + N companions, live progress, report."""

from __future__ import annotations

import argparse
from pathlib import Path

from cliutil import UserError


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``fly`` sub-command."""
    p = subparsers.add_parser(
        "fly",
        help="fly a mission in multi-process SITL (emulated vehicles + companions) and report",
        description=(
            "Start one emulated vehicle and one companion per agent of MISSION, show live "
            "progress, stop everything at the end (success, failure, timeout, Ctrl-C) and write "
            "report.json, plots and every process's log to the run directory. Exit status 0 "
            "only if the mission succeeded (converged, right volume signs, no collision, every "
            "agent landed and disarmed)."
        ),
    )
    p.add_argument("mission", type=Path, help="mission file (TOML)")
    p.add_argument(
        "--out", type=Path, default=None, metavar="DIR",
        help="run directory (default: a fresh folder runs/<mission>-<time>)",
    )  # fmt: skip
    p.add_argument(
        "--autopilot", choices=("px4", "ardupilot"), default=None,
        help="emulated autopilot flavour (default: the mission's [vehicle] autopilot)",
    )  # fmt: skip
    p.add_argument(
        "--response", default=None, metavar="NAME",
        help="emulated vehicle response: ideal, realistic (like the flavour's real autopilot), "
        "px4_sih or arducopter (default: the mission's [vehicle] response)",
    )  # fmt: skip
    p.add_argument(
        "--estimate", choices=("auto", "none", "px4_ekf2", "ardupilot_ekf3"), default=None,
        help="emulated state-estimate errors (default: the mission's [vehicle] estimate, auto: "
        "none with the ideal response, the flavour's EKF with any other)",
    )  # fmt: skip
    p.add_argument(
        "--seed", type=int, default=None, metavar="N",
        help="seed of the estimate errors, 0..999999 (default: the mission's [vehicle] seed); "
        "each vehicle's noise is derived from it and its instance",
    )  # fmt: skip
    p.add_argument(
        "--timing", choices=("auto", "real", "fast"), default=None,
        help="emulated start-up/switch timing: real (like the real autopilot: PX4 healthy after "
        "~4 s, ArduCopter after ~41 s), fast (healthy at once), auto (fast for the ideal "
        "response, else real); default: the mission's [vehicle] timing",
    )  # fmt: skip
    p.add_argument(
        "--timeout", type=float, default=None, metavar="S",
        help="bound on the whole run in seconds (default: the mission's phase timeouts, "
        "formation duration and hold, plus 30 s)",
    )  # fmt: skip
    p.add_argument(
        "--instance-base", type=int, default=0, metavar="B",
        help="emulator instance of the first agent (agent index i uses instance B+i, MAVLink "
        "port 14540+B+i, or 15500+B+i from instance 40 on); default 0",
    )  # fmt: skip
    p.add_argument(
        "--zenoh-base-port", type=int, default=None, metavar="P",
        help="Zenoh listen port of the first agent, passed to the companions (default: the "
        "mission's [transport] base_port)",
    )  # fmt: skip
    p.add_argument(
        "--vehicles-in-one-process", action="store_const", const=True, default=None,
        dest="vehicles_in_one_process",
        help="run all emulated vehicles in one `sim-bridge swarm` process (default: auto, one "
        "process from 8 agents at a 100 Hz emulator tick, else one process per vehicle)",
    )  # fmt: skip
    p.add_argument(
        "--vehicle-per-process", action="store_const", const=False,
        dest="vehicles_in_one_process",
        help="one `sim-bridge vehicle` process per agent, whatever the agent count",
    )  # fmt: skip
    p.add_argument(
        "--vehicle-tick-hz", type=float, default=None, metavar="HZ",
        help="emulator tick rate, 50..2000 (default: 250, or 100 in the automatic one-process "
        "mode)",
    )  # fmt: skip
    p.add_argument(
        "--secure", action="store_true",
        help="authenticated mesh: Zenoh over mutual TLS with per-agent certificates and access "
        "control (agent i publishes only its own keys, only the operator commands); the fleet "
        "keys are created in DIR/keys unless the mission has [transport] security = \"tls\"",
    )  # fmt: skip
    p.add_argument(
        "--vehicle-args", action="append", default=[], metavar="ID=ARGS",
        help="extra `sim-bridge vehicle` options for agent ID's emulator (shell-quoted, "
        "repeatable), e.g. --vehicle-args '2=--link-loss 0.2 --link-fault-at usr1'; needs one "
        "emulator process per vehicle",
    )  # fmt: skip
    p.add_argument(
        "--hosts", type=int, default=1, metavar="K",
        help="rehearse a multi-computer deployment: K hosts as Linux network namespaces (needs "
        "root), one `companion router` each (routers connected to each other), the agents split "
        "across them, companions in Zenoh client mode under their host's router; default 1: "
        "one host, peer mesh on loopback",
    )  # fmt: skip
    p.add_argument(
        "--kill-router-at", nargs=2, default=None, metavar=("S", "HOST"),
        help="fault, with --hosts: SIGKILL the router of HOST (1..K) S seconds after every "
        "agent reached FORMATION",
    )  # fmt: skip
    p.add_argument(
        "--companions-per-process", type=int, default=1, metavar="K",
        help="SITL only: host K companions in one OS process (each agent keeps its own Zenoh "
        "session and MAVLink link and learns about the others only through Zenoh); default 1, "
        "one `companion run` process per drone, as deployed",
    )  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no live progress table")
    p.add_argument("--no-plots", action="store_true", help="write report.json only")
    p.set_defaults(func=run)


def parse_vehicle_args(items: list[str]) -> dict[int, list[str]]:
    """``--vehicle-args ID=ARGS`` items -> {agent id: [arg, ...]} (UserError on bad input)."""
    import shlex

    out: dict[int, list[str]] = {}
    for item in items:
        head, sep, rest = item.partition("=")
        try:
            agent = int(head)
            words = shlex.split(rest)
        except ValueError:
            agent, words = -1, []
        if not sep or agent < 1 or not words:
            raise UserError(f"--vehicle-args: {item!r} is not ID=ARGS; e.g. --vehicle-args "
                            "'2=--link-loss 0.2'")
        out.setdefault(agent, []).extend(words)
    return out


def parse_kill_router(item: list[str] | None) -> tuple[float | None, int | None]:
    """``--kill-router-at S HOST`` -> (S seconds, host), or (None, None) without it."""
    if item is None:
        return None, None
    try:
        at, host = float(item[0]), int(item[1])
    except ValueError:
        at, host = -1.0, 0
    if not at >= 0 or host < 1:
        raise UserError(f"--kill-router-at {' '.join(item)}: give S HOST, S >= 0 seconds after "
                        "the formation started and HOST 1..K, e.g. --kill-router-at 5 1")
    return at, host


def run(args: argparse.Namespace) -> int:
    """Handler: fly, print the summary, return 0 on success, 1 on failure, 130 if interrupted."""
    import sys

    from flightmodel.response import RESPONSES
    from sitl.launcher import FlyOptions, fly, summary_lines

    if args.response is not None and args.response not in RESPONSES:
        raise UserError(f"--response: {args.response!r} unknown; use one of "
                        f"{', '.join(RESPONSES)}")
    if not args.mission.is_file():
        raise UserError(f"{args.mission}: file not found; give a mission .toml file")
    vehicle_args = parse_vehicle_args(args.vehicle_args)
    opts = FlyOptions(
        mission_path=args.mission,
        out_dir=args.out,
        autopilot=args.autopilot,
        response=args.response,
        estimate=args.estimate,
        seed=args.seed,
        timing=args.timing,
        timeout_s=args.timeout,
        instance_base=args.instance_base,
        zenoh_base_port=args.zenoh_base_port,
        progress="off" if args.no_progress else ("live" if sys.stdout.isatty() else "lines"),
        vehicles_in_one_process=args.vehicles_in_one_process,
        vehicle_tick_hz=args.vehicle_tick_hz,
        plots=not args.no_plots,
        secure=args.secure,
        vehicle_args=vehicle_args,
        companions_per_process=args.companions_per_process,
    )
    kill_at, kill_host = parse_kill_router(args.kill_router_at)
    if args.hosts != 1 and args.companions_per_process != 1:
        raise UserError("--hosts with --companions-per-process: not supported together; each "
                        "namespaced host runs one companion process per drone (drop one option)")
    if args.hosts != 1 or kill_host is not None:
        from sitl.hosts import HostsOptions, fly_hosts, host_lines

        if kill_host is not None and args.hosts < 2:
            raise UserError("--kill-router-at: needs --hosts K with K >= 2 (routers exist only "
                            "then)")
        hopts = HostsOptions(args.hosts, kill_at, kill_host)
        result = fly_hosts(opts, hopts, echo=lambda s: print(s, flush=True))
        extra_lines = host_lines(result.report)
    else:
        result = fly(opts, echo=lambda s: print(s, flush=True))
        extra_lines = []
    for line in summary_lines(result.report, result.out_dir, result.plots):
        print(line, flush=True)
    for line in extra_lines:
        print(line, flush=True)
    if result.exit_code != 0:
        print(f"sim-bridge fly: {result.reason}", file=sys.stderr, flush=True)
    return result.exit_code
