"""The doctor's Zenoh queryable: who answers, with which mission, on which clock.

Key: ``<prefix>/<mission>/agent/<id>/doctor`` (:func:`doctor_key`). Declared by every
``companion run`` from start-up (:meth:`companion.mesh.mesh.Mesh.serve_doctor`) and by a
running ``companion doctor``, so one doctor hears the companions already started and the
doctors running on the other drones at the same time.

Query payload (UTF-8 JSON): ``{"v": 1, "from": <querier's agent id, 0 = operator>,
"t0_ns": <querier's wall clock at send>}``. Reply payload (UTF-8 JSON):
``{"v": 1, "agent": <id>, "mission": <name>, "mission_sha256": <hex>, "role": "run" |
"doctor", "phase": <phase name or "">, "t1_ns": <wall clock at the query's arrival>,
"t2_ns": <wall clock at the reply>}``. The querier computes NTP's offset and round trip
(:func:`companion.preflight.ntp_offset_rtt`) with its own send and receive stamps; the
round trip is measured on its monotonic clock. ``mission_sha256`` is
:func:`companion.preflight.mission_sha256` (the canonical content of the validated mission).

On a secure mesh the fleet's access control lets any fleet identity query these keys and only
``agent-<id>`` declare the queryable and reply on ``.../agent/<id>/doctor``
(:func:`companion.mesh.security.access_control_config`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from companion.preflight import DOCTOR_PROTOCOL, ntp_offset_rtt

MAX_PAYLOAD = 1024  # bytes: a larger query or reply is ignored


def doctor_key(base_key: str, agent_id: int) -> str:
    """``<prefix>/<mission>/agent/<id>/doctor`` for ``base_key`` = ``<prefix>/<mission>``."""
    return f"{base_key}/agent/{int(agent_id)}/doctor"


@dataclass(frozen=True)
class DoctorInfo:
    """What an answering process says about itself; ``phase`` is read at each reply."""

    agent: int
    mission: str
    mission_sha256: str
    role: str  # "run" | "doctor"
    phase: Callable[[], str] = lambda: ""


def reply_payload(info: DoctorInfo, t1_ns: int, t2_ns: int) -> bytes:
    """The reply's JSON bytes (see the module docstring)."""
    try:
        phase = str(info.phase())
    except Exception:  # noqa: BLE001 - a phase that cannot be read is left empty
        phase = ""
    return json.dumps({
        "v": DOCTOR_PROTOCOL, "agent": info.agent, "mission": info.mission,
        "mission_sha256": info.mission_sha256, "role": info.role, "phase": phase,
        "t1_ns": int(t1_ns), "t2_ns": int(t2_ns),
    }).encode()


def declare_doctor_queryable(session: zenoh.Session, base_key: str, info: DoctorInfo) -> Any:
    """Declare the queryable of ``info.agent`` on ``session``; returns it (undeclare it before
    closing the session). Its callback never raises."""
    key = doctor_key(base_key, info.agent)

    def on_query(query: zenoh.Query) -> None:
        t1 = time.time_ns()
        try:
            query.reply(key, reply_payload(info, t1, time.time_ns()))
        except Exception:  # noqa: BLE001 - a callback must never raise
            pass

    return session.declare_queryable(key, on_query)


def decode_reply(data: bytes) -> dict[str, Any] | None:
    """A reply's fields, or None if it is not a doctor reply of this protocol version."""
    if len(data) > MAX_PAYLOAD:
        return None
    try:
        d = json.loads(data.decode())
    except (UnicodeDecodeError, ValueError):
        return None
    if not isinstance(d, dict) or d.get("v") != DOCTOR_PROTOCOL:
        return None
    try:
        d["agent"] = int(d["agent"])
        d["t1_ns"], d["t2_ns"] = int(d["t1_ns"]), int(d["t2_ns"])
    except (KeyError, TypeError, ValueError):
        return None
    return d


def query_peer(session: zenoh.Session, base_key: str, peer_id: int, own_id: int,
               timeout_s: float, samples: int = 5) -> list[dict[str, Any]]:
    """Ask agent ``peer_id`` up to ``samples`` times within ``timeout_s``; returns its decoded
    replies, each with ``offset_ms`` and ``rtt_ms``. Before the peer's queryable is known a
    query ends at once with no reply, so it is re-sent every 50 ms until the deadline."""
    key = doctor_key(base_key, peer_id)
    out: list[dict[str, Any]] = []
    deadline = time.monotonic() + max(0.0, timeout_s)
    while len(out) < samples:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        m0, t0 = time.monotonic_ns(), time.time_ns()
        payload = json.dumps({"v": DOCTOR_PROTOCOL, "from": own_id, "t0_ns": t0}).encode()
        got = False
        try:
            # no consolidation: every answer counts (two answers for one agent are both seen)
            for reply in session.get(key, payload=payload, timeout=min(1.0, left),
                                     consolidation=zenoh.ConsolidationMode.NONE):
                m3 = time.monotonic_ns()
                if reply.ok is None:
                    continue
                d = decode_reply(reply.ok.payload.to_bytes())
                if d is None:
                    continue
                d["offset_ms"], d["rtt_ms"] = ntp_offset_rtt(t0, d["t1_ns"], d["t2_ns"],
                                                             t0 + (m3 - m0))
                out.append(d)
                got = True
        except zenoh.ZError:
            pass
        if not got:
            time.sleep(0.05)
    return out
