"""`companion router`: a Zenoh router for ground stations (the zenoh library in router mode).

Agents whose mission says ``[transport] mode = "client"`` connect to the router endpoints in
``endpoints``; routers connected to each other (``--connect`` the other router's listen endpoint)
route the agents' states, liveliness tokens and operator commands between their clients. The
options mirror zenohd's: ``-c/--config FILE`` (a zenohd JSON5 config), ``-l/--listen``,
``-e/--connect``; command-line endpoints replace the file's. Multicast scouting is off unless
``--multicast-scouting`` (or ``--multicast-interface IF``) is given or the config file turns it
on. Prints its Zenoh id and endpoints, then one line whenever the set of connected sessions
changes; SIGINT/SIGTERM close the session and exit 0. docs/deploy.md has the field set-ups.
"""

from __future__ import annotations

import argparse
import json
import re
import time
from pathlib import Path
from typing import Any

from companion.errors import UserError

DEFAULT_LISTEN = "tcp/0.0.0.0:7447"
_LOCATOR_RE = re.compile(r"^[a-z-]+/\S+$")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``router`` sub-command."""
    p = subparsers.add_parser(
        "router",
        help="run a Zenoh router (ground station) for agents in client mode",
        description=(
            'Run a Zenoh router: agents with [transport] mode = "client" connect to it, and '
            "routers connected to each other route between their clients. Prints its id and "
            "endpoints; stops cleanly on Ctrl-C or SIGTERM."
        ),
    )
    p.add_argument(
        "-l",
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; default {DEFAULT_LISTEN} "
        "or the config file's)",
    )
    p.add_argument(
        "-e",
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint of another router to connect to, e.g. tcp/192.168.1.11:7447 (repeatable)",
    )
    p.add_argument(
        "-c",
        "--config",
        default=None,
        metavar="FILE",
        help="Zenoh config file (JSON5, as zenohd -c); command-line options override it",
    )
    p.add_argument(
        "--multicast-scouting",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="multicast scouting (default: off, or what the config file says)",
    )
    p.add_argument(
        "--multicast-interface",
        default="",
        metavar="IF",
        help="scout on this interface (e.g. wlan0); implies --multicast-scouting",
    )
    p.add_argument(
        "--duration",
        type=float,
        default=0.0,
        metavar="S",
        help="stop after S seconds (default 0: run until Ctrl-C / SIGTERM)",
    )
    p.set_defaults(func=handle)


def _check_endpoints(endpoints: list[str], option: str) -> list[str]:
    for ep in endpoints:
        if not _LOCATOR_RE.match(ep):
            raise UserError(
                f"{option} {ep!r}: not a Zenoh endpoint; write it as tcp/HOST:PORT "
                "(or udp/, tls/, quic/)"
            )
    return endpoints


def router_config(args: argparse.Namespace) -> Any:
    """The ``zenoh.Config`` of the router: the config file (if any), then the options."""
    import zenoh

    if args.config:
        path = Path(args.config)
        if not path.is_file():
            raise UserError(f"--config {path}: no such file; give a Zenoh JSON5 config file")
        try:
            conf = zenoh.Config.from_file(str(path))
        except Exception as exc:  # noqa: BLE001 - zenoh raises ZError or ValueError types
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise UserError(f"--config {path}: not a valid Zenoh config: {msg}") from None
    else:
        conf = zenoh.Config()

    def insert(key: str, value: Any, what: str) -> None:
        try:
            conf.insert_json5(key, json.dumps(value))
        except Exception as exc:  # noqa: BLE001
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise UserError(f"{what}: {value!r} rejected by zenoh: {msg}") from None

    insert("mode", "router", "mode")
    if args.listen is not None:
        insert("listen/endpoints", _check_endpoints(args.listen, "--listen"), "--listen")
    elif not args.config:
        insert("listen/endpoints", [DEFAULT_LISTEN], "--listen")
    if args.connect is not None:
        insert("connect/endpoints", _check_endpoints(args.connect, "--connect"), "--connect")
    multicast = args.multicast_scouting
    if args.multicast_interface:
        if multicast is False:
            raise UserError(
                "--multicast-interface needs multicast scouting; drop --no-multicast-scouting"
            )
        multicast = True
        insert("scouting/multicast/interface", args.multicast_interface, "--multicast-interface")
    if multicast is None and json.loads(conf.get_json("scouting/multicast/enabled")) is None:
        multicast = False  # not in the file either: off (field links are explicit endpoints)
    if multicast is not None:
        insert("scouting/multicast/enabled", bool(multicast), "--multicast-scouting")
    return conf


def _endpoints(conf: Any, key: str) -> list[str]:
    """Endpoints of ``listen``/``connect`` as the router uses them (a per-mode dict or a list)."""
    value = json.loads(conf.get_json(f"{key}/endpoints"))
    if isinstance(value, dict):
        value = value.get("router", [])
    return [str(v) for v in value or []]


def _sessions(session: Any) -> dict[str, str]:
    """Connected Zenoh sessions: zid -> what ("router", "peer", "client")."""
    out: dict[str, str] = {}
    for t in session.info.transports():
        out[str(t.zid)] = str(t.whatami).lower().rsplit(".", 1)[-1]
    return out


def handle(args: argparse.Namespace) -> int:
    """Open the router session, print its id and endpoints, run until a signal (or --duration)."""
    import zenoh

    from companion.mesh.mesh import install_signal_handlers

    if args.duration < 0:
        raise UserError(f"--duration {args.duration}: must be >= 0 s (0 = until stopped)")
    conf = router_config(args)
    listen, connect = _endpoints(conf, "listen"), _endpoints(conf, "connect")
    install_signal_handlers()
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        raise UserError(
            f"zenoh: cannot start the router (listen {listen}, connect {connect}): {exc}; "
            "choose another --listen port or stop the process using it"
        ) from None
    try:
        multicast = json.loads(conf.get_json("scouting/multicast/enabled"))
        print(f"companion router: id {session.zid()}", flush=True)
        print(f"companion router: listening on {', '.join(listen) or 'nothing'}", flush=True)
        print(f"companion router: connecting to {', '.join(connect) or 'nothing'}", flush=True)
        print(f"companion router: multicast scouting {'on' if multicast else 'off'}", flush=True)
        deadline = time.monotonic() + args.duration if args.duration > 0 else None
        seen: dict[str, str] = {}
        while deadline is None or time.monotonic() < deadline:
            now = _sessions(session)
            if now != seen:
                for zid in sorted(now.keys() - seen.keys()):
                    print(f"companion router: + {now[zid]} {zid}", flush=True)
                for zid in sorted(seen.keys() - now.keys()):
                    print(f"companion router: - {seen[zid]} {zid}", flush=True)
                seen = now
            time.sleep(0.2)
    except (KeyboardInterrupt, SystemExit):
        pass
    finally:
        session.close()
    print("companion router: stopped", flush=True)
    return 0
