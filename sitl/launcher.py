"""Multi-process SITL launcher behind `sim-bridge fly MISSION`.

For a mission with N agents it starts, in this order,

1. one emulated vehicle per agent: ``python -m sim_bridge vehicle --instance B+i
   --home LAT,LON,ALT --autopilot A --response R --estimate E --seed S --truth-log
   DIR/truth_<id>.jsonl --gcs-port 0`` (home = the agent's spawn point, mission ENU -> geodetic
   about the mission origin), or one ``python -m sim_bridge swarm`` process for all of them
   (``vehicles_in_one_process``; ``--truth-log`` then lists one file per vehicle);
2. one companion per agent: ``python -m companion run MISSION --agent ID --mavlink
   udpin://127.0.0.1:(14540+B+i) --log DIR [--zenoh-base-port P]`` (from instance 40 on the port
   is 15500+B+i: :mod:`sim_bridge.ports`);

captures every process's output in the run directory (``vehicle_<id>.log``,
``companion_<id>.stdout`` / ``.stderr``), records their PIDs in ``DIR/pids.json``, follows the
companions' flight logs (``agent_<id>.jsonl``) for the live progress view, and stops every process
it started, by PID (SIGTERM, bounded wait, SIGKILL), on success, failure, timeout, SIGINT and
SIGTERM. Children run in their own session (a terminal Ctrl-C reaches only the launcher, which
then stops them in order) and get SIGTERM from the kernel if the launcher itself dies.

The report (``report.json`` and plots, :mod:`sitl.report`) is written in every case; the live
progress view is :mod:`sitl.progress`.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import IO, Any

import numpy as np

from cliutil import UserError
from companion.preflight import deployment_failsafe_params
from sim_bridge.ports import api_target_port
from sitl import report as rpt
from sitl.progress import Progress

API_PORT_BASE = 14540  # the vehicle of instance I < 40 sends to 127.0.0.1:(14540 + I)
MAX_INSTANCE = 254  # from instance 40 on the ports are 16500+I / 15500+I (sim_bridge.ports)
STARTUP_MARGIN_S = 30.0  # added to the mission's phase timeouts for the default --timeout
FAILURE_GRACE_S = 10.0  # after one companion fails, time the others get to finish on their own
# after the companions exited, time a vehicle still in the air (landing under its autopilot's
# failsafe: a companion that froze, then exited) gets to touch down before the emulators stop
LANDING_WAIT_S = 60.0
LANDING_MODES = ("LAND", "RTL")  # the emulator's mode names of an autopilot coming down
#: modes in which an armed vehicle whose companion has exited has its companion-loss failsafe
#: still due (PX4 offboard loss after COM_OF_LOSS_T, ArduCopter's GCS failsafe after
#: FS_GCS_TIMEOUT): the run waits for it to land as for LAND / RTL (fault campaign run 97: a
#: vehicle left hovering in GUIDED at 1.8 m when the emulators were stopped 1 s after its
#: companion, 4 s before its failsafe)
FAILSAFE_DUE_MODES = ("OFFBOARD", "GUIDED")
STOP_GRACE_S = 10.0  # SIGTERM -> SIGKILL (a companion first commands HOLD/LAND, then closes)
VEHICLE_READY_TIMEOUT_S = 30.0  # emulators print "... ready" once bound
COMPANION_STAGGER_S = 0.25  # delay between companion starts
ONE_PROCESS_FROM_N = 8  # auto vehicle mode: one `sim-bridge swarm` process from this many agents
SWARM_TICK_HZ = 100.0  # auto emulator tick in that mode (the 50 Hz streams still fit: 2 ticks)
SWARM_NICE = -10  # best-effort scheduling boost of every emulator process (needs CAP_SYS_NICE)
REPO_ROOT = Path(__file__).resolve().parent.parent
#: the failsafe parameters a deployment sets so that a vehicle whose companion freezes or dies
#: lands by itself (docs/architecture.md, "Faults"): PX4 COM_OBL_RC_ACT = 4 (Land on offboard
#: loss, after COM_OF_LOSS_T = 1 s; the default 0 falls back to NAV_RCL_ACT without RC: Return,
#: a climb to RTL_RETURN_ALT through the other vehicles); ArduCopter FS_GCS_ENABLE = 5 (Land
#: after FS_GCS_TIMEOUT = 5 s without the HEARTBEAT of SYSID_MYGCS = 1, MAVSDK's companion
#: system id; GUID_TIMEOUT alone only stops the vehicle, hovering in GUIDED). The one definition
#: is companion.preflight.REQUIRED_PARAMS, which `companion doctor` checks.
DEPLOYMENT_FAILSAFE_PARAMS: dict[str, tuple[str, ...]] = {
    name: deployment_failsafe_params(name) for name in ("px4", "ardupilot")
}


class Interrupted(Exception):
    """The launcher received SIGINT or SIGTERM."""

    def __init__(self, signame: str) -> None:
        super().__init__(signame)
        self.signame = signame


@dataclass
class FlyOptions:
    """Options of one `sim-bridge fly` run (see the CLI for their meaning)."""

    mission_path: Path
    out_dir: Path | None = None
    autopilot: str | None = None  # None: the mission's [vehicle] autopilot
    response: str | None = None  # None: the mission's [vehicle] response
    estimate: str | None = None  # None: the mission's [vehicle] estimate
    seed: int | None = None  # None: the mission's [vehicle] seed
    timing: str | None = None  # None: the mission's [vehicle] timing (auto|real|fast)
    timeout_s: float | None = None  # None: derived from the mission
    instance_base: int = 0
    zenoh_base_port: int | None = None  # None: the mission's [transport] base_port
    progress: str = "live"  # "live" (rich table), "lines" (phase changes as lines), "off"
    vehicles_in_one_process: bool | None = False  # None: auto (one process from 8 agents)
    vehicle_tick_hz: float | None = None  # None: emulator default (250), 100 in auto swarm mode
    plots: bool = True
    python: str = sys.executable
    secure: bool = False  # --secure: mTLS + access control (keys made in DIR/keys if needed)
    keys_dir: Path | None = None  # the keys the companions get with --keys (set by fly)
    vehicle_args: dict[int, list[str]] = field(default_factory=dict)  # agent id -> extra args
    # multi-host SITL (sitl.hosts, --hosts K): agent id -> network namespace its vehicle and
    # companion run in (``ip netns exec NS``), and agent id -> the mission file its companion
    # flies (the mission with that host's [transport]: client of the host's router)
    netns: dict[int, str] = field(default_factory=dict)
    agent_missions: dict[int, Path] = field(default_factory=dict)
    # called on the launcher's thread at every progress tick of the flight (sitl.hosts' router
    # fault), never between a fork and an exec
    on_tick: Callable[[], None] | None = None
    companions_per_process: int = 1  # K > 1: K companions per OS process (sitl.host), SITL only


@dataclass
class Child:
    """One process started by the launcher."""

    role: str  # "vehicle" | "swarm" | "companion"
    agent: int | None
    cmd: list[str]
    proc: subprocess.Popen
    outputs: list[IO[bytes]] = field(default_factory=list)
    started_t: float = field(default_factory=time.time)
    exit_code: int | None = None
    stopped_by_launcher: bool = False
    log_name: str = ""  # its output file in the run directory
    #: the stem of its output files (``<stem>.stdout`` / ``.stderr``); None: the role's default
    log_stem: str | None = None
    #: a companion hosted with others in one process (``sitl.host``): its flight log, whose
    #: summary line is the agent's exit (0 if ok, else 1) while the process flies the others
    hosted_log: Path | None = None
    hosted_with: tuple[int, ...] = ()  # every agent of that process

    @property
    def pid(self) -> int:
        return self.proc.pid

    def poll(self) -> int | None:
        if self.exit_code is None:
            if self.hosted_log is not None:
                last = _last_json_line(self.hosted_log)
                if last is not None and last.get("type") == "summary":
                    self.exit_code = 0 if last.get("ok") is True else 1
                    return self.exit_code
            code = self.proc.poll()
            if code is not None:
                self.exit_code = code
                self._close()
        return self.exit_code

    def _close(self) -> None:
        for f in self.outputs:
            with contextlib.suppress(OSError):
                f.close()
        self.outputs = []


@dataclass
class FlyResult:
    """Outcome of a run: exit status for the CLI, the report, where it is."""

    exit_code: int
    reason: str
    out_dir: Path
    report: dict[str, Any]
    plots: list[Path]


# --------------------------------------------------------------------------------------------
# Mission-derived settings
# --------------------------------------------------------------------------------------------


def default_timeout_s(mission: Any) -> float:
    """Whole-run bound (s): every phase timeout of the mission, its formation duration and hold,
    plus a start-up margin."""
    p = mission.phases
    return float(
        p.connect_timeout_s
        + p.healthy_timeout_s
        + p.takeoff_timeout_s
        + p.barrier_timeout_s
        + mission.mission.duration_s
        + p.hold_s
        + p.land_timeout_s
        + (p.land_descent_timeout_s if getattr(p, "land_mode", "direct") == "formation" else 0.0)
        + STARTUP_MARGIN_S
    )


def vehicle_homes(mission: Any) -> list[tuple[float, float, float]]:
    """Geodetic home (lat deg, lon deg, alt m AMSL) of each agent: its spawn point (ENU m)
    about the mission origin."""
    from companion.vehicle.frames import enu_to_geodetic

    o = mission.mission.origin
    return [
        tuple(float(v) for v in enu_to_geodetic(np.asarray(a.spawn, dtype=float), o))
        for a in mission.agents
    ]


#: the files a flight writes into its run directory (and only those are removed before the
#: next flight into the same directory: the flight logs append, so a second flight's report
#: would otherwise be built from the first flight's lines)
RUN_FILE_PATTERNS = (
    "agent_*.jsonl", "truth_*.jsonl", "companion_*.stdout", "companion_*.stderr",
    "vehicle_*.log", "vehicles.log", "vehicles_*.log", "report.json", "pids.json", "pids.json.tmp",
    "trajectories.png", "distance_errors.png", "volumes.png", "margin.png",
)


def clear_previous_run(out_dir: Path) -> int:
    """Remove a previous flight's files (:data:`RUN_FILE_PATTERNS`) from ``out_dir``; any
    other file stays. Returns how many were removed."""
    n = 0
    for pattern in RUN_FILE_PATTERNS:
        for f in out_dir.glob(pattern):
            if f.is_file():
                f.unlink()
                n += 1
    return n


def default_out_dir(mission_name: str, root: Path = Path("runs")) -> Path:
    """A fresh folder ``runs/<mission>-YYYYmmdd-HHMMSS[-k]``."""
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    base = root / f"{mission_name}-{stamp}"
    path, k = base, 1
    while path.exists():
        k += 1
        path = Path(f"{base}-{k}")
    return path


def child_env() -> dict[str, str]:
    """Environment for the children: this source tree importable, unbuffered output."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + (
        os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else ""
    )
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _die_with_parent() -> None:  # pragma: no cover - runs in the child before exec
    """Child set-up: SIGTERM when the launcher dies (Linux prctl PR_SET_PDEATHSIG)."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM, 0, 0, 0)


def boost_priority(pid: int, nice: int) -> None:
    """Best effort (needs CAP_SYS_NICE): run ``pid`` at ``nice``, and its autogroup too.

    Why: one swarm loop carries every vehicle; under CPU contention a fair share of the CPU is
    too little for it, and a stalled swarm freezes every vehicle's telemetry at once (the
    companions' link-loss failsafe then fires everywhere). The emulator stands for the physical
    world, so it goes first. With ``kernel.sched_autogroup_enabled`` (the default on desktop
    and many server kernels) each child runs in its own session, hence its own autogroup, and
    the CPU is shared fairly between autogroups whatever the process nice value: the
    autogroup's own nice (``/proc/PID/autogroup``) is what counts there."""
    with contextlib.suppress(OSError, AttributeError):
        os.setpriority(os.PRIO_PROCESS, pid, nice)
    with contextlib.suppress(OSError):
        Path(f"/proc/{pid}/autogroup").write_text(f"{nice}\n")


