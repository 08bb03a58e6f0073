"""Fault campaign: randomised SITL flights of the shipped missions, each with injected faults.

    python3 benchmarks/fault_campaign.py --runs 100 --seed 1 --parallel 2 --out runs/campaign

Each run flies a shipped mission (``configs/``, the 4-agent ones by default: they fit the
emulator instance blocks below) with the real ``sim-bridge fly`` (a subprocess: its own
``--instance-base``, ``--zenoh-base-port`` and ``--out``), on a drawn flavour (px4, ardupilot)
and response (ideal, realistic), and injects one or two faults drawn at random, each at a random
time in the formation phase (``FORMATION_DELAY_S`` after the first companion logs
``-> FORMATION``), from outside:

- ``kill_companion`` / ``stop_companion``: SIGKILL, or SIGSTOP (SIGCONT after ``STOP_S``), one
  companion (its PID from the run directory's ``pids.json``);
- ``kill_vehicle``: SIGKILL one emulated vehicle;
- ``link_loss`` / ``link_delay``: 20 % packet loss, or 200 ms delay, both ways on one vehicle's
  MAVLink link; ``telemetry_nan`` / ``telemetry_zero``: a burst of NaN, or zero (lat = lon = 0),
  position telemetry from one vehicle. These are emulator options (``sim-bridge fly
  --vehicle-args 'ID=--link-loss 0.2 --link-fault-at usr1'``...) armed at start and triggered by
  SIGUSR1 to that vehicle's process at the drawn time;
- ``spoof_seq``: a Zenoh node of its own sends states for a real agent id with seq = 2^64-1
  and a far-future timestamp; ``spoof_phantom``: forged states for a real agent id placed 0.3 m
  from another agent for ``ATTACK_S``, plus an unknown agent id nearby;
- ``token_flood``: 2000 foreign liveliness tokens, never removed until the run ends;
- ``malformed_flood``: random, truncated, wrong-version, miskeyed, non-finite payloads on
  every agent's state key and on the command key for ``ATTACK_S``.

Per run it records: collisions (``report.json``, on the emulator truth), every surviving vehicle
(every vehicle not killed) landed and disarmed (the last line of its truth log: on the ground,
at rest, disarmed), processes left running once ``sim-bridge fly`` returned (every PID of
``pids.json``, checked against its command line; any found is stopped by PID and counted), data
lost (``report.json`` valid strict JSON; every flight log parses and has its summary line, for
each companion not SIGKILLed; every truth log parses), the outcome and the reason. Prints a rich
table and writes ``campaign.json`` (plan, per-run records, totals) into ``--out``.

The plan is drawn from ``--seed`` alone (``--plan`` prints it without flying), so a run can be
replayed (``--only K``). Two runs fly at once at most with the default slots (instances 24-27 and
34-37, Zenoh ports 19150-19249); ``--timing fast`` (default) skips the autopilots' real start-up
delays (ArduCopter: ~41 s), which the faults do not need.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import queue
import random
import signal
import struct
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

MISSIONS = ("configs/paper_tetrahedron.toml", "configs/tetrahedron_4m.toml",
            "configs/tetrahedron_8m.toml")
AUTOPILOTS = ("px4", "ardupilot")
RESPONSES = ("ideal", "realistic")
FAULTS = ("kill_companion", "stop_companion", "kill_vehicle", "link_loss", "link_delay",
          "telemetry_nan", "telemetry_zero", "spoof_seq", "spoof_phantom", "token_flood",
          "malformed_flood")
VEHICLE_FAULTS = {  # emulator options, armed at start, triggered by SIGUSR1
    "link_loss": ["--link-loss", "0.2", "--link-fault-at", "usr1"],
    "link_delay": ["--link-delay-ms", "200", "--link-fault-at", "usr1"],
    "telemetry_nan": ["--telemetry-fault", "nan@usr1+1"],
    "telemetry_zero": ["--telemetry-fault", "zero@usr1+1"],
}
ZENOH_FAULTS = ("spoof_seq", "spoof_phantom", "token_flood", "malformed_flood")
TWO_FAULTS_P = 0.3  # probability of a second fault in a run
FORMATION_DELAY_S = (0.0, 3.0)  # fault time after the first "-> FORMATION"
STOP_S = (5.0, 12.0)  # SIGSTOP duration
ATTACK_S = 8.0  # spoof_phantom / malformed_flood duration
FLOOD_TOKENS = 2000
FLY_TIMEOUT_S = 200.0  # sim-bridge fly --timeout
HARD_TIMEOUT_S = 300.0  # the harness's own bound on a run (then SIGTERM, SIGKILL)
FORMATION_WAIT_S = 150.0  # no "-> FORMATION" by then: the faults are not injected
LANDED_ALT_M = 0.3  # truth: on the ground (ENU up from home)
LANDED_SPEED_MPS = 0.3
SLOTS = ((24, 19150), (34, 19200))  # (emulator instance base, Zenoh port block) per slot


@dataclass
class Fault:
    """One injected fault: its kind, target agent, delay after FORMATION (s), duration (s)."""

    kind: str
    agent: int
    delay_s: float
    duration_s: float = 0.0
    victim: int | None = None  # spoof_phantom: the agent the phantom sits next to
    injected_t: float | None = None  # wall time of the injection (filled when flown)
    note: str = ""


@dataclass
class RunSpec:
    """One planned run."""

    index: int
    mission: str
    autopilot: str
    response: str
    seed: int
    faults: list[Fault] = field(default_factory=list)


def mission_ids(path: str) -> list[int]:
    """Agent ids of a mission file."""
    from companion.config import load_mission

    return [int(a.id) for a in load_mission(REPO / path).agents]


def make_plan(runs: int, seed: int, missions: tuple[str, ...], faults: tuple[str, ...]
              ) -> list[RunSpec]:
    """Draw ``runs`` runs from ``seed``: the first fault of each run walks a shuffled cycle of
    ``faults`` (every kind in every len(faults) runs), a second one is drawn with
    TWO_FAULTS_P on another agent."""
    rng = random.Random(seed)
    ids = {m: mission_ids(m) for m in missions}
    plan: list[RunSpec] = []
    cycle: list[str] = []
    for k in range(runs):
        if not cycle:
            cycle = list(faults)
            rng.shuffle(cycle)
        m = rng.choice(missions)
        spec = RunSpec(k, m, rng.choice(AUTOPILOTS), rng.choice(RESPONSES), rng.randrange(1000))
        kinds = [cycle.pop()]
        if rng.random() < TWO_FAULTS_P:
            kinds.append(rng.choice(faults))
        agents = rng.sample(ids[m], len(kinds))
        for kind, agent in zip(kinds, agents, strict=True):
            f = Fault(kind, agent, round(rng.uniform(*FORMATION_DELAY_S), 2))
            if kind == "stop_companion":
                f.duration_s = round(rng.uniform(*STOP_S), 2)
            elif kind in ("spoof_phantom", "malformed_flood"):
                f.duration_s = ATTACK_S
            if kind == "spoof_phantom":
                f.victim = rng.choice([i for i in ids[m] if i != agent])
            spec.faults.append(f)
        plan.append(spec)
    return plan


# ---------------------------------------------------------------------------------------------
# One run (in its own process: `fault_campaign.py --one SPEC_JSON`)
# ---------------------------------------------------------------------------------------------


class Attacker:
    """A Zenoh node of its own, linked to every agent's endpoint (multicast scouting off)."""

    def __init__(self, mission_path: str, base_port: int) -> None:
        import zenoh

        from companion.config import load_mission

        m = load_mission(REPO / mission_path)
        self.ids = [int(a.id) for a in m.agents]
        self.base = f"{m.transport.prefix}/{m.mission.name}"
        conf = {
            "mode": "peer",
            "listen": {"endpoints": []},
            "connect": {"endpoints": [f"tcp/127.0.0.1:{base_port + i}"
                                      for i in range(len(self.ids))]},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        }
        self.session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
        self.states: dict[int, Any] = {}
        self.tokens: list[Any] = []
        self._lock = threading.Lock()
        self._sub = self.session.declare_subscriber(f"{self.base}/agent/*/state", self._on_state)
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()

    def _on_state(self, sample: Any) -> None:
        from companion.mesh.messages import DecodeError, decode_state

        try:
            aid = int(str(sample.key_expr).split("/")[-2])
            st = decode_state(bytes(sample.payload.to_bytes()), aid)
        except (ValueError, DecodeError):
            return
        with self._lock:
            self.states[aid] = st

    def last(self, aid: int) -> Any:
        with self._lock:
            return self.states.get(aid)

    def put_state(self, aid: int, seq: int, t_ns: int, pos: Any, vel: Any, phase: int) -> None:
        from companion.mesh.messages import AgentState, encode_state

        st = AgentState(aid, seq, t_ns, pos, vel, phase)
        self.session.put(f"{self.base}/agent/{aid}/state", encode_state(st))

    def spoof_seq(self, aid: int) -> str:
        """Three states for agent ``aid`` (its own last position) with seq = 2^64-1."""
        import numpy as np

        st = self.last(aid)
        pos = st.pos_enu_m if st is not None else np.zeros(3)
        phase = int(st.phase) if st is not None else 7
        now = time.time_ns()
        for t_ns in (2**63 - 1, now + 1_500_000_000, now):
            self.put_state(aid, 2**64 - 1, t_ns, pos, np.zeros(3), phase)
            time.sleep(0.02)
        return f"3 states for agent {aid}, seq 2^64-1"

    def spoof_phantom(self, aid: int, victim: int, duration_s: float) -> str:
        """Forged states of agent ``aid`` 0.3 m beside ``victim`` at 50 Hz for ``duration_s``,
        seq ahead of the genuine one; an unknown id 99 likewise."""
        import numpy as np

        def run() -> None:
            t_end = time.monotonic() + duration_s
            seq = (self.last(aid).seq if self.last(aid) is not None else 0) + 1000
            while time.monotonic() < t_end and not self._stop.is_set():
                v = self.last(victim)
                if v is not None:
                    pos = v.pos_enu_m + np.array([0.3, 0.0, 0.0])
                    with contextlib.suppress(Exception):
                        self.put_state(aid, seq, time.time_ns(), pos, np.zeros(3), 7)
                        self.put_state(99, seq, time.time_ns(), pos, np.zeros(3), 7)
                    seq += 1
                time.sleep(0.02)

        self._spawn(run)
        return f"agent {aid} forged 0.3 m from agent {victim} for {duration_s:g} s (+ id 99)"

    def token_flood(self, n: int) -> str:
        """Declare ``n`` foreign liveliness tokens, kept until :meth:`close`."""
        lv = self.session.liveliness()
        for k in range(n):
            self.tokens.append(lv.declare_token(f"{self.base}/alive/{1000 + k}"))
        return f"{n} liveliness tokens"

    def malformed_flood(self, duration_s: float, seed: int) -> str:
        """Bad payloads on every state key and on the command key for ``duration_s``."""
        rng = random.Random(seed)

        def bad_state(aid: int) -> bytes:
            good = struct.pack("<BBHIQq3d3d", 1, 7, 0, aid, rng.randrange(2**63), time.time_ns(),
                               0.0, 0.0, 2.0, 0.0, 0.0, 0.0)
            choice = rng.randrange(6)
            if choice == 0:
                return rng.randbytes(rng.randrange(0, 200))
            if choice == 1:
                return good[: rng.randrange(72)]
            if choice == 2:
                return b"\x09" + good[1:]  # unknown version
            if choice == 3:
                return good[:4] + struct.pack("<I", aid + 1) + good[8:]  # miskeyed
            if choice == 4:
                return good[:24] + struct.pack("<d", math.nan) + good[32:]  # NaN
            return good[:1] + b"\xee" + good[2:]  # unknown phase

        def run() -> None:
            t_end = time.monotonic() + duration_s
            while time.monotonic() < t_end and not self._stop.is_set():
                with contextlib.suppress(Exception):
                    for aid in self.ids:
                        self.session.put(f"{self.base}/agent/{aid}/state", bad_state(aid))
                    self.session.put(f"{self.base}/cmd", rng.randbytes(rng.choice((0, 7, 24, 90))))
                time.sleep(0.005)

        self._spawn(run)
        return f"malformed payloads on {len(self.ids)} state keys + cmd for {duration_s:g} s"

    def _spawn(self, fn: Any) -> None:
        t = threading.Thread(target=fn, daemon=True)
        t.start()
        self._threads.append(t)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5.0)
        for tok in self.tokens:
            with contextlib.suppress(Exception):
                tok.undeclare()
        with contextlib.suppress(Exception):
            self._sub.undeclare()
        with contextlib.suppress(Exception):
            self.session.close()


