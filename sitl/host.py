"""Several companions in one OS process, for SITL only (`sim-bridge fly` option
``--companions-per-process K``).

``python -m sitl.host MISSION --agent ID=URL [--agent ID=URL ...] --log DIR [--zenoh-base-port P]
[--response R] [--autopilot A] [--keys DIR]``

Each hosted agent is the same :class:`companion.agent.Agent` as ``companion run`` flies: its own
Zenoh session (its own identity, listen port and liveliness token), its own MAVLink link, its
own flight log ``DIR/agent_<id>.jsonl``. The agents share nothing but the process: one asyncio
loop runs every agent's control loop, and an agent learns about the others only through Zenoh
(loopback), exactly as across processes. What it saves on a small SITL host is the per-process
cost (interpreter, asyncio loop, Zenoh's runtime threads, a scheduler autogroup per companion).

The deployed companion is unchanged: one drone, one process (``companion run``).

Signals: SIGTERM, SIGHUP, SIGINT reach every hosted agent that is still flying, each then acts
as ``companion run`` does (Hold or LAND per ``[phases] on_signal``, ABORTED to the peers, the
``signal`` event, the summary); a second signal writes every unfinished agent's summary and
exits at once (status 1). An agent that ends (completed, failsafe, abort) closes its session
and link while the others fly on. Exit status: 0 if every hosted agent completed, else 1;
2 on bad input.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
from typing import Any

from cliutil import UserError

#: delay between the hosted agents' starts (s), as ``sim-bridge fly`` spreads its processes'
#: starts (the MAVLink link's and Zenoh session's start-up burst)
HOST_STAGGER_S = 0.25


def parse_agent(item: str) -> tuple[int, str]:
    """``ID=URL`` -> (id, MAVLink URL); ValueError with a one-line reason."""
    aid, sep, url = item.partition("=")
    if not sep or not aid.strip().lstrip("-").isdigit() or not url:
        raise ValueError(f"--agent {item!r}: use ID=URL, e.g. 1=udpin://127.0.0.1:14540")
    return int(aid), url


async def run_hosted(agents: list[Any], stagger_s: float = HOST_STAGGER_S) -> list[int]:
    """Fly every :class:`companion.agent.Agent` of ``agents`` in this loop (their starts
    ``stagger_s`` apart) with one signal dispatch for all; returns their exit statuses."""
    import signal

    from companion.agent import STOP_SIGNALS

    loop = asyncio.get_running_loop()
    done: set[int] = set()
    first: list[str] = []

    def on_signal(name: str) -> None:
        if not first:
            first.append(name)
            for k, a in enumerate(agents):
                if k not in done and a._stop_signal is None:
                    a._stop_signal = name  # each loop sees it at its next step
            return
        for k, a in enumerate(agents):  # a second signal: exit at once
            if k not in done:
                a.second_signal(name)
        os._exit(1)

    for s in STOP_SIGNALS:
        loop.add_signal_handler(s, on_signal, signal.Signals(s).name)

    async def one(k: int, agent: Any) -> int:
        agent.handle_signals = False
        if k and stagger_s > 0:
            await asyncio.sleep(k * stagger_s)
            if first:  # stopped before this agent started: it never flew
                agent._stop_signal = agent._stop_signal or first[0]
        try:
            return await agent.run()
        finally:
            done.add(k)

    return list(await asyncio.gather(*(one(k, a) for k, a in enumerate(agents))))


def main(argv: list[str] | None = None) -> int:
    """The host process's entry point (exit status, see the module docstring)."""
    ap = argparse.ArgumentParser(prog="python -m sitl.host", description=__doc__.split("\n")[0])
    ap.add_argument("mission", help="mission file (TOML)")
    ap.add_argument("--agent", action="append", required=True, metavar="ID=URL",
                    help="an agent to host and its vehicle's MAVLink URL (repeat)")
    ap.add_argument("--log", default=".", help="flight-log directory")
    ap.add_argument("--zenoh-base-port", type=int, default=None)
    ap.add_argument("--response", default=None)
    ap.add_argument("--autopilot", default=None)
    ap.add_argument("--keys", default=None)
    args = ap.parse_args(argv)
    try:
        from companion.agent import Agent
        from companion.commands.keys import use_keys_dir
        from companion.config import load_mission
        from companion.mesh.mesh import mesh_identity
        from companion.vehicle.link import parse_mavlink_url

        mission = load_mission(args.mission)
        mission.formation_spec()
        pairs = [parse_agent(a) for a in args.agent]
        ids = [a for a, _ in pairs]
        if len(set(ids)) != len(ids):
            raise UserError(f"--agent: an agent is given twice in {ids}; give each once")
        for aid, url in pairs:
            mission.agent_index(aid)  # UserError for an unknown id
            parse_mavlink_url(url)
            mesh_identity(mission, aid, args.keys)
        use_keys_dir(mission, args.keys)
        agents = [Agent(mission, aid, url, args.log, args.zenoh_base_port,
                        response=args.response, autopilot=args.autopilot)
                  for aid, url in pairs]  # fmt: skip
    except (UserError, ValueError) as exc:
        print(f"sitl.host: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"sitl.host: --log {args.log}: {exc.strerror}; give a writable directory",
              file=sys.stderr)
        return 2
    codes = asyncio.run(run_hosted(agents))
    return 0 if all(c == 0 for c in codes) else 1


if __name__ == "__main__":
    sys.exit(main())
