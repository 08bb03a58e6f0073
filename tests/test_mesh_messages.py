"""State and command wire formats: round trips, every decode failure, fuzzed bytes."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.mesh.messages import (
    COMMAND_SIZE,
    STATE_FORMAT,
    STATE_SIZE,
    STATE_VERSION,
    AgentState,
    Command,
    CommandKind,
    DecodeError,
    DecodeReason,
    decode_command,
    decode_state,
    encode_command,
    encode_state,
    parse_command_name,
)
from companion.status import Health, Phase


def _state(**kw) -> AgentState:
    base = dict(
        agent_id=3,
        seq=42,
        t_ns=1_700_000_000_123_456_789,
        pos_enu_m=[1.5, -2.25, 5.0],
        vel_enu_mps=[0.1, 0.2, -0.3],
        phase=Phase.FORMATION,
        health=Health.LINK_OK | Health.POSITION_OK | Health.OFFBOARD,
    )
    base.update(kw)
    return AgentState(**base)


def _raw(version=STATE_VERSION, phase=7, health=0, agent_id=3, seq=1, t_ns=5, pos=(0, 0, 0),
         vel=(0, 0, 0)) -> bytes:
    return struct.pack(STATE_FORMAT, version, phase, health, agent_id, seq, t_ns, *pos, *vel)


def test_state_layout_is_fixed_little_endian_72_bytes():
    s = _state()
    b = encode_state(s)
    assert len(b) == STATE_SIZE == 72
    assert b[0] == STATE_VERSION
    assert b[1] == int(Phase.FORMATION)
    assert int.from_bytes(b[4:8], "little") == 3
    assert int.from_bytes(b[8:16], "little") == 42
    assert struct.unpack_from("<d", b, 24)[0] == 1.5
    assert struct.unpack_from("<d", b, 48 + 16)[0] == -0.3


def test_state_round_trip_keeps_every_field():
    s = _state()
    d = decode_state(encode_state(s), 3)
    assert d == s
    assert d.phase is Phase.FORMATION
    assert d.health == Health.LINK_OK | Health.POSITION_OK | Health.OFFBOARD
    np.testing.assert_array_equal(d.pos_enu_m, [1.5, -2.25, 5.0])


@settings(max_examples=200, deadline=None)
@given(
    agent_id=st.integers(1, 2**32 - 1),
    seq=st.integers(0, 2**64 - 1),
    t_ns=st.integers(-(2**63), 2**63 - 1),
    xs=st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=6, max_size=6),
    phase=st.sampled_from(list(Phase)),
    health=st.integers(0, sum(int(h) for h in Health)),
)
def test_state_round_trip_property(agent_id, seq, t_ns, xs, phase, health):
    s = AgentState(agent_id, seq, t_ns, xs[:3], xs[3:], phase, Health(health))
    assert decode_state(encode_state(s), agent_id) == s


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b"", DecodeReason.SIZE),
        (_raw()[:-1], DecodeReason.SIZE),
        (_raw() + b"\x00", DecodeReason.SIZE),
        (_raw(version=2), DecodeReason.VERSION),
        (_raw(version=0), DecodeReason.VERSION),
        (_raw(agent_id=4), DecodeReason.MISKEYED),
        (_raw(pos=(math.nan, 0, 0)), DecodeReason.NONFINITE),
        (_raw(vel=(0, 0, math.inf)), DecodeReason.NONFINITE),
        (_raw(pos=(0, -math.inf, 0)), DecodeReason.NONFINITE),
        (_raw(phase=200), DecodeReason.FIELD),
        (_raw(health=0x8000), DecodeReason.FIELD),
    ],
    ids=["empty", "short", "long", "version2", "version0", "miskeyed", "nan_pos", "inf_vel",
         "neginf_pos", "bad_phase", "bad_health"],
)
def test_decode_state_rejects_with_reason(payload, reason):
    with pytest.raises(DecodeError) as exc:
        decode_state(payload, 3)
    assert exc.value.reason == reason


def test_decode_state_rejects_non_bytes_as_decode_error():
    with pytest.raises(DecodeError) as exc:
        decode_state(None, 3)  # type: ignore[arg-type]
    assert exc.value.reason == DecodeReason.SIZE


@settings(max_examples=500, deadline=None)
@given(data=st.binary(min_size=0, max_size=160), key=st.integers(0, 2**32))
def test_fuzzed_state_bytes_raise_only_decode_error(data, key):
    try:
        s = decode_state(data, key)
    except DecodeError:
        return
    # Whatever decodes is a consistent, finite state on its own key.
    assert s.agent_id == key and len(data) == STATE_SIZE
    assert np.all(np.isfinite(s.pos_enu_m)) and np.all(np.isfinite(s.vel_enu_mps))


@settings(max_examples=300, deadline=None)
@given(body=st.binary(min_size=STATE_SIZE - 1, max_size=STATE_SIZE - 1))
def test_fuzzed_full_size_version1_raises_only_decode_error(body):
    data = bytes([STATE_VERSION]) + body  # right size and version: exercises the later checks
    try:
        decode_state(data, int.from_bytes(data[4:8], "little"))
    except DecodeError as exc:
        assert exc.reason in (DecodeReason.NONFINITE, DecodeReason.FIELD)


@pytest.mark.parametrize(
    "kw",
    [dict(agent_id=0), dict(seq=-1), dict(pos_enu_m=[math.nan, 0, 0]), dict(t_ns=2**63)],
)
def test_encode_state_refuses_what_receivers_would_drop(kw):
    with pytest.raises(ValueError):
        encode_state(_state(**kw))


def test_command_round_trip_and_names():
    c = Command(CommandKind.LAND, sender=0, target=2, seq=7, t_ns=123, nonce=2**64 - 1)
    b = encode_command(c)
    assert len(b) == COMMAND_SIZE
    d = decode_command(b)
    assert d == c and d.name == "land"
    assert d.applies_to(2) and not d.applies_to(3)
    assert Command(CommandKind.ABORT).applies_to(9)
    assert [parse_command_name(n) for n in ("start", "LAND", " abort ")] == [
        CommandKind.START, CommandKind.LAND, CommandKind.ABORT]
    with pytest.raises(ValueError, match="unknown command"):
        parse_command_name("takeoff")


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b"\x01\x02", DecodeReason.SIZE),
        (b"\x03" + bytes(COMMAND_SIZE - 1), DecodeReason.VERSION),
        (b"\x02\x09" + bytes(COMMAND_SIZE - 2), DecodeReason.FIELD),
        (b"\x01\x02" + bytes(22), DecodeReason.OBSOLETE),  # version 1 (24 bytes, no nonce)
    ],
)
def test_decode_command_rejects_with_reason(payload, reason):
    with pytest.raises(DecodeError) as exc:
        decode_command(payload)
    assert exc.value.reason == reason


@settings(max_examples=300, deadline=None)
@given(data=st.binary(min_size=0, max_size=48))
def test_fuzzed_command_bytes_raise_only_decode_error(data):
    try:
        decode_command(data)
    except DecodeError:
        pass
