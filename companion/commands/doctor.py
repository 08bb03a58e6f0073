"""`companion doctor MISSION --agent ID`: the preflight check of one drone, before arming.

It probes the autopilot on the companion's MAVLink URL (read only: no HEARTBEAT, no mode, no
parameter change; :mod:`companion.vehicle.probe`), asks every peer of the mission over Zenoh
(:mod:`companion.mesh.doctor`) and prints one line per check, PASS, WARN or FAIL with what to
do (:mod:`companion.preflight`), then a summary line. While it runs (and ``--linger`` seconds
after) it answers the other drones' doctors itself.

Exit status: 0 when no check failed (warnings allowed: flyable, but read them), 1 when any check
failed (do not arm), 2 on bad input (mission file, options). Every wait is bounded: the MAVLink
probe by ``--timeout`` (the HEARTBEAT, or ``--heartbeat-timeout``; then the answers), the peers
by ``--peer-timeout`` (in parallel with the probe).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from typing import Any

from companion.errors import UserError


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``doctor`` sub-command."""
    p = subparsers.add_parser(
        "doctor",
        help="preflight check of one drone: autopilot link, parameters, GPS, geofence, peers",
        description="Check one drone before arming: the MAVLink link and its autopilot, the "
        "parameters the companion needs, GPS fix and EKF origin, home and start against the "
        "geofence, every peer over Zenoh (round trip, clock offset, mission hash). One line "
        "per check. Exit 0 when nothing failed (warnings allowed), 1 when a check failed, "
        "2 on bad input.",
    )
    p.add_argument("mission", help="mission file (TOML)")
    p.add_argument("--agent", type=int, required=True, help="agent id of this drone")
    p.add_argument(
        "--mavlink", default=None,
        help="MAVLink URL of the autopilot (default: as `companion run`: the agent's 'mavlink' "
        "field, else udpin://0.0.0.0:(14540 + index))",
    )  # fmt: skip
    p.add_argument("--timeout", type=float, default=5.0, metavar="S",
                   help="wait for the HEARTBEAT, then for the autopilot's answers (s; default 5)")
    p.add_argument("--heartbeat-timeout", type=float, default=None, metavar="S",
                   help="wait this long for the first HEARTBEAT (s; default: --timeout), e.g. "
                   "while the autopilot boots")
    p.add_argument("--peer-timeout", type=float, default=5.0, metavar="S",
                   help="wait for each peer's answer over Zenoh (s; default 5)")
    p.add_argument("--linger", type=float, default=3.0, metavar="S",
                   help="keep answering the other drones' doctors this long after the checks "
                   "(s; default 3)")
    p.add_argument("--sysid", type=int, default=0, metavar="N",
                   help="the autopilot's MAVLink system id (default: the first autopilot heard)")
    p.add_argument("--zenoh-base-port", type=int, default=None,
                   help="override [transport] base_port (agent index i listens on base + i)")
    p.add_argument(
        "--keys", default=None, metavar="DIR",
        help="secure mesh with the fleet keys in DIR (overrides [transport] keys_dir)",
    )  # fmt: skip
    p.set_defaults(func=handle)


def _bounded(name: str, value: float, low: float, high: float) -> float:
    if not low <= value <= high:
        raise UserError(f"--{name}: {value:g} s out of range; use {low:g}..{high:g}")
    return value


def handle(args: argparse.Namespace) -> int:
    """Validate the inputs, run the checks, print them; returns the exit status."""
    from companion.commands.keys import use_keys_dir
    from companion.config import load_mission
    from companion.mesh.mesh import mesh_identity

    mission = load_mission(args.mission)
    index = mission.agent_index(args.agent)  # UserError for an unknown id
    timeout = _bounded("timeout", args.timeout, 0.1, 600.0)
    peer_timeout = _bounded("peer-timeout", args.peer_timeout, 0.1, 600.0)
    linger = _bounded("linger", args.linger, 0.0, 3600.0)
    hb_timeout = timeout if args.heartbeat_timeout is None else _bounded(
        "heartbeat-timeout", args.heartbeat_timeout, 0.1, 600.0)
    if not 0 <= args.sysid <= 255:
        raise UserError(f"--sysid: {args.sysid} out of range; use 1..255 (0 = any)")
    url = args.mavlink or mission.mavlink_url(index)
    from companion.vehicle.link import parse_mavlink_url

    try:
        parse_mavlink_url(url)
    except ValueError as exc:
        raise UserError(
            f"--mavlink: {exc}; e.g. udpin://0.0.0.0:14540 or serial:///dev/ttyAMA0:921600"
        ) from None
    port = args.zenoh_base_port
    if port is not None and not 1024 <= port <= 65535 - len(mission.agents):
        raise UserError(f"--zenoh-base-port: {port} out of range; use 1024..{65535 - 100}")
    mesh_identity(mission, args.agent, args.keys)  # UserError: a missing or bad key file
    use_keys_dir(mission, args.keys)
    from companion.mesh.mesh import install_signal_handlers

    install_signal_handlers()
    t0 = time.monotonic()
    try:
        checks = run_doctor(mission, args.agent, url, timeout, peer_timeout, linger, port,
                            args.sysid, hb_timeout)
    except KeyboardInterrupt:
        print("companion doctor: interrupted", file=sys.stderr)
        return 1
    from companion.preflight import Status, worst

    n = {s: sum(1 for c in checks if c.status == s) for s in Status}
    verdict = worst(checks)
    summary = (f"doctor: agent {args.agent}: {n[Status.PASS]} pass, {n[Status.WARN]} warn, "
               f"{n[Status.FAIL]} fail in {time.monotonic() - t0:.1f} s: ")
    if verdict == Status.FAIL:
        print(summary + "NOT ready to arm; fix the FAIL lines")
        return 1
    print(summary + ("ready to arm" if verdict == Status.PASS
                     else "ready to arm; read the WARN lines"))
    return 0


