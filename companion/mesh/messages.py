"""Wire formats of the Zenoh mesh: the agent state message and the operator command message.

Both are fixed-size, little-endian, versioned ``struct`` layouts (C/C++ interoperable). Decoding
never raises anything but :class:`DecodeError`, whose ``reason`` names the failure category.

State message, version 1, 72 bytes (``STATE_FORMAT``)::

    offset size type  field
    0      1    u8    version (= STATE_VERSION)
    1      1    u8    phase   (companion.status.Phase)
    2      2    u16   health  (companion.status.Health bits)
    4      4    u32   agent_id (must match the id in the key)
    8      8    u64   seq     (publisher's sequence number, +1 per message)
    16     8    i64   t_ns    (sender time, ns since the UNIX epoch, time.time_ns())
    24     24   3 f64 pos_enu_m    (mission ENU frame, metres)
    48     24   3 f64 vel_enu_mps  (mission ENU frame, m/s)

Command message, version 2, 32 bytes (``COMMAND_FORMAT``)::

    0 u8 version (= COMMAND_VERSION), 1 u8 command code, 2 u16 reserved (0),
    4 u32 sender id (0 = operator), 8 u32 target id (0 = every agent), 12 u32 seq,
    16 i64 t_ns (sender time, ns since the UNIX epoch), 24 u64 nonce (random, per command)

The receiver accepts a command only inside its freshness window around its own wall clock and
only once per (sender, nonce): see :class:`CommandGate`. Version 1 (24 bytes, no nonce, the
format before issue 11) is refused with reason ``obsolete`` (:data:`OBSOLETE_COMMAND_SIZE`):
a captured version-1 command could be replayed forever.
"""

from __future__ import annotations

import heapq
import math
import secrets
import struct
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from companion.status import Health, Phase

STATE_VERSION = 1
STATE_FORMAT = "<BBHIQq3d3d"
_STATE = struct.Struct(STATE_FORMAT)
STATE_SIZE = _STATE.size  # 72

COMMAND_VERSION = 2
COMMAND_FORMAT = "<BBHIIIqQ"
_COMMAND = struct.Struct(COMMAND_FORMAT)
COMMAND_SIZE = _COMMAND.size  # 32
OBSOLETE_COMMAND_VERSION = 1  # 24 bytes, no nonce: refused (reason "obsolete")
OBSOLETE_COMMAND_SIZE = 24

_PHASES = frozenset(int(p) for p in Phase)
_HEALTH_MASK = 0
for _flag in Health:
    _HEALTH_MASK |= int(_flag)

_U32_MAX = 2**32 - 1
_U64_MAX = 2**64 - 1
_I64_MIN, _I64_MAX = -(2**63), 2**63 - 1


class DecodeReason:
    """Failure categories of :class:`DecodeError` (plain strings, usable as counter names)."""

    SIZE = "size"  # wrong payload length
    VERSION = "version"  # unknown version byte
    MISKEYED = "miskeyed"  # agent id in the payload differs from the id in the key
    NONFINITE = "nonfinite"  # NaN or infinity in position or velocity
    FIELD = "field"  # a field out of its range (unknown phase, health bit, command, zero id)
    OBSOLETE = "obsolete"  # a version-1 command (no nonce, replayable): refused