# --------------------------------------------------------------------------------------------
# The launcher
# --------------------------------------------------------------------------------------------


class Launcher:
    """Starts, watches and stops the processes of one run. Use :func:`fly` for the whole job."""

    def __init__(self, mission: Any, opts: FlyOptions, out_dir: Path) -> None:
        self.mission = mission
        self.opts = opts
        self.out_dir = out_dir
        self.children: list[Child] = []
        self.autopilot = opts.autopilot or mission.vehicle.autopilot
        self.response = opts.response or mission.vehicle.response
        self.estimate = opts.estimate or mission.vehicle.estimate
        self.seed = mission.vehicle.seed if opts.seed is None else opts.seed
        self.timing = opts.timing or mission.vehicle.timing
        self.ids = tuple(mission.ids)
        self.t_start = time.time()

    # ------------------------------------------------------------------ process handling

    def _start(self, role: str, agent: int | None, cmd: list[str], out: str, err: str) -> Child:
        fo = open(self.out_dir / out, "ab")  # noqa: SIM115 - closed when the child exits
        fe = fo if err == out else open(self.out_dir / err, "ab")  # noqa: SIM115
        # No SIGINT/SIGTERM between the fork and the bookkeeping: every child is recorded.
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
        try:
            proc = subprocess.Popen(
                cmd,
                stdin=subprocess.DEVNULL,
                stdout=fo,
                stderr=fe if fe is not fo else subprocess.STDOUT,
                cwd=os.getcwd(),
                env=child_env(),
                start_new_session=True,
                preexec_fn=_die_with_parent,  # single-threaded launcher
            )
            child = Child(role, agent, cmd, proc, [fo] if fe is fo else [fo, fe], log_name=out)
            self.children.append(child)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        self.write_pids()
        return child

    def write_pids(self) -> None:
        """Record every started process (role, agent, pid, command, exit code) in pids.json."""
        data = {
            "launcher_pid": os.getpid(),
            "mission": str(self.opts.mission_path),
            "processes": [
                {
                    "role": c.role,
                    "agent": c.agent,
                    "pid": c.pid,
                    "cmd": c.cmd,
                    "exit_code": c.exit_code,
                    "stopped_by_launcher": c.stopped_by_launcher,
                    **({"hosted_with": list(c.hosted_with)} if c.hosted_with else {}),
                }
                for c in self.children
            ],
        }
        tmp = self.out_dir / "pids.json.tmp"
        tmp.write_text(json.dumps(data, indent=2) + "\n")
        tmp.replace(self.out_dir / "pids.json")

    def _in_netns(self, agent: int, cmd: list[str]) -> list[str]:
        """``cmd`` run in agent ``agent``'s network namespace, if it has one (``ip netns exec``
        execs in place: the PID is the command's own)."""
        ns = self.opts.netns.get(agent)
        return ["ip", "netns", "exec", ns, *cmd] if ns else cmd

    def _estimate_args(self) -> list[str]:
        return ["--estimate", self.estimate, "--seed", str(self.seed)]

    def _failsafe_args(self) -> list[str]:
        out: list[str] = []
        for item in DEPLOYMENT_FAILSAFE_PARAMS.get(self.autopilot, ()):
            out += ["--param", item]
        return out

    def truth_path(self, agent: int) -> Path:
        """The ground-truth log of agent ``agent``'s vehicle in the run directory."""
        return self.out_dir / rpt.truth_log_name(agent)

    def start_vehicles(self) -> None:
        homes = vehicle_homes(self.mission)
        py = [self.opts.python, "-m", "sim_bridge"]
        b = self.opts.instance_base
        if self.opts.vehicles_in_one_process:
            # one swarm process for every vehicle, or one per host (--hosts: contiguous blocks
            # of agents, each in its host's namespace; logs vehicles_<k>.log)
            groups: dict[str, list[int]] = {}
            for i, agent in enumerate(self.ids):
                groups.setdefault(self.opts.netns.get(agent, ""), []).append(i)
            for k, idx in enumerate(groups.values()):
                if idx != list(range(idx[0], idx[0] + len(idx))):
                    raise ValueError(f"agents {idx} of one namespace are not contiguous")
                cmd = [
                    *py, "swarm", "--instance-base", str(b + idx[0]), "--count", str(len(idx)),
                    "--autopilot", self.autopilot, "--response", self.response,
                    "--gcs-port", "0", "--timing", self.timing,
                    "--homes", ";".join(f"{la:.9f},{lo:.9f},{al:.3f}"
                                        for la, lo, al in (homes[i] for i in idx)),
                    *self._estimate_args(), *self._failsafe_args(),
                    "--truth-log", ";".join(str(self.truth_path(self.ids[i])) for i in idx),
                ]  # fmt: skip
                if self.opts.vehicle_tick_hz is not None:
                    cmd += ["--tick-hz", f"{self.opts.vehicle_tick_hz:g}"]
                log = "vehicles.log" if len(groups) == 1 else f"vehicles_{k + 1}.log"
                child = self._start("swarm", None, self._in_netns(self.ids[idx[0]], cmd), log, log)
                boost_priority(child.pid, SWARM_NICE)
            return
        for i, (agent, (lat, lon, alt)) in enumerate(zip(self.ids, homes, strict=True)):
            cmd = [
                *py, "vehicle", "--instance", str(b + i),
                "--home", f"{lat:.9f},{lon:.9f},{alt:.3f}",
                "--autopilot", self.autopilot, "--response", self.response, "--gcs-port", "0",
                *self._estimate_args(), *self._failsafe_args(),
                "--truth-log", str(self.truth_path(agent)),
                "--timing", self.timing,
            ]  # fmt: skip
            if self.opts.vehicle_tick_hz is not None:
                cmd += ["--tick-hz", f"{self.opts.vehicle_tick_hz:g}"]
            cmd += self.opts.vehicle_args.get(agent, [])
            cmd = self._in_netns(agent, cmd)
            log = f"vehicle_{agent}.log"
            child = self._start("vehicle", agent, cmd, log, log)
            boost_priority(child.pid, SWARM_NICE)  # the physical world goes first, as the swarm

    def start_companions(self) -> None:
        if self.opts.companions_per_process > 1:
            self.start_hosted_companions(self.opts.companions_per_process)
            return
        b = self.opts.instance_base
        for i, agent in enumerate(self.ids):
            mission_path = self.opts.agent_missions.get(agent, self.opts.mission_path)
            cmd = [
                self.opts.python, "-m", "companion", "run", str(mission_path),
                "--agent", str(agent), "--mavlink", f"udpin://127.0.0.1:{api_target_port(b + i)}",
                "--log", str(self.out_dir),
                "--response", self.response, "--autopilot", self.autopilot,
            ]  # fmt: skip
            if self.opts.zenoh_base_port is not None:
                cmd += ["--zenoh-base-port", str(self.opts.zenoh_base_port)]
            if self.opts.keys_dir is not None:
                cmd += ["--keys", str(self.opts.keys_dir)]
            cmd = self._in_netns(agent, cmd)
            self._start(
                "companion", agent, cmd, f"companion_{agent}.stdout", f"companion_{agent}.stderr"
            )
            # Spread the start-up CPU burst (imports, MAVSDK server, Zenoh session) of N
            # companions: on 2 cores, N simultaneous starts starve the first ones' links.
            if i + 1 < len(self.ids):
                time.sleep(COMPANION_STAGGER_S)

    def start_hosted_companions(self, k: int) -> None:
        """``k`` companions per process (``python -m sitl.host``), agents in mission order; each
        hosted agent is one ``companion`` entry of pids.json (the same pid, ``hosted_with``)."""
        b = self.opts.instance_base
        groups = [list(enumerate(self.ids))[g:g + k] for g in range(0, len(self.ids), k)]
        for n, group in enumerate(groups, 1):
            agents = tuple(a for _, a in group)
            cmd = [self.opts.python, "-m", "sitl.host", str(self.opts.mission_path)]
            for i, agent in group:
                cmd += ["--agent", f"{agent}=udpin://127.0.0.1:{api_target_port(b + i)}"]
            cmd += ["--log", str(self.out_dir), "--response", self.response,
                    "--autopilot", self.autopilot]  # fmt: skip
            if self.opts.zenoh_base_port is not None:
                cmd += ["--zenoh-base-port", str(self.opts.zenoh_base_port)]
            if self.opts.keys_dir is not None:
                cmd += ["--keys", str(self.opts.keys_dir)]
            stem = f"companion_host{n}"
            first = self._start("companion", agents[0], cmd, f"{stem}.stdout", f"{stem}.stderr")
            first.log_stem, first.hosted_with = stem, agents
            first.hosted_log = self.out_dir / f"agent_{agents[0]}.jsonl"
            for agent in agents[1:]:  # the same process, one entry per agent
                self.children.append(Child(
                    "companion", agent, cmd, first.proc, log_stem=stem, hosted_with=agents,
                    hosted_log=self.out_dir / f"agent_{agent}.jsonl"))
            self.write_pids()
            if n < len(groups):  # the host staggers its own agents; then the next process
                time.sleep(COMPANION_STAGGER_S * len(agents))

    def wait_vehicles_ready(self, timeout_s: float) -> str | None:
        """Wait until every emulator process printed its "ready" line; the failure reason if
        one exited or the wait timed out, else None."""
        deadline = time.monotonic() + timeout_s
        vehicles = [c for c in self.children if c.role != "companion"]
        while True:
            for c in vehicles:
                if c.poll() is not None:
                    return (
                        f"{c.role} of agent {c.agent} could not start (exit {c.exit_code}): "
                        f"{self.stderr_tail(c) or 'no output'}"
                    )
            logs = [c.log_name for c in vehicles]
            ready = 0
            for name in logs:
                with contextlib.suppress(OSError):
                    ready += " ready" in (self.out_dir / name).read_text(errors="replace")
            if ready == len(logs):
                return None
            if time.monotonic() > deadline:
                return f"emulated vehicles not ready after {timeout_s:.0f} s ({ready}/{len(logs)})"
            time.sleep(0.1)

    def stop_all(self) -> None:
        """Stop every child still running, companions first: SIGTERM, bounded wait, SIGKILL;
        then SIGKILL anything left in the children's own process groups."""
        for group in (("companion",), ("vehicle", "swarm")):
            live = [c for c in self.children if c.role in group and c.poll() is None]
            signalled: set[int] = set()  # one SIGTERM per process (a second one: exit at once)
            for c in live:
                c.stopped_by_launcher = True
                if c.pid in signalled:
                    continue
                signalled.add(c.pid)
                with contextlib.suppress(ProcessLookupError):
                    c.proc.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + STOP_GRACE_S
            for c in live:
                try:
                    c.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    with contextlib.suppress(ProcessLookupError):
                        c.proc.kill()
                    with contextlib.suppress(subprocess.TimeoutExpired):
                        c.proc.wait(timeout=STOP_GRACE_S)
                c.poll()
        for c in self.children:  # grandchildren, if any, share the child's session/group
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(c.pid, signal.SIGKILL)
            c._close()  # a hosted agent's exit came from its log: its process's files
        self.write_pids()

    # ------------------------------------------------------------------ watching

    def stderr_tail(self, child: Child) -> str:
        """Last meaningful line of a child's stderr (or log), for a one-line reason."""
        name = (
            f"{child.log_stem or f'companion_{child.agent}'}.stderr"
            if child.role == "companion"
            else (child.log_name or "vehicles.log")
        )
        try:
            lines = (self.out_dir / name).read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        for line in reversed(lines):
            if line.strip():
                return line.strip()[:300]
        return ""

    def watch(
        self, deadline_s: float, progress: Progress, on_tick: Callable[[], None]
    ) -> str | None:
        """Wait for the companions to finish. Returns the launcher's failure reason, or None
        when every companion exited on its own (the report decides about success).

        A vehicle process that dies does not stop the others: its companion loses its link
        and the surviving companions lose a neighbour, and each flies its own failsafe (hold,
        then land and disarm); the launcher waits for all of them (bounded by ``deadline_s``)
        and returns a reason naming the dead vehicle. One ``swarm`` process dying leaves no
        vehicle to land: it returns at once."""
        t_fail: float | None = None
        reason: str | None = None  # a vehicle died: the failure, whatever the companions do
        comps = [c for c in self.children if c.role == "companion"]
        vehicles = [c for c in self.children if c.role != "companion"]
        while True:
            progress.update()
            on_tick()
            for c in vehicles:
                if c.poll() is not None and reason is None:
                    who = "vehicles" if c.agent is None else f"agent {c.agent}"
                    reason = (
                        f"{c.role} of {who} exited {c.exit_code} during the flight: "
                        f"{self.stderr_tail(c) or 'no output'}"
                    )
                    self.write_pids()
                    if c.role == "swarm":
                        return reason
            for c in comps:
                if c.poll() not in (None, 0) and t_fail is None:
                    t_fail = time.monotonic()
                    self.write_pids()
            if all(c.poll() is not None for c in comps):
                self.write_pids()
                return reason
            now = time.monotonic()
            if reason is None and t_fail is not None and now - t_fail > FAILURE_GRACE_S:
                # companions still landing (the formation descent lands one after the other)
                # may finish: their vehicles are in the air; the deadline still bounds it
                landing = any(
                    c.poll() is None and progress.views.get(c.agent) is not None
                    and progress.views[c.agent].phase == "LAND" for c in comps
                )
                if not landing:
                    return None  # the report names the first failed companion
            if now > deadline_s:
                phases = ", ".join(f"{i}:{v.phase}" for i, v in progress.views.items())
                late = (
                    f"timeout after {self.opts.timeout_s:.0f} s (--timeout) with companions still "
                    f"running; phases {phases}"
                )
                return late if reason is None else f"{reason}; then {late}"
            time.sleep(0.2)

    def vehicles_airborne(self) -> list[int]:
        """Agents whose emulated vehicle is alive and, by the last line of its truth log, armed
        in LAND or RTL (an autopilot failsafe bringing it down, or landed with its auto-disarm
        still due) or in OFFBOARD / GUIDED when its companion ended by itself (its
        companion-loss failsafe still due); a vehicle hovering in HOLD waits for a pilot, not
        for the run, and a log without the fields counts as down."""
        alive = {c.agent for c in self.children if c.role == "vehicle" and c.poll() is None}
        if any(c.role == "swarm" and c.poll() is None for c in self.children):
            alive = set(self.ids)
        # a companion that ended by itself (not stopped by the launcher) leaves its vehicle to
        # the autopilot's companion-loss failsafe
        left = {c.agent for c in self.children if c.role == "companion"
                and not c.stopped_by_launcher and c.exit_code is not None}
        out = []
        for agent in self.ids:
            if agent not in alive:
                continue
            last = _last_json_line(self.truth_path(agent))
            modes = LANDING_MODES + (FAILSAFE_DUE_MODES if agent in left else ())
            if (last is not None and last.get("armed") is True and last.get("mode") in modes):
                out.append(agent)
        return out

    def wait_vehicles_down(self, deadline_s: float, on_tick: Callable[[], None]) -> list[int]:
        """Wait, until ``deadline_s`` (monotonic), for every vehicle still airborne after its
        companion exited (an autopilot failsafe landing it) to land or disarm; returns the
        agents still airborne at the deadline."""
        while True:
            up = self.vehicles_airborne()
            if not up or time.monotonic() > deadline_s:
                return up
            on_tick()
            time.sleep(0.2)

    def exit_codes(self) -> dict[int, int | None]:
        """Companion exit status per agent id (None: stopped by the launcher / still running)."""
        out: dict[int, int | None] = {}
        for c in self.children:
            if c.role == "companion" and c.agent is not None:
                out[c.agent] = None if c.stopped_by_launcher else c.exit_code
        return out

    def first_companion_failure(self) -> str | None:
        """One line for the first companion that exited non-zero on its own (by exit time)."""
        failed = [
            c
            for c in self.children
            if c.role == "companion" and not c.stopped_by_launcher and c.exit_code not in (None, 0)
        ]
        if not failed:
            return None
        logs = {
            c.agent: rpt.read_agent_log(self.out_dir / f"agent_{c.agent}.jsonl", c.agent or 0)
            for c in failed
        }

        def first_fault_t(c: Child) -> float:
            """Time of the agent's first abnormal phase change (FAILSAFE, ABORTED, or LAND with
            a reason) or stop signal: the root cause is the agent that failed first, not the
            first listed."""
            for ev in logs[c.agent].events:
                d = str(ev.get("detail", ""))
                if ev.get("event") == "signal" or ev.get("event") == "phase" and (
                    "-> FAILSAFE" in d or "-> ABORTED" in d or "-> LAND:" in d
                ):
                    return float(ev.get("t", float("inf")))
            return float("inf")

        c = min(failed, key=first_fault_t)
        log = logs[c.agent]
        why = (log.summary or {}).get("reason") or self.stderr_tail(c) or "no output"
        phase = log.last_phase()
        where = f"in phase {phase}" if phase else "before its first log line"
        return f"agent {c.agent}: companion exited {c.exit_code} {where}: {why}"


