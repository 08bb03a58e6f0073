"""Transports of the emulator's MAVLink endpoint: they move bytes between the wire and the
sans-I/O :class:`sim_bridge.endpoint.Endpoint`, and nothing else.

A transport serves one :class:`sim_bridge.endpoint.Link` of an endpoint. When its file
descriptor is readable the driver loop calls :meth:`Transport.receive`, which reads what is
pending (non-blocking, bounded) and hands each datagram or chunk to
:meth:`Endpoint.receive` with the sender's peer key and the time; after every receive and
every tick the driver calls :meth:`Transport.flush`, which writes the link's queued frames.

- :class:`UdpTransport`: a bound non-blocking UDP socket on 127.0.0.1; peers are
  ``(host, port)`` addresses (the link's configured target plus everyone who sent to it).
- :class:`SerialTransport`: a serial device (a tty or a pty) opened with pyserial, raw, at a
  baud rate; one peer, the device. Reads are stream chunks (a frame may span reads). Writes
  that the device cannot take at once wait in a bounded backlog; whole frames beyond it are
  dropped, as a saturated radio drops them. A device that hangs up is closed
  (:attr:`SerialTransport.closed`) and the driver stops waiting on it.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator
from typing import Any, Protocol, runtime_checkable

from sim_bridge.endpoint import HOST, Endpoint, Link, LinkSpec
from sim_bridge.ports import api_bind_port as _api_bind
from sim_bridge.ports import gcs_bind_port as _gcs_bind

SERIAL_DEFAULT_BAUD = 57600
SERIAL_BACKLOG_BYTES = 4096  # what the serial transport holds beyond the device's buffer
MAX_READS = 256  # reads per receive call (bounded work per readable event)


@runtime_checkable
class Transport(Protocol):
    """Moves bytes between one link of an endpoint and the wire (see the module docstring)."""

    link: Link

    @property
    def closed(self) -> bool:
        """True once the transport is closed (the driver stops waiting on it)."""
        ...

    def fileno(self) -> int:
        """The file descriptor to wait on for reading."""
        ...

    def receive(self, endpoint: Endpoint, now_s: float) -> int:
        """Read what is pending and hand it to ``endpoint`` at ``now_s`` [s]; returns reads."""
        ...

    def flush(self) -> None:
        """Write the link's queued frames (never blocks)."""
        ...

    def close(self) -> None:
        """Release the descriptor (idempotent)."""
        ...


class UdpTransport:
    """One UDP link: a non-blocking socket bound to ``host:bind_port`` (OSError if taken)."""

    def __init__(self, link: Link, bind_port: int, host: str = HOST) -> None:
        self.link = link
        self.bind_port = bind_port
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, bind_port))
        except OSError:
            self.sock.close()
            raise
        self.sock.setblocking(False)
        self.send_errors = 0
        self._closed = False

    @property
    def closed(self) -> bool:
        """True once :meth:`close` ran."""
        return self._closed

    def fileno(self) -> int:
        """The socket's descriptor."""
        return self.sock.fileno()

    def datagrams(self, endpoint: Endpoint) -> Iterator[tuple[bytes, Any]]:
        """The pending datagrams (at most MAX_READS) with their senders; a socket error is
        counted in ``endpoint.counters["recv_errors"]`` and ends the read."""
        sock = self.sock
        for _ in range(MAX_READS):
            try:
                yield sock.recvfrom(4096)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                endpoint.counters["recv_errors"] += 1
                return

    def receive(self, endpoint: Endpoint, now_s: float) -> int:
        """Read every pending datagram (at most MAX_READS) into ``endpoint``; returns them."""
        link, n = self.link, 0
        for data, addr in self.datagrams(endpoint):
            n += 1
            endpoint.receive(link, data, addr, now_s)
        return n

    def flush(self) -> None:
        """Send each queued frame to each of its peers (a failed send is counted)."""
        if not self.link.outbox:
            return
        sock = self.sock
        for buf, peers in self.link.take_outgoing():
            for addr in peers:
                try:
                    sock.sendto(buf, addr)
                except OSError:
                    self.send_errors += 1

    def close(self) -> None:
        """Close the socket (idempotent)."""
        self._closed = True
        self.sock.close()


