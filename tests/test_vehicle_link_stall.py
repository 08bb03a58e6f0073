"""The link-loss rule counts silence only while the companion's own process runs.

Unit tests drive :class:`MavsdkLink`'s rule with synthetic times (no sockets): the signs of life
(``_note_alive``: the watchdog tick, every ``fault()`` call) and the receive times. The SITL
test runs a real ``MavsdkLink`` in a child process against a real emulator over UDP
(``sim-bridge vehicle --instance 24``: binds 14604, sends to 14564), SIGSTOPs the child for
1.5 s (what CPU starvation looks like from inside), then kills the emulator: no ``link_lost``
across the own stall, and the dead link reported within the bound.
"""

from __future__ import annotations

import json
import os
import re
import select
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from companion.vehicle.frames import Origin, enu_to_geodetic
from companion.vehicle.mavsdk_link import _OWN_GAP_S, MavsdkLink
from tests.conftest import cli_env

ORIGIN = Origin(47.397742, 8.545594, 488.0)
MS = 1_000_000
S = 1_000_000_000
INSTANCE = 24
LINK_PORT = 14540 + INSTANCE


def _link(t0: int) -> MavsdkLink:
    """A never-connected link in offboard (the 1 s bound), every stream last heard at ``t0``."""
    link = MavsdkLink(f"udpin://127.0.0.1:{LINK_PORT}", ORIGIN)
    link._system = object()
    link._ever_offboard = True
    link._valid_rx_ns = link._pos_rx_ns = link._hb_rx_ns = t0
    return link


def _alive(link: MavsdkLink, t_from: int, t_to: int, every_ns: int = 20 * MS) -> None:
    for t in range(t_from, t_to + 1, every_ns):
        link._note_alive(t)


def test_own_stall_is_not_silence_and_a_dead_link_is_still_found() -> None:
    t0 = 1000 * S
    link = _link(t0)
    _alive(link, t0, t0 + 100 * MS)
    # this process does not run for 1.5 s (starved, stopped): nothing it could have heard
    t1 = t0 + 1600 * MS
    link._note_alive(t1)
    assert link._link_lost(t1) is None  # the old rule: "no valid telemetry for 1.6 s"
    counted = (t1 - t0) / S - (1.6 - 0.1 - _OWN_GAP_S)
    assert counted == pytest.approx(0.1 + _OWN_GAP_S)
    # it runs on time again and the autopilot stays silent: lost once 1 s is counted
    _alive(link, t1, t1 + 780 * MS)
    assert link._link_lost(t1 + 780 * MS) is None
    _alive(link, t1 + 800 * MS, t1 + 840 * MS)
    why = link._link_lost(t1 + 840 * MS) or ""
    assert why.startswith("link_lost: no valid telemetry for 1.0 s"), why
    assert "own stalls 1.4 s not counted" in why, why


def test_silence_while_running_on_time_is_lost_at_the_bound() -> None:
    t0 = 1000 * S
    link = _link(t0)
    _alive(link, t0, t0 + 980 * MS)
    assert link._link_lost(t0 + 980 * MS) is None
    _alive(link, t0 + 1000 * MS, t0 + 1020 * MS)
    why = link._link_lost(t0 + 1020 * MS) or ""
    assert why.startswith("link_lost: no valid telemetry") and "own stalls" not in why, why
    # a heartbeat alone keeps it alive; a position missing for twice the bound is blind
    link._hb_rx_ns = link._valid_rx_ns = t0 + 1020 * MS
    _alive(link, t0 + 1040 * MS, t0 + 1980 * MS)
    assert link._link_lost(t0 + 1980 * MS) is None
    _alive(link, t0 + 2000 * MS, t0 + 2020 * MS)
    link._hb_rx_ns = link._valid_rx_ns = t0 + 2020 * MS
    assert (link._link_lost(t0 + 2020 * MS) or "").startswith("link_lost: no valid position")


def test_a_process_that_runs_in_short_bursts_still_finds_a_dead_link_within_1_6_s() -> None:
    """Running 20 ms in every 170 ms (a loop at ~6 Hz): 0.12 s counted per 0.17 s, so the 1 s
    bound is reached after 1.42 s, found at the next check (<= 1.42 + 0.17 s)."""
    t0 = 1000 * S
    link = _link(t0)
    t, found = t0, None
    while t < t0 + 3 * S:
        link._note_alive(t)
        link._note_alive(t + 20 * MS)
        if link._link_lost(t + 20 * MS) is not None:
            found = (t + 20 * MS - t0) / S
            break
        t += 170 * MS
    assert found is not None and 1.4 < found <= 1.0 * 170 / 120 + 0.17, found


