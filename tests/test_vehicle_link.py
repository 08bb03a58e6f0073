"""The vehicle link against real ``sim-bridge vehicle`` processes over real UDP (MAVSDK 4.1).

Instances 20-27 only (the vehicle-link test range), GCS link disabled. Every wait is bounded.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Awaitable, Callable

import numpy as np
import pytest

from companion.vehicle import LinkError, LinkLost, OffboardLost, open_link
from companion.vehicle.frames import Origin, enu_to_geodetic
from tests.conftest import REPO_ROOT, cli_env

pytestmark = pytest.mark.slow

ORIGIN = Origin(47.397742, 8.545594, 488.0)


def url(instance: int) -> str:
    return f"udpin://127.0.0.1:{14540 + instance}"


def home_arg(p_enu: tuple[float, float, float]) -> str:
    lat, lon, alt = enu_to_geodetic(np.asarray(p_enu, dtype=float), ORIGIN)
    return f"{lat:.9f},{lon:.9f},{alt:.3f}"


def start_vehicle(spawn, instance: int, home_enu=(0.0, 0.0, 0.0), autopilot: str = "px4"):
    return spawn(
        "sim-bridge",
        "vehicle",
        "--instance",
        str(instance),
        "--gcs-port",
        "0",
        "--autopilot",
        autopilot,
        "--home",
        home_arg(home_enu),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


async def until(cond: Callable[[], bool], timeout_s: float, what: str) -> float:
    """Poll ``cond`` every 20 ms; return the time it took, fail the test after ``timeout_s``."""
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout_s:
            pytest.fail(f"{what}: not within {timeout_s} s")
        await asyncio.sleep(0.02)
    return time.monotonic() - t0


async def stream(link, a_enu, duration_s: float, rate_hz: float = 50.0) -> None:
    """Send a constant ENU acceleration at ``rate_hz`` for ``duration_s``."""
    t_end = time.monotonic() + duration_s
    while time.monotonic() < t_end:
        await link.set_acceleration_enu(a_enu)
        await asyncio.sleep(1.0 / rate_hz)


def run(coro_fn: Callable[[], Awaitable[None]], timeout_s: float) -> None:
    asyncio.run(asyncio.wait_for(coro_fn(), timeout_s))


def pos(link) -> np.ndarray:
    return link.telemetry().pos_enu_m.copy()


@pytest.mark.timeout(120)
@pytest.mark.parametrize(("instance", "autopilot"), [(20, "px4"), (21, "ardupilot")])
def test_full_flight_in_mission_enu(spawn, instance: int, autopilot: str) -> None:
    """Connect, healthy, home at a known ENU offset, arm, takeoff, offboard accel moves the
    vehicle the way the ENU command says, land, disarmed."""
    home = (12.0, -7.0, 0.0)
    start_vehicle(spawn, instance, home, autopilot)

    async def flight() -> None:
        link = open_link(url(instance), ORIGIN)  # autopilot="auto": from the HEARTBEAT
        try:
            await link.connect(timeout_s=15.0)
            assert link.autopilot == autopilot
            await link.wait_healthy(timeout_s=15.0)
            t = link.telemetry()
            assert t is not None and t.health_ok and t.landed and not t.armed
            assert np.allclose(t.pos_enu_m, home, atol=0.3), t.pos_enu_m
            assert np.allclose(t.geodetic[:2], enu_to_geodetic(np.array(home), ORIGIN)[:2])
            assert age_ok(t)

            await link.arm()
            assert link.telemetry().armed
            await link.takeoff(3.0)
            await until(lambda: pos(link)[2] > 2.5, 20.0, "takeoff to 3 m")
            await until(lambda: link.telemetry().in_air, 5.0, "in_air")
            await asyncio.sleep(1.0)  # settle

            await link.start_offboard()
            assert link.telemetry().offboard

            p0 = pos(link)
            await stream(link, [1.0, 0.0, 0.0], 1.5)  # east
            await stream(link, [-1.0, 0.0, 0.0], 1.5)  # brake
            d = pos(link) - p0
            assert d[0] > 0.3, f"east command moved {d}"
            assert abs(d[1]) < 0.3 * d[0] and abs(d[2]) < 0.3 * d[0], d

            p0 = pos(link)
            await stream(link, [0.0, 1.0, 0.0], 1.5)  # north
            await stream(link, [0.0, -1.0, 0.0], 1.5)
            d = pos(link) - p0
            assert d[1] > 0.3 and abs(d[0]) < 0.3 * d[1], f"north command moved {d}"

            p0 = pos(link)
            await stream(link, [0.0, 0.0, 1.0], 1.0)  # up
            await stream(link, [0.0, 0.0, -1.0], 1.0)
            d = pos(link) - p0
            assert d[2] > 0.2 and abs(d[0]) < 0.5 * d[2], f"up command moved {d}"

            # velocity telemetry is ENU too: command east, the east velocity grows
            await stream(link, [1.0, 0.0, 0.0], 1.0)
            v = link.telemetry().vel_enu_mps
            assert v[0] > 0.3 and abs(v[1]) < 0.3 * v[0], v
            # the controller stalls: the link must not let MAVSDK replay that acceleration
            speed0 = float(np.linalg.norm(v))
            await asyncio.sleep(1.5)
            assert "stale_setpoint" in link.events()
            assert float(np.linalg.norm(link.telemetry().vel_enu_mps)) < 0.7 * speed0
            await link.neutralise()  # what the agent calls when it stops commanding
            await until(lambda: np.linalg.norm(link.telemetry().vel_enu_mps) < 0.2, 10.0, "brake")

            await link.land()
            await link.wait_landed_disarmed(timeout_s=40.0)
            t = link.telemetry()
            assert t.landed and not t.armed and t.pos_enu_m[2] < 0.3
            assert link.fault() is None
        finally:
            await link.close()

    run(flight, 110.0)


def age_ok(t) -> bool:
    return 0.0 <= t.age_s(time.monotonic_ns()) < 0.5


@pytest.mark.timeout(90)
def test_offboard_taken_away_then_link_lost(spawn) -> None:
    """Two vehicles, two links in one process. An operator switches vehicle A to Hold: its
    link reports offboard_lost and refuses setpoints. Vehicle A's emulator is killed: A's link
    reports link_lost within 2.5 s; B's link stays healthy."""
    a = start_vehicle(spawn, 22, (0.0, 0.0, 0.0))
    start_vehicle(spawn, 23, (5.0, 0.0, 0.0))

    async def scenario() -> None:
        from pymavlink import mavutil

        la, lb = open_link(url(22), ORIGIN), open_link(url(23), ORIGIN, autopilot="px4")
        try:
            await asyncio.gather(la.connect(15.0), lb.connect(15.0))
            await asyncio.gather(la.wait_healthy(15.0), lb.wait_healthy(15.0))
            assert np.allclose(la.telemetry().pos_enu_m, [0, 0, 0], atol=0.3)
            assert np.allclose(lb.telemetry().pos_enu_m, [5, 0, 0], atol=0.3)
            await la.arm()
            await la.takeoff(2.5)
            await until(lambda: pos(la)[2] > 2.0, 20.0, "takeoff")
            await la.start_offboard()
            await stream(la, [0.0, 0.0, 0.0], 0.5)

            # an operator (a second MAVLink client on the vehicle's port) commands Hold
            op = mavutil.mavlink_connection("udpout:127.0.0.1:14602", source_system=250)
            try:
                px4_hold = (1, 4, 3)  # base_mode custom, PX4 main AUTO, sub LOITER
                op.mav.command_long_send(23, 1, 176, 0, *px4_hold, 0, 0, 0, 0)
                t0 = time.monotonic()
                while la.fault() is None and time.monotonic() - t0 < 3.0:
                    await la.set_acceleration_enu([0.0, 0.0, 0.0])
                    await asyncio.sleep(0.02)
            finally:
                op.close()
            assert (la.fault() or "").startswith("offboard_lost"), la.fault()
            assert "HOLD" in la.fault()
            assert "offboard_lost" in la.events()
            with pytest.raises(OffboardLost):
                await la.set_acceleration_enu([1.0, 0.0, 0.0])

            os.kill(a.pid, signal.SIGKILL)
            a.wait(5.0)
            took = await until(lambda: (la.fault() or "").startswith("link_lost"), 2.5, "link_lost")
            assert took >= 0.5  # not a spurious report: telemetry was arriving at >= 10 Hz
            with pytest.raises(LinkLost):
                await la.start_offboard()
            assert lb.fault() is None and age_ok(lb.telemetry())
        finally:
            await asyncio.gather(la.close(), lb.close())

    run(scenario, 80.0)


