"""Multi-host SITL behind `sim-bridge fly MISSION --hosts K`: K "computers" on this machine.

Each host is a Linux network namespace ``fxn<pid>h<k>`` (``pid`` = the launcher's PID, so two
runs never share a name) with a veth pair to a bridge that lives in a namespace of its own
(``fxn<pid>br``, no address: it only switches between the hosts). Host k has the address
``10.77.0.(k)/24`` on its veth and its own loopback; these addresses exist only inside the
namespaces, so no traffic leaves them. On each host runs

- one ``companion router --listen tcp/10.77.0.k:7447 --connect <every other host's router>``
  (the ground station of that computer; the routers form a full mesh),
- the vehicles (one emulator process each, or from 8 agents one ``sim-bridge swarm`` per host)
  and companions of the agents given to it (contiguous blocks of the mission's agents,
  :func:`split_agents`); each companion flies a copy of the mission whose
  ``[transport]`` is ``mode = "client"`` under its host's router only (:func:`host_mission_text`),
  and talks MAVLink to its vehicle over the host's own loopback, as on a companion computer.

The flight itself is :func:`sitl.launcher.fly` with each agent's processes started in its
host's namespace (``ip netns exec``, which execs in place: the launcher's PIDs are the
processes'). A fault can kill one router (SIGKILL, by PID) a given time into the formation.
The report gets the host of every agent, the routers, the kill, and the neighbour age within a
host and across routers (:func:`host_neighbour_ages`). Everything is removed at the end, also
on failure or Ctrl-C; namespaces left by a run that was killed are removed by name at the next
start (:func:`remove_stale_namespaces`).

Needs root (CAP_NET_ADMIN, CAP_SYS_ADMIN) and iproute2's ``ip``.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cliutil import UserError
from sitl import report as rpt
from sitl.launcher import (
    STOP_GRACE_S,
    FlyOptions,
    FlyResult,
    _die_with_parent,
    check_options,
    child_env,
    clear_previous_run,
    default_out_dir,
    fly,
    load_for_flight,
)

NS_PREFIX = "fxn"  # every namespace and link this module creates starts with it
SUBNET = "10.77.0"  # host k (1-based) is 10.77.0.k/24; only inside the namespaces
ROUTER_PORT = 7447  # each router listens on its host address, port private to the namespace
ROUTER_READY_TIMEOUT_S = 60.0  # bound on the routers' start (imports under load) and meshing
IP_TIMEOUT_S = 10.0  # bound on one `ip` command
MAX_HOSTS = 32
#: the report fields a --hosts flight adds (``sim-bridge report DIR`` keeps them when it rebuilds)
HOST_REPORT_KEYS = (
    "hosts", "host_namespaces", "routers", "namespaces_removed", "router_kill",
    "neighbour_age_ms_within_host_p50", "neighbour_age_ms_within_host_p99",
    "neighbour_age_samples_within_host", "neighbour_age_ms_across_routers_p50",
    "neighbour_age_ms_across_routers_p99", "neighbour_age_samples_across_routers",
)
_NS_RE = re.compile(rf"^{NS_PREFIX}(\d+)[a-z]?(?:h\d+|br)$")


@dataclass
class HostsOptions:
    """The multi-host part of a run: ``hosts`` computers, and an optional router kill."""

    hosts: int
    kill_router_at_s: float | None = None  # seconds after every agent reached FORMATION
    kill_router_host: int | None = None  # 1-based host whose router is killed


# --------------------------------------------------------------------------------------------
# Agents to hosts, host missions
# --------------------------------------------------------------------------------------------


def split_agents(ids: list[int], hosts: int) -> dict[int, int]:
    """Agent id -> host (1-based): contiguous blocks in mission order, sizes differing by at
    most one (4 agents on 3 hosts: 1,2 | 3 | 4)."""
    n = len(ids)
    out: dict[int, int] = {}
    start = 0
    for h in range(hosts):
        size = n // hosts + (1 if h < n % hosts else 0)
        for agent in ids[start:start + size]:
            out[int(agent)] = h + 1
        start += size
    return out


def host_address(host: int) -> str:
    """The address of host ``host`` (1-based) on the namespaces' bridge."""
    return f"{SUBNET}.{host}"