# --------------------------------------------------------------------------------------------
# The whole job
# --------------------------------------------------------------------------------------------


def load_for_flight(path: Path) -> tuple[Any, rpt.Geometry]:
    """Load and validate the mission (UserError on a bad file) and its formation geometry."""
    from companion.config import load_mission

    mission = load_mission(path)
    spec = mission.formation_spec()
    return mission, rpt.Geometry.from_spec(spec)


def check_options(mission: Any, opts: FlyOptions) -> None:
    """Port and option sanity (UserError)."""
    n = len(mission.agents)
    if opts.instance_base < 0 or opts.instance_base + n - 1 > MAX_INSTANCE:
        raise UserError(
            f"--instance-base {opts.instance_base}: instances {opts.instance_base}.."
            f"{opts.instance_base + n - 1} leave 0..{MAX_INSTANCE} (sysid = instance + 1 <= 255); "
            "use a smaller base"
        )
    if opts.timeout_s is not None and opts.timeout_s <= 0:
        raise UserError(f"--timeout {opts.timeout_s}: must be > 0 s")
    if opts.seed is not None and not 0 <= opts.seed <= 999999:
        raise UserError(f"--seed {opts.seed}: use an integer 0..999999")
    unknown = sorted(set(opts.vehicle_args) - {int(a.id) for a in mission.agents})
    if unknown:
        raise UserError(f"--vehicle-args: agent {unknown[0]} is not in the mission; use one of "
                        f"{[int(a.id) for a in mission.agents]}")
    if opts.vehicle_args and opts.vehicles_in_one_process:
        raise UserError("--vehicle-args: needs one emulator process per vehicle; add "
                        "--vehicle-per-process")
    if opts.companions_per_process < 1:
        raise UserError(f"--companions-per-process {opts.companions_per_process}: use 1 (one "
                        "process per drone, the default) or more")
    if opts.zenoh_base_port is not None and not 1024 <= opts.zenoh_base_port <= 65535 - n:
        raise UserError(
            f"--zenoh-base-port {opts.zenoh_base_port}: use a port in 1024..{65535 - n}"
        )


