"""`companion router`: real router processes, agents' meshes as Zenoh clients of them.

Zenoh ports used here: 19250-19269 (loopback only, multicast scouting off everywhere). The
agents' meshes are the companion's own ``Mesh`` built from a mission file whose ``[transport]``
says ``mode = "client"`` (``mesh_config_for``), exactly as ``companion run`` builds it.
"""

from __future__ import annotations

import queue
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

from companion.config import load_mission
from companion.mesh import Mesh, mesh_config_for
from companion.status import Health, Phase
from tests.conftest import run_cli

MISSION = """
[mission]
name = "router-test"

[transport]
prefix = "rtest"
mode = "client"
endpoints = ["{endpoint}"]
lease_ms = 1000
stale_after_ms = 250
lost_after_ms = 1000

[[agents]]
id = 1
start = [0.0, 0.0, 5.0]
[[agents]]
id = 2
start = [3.0, 0.0, 5.0]

[formation.shape]
"1" = [0.0, 0.0, 0.0]
"2" = [3.0, 0.0, 0.0]
"""


def _client_mesh(tmp_path: Path, agent: int, *router_ports: int) -> Mesh:
    """Agent ``agent``'s mesh, a client of the routers at ``router_ports`` (in that order),
    built from a mission file as ``companion run`` builds it."""
    p = tmp_path / f"mission_{agent}.toml"
    endpoints = [f"tcp/127.0.0.1:{port}" for port in router_ports]
    p.write_text(MISSION.format(endpoint='", "'.join(endpoints)))
    mission = load_mission(p)
    cfg = mesh_config_for(mission, agent)
    assert cfg.mode == "client" and cfg.listen == []
    assert cfg.connect == endpoints
    return Mesh(cfg, watch_ids=[1, 2])


def _start_router(spawn, *args: str) -> tuple[subprocess.Popen, list[str]]:
    """Start ``companion router ARGS``; return it and its first lines (up to 'multicast').

    A thread reads its stdout into a queue (a select on a buffered text pipe misses lines)."""
    proc = spawn("companion", "router", *args)
    lines: queue.Queue[str] = queue.Queue()

    def _read() -> None:
        for line in proc.stdout:
            lines.put(line.rstrip("\n"))

    threading.Thread(target=_read, daemon=True).start()
    got: list[str] = []
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            got.append(lines.get(timeout=0.5))
        except queue.Empty:
            continue
        if "multicast scouting" in got[-1]:
            proc.router_lines = lines  # type: ignore[attr-defined]  # the rest, for the test
            return proc, got
    proc.kill()
    _, err = proc.communicate(timeout=10)
    pytest.fail(f"router did not start: {got}; stderr: {err}")


