"""Vehicle link figures against one real ``sim-bridge vehicle`` process (loopback).

Measures: connect time (link created -> autopilot HEARTBEAT seen), time to healthy, the time
each ``set_acceleration_enu`` call takes, and the setpoint rate that reaches the wire when the
caller asks for ``--rate`` Hz. The wire is observed by a counting UDP relay between the vehicle
and the link (vehicle instance 27 sends to 14567 = the relay; the link listens on 14566), which
parses every datagram the link sends with pymavlink and counts SET_POSITION_TARGET_LOCAL_NED
(type mask 3135 = accel-only) per second.

Command: ``python benchmarks/bench_vehicle_link.py [--rate 50] [--duration 10] [--autopilot px4]``
"""

from __future__ import annotations

import argparse
import asyncio
import os
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.vehicle import open_link  # noqa: E402
from companion.vehicle.frames import Origin  # noqa: E402

INSTANCE = 27
VEHICLE_PORT = 14580 + INSTANCE  # the vehicle binds this
RELAY_PORT = 14540 + INSTANCE  # the vehicle sends here
LINK_PORT = 14566  # the link listens here


class CountingRelay(threading.Thread):
    """Forward vehicle <-> link datagrams; record receive times of the link's setpoints."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", RELAY_PORT))
        self.sock.settimeout(0.1)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.accel_times: list[float] = []
        self.other_setpoints = 0
        self.stop = threading.Event()

    def run(self) -> None:
        vehicle = ("127.0.0.1", VEHICLE_PORT)
        link = ("127.0.0.1", LINK_PORT)
        while not self.stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            if addr[1] == VEHICLE_PORT:
                self.sock.sendto(data, link)
                continue
            self.sock.sendto(data, vehicle)
            t = time.monotonic()
            for msg in self.parser.parse_buffer(data) or []:
                if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                    if msg.type_mask == 3135 and msg.coordinate_frame == 1:
                        self.accel_times.append(t)
                    else:
                        self.other_setpoints += 1


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


async def measure(rate_hz: float, duration_s: float, autopilot: str) -> None:
    relay = CountingRelay()
    relay.start()
    vehicle = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge", "vehicle", "--instance", str(INSTANCE),
         "--gcs-port", "0", "--autopilot", autopilot],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    link = open_link(f"udpin://127.0.0.1:{LINK_PORT}", Origin(47.397742, 8.545594, 488.0))
    try:
        await asyncio.sleep(1.5)  # the vehicle is up and heart-beating, as in the field
        t0 = time.monotonic()
        await link.connect(20.0)
        t_conn = time.monotonic() - t0
        await link.wait_healthy(20.0)
        t_healthy = time.monotonic() - t0
        await link.arm()
        await link.takeoff(3.0)
        while link.telemetry().pos_enu_m[2] < 2.5:
            await asyncio.sleep(0.05)
        await link.start_offboard()
        call_us: list[float] = []
        relay.accel_times.clear()
        period = 1.0 / rate_hz
        t_start = time.monotonic()
        next_t = t_start
        n = 0
        while next_t < t_start + duration_s:
            c0 = time.perf_counter()
            await link.set_acceleration_enu([0.0, 0.0, 0.0])
            call_us.append((time.perf_counter() - c0) * 1e6)
            n += 1
            next_t += period
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))
        t_stop = time.monotonic()
        await asyncio.sleep(0.2)
        wire = [t for t in relay.accel_times if t_start <= t <= t_stop]
        gaps = [1e3 * (b - a) for a, b in zip(wire, wire[1:], strict=False)]
        print(f"autopilot {autopilot}: connect {t_conn:.2f} s (vehicle already running), "
              f"healthy {t_healthy:.2f} s after connect() was called")  # fmt: skip
        print(f"requested {rate_hz:.0f} Hz for {duration_s:.0f} s: {n} calls "
              f"({n / (t_stop - t_start):.1f}/s); on the wire {len(wire)} accel setpoints "
              f"({len(wire) / (t_stop - t_start):.1f}/s, mask 3135, LOCAL_NED)")  # fmt: skip
        print(f"set_acceleration_enu call p50 {statistics.median(call_us):.0f} us, "
              f"p99 {pct(call_us, 0.99):.0f} us; wire gap p50 {statistics.median(gaps):.1f} ms, "
              f"p99 {pct(gaps, 0.99):.1f} ms, max {max(gaps):.1f} ms")  # fmt: skip
        await link.land()
        await link.wait_landed_disarmed(60.0)
    finally:
        await link.close()
        vehicle.terminate()
        vehicle.wait(5.0)
        relay.stop.set()
        relay.join(1.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4")
    args = ap.parse_args()
    asyncio.run(asyncio.wait_for(measure(args.rate, args.duration, args.autopilot), 180.0))


if __name__ == "__main__":
    main()
