"""MAVLink 2 frames of the streamed telemetry without pymavlink's per-message objects.

pymavlink's encoder builds a message object, a header object and runs its CRC in Python byte
by byte (about 25 us per frame); an emulated vehicle streams ~80-130 frames a second, so for a
swarm of 64 that is a large share of a core. :func:`send` packs the same frame from the
message class's own compiled ``struct`` (its wire order, its ``crc_extra``), the MAVLink 2
header with one ``struct`` call and the X.25 CRC (CRC-16/MCRF4XX) with :func:`binascii.crc_hqx`
(C) on bit-reversed bytes, then updates the encoder's sequence number and counters as
``MAVLink.send`` does. The frame is byte-identical to pymavlink's (trailing zero bytes of the
payload stripped as MAVLink 2 requires); ``tests/test_fastpack.py`` checks it against
pymavlink's encoder. A signing encoder, one with a send callback, any message with array or
char fields and a call that leaves extension fields to their defaults go through pymavlink.
"""

from __future__ import annotations

import binascii
import struct
from typing import Any

_REV8 = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))
_REV16 = [int(f"{i:016b}"[::-1], 2) for i in range(1 << 16)]
_HEADER = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sys, comp, id16, id8
_CRC = struct.Struct("<H")


def x25crc(data: bytes) -> int:
    """The MAVLink (X.25, CRC-16/MCRF4XX) checksum of ``data``: reflected polynomial 0x8408,
    initial value 0xFFFF; computed as the non-reflected CCITT CRC of the bit-reversed bytes."""
    return _REV16[binascii.crc_hqx(data.translate(_REV8), 0xFFFF)]


class _Spec:
    """What packing one message class needs: its struct, field permutation and CRC extra."""

    __slots__ = ("crc_extra", "id_hi", "id_lo", "nfields", "perm", "struct")

    def __init__(self, cls: type) -> None:
        self.struct: struct.Struct = cls.unpacker
        names = list(cls.fieldnames)
        self.perm = tuple(names.index(f) for f in cls.ordered_fieldnames)
        self.nfields = len(names)
        self.crc_extra = bytes([cls.crc_extra])
        self.id_lo, self.id_hi = cls.id & 0xFFFF, cls.id >> 16


_SPECS: dict[type, _Spec | None] = {}


def _spec(cls: type) -> _Spec | None:
    spec = _SPECS.get(cls, False)
    if spec is False:
        simple = not any(cls.array_lengths) and "char" not in "".join(cls.fieldtypes)
        spec = _SPECS[cls] = _Spec(cls) if simple else None
    return spec  # type: ignore[return-value]


def send(mav: Any, cls: type, *fields: Any) -> None:
    """Send message ``cls`` (a pymavlink ``MAVLink_*_message`` class) with ``fields`` in its
    constructor's order through the pymavlink encoder ``mav`` (its ``file.write``), exactly as
    ``mav.send(cls(*fields))`` would."""
    spec = _spec(cls)
    if (spec is None or len(fields) != spec.nfields or mav.signing.sign_outgoing
            or mav.send_callback is not None):
        mav.send(cls(*fields))
        return
    payload = spec.struct.pack(*[fields[i] for i in spec.perm])
    n = len(payload)
    while n > 1 and payload[n - 1] == 0:
        n -= 1
    if n != len(payload):
        payload = payload[:n]
    body = _HEADER.pack(253, n, 0, 0, mav.seq, mav.srcSystem, mav.srcComponent, spec.id_lo,
                        spec.id_hi)[1:] + payload
    buf = b"\xfd" + body + _CRC.pack(x25crc(body + spec.crc_extra))
    mav.file.write(buf)
    mav.seq = (mav.seq + 1) % 256
    mav.total_packets_sent += 1
    mav.total_bytes_sent += len(buf)


def decode_datagram(data: bytes, dialect: Any, msgids: frozenset[int]) -> Any | None:
    """The message of a datagram that is exactly one unsigned, well-formed MAVLink 2 frame of
    one of ``msgids`` (messages without array or char fields), decoded as pymavlink's parser
    would (same class, same field values, same header); None for anything else (the caller
    then hands the datagram to pymavlink's parser: other messages, several frames, MAVLink 1,
    signed frames, a bad checksum)."""
    n = len(data)
    if n < 12 or data[0] != 0xFD or data[2] != 0:
        return None
    plen = data[1]
    msgid = data[7] | data[8] << 8 | data[9] << 16
    if n != 12 + plen or msgid not in msgids:
        return None
    cls = dialect.mavlink_map[msgid]
    crc = _CRC.unpack_from(data, 10 + plen)[0]
    if crc != x25crc(data[1:10 + plen] + bytes([cls.crc_extra])):
        return None
    size = cls.unpacker.size
    if plen > size:
        return None
    payload = data[10:10 + plen]
    if plen < size:
        payload += bytes(size - plen)  # MAVLink 2 trailing-zero truncation
    t = cls.unpacker.unpack(payload)
    m = cls(*[t[i] for i in cls.orders])
    m._signed = False
    m._msgbuf = bytearray(data)
    m._payload = m._msgbuf[6:-2]
    m._crc = crc
    m._header = dialect.MAVLink_header(msgid, 0, data[3], plen, data[4], data[5], data[6])
    return m