def _publish_until(meshes: dict[int, Mesh], timeout_s: float) -> bool:
    """Publish every mesh's state at 20 Hz until each one has a fresh sample of the other."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for aid, m in meshes.items():
            health = Health.LINK_OK | Health.POSITION_OK
            m.publish(m.next_state([float(aid), 0.0, 5.0], [0.0, 0.0, 0.0], Phase.HOLD, health))
        got = all(
            (other := 3 - aid) in m.table() and m.table()[other].usable for aid, m in meshes.items()
        )
        if got:
            return True
        time.sleep(0.05)
    return False


def _wait(cond, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return cond()


@pytest.mark.slow
def test_two_clients_under_one_router_exchange_state_and_router_stops_on_sigterm(
    spawn, tmp_path: Path
) -> None:
    router, lines = _start_router(spawn, "--listen", "tcp/127.0.0.1:19250")
    assert lines[0].startswith("companion router: id ")
    assert "listening on tcp/127.0.0.1:19250" in lines[1]
    assert "multicast scouting off" in lines[3]
    m1 = _client_mesh(tmp_path, 1, 19250)
    m2 = _client_mesh(tmp_path, 2, 19250)
    try:
        assert m1.wait_for_peers([2], 10.0) == {2}
        assert m2.wait_for_peers([1], 10.0) == {1}
        assert _publish_until({1: m1, 2: m2}, 10.0), "states did not cross the router"
        pos = m2.table()[1].state.pos_enu_m
        assert list(pos) == [1.0, 0.0, 5.0]
        # the router reports both clients (it polls its sessions every 0.2 s)
        rest: list[str] = []
        deadline = time.monotonic() + 10.0
        while sum(x.startswith("companion router: + client ") for x in rest) < 2:
            assert time.monotonic() < deadline, rest
            try:
                rest.append(router.router_lines.get(timeout=0.5))
            except queue.Empty:
                pass
        router.send_signal(signal.SIGTERM)
        router.wait(timeout=20)
        err = router.stderr.read()
        assert router.returncode == 0, err
        assert "Traceback" not in err
        time.sleep(0.2)  # the reader thread drains the pipe
        while not router.router_lines.empty():
            rest.append(router.router_lines.get())
        assert rest[-1] == "companion router: stopped", rest
        # the router is gone: each client loses the other's liveliness token
        assert _wait(lambda: 2 not in m1.alive() and 1 not in m2.alive(), 5.0)
    finally:
        m1.close()
        m2.close()


@pytest.mark.slow
def test_clients_of_two_connected_routers_exchange_state_and_detect_a_router_kill(
    spawn, tmp_path: Path
) -> None:
    ra, _ = _start_router(spawn, "-l", "tcp/127.0.0.1:19251")
    rb, _ = _start_router(spawn, "-l", "tcp/127.0.0.1:19252", "-e", "tcp/127.0.0.1:19251")
    m1 = _client_mesh(tmp_path, 1, 19251)  # agent 1 under router A
    m2 = _client_mesh(tmp_path, 2, 19252)  # agent 2 under router B
    try:
        assert m1.wait_for_peers([2], 15.0) == {2}, "agent 2's token did not cross the routers"
        assert m2.wait_for_peers([1], 15.0) == {1}
        assert _publish_until({1: m1, 2: m2}, 10.0), "states did not cross the two routers"
        # operator commands cross the routers too
        m1.send_command("land", target=2, repeats=3)
        assert _wait(lambda: "land" in m2.poll_commands(), 5.0)
        rb.kill()  # router B crashes: agent 2 is cut off from agent 1
        rb.wait(timeout=10)
        t0 = time.monotonic()
        assert _wait(lambda: 2 not in m1.alive() and 1 not in m2.alive(), 5.0)
        detect_s = time.monotonic() - t0
        assert detect_s < 5.0
        # and the neighbour tables classify the other agent as lost once lost_after_ms passed
        time.sleep(1.2)
        assert not m1.table()[2].usable
        assert not m2.table()[1].usable
    finally:
        m1.close()
        m2.close()


@pytest.mark.slow
def test_client_fails_over_to_the_next_router_of_its_list(spawn, tmp_path: Path) -> None:
    """Agent 1 lists routers A then B, agent 2 only B; A and B are connected. Router A is
    killed: agent 1 connects to B by itself, and the two agents hear each other again."""
    ra, _ = _start_router(spawn, "-l", "tcp/127.0.0.1:19256")
    rb, rb_lines = _start_router(spawn, "-l", "tcp/127.0.0.1:19257", "-e", "tcp/127.0.0.1:19256")
    rb_zid = rb_lines[0].rsplit(" ", 1)[-1]
    m1 = _client_mesh(tmp_path, 1, 19256, 19257)
    m2 = _client_mesh(tmp_path, 2, 19257)
    try:
        assert m1.wait_for_peers([2], 15.0) == {2}
        assert _publish_until({1: m1, 2: m2}, 10.0)
        ra.kill()
        ra.wait(timeout=10)
        time.sleep(1.5)  # past lost_after_ms: what the agents see now comes through router B
        assert m1.wait_for_peers([2], 15.0) == {2}, "agent 1 did not fail over to router B"
        assert _publish_until({1: m1, 2: m2}, 10.0), "no states after the fail-over"
        assert [str(z) for z in m1._session.info.routers_zid()] == [rb_zid]
        assert rb.poll() is None
    finally:
        m1.close()
        m2.close()


def test_router_bad_input_is_one_line_and_exit_2(tmp_path: Path) -> None:
    r = run_cli("companion", "router", "--config", str(tmp_path / "nope.json5"), timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0
    assert "--config" in r.stderr and "no such file" in r.stderr
    r = run_cli("companion", "router", "--listen", "127.0.0.1:7447", timeout=60)
    assert r.returncode == 2 and "tcp/HOST:PORT" in r.stderr and "Traceback" not in r.stderr
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'router', listen: { endpoints: 5 } ")
    r = run_cli("companion", "router", "-c", str(bad), timeout=60)
    assert r.returncode == 2 and "not a valid Zenoh config" in r.stderr
    assert "Traceback" not in r.stderr


def test_router_duration_bound_and_config_file(tmp_path: Path) -> None:
    conf = tmp_path / "router.json5"
    conf.write_text(
        '{ mode: "router", listen: { endpoints: ["tcp/127.0.0.1:19253"] },'
        " scouting: { multicast: { enabled: false } } }"
    )
    t0 = time.monotonic()
    r = run_cli("companion", "router", "-c", str(conf), "--duration", "0.5", timeout=60)
    assert r.returncode == 0, r.stderr
    assert "listening on tcp/127.0.0.1:19253" in r.stdout
    assert "companion router: stopped" in r.stdout
    assert time.monotonic() - t0 < 30.0
