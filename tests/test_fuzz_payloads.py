"""Fuzzing the Zenoh payloads (hypothesis): the state and command decoders on random bytes and
on mutated valid messages (bit flips, truncation, extension, spliced bytes, fields overwritten
with extreme values: NaN, inf, 1e308, subnormals, seq 2^64-1, int64 times); then the path of a
received payload into the neighbour table and from the table into the agent's observation and
decision (``companion.step.observe`` / ``decide``). The only outcomes allowed: a decoded
message whose checked fields are finite and in range, or a drop with a defined reason that
the table counts; the table stays bounded and the control input finite. Last, one test with
real Zenoh sessions on loopback (ports 19100-19102, multicast scouting off): a node floods
malformed payloads on the mission's keys while two agents exchange their states.

Bounded: a fixed number of examples per test, no per-example deadline, < 30 s in all.
"""

from __future__ import annotations

import copy
import json
import math
import random
import struct
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.mesh.mesh import Mesh, MeshConfig
from companion.mesh.messages import (
    COMMAND_SIZE,
    MAX_POSITION_M,
    MAX_SPEED_MPS,
    STATE_SIZE,
    AgentState,
    Command,
    CommandKind,
    DecodeError,
    DecodeReason,
    decode_command,
    decode_state,
    encode_command,
    encode_state,
)
from companion.mesh.table import COUNTER_NAMES, NeighbourTable, PeerStatus
from companion.status import Health, Phase

FUZZ = settings(max_examples=150, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
REASONS = {DecodeReason.SIZE, DecodeReason.VERSION, DecodeReason.MISKEYED,
           DecodeReason.NONFINITE, DecodeReason.FIELD}
HEALTH_MASK = sum(int(h) for h in Health)
MS = 1_000_000
U64_MAX = 2**64 - 1
I64_MIN, I64_MAX = -(2**63), 2**63 - 1
WALL0 = 1_800_000_000 * 10**9  # the receiver's wall clock in the in-memory tests (ns)

# ------------------------------------------------------------------------------ strategies
EXTREME_FLOATS = [math.nan, -math.nan, math.inf, -math.inf, 1e308, -1e308, 1.7976931348623157e308,
                  5e-324, -5e-324, -0.0, 1e154, 1e7 + 1.0, -1e7 - 1.0, 1e3 + 1e-9, 2.2e-308]
EXTREME_SEQ = [0, 1, 2**32 - 1, 2**32, 2**63 - 1, 2**63, U64_MAX - 1, U64_MAX]
EXTREME_T = [I64_MIN, I64_MIN + 1, -1, 0, 1, I64_MAX - 1, I64_MAX]

floats_any = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                       st.sampled_from(EXTREME_FLOATS))
coord = st.floats(-1e4, 1e4, allow_nan=False)
speed = st.floats(-50.0, 50.0, allow_nan=False)
healths = st.integers(0, HEALTH_MASK).map(Health)


@st.composite
def states(draw, agent_id: st.SearchStrategy[int] | None = None) -> AgentState:
    """A valid (encodable) state (agent id drawn from ``agent_id``, default 1..8)."""
    return AgentState(
        agent_id=draw(st.integers(1, 8) if agent_id is None else agent_id),
        seq=draw(st.integers(0, U64_MAX) | st.sampled_from(EXTREME_SEQ)),
        t_ns=draw(st.integers(I64_MIN, I64_MAX) | st.sampled_from(EXTREME_T)),
        pos_enu_m=np.array(draw(st.lists(coord, min_size=3, max_size=3))),
        vel_enu_mps=np.array(draw(st.lists(speed, min_size=3, max_size=3))),
        phase=draw(st.sampled_from(list(Phase))),
        health=draw(healths),
    )