def router_endpoint(host: int) -> str:
    """The Zenoh endpoint the router of host ``host`` listens on."""
    return f"tcp/{host_address(host)}:{ROUTER_PORT}"


_TABLE_RE = re.compile(r"^\s*\[\s*([A-Za-z0-9_.\"-]+)\s*\]\s*(#.*)?$")
_ARRAY_RE = re.compile(r"^\s*\[\[")


def host_mission_text(text: str, mission: Any, endpoints: list[str]) -> str:
    """The mission file ``text`` with its ``[transport]`` table replaced by the same transport in
    client mode under ``endpoints`` (thresholds, prefix, command window and operators kept)."""
    out: list[str] = []
    skipping = False
    for line in text.splitlines():
        m = _TABLE_RE.match(line)
        if m or _ARRAY_RE.match(line):
            skipping = bool(m) and m.group(1) == "transport"
            if skipping:
                continue
        if not skipping:
            out.append(line)
    t = mission.transport
    out += [
        "",
        "# written by sim-bridge fly --hosts: this host's companions are clients of its router",
        "[transport]",
        f"prefix = {json.dumps(t.prefix)}",
        'mode = "client"',
        f"endpoints = {json.dumps(list(endpoints))}",
        f"lease_ms = {int(t.lease_ms)}",
        f"stale_after_ms = {int(t.stale_after_ms)}",
        f"lost_after_ms = {int(t.lost_after_ms)}",
        f"command_window_ms = {int(t.command_window_ms)}",
        f"operators = {json.dumps(list(t.operators))}",
        "",
    ]
    return "\n".join(out)


def check_hosts(mission: Any, opts: FlyOptions, hopts: HostsOptions) -> None:
    """Refuse what multi-host SITL cannot do (UserError, before anything is created)."""
    n = len(mission.agents)
    if not 2 <= hopts.hosts <= min(n, MAX_HOSTS):
        raise UserError(f"--hosts {hopts.hosts}: use 2..{min(n, MAX_HOSTS)} for this mission "
                        f"({n} agents; at least one agent per host), or 1 for one host")
    if opts.secure or mission.transport.security == "tls":
        raise UserError(
            "--hosts: a secure mesh (TLS) is refused with routers by design: a router relays "
            "every agent under its own identity, so per-agent access control cannot hold; "
            'drop --secure / [transport] security = "tls" to rehearse with routers'
        )
    if hopts.kill_router_host is not None and not 1 <= hopts.kill_router_host <= hopts.hosts:
        raise UserError(f"--kill-router-at: host {hopts.kill_router_host} is not one of "
                        f"1..{hopts.hosts}")
    if hopts.kill_router_at_s is not None and hopts.kill_router_at_s < 0:
        raise UserError(f"--kill-router-at: {hopts.kill_router_at_s} s must be >= 0")
    if os.geteuid() != 0 or shutil.which("ip") is None:
        raise UserError("--hosts: building network namespaces needs root and iproute2's `ip`; "
                        "run as root, or drop --hosts")


# --------------------------------------------------------------------------------------------
# Network namespaces
# --------------------------------------------------------------------------------------------


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    """Run ``ip ARGS`` (bounded); raise RuntimeError with its stderr when ``check`` fails."""
    res = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=IP_TIMEOUT_S,
                         stdin=subprocess.DEVNULL)  # fmt: skip
    if check and res.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {res.stderr.strip() or res.returncode}")
    return res


def list_namespaces(prefix: str = NS_PREFIX) -> list[str]:
    """Names of the network namespaces starting with ``prefix``."""
    res = _ip("netns", "list", check=False)
    names = [line.split()[0] for line in res.stdout.splitlines() if line.strip()]
    return [n for n in names if n.startswith(prefix)]


