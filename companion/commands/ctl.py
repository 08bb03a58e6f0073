"""`companion ctl MISSION land|abort`: send an operator command to every agent over Zenoh.

``land``: every companion lands through its autopilot's land mode (the mission fails).
``abort``: every companion stops commanding at once and puts its autopilot in Hold; the
pilot / ground station is in charge. Exit 0 if at least one agent was reached, 1 if none.
"""

from __future__ import annotations

import argparse

from companion.errors import UserError


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``ctl`` sub-command."""
    p = subparsers.add_parser(
        "ctl",
        help="send an operator command (land, abort) to the companions of a mission",
        description="Send an operator command to every companion of MISSION over Zenoh.",
    )
    p.add_argument("mission", help="mission file (TOML)")
    p.add_argument("command", choices=("land", "abort"), help="land | abort")
    p.add_argument("--zenoh-base-port", type=int, default=None, help="override base_port")
    p.add_argument("--agent", type=int, default=0, help="only this agent (default: all)")
    p.add_argument("--timeout", type=float, default=3.0, help="wait for the agents (s)")
    p.add_argument(
        "--keys", default=None, metavar="DIR",
        help="secure mesh with the fleet keys in DIR (overrides [transport] keys_dir)",
    )  # fmt: skip
    p.add_argument(
        "--identity", default="", metavar="NAME",
        help="operator identity on a secure mesh (default: the first [transport] operators)",
    )  # fmt: skip
    p.set_defaults(func=handle)


def handle(args: argparse.Namespace) -> int:
    """Send the command; print which agents were reached."""
    from companion.commands.keys import use_keys_dir
    from companion.config import load_mission
    from companion.mesh.mesh import mesh_identity, send_operator_command

    mission = load_mission(args.mission)
    mesh_identity(mission, None, args.keys, args.identity)  # UserError: a bad key file
    use_keys_dir(mission, args.keys)
    ids = [int(a.id) for a in mission.agents]
    if args.agent and args.agent not in ids:
        raise UserError(f"--agent: no agent {args.agent} in {args.mission}; use one of {ids}")
    reached = send_operator_command(
        mission,
        args.command,
        target=args.agent,
        base_port_override=args.zenoh_base_port,
        timeout_s=args.timeout,
        operator=args.identity,
    )
    if not reached:
        print(f"companion ctl: no agent of {mission.mission.name} reachable; nothing sent")
        return 1
    missing = sorted(set(ids if not args.agent else [args.agent]) - reached)
    print(
        f"companion ctl: {args.command} sent to agents {sorted(reached)}"
        + (f"; not reached: {missing}" if missing else "")
    )
    return 0