def run_doctor(mission: Any, agent_id: int, url: str, timeout_s: float, peer_timeout_s: float,
               linger_s: float, base_port: int | None = None, sysid: int = 0,
               heartbeat_timeout_s: float | None = None) -> list[Any]:
    """Run every check of agent ``agent_id``, printing each line as it is known; returns the
    :class:`companion.preflight.Check` list. ``heartbeat_timeout_s``: the wait for the first
    HEARTBEAT (default ``timeout_s``, which then bounds the wait for the answers)."""
    import zenoh

    from companion import preflight as pf
    from companion.mesh.doctor import DoctorInfo, declare_doctor_queryable, doctor_key, query_peer
    from companion.mesh.mesh import mesh_config_for

    checks: list[pf.Check] = []

    def emit(c: pf.Check) -> None:
        checks.append(c)
        print(c.line(), flush=True)

    own_hash = pf.mission_sha256(mission)
    name = mission.mission.name
    peers = [int(a.id) for a in mission.agents if int(a.id) != agent_id]
    cfg = mesh_config_for(mission, agent_id, base_port)
    session: Any = None
    queryable: Any = None
    replies: dict[int, list[dict[str, Any]]] = {p: [] for p in peers}
    threads: list[threading.Thread] = []
    try:
        try:
            session = zenoh.open(cfg.zenoh_config())
        except zenoh.ZError as exc:
            emit(pf.Check("zenoh", pf.Status.FAIL,
                          f"cannot open the session (listen {cfg.listen}): {exc}; is this "
                          "agent's companion already running here? stop it or use another "
                          "--zenoh-base-port"))
        if session is not None:
            queryable = declare_doctor_queryable(
                session, cfg.base_key, DoctorInfo(agent_id, name, own_hash, "doctor"))

            def ask(p: int) -> None:
                replies[p] = query_peer(session, cfg.base_key, p, agent_id, peer_timeout_s)

            threads = [threading.Thread(target=ask, args=(p,), daemon=True) for p in peers]
            for t in threads:
                t.start()
        hb = timeout_s if heartbeat_timeout_s is None else heartbeat_timeout_s
        for c in _vehicle_checks(mission, agent_id, url, timeout_s, sysid, hb):
            emit(c)
        for t in threads:
            t.join(peer_timeout_s + 2.0)
        if session is not None:
            emit(pf.Check("mission", pf.Status.PASS,
                          f"{name}, sha256 {own_hash[:16]}... (canonical content)"))
            for p in peers:
                emit(pf.check_peer(p, doctor_key(cfg.base_key, p), list(replies[p]), own_hash,
                                   name, peer_timeout_s))
            if linger_s > 0:
                time.sleep(linger_s)
    finally:
        if queryable is not None:
            try:
                queryable.undeclare()
            except Exception:  # noqa: BLE001 - best effort before the close
                pass
        if session is not None:
            try:
                session.close()
            except Exception:  # noqa: BLE001
                pass
    return checks


def _vehicle_checks(mission: Any, agent_id: int, url: str, timeout_s: float,
                    sysid: int, heartbeat_timeout_s: float) -> list[Any]:
    from companion import preflight as pf
    from companion.vehicle.frames import geodetic_to_enu
    from companion.vehicle.probe import probe_vehicle

    names = sorted({r.name for rules in pf.REQUIRED_PARAMS.values() for r in rules})
    try:
        facts = probe_vehicle(url, names, timeout_s, sysid=sysid,
                              heartbeat_timeout_s=heartbeat_timeout_s)
    except OSError as exc:
        return [pf.Check("link", pf.Status.FAIL,
                         f"cannot open {url}: {exc.strerror or exc}; is `companion run` or "
                         "another program using it? check the device / port")]
    out = pf.check_link(facts.heartbeat, url, heartbeat_timeout_s,
                        expected=mission.vehicle.autopilot)
    if facts.heartbeat is None:
        return out
    flavour = pf.flavour_of(facts.heartbeat["autopilot"])
    out.append(pf.check_firmware(flavour, facts.version))
    if flavour is not None:
        out += pf.check_params(flavour, facts.params)
    out.append(pf.check_gps(facts.gps))
    out.append(pf.check_origin(facts.origin, facts.home, facts.local_position))
    a = mission.agent(agent_id)
    home_enu = None
    if facts.home is not None:
        home_enu = [float(x) for x in geodetic_to_enu(*facts.home, mission.mission.origin)]
    lim, ph = mission.limits, mission.phases
    out += pf.check_home(home_enu, a.spawn, lim.geofence_radius_m, lim.geofence_max_alt_m)
    # the take-off climbs above home by what the mission climbs above the spawn (step.py)
    climb_to = float(ph.takeoff_alt_m) if ph.takeoff_alt_m > 0 else float(a.start[2])
    climb_rel = climb_to - float(a.spawn[2])
    climb_enu = climb_rel + (home_enu[2] if home_enu is not None else float(a.spawn[2]))
    out.append(pf.check_start(a.start, home_enu, climb_enu, lim, ph))
    return out
