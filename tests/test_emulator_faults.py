"""Injected faults of the emulator's API link (sim_bridge.faults): loss, delay and corrupted
telemetry, seen by a real pymavlink client over real UDP (ephemeral loopback ports)."""

from __future__ import annotations

import math
import socket
import threading
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.faults import FaultSpec, FaultyTransport, parse_fault_options, rewrite_telemetry
from sim_bridge.transport import UdpTransport
from sim_bridge.vehicle import EmulatedVehicle, RealTimeLoop


def _frame(msg: mavlink.MAVLink_message, mav2: bool = True) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    return msg.pack(mav, force_mavlink1=not mav2)


def _parse(buf: bytes) -> mavlink.MAVLink_message:
    mav = mavlink.MAVLink(None)
    msgs = mav.parse_buffer(buf)
    assert msgs and len(msgs) == 1, "frame did not parse (bad CRC?)"
    return msgs[0]


@pytest.mark.parametrize("mav2", [True, False])
def test_rewrite_puts_nan_or_null_island_with_a_valid_crc(mav2: bool) -> None:
    lpn = mavlink.MAVLink_local_position_ned_message(1234, 1.0, 2.0, -3.0, 0.5, 0.0, 0.0)
    m = _parse(rewrite_telemetry(_frame(lpn, mav2), "nan"))
    assert m.time_boot_ms == 1234
    assert all(math.isnan(getattr(m, f)) for f in ("x", "y", "z", "vx", "vy", "vz"))
    m = _parse(rewrite_telemetry(_frame(lpn, mav2), "zero"))
    assert (m.x, m.y, m.z, m.vx) == (0.0, 0.0, 0.0, 0.0)
    gpi = mavlink.MAVLink_global_position_int_message(99, 473977420, 85455940, 493000, 5000,
                                                      10, 0, 0, 9000)
    m = _parse(rewrite_telemetry(_frame(gpi, mav2), "zero"))
    assert (m.lat, m.lon, m.alt, m.relative_alt, m.hdg) == (0, 0, 0, 0, 9000)
    hb = _frame(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3), mav2)
    assert rewrite_telemetry(hb, "nan") is hb  # other messages pass untouched


def test_bad_fault_options_name_the_option() -> None:
    for args, opt in [(("2", None, None, None), "--link-loss"),
                      ((None, "x", None, None), "--link-delay-ms"),
                      ((None, None, "soon", None), "--link-fault-at"),
                      ((None, None, None, "inf@3"), "--telemetry-fault"),
                      ((None, None, None, "nan@3+0"), "--telemetry-fault")]:
        with pytest.raises(ValueError, match=opt):
            parse_fault_options(*args)
    s = parse_fault_options("0.2", "200", "usr1", "zero@12.5+2")
    assert (s.link_loss, s.link_delay_s, s.link_at_s) == (0.2, 0.2, None)
    assert (s.telemetry, s.telemetry_at_s, s.telemetry_for_s) == ("zero", 12.5, 2.0)
    assert s.uses_signal


def _fly(spec: FaultSpec, seconds: float) -> tuple[list[tuple[float, mavlink.MAVLink_message]],
                                                   float | None]:
    """An in-process vehicle whose API link is a FaultyTransport on an ephemeral port, sending
    to a client on another ephemeral port; the client sends heartbeats, then COMMAND_LONG
    (REQUEST_MESSAGE) once; returns what it received and the command's round trip [s]."""
    cli = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    cli.bind(("127.0.0.1", 0))
    cli.settimeout(0.05)
    # the client's ephemeral port is the API link's target: nothing else on the host is reached
    v = EmulatedVehicle(27, udp=False, gcs_port=0, api_target_port=cli.getsockname()[1])
    inner = UdpTransport(v.endpoint.link("api"), 0)
    ft = FaultyTransport(inner, v.endpoint, spec, lambda: v.now_s, seed=3)
    v.transports = [ft]
    loop = RealTimeLoop([v])
    stop = threading.Event()
    th = threading.Thread(target=loop.run, args=(stop.is_set,), daemon=True)
    th.start()
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    target = ("127.0.0.1", inner.sock.getsockname()[1])
    got: list[tuple[float, mavlink.MAVLink_message]] = []
    t_cmd = t_ack = None
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < seconds:
            now = time.monotonic()
            if not got or (t_cmd is None and now - t0 > 1.0) or len(got) % 50 == 0:
                cli.sendto(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav), target)
            if t_cmd is None and now - t0 > 1.0:
                t_cmd = now
                cli.sendto(mavlink.MAVLink_command_long_message(
                    v.sysid, 1, 512, 0, 32, 0, 0, 0, 0, 0, 0).pack(mav), target)
            try:
                data = cli.recv(4096)
            except TimeoutError:
                continue
            for m in mav.parse_buffer(data) or []:
                got.append((time.monotonic(), m))
                if m.get_type() == "COMMAND_ACK" and t_ack is None and t_cmd is not None:
                    t_ack = time.monotonic()
    finally:
        stop.set()
        th.join(timeout=2)
        loop.close()
        cli.close()
    return got, (None if t_cmd is None or t_ack is None else t_ack - t_cmd)


def test_loss_and_delay_on_the_wire() -> None:
    clean, rtt0 = _fly(FaultSpec(), 3.0)
    lossy, _ = _fly(FaultSpec(link_loss=0.2), 3.0)
    n0 = sum(m.get_type() == "LOCAL_POSITION_NED" for _, m in clean)
    n1 = sum(m.get_type() == "LOCAL_POSITION_NED" for _, m in lossy)
    assert n0 > 80
    assert 0.65 < n1 / n0 < 0.92  # 20 % dropped (the client's heartbeats too: both ways)
    _, rtt = _fly(FaultSpec(link_delay_s=0.2), 2.5)
    assert rtt0 is not None and rtt0 < 0.1
    assert rtt is not None and 0.38 < rtt < 0.6  # 200 ms each way


def test_telemetry_burst_starts_and_ends() -> None:
    got, _ = _fly(FaultSpec(telemetry="nan", telemetry_at_s=1.0, telemetry_for_s=0.5), 2.5)
    t0 = got[0][0]
    nan_t = [t - t0 for t, m in got if m.get_type() == "LOCAL_POSITION_NED" and math.isnan(m.vx)]
    ok_after = [t - t0 for t, m in got
                if m.get_type() == "LOCAL_POSITION_NED" and not math.isnan(m.vx)]
    assert len(nan_t) >= 15  # ~0.5 s at 50 Hz
    assert max(nan_t) - min(nan_t) < 0.7
    assert max(ok_after) > max(nan_t)  # clean again afterwards
