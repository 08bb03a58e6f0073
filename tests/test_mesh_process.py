"""A peer in a separate process: SIGKILL and SIGSTOP detection, SIGTERM/SIGINT and exit never hang.

Zenoh ports used here: 17450-17499 (multicast scouting off).
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import REPO_ROOT, cli_env, stop_process

from companion.mesh import Mesh, MeshConfig, PeerStatus

pytestmark = pytest.mark.slow

# The peer: agent 2, listening on argv[1], connected to agent 1 on argv[2], publishing at 50 Hz.
# argv[3] = "close" (normal), or "noclose" (returns from main without closing the mesh).
PEER = r"""
import sys, time
from companion.mesh import Mesh, MeshConfig, install_signal_handlers
from companion.status import Health, Phase
install_signal_handlers()
own, other, how = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
cfg = MeshConfig(prefix="ftest", mission="proc", agent_id=2, lease_ms=1000,
                 listen=[f"tcp/127.0.0.1:{own}"], connect=[f"tcp/127.0.0.1:{other}"])
mesh = Mesh(cfg, [1])
mesh.wait_for_peers([1], 10.0)
print("ready", flush=True)
def run(seconds):
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        mesh.publish(mesh.next_state([2.0, 0.0, 5.0], [0, 0, 0], Phase.FORMATION, Health.LINK_OK))
        time.sleep(0.02)
if how == "noclose":
    run(0.5)
    print("returning", flush=True)
    sys.exit(0)
try:
    run(60.0)
except KeyboardInterrupt:
    print("interrupted", flush=True)
    mesh.close()
    sys.exit(130)
finally:
    mesh.close()
    print("closed", flush=True)
"""


def _start_peer(own_port: int, other_port: int, how: str = "close") -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", PEER, str(own_port), str(other_port), how],
        cwd=REPO_ROOT,
        env=cli_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _survivor(own_port: int, peer_port: int) -> Mesh:
    cfg = MeshConfig(prefix="ftest", mission="proc", agent_id=1, lease_ms=1000,
                     listen=[f"tcp/127.0.0.1:{own_port}"], connect=[f"tcp/127.0.0.1:{peer_port}"])
    return Mesh(cfg, [2])


def _wait_ready(proc: subprocess.Popen, timeout_s: float = 15.0) -> None:
    line = proc.stdout.readline()  # the peer prints "ready" once linked (bounded by its wait)
    assert line.strip() == "ready", (line, proc.poll())


def _time_until_lost(mesh: Mesh, aid: int, timeout_s: float) -> float:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if mesh.table()[aid].status == PeerStatus.LOST and aid not in mesh.alive():
            return time.monotonic() - t0
        time.sleep(0.002)
    return float("inf")


def test_sigkilled_peer_is_lost_within_a_second():
    with _survivor(17450, 17451) as mesh:
        proc = _start_peer(17451, 17450)
        try:
            _wait_ready(proc)
            assert mesh.wait_for_states([2], 5.0) == {2}
            assert mesh.wait_for_peers([2], 5.0) == {2}
            proc.kill()
            lost_after = _time_until_lost(mesh, 2, 5.0)
            proc.wait(timeout=5)
        finally:
            stop_process(proc)
        assert lost_after < 1.0, lost_after
        v = mesh.table()[2]
        assert v.alive is False and not v.usable
        assert np.all(np.isnan(mesh.relative_positions([0, 0, 0], (1, 2))[1]))
        assert mesh.counters["liveliness_lost"] == 1


def test_frozen_peer_is_lost_after_about_the_lease():
    with _survivor(17455, 17456) as mesh:
        proc = _start_peer(17456, 17455)
        try:
            _wait_ready(proc)
            assert mesh.wait_for_states([2], 5.0) == {2}
            proc.send_signal(signal.SIGSTOP)  # frozen: the socket stays open
            t0 = time.monotonic()
            # samples stop: stale after 250 ms, then the lease (1 s) drops its token
            while mesh.table()[2].status == PeerStatus.FRESH and time.monotonic() - t0 < 2:
                time.sleep(0.005)
            assert mesh.table()[2].status in (PeerStatus.STALE, PeerStatus.LOST)
            while 2 in mesh.alive() and time.monotonic() - t0 < 5:
                time.sleep(0.005)
            token_gone = time.monotonic() - t0
            assert mesh.table()[2].status == PeerStatus.LOST
        finally:
            proc.send_signal(signal.SIGCONT)
            stop_process(proc)
        assert 0.5 < token_gone < 3.0, token_gone


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 128 + 15), (signal.SIGINT, 130)])
def test_signal_closes_the_mesh_and_exits_promptly(sig, code):
    with _survivor(17460, 17461) as mesh:
        proc = _start_peer(17461, 17460)
        try:
            _wait_ready(proc)
            assert mesh.wait_for_states([2], 5.0) == {2}
            t0 = time.monotonic()
            proc.send_signal(sig)
            rc = proc.wait(timeout=10)
            elapsed = time.monotonic() - t0
            out = proc.stdout.read()
        finally:
            stop_process(proc)
        assert rc == code and "closed" in out
        assert elapsed < 3.0, elapsed
        # a clean close undeclares the token: the survivor sees it go at once
        assert _time_until_lost(mesh, 2, 2.0) < 1.0


def test_process_exits_even_without_close():
    with _survivor(17465, 17466):
        proc = _start_peer(17466, 17465, "noclose")
        try:
            _wait_ready(proc)
            assert proc.stdout.readline().strip() == "returning"
            t0 = time.monotonic()
            rc = proc.wait(timeout=10)  # a live callback subscriber would hang here
            elapsed = time.monotonic() - t0
        finally:
            stop_process(proc)
        assert rc == 0 and elapsed < 3.0