CHILD = r"""
import asyncio, json, sys, time
from companion.vehicle import open_link
from companion.vehicle.frames import Origin

async def main():
    link = open_link(sys.argv[1], Origin(47.397742, 8.545594, 488.0))
    say = lambda **kw: print(json.dumps(kw), flush=True)
    try:
        t0 = time.monotonic()
        await link.connect(15.0)
        t_conn = time.monotonic() - t0
        await link.wait_healthy(15.0)
        say(event="healthy", connect_s=t_conn, healthy_s=time.monotonic() - t0,
            pos=link.telemetry().pos_enu_m.tolist(), autopilot=link.autopilot)
        if sys.argv[2] == "fly":
            await link.arm()
            await link.takeoff(2.5)
            while link.telemetry().pos_enu_m[2] < 2.0:
                await asyncio.sleep(0.05)
            await link.start_offboard()
            say(event="offboard")
            t_end = time.monotonic() + 20.0
            seen = []
            while time.monotonic() < t_end:
                f = link.fault()
                if f is None:
                    await link.set_acceleration_enu([0.0, 0.0, 0.0])
                elif f.startswith("offboard_lost"):
                    break
                elif not seen or seen[-1] != f.split(":")[0]:
                    seen.append(f.split(":")[0])  # link_lost: stop commanding, keep watching
                await asyncio.sleep(0.02)
            say(event="fault", fault=link.fault(), mode=link.telemetry().flight_mode, seen=seen)
    finally:
        await link.close()

asyncio.run(main())
"""