def read_pids(run_dir: Path) -> list[dict[str, Any]]:
    try:
        return list(json.loads((run_dir / "pids.json").read_text()).get("processes", []))
    except (OSError, ValueError):
        return []


def pid_of(run_dir: Path, role: str, agent: int) -> int | None:
    for p in read_pids(run_dir):
        if p.get("role") == role and p.get("agent") == agent:
            return int(p["pid"])
    return None


def formation_started(run_dir: Path, ids: list[int]) -> bool:
    for aid in ids:
        with contextlib.suppress(OSError):
            if "-> FORMATION" in (run_dir / f"agent_{aid}.jsonl").read_text(errors="replace"):
                return True
    return False


def process_alive(pid: int, cmd: list[str]) -> bool:
    """True if ``pid`` runs and is the process started with ``cmd`` (not a reused PID)."""
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    if stat.rsplit(")", 1)[-1].split()[0] == "Z":
        return False
    return raw.split(b"\0")[:len(cmd)] == [c.encode() for c in cmd]


def strict_json(text: str) -> Any:
    """json.loads that refuses NaN/Infinity (not JSON)."""
    def bad(c: str) -> Any:
        raise ValueError(f"non-JSON constant {c}")
    return json.loads(text, parse_constant=bad)


def check_log(path: Path, need_summary: bool) -> str | None:
    """None if the JSON-lines log is complete, else what is wrong."""
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return f"{path.name} missing"
    bad = 0
    summary = False
    for line in lines:
        try:
            rec = strict_json(line)
        except ValueError:
            bad += 1
            continue
        summary = summary or rec.get("type") == "summary"
    if bad:
        return f"{path.name}: {bad} unreadable line(s)"
    if need_summary and not summary:
        return f"{path.name}: no summary line"
    return None


