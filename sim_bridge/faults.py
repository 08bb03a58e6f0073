"""Injected link and telemetry faults of an emulated vehicle (for fault campaigns and tests).

A flaky radio or a broken sensor, seen from the companion: a :class:`FaultyTransport` wraps the
vehicle's API UDP transport (the companion's link; the GCS link and the sans-I/O endpoint core
are untouched) and, once its fault is active,

- drops each datagram, in either direction, with probability ``link_loss`` (independently);
- delays each datagram, in either direction, by ``link_delay_s`` (a FIFO: order is kept);
- rewrites the telemetry it sends (``telemetry``): ``nan`` puts NaN in LOCAL_POSITION_NED's
  position and velocity; ``zero`` sends LOCAL_POSITION_NED all zeros and GLOBAL_POSITION_INT
  with latitude = longitude = 0 (null island), altitude 0 and zero velocity. Only unsigned
  frames are rewritten (a signed frame would fail its signature: it is sent as is). The
  telemetry fault lasts ``telemetry_for_s`` seconds (a burst), the link fault to the end.

When a fault starts: ``at_s`` seconds of wall time after the vehicle started, or (``at_s`` None
with ``on_signal``) when the process receives SIGUSR1 (:func:`install_sigusr1`): a campaign
harness sends it at the moment it draws. The CLI options are ``--link-loss P``,
``--link-delay-ms D``, ``--link-fault-at WHEN`` and ``--telemetry-fault KIND@WHEN[+DUR]``, WHEN
being seconds or ``usr1`` (:func:`parse_fault_options`).
"""

from __future__ import annotations

import math
import random
import signal
import struct
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.endpoint import Endpoint
from sim_bridge.transport import UdpTransport

LOCAL_POSITION_NED = 32
GLOBAL_POSITION_INT = 33
_LPN = struct.Struct("<Iffffff")  # time_boot_ms, x, y, z, vx, vy, vz (28 bytes)
_GPI = struct.Struct("<IiiiihhhH")  # time_boot_ms, lat, lon, alt, rel_alt, vx, vy, vz, hdg (28)
_CRC_EXTRA = {
    LOCAL_POSITION_NED: mavlink.MAVLink_local_position_ned_message.crc_extra,
    GLOBAL_POSITION_INT: mavlink.MAVLink_global_position_int_message.crc_extra,
}
TELEMETRY_KINDS = ("nan", "zero")
DEFAULT_TELEMETRY_FOR_S = 1.0
MAX_DELAYED = 20000  # datagrams held per direction (bounded memory)

_sigusr1_t: float | None = None  # monotonic time of the first SIGUSR1


def _on_sigusr1(_signum: int, _frame: object) -> None:
    global _sigusr1_t
    if _sigusr1_t is None:
        _sigusr1_t = time.monotonic()


def install_sigusr1() -> None:
    """Make SIGUSR1 start every fault whose start is ``usr1`` (first signal counts)."""
    signal.signal(signal.SIGUSR1, _on_sigusr1)


@dataclass(frozen=True)
class FaultSpec:
    """The faults of one vehicle's API link (see the module docstring). Times in s."""

    link_loss: float = 0.0  # probability 0..1 per datagram and direction
    link_delay_s: float = 0.0
    link_at_s: float | None = 0.0  # None: on SIGUSR1
    telemetry: str | None = None  # "nan" | "zero" | None
    telemetry_at_s: float | None = 0.0  # None: on SIGUSR1
    telemetry_for_s: float = DEFAULT_TELEMETRY_FOR_S

    @property
    def any(self) -> bool:
        """True when some fault is configured."""
        return self.link_loss > 0.0 or self.link_delay_s > 0.0 or self.telemetry is not None

    @property
    def uses_signal(self) -> bool:
        """True when a fault starts on SIGUSR1."""
        link = (self.link_loss > 0.0 or self.link_delay_s > 0.0) and self.link_at_s is None
        return link or (self.telemetry is not None and self.telemetry_at_s is None)


def _parse_when(text: str, option: str) -> float | None:
    if text == "usr1":
        return None
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"{option}: start {text!r} is neither seconds nor usr1") from None
    if not (math.isfinite(v) and 0.0 <= v <= 86400.0):
        raise ValueError(f"{option}: start {text!r} must be 0..86400 s")
    return v


