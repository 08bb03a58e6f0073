"""sim_bridge.fastpack against pymavlink's own encoder: byte-identical frames, same state."""

from __future__ import annotations

import math
import os

import pytest
from pymavlink.dialects.v20 import common as mav2

from sim_bridge import fastpack


class _Sink:
    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, buf: bytes) -> None:
        self.frames.append(bytes(buf))


def _pair(sysid: int = 64) -> tuple:
    a, b = _Sink(), _Sink()
    return a, mav2.MAVLink(a, srcSystem=sysid, srcComponent=1), b, mav2.MAVLink(
        b, srcSystem=sysid, srcComponent=1)


CASES = [
    (mav2.MAVLink_local_position_ned_message, (123456, 1.5, -2.25, -3.0, 0.1, -0.2, 0.0)),
    (mav2.MAVLink_local_position_ned_message, (0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)),  # all zero
    (mav2.MAVLink_local_position_ned_message, (7, math.nan, math.inf, -0.0, 1e-30, 3e38, 0.0)),
    (mav2.MAVLink_global_position_int_message,
     (99, 473977420, 85455940, 490500, 2500, -12, 3, 0, 35999)),
    (mav2.MAVLink_attitude_message, (4242, 0.01, -0.02, 1.3, 0.0, 0.001, -0.5)),
    (mav2.MAVLink_heartbeat_message, (2, 12, 157, 0x4030000, 4, 3)),
    (mav2.MAVLink_extended_sys_state_message, (0, 2)),
    (mav2.MAVLink_vfr_hud_message, (0.5, 0.5, 271, 50, 490.5, -0.1)),
    (mav2.MAVLink_gps_raw_int_message,
     (10**12, 3, 473977420, 85455940, 490500, 80, 120, 12, 65535, 10)),  # extensions: default
    (mav2.MAVLink_gps_raw_int_message,
     (10**12, 3, 473977420, 85455940, 490500, 80, 120, 12, 65535, 10, 0, 0, 0, 0, 0, 0)),
]


@pytest.mark.parametrize(("cls", "fields"), CASES)
def test_frames_are_byte_identical_to_pymavlink(cls: type, fields: tuple) -> None:
    ref_sink, ref, fast_sink, fast = _pair()
    for k in range(300):  # through a sequence-number wrap
        ref.send(cls(*fields))
        fastpack.send(fast, cls, *fields)
        assert fast_sink.frames[-1] == ref_sink.frames[-1], k
    assert (fast.seq, fast.total_packets_sent, fast.total_bytes_sent) == (
        ref.seq, ref.total_packets_sent, ref.total_bytes_sent)
    msg = mav2.MAVLink(None).parse_buffer(fast_sink.frames[-1])[0]  # and it decodes
    assert msg.get_msgId() == cls.id


def test_x25_crc_matches_pymavlink() -> None:
    for n in (1, 2, 17, 64, 255):
        data = os.urandom(n)
        assert fastpack.x25crc(data) == mav2.x25crc(data).crc


def test_signing_and_array_messages_go_through_pymavlink() -> None:
    ref_sink, ref, fast_sink, fast = _pair()
    for m in (ref, fast):
        m.signing.secret_key = bytes(range(32))
        m.signing.sign_outgoing = True
        m.signing.timestamp = 1000
    fields = (5, 1.0, 2.0, 3.0, 0.1, 0.2, 0.3)
    ref.send(mav2.MAVLink_local_position_ned_message(*fields))
    fastpack.send(fast, mav2.MAVLink_local_position_ned_message, *fields)
    assert fast_sink.frames == ref_sink.frames and len(fast_sink.frames[0]) > 13 + 28
    q = (7, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, [0.0, 0.0, 0.0, 0.0])
    ref.send(mav2.MAVLink_attitude_quaternion_message(*q))
    fastpack.send(fast, mav2.MAVLink_attitude_quaternion_message, *q)
    assert fast_sink.frames == ref_sink.frames


def _setpoint_frames() -> list[bytes]:
    sink = _Sink()
    m = mav2.MAVLink(sink, srcSystem=245, srcComponent=190)
    m.set_position_target_local_ned_send(1234, 64, 1, 1, 3135, 0, 0, 0, 0, 0, 0,
                                         0.25, -0.125, 0.5, 0, 0)
    m.set_position_target_local_ned_send(99, 0, 0, 0, 3576, 1.0, 2.0, -3.0, 0, 0, 0,
                                         0, 0, 0, 0, 0)  # trailing zeros truncated
    m.set_position_target_local_ned_send(5, 0, 0, 8, 0, math.nan, 0, 0, 0, 0, 0, 0, 0, 0,
                                         1.5, 0.0)
    return sink.frames


def test_decoded_setpoints_equal_pymavlinks() -> None:
    frames = _setpoint_frames()
    assert len(frames[1]) < len(frames[0])  # one frame really is truncated
    for buf in frames:
        ref = mav2.MAVLink(None).parse_buffer(buf)[0]
        got = fastpack.decode_datagram(buf, mav2, frozenset({84}))
        assert got is not None and type(got) is type(ref)
        for name in ref.get_fieldnames():
            a, b = getattr(ref, name), getattr(got, name)
            assert a == b or (math.isnan(a) and math.isnan(b)), name
        assert (got.get_srcSystem(), got.get_srcComponent(), got.get_seq(), got.get_msgId()) == (
            ref.get_srcSystem(), ref.get_srcComponent(), ref.get_seq(), ref.get_msgId())
        assert got.get_msgbuf() == ref.get_msgbuf() and got.get_type() == ref.get_type()


def test_anything_else_is_left_to_pymavlink() -> None:
    buf = _setpoint_frames()[0]
    bad_crc = buf[:-1] + bytes([buf[-1] ^ 0xFF])
    assert fastpack.decode_datagram(bad_crc, mav2, frozenset({84})) is None
    assert fastpack.decode_datagram(buf + buf, mav2, frozenset({84})) is None  # two frames
    assert fastpack.decode_datagram(buf[:-3], mav2, frozenset({84})) is None  # cut short
    assert fastpack.decode_datagram(buf, mav2, frozenset({0})) is None  # not a fast id
    hb = _Sink()
    mav2.MAVLink(hb, srcSystem=1, srcComponent=1).heartbeat_send(6, 8, 0, 0, 4)
    assert fastpack.decode_datagram(hb.frames[0], mav2, frozenset({84})) is None