def open_udp(endpoint: Endpoint, instance: int, api_bind_port: int | None = None,
             gcs_bind_port: int | None = None) -> list[UdpTransport]:
    """Bind the "api" and "gcs" links of ``endpoint`` (those it has) at PX4 SITL's ports for
    ``instance``: 127.0.0.1:14580+instance (16500+instance from 40 on,
    :func:`sim_bridge.ports.api_ports`) and 18570+instance, or the given ports. Raises
    OSError (closing what it bound) if a port is taken."""
    ports = {"api": _api_bind(instance) if api_bind_port is None else api_bind_port,
             "gcs": _gcs_bind(instance) if gcs_bind_port is None else gcs_bind_port}
    made: list[UdpTransport] = []
    try:
        for lk in endpoint.links:
            if lk.name in ports and not lk.stream:
                made.append(UdpTransport(lk, ports[lk.name]))
    except OSError:
        for t in made:
            t.close()
        raise
    return made


def parse_serial_url(text: str) -> tuple[str, int]:
    """``serial:///dev/ttyUSB0:57600`` (MAVSDK's form), ``/dev/ttyUSB0:57600`` or
    ``/dev/ttyUSB0`` -> (device path, baud); ValueError with the reason if invalid."""
    rest = text[len("serial://"):] if text.startswith("serial://") else text
    path, baud = rest, SERIAL_DEFAULT_BAUD
    head, sep, tail = rest.rpartition(":")
    if sep and tail.isdigit():
        path, baud = head, int(tail)
    elif sep and "/" not in tail:
        raise ValueError(f"{text!r}: baud rate {tail!r} is not an integer")
    if not path.startswith("/"):
        raise ValueError(f"{text!r}: expected an absolute device path, e.g. "
                         "serial:///dev/ttyUSB0:57600")
    if not 50 <= baud <= 4_000_000:
        raise ValueError(f"{text!r}: baud rate {baud} out of range [50, 4000000]")
    return path, baud


def serial_link(path: str) -> LinkSpec:
    """The endpoint's link for a serial device ``path``: a byte stream called "serial" with
    the API link's (onboard) stream rates, sending to the device from the start."""
    return LinkSpec("serial", peer=path, profile="api", stream=True)


class SerialTransport:
    """One serial link over the device ``path`` at ``baud`` (8N1, raw, no flow control).

    Raises OSError (with ``filename`` = ``path``) when the device cannot be opened."""

    def __init__(self, link: Link, path: str, baud: int = SERIAL_DEFAULT_BAUD) -> None:
        import serial  # pyserial, only needed for a serial link

        self.link = link
        self.path = path
        self.baud = baud
        try:
            self.port = serial.Serial(path, baud, timeout=0, write_timeout=0)
        except serial.SerialException as exc:
            err = exc.__context__ if isinstance(exc.__context__, OSError) else None
            raise OSError(getattr(err, "errno", None) or 0,
                          getattr(err, "strerror", None) or str(exc), path) from None
        self._fd = self.port.fileno()
        self._backlog = bytearray()
        self.dropped = 0  # frames dropped because the backlog was full
        self.send_errors = 0
        self._closed = False

    @property
    def closed(self) -> bool:
        """True once closed (by :meth:`close` or because the device hung up)."""
        return self._closed

    def fileno(self) -> int:
        """The device's descriptor (the one it had, once closed)."""
        return self._fd

    def receive(self, endpoint: Endpoint, now_s: float) -> int:
        """Read what the device holds (at most MAX_READS chunks) into ``endpoint``; returns the
        chunks. Call it when the descriptor is readable: a device that is readable but gives
        nothing (a raw tty reads empty when idle) or fails (EIO) has hung up and is closed."""
        fd, link, n = self._fd, self.link, 0
        while n < MAX_READS:
            try:
                data = os.read(fd, 4096)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                endpoint.counters["recv_errors"] += 1
                self.close()
                break
            if not data:  # idle; on the first read after "readable": the device is gone
                if n == 0:
                    self.close()
                break
            n += 1
            endpoint.receive(link, data, None, now_s)
        return n

    def flush(self) -> None:
        """Append the queued frames to the backlog (whole frames; those that do not fit are
        dropped) and write as much of it as the device takes now."""
        if self._closed:
            self.link.take_outgoing()
            return
        if self.link.outbox:
            backlog = self._backlog
            for buf, _ in self.link.take_outgoing():
                if len(backlog) + len(buf) <= SERIAL_BACKLOG_BYTES:
                    backlog += buf
                else:
                    self.dropped += 1
        if not self._backlog:
            return
        try:
            k = os.write(self._fd, self._backlog)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self.send_errors += 1
            self._backlog.clear()
            return
        del self._backlog[:k]

    def close(self) -> None:
        """Close the device (idempotent)."""
        if not self._closed:
            self._closed = True
            self.port.close()