def parse_fault_options(link_loss: str | None, link_delay_ms: str | None,
                        link_fault_at: str | None, telemetry_fault: str | None) -> FaultSpec:
    """The CLI strings -> a :class:`FaultSpec`; ValueError naming the option on bad input.

    ``link_loss``: probability 0..1; ``link_delay_ms``: 0..5000 ms; ``link_fault_at``: seconds
    after start or ``usr1`` (default 0); ``telemetry_fault``: ``KIND@WHEN[+DUR]`` (KIND nan or
    zero, WHEN seconds or usr1, DUR seconds, default 1)."""
    loss = 0.0
    if link_loss is not None:
        try:
            loss = float(link_loss)
        except ValueError:
            raise ValueError(f"--link-loss: {link_loss!r} is not a number") from None
        if not 0.0 <= loss <= 1.0:
            raise ValueError(f"--link-loss: {link_loss!r} must be a probability 0..1")
    delay = 0.0
    if link_delay_ms is not None:
        try:
            delay = float(link_delay_ms) / 1000.0
        except ValueError:
            raise ValueError(f"--link-delay-ms: {link_delay_ms!r} is not a number") from None
        if not 0.0 <= delay <= 5.0:
            raise ValueError(f"--link-delay-ms: {link_delay_ms!r} must be 0..5000 ms")
    link_at = _parse_when(link_fault_at or "0", "--link-fault-at")
    kind, t_at, t_for = None, 0.0, DEFAULT_TELEMETRY_FOR_S
    if telemetry_fault is not None:
        kind, sep, rest = telemetry_fault.partition("@")
        if kind not in TELEMETRY_KINDS:
            raise ValueError(f"--telemetry-fault: kind {kind!r} unknown; use nan or zero, e.g. "
                             "nan@usr1 or zero@20+2")
        when, plus, dur = (rest or "0").partition("+")
        t_at = _parse_when(when, "--telemetry-fault")
        if plus:
            try:
                t_for = float(dur)
            except ValueError:
                raise ValueError(f"--telemetry-fault: duration {dur!r} is not a number") from None
            if not (math.isfinite(t_for) and 0.0 < t_for <= 86400.0):
                raise ValueError(f"--telemetry-fault: duration {dur!r} must be > 0 s")
    return FaultSpec(loss, delay, link_at, kind, t_at, t_for)


def _start_t(at_s: float | None, t0: float) -> float | None:
    """Monotonic start time of a fault (None: not started yet)."""
    if at_s is None:
        return _sigusr1_t
    return t0 + at_s


def rewrite_telemetry(buf: bytes, kind: str) -> bytes:
    """``buf`` (one MAVLink 1 or unsigned MAVLink 2 frame) with LOCAL_POSITION_NED /
    GLOBAL_POSITION_INT corrupted as ``kind`` ("nan" or "zero") says, CRC recomputed; any other
    frame is returned unchanged."""
    if len(buf) < 8:
        return buf
    if buf[0] == 0xFD:
        if buf[2] & 0x01:  # signed: leave it
            return buf
        hdr, msgid = 10, buf[7] | (buf[8] << 8) | (buf[9] << 16)
    elif buf[0] == 0xFE:
        hdr, msgid = 6, buf[5]
    else:
        return buf
    if msgid not in _CRC_EXTRA:
        return buf
    n = buf[1]
    payload = bytes(buf[hdr:hdr + n]).ljust(28, b"\0")  # MAVLink 2 trims trailing zeros
    if msgid == LOCAL_POSITION_NED:
        t_ms = _LPN.unpack(payload)[0]
        v = math.nan if kind == "nan" else 0.0
        new = _LPN.pack(t_ms, v, v, v, v, v, v)
    else:
        if kind != "zero":
            return buf
        f = _GPI.unpack(payload)
        new = _GPI.pack(f[0], 0, 0, 0, 0, 0, 0, 0, f[8])
    head = bytearray(buf[:hdr])
    head[1] = len(new)
    crc = mavlink.x25crc(bytes(head[1:]) + new)
    crc.accumulate(struct.pack("B", _CRC_EXTRA[msgid]))
    return bytes(head) + new + struct.pack("<H", crc.crc)


