"""Export a run's logs for field tools: MCAP for Foxglove, a CSV set for PlotJuggler.

``sim-bridge report DIR --export mcap|csv [--export-out PATH]`` (docs/logs.md). The inputs are
the companions' flight logs ``agent_<id>.jsonl`` (:mod:`companion.flightlog`: positions,
velocities, setpoints in mission ENU, phases, neighbour ages, events) and, when present, the
emulators' ground truth ``truth_<id>.jsonl`` (:mod:`sim_bridge.truth`), whose positions are
converted from each vehicle's home to the mission ENU frame about the mission origin (the
mission file is needed for that: ``DIR/mission.toml`` or ``--mission``; without it the truth is
left out).

**One timeline.** Both logs stamp every line with ``t``, the wall clock (UNIX time, s) of the
host that wrote it (``time.time()``); one SITL run is one host, so these are one clock. The MCAP
``log_time`` and ``publish_time`` of a message are its line's ``t`` in integer nanoseconds since
the UNIX epoch (Foxglove shows it as a date); every message also carries it as ``timestamp``
``{sec, nsec}``. The CSV ``time`` column is seconds since ``time_origin_unix_s``, the earliest
``t`` of all the logs exported (the same origin for every file, so the files share a timeline);
``legend.json`` gives that origin. Logs from several hosts are on one timeline only as far as
their clocks agree (NTP or GNSS).

The reading is streamed: per agent one pass over its log, the agents' messages merged in time
order, so memory does not grow with the flight's length (the truth logs, 20 Hz, are read whole
to convert their frame in one vectorised call).
"""

from __future__ import annotations

import csv
import heapq
import io
import json
import math
import os
import re
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cliutil import UserError

#: ``--export`` values.
EXPORT_FORMATS = ("mcap", "csv")
#: Default output inside the run directory: the MCAP file, and the CSV folder.
MCAP_NAME = "flight.mcap"
CSV_DIR_NAME = "csv"
#: The frame of every position, velocity and setpoint in the export.
FRAME_ID = "mission_enu"

_AGENT_RE = re.compile(r"^agent_(\d+)\.jsonl$")
_TRUTH_RE = re.compile(r"^truth_(\d+)\.jsonl$")


# --------------------------------------------------------------------------------------------
# Finding and reading the logs
# --------------------------------------------------------------------------------------------


@dataclass
class RunLogs:
    """The logs of one run directory: agent ids with a flight log, truth logs, the origin."""

    run_dir: Path
    agents: list[int]
    agent_paths: dict[int, Path]
    truth_paths: dict[int, Path]
    origin: tuple[float, float, float] | None = None  # lat deg, lon deg, alt m AMSL
    mission_path: Path | None = None
    mission_name: str | None = None
    notes: list[str] = field(default_factory=list)  # what was left out and why, one line each


def find_logs(run_dir: Path, mission_path: Path | None = None) -> RunLogs:
    """The flight logs (``agent_<id>.jsonl``) and truth logs (``truth_<id>.jsonl``) of
    ``run_dir``; the mission (``mission_path``, default ``run_dir/mission.toml`` when it exists)
    gives the origin the truth is converted to. UserError when there is no flight log."""
    d = Path(run_dir)
    if not d.is_dir():
        raise UserError(f"{d}: not a directory; give the run directory of `sim-bridge fly` "
                        "(or the --log DIR of `companion run`)")
    agent_paths: dict[int, Path] = {}
    truth_paths: dict[int, Path] = {}
    for p in d.iterdir():
        if m := _AGENT_RE.match(p.name):
            agent_paths[int(m.group(1))] = p
        elif m := _TRUTH_RE.match(p.name):
            truth_paths[int(m.group(1))] = p
    if not agent_paths:
        raise UserError(f"{d}: no flight log (agent_<id>.jsonl) to export; give the run directory "
                        "of `sim-bridge fly` (or the --log DIR of `companion run`)")
    logs = RunLogs(d, sorted(agent_paths), agent_paths, truth_paths)
    explicit = mission_path is not None
    mp = Path(mission_path) if explicit else d / "mission.toml"
    if mp.is_file():
        from companion.config import load_mission

        mission = load_mission(mp)  # UserError (exit 2) on a bad file
        o = mission.mission.origin
        logs.origin = (float(o.lat), float(o.lon), float(o.alt))
        logs.mission_path = mp
        logs.mission_name = str(mission.mission.name)
    elif explicit:
        raise UserError(f"{mp}: file not found; pass --mission MISSION (the run's mission file)")
    if truth_paths and logs.origin is None:
        logs.notes.append(f"{mp}: not found, truth logs not exported (their frame needs the "
                          "mission origin); pass --mission MISSION")
        logs.truth_paths = {}
    return logs