def truth_final(path: Path) -> dict[str, Any] | None:
    last = None
    with contextlib.suppress(OSError):
        for line in path.read_text(errors="replace").splitlines():
            with contextlib.suppress(ValueError):
                rec = json.loads(line)
                if rec.get("type") == "truth":
                    last = rec
    return last


def analyse(spec: RunSpec, run_dir: Path, ids: list[int], fly_code: int | None,
            stray: list[str]) -> dict[str, Any]:
    """The run's record (see the module docstring)."""
    misses: list[str] = []
    killed_v = {f.agent for f in spec.faults if f.kind == "kill_vehicle" and f.injected_t}
    killed_c = {f.agent for f in spec.faults if f.kind == "kill_companion" and f.injected_t}
    report: dict[str, Any] | None = None
    try:
        report = strict_json((run_dir / "report.json").read_text())
    except (OSError, ValueError) as exc:
        misses.append(f"report.json not valid: {exc}")
    collision = bool(report.get("collision")) if report else None
    if collision:
        misses.append(f"collision (min margin {report.get('min_margin_m')} m)")
    not_landed = []
    for aid in ids:
        if aid in killed_v:
            continue
        t = truth_final(run_dir / f"truth_{aid}.jsonl")
        if t is None:
            not_landed.append(f"{aid}: no truth")
            continue
        up = float(t["pos"][2])
        speed = math.sqrt(sum(float(v) ** 2 for v in t["vel"]))
        armed = t.get("armed")  # absent in an emulator without it: position and speed only
        if up > LANDED_ALT_M or speed > LANDED_SPEED_MPS or armed is True:
            state = {True: "armed", False: "disarmed", None: "armed ?"}[armed]
            not_landed.append(f"{aid}: alt {up:.2f} m, {speed:.2f} m/s, {state}, mode "
                              f"{t.get('mode', '?')}")
    if not_landed:
        misses.append("survivor not landed+disarmed (" + "; ".join(not_landed) + ")")
    if stray:
        misses.append("left running: " + ", ".join(stray))
    lost = []
    for aid in ids:
        why = check_log(run_dir / f"agent_{aid}.jsonl", need_summary=aid not in killed_c)
        if why and not (aid in killed_c and "unreadable" in why):
            lost.append(why)
        if aid not in killed_v:
            why = check_log(run_dir / f"truth_{aid}.jsonl", need_summary=False)
            if why:
                lost.append(why)
    if lost:
        misses.append("data lost: " + "; ".join(lost))
    counters: dict[str, Any] = {}
    for aid in ids:  # what the faults did, as the companions counted it
        with contextlib.suppress(OSError):
            for line in (run_dir / f"agent_{aid}.jsonl").read_text(errors="replace").splitlines():
                if '"summary"' in line:
                    with contextlib.suppress(ValueError, AttributeError):
                        s = json.loads(line)
                        c = {**(s.get("mesh") or {}), **(s.get("link") or {})}
                        counters[str(aid)] = {
                            "final_phase": s.get("final_phase"), "reason": s.get("reason"),
                            **{k: v for k, v in c.items() if v and k.startswith(
                                ("dropped", "ignored", "rejected", "callback", "commands_mal",
                                 "telemetry_", "offset_"))}}
    not_injected = [f.kind for f in spec.faults if f.injected_t is None]
    if not_injected:
        misses.append("not injected: " + ", ".join(not_injected))
    return {
        "index": spec.index, "mission": Path(spec.mission).stem, "autopilot": spec.autopilot,
        "response": spec.response, "seed": spec.seed,
        "faults": [asdict(f) for f in spec.faults],
        "fly_exit_code": fly_code,
        "mission_success": bool(report.get("success")) if report else None,
        "mission_reason": report.get("reason") if report else None,
        "launcher_reason": report.get("launcher_reason") if report else None,
        "collision": collision,
        "min_margin_m": report.get("min_margin_m") if report else None,
        "survivors_landed": not not_landed,
        "not_landed": not_landed,
        "processes_left": stray,
        "data_lost": lost,
        "targets_met": not misses,
        "misses": misses,
        "wall_time_s": report.get("wall_time_s") if report else None,
        "companions": counters,
        "run_dir": str(run_dir),
    }