class FaultyTransport:
    """A :class:`~sim_bridge.transport.UdpTransport` with the faults of ``spec`` (module
    docstring). ``clock``: the vehicle clock [s] handed to the endpoint for delayed input."""

    def __init__(self, inner: UdpTransport, endpoint: Endpoint, spec: FaultSpec,
                 clock: Callable[[], float], seed: int = 0) -> None:
        self.inner = inner
        self.link = inner.link
        self.endpoint = endpoint
        self.spec = spec
        self.clock = clock
        self.t0 = time.monotonic()
        self.rng = random.Random(seed)
        self.rx_delayed: deque[tuple[float, bytes, tuple]] = deque()
        self.tx_delayed: deque[tuple[float, bytes, tuple]] = deque()
        self.counters = {"rx_dropped": 0, "tx_dropped": 0, "rx_delayed": 0, "tx_delayed": 0,
                         "telemetry_rewritten": 0, "delay_overflow": 0}

    @property
    def closed(self) -> bool:
        """True once closed."""
        return self.inner.closed

    @property
    def sock(self):  # noqa: ANN201 - the inner socket (tests, introspection)
        return self.inner.sock

    def fileno(self) -> int:
        """The inner socket's descriptor."""
        return self.inner.fileno()

    def _link_fault(self, now: float) -> bool:
        s = self.spec
        if s.link_loss <= 0.0 and s.link_delay_s <= 0.0:
            return False
        t = _start_t(s.link_at_s, self.t0)
        return t is not None and now >= t

    def _telemetry_fault(self, now: float) -> bool:
        s = self.spec
        if s.telemetry is None:
            return False
        t = _start_t(s.telemetry_at_s, self.t0)
        return t is not None and t <= now < t + s.telemetry_for_s

    def _lost(self, key: str) -> bool:
        if self.spec.link_loss > 0.0 and self.rng.random() < self.spec.link_loss:
            self.counters[key] += 1
            return True
        return False

    def receive(self, endpoint: Endpoint, now_s: float) -> int:
        """Read the pending datagrams; drop, delay or hand them to ``endpoint``."""
        link, n = self.link, 0
        now = time.monotonic()
        faulty = self._link_fault(now)
        for data, addr in self.inner.datagrams(endpoint):
            n += 1
            if faulty and self._lost("rx_dropped"):
                continue
            if faulty and self.spec.link_delay_s > 0.0:
                if len(self.rx_delayed) >= MAX_DELAYED:
                    self.counters["delay_overflow"] += 1
                    continue
                self.rx_delayed.append((now + self.spec.link_delay_s, data, addr))
                self.counters["rx_delayed"] += 1
                continue
            endpoint.receive(link, data, addr, now_s)
        return n

    def flush(self) -> None:
        """Deliver the delayed input that is due, then send the queued frames (rewritten,
        dropped or delayed while a fault is active) and the delayed output that is due."""
        now = time.monotonic()
        rx = self.rx_delayed
        while rx and rx[0][0] <= now:
            _, data, addr = rx.popleft()
            self.endpoint.receive(self.link, data, addr, self.clock())
        faulty = self._link_fault(now)
        telem = self._telemetry_fault(now)
        tx = self.tx_delayed
        sock = self.inner.sock
        if self.link.outbox:
            for buf, peers in self.link.take_outgoing():
                if telem:
                    new = rewrite_telemetry(buf, self.spec.telemetry or "")
                    if new is not buf:
                        self.counters["telemetry_rewritten"] += 1
                    buf = new
                if faulty and self._lost("tx_dropped"):
                    continue
                if faulty and self.spec.link_delay_s > 0.0:
                    if len(tx) >= MAX_DELAYED:
                        self.counters["delay_overflow"] += 1
                        continue
                    tx.append((now + self.spec.link_delay_s, buf, peers))
                    self.counters["tx_delayed"] += 1
                    continue
                self._send(sock, buf, peers)
        while tx and tx[0][0] <= now:
            _, buf, peers = tx.popleft()
            self._send(sock, buf, peers)

    def _send(self, sock, buf: bytes, peers: tuple) -> None:  # noqa: ANN001
        for addr in peers:
            try:
                sock.sendto(buf, addr)
            except OSError:
                self.inner.send_errors += 1

    def close(self) -> None:
        """Close the inner transport (idempotent)."""
        self.inner.close()