def test_own_stalls_are_forgotten_and_bounded() -> None:
    t0 = 1000 * S
    link = _link(t0)
    for k in range(2000):  # 2000 stalls of 0.3 s: the record stays bounded
        link._note_alive(t0 + k * 300 * MS)
    assert len(link._blackouts) <= 512
    assert link._blackouts[0][1] >= t0 + 1999 * 300 * MS - 31 * S
    # a time going backwards (two threads racing) is no stall
    n = len(link._blackouts)
    link._note_alive(t0)
    assert len(link._blackouts) == n


CHILD = r"""
import asyncio, json, sys, time
from companion.vehicle.frames import Origin
from companion.vehicle.mavsdk_link import MavsdkLink

async def main():
    link = MavsdkLink("udpin://127.0.0.1:PORT", Origin(47.397742, 8.545594, 488.0),
                      preflight_link_timeout_s=1.0)
    await link.connect(20.0)
    await link.wait_healthy(20.0)
    print(json.dumps({"ready": time.monotonic()}), flush=True)
    t_end = time.monotonic() + 40.0
    while time.monotonic() < t_end:
        f = link.fault()
        if f:
            print(json.dumps({"t": time.monotonic(), "fault": f}), flush=True)
        await asyncio.sleep(0.02)
    await link.close()

asyncio.run(main())
""".replace("PORT", str(LINK_PORT))


def _lines(proc: subprocess.Popen, until_s: float) -> list[dict]:
    """JSON lines printed by ``proc`` until ``until_s`` (monotonic), "ready" or a fault (an
    unbuffered pipe: ``select`` then sees every line that is not read yet)."""
    out: list[dict] = []
    while time.monotonic() < until_s:
        ready, _, _ = select.select([proc.stdout], [], [], max(0.0, until_s - time.monotonic()))
        if not ready:
            break
        line = proc.stdout.readline()
        if not line:
            break
        out.append(json.loads(line.decode()))
        if "fault" in out[-1] or "ready" in out[-1]:
            break
    return out


@pytest.mark.slow
def test_sigstopped_companion_keeps_its_link_and_a_killed_vehicle_is_lost_in_time(
    spawn, tmp_path
) -> None:
    lat, lon, alt = enu_to_geodetic(np.zeros(3), ORIGIN)
    emu = spawn("sim-bridge", "vehicle", "--instance", str(INSTANCE), "--gcs-port", "0",
                "--autopilot", "px4", "--home", f"{lat:.9f},{lon:.9f},{alt:.3f}",
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    err = (tmp_path / "child.stderr").open("w")
    child = subprocess.Popen([sys.executable, "-c", CHILD], env=cli_env(), bufsize=0,
                             stdout=subprocess.PIPE, stderr=err)
    try:
        first = _lines(child, time.monotonic() + 45.0)
        assert first and "ready" in first[0], first
        # the companion's process is stopped 1.5 s while the vehicle keeps sending
        os.kill(child.pid, signal.SIGSTOP)
        time.sleep(1.5)
        os.kill(child.pid, signal.SIGCONT)
        seen = _lines(child, time.monotonic() + 2.0)
        assert not [x for x in seen if "fault" in x], seen
        # the vehicle dies: reported within the 1 s bound (+ check period and slack, + the
        # companion's own stalls, which the message states)
        assert emu.poll() is None, "the emulator died (instance 24 in use?)"
        os.kill(emu.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        seen = _lines(child, t_kill + 6.0)
        faults = [x for x in seen if "fault" in x]
        assert faults and faults[0]["fault"].startswith("link_lost"), (
            seen, child.poll(), (tmp_path / "child.stderr").read_text()[-2000:])
        stalls = re.search(r"own stalls ([0-9.]+) s", faults[0]["fault"])
        own = float(stalls.group(1)) if stalls else 0.0
        took = faults[0]["t"] - t_kill
        assert 0.9 < took <= 1.0 + 0.4 + own, (took, faults[0])
        assert child.poll() is None, "the link process died"
    finally:
        if child.poll() is None:
            child.kill()
        child.wait(5.0)
        if child.stdout is not None:
            child.stdout.close()
        err.close()