def fly_one(spec: RunSpec, run_dir: Path, instance_base: int, zenoh_port: int,
            timing: str) -> dict[str, Any]:
    """Fly ``spec`` and inject its faults; returns the run's record."""
    run_dir.mkdir(parents=True, exist_ok=True)
    ids = mission_ids(spec.mission)
    cmd = [sys.executable, "-m", "sim_bridge", "fly", str(REPO / spec.mission),
           "--out", str(run_dir), "--instance-base", str(instance_base),
           "--zenoh-base-port", str(zenoh_port), "--autopilot", spec.autopilot,
           "--response", spec.response, "--timing", timing, "--seed", str(spec.seed),
           "--timeout", f"{FLY_TIMEOUT_S:g}", "--vehicle-per-process", "--no-plots",
           "--no-progress"]
    for f in spec.faults:
        if f.kind in VEHICLE_FAULTS:
            cmd += ["--vehicle-args", f"{f.agent}=" + " ".join(VEHICLE_FAULTS[f.kind])]
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH")
                                     else "")
    (run_dir / "fly_cmd.json").write_text(json.dumps(cmd) + "\n")
    out = open(run_dir / "fly.out", "wb")  # noqa: SIM115
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, start_new_session=True)
    t_start = time.monotonic()
    attacker: Attacker | None = None
    stopped: list[tuple[float, int]] = []  # (SIGCONT time, pid)
    pending = sorted(spec.faults, key=lambda f: f.delay_s)
    t_form: float | None = None
    try:
        while proc.poll() is None and time.monotonic() - t_start < HARD_TIMEOUT_S:
            now = time.monotonic()
            if t_form is None and pending:
                if formation_started(run_dir, ids):
                    t_form = now
                    if any(f.kind in ZENOH_FAULTS for f in pending):
                        try:
                            attacker = Attacker(spec.mission, zenoh_port)
                        except Exception as exc:  # noqa: BLE001 - recorded, not hidden
                            for f in pending:
                                if f.kind in ZENOH_FAULTS:
                                    f.note = f"attacker session failed: {exc}"
                elif now - t_start > FORMATION_WAIT_S:
                    for f in pending:
                        f.note = "formation never started"
                    pending = []
            while pending and t_form is not None and now >= t_form + pending[0].delay_s:
                f = pending.pop(0)
                inject(f, run_dir, attacker, stopped, spec.seed)
            for item in list(stopped):
                if now >= item[0]:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(item[1], signal.SIGCONT)
                    stopped.remove(item)
            time.sleep(0.05)
    finally:
        for f in pending:
            f.note = f.note or "the flight ended before its formation phase"
        for _, pid in stopped:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
        if proc.poll() is None:  # the harness's bound: stop fly as a user would (Ctrl-C)
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if attacker is not None:
            attacker.close()
        out.close()
    time.sleep(0.5)
    stray = []
    for p in read_pids(run_dir):
        if process_alive(int(p["pid"]), list(p.get("cmd", []))):
            stray.append(f"{p.get('role')} {p.get('agent')} (pid {p['pid']})")
            with contextlib.suppress(ProcessLookupError):
                os.kill(int(p["pid"]), signal.SIGKILL)
    rec = analyse(spec, run_dir, ids, proc.returncode, stray)
    if time.monotonic() - t_start >= HARD_TIMEOUT_S:
        rec["misses"].append(f"harness bound {HARD_TIMEOUT_S:g} s reached")
        rec["targets_met"] = False
    return rec


