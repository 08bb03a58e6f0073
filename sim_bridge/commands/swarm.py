"""`sim-bridge swarm`: run N emulated quadcopters in ONE process (one real-time loop)."""

from __future__ import annotations

import argparse

from cliutil import UserError
from sim_bridge.commands.vehicle import (
    _int,
    add_vehicle_options,
    check_ports,
    open_vehicles,
    run_loop,
    signing_keys,
    truth_log_paths,
    vehicle_options,
)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``swarm`` sub-command."""
    p = subparsers.add_parser(
        "swarm",
        help="run N emulated quadcopters in one process (instances B..B+N-1) until a signal",
    )
    p.add_argument("--count", default=None, metavar="N", help="number of vehicles (1..200)")
    p.add_argument("--instance-base", default="0", metavar="B",
                   help="first instance number (default 0): vehicle k is instance B+k")
    p.add_argument("--homes", default=None, metavar="LAT,LON,ALT;...",
                   help="one home per vehicle, ';'-separated (default: --home for all)")
    p.add_argument("--truth-log", default=None, metavar="PATH;...",
                   help="ground-truth JSON-lines files: one per vehicle (';'-separated), or one "
                   "path containing {instance}")
    add_vehicle_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Handler: run the vehicles until SIGINT/SIGTERM; 0 on a clean stop."""
    from sim_bridge.vehicle import parse_home

    if args.count is None:
        raise UserError("--count: required; give the number of vehicles, e.g. --count 4")
    n = _int(args.count, "--count", 1, 200, "give 1..200 vehicles")
    base = _int(args.instance_base, "--instance-base", 0, 254, "give 0..254")
    if base + n - 1 > 254:
        raise UserError(f"--count: instances {base}..{base + n - 1} exceed 254; lower it")
    opts = vehicle_options(args)
    homes = None
    if args.homes is not None:
        items = [h for h in args.homes.split(";") if h.strip()]
        if len(items) != n:
            raise UserError(f"--homes: {len(items)} homes for --count {n}; give one per vehicle")
        homes = []
        for k, item in enumerate(items):
            try:
                homes.append(parse_home(item))
            except ValueError as exc:
                raise UserError(f"--homes: vehicle {k}: {exc}; give LAT,LON,ALT") from None
    instances = list(range(base, base + n))
    check_ports(instances, opts["gcs_port"])
    truths = truth_log_paths(args.truth_log, instances)
    opts["signing_keys"] = signing_keys(args.signing_key, instances)
    vehicles = open_vehicles(instances, opts, homes, truths)
    from sim_bridge.ports import api_ports

    spans = []
    for lo, hi in ((base, min(base + n, 40)), (max(base, 40), base + n)):
        if lo < hi:
            (b0, t0), (b1, t1) = api_ports(lo), api_ports(hi - 1)
            spans.append(f"127.0.0.1:{b0}..{b1} -> 127.0.0.1:{t0}..{t1}")
    label = (f"swarm: {n} {opts['autopilot']} vehicles, instances {base}..{base + n - 1} "
             f"(sysid {base + 1}..{base + n}), api {', '.join(spans)}"
             f"{', signed' if opts['signing_keys'] else ''}")
    return run_loop(vehicles, opts, label, f"swarm: {n} vehicles")
