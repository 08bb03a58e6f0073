"""MAVLink 2 message signing of an emulated vehicle, sans I/O (no socket, no clock).

The signature (MAVLink 2, incompat flag 0x01) is 13 bytes after the CRC: link id (1 byte), a
48-bit timestamp in units of 10 us since 2015-01-01 00:00 UTC, and the first 6 bytes of
SHA-256(secret key + header + payload + CRC + link id + timestamp). Outgoing frames are signed
by pymavlink's encoder (the reference implementation: ``MAVLink.signing``); incoming frames are
checked here, with the rules of the MAVLink C library that PX4 and ArduPilot both use
(``mavlink_signature_check`` in ``mavlink_helpers.h``):

- the signature must match the key (checked first, so a forged frame changes no state);
- a stream is one (link id, system id, component id) of a sender; its timestamps must
  increase: a frame whose timestamp is not above the last accepted one of its stream is a
  replay and is refused;
- a new stream is accepted only if its timestamp is at most 60 s behind the vehicle's own
  signing timestamp, and only while fewer than 16 streams are known
  (``MAVLINK_MAX_SIGNING_STREAMS``);
- the vehicle's timestamp is the max of its clock and every accepted timestamp; the streams are
  shared by all the vehicle's links (PX4: "so that a signed message cannot be replayed on
  another link"; ArduPilot: one shared ``signing_streams``).

An unsigned or badly signed frame is refused unless its message is on the flavour's
accept-unsigned list (:data:`ACCEPT_UNSIGNED`), as each autopilot's ``accept_unsigned``
callback decides:

- PX4 (``mavlink_sign_control.cpp``, the signing of PX4 main since 2026; the older
  ``MAV_SIGN_CFG`` parameter is gone): HEARTBEAT and RADIO_STATUS on every link; ADSB_VEHICLE
  and COLLISION only on a link configured for a traffic receiver (the emulator has none);
- ArduPilot (``GCS_Signing.cpp``): RADIO_STATUS and RADIO; every message on channel 0 (USB),
  which the emulator does not have: no emulated link is treated as that secure channel.
"""

from __future__ import annotations

import hashlib
import string
from collections import Counter
from pathlib import Path

KEY_BYTES = 32
SIGNATURE_BYTES = 13  # link id (1) + timestamp (6) + signature (6)
IFLAG_SIGNED = 0x01
EPOCH_2015_UNIX_S = 1420070400  # 2015-01-01 00:00:00 UTC, the signing timestamp's epoch
TICKS_PER_S = 100_000  # the signing timestamp counts 10 us
NEW_STREAM_MAX_AGE = 6_000_000  # 60 s in 10 us: how far behind a new stream may start
MAX_STREAMS = 16  # MAVLINK_MAX_SIGNING_STREAMS

# message ids accepted unsigned (or badly signed) while signing is on, per flavour
MSG_HEARTBEAT, MSG_RADIO_STATUS, MSG_RADIO = 0, 109, 166
MSG_SETUP_SIGNING = 256
ACCEPT_UNSIGNED: dict[str, frozenset[int]] = {
    "px4": frozenset({MSG_HEARTBEAT, MSG_RADIO_STATUS}),
    "ardupilot": frozenset({MSG_RADIO_STATUS, MSG_RADIO}),
}

REFUSALS = ("unsigned", "bad_signature", "replay", "stale_stream", "too_many_streams")
"""Why a frame is refused; counted as ``signing_refused:<reason>`` by the endpoint."""


def parse_key(data: bytes, source: str = "key") -> bytes:
    """The 32-byte secret key in ``data``: 32 raw bytes, or 64 hex digits (surrounding
    whitespace ignored). ValueError naming ``source`` and the fix otherwise; an all-zero key
    (which means "signing off" in SETUP_SIGNING) is refused too."""
    text = data.strip()
    if len(data) == KEY_BYTES:
        key = bytes(data)
    elif len(text) == 2 * KEY_BYTES and all(chr(c) in string.hexdigits for c in text):
        key = bytes.fromhex(text.decode("ascii"))
    else:
        raise ValueError(f"{source}: expected 32 raw bytes or 64 hex digits, got {len(data)} "
                         "bytes; make one with: python3 -c \"import secrets; "
                         "print(secrets.token_hex(32))\" > FILE")
    if not any(key):
        raise ValueError(f"{source}: the all-zero key means signing off; use a random key")
    return key


def load_key(path: str | Path) -> bytes:
    """:func:`parse_key` of the file ``path`` (OSError if it cannot be read)."""
    return parse_key(Path(path).read_bytes(), str(path))


def timestamp_at(unix_s: float) -> int:
    """The signing timestamp [10 us since 2015-01-01 UTC] of the Unix time ``unix_s`` [s]."""
    return max(0, int((unix_s - EPOCH_2015_UNIX_S) * TICKS_PER_S))


class Signing:
    """The signing state of one vehicle: key, own timestamp, the senders' streams, the
    accept-unsigned list; :meth:`check` decides on each incoming frame.

    ``wall_at_zero_s``: the Unix time [s] at the endpoint's time 0 (the caller's clock; 0 =
    none: the timestamp then starts at 0 and only grows with what the vehicle accepts)."""

    def __init__(self, key: bytes, accept_unsigned: frozenset[int],
                 wall_at_zero_s: float = 0.0) -> None:
        if len(key) != KEY_BYTES:
            raise ValueError(f"signing key must be {KEY_BYTES} bytes, got {len(key)}")
        self.key = bytes(key)
        self.accept_unsigned = accept_unsigned
        self.wall_at_zero_s = wall_at_zero_s
        self.timestamp = timestamp_at(wall_at_zero_s) if wall_at_zero_s else 0
        self.streams: dict[tuple[int, int, int], int] = {}
        self.refused: Counter[str] = Counter()
        self.accepted_unsigned = 0  # unsigned frames let through by the accept list

    def advance(self, now_s: float) -> int:
        """Move the own timestamp up to the clock at endpoint time ``now_s`` [s]; returns it."""
        if self.wall_at_zero_s:
            t = timestamp_at(self.wall_at_zero_s + now_s)
            if t > self.timestamp:
                self.timestamp = t
        return self.timestamp

    def check(self, frame: bytes | bytearray, msgid: int) -> str | None:
        """None if the whole MAVLink ``frame`` (header to signature) of message ``msgid`` is
        accepted, else the reason it is refused (one of :data:`REFUSALS`, also counted in
        :attr:`refused`). Only an accepted signature updates the streams and the timestamp."""
        reason = self._verify(frame)
        if reason is None:
            return None
        if msgid in self.accept_unsigned:
            self.accepted_unsigned += 1
            return None
        self.refused[reason] += 1
        return reason

    def _verify(self, frame: bytes | bytearray) -> str | None:
        if len(frame) < 12 + SIGNATURE_BYTES or frame[0] != 0xFD or not frame[2] & IFLAG_SIGNED:
            return "unsigned"
        sig = frame[-6:]
        if hashlib.sha256(self.key + bytes(frame[:-6])).digest()[:6] != sig:
            return "bad_signature"
        link_id = frame[-13]
        tstamp = int.from_bytes(frame[-12:-6], "little")
        key = (link_id, frame[5], frame[6])  # link id, source system, source component
        last = self.streams.get(key)
        if last is None:
            if len(self.streams) >= MAX_STREAMS:
                return "too_many_streams"
            if tstamp + NEW_STREAM_MAX_AGE < self.timestamp:
                return "stale_stream"
        elif tstamp <= last:
            return "replay"
        self.streams[key] = tstamp
        if tstamp > self.timestamp:
            self.timestamp = tstamp
        return None