def inject(f: Fault, run_dir: Path, attacker: Attacker | None,
           stopped: list[tuple[float, int]], seed: int) -> None:
    """Inject one fault now (records the time, or why it could not be injected)."""
    role = "companion" if f.kind in ("kill_companion", "stop_companion") else "vehicle"
    try:
        if f.kind in ZENOH_FAULTS:
            if attacker is None:
                f.note = f.note or "no attacker session"
                return
            if f.kind == "spoof_seq":
                f.note = attacker.spoof_seq(f.agent)
            elif f.kind == "spoof_phantom":
                f.note = attacker.spoof_phantom(f.agent, f.victim or f.agent, f.duration_s)
            elif f.kind == "token_flood":
                f.note = attacker.token_flood(FLOOD_TOKENS)
            else:
                f.note = attacker.malformed_flood(f.duration_s, seed)
            f.injected_t = time.time()
            return
        pid = pid_of(run_dir, role, f.agent)
        if pid is None:
            f.note = f"no {role} pid for agent {f.agent}"
            return
        sig = {"kill_companion": signal.SIGKILL, "stop_companion": signal.SIGSTOP,
               "kill_vehicle": signal.SIGKILL}.get(f.kind, signal.SIGUSR1)
        os.kill(pid, sig)
        f.injected_t = time.time()
        if f.kind == "stop_companion":
            stopped.append((time.monotonic() + f.duration_s, pid))
        f.note = f"{signal.Signals(sig).name} -> {role} {f.agent} (pid {pid})"
    except ProcessLookupError:
        f.note = f"{role} of agent {f.agent} already gone"
    except Exception as exc:  # noqa: BLE001 - recorded in the run's record
        f.note = f"injection failed: {type(exc).__name__}: {exc}"