class DecodeError(ValueError):
    """A received payload that must be dropped; ``reason`` is one of :class:`DecodeReason`."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class AgentState:
    """One agent's published state (mission ENU frame).

    ``t_ns`` is the sender's clock (ns since the UNIX epoch); receivers measure ages with their
    own monotonic receive time, never by comparing clocks.
    """

    agent_id: int
    seq: int
    t_ns: int
    pos_enu_m: np.ndarray = field(repr=True)
    vel_enu_mps: np.ndarray = field(repr=True)
    phase: Phase = Phase.INIT
    health: Health = Health.NONE

    def __post_init__(self) -> None:
        pos = np.array(self.pos_enu_m, dtype=float).reshape(3)
        vel = np.array(self.vel_enu_mps, dtype=float).reshape(3)
        pos.setflags(write=False)
        vel.setflags(write=False)
        object.__setattr__(self, "pos_enu_m", pos)
        object.__setattr__(self, "vel_enu_mps", vel)
        object.__setattr__(self, "phase", Phase(self.phase))
        object.__setattr__(self, "health", Health(self.health))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, AgentState):
            return NotImplemented
        return (
            self.agent_id == other.agent_id
            and self.seq == other.seq
            and self.t_ns == other.t_ns
            and np.array_equal(self.pos_enu_m, other.pos_enu_m)
            and np.array_equal(self.vel_enu_mps, other.vel_enu_mps)
            and self.phase == other.phase
            and self.health == other.health
        )

    __hash__ = None  # type: ignore[assignment]


def encode_state(s: AgentState) -> bytes:
    """Encode ``s`` as the 72-byte version-1 state message.

    Raises ``ValueError`` if a field does not fit (id not in 1..2^32-1, seq not in 0..2^64-1,
    t_ns outside int64) or position/velocity are not finite: a sender never emits what a
    receiver would drop.
    """
    if not 1 <= s.agent_id <= _U32_MAX:
        raise ValueError(f"agent_id {s.agent_id} outside 1..{_U32_MAX}")
    if not 0 <= s.seq <= _U64_MAX:
        raise ValueError(f"seq {s.seq} outside 0..{_U64_MAX}")
    if not _I64_MIN <= s.t_ns <= _I64_MAX:
        raise ValueError(f"t_ns {s.t_ns} outside int64")
    if not (np.all(np.isfinite(s.pos_enu_m)) and np.all(np.isfinite(s.vel_enu_mps))):
        raise ValueError("position/velocity must be finite")
    p, v = s.pos_enu_m, s.vel_enu_mps
    return _STATE.pack(
        STATE_VERSION,
        int(s.phase),
        int(s.health),
        s.agent_id,
        s.seq,
        s.t_ns,
        float(p[0]),
        float(p[1]),
        float(p[2]),
        float(v[0]),
        float(v[1]),
        float(v[2]),
    )


def decode_state(data: bytes | bytearray | memoryview, key_agent_id: int) -> AgentState:
    """Decode a state message received on the key of agent ``key_agent_id``.

    Checks, in order: size, version, id matches the key, finiteness, phase and health ranges.
    Raises :class:`DecodeError` (never anything else) on the first failure.
    """
    try:
        n = len(data)
    except TypeError as exc:
        raise DecodeError(DecodeReason.SIZE, f"payload of type {type(data).__name__}") from exc
    if n != STATE_SIZE:
        raise DecodeError(DecodeReason.SIZE, f"{n} bytes, expected {STATE_SIZE}")
    version = data[0]
    if version != STATE_VERSION:
        raise DecodeError(DecodeReason.VERSION, f"version {version}, expected {STATE_VERSION}")
    (_, phase, health, agent_id, seq, t_ns, px, py, pz, vx, vy, vz) = _STATE.unpack(data)
    if agent_id != key_agent_id:
        raise DecodeError(DecodeReason.MISKEYED, f"id {agent_id} on the key of {key_agent_id}")
    vals = (px, py, pz, vx, vy, vz)
    if not all(math.isfinite(x) for x in vals):
        raise DecodeError(DecodeReason.NONFINITE, "position/velocity not finite")
    if phase not in _PHASES:
        raise DecodeError(DecodeReason.FIELD, f"unknown phase {phase}")
    if health & ~_HEALTH_MASK:
        raise DecodeError(DecodeReason.FIELD, f"unknown health bits 0x{health:04x}")
    return AgentState(
        agent_id=agent_id,
        seq=seq,
        t_ns=t_ns,
        pos_enu_m=np.array((px, py, pz)),
        vel_enu_mps=np.array((vx, vy, vz)),
        phase=Phase(phase),
        health=Health(health),
    )


class CommandKind(IntEnum):
    """Operator commands on ``<prefix>/<mission>/cmd``."""

    START = 1
    LAND = 2
    ABORT = 3


COMMAND_NAMES = {k: k.name.lower() for k in CommandKind}  # CommandKind -> "start" ...


@dataclass(frozen=True)
class Command:
    """An operator command. ``sender`` 0 = the ground/operator; ``target`` 0 = every agent.

    ``t_ns``: sender wall time (ns since the UNIX epoch); ``nonce``: random 64-bit number, new
    for every command (:func:`new_nonce`); a receiver acts on one (sender, nonce) once.
    """

    kind: CommandKind
    sender: int = 0
    target: int = 0
    seq: int = 0
    t_ns: int = 0
    nonce: int = 0

    @property
    def name(self) -> str:
        """The command as a string: "start", "land" or "abort"."""
        return COMMAND_NAMES[self.kind]

    def applies_to(self, agent_id: int) -> bool:
        """True if this command is meant for ``agent_id`` (targeted at it or at everyone)."""
        return self.target == 0 or self.target == agent_id


def parse_command_name(name: str) -> CommandKind:
    """Command name ("start", "land", "abort"; any case) -> CommandKind; ValueError otherwise."""
    try:
        return CommandKind[name.strip().upper()]
    except KeyError:
        raise ValueError(
            f"unknown command {name!r}; use one of {', '.join(COMMAND_NAMES.values())}"
        ) from None


def new_nonce() -> int:
    """A fresh random 64-bit command nonce (from the OS CSPRNG)."""
    return secrets.randbits(64)


def encode_command(c: Command) -> bytes:
    """Encode ``c`` as the 32-byte version-2 command message (ValueError if a field overflows)."""
    for name, value in (("sender", c.sender), ("target", c.target), ("seq", c.seq)):
        if not 0 <= value <= _U32_MAX:
            raise ValueError(f"{name} {value} outside 0..{_U32_MAX}")
    if not _I64_MIN <= c.t_ns <= _I64_MAX:
        raise ValueError(f"t_ns {c.t_ns} outside int64")
    if not 0 <= c.nonce <= _U64_MAX:
        raise ValueError(f"nonce {c.nonce} outside 0..{_U64_MAX}")
    return _COMMAND.pack(
        COMMAND_VERSION, int(c.kind), 0, c.sender, c.target, c.seq, c.t_ns, c.nonce
    )


def decode_command(data: bytes | bytearray | memoryview) -> Command:
    """Decode a command message; raises :class:`DecodeError` (only) on a bad payload."""
    try:
        n = len(data)
    except TypeError as exc:
        raise DecodeError(DecodeReason.SIZE, f"payload of type {type(data).__name__}") from exc
    if n == OBSOLETE_COMMAND_SIZE and data[0] == OBSOLETE_COMMAND_VERSION:
        raise DecodeError(
            DecodeReason.OBSOLETE, "version-1 command (no nonce, replayable): update the sender"
        )
    if n != COMMAND_SIZE:
        raise DecodeError(DecodeReason.SIZE, f"{n} bytes, expected {COMMAND_SIZE}")
    if data[0] != COMMAND_VERSION:
        raise DecodeError(DecodeReason.VERSION, f"version {data[0]}, expected {COMMAND_VERSION}")
    _, code, _, sender, target, seq, t_ns, nonce = _COMMAND.unpack(data)
    try:
        kind = CommandKind(code)
    except ValueError:
        raise DecodeError(DecodeReason.FIELD, f"unknown command code {code}") from None
    return Command(kind=kind, sender=sender, target=target, seq=seq, t_ns=t_ns, nonce=nonce)


class CommandVerdict:
    """Outcomes of :meth:`CommandGate.check` (plain strings, usable in counter names)."""

    ACCEPT = "accept"
    STALE = "stale"  # sender time older than the window (a late replay or a very late sample)
    FUTURE = "future"  # sender time ahead of the window (a pre-dated forgery or a clock fault)
    DUPLICATE = "duplicate"  # (sender, nonce) already accepted: a repeat or a replay


class CommandGate:
    """Freshness window and nonce memory of a command receiver (pure: the time comes in).

    A command is accepted once: its sender time ``t_ns`` must be within ``window_ns`` of the
    receiver's wall clock ``now_wall_ns`` (either side; the clocks must agree within the window:
    NTP or GNSS time), and its (sender, nonce) must not have been accepted before. A replay
    later than the window is stale; one inside the window is a duplicate.

    Memory is bounded: accepted nonces are kept only while their command is inside the window,
    and at most ``max_nonces`` of them. When a flood fills the memory, the oldest entries are
    forgotten and the acceptance floor rises to the newest forgotten sender time: a command not
    newer than that floor is refused as stale, so a forgotten nonce can never be replayed.
    """

    def __init__(self, window_ns: int, max_nonces: int = 4096) -> None:
        if window_ns <= 0 or max_nonces <= 0:
            raise ValueError("window_ns and max_nonces must be > 0")
        self.window_ns = int(window_ns)
        self.max_nonces = int(max_nonces)
        self._seen: dict[tuple[int, int], int] = {}  # (sender, nonce) -> t_ns, insertion order
        self._by_time: list[tuple[int, tuple[int, int]]] = []  # heap of (t_ns, key)
        self._floor_ns = _I64_MIN

    def __len__(self) -> int:
        return len(self._seen)

    def check(self, c: Command, now_wall_ns: int) -> str:
        """Accept (and remember) ``c`` at receiver wall time ``now_wall_ns`` (ns, UNIX epoch),
        or say why not; returns a :class:`CommandVerdict` value."""
        self._expire(now_wall_ns - self.window_ns)
        if c.t_ns < now_wall_ns - self.window_ns or c.t_ns <= self._floor_ns:
            return CommandVerdict.STALE
        if c.t_ns > now_wall_ns + self.window_ns:
            return CommandVerdict.FUTURE
        key = (c.sender, c.nonce)
        if key in self._seen:
            return CommandVerdict.DUPLICATE
        self._seen[key] = c.t_ns
        heapq.heappush(self._by_time, (c.t_ns, key))
        while len(self._seen) > self.max_nonces:
            t, old = heapq.heappop(self._by_time)
            self._seen.pop(old, None)
            self._floor_ns = max(self._floor_ns, t)
        return CommandVerdict.ACCEPT

    def _expire(self, older_than_ns: int) -> None:
        heap = self._by_time
        while heap and heap[0][0] < older_than_ns:
            _, old = heapq.heappop(heap)
            self._seen.pop(old, None)