def prepare_keys(mission: Any, opts: FlyOptions, out_dir: Path) -> str:
    """The mesh security of the flight ("none" or "tls"). With ``--secure`` on a plain mission,
    creates the fleet keys in ``out_dir/keys`` and sets ``opts.keys_dir``; a mission with
    ``security = "tls"`` keeps its own keys, checked here (UserError before anything starts)."""
    from companion.mesh.mesh import mesh_identity
    from companion.mesh.security import generate_fleet_keys

    if mission.transport.security == "tls":
        for a in mission.agents:
            mesh_identity(mission, int(a.id))
        return "tls"
    if not opts.secure:
        return "none"
    keys = out_dir / "keys"
    ids = [int(a.id) for a in mission.agents]
    generate_fleet_keys(keys, ids, list(mission.transport.operators),
                        fleet=mission.mission.name, days=2, force=True)  # fmt: skip
    opts.keys_dir = keys.resolve()
    return "tls"


def make_report(
    out_dir: Path,
    mission: Any,
    geometry: rpt.Geometry,
    autopilot: str,
    exit_codes: dict[int, int | None] | None,
    failure_reason: str | None,
    plots: bool = True,
    extra: dict[str, Any] | None = None,
) -> tuple[dict[str, Any], list[Path]]:
    """Build report.json (and the plots) from the logs in ``out_dir``."""
    from companion.convergence import ConvergenceRule

    dt = min(0.02, 1.0 / float(mission.mission.rate_hz))
    run = rpt.load_run(out_dir, geometry, dt_s=dt, origin=mission.mission.origin)
    report = rpt.build_report(
        run,
        mission=mission.mission.name,
        autopilot=autopilot,
        distance_tol=mission.phases.converged_distance_tol,
        volume_tol=mission.phases.converged_volume_tol,
        rule=ConvergenceRule.from_phases(mission.phases),
        exit_codes=exit_codes,
        failure_reason=failure_reason,
        extra=extra,
    )
    paths: list[Path] = []
    if plots:
        try:
            paths = rpt.plot_report(run, out_dir, title=mission.mission.name)
        except Exception as exc:  # a plot problem must not hide the result
            report["plot_error"] = f"{type(exc).__name__}: {exc}"
    report["plots"] = [p.name for p in paths]
    rpt.write_report(out_dir, report)
    return report, paths