# ---------------------------------------------------------------------------------------------
# The campaign
# ---------------------------------------------------------------------------------------------


def spec_from_json(d: dict[str, Any]) -> RunSpec:
    return RunSpec(d["index"], d["mission"], d["autopilot"], d["response"], d["seed"],
                   [Fault(**f) for f in d["faults"]])


def run_in_subprocess(spec: RunSpec, out: Path, slot: tuple[int, int], k: int,
                      timing: str) -> dict[str, Any]:
    """One run in a fresh process (its own Zenoh session), on ``slot``'s ports."""
    run_dir = out / f"run_{spec.index:03d}"
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "spec.json").write_text(json.dumps(asdict(spec)) + "\n")
    base, zport = slot
    zport += 5 * (k % 10)  # rotate the Zenoh ports of a slot (no lingering sockets)
    res = run_dir / "result.json"
    with contextlib.suppress(OSError):
        res.unlink()
    cmd = [sys.executable, str(Path(__file__).resolve()), "--one", str(run_dir / "spec.json"),
           "--out", str(run_dir), "--instance-bases", str(base), "--zenoh-ports", str(zport),
           "--timing", timing]
    with open(run_dir / "harness.log", "wb") as log:
        p = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, check=False,
                           timeout=HARD_TIMEOUT_S + 180)
    try:
        return json.loads(res.read_text())
    except (OSError, ValueError):
        return {**asdict(spec), "targets_met": False,
                "misses": [f"harness process failed (exit {p.returncode}): see harness.log"],
                "faults": [asdict(f) for f in spec.faults], "mission": Path(spec.mission).stem,
                "run_dir": str(run_dir)}