def _kill_pids_in(ns: str) -> None:
    """SIGKILL the processes still in namespace ``ns`` (ours: only this module's runs use the
    prefix), by PID."""
    res = _ip("netns", "pids", ns, check=False)
    for word in res.stdout.split():
        with contextlib.suppress(ValueError, ProcessLookupError, PermissionError):
            os.kill(int(word), signal.SIGKILL)


def delete_namespace(ns: str) -> None:
    """Delete namespace ``ns`` (its veth ends go with it), after killing what still runs in it."""
    _kill_pids_in(ns)
    deadline = time.monotonic() + 5.0
    while _ip("netns", "pids", ns, check=False).stdout.strip() and time.monotonic() < deadline:
        time.sleep(0.1)
    _ip("netns", "del", ns, check=False)


def remove_stale_namespaces(echo: Callable[[str], None] = print) -> list[str]:
    """Remove the ``fxn<pid>...`` namespaces of runs whose launcher ``pid`` is gone (a killed
    earlier run); returns their names."""
    removed = []
    for ns in list_namespaces():
        m = _NS_RE.match(ns)
        if not m:
            continue
        pid = int(m.group(1))
        if pid == os.getpid() or Path(f"/proc/{pid}").exists():
            continue
        delete_namespace(ns)
        removed.append(ns)
    if removed:
        echo(f"removed {len(removed)} network namespace(s) left by an earlier run: "
             + ", ".join(removed))
    return removed


@dataclass
class HostNet:
    """K host namespaces joined by a bridge in a namespace of its own."""

    hosts: int
    tag: str = field(default_factory=lambda: f"{NS_PREFIX}{os.getpid()}")
    created: list[str] = field(default_factory=list)

    @property
    def bridge_ns(self) -> str:
        return f"{self.tag}br"

    def ns(self, host: int) -> str:
        """Namespace of host ``host`` (1-based)."""
        return f"{self.tag}h{host}"

    def create(self) -> None:
        """Create the bridge namespace, then each host: namespace, veth to the bridge, address,
        loopback up. On an error, what was created stays listed in ``created`` (remove it)."""
        br = self.bridge_ns
        _ip("netns", "add", br)
        self.created.append(br)
        _ip("-n", br, "link", "add", "fxnbr", "type", "bridge")
        _ip("-n", br, "link", "set", "fxnbr", "up")
        for h in range(1, self.hosts + 1):
            ns = self.ns(h)
            _ip("netns", "add", ns)
            self.created.append(ns)
            a, b = f"{self.tag}h{h}a", f"{self.tag}h{h}b"  # <= 15 characters
            _ip("link", "add", a, "netns", ns, "type", "veth", "peer", "name", b, "netns", br)
            _ip("-n", br, "link", "set", b, "master", "fxnbr", "up")
            _ip("-n", ns, "addr", "add", f"{host_address(h)}/24", "dev", a)
            _ip("-n", ns, "link", "set", a, "up")
            _ip("-n", ns, "link", "set", "lo", "up")

    def remove(self) -> bool:
        """Delete every namespace created (hosts first); True when none of them is left."""
        for ns in reversed(self.created):
            delete_namespace(ns)
        left = set(list_namespaces(self.tag)) & set(self.created)
        self.created = sorted(left)
        return not left


# --------------------------------------------------------------------------------------------
# Routers
# --------------------------------------------------------------------------------------------


