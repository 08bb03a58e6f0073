"""`companion run MISSION --agent ID`: fly one agent's part of a mission (one process per drone).

Exit status: 0 only when the agent's mission completed (formation converged and held, landed
and disarmed); 1 on a mission failure (timeout, failsafe, operator land/abort, a signal);
2 on bad input (mission file, options). SIGTERM/SIGHUP/SIGINT: an airborne vehicle under the
companion's control is put in the autopilot's Hold or LAND (``[phases] on_signal``), the peers
are told (ABORTED), then Zenoh and MAVLink close, the summary line is written, exit 1; a
second signal exits at once (exit 1).
"""

from __future__ import annotations

import argparse
import sys

from companion.errors import UserError


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``run`` sub-command."""
    p = subparsers.add_parser(
        "run",
        help="fly one agent of a mission (companion process)",
        description="Run the companion of one agent: Zenoh mesh, MAVLink offboard control, "
        "mission phases, failsafes, flight log DIR/agent_<id>.jsonl. Exit 0 when the mission "
        "completed, 1 on a mission failure, 2 on bad input.",
    )
    p.add_argument("mission", help="mission file (TOML)")
    p.add_argument("--agent", type=int, required=True, help="agent id ([[agents]] id)")
    p.add_argument(
        "--mavlink",
        default=None,
        help="MAVLink URL of the vehicle (default: the agent's 'mavlink' field, else "
        "udpin://0.0.0.0:(14540 + index))",
    )
    p.add_argument("--log", default=".", help="flight-log directory (default: .)")
    p.add_argument(
        "--zenoh-base-port",
        type=int,
        default=None,
        help="override [transport] base_port (agent index i listens on base + i)",
    )
    p.add_argument(
        "--response",
        default=None,
        metavar="NAME",
        help="vehicle response the flown command's gain schedule assumes (ideal, realistic, "
        "px4_sih, arducopter; default: the mission's [vehicle] response)",
    )
    p.add_argument(
        "--autopilot",
        default=None,
        metavar="px4|ardupilot",
        help="autopilot flavour that 'realistic' stands for in the schedule (default: the "
        "mission's [vehicle] autopilot; the link itself detects the flavour)",
    )
    p.set_defaults(func=handle)


def handle(args: argparse.Namespace) -> int:
    """Validate the inputs, then fly; returns the exit status."""
    from companion.config import load_mission

    mission = load_mission(args.mission)
    mission.agent_index(args.agent)  # UserError for an unknown id
    mission.formation_spec()  # UserError for a bad formation
    if args.mavlink is not None:
        from companion.vehicle.link import parse_udp_url

        try:
            parse_udp_url(args.mavlink)
        except ValueError as exc:
            raise UserError(f"--mavlink: {exc}; e.g. udpin://0.0.0.0:14540") from None
    from flightmodel.response import AUTOPILOTS, RESPONSES

    if args.response is not None and args.response not in RESPONSES:
        raise UserError(f"--response: {args.response!r} unknown; use one of {', '.join(RESPONSES)}")
    if args.autopilot is not None and args.autopilot not in AUTOPILOTS:
        raise UserError(f"--autopilot: {args.autopilot!r} unknown; use px4 or ardupilot")
    port = args.zenoh_base_port
    if port is not None and not 1024 <= port <= 65535 - len(mission.agents):
        raise UserError(f"--zenoh-base-port: {port} out of range; use 1024..{65535 - 100}")
    try:
        from companion.agent import run_agent

        return run_agent(mission, args.agent, args.mavlink, args.log, port,
                         response=args.response, autopilot=args.autopilot)
    except OSError as exc:
        raise UserError(f"--log: {args.log}: {exc.strerror}; give a writable directory") from None
    except KeyboardInterrupt:
        print("companion: interrupted", file=sys.stderr)
        return 1