def _finite(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def iter_records(path: Path) -> Iterator[dict[str, Any]]:
    """The JSON-object lines of a JSON-lines log that have a finite numeric ``t`` (UNIX s), in
    file order; malformed or truncated lines (a killed process) are skipped."""
    with open(path, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(rec, dict) and _finite(rec.get("t")):
                yield rec


def _vec3(v: Any) -> list[float | None] | None:
    """A logged 3-vector (entries None where not finite), or None if absent or malformed."""
    if not isinstance(v, list) or len(v) != 3:
        return None
    return [float(x) if _finite(x) else None for x in v]


@dataclass
class Truth:
    """One vehicle's truth log in the mission ENU frame (arrays over its K lines)."""

    agent: int
    t: np.ndarray  # (K,) UNIX s
    pos: np.ndarray  # (K, 3) true position, mission ENU m
    vel: np.ndarray  # (K, 3) true velocity, ENU m/s
    est_pos: np.ndarray  # (K, 3) the autopilot's estimate, mission ENU m
    est_vel: np.ndarray  # (K, 3) ENU m/s
    armed: list[bool | None]
    landed: list[bool | None]
    mode: list[str | None]


def read_truth(path: Path, agent: int, origin: Sequence[float]) -> Truth | None:
    """Parse ``truth_<id>.jsonl`` and convert its positions from the vehicle's home (header
    line) to the mission ENU about ``origin`` (lat deg, lon deg, alt m); None without a header
    or a valid line. Lines are sorted by ``t``."""
    from sitl.report import home_enu_to_mission

    home = None
    rows: list[list[float]] = []
    status: list[tuple[Any, Any, Any]] = []
    with open(path, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if not isinstance(rec, dict):
                continue
            if rec.get("type") == "truth_start":
                h = rec.get("home")
                if isinstance(h, list) and len(h) == 3 and all(_finite(x) for x in h):
                    home = (float(h[0]), float(h[1]), float(h[2]))
            elif rec.get("type") == "truth" and _finite(rec.get("t")):
                vs = [rec.get(k) for k in ("pos", "vel", "est_pos", "est_vel")]
                if not all(isinstance(v, list) and len(v) == 3 and all(_finite(x) for x in v)
                           for v in vs):
                    continue
                rows.append([float(rec["t"])] + [float(x) for v in vs for x in v])
                status.append((rec.get("armed"), rec.get("landed"), rec.get("mode")))
    if home is None or not rows:
        return None
    a = np.asarray(rows)
    order = np.argsort(a[:, 0], kind="stable")
    a = a[order]
    status = [status[k] for k in order]
    o = tuple(origin)
    return Truth(
        agent=agent,
        t=a[:, 0],
        pos=home_enu_to_mission(a[:, 1:4], home, o),
        vel=a[:, 4:7],
        est_pos=home_enu_to_mission(a[:, 7:10], home, o),
        est_vel=a[:, 10:13],
        armed=[s[0] if isinstance(s[0], bool) else None for s in status],
        landed=[s[1] if isinstance(s[1], bool) else None for s in status],
        mode=[str(s[2]) if s[2] is not None else None for s in status],
    )


def _peers_of(path: Path) -> list[int]:
    """The neighbour ids of one flight log (keys of ``nbr_age_ms`` in its state lines)."""
    peers: set[int] = set()
    for rec in iter_records(path):
        if rec.get("type") == "state" and isinstance(rec.get("nbr_age_ms"), dict):
            for k in rec["nbr_age_ms"]:
                if str(k).isdigit():
                    peers.add(int(k))
            if peers:
                break  # every state line has the same keys (the mission's other agents)
    return sorted(peers)


def phase_codes() -> dict[str, int]:
    """Phase name -> integer code (the value of :class:`companion.status.Phase`, the byte the
    mesh carries; stable across runs)."""
    from companion.status import Phase

    return {p.name: int(p.value) for p in Phase}


def override_codes() -> dict[str, int]:
    """Supervisor override name (as logged) -> integer code (its order in
    :class:`companion.supervisor.Override`: none 0, hold 1, emergency 2, stop 3)."""
    from companion.supervisor import Override

    return {o.value: k for k, o in enumerate(Override)}


def _t0(logs: RunLogs, truths: Mapping[int, Truth]) -> float:
    """The earliest ``t`` (UNIX s) of every log exported (first lines: each log is written in
    time order; the truth arrays are sorted)."""
    firsts: list[float] = []
    for p in logs.agent_paths.values():
        for rec in iter_records(p):
            firsts.append(float(rec["t"]))
            break
    firsts += [float(tr.t[0]) for tr in truths.values() if len(tr.t)]
    return min(firsts) if firsts else 0.0


def _read_truths(logs: RunLogs) -> dict[int, Truth]:
    out: dict[int, Truth] = {}
    if logs.origin is None:
        return out
    for i, p in sorted(logs.truth_paths.items()):
        tr = read_truth(p, i, logs.origin)
        if tr is None:
            logs.notes.append(f"{p}: no truth header or line, not exported")
        else:
            out[i] = tr
    return out


# --------------------------------------------------------------------------------------------
# MCAP
# --------------------------------------------------------------------------------------------


def _num_or_null(desc: str) -> dict[str, Any]:
    return {"type": ["number", "null"], "description": desc}


_TIME = {
    "type": "object",
    "title": "time",
    "description": "log time: the line's t (wall clock), since the UNIX epoch",
    "properties": {"sec": {"type": "integer", "minimum": 0},
                   "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
    "required": ["sec", "nsec"],
}


def _schema(title: str, description: str, props: Mapping[str, Any],
            required: Sequence[str] = ()) -> dict[str, Any]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": {"timestamp": _TIME, **props},
        "required": ["timestamp", *required],
    }


def _vector_schema(title: str, what: str, unit: str) -> dict[str, Any]:
    return _schema(
        title, f"{what}, mission ENU frame (x east, y north, z up), {unit}",
        {"frame_id": {"type": "string", "const": FRAME_ID},
         "x": _num_or_null(f"east, {unit}"), "y": _num_or_null(f"north, {unit}"),
         "z": _num_or_null(f"up, {unit}")},
        ["frame_id", "x", "y", "z"],
    )


def _xyz_schema(desc: str) -> dict[str, Any]:
    return {"type": "object", "description": desc,
            "properties": {k: {"type": "number"} for k in ("x", "y", "z")},
            "required": ["x", "y", "z"]}


def mcap_schemas() -> dict[str, dict[str, Any]]:
    """Schema name -> JSON schema of every channel kind (``jsonschema`` encoding). The
    ``foxglove.*`` ones follow Foxglove's well-known schemas of the same name (3D and Log
    panels); the ``volume_formation.*`` ones are plain JSON for the Plot, State Transitions
    and Raw Messages panels. Neighbour ages are per agent (see :func:`neighbour_ages_schema`)."""
    phases = phase_codes()
    overrides = override_codes()
    return {
        "volume_formation.Position": _vector_schema(
            "volume_formation.Position", "position", "m"),
        "volume_formation.Velocity": _vector_schema(
            "volume_formation.Velocity", "velocity", "m/s"),
        "volume_formation.AccelerationSetpoint": _vector_schema(
            "volume_formation.AccelerationSetpoint",
            "the acceleration the companion commanded (sent to the autopilot)", "m/s^2"),
        "volume_formation.Phase": _schema(
            "volume_formation.Phase", "the companion's mission phase at this control step",
            {"phase": {"type": "string", "enum": list(phases)},
             "code": {"type": "integer",
                      "description": ", ".join(f"{v} {k}" for k, v in phases.items())}},
            ["phase", "code"]),
        "volume_formation.ControlStatus": _schema(
            "volume_formation.ControlStatus", "the rest of the companion's state line",
            {"min_margin_m": _num_or_null("smallest pair margin r_ij - c_ij (estimate), m"),
             "period_ms": _num_or_null("control period, ms"),
             "compute_ms": _num_or_null("compute time of the step, ms"),
             "health": {"type": ["integer", "null"],
                        "description": "companion.status.Health bits"},
             "override": {"type": ["string", "null"], "enum": [*overrides, None]},
             "override_code": {"type": ["integer", "null"], "description": ", ".join(
                 f"{v} {k}" for k, v in overrides.items())},
             "dist_err": _num_or_null("convergence: filtered distance error"),
             "vol_err": _num_or_null("convergence: filtered volume error")}),
        "volume_formation.Event": _schema(
            "volume_formation.Event", "an event line of the flight log (phase change, fault...)",
            {"event": {"type": "string"}, "detail": {"type": "string"},
             "phase": {"type": "string"}}, ["event", "detail"]),
        "volume_formation.TruthStatus": _schema(
            "volume_formation.TruthStatus", "the emulator's autopilot state (ground truth log)",
            {"armed": {"type": ["boolean", "null"]}, "landed": {"type": ["boolean", "null"]},
             "mode": {"type": ["string", "null"]}}),
        "foxglove.PoseInFrame": {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": "foxglove.PoseInFrame",
            "description": "a timestamped pose in a named frame (orientation: identity, the "
                           "logs hold no attitude)",
            "type": "object",
            "properties": {
                "timestamp": _TIME,
                "frame_id": {"type": "string"},
                "pose": {"type": "object", "properties": {
                    "position": _xyz_schema("m"),
                    "orientation": {"type": "object", "properties": {
                        k: {"type": "number"} for k in ("x", "y", "z", "w")}}}},
            },
            "required": ["timestamp", "frame_id", "pose"],
        },
        "foxglove.Log": {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": "foxglove.Log",
            "description": "a log message (the agents' events)",
            "type": "object",
            "properties": {
                "timestamp": _TIME,
                "level": {"type": "integer", "description": "2 INFO, 3 WARNING, 4 ERROR"},
                "message": {"type": "string"},
                "name": {"type": "string"},
                "file": {"type": "string"},
                "line": {"type": "integer", "minimum": 0},
            },
            "required": ["timestamp", "level", "message", "name", "file", "line"],
        },
    }


def neighbour_ages_schema(peers: Sequence[int]) -> dict[str, Any]:
    """JSON schema of one agent's neighbour-age channel: ``agent_<j>`` (ms, null before j's
    first sample) per peer j, and ``max_ms``."""
    props = {f"agent_{j}": _num_or_null(f"age of agent {j}'s latest state sample, ms")
             for j in peers}
    props["max_ms"] = _num_or_null("the oldest of them, ms")
    return _schema("volume_formation.NeighbourAges",
                   "age of each neighbour's latest state sample at this control step", props)


#: Per-agent topics (``/agent_<id>/<name>``) and their schema names.
AGENT_TOPICS: dict[str, str] = {
    "position": "volume_formation.Position",
    "pose": "foxglove.PoseInFrame",
    "velocity": "volume_formation.Velocity",
    "setpoint": "volume_formation.AccelerationSetpoint",
    "neighbour_ages": "volume_formation.NeighbourAges",
    "phase": "volume_formation.Phase",
    "status": "volume_formation.ControlStatus",
    "events": "volume_formation.Event",
}
#: Per-agent truth topics (``/agent_<id>/truth/<name>``), when the run has truth logs.
TRUTH_TOPICS: dict[str, str] = {
    "position": "volume_formation.Position",
    "pose": "foxglove.PoseInFrame",
    "velocity": "volume_formation.Velocity",
    "estimate_position": "volume_formation.Position",
    "status": "volume_formation.TruthStatus",
}
#: The one swarm-wide topic: every agent's events as foxglove.Log.
LOG_TOPIC = "/log"


def _ns(t_s: float) -> int:
    return int(round(t_s * 1e9))


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _xyz(v: Sequence[float | None]) -> dict[str, Any]:
    return {"frame_id": FRAME_ID, "x": v[0], "y": v[1], "z": v[2]}


def _pose(stamp: dict[str, int], v: Sequence[float]) -> dict[str, Any]:
    return {"timestamp": stamp, "frame_id": FRAME_ID,
            "pose": {"position": {"x": v[0], "y": v[1], "z": v[2]},
                     "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}


_Msg = tuple[int, int, str, dict[str, Any]]  # (log_time ns, tie-break, topic, payload)


def _agent_messages(agent: int, path: Path, peers: Sequence[int], order: int,
                    phases: Mapping[str, int], overrides: Mapping[str, int]) -> Iterator[_Msg]:
    """The MCAP messages of one flight log, in file (time) order."""
    pre = f"/agent_{agent}"
    for rec in iter_records(path):
        ns = _ns(float(rec["t"]))
        st = _stamp(ns)
        kind = rec.get("type")
        if kind == "state":
            pos, vel, u = _vec3(rec.get("pos")), _vec3(rec.get("vel")), _vec3(rec.get("u"))
            if pos is not None:
                yield ns, order, f"{pre}/position", {"timestamp": st, **_xyz(pos)}
                if None not in pos:
                    yield ns, order, f"{pre}/pose", _pose(st, pos)  # type: ignore[arg-type]
            if vel is not None:
                yield ns, order, f"{pre}/velocity", {"timestamp": st, **_xyz(vel)}
            if u is not None:
                yield ns, order, f"{pre}/setpoint", {"timestamp": st, **_xyz(u)}
            ages = rec.get("nbr_age_ms") if isinstance(rec.get("nbr_age_ms"), dict) else {}
            row = {f"agent_{j}": (float(ages[str(j)]) if _finite(ages.get(str(j))) else None)
                   for j in peers}
            known = [v for v in row.values() if v is not None]
            yield ns, order, f"{pre}/neighbour_ages", {
                "timestamp": st, **row, "max_ms": max(known) if known else None}
            phase = str(rec.get("phase") or "").upper()
            yield ns, order, f"{pre}/phase", {"timestamp": st, "phase": phase,
                                               "code": phases.get(phase, -1)}
            ov = rec.get("override")
            yield ns, order, f"{pre}/status", {
                "timestamp": st,
                **{k: (float(rec[k]) if _finite(rec.get(k)) else None)
                   for k in ("min_margin_m", "period_ms", "compute_ms", "dist_err", "vol_err")},
                "health": rec.get("health") if isinstance(rec.get("health"), int) else None,
                "override": ov if isinstance(ov, str) else None,
                "override_code": overrides.get(ov) if isinstance(ov, str) else None,
            }
        elif kind == "event":
            ev = {"event": str(rec.get("event", "")), "detail": str(rec.get("detail", "")),
                  "phase": str(rec.get("phase", ""))}
            yield ns, order, f"{pre}/events", {"timestamp": st, **ev}
            yield ns, order, LOG_TOPIC, {
                "timestamp": st, "level": 2, "name": f"agent_{agent}", "file": path.name,
                "line": 0, "message": f"{ev['event']}: {ev['detail']} (in {ev['phase']})"}
        elif kind == "summary":
            ok = bool(rec.get("ok"))
            yield ns, order, LOG_TOPIC, {
                "timestamp": st, "level": 2 if ok else 4, "name": f"agent_{agent}",
                "file": path.name, "line": 0,
                "message": f"summary: {'ok' if ok else 'FAILED'}: {rec.get('reason', '')}"}


def _truth_messages(tr: Truth, order: int) -> Iterator[_Msg]:
    """The MCAP messages of one truth log, in time order."""
    pre = f"/agent_{tr.agent}/truth"
    for k in range(len(tr.t)):
        ns = _ns(float(tr.t[k]))
        st = _stamp(ns)
        p = [float(x) for x in tr.pos[k]]
        yield ns, order, f"{pre}/position", {"timestamp": st, **_xyz(p)}
        yield ns, order, f"{pre}/pose", _pose(st, p)
        yield ns, order, f"{pre}/velocity", {"timestamp": st,
                                             **_xyz([float(x) for x in tr.vel[k]])}
        yield ns, order, f"{pre}/estimate_position", {
            "timestamp": st, **_xyz([float(x) for x in tr.est_pos[k]])}
        yield ns, order, f"{pre}/status", {"timestamp": st, "armed": tr.armed[k],
                                           "landed": tr.landed[k], "mode": tr.mode[k]}


@dataclass
class ExportResult:
    """What an export wrote: the file or folder, counts, the time it took."""

    path: Path
    files: list[Path]
    messages: int
    agents: int
    truth_agents: int
    seconds: float
    notes: list[str]


_ENCODE = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode  # one encoder, reused


def _json_bytes(obj: Any) -> bytes:
    return _ENCODE(obj).encode()


def export_mcap(logs: RunLogs, out: Path) -> ExportResult:
    """Write the run as one MCAP file at ``out`` (written to a temporary name, then renamed):
    JSON messages with a JSON schema per channel, ``log_time`` = the line's wall clock in ns
    since the UNIX epoch. Channels: :data:`AGENT_TOPICS` per agent, :data:`TRUTH_TOPICS` per
    agent with a truth log, :data:`LOG_TOPIC`; metadata ``run`` and each agent's ``start`` and
    ``summary`` lines; the mission file and report.json as attachments."""
    try:
        from mcap.writer import CompressionType, Writer
    except ImportError:
        raise UserError("--export mcap: the mcap package is not installed; install the project "
                        "again (pip install -e .) or run: python3 -m pip install 'mcap>=1.6'"
                        ) from None

    t_start = time.perf_counter()
    truths = _read_truths(logs)
    schemas = mcap_schemas()
    phases, overrides = phase_codes(), override_codes()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp{os.getpid()}")
    count = 0
    try:
        with open(tmp, "wb") as fh:
            w = Writer(fh, compression=CompressionType.ZSTD)
            w.start(profile="", library="volume-formation sim-bridge report --export mcap")
            schema_ids: dict[str, int] = {}

            def schema_id(name: str, data: dict[str, Any] | None = None) -> int:
                key = name if data is None else f"{name}:{json.dumps(data, sort_keys=True)}"
                if key not in schema_ids:
                    schema_ids[key] = w.register_schema(
                        name=name, encoding="jsonschema",
                        data=_json_bytes(schemas[name] if data is None else data))
                return schema_ids[key]

            channels: dict[str, int] = {}
            peers = {i: _peers_of(logs.agent_paths[i]) for i in logs.agents}
            for i in logs.agents:
                for name, sname in AGENT_TOPICS.items():
                    sid = (schema_id(sname, neighbour_ages_schema(peers[i]))
                           if name == "neighbour_ages" else schema_id(sname))
                    channels[f"/agent_{i}/{name}"] = w.register_channel(
                        topic=f"/agent_{i}/{name}", message_encoding="json", schema_id=sid,
                        metadata={"agent": str(i), "source": logs.agent_paths[i].name})
            for i in truths:
                for name, sname in TRUTH_TOPICS.items():
                    channels[f"/agent_{i}/truth/{name}"] = w.register_channel(
                        topic=f"/agent_{i}/truth/{name}", message_encoding="json",
                        schema_id=schema_id(sname),
                        metadata={"agent": str(i), "source": logs.truth_paths[i].name})
            channels[LOG_TOPIC] = w.register_channel(
                topic=LOG_TOPIC, message_encoding="json", schema_id=schema_id("foxglove.Log"))
            streams: list[Iterable[_Msg]] = [
                _agent_messages(i, logs.agent_paths[i], peers[i], k, phases, overrides)
                for k, i in enumerate(logs.agents)]
            streams += [_truth_messages(tr, len(logs.agents) + k)
                        for k, tr in enumerate(truths.values())]
            seq: dict[int, int] = {}
            for ns, _o, topic, payload in heapq.merge(*streams, key=lambda m: (m[0], m[1])):
                cid = channels[topic]
                seq[cid] = seq.get(cid, 0) + 1
                w.add_message(channel_id=cid, log_time=ns, publish_time=ns,
                              data=_json_bytes(payload), sequence=seq[cid])
                count += 1
            _mcap_metadata(w, logs, truths)
            w.finish()
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return ExportResult(out, [out], count, len(logs.agents), len(truths),
                        time.perf_counter() - t_start, logs.notes)


def _mcap_metadata(w: Any, logs: RunLogs, truths: Mapping[int, Truth]) -> None:
    """The ``run`` metadata record, each agent's start/summary line, and the attachments."""
    w.add_metadata("run", {
        "run_dir": str(logs.run_dir),
        "mission": logs.mission_name or "",
        "agents": ",".join(str(i) for i in logs.agents),
        "truth_agents": ",".join(str(i) for i in truths),
        "frame": f"{FRAME_ID}: ENU m about the mission origin (x east, y north, z up)",
        "origin": ",".join(repr(v) for v in logs.origin) if logs.origin else "",
        "time": "log_time = the log line's t (wall clock of the host that wrote it), ns since "
                "the UNIX epoch",
    })
    for i in logs.agents:
        for rec in iter_records(logs.agent_paths[i]):
            if rec.get("type") in ("start", "summary"):
                w.add_metadata(f"agent_{i}_{rec['type']}", {
                    str(k): (v if isinstance(v, str) else json.dumps(v)) for k, v in rec.items()})
    now = time.time_ns()
    for p, media in ((logs.mission_path, "application/toml"),
                     (logs.run_dir / "report.json", "application/json")):
        if p is not None and p.is_file():
            w.add_attachment(create_time=int(p.stat().st_mtime_ns), log_time=now, name=p.name,
                             media_type=media, data=p.read_bytes())


# --------------------------------------------------------------------------------------------
# CSV
# --------------------------------------------------------------------------------------------

#: Columns of ``agent_<id>.csv`` before the per-neighbour ages (name -> unit / meaning).
AGENT_COLUMNS: dict[str, str] = {
    "time": "s since time_origin_unix_s (legend.json)",
    "x": "estimated position, east, m (mission ENU)",
    "y": "estimated position, north, m",
    "z": "estimated position, up, m",
    "vx": "estimated velocity, east, m/s",
    "vy": "estimated velocity, north, m/s",
    "vz": "estimated velocity, up, m/s",
    "setpoint_ax": "commanded acceleration, east, m/s^2 (empty: nothing sent)",
    "setpoint_ay": "commanded acceleration, north, m/s^2",
    "setpoint_az": "commanded acceleration, up, m/s^2",
    "phase": "mission phase code (legend.json: phase)",
    "override": "supervisor override code (legend.json: override)",
    "min_margin_m": "smallest pair margin r_ij - c_ij from the estimates, m",
    "period_ms": "control period, ms",
    "compute_ms": "compute time of the control step, ms",
    "health": "companion.status.Health bits (1 link, 2 position, 4 armed, 8 offboard, ...)",
    "dist_err": "convergence: filtered distance error",
    "vol_err": "convergence: filtered volume error",
}
#: Columns of ``truth_<id>.csv``.
TRUTH_COLUMNS: dict[str, str] = {
    "time": "s since time_origin_unix_s (legend.json)",
    "x": "true position, east, m (mission ENU)",
    "y": "true position, north, m",
    "z": "true position, up, m",
    "vx": "true velocity, east, m/s",
    "vy": "true velocity, north, m/s",
    "vz": "true velocity, up, m/s",
    "est_x": "the autopilot's estimated position, east, m",
    "est_y": "estimated position, north, m",
    "est_z": "estimated position, up, m",
    "est_vx": "estimated velocity, east, m/s",
    "est_vy": "estimated velocity, north, m/s",
    "est_vz": "estimated velocity, up, m/s",
    "armed": "1 armed, 0 disarmed",
    "landed": "1 on the ground (land detector), 0 in the air",
    "mode": "autopilot mode code (legend.json: mode)",
}
EVENT_COLUMNS: dict[str, str] = {
    "time": "s since time_origin_unix_s (legend.json)",
    "agent": "agent id",
    "phase": "phase code when the event was logged",
    "event": "event name (text)",
    "detail": "what happened (text)",
}


def _cell(v: Any) -> str:
    """A CSV cell: repr of a finite number (exact round trip), empty when missing."""
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    return ""


def _time_cell(t: float, t0: float) -> str:
    return f"{t - t0:.6f}"


def export_csv(logs: RunLogs, out_dir: Path) -> ExportResult:
    """Write the run as a CSV set for PlotJuggler in ``out_dir``: ``agent_<id>.csv`` (one row
    per state line), ``truth_<id>.csv`` (one row per truth line), ``events.csv`` and
    ``legend.json`` (time origin, integer codes, every column's unit). First column ``time``
    (s, float, one origin for all files), then numeric columns; a missing value is an empty
    cell."""
    t_start = time.perf_counter()
    truths = _read_truths(logs)
    t0 = _t0(logs, truths)
    phases, overrides = phase_codes(), override_codes()
    out_dir.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    rows = 0
    events: list[tuple[float, int, str, str, str]] = []
    peer_cols: dict[int, list[str]] = {}
    for i in logs.agents:
        peers = _peers_of(logs.agent_paths[i])
        cols = [f"nbr_age_{j}_ms" for j in peers] + ["nbr_age_max_ms"]
        peer_cols[i] = cols
        path = out_dir / f"agent_{i}.csv"
        with _atomic_text(path) as fh:
            wr = csv.writer(fh, lineterminator="\n")
            wr.writerow([*AGENT_COLUMNS, *cols])
            for rec in iter_records(logs.agent_paths[i]):
                kind = rec.get("type")
                t = float(rec["t"])
                if kind == "event":
                    events.append((t, i, str(rec.get("phase", "")), str(rec.get("event", "")),
                                   str(rec.get("detail", ""))))
                    continue
                if kind != "state":
                    continue
                pos = _vec3(rec.get("pos")) or [None] * 3
                vel = _vec3(rec.get("vel")) or [None] * 3
                u = _vec3(rec.get("u")) or [None] * 3
                ages = rec.get("nbr_age_ms") if isinstance(rec.get("nbr_age_ms"), dict) else {}
                age = [float(ages[str(j)]) if _finite(ages.get(str(j))) else None for j in peers]
                known = [a for a in age if a is not None]
                phase = phases.get(str(rec.get("phase") or "").upper())
                ov = rec.get("override")
                wr.writerow([
                    _time_cell(t, t0), *map(_cell, pos), *map(_cell, vel), *map(_cell, u),
                    _cell(phase), _cell(overrides.get(ov) if isinstance(ov, str) else None),
                    *(_cell(float(rec[k]) if _finite(rec.get(k)) else None)
                      for k in ("min_margin_m", "period_ms", "compute_ms")),
                    _cell(rec.get("health") if isinstance(rec.get("health"), int) else None),
                    *(_cell(float(rec[k]) if _finite(rec.get(k)) else None)
                      for k in ("dist_err", "vol_err")),
                    *map(_cell, age), _cell(max(known) if known else None),
                ])
                rows += 1
        files.append(path)
    modes = sorted({m for tr in truths.values() for m in tr.mode if m is not None})
    mode_codes = {m: k for k, m in enumerate(modes)}
    for i, tr in truths.items():
        path = out_dir / f"truth_{i}.csv"
        with _atomic_text(path) as fh:
            wr = csv.writer(fh, lineterminator="\n")
            wr.writerow(list(TRUTH_COLUMNS))
            for k in range(len(tr.t)):
                wr.writerow([
                    _time_cell(float(tr.t[k]), t0),
                    *(_cell(float(v)) for a in (tr.pos, tr.vel, tr.est_pos, tr.est_vel)
                      for v in a[k]),
                    _cell(tr.armed[k]), _cell(tr.landed[k]),
                    _cell(mode_codes.get(tr.mode[k]) if tr.mode[k] is not None else None),
                ])
                rows += 1
        files.append(path)
    events.sort(key=lambda e: e[0])
    path = out_dir / "events.csv"
    with _atomic_text(path) as fh:
        wr = csv.writer(fh, lineterminator="\n")
        wr.writerow(list(EVENT_COLUMNS))
        for t, i, ph, ev, detail in events:
            wr.writerow([_time_cell(t, t0), i, _cell(phases.get(ph.upper())), ev, detail])
    files.append(path)
    legend = {
        "time_origin_unix_s": t0,
        "time": "every file's first column: s since time_origin_unix_s (the earliest line of "
                "the logs exported; wall clock of the host that wrote them)",
        "frame": f"{FRAME_ID}: ENU m about the mission origin (x east, y north, z up)",
        "origin": list(logs.origin) if logs.origin else None,
        "missing": "an empty cell: no value (no position fix yet, no setpoint sent, no sample "
                   "of that neighbour yet)",
        "phase": {str(v): k for k, v in phases.items()},
        "override": {str(v): k for k, v in overrides.items()},
        "mode": {str(v): k for k, v in mode_codes.items()},
        "files": {
            "agent_<id>.csv": {**AGENT_COLUMNS, **{
                "nbr_age_<j>_ms": "age of neighbour j's latest state sample, ms",
                "nbr_age_max_ms": "the oldest of them, ms"}},
            "truth_<id>.csv": TRUTH_COLUMNS,
            "events.csv": EVENT_COLUMNS,
        },
        "agents": {str(i): peer_cols[i] for i in logs.agents},
        "truth_agents": sorted(truths),
    }
    path = out_dir / "legend.json"
    with _atomic_text(path) as fh:
        fh.write(json.dumps(legend, indent=2, allow_nan=False) + "\n")
    files.append(path)
    return ExportResult(out_dir, files, rows, len(logs.agents), len(truths),
                        time.perf_counter() - t_start, logs.notes)


class _atomic_text:
    """Write a text file through a temporary name in the same folder, renamed on success."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
        self.fh: io.TextIOWrapper | None = None

    def __enter__(self) -> io.TextIOWrapper:
        self.fh = open(self.tmp, "w", encoding="utf-8", newline="")  # noqa: SIM115
        return self.fh

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        assert self.fh is not None
        self.fh.close()
        if exc_type is None:
            os.replace(self.tmp, self.path)
        elif self.tmp.exists():
            self.tmp.unlink()


# --------------------------------------------------------------------------------------------
# Entry point of `sim-bridge report DIR --export FORMAT`
# --------------------------------------------------------------------------------------------


def default_output(run_dir: Path, fmt: str) -> Path:
    """Where ``--export FORMAT`` writes without ``--export-out``: ``DIR/flight.mcap`` or the
    folder ``DIR/csv/``."""
    return Path(run_dir) / (MCAP_NAME if fmt == "mcap" else CSV_DIR_NAME)


def export_run(run_dir: Path, fmt: str, out: Path | None = None,
               mission_path: Path | None = None) -> ExportResult:
    """Export the logs of ``run_dir`` as ``fmt`` (``mcap`` or ``csv``) to ``out`` (default
    :func:`default_output`; for mcap an existing folder gets ``flight.mcap`` inside it).
    UserError (one line, exit 2) on an unknown format, a folder without logs, a bad mission."""
    f = str(fmt).strip().lower()
    if f not in EXPORT_FORMATS:
        raise UserError(f"--export {fmt}: unknown format; use --export mcap (Foxglove) or "
                        "--export csv (PlotJuggler)")
    logs = find_logs(Path(run_dir), mission_path)
    dest = Path(out) if out is not None else default_output(logs.run_dir, f)
    if f == "mcap":
        if dest.is_dir():
            dest = dest / MCAP_NAME
        try:
            return export_mcap(logs, dest)
        except OSError as e:
            raise UserError(f"{dest}: cannot write the MCAP file ({e.strerror}); "
                            "pass --export-out PATH in a writable folder") from None
    if dest.exists() and not dest.is_dir():
        raise UserError(f"--export-out {dest}: exists and is not a folder; the CSV set is a "
                        "folder: pass a folder path")
    try:
        return export_csv(logs, dest)
    except OSError as e:
        raise UserError(f"{dest}: cannot write the CSV set ({e.strerror}); "
                        "pass --export-out DIR in a writable place") from None
