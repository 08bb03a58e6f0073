"""The real MAVSDK link behind a lossy, injecting UDP relay in front of a real emulator.

``sim-bridge vehicle --instance 28`` (binds 14608, sends to 14568) <-> relay (this test:
14568 <-> an ephemeral port) <-> ``MavsdkLink`` on ``udpin://127.0.0.1:14569``. The relay drops
20 % of the datagrams in each direction at random and, on request, injects one
LOCAL_POSITION_NED with a NaN velocity and one GLOBAL_POSITION_INT with lat = lon = 0 (encoded
by pymavlink with the emulator's own system and component id) into the link's direction.
"""

from __future__ import annotations

import asyncio
import math
import random
import select
import socket
import subprocess
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from companion.vehicle.frames import Origin, enu_to_geodetic, geodetic_to_enu
from companion.vehicle.mavsdk_link import MavsdkLink

pytestmark = pytest.mark.slow

ORIGIN = Origin(47.397742, 8.545594, 488.0)
INSTANCE = 28
EMU_PORT, RELAY_PORT, LINK_PORT = 14580 + INSTANCE, 14540 + INSTANCE, 14569
LOSS = 0.2


class LossyRelay(threading.Thread):
    """Forwards datagrams both ways, dropping ``LOSS`` of them; sniffs the emulator's stream."""

    def __init__(self) -> None:
        super().__init__(name="lossy-relay", daemon=True)
        self.rng = random.Random(11)
        self.a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # emulator side
        self.a.bind(("127.0.0.1", RELAY_PORT))
        self.b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # link side
        self.b.bind(("127.0.0.1", 0))
        self.stop = threading.Event()
        self.inject = threading.Event()
        self.injected = threading.Event()
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.src: tuple[int, int] | None = None
        self.last_global: tuple[float, float, float] | None = None
        self.last_boot_ms = 0
        self.counts = {"up": 0, "down": 0, "dropped": 0}

    def _sniff(self, data: bytes) -> None:
        try:
            msgs = self.parser.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - a relay never dies on a frame it cannot parse
            return
        for m in msgs:
            kind = m.get_type()
            if kind == "HEARTBEAT" and m.autopilot != mavlink2.MAV_AUTOPILOT_INVALID:
                self.src = (m.get_srcSystem(), m.get_srcComponent())
            elif kind == "GLOBAL_POSITION_INT":
                self.last_global = (m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3)
                self.last_boot_ms = m.time_boot_ms
            elif kind == "LOCAL_POSITION_NED":
                self.last_boot_ms = m.time_boot_ms

    def _forged(self) -> list[bytes]:
        assert self.src is not None
        mav = mavlink2.MAVLink(None, srcSystem=self.src[0], srcComponent=self.src[1])
        t = self.last_boot_ms + 5
        bad_local = mav.local_position_ned_encode(t, 0.0, 0.0, 0.0, math.nan, 0.0, 0.0)
        null_global = mav.global_position_int_encode(t + 1, 0, 0, 0, 0, 0, 0, 0, 0)
        return [bad_local.pack(mav), null_global.pack(mav)]

    def run(self) -> None:
        emu = ("127.0.0.1", EMU_PORT)
        link = ("127.0.0.1", LINK_PORT)
        while not self.stop.is_set():
            ready, _, _ = select.select([self.a, self.b], [], [], 0.05)
            for sock in ready:
                data, _addr = sock.recvfrom(65535)
                if sock is self.a:
                    self._sniff(data)
                    self.counts["down"] += 1
                if self.rng.random() < LOSS:
                    self.counts["dropped"] += 1
                    continue
                if sock is self.a:
                    self.b.sendto(data, link)
                else:
                    self.counts["up"] += 1
                    self.a.sendto(data, emu)
            if self.inject.is_set() and not self.injected.is_set() and self.src is not None:
                for frame in self._forged():
                    self.b.sendto(frame, link)
                self.injected.set()
        self.a.close()
        self.b.close()


def test_20_percent_loss_no_link_lost_and_bad_samples_rejected(spawn) -> None:
    lat, lon, alt = enu_to_geodetic(np.zeros(3), ORIGIN)
    emu = spawn("sim-bridge", "vehicle", "--instance", str(INSTANCE), "--gcs-port", "0",
                "--autopilot", "px4", "--home", f"{lat:.9f},{lon:.9f},{alt:.3f}",
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    relay = LossyRelay()
    relay.start()

    async def scenario() -> None:
        # the 1 s bound from the start (as in offboard), not the 3 s preflight one
        link = MavsdkLink(f"udpin://127.0.0.1:{LINK_PORT}", ORIGIN, preflight_link_timeout_s=1.0)
        try:
            await link.connect(20.0)
            await link.wait_healthy(20.0)
            faults: list[str] = []
            events: list[str] = []

            async def watch(seconds: float) -> None:
                t_end = time.monotonic() + seconds
                while time.monotonic() < t_end:
                    f = link.fault()
                    if f:
                        faults.append(f)
                    events.extend(link.events())
                    tel = link.telemetry()
                    assert tel is not None and np.all(np.isfinite(tel.pos_enu_m)), tel
                    await asyncio.sleep(0.02)

            await watch(10.0)
            rejected_before = link.counters["telemetry_rejected"]
            relay.inject.set()
            assert await asyncio.to_thread(relay.injected.wait, 5.0)
            await watch(10.0)
            assert emu.poll() is None, "the emulator died"
            assert relay.counts["dropped"] > 0.15 * (relay.counts["up"] + relay.counts["down"])
            assert not faults, faults[:3]
            assert not [e for e in events if e.startswith("link_lost")], events
            assert link.counters["telemetry_rejected"] - rejected_before == 2, link.counters
            assert link.counters["rejected_nonfinite"] == 1
            assert link.counters["rejected_null_island"] == 1
            assert sum(e.startswith("telemetry_rejected") for e in events) == 1, events
            tel = link.telemetry()
            assert relay.last_global is not None
            truth = geodetic_to_enu(*relay.last_global, ORIGIN)
            assert np.all(np.isfinite(tel.pos_enu_m)) and np.all(np.isfinite(tel.vel_enu_mps))
            assert float(np.linalg.norm(tel.pos_enu_m - truth)) < 0.5, (tel.pos_enu_m, truth)
        finally:
            await link.close()

    try:
        asyncio.run(asyncio.wait_for(scenario(), 90.0))
    finally:
        relay.stop.set()
        relay.join(2.0)