@dataclass
class Router:
    """One `companion router` process on a host."""

    host: int
    proc: subprocess.Popen
    log: Path
    killed_t: float | None = None  # wall time of the fault's SIGKILL

    def stop(self) -> int | None:
        """SIGTERM, bounded wait, SIGKILL; returns the exit status."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=STOP_GRACE_S)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    self.proc.kill()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    self.proc.wait(timeout=STOP_GRACE_S)
        return self.proc.poll()

    def routers_seen(self) -> int:
        """How many other routers this one is linked to now (from its `+`/`-` lines)."""
        seen: set[str] = set()
        with contextlib.suppress(OSError):
            for line in self.log.read_text(errors="replace").splitlines():
                m = re.match(r"^companion router: ([+-]) router (\S+)", line)
                if m:
                    (seen.add if m.group(1) == "+" else seen.discard)(m.group(2))
        return len(seen)


def start_routers(net: HostNet, out_dir: Path, python: str, routers: list[Router]) -> None:
    """One router per host, listening on its host address and connected to every other;
    each is appended to ``routers`` as soon as it runs (so a failure half-way stops those)."""
    for h in range(1, net.hosts + 1):
        cmd = ["ip", "netns", "exec", net.ns(h), python, "-m", "companion", "router",
               "--listen", router_endpoint(h)]  # fmt: skip
        for other in range(1, net.hosts + 1):
            if other != h:
                cmd += ["--connect", router_endpoint(other)]
        log = out_dir / f"router_{h}.log"
        fo = open(log, "ab")  # noqa: SIM115 - closed below once the child has it
        try:
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=fo,
                                    stderr=subprocess.STDOUT, env=child_env(),
                                    start_new_session=True, preexec_fn=_die_with_parent)
        finally:
            fo.close()
        routers.append(Router(h, proc, log))


def wait_routers_meshed(routers: list[Router], timeout_s: float) -> str | None:
    """Wait until every router is linked to every other; the failure reason, or None."""
    deadline = time.monotonic() + timeout_s
    while True:
        for r in routers:
            if r.proc.poll() is not None:
                tail = r.log.read_text(errors="replace").strip().splitlines()[-1:] or ["no output"]
                return f"router of host {r.host} exited {r.proc.returncode}: {tail[0][:300]}"
        seen = [r.routers_seen() for r in routers]
        if all(s >= len(routers) - 1 for s in seen):
            return None
        if time.monotonic() > deadline:
            return (f"routers not meshed after {timeout_s:.0f} s (routers seen per host: "
                    f"{seen}, want {len(routers) - 1})")
        time.sleep(0.2)


class RouterKiller:
    """Fault injection: SIGKILL the router of one host ``at_s`` seconds after every agent's
    flight log shows FORMATION (by PID; the companions are not told). :meth:`poll` is called at
    every tick of the launcher (``FlyOptions.on_tick``), on its thread."""

    def __init__(self, router: Router, at_s: float, out_dir: Path, ids: list[int]) -> None:
        self.router, self.at_s, self.out_dir, self.ids = router, at_s, out_dir, ids
        self.formation_t: float | None = None
        self._offsets: dict[int, int] = {}
        self._seen: set[int] = set()

    def _read_formation(self) -> None:
        for agent in self.ids:
            if agent in self._seen:
                continue
            path = self.out_dir / f"agent_{agent}.jsonl"
            with contextlib.suppress(OSError), open(path, "rb") as f:
                f.seek(self._offsets.get(agent, 0))
                data = f.read()
                cut = data.rfind(b"\n") + 1
                self._offsets[agent] = self._offsets.get(agent, 0) + cut
                for raw in data[:cut].splitlines():
                    with contextlib.suppress(ValueError):
                        rec = json.loads(raw)
                        if isinstance(rec, dict) and rec.get("phase") == "FORMATION":
                            self._seen.add(agent)
                            break

    def poll(self) -> None:
        """One non-blocking step: note the formation start, kill the router when it is due."""
        if self.router.killed_t is not None:
            return
        if self.formation_t is None:
            self._read_formation()
            if len(self._seen) == len(self.ids):
                self.formation_t = time.time()
        elif time.time() >= self.formation_t + self.at_s and self.router.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.router.proc.kill()
            self.router.killed_t = time.time()


# --------------------------------------------------------------------------------------------
# Report fields
# --------------------------------------------------------------------------------------------


def host_neighbour_ages(out_dir: Path, host_of: dict[int, int]) -> dict[str, Any]:
    """Neighbour age (ms) over the formation phases, pooled over agents: samples of a peer on
    the same host (through that host's router) vs on another host (across two routers)."""
    within: list[float] = []
    across: list[float] = []
    for agent, host in host_of.items():
        log = rpt.read_agent_log(out_dir / f"agent_{agent}.jsonl", agent)
        for st, phase in zip(log.states, log.phases, strict=True):
            if phase not in rpt.FORMATION_PHASES:
                continue
            for peer, age in (st.get("nbr_age_ms") or {}).items():
                with contextlib.suppress(ValueError):
                    if isinstance(age, int | float) and int(peer) in host_of:
                        (within if host_of[int(peer)] == host else across).append(float(age))

    def r(v: float | None) -> float | None:
        return None if v is None else round(v, 2)

    return {
        "neighbour_age_ms_within_host_p50": r(rpt.percentile(within, 50)),
        "neighbour_age_ms_within_host_p99": r(rpt.percentile(within, 99)),
        "neighbour_age_samples_within_host": len(within),
        "neighbour_age_ms_across_routers_p50": r(rpt.percentile(across, 50)),
        "neighbour_age_ms_across_routers_p99": r(rpt.percentile(across, 99)),
        "neighbour_age_samples_across_routers": len(across),
    }


def lost_detections(out_dir: Path, ids: list[int], since_t: float) -> dict[str, list[int]]:
    """Agent -> the peers it reported lost (``neighbour_lost`` events) at or after ``since_t``
    (wall time s)."""
    out: dict[str, list[int]] = {}
    for agent in ids:
        log = rpt.read_agent_log(out_dir / f"agent_{agent}.jsonl", agent)
        peers = set()
        for ev in log.events:
            if ev.get("event") == "neighbour_lost" and float(ev.get("t", 0.0)) >= since_t:
                m = re.match(r"agent (\d+) lost", str(ev.get("detail", "")))
                if m:
                    peers.add(int(m.group(1)))
        out[str(agent)] = sorted(peers)
    return out


def host_lines(report: dict[str, Any]) -> list[str]:
    """Human lines about the hosts of a report (after :func:`sitl.launcher.summary_lines`)."""

    def f(v: Any) -> str:
        return "-" if v is None else f"{v:.1f}"

    hosts: dict[str, int] = report.get("hosts") or {}
    by_host: dict[int, list[str]] = {}
    for agent, h in hosts.items():
        by_host.setdefault(int(h), []).append(agent)
    lines = [
        f"hosts: {len(by_host)} ("
        + "; ".join(f"host {h}: agents {','.join(a)}" for h, a in sorted(by_host.items())) + ")",
        "neighbour age within a host p50/p99 "
        f"{f(report.get('neighbour_age_ms_within_host_p50'))}/"
        f"{f(report.get('neighbour_age_ms_within_host_p99'))} ms; across routers "
        f"{f(report.get('neighbour_age_ms_across_routers_p50'))}/"
        f"{f(report.get('neighbour_age_ms_across_routers_p99'))} ms",
    ]
    kill = report.get("router_kill")
    if kill:
        lines.append(
            f"router of host {kill['host']} killed {kill['after_formation_s']} s into the "
            "formation" if kill.get("killed") else
            f"router of host {kill['host']} NOT killed (the formation was not reached)"
        )
    return lines


# --------------------------------------------------------------------------------------------
# The whole job
# --------------------------------------------------------------------------------------------


def fly_hosts(opts: FlyOptions, hopts: HostsOptions,
              echo: Callable[[str], None] = print) -> FlyResult:  # fmt: skip
    """Fly ``opts.mission_path`` across ``hopts.hosts`` namespaced hosts (one router each);
    always writes report.json; never leaves a process or a namespace behind."""
    mission, _ = load_for_flight(opts.mission_path)
    check_hosts(mission, opts, hopts)
    check_options(mission, opts)  # the launcher's own checks, before anything is built
    ids = [int(a.id) for a in mission.agents]
    host_of = split_agents(ids, hopts.hosts)
    out_dir = opts.out_dir or default_out_dir(mission.mission.name)
    out_dir.mkdir(parents=True, exist_ok=True)
    opts.out_dir = out_dir
    for old in out_dir.glob("router_*.log"):
        old.unlink()
    # a previous flight's logs go now, not in fly(): the router killer must not read them
    cleared = clear_previous_run(out_dir)
    if cleared:
        echo(f"{out_dir}: removed {cleared} file(s) of a previous flight (logs, report, plots)")
    remove_stale_namespaces(echo)
    text = Path(opts.mission_path).read_text()
    for h in range(1, hopts.hosts + 1):
        p = out_dir / f"mission_host{h}.toml"
        p.write_text(host_mission_text(text, mission, [router_endpoint(h)]))
    net = HostNet(hopts.hosts)
    opts.netns = {a: net.ns(h) for a, h in host_of.items()}
    opts.agent_missions = {a: (out_dir / f"mission_host{h}.toml").resolve()
                           for a, h in host_of.items()}  # fmt: skip
    routers: list[Router] = []
    killer: RouterKiller | None = None
    result: FlyResult | None = None
    setup_error: str | None = None
    interrupted = False

    def on_signal(signum: int, _frame: Any) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    old = signal.signal(signal.SIGTERM, on_signal)
    try:
        try:
            net.create()
        except (RuntimeError, subprocess.TimeoutExpired) as exc:
            setup_error = f"cannot build the host namespaces: {exc}"
        if setup_error is None:
            echo(f"{hopts.hosts} hosts: " + "; ".join(
                f"{net.ns(h)} {host_address(h)} agents "
                + ",".join(str(a) for a in ids if host_of[a] == h)
                for h in range(1, hopts.hosts + 1)))  # fmt: skip
            start_routers(net, out_dir, opts.python, routers)
            setup_error = wait_routers_meshed(routers, ROUTER_READY_TIMEOUT_S)
        if setup_error is None:
            echo(f"routers meshed: {', '.join(router_endpoint(r.host) for r in routers)}")
            if hopts.kill_router_host is not None and hopts.kill_router_at_s is not None:
                killer = RouterKiller(routers[hopts.kill_router_host - 1],
                                      hopts.kill_router_at_s, out_dir, ids)  # fmt: skip
                opts.on_tick = killer.poll
            signal.signal(signal.SIGTERM, old)
            result = fly(opts, echo=echo)
    except KeyboardInterrupt as exc:  # Ctrl-C or SIGTERM while the hosts were being built
        interrupted = True
        setup_error = f"interrupted by {exc.args[0] if exc.args else 'SIGINT'} before the flight"
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        try:
            codes = {r.host: r.stop() for r in routers}
            removed = net.remove()
        finally:
            signal.signal(signal.SIGTERM, old)
    if result is None:  # nothing flew: the launcher's report of an empty run, with the reason
        from sitl.launcher import make_report

        geometry = load_for_flight(opts.mission_path)[1]
        report, _ = make_report(out_dir, mission, geometry, opts.autopilot or
                                mission.vehicle.autopilot, None, setup_error, plots=False,
                                extra={"out_dir": str(out_dir), "launcher_reason": setup_error})
        result = FlyResult(130 if interrupted else 1, str(setup_error), out_dir, report, [])
    report = result.report
    report["hosts"] = {str(a): h for a, h in host_of.items()}
    report["host_namespaces"] = {str(h): net.ns(h) for h in range(1, hopts.hosts + 1)}
    report["routers"] = {
        str(r.host): {"endpoint": router_endpoint(r.host), "pid": r.proc.pid,
                      "exit_code": codes.get(r.host), "killed": r.killed_t is not None}
        for r in routers
    }  # fmt: skip
    report["namespaces_removed"] = removed
    report.update(host_neighbour_ages(out_dir, host_of))
    if hopts.kill_router_host is not None:
        r = routers[hopts.kill_router_host - 1] if routers else None
        killed_t = r.killed_t if r is not None else None
        report["router_kill"] = {
            "host": hopts.kill_router_host,
            "after_formation_s": hopts.kill_router_at_s,
            "killed": killed_t is not None,
            "killed_wall_time": None if killed_t is None else round(killed_t, 3),
            "agents_of_host": [a for a in ids if host_of[a] == hopts.kill_router_host],
            "lost_detected": ({} if killed_t is None
                              else lost_detections(out_dir, ids, killed_t)),
        }  # fmt: skip
    rpt.write_report(out_dir, report)
    if not removed:
        echo(f"WARNING: network namespaces not removed: {net.created}")
    return result