def spawn_child(instance: int, mode: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", CHILD, url(instance), mode],
        cwd=REPO_ROOT,
        env=cli_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )


def read_event(proc: subprocess.Popen, timeout_s: float) -> dict:
    """Next JSON line from a child (bounded by a watchdog that kills the child)."""
    import threading

    timer = threading.Timer(timeout_s, proc.kill)
    timer.start()
    try:
        while True:
            line = proc.stdout.readline()
            if not line:
                pytest.fail(f"child exited (rc {proc.poll()}) before the expected event")
            if line.startswith("{"):
                return json.loads(line)
    finally:
        timer.cancel()


@pytest.mark.timeout(90)
def test_two_companion_processes_and_stalled_stream(spawn) -> None:
    """Two companion processes on one machine, each on its own port, each sees its own vehicle.
    One of them is frozen (SIGSTOP: its loop and MAVSDK's re-sender stop): the vehicle leaves
    offboard after its offboard-loss timeout; once resumed, that link reports offboard_lost."""
    start_vehicle(spawn, 24, (0.0, 0.0, 0.0))
    start_vehicle(spawn, 25, (-3.0, 4.0, 0.0))
    c1, c2 = spawn_child(24, "fly"), spawn_child(25, "idle")
    try:
        e1, e2 = read_event(c1, 40.0), read_event(c2, 40.0)
        assert e1["event"] == e2["event"] == "healthy"
        assert np.allclose(e1["pos"], [0, 0, 0], atol=0.3)
        assert np.allclose(e2["pos"], [-3, 4, 0], atol=0.3)
        assert read_event(c1, 30.0)["event"] == "offboard"
        time.sleep(0.5)
        c1.send_signal(signal.SIGSTOP)
        time.sleep(2.5)  # > PX4 COM_OF_LOSS_T (1 s): no setpoint reaches the vehicle
        c1.send_signal(signal.SIGCONT)
        e = read_event(c1, 10.0)
        assert e["event"] == "fault" and e["fault"].startswith("offboard_lost"), e
        assert e["mode"] != "OFFBOARD"
        assert c2.wait(20.0) == 0
        assert c1.wait(20.0) == 0
    finally:
        for c in (c1, c2):
            if c.poll() is None:
                c.send_signal(signal.SIGCONT)
                c.kill()
                c.wait(5.0)


@pytest.mark.timeout(30)
def test_connect_times_out_with_a_clear_reason() -> None:
    """No vehicle on the port: connect raises LinkError naming the URL within its bound."""

    async def attempt() -> None:
        link = open_link(url(26), ORIGIN)
        t0 = time.monotonic()
        with pytest.raises(
            LinkError, match=r"no autopilot HEARTBEAT on udpin://127\.0\.0\.1:14566"
        ):
            await link.connect(timeout_s=1.5)
        assert time.monotonic() - t0 < 5.0
        await link.close()

    run(attempt, 20.0)


def test_open_link_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="expected udpin://HOST:PORT"):
        open_link("udp://:14540", ORIGIN)
    with pytest.raises(ValueError, match="autopilot"):
        open_link(url(27), ORIGIN, autopilot="inav")