def table(records: list[dict[str, Any]]) -> Any:
    from rich.table import Table

    t = Table(title="fault campaign", show_lines=False)
    for col in ("#", "mission", "ap/resp", "faults", "coll", "landed", "left", "lost", "ok",
                "outcome / reason"):
        t.add_column(col, overflow="fold")
    for r in records:
        faults = ", ".join(f"{f['kind']}@{f['agent']}" for f in r.get("faults", []))
        t.add_row(
            str(r.get("index")), str(r.get("mission")),
            f"{r.get('autopilot')}/{r.get('response')}", faults,
            {True: "YES", False: "0", None: "?"}[r.get("collision")],
            "yes" if r.get("survivors_landed") else "NO",
            str(len(r.get("processes_left") or [])), str(len(r.get("data_lost") or [])),
            "yes" if r.get("targets_met") else "MISS",
            ("; ".join(r.get("misses") or []) or f"mission: {r.get('mission_reason')}")[:160],
        )
    return t


def markdown(records: list[dict[str, Any]]) -> str:
    """The per-run table as Markdown (docs/benchmarks.md)."""
    rows = ["| # | mission | autopilot/response | faults (kind@agent +delay s) | collision | "
            "survivors landed | left running | data lost | targets | outcome / reason |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for r in records:
        faults = ", ".join(f"{f['kind']}@{f['agent']} +{f['delay_s']:g}"
                           for f in r.get("faults", []))
        why = "; ".join(r.get("misses") or []) or f"mission: {r.get('mission_reason')}"
        rows.append(
            f"| {r.get('index')} | {r.get('mission')} | {r.get('autopilot')}/{r.get('response')} "
            f"| {faults} | {'YES' if r.get('collision') else 'no'} "
            f"| {'yes' if r.get('survivors_landed') else 'NO'} "
            f"| {len(r.get('processes_left') or [])} | {len(r.get('data_lost') or [])} "
            f"| {'met' if r.get('targets_met') else 'MISS'} | {why.replace('|', '/')[:220]} |")
    return "\n".join(rows)


def totals(records: list[dict[str, Any]]) -> dict[str, Any]:
    by_kind: dict[str, list[int]] = {}
    for r in records:
        for f in r.get("faults", []):
            v = by_kind.setdefault(f["kind"], [0, 0])
            v[0] += 1
            v[1] += int(bool(r.get("targets_met")))
    return {
        "runs": len(records),
        "targets_met": sum(bool(r.get("targets_met")) for r in records),
        "collisions": sum(bool(r.get("collision")) for r in records),
        "survivors_not_landed": sum(not r.get("survivors_landed") for r in records),
        "runs_with_processes_left": sum(bool(r.get("processes_left")) for r in records),
        "runs_with_data_lost": sum(bool(r.get("data_lost")) for r in records),
        "mission_success": sum(bool(r.get("mission_success")) for r in records),
        "by_fault": {k: {"runs": v[0], "targets_met": v[1]} for k, v in sorted(by_kind.items())},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--parallel", type=int, default=2, help="runs at once (<= slots)")
    ap.add_argument("--out", type=Path, default=Path("runs/fault_campaign"))
    ap.add_argument("--missions", default=",".join(MISSIONS),
                    help="comma-separated mission files (default: the shipped 4-agent ones)")
    ap.add_argument("--faults", default=",".join(FAULTS), help="comma-separated fault kinds")
    ap.add_argument("--instance-bases", default=",".join(str(s[0]) for s in SLOTS),
                    help="emulator instance base of each slot")
    ap.add_argument("--zenoh-ports", default=",".join(str(s[1]) for s in SLOTS),
                    help="Zenoh port block of each slot (uses 50 ports from each)")
    ap.add_argument("--timing", default="fast", choices=("fast", "auto", "real"))
    ap.add_argument("--only", default=None, help="comma-separated run indices to fly")
    ap.add_argument("--plan", action="store_true", help="print the plan and exit")
    ap.add_argument("--resume", action="store_true",
                    help="keep the runs of --out that already have a result of the same plan "
                    "(continue an interrupted campaign)")
    ap.add_argument("--time-budget", type=float, default=None, metavar="S",
                    help="start no new run after S seconds (the runs not flown are listed)")
    ap.add_argument("--markdown", action="store_true",
                    help="print --out/campaign.json's per-run table as Markdown and exit")
    ap.add_argument("--one", type=Path, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    bases = [int(x) for x in a.instance_bases.split(",")]
    zports = [int(x) for x in a.zenoh_ports.split(",")]
    if a.markdown:
        data = json.loads((a.out / "campaign.json").read_text())
        print(markdown(data["records"]))
        print()
        print(json.dumps(data["totals"]))
        return 0
    if a.one is not None:  # one run, in this process
        spec = spec_from_json(json.loads(a.one.read_text()))
        rec = fly_one(spec, a.out, bases[0], zports[0], a.timing)
        (a.out / "result.json").write_text(json.dumps(rec, indent=1) + "\n")
        return 0
    missions = tuple(m.strip() for m in a.missions.split(",") if m.strip())
    kinds = tuple(k.strip() for k in a.faults.split(",") if k.strip())
    bad = [k for k in kinds if k not in FAULTS]
    if bad or not kinds:
        print(f"--faults: {bad or 'none'} unknown; use some of {', '.join(FAULTS)}",
              file=sys.stderr)
        return 2
    for m in missions:
        if not (REPO / m).is_file():
            print(f"--missions: {m}: file not found", file=sys.stderr)
            return 2
    slots = list(zip(bases, zports, strict=True))[: max(1, a.parallel)]
    plan = make_plan(a.runs, a.seed, missions, kinds)
    if a.only:
        keep = {int(x) for x in a.only.split(",")}
        plan = [s for s in plan if s.index in keep]
    if a.plan:
        for s in plan:
            print(s.index, Path(s.mission).stem, s.autopilot, s.response,
                  [(f.kind, f.agent, f.delay_s) for f in s.faults])
        return 0
    from rich.console import Console

    console = Console(width=200) if not sys.stdout.isatty() else Console()
    a.out.mkdir(parents=True, exist_ok=True)
    load0 = os.getloadavg()
    t0 = time.time()
    todo: queue.Queue[RunSpec] = queue.Queue()
    for s in plan:
        todo.put(s)
    records: dict[int, dict[str, Any]] = {}
    lock = threading.Lock()
    loads: list[float] = []

    if a.resume:
        for s in plan:
            with contextlib.suppress(OSError, ValueError):
                d = a.out / f"run_{s.index:03d}"
                same = json.loads((d / "spec.json").read_text())
                same["faults"] = [{**f, "injected_t": None, "note": ""} for f in same["faults"]]
                if same == asdict(s):
                    records[s.index] = json.loads((d / "result.json").read_text())

    def worker(slot: tuple[int, int]) -> None:
        k = 0
        while True:
            if a.time_budget is not None and time.time() - t0 > a.time_budget:
                return
            try:
                s = todo.get_nowait()
            except queue.Empty:
                return
            if s.index in records:
                continue
            rec = run_in_subprocess(s, a.out, slot, k, a.timing)
            k += 1
            with lock:
                records[s.index] = rec
                loads.append(os.getloadavg()[0])
                console.print(f"run {s.index:3d} {rec.get('mission')} "
                              f"{rec.get('autopilot')}/{rec.get('response')} "
                              f"{[f['kind'] + '@' + str(f['agent']) for f in rec['faults']]}: "
                              + ("ok" if rec.get("targets_met") else
                                 "MISS " + "; ".join(rec.get("misses", []))[:200]))

    threads = [threading.Thread(target=worker, args=(sl,)) for sl in slots]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    recs = [records[k] for k in sorted(records)]
    console.print(table(recs))
    tot = totals(recs)
    tot["not_flown"] = [s.index for s in plan if s.index not in records]
    summary = {
        "command": " ".join(["python3", "benchmarks/fault_campaign.py", *(argv or sys.argv[1:])]),
        "seed": a.seed, "runs": a.runs, "parallel": len(slots), "timing": a.timing,
        "missions": list(missions), "faults": list(kinds),
        "wall_time_s": round(time.time() - t0, 1),
        "load_average_start": [round(x, 2) for x in load0],
        "load_average_mean_1min": round(sum(loads) / len(loads), 2) if loads else None,
        "totals": tot, "records": recs,
    }
    (a.out / "campaign.json").write_text(json.dumps(summary, indent=1) + "\n")
    console.print(json.dumps({k: v for k, v in tot.items()}, indent=None))
    console.print(f"{a.out / 'campaign.json'}; wall {summary['wall_time_s']} s, load average "
                  f"mean {summary['load_average_mean_1min']}")
    if tot["not_flown"]:
        console.print(f"not flown (time budget): {len(tot['not_flown'])} runs; continue with "
                      "the same command plus --resume")
    return 0 if tot["targets_met"] == tot["runs"] and not tot["not_flown"] else 1


if __name__ == "__main__":
    sys.exit(main())