# the state layout (companion.mesh.messages.STATE_FORMAT): (offset, struct format, values)
STATE_FIELDS = [
    (0, "<B", st.integers(0, 255)),  # version
    (1, "<B", st.integers(0, 255)),  # phase
    (2, "<H", st.integers(0, 2**16 - 1)),  # health
    (4, "<I", st.integers(0, 2**32 - 1)),  # agent id
    (8, "<Q", st.sampled_from(EXTREME_SEQ) | st.integers(0, U64_MAX)),  # seq
    (16, "<q", st.sampled_from(EXTREME_T) | st.integers(I64_MIN, I64_MAX)),  # t_ns
    *[(24 + 8 * k, "<d", floats_any) for k in range(6)],  # position, velocity
]


@st.composite
def mutations(draw, valid: bytes, fields: list | None = None) -> bytes:
    """``valid`` mutated: bit flips, truncation, extension, a spliced run of random bytes, or
    fields overwritten with extreme values (several mutations may stack)."""
    data = bytearray(valid)
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["flip", "truncate", "extend", "splice", "field"]
                                    if fields else ["flip", "truncate", "extend", "splice"]))
        if kind == "flip" and data:
            for bit in draw(st.lists(st.integers(0, 8 * len(data) - 1), min_size=1, max_size=8)):
                data[bit // 8] ^= 1 << (bit % 8)
        elif kind == "truncate":
            del data[draw(st.integers(0, max(0, len(data) - 1))):]
        elif kind == "extend":
            data += draw(st.binary(min_size=1, max_size=64))
        elif kind == "splice" and data:
            at = draw(st.integers(0, len(data) - 1))
            chunk = draw(st.binary(min_size=1, max_size=16))
            data[at:at + len(chunk)] = chunk
        elif kind == "field" and fields and len(data) == len(valid):
            off, fmt, values = draw(st.sampled_from(fields))
            struct.pack_into(fmt, data, off, draw(values))
    return bytes(data)


@st.composite
def state_payloads(draw) -> tuple[bytes, int]:
    """(payload, key id): random bytes, or a valid state (maybe on another agent's key) mutated."""
    key = draw(st.integers(1, 8))
    if draw(st.booleans()):
        return draw(st.binary(max_size=2 * STATE_SIZE)), key
    aid = key if draw(st.integers(0, 4)) else draw(st.integers(0, 2**32 - 1) | st.integers(1, 8))
    valid = encode_state(draw(states(st.just(max(1, aid)))))
    return draw(mutations(valid, STATE_FIELDS)), key


def checked(payload: bytes, key: int) -> AgentState | None:
    """Decode; assert the only outcomes (a valid state or a DecodeError with a known reason)."""
    try:
        s = decode_state(payload, key)
    except DecodeError as exc:
        assert exc.reason in REASONS, exc
        return None
    assert len(payload) == STATE_SIZE and s.agent_id == key
    for v in (s.pos_enu_m, s.vel_enu_mps):
        assert v.shape == (3,) and np.all(np.isfinite(v))
    assert np.all(np.abs(s.pos_enu_m) <= MAX_POSITION_M)
    assert np.all(np.abs(s.vel_enu_mps) <= MAX_SPEED_MPS)
    assert 0 <= s.seq <= U64_MAX and I64_MIN <= s.t_ns <= I64_MAX
    assert s.phase in set(Phase) and int(s.health) & ~HEALTH_MASK == 0
    assert encode_state(s) == payload  # what is accepted is exactly what a sender encodes
    return s


# ------------------------------------------------------------------------------ decoders
@FUZZ
@given(st.binary(max_size=3 * STATE_SIZE), st.integers(0, 2**32 - 1))
def test_state_decoder_on_random_bytes(payload: bytes, key: int) -> None:
    checked(payload, key)


@FUZZ
@given(state_payloads())
def test_state_decoder_on_mutated_states(case: tuple[bytes, int]) -> None:
    checked(*case)


@FUZZ
@given(states(), st.sampled_from(STATE_FIELDS[6:]), st.sampled_from(EXTREME_FLOATS))
def test_state_with_an_extreme_float_is_dropped_or_in_range(s: AgentState, field, value) -> None:
    data = bytearray(encode_state(s))
    off, fmt, _ = field
    struct.pack_into(fmt, data, off, value)
    out = checked(bytes(data), s.agent_id)
    in_range = math.isfinite(value) and abs(value) <= (
        MAX_POSITION_M if off < 48 else MAX_SPEED_MPS)
    assert (out is not None) == in_range
    if not abs(value) < 1e154:  # its square overflows: r_ij would be inf in the receiver's law
        assert out is None


@st.composite
def commands(draw) -> Command:
    return Command(kind=draw(st.sampled_from(list(CommandKind))),
                   sender=draw(st.integers(0, 2**32 - 1)), target=draw(st.integers(0, 2**32 - 1)),
                   seq=draw(st.integers(0, 2**32 - 1)),
                   t_ns=draw(st.integers(I64_MIN, I64_MAX) | st.sampled_from(EXTREME_T)))


@FUZZ
@given(st.binary(max_size=3 * COMMAND_SIZE) | commands().map(encode_command).flatmap(mutations))
def test_command_decoder_on_random_and_mutated_bytes(payload: bytes) -> None:
    try:
        c = decode_command(payload)
    except DecodeError as exc:
        assert exc.reason in REASONS, exc
        return
    assert len(payload) == COMMAND_SIZE
    assert isinstance(c.kind, CommandKind) and c.name in ("start", "land", "abort")
    assert decode_command(encode_command(c)) == c  # a decoded command is encodable as it is


# ------------------------------------------------------------------------------ the table
class Clock:
    """Receiver clocks of the table: monotonic and wall advance together (ns)."""

    def __init__(self) -> None:
        self.mono = 0

    def wall(self) -> int:
        return WALL0 + self.mono


def genuine(aid: int, seq: int, clock: Clock, pos=(1.0, 2.0, 3.0)) -> bytes:
    return encode_state(AgentState(aid, seq, clock.wall(), np.array(pos, float), np.zeros(3),
                                   Phase.FORMATION, Health.LINK_OK))


def assert_table_sane(t: NeighbourTable, n_offered: int) -> None:
    c = t.counters()
    assert set(c) == set(COUNTER_NAMES)
    assert c["received"] == n_offered
    drops = sum(v for k, v in c.items() if k.startswith("dropped_")) + c["ignored_unknown"]
    assert c["accepted"] + drops == c["received"], c  # every payload: taken or counted once
    assert len(t._entries) == 3  # own, 2, 3: whatever was offered
    for v in t.views().values():
        if v.state is not None:
            assert np.all(np.isfinite(v.state.pos_enu_m))
            assert np.all(np.isfinite(v.state.vel_enu_mps))
            assert np.all(np.abs(v.state.pos_enu_m) <= MAX_POSITION_M)


ops = st.one_of(
    st.tuples(st.just("genuine")),
    st.tuples(st.just("bytes"), st.binary(max_size=2 * STATE_SIZE), st.sampled_from([2, 3, 99])),
    st.tuples(st.just("mutated"), st.sampled_from([2, 3, 99]), st.data()),
    st.tuples(st.just("token"), st.sampled_from([2, 3, 99, 2**31]), st.booleans()),
    st.tuples(st.just("wait"), st.integers(0, 400)),
)


@settings(FUZZ, max_examples=60)
@given(st.lists(ops, min_size=1, max_size=60))
def test_table_counts_every_bad_payload_and_the_genuine_agent_recovers(flood) -> None:
    """Agent 2 publishes at 50 Hz while anything is offered on the keys of agents 2, 3 and an
    unknown 99 (random bytes, its own stream mutated, liveliness changes). Every payload is
    accepted or counted in exactly one drop counter, the table keeps the mission's entries
    only, and once the flood stops agent 2's genuine stream is back within resync_after_ns."""
    c = Clock()
    t = NeighbourTable((2, 3), own_id=1, stale_after_ns=250 * MS, lost_after_ns=1000 * MS,
                       clock=lambda: c.mono, wall_clock=c.wall)
    seq = 1
    offered = 0
    for op in flood:
        if op[0] == "genuine":
            c.mono += 20 * MS
            t.offer(2, genuine(2, seq, c))
            seq += 1
        elif op[0] == "bytes":
            t.offer(op[2], op[1])
        elif op[0] == "mutated":
            key, data = op[1], op[2]
            valid = genuine(key if key != 99 else 2, max(0, seq + data.draw(st.integers(-3, 3))), c)
            t.offer(key, data.draw(mutations(valid, STATE_FIELDS)))
        elif op[0] == "token":
            t.set_alive(op[1], op[2], c.mono)
            continue
        else:
            c.mono += op[1] * MS
            continue
        offered += 1
        assert_table_sane(t, offered)
    # the flood is over: agent 2 keeps publishing
    periods = t.resync_after_ns // (20 * MS) + 2
    for _ in range(periods):
        c.mono += 20 * MS
        t.offer(2, genuine(2, seq, c, pos=(4.0, 5.0, 6.0)))
        seq += 1
        offered += 1
    assert_table_sane(t, offered)
    v = t.view(2)
    assert v.status == PeerStatus.FRESH and v.state.seq == seq - 1
    np.testing.assert_array_equal(v.state.pos_enu_m, [4.0, 5.0, 6.0])


# ------------------------------------------------------------ table -> observe -> decide
_RIG: list = []


def formation_rig():
    """Agent 1 of the paper mission flown to FORMATION with the fakes of test_agent_step
    (real agent, phase machine, supervisor, law, safety filter), built once."""
    if not _RIG:
        from companion.config import load_mission
        from tests.test_agent_step import PAPER, Rig

        m = load_mission(PAPER)
        m.phases = m.phases.model_copy(update={"start_settle_s": 0.0})
        rig = Rig(m, Path(tempfile.mkdtemp(prefix="fuzz_payloads_")))
        rig.fly_to(Phase.FORMATION)
        rig.peer_phase = Phase.FORMATION
        for _ in range(3):
            rig.step()
        assert rig.agent.phase == Phase.FORMATION
        _RIG.append(rig)
    return _RIG[0]


@st.composite
def peer_payloads(draw, peers: tuple[int, ...], genuine_states: dict[int, AgentState]):
    """A payload on a peer's key: its genuine next state with fields overwritten (extreme but
    maybe decodable values: far positions, huge speeds, any phase or health), or mutated."""
    pid = draw(st.sampled_from(peers))
    g = genuine_states[pid]
    if draw(st.booleans()):
        big = st.floats(-MAX_POSITION_M, MAX_POSITION_M) | st.sampled_from(
            [MAX_POSITION_M, -MAX_POSITION_M, 0.0, 1e-300])
        fast = st.floats(-MAX_SPEED_MPS, MAX_SPEED_MPS) | st.sampled_from(
            [MAX_SPEED_MPS, -MAX_SPEED_MPS])
        s = AgentState(pid, g.seq + 1, g.t_ns,
                       np.array(draw(st.lists(big, min_size=3, max_size=3))),
                       np.array(draw(st.lists(fast, min_size=3, max_size=3))),
                       draw(st.sampled_from(list(Phase))), draw(healths))
        return pid, encode_state(s)
    return pid, draw(mutations(encode_state(AgentState(
        pid, g.seq + 1, g.t_ns, g.pos_enu_m, g.vel_enu_mps, g.phase, g.health)), STATE_FIELDS))


@settings(FUZZ, max_examples=80)
@given(st.data())
def test_any_received_payload_leaves_the_control_input_finite(data) -> None:
    """Agent 1 in FORMATION; its peers' latest states are replaced by whatever decodes from
    fuzzed payloads on their keys (phantom positions up to 1e7 m, speeds up to 1 km/s, any
    phase and health, or mutations). The step's setpoint stays finite and within the mission's
    acceleration limit; the phase machine takes it without an exception."""
    from companion.step import decide, observe

    rig = formation_rig()
    cfg = rig.agent.cfg
    m = rig.mission
    now = time.monotonic_ns()
    tab = NeighbourTable(cfg.peers, own_id=cfg.agent_id,
                         stale_after_ns=int(m.transport.stale_after_ms) * MS,
                         lost_after_ns=int(m.transport.lost_after_ms) * MS)
    wall = time.time_ns()
    genuine_states = {}
    for pid in cfg.peers:
        s = AgentState(pid, 10, wall, rig.q[pid], np.zeros(3), Phase.FORMATION, Health.LINK_OK)
        assert tab.offer(pid, encode_state(s), now, wall)
        genuine_states[pid] = s
    for _ in range(data.draw(st.integers(1, 4))):
        pid, payload = data.draw(peer_payloads(cfg.peers, genuine_states))
        tab.offer(pid, payload, now, wall)
    state = copy.deepcopy(rig.agent.state)
    tel = rig.link.telemetry()
    for k in range(3):  # a few steps on the same views: the observer and supervisor advance
        t_ns = now + k * 20 * MS
        obs = observe(cfg, t_ns * 1e-9, t_ns, 0.02, tel, tab.views(t_ns))
        d = decide(cfg, state, obs)
        if d.setpoint_mps2 is not None:
            u = np.asarray(d.setpoint_mps2, float)
            assert u.shape == (3,) and np.all(np.isfinite(u)), (u, d)
            assert float(np.linalg.norm(u)) <= cfg.max_accel_mps2 * (1 + 1e-9), u


# ------------------------------------------------------------------------ real Zenoh sessions
PORT_1, PORT_2, PORT_FLOOD = 19100, 19101, 19102


def _cfg(aid: int, listen: int, connect: list[int]) -> MeshConfig:
    return MeshConfig(prefix="hf", mission="fuzz", agent_id=aid, listen=[f"tcp/127.0.0.1:{listen}"],
                      connect=[f"tcp/127.0.0.1:{p}" for p in connect])


def malformed_corpus(n: int, seed: int = 11) -> list[tuple[int, bytes]]:
    """``n`` (key agent id, payload) pairs that no decoder accepts on that key: random bytes and
    mutated genuine states (the same mutations as above, drawn from a seeded generator)."""
    rng = random.Random(seed)
    out: list[tuple[int, bytes]] = []
    clock = Clock()
    while len(out) < n:
        key = rng.choice([1, 2, 3])
        data = bytearray(genuine(rng.choice([1, 2, 3]), rng.randrange(1, 10**6), clock))
        kind = rng.randrange(5)
        if kind == 0:
            data = bytearray(rng.randbytes(rng.randrange(0, 2 * STATE_SIZE)))
        elif kind == 1:
            del data[rng.randrange(0, STATE_SIZE):]
        elif kind == 2:
            data += rng.randbytes(rng.randrange(1, 32))
        elif kind == 3:
            off = 24 + 8 * rng.randrange(6)
            struct.pack_into("<d", data, off, rng.choice(EXTREME_FLOATS))
        else:
            for _ in range(rng.randrange(1, 6)):
                data[rng.randrange(4)] ^= 1 << rng.randrange(8)  # version, phase, health bytes
        try:
            decode_state(bytes(data), key)
        except DecodeError:
            out.append((key, bytes(data)))
    return out


def decodes_as_command(payload: bytes) -> bool:
    try:
        decode_command(payload[:COMMAND_SIZE])
    except DecodeError:
        return False
    return True


class Publisher(threading.Thread):
    """One agent's state at 50 Hz until stopped (bounded by ``max_s``)."""

    def __init__(self, mesh: Mesh, pos: tuple[float, float, float], max_s: float = 30.0) -> None:
        super().__init__(name=f"agent-{mesh.agent_id}", daemon=True)
        self.mesh, self.pos, self.max_s = mesh, pos, max_s
        self.stop = threading.Event()

    def run(self) -> None:
        t_end = time.monotonic() + self.max_s
        while not self.stop.is_set() and time.monotonic() < t_end:
            self.mesh.publish(self.mesh.next_state(self.pos, (0.0, 0.0, 0.0), Phase.FORMATION,
                                                   Health.LINK_OK))
            time.sleep(0.02)


def test_zenoh_malformed_flood_is_counted_and_neighbours_stay_fresh() -> None:
    corpus = malformed_corpus(3000)
    with Mesh(_cfg(1, PORT_1, [PORT_2]), [2, 3], known_ids=(1, 2, 3)) as m1, \
            Mesh(_cfg(2, PORT_2, [PORT_1]), [1, 3], known_ids=(1, 2, 3)) as m2:
        assert m1.wait_for_peers([2], 10.0) == {2} and m2.wait_for_peers([1], 10.0) == {1}
        pubs = [Publisher(m1, (0.0, 0.0, 5.0)), Publisher(m2, (3.0, 0.0, 5.0))]
        flood = zenoh.open(zenoh.Config.from_json5(json.dumps({
            "mode": "peer",
            "listen": {"endpoints": [f"tcp/127.0.0.1:{PORT_FLOOD}"]},
            "connect": {"endpoints": [f"tcp/127.0.0.1:{PORT_1}", f"tcp/127.0.0.1:{PORT_2}"]},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        })))
        try:
            for p in pubs:
                p.start()
            deadline = time.monotonic() + 10.0
            while len(flood.info.peers_zid()) < 2:
                assert time.monotonic() < deadline, "the flooding node never connected"
                time.sleep(0.02)
            time.sleep(0.5)
            assert m1.table()[2].status == PeerStatus.FRESH
            assert m2.table()[1].status == PeerStatus.FRESH
            base = m1.cfg.base_key
            cmd_garbage = [p[:COMMAND_SIZE] for _, p in corpus if not decodes_as_command(p)]
            statuses = []
            t0 = time.monotonic()
            for k, (key, payload) in enumerate(corpus):
                flood.put(f"{base}/agent/{key}/state", payload)
                if k < min(200, len(cmd_garbage)):
                    flood.put(f"{base}/cmd", cmd_garbage[k][:COMMAND_SIZE])
                if k % 100 == 0:
                    statuses.append((m1.table()[2].status, m2.table()[1].status))
                    time.sleep(0.005)  # about 2 s of flood while the agents publish
            flood_s = time.monotonic() - t0
            time.sleep(0.5)
            c1, c2 = m1.counters, m2.counters
            # every received malformed payload is counted, none accepted, no callback error
            bad1 = c1["dropped_malformed"] + c1["dropped_nonfinite"] + c1["dropped_miskeyed"]
            bad2 = c2["dropped_malformed"] + c2["dropped_nonfinite"] + c2["dropped_miskeyed"]
            assert bad1 > 0.5 * sum(1 for k, _ in corpus if k in (2, 3)), (c1, flood_s)
            assert bad2 > 0.5 * sum(1 for k, _ in corpus if k in (1, 3)), (c2, flood_s)
            for c in (c1, c2):
                assert c["callback_errors"] == 0 and c["dropped_seq_jump"] == 0, c
                assert c["received"] == c["accepted"] + sum(
                    v for k, v in c.items() if k.startswith("dropped_")) + c["ignored_unknown"]
            # the genuine neighbour stayed fresh through the flood (never lost; a sample may
            # be stale when a loaded host starves the publisher threads) and is the genuine one
            flat = [s for pair in statuses for s in pair]
            assert PeerStatus.LOST not in flat and PeerStatus.UNKNOWN not in flat, statuses
            assert flat.count(PeerStatus.FRESH) >= 0.9 * len(flat), statuses
            for m, other, pos in ((m1, 2, (3.0, 0.0, 5.0)), (m2, 1, (0.0, 0.0, 5.0))):
                v = m.table()[other]
                assert v.status == PeerStatus.FRESH
                np.testing.assert_array_equal(v.state.pos_enu_m, pos)
            # the garbage on the command key: counted, nothing executed
            assert m1.poll_commands() == [] and m1.counters["commands_malformed"] > 0
        finally:
            for p in pubs:
                p.stop.set()
                p.join(2.0)
            flood.close()