def resolve_vehicle_mode(mission: Any, opts: FlyOptions) -> None:
    """Auto vehicle mode (``vehicles_in_one_process=None``): one ``sim-bridge swarm`` process at
    ``SWARM_TICK_HZ`` from ``ONE_PROCESS_FROM_N`` agents (each extra vehicle then costs ~2.5 % of
    a core instead of ~8 % for a process of its own), one process per vehicle below."""
    if opts.vehicles_in_one_process is None:
        opts.vehicles_in_one_process = len(mission.agents) >= ONE_PROCESS_FROM_N
        if opts.vehicles_in_one_process and opts.vehicle_tick_hz is None:
            opts.vehicle_tick_hz = SWARM_TICK_HZ


def fly(opts: FlyOptions, echo: Callable[[str], None] = print) -> FlyResult:
    """Fly a mission end to end; always writes report.json; never leaves a process behind."""
    mission, geometry = load_for_flight(opts.mission_path)
    check_options(mission, opts)
    resolve_vehicle_mode(mission, opts)
    if opts.timeout_s is None:
        opts.timeout_s = default_timeout_s(mission)
    out_dir = opts.out_dir or default_out_dir(mission.mission.name)
    out_dir.mkdir(parents=True, exist_ok=True)
    cleared = clear_previous_run(out_dir)
    if cleared:
        echo(f"{out_dir}: removed {cleared} file(s) of a previous flight (logs, report, plots)")
    with contextlib.suppress(OSError, shutil.SameFileError):
        shutil.copyfile(opts.mission_path, out_dir / "mission.toml")
    security = prepare_keys(mission, opts, out_dir)
    launcher = Launcher(mission, opts, out_dir)
    title = (
        f"{mission.mission.name}: {len(mission.agents)} agents, {launcher.autopilot} "
        f"({launcher.response}, estimate {launcher.estimate}) -> {out_dir}"
        + (", mesh mTLS + access control" if security == "tls" else "")
    )
    echo(title)

    def on_signal(signum: int, _frame: Any) -> None:
        raise Interrupted(signal.Signals(signum).name)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    reason: str | None = None
    interrupted = False
    live = None
    try:
        progress = Progress(out_dir, geometry)
        t0 = time.monotonic()
        if opts.progress == "live":
            from rich.console import Console
            from rich.live import Live

            live = Live(
                progress.render(0.0, title), console=Console(stderr=False), refresh_per_second=4
            )
            live.start()

        def tick() -> None:
            if opts.on_tick is not None:
                opts.on_tick()
            if live is not None:
                live.update(progress.render(time.monotonic() - t0, title))
            elif opts.progress == "lines":
                for agent, phase in progress.phase_changes():
                    echo(f"[{time.monotonic() - t0:6.1f} s] agent {agent}: {phase}")

        launcher.start_vehicles()
        reason = launcher.wait_vehicles_ready(VEHICLE_READY_TIMEOUT_S)
        if reason is None:
            launcher.start_companions()
            reason = launcher.watch(t0 + opts.timeout_s, progress, tick)
            if launcher.vehicles_airborne():
                up = launcher.vehicles_airborne()
                echo(f"companions done; waiting for vehicle(s) of agent(s) {up} still landing "
                     "under their autopilot's failsafe")
                still = launcher.wait_vehicles_down(
                    min(t0 + opts.timeout_s, time.monotonic() + LANDING_WAIT_S), tick
                )
                if still and reason is None:
                    reason = (f"vehicle(s) of agent(s) {still} still in the air "
                              f"{LANDING_WAIT_S:.0f} s after their companions exited")
    except Interrupted as exc:
        interrupted = True
        reason = f"interrupted by {exc.signame}"
    finally:
        # Ignore further Ctrl-C while stopping: stopping must complete.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        try:
            if live is not None:
                live.stop()
            launcher.stop_all()
        finally:
            for s, h in old.items():
                signal.signal(s, h)
    if reason is None:
        reason = launcher.first_companion_failure()
    elapsed = time.time() - launcher.t_start
    report, plots = make_report(
        out_dir,
        mission,
        geometry,
        launcher.autopilot,
        launcher.exit_codes(),
        reason,
        plots=opts.plots,
        extra={
            "response": launcher.response,
            "estimate": launcher.estimate,
            "seed": launcher.seed,
            "timing": launcher.timing,
            "out_dir": str(out_dir),
            "wall_time_s": round(elapsed, 2),
            "timeout_s": opts.timeout_s,
            "instance_base": opts.instance_base,
            "zenoh_base_port": opts.zenoh_base_port,
            "vehicles_in_one_process": opts.vehicles_in_one_process,
            "vehicle_tick_hz": opts.vehicle_tick_hz,
            "companions_per_process": opts.companions_per_process,
            "launcher_reason": reason,
            "mesh_security": security,
        },
    )
    ok = bool(report["success"])
    code = 0 if ok else (130 if interrupted else 1)
    return FlyResult(code, str(report["reason"]), out_dir, report, plots)


def summary_lines(report: dict[str, Any], out_dir: Path, plots: list[Path]) -> list[str]:
    """Human summary of a report (what `sim-bridge fly` / `report` print at the end)."""

    def f(v: Any, fmt: str, unit: str) -> str:
        return "-" if v is None else f"{v:{fmt}} {unit}"

    lines = [
        f"converged: {'yes' if report['converged'] else 'no'}"
        + (
            f" in {report['convergence_time_s']:.1f} s"
            if report.get("convergence_time_s") is not None
            else ""
        )
        + f"; final max distance error {f(report['max_final_distance_error_m'], '.4f', 'm')}"
        + f", volume error {f(report['max_final_volume_error_m3'], '.4f', 'm^3')}"
        + ", volume signs "
        + (
            "-"
            if report.get("max_final_volume_error_m3") is None
            else ("ok" if report["volume_signs_ok"] else "WRONG")
        ),
        f"smallest pair margin r-c {f(report['min_margin_m'], '.3f', 'm')}"
        + (
            f" (truth; estimate {f(report.get('min_margin_estimate_m'), '.3f', 'm')})"
            if report.get("margin_source") == "truth"
            else ""
        )
        + ("  COLLISION" if report.get("collision") else "")
        + f"; landed and disarmed: {'yes' if report['landed_disarmed'] else 'no'}",
    ]
    rates = [
        a.get("control_rate_hz")
        for a in report["per_agent"].values()
        if a.get("control_rate_hz") is not None
    ]
    ages = [
        a.get("neighbour_age_ms_p99")
        for a in report["per_agent"].values()
        if a.get("neighbour_age_ms_p99") is not None
    ]
    if rates:
        lines.append(
            f"control rate {min(rates):.1f}-{max(rates):.1f} Hz; neighbour age p99 "
            f"<= {max(ages):.0f} ms"
            if ages
            else f"control rate {min(rates):.1f} Hz"
        )
    lines.append(f"report: {out_dir / 'report.json'}")
    if plots:
        lines.append("plots: " + ", ".join(str(p) for p in plots))
    verdict = "SUCCESS" if report["success"] else f"FAILED: {report['reason']}"
    lines.append(verdict)
    return lines


def _last_json_line(path: Path, tail_bytes: int = 4096) -> dict[str, Any] | None:
    """The last complete JSON object line of ``path`` (reads only its tail), or None."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - tail_bytes))
            lines = f.read().splitlines()
    except OSError:
        return None
    for raw in reversed(lines):
        try:
            obj = json.loads(raw)
        except ValueError:
            continue
        if isinstance(obj, dict):
            return obj
    return None
