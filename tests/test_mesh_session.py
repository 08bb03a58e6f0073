"""Real Zenoh sessions on loopback in one process: config, exchange, injection, commands, close.

Zenoh ports used here: 17400-17449 (multicast scouting off everywhere).
"""

from __future__ import annotations

import json
import math
import struct
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from companion.config import load_mission
from companion.errors import UserError
from companion.mesh import (
    Mesh,
    MeshConfig,
    MeshError,
    PeerStatus,
    mesh_config_for,
    send_operator_command,
)
from companion.mesh.messages import STATE_FORMAT, AgentState, encode_state
from companion.status import Health, Phase

MISSION = """
[mission]
name = "mesh-test"

[transport]
prefix = "ftest"
base_port = {base_port}
lease_ms = 1000
stale_after_ms = 250
lost_after_ms = 1000
{extra}

[[agents]]
id = 1
start = [0.0, 0.0, 5.0]
[[agents]]
id = 2
start = [2.0, 0.0, 5.0]
[[agents]]
id = 3
start = [1.0, 1.732, 5.0]
[[agents]]
id = 7
start = [1.0, 0.577, 6.633]

[formation.shape]
"1" = [0.0, 0.0, 0.0]
"2" = [2.0, 0.0, 0.0]
"3" = [1.0, 1.732, 0.0]
"7" = [1.0, 0.577, 1.633]
"""

IDS = (1, 2, 3, 7)


def _mission(tmp_path: Path, base_port: int = 17400, extra: str = ""):
    p = tmp_path / "mission.toml"
    p.write_text(MISSION.format(base_port=base_port, extra=extra))
    return load_mission(p)


def _cfg(aid: int, port: int, peers: dict[int, int], **kw) -> MeshConfig:
    return MeshConfig(
        prefix="ftest",
        mission="unit",
        agent_id=aid,
        listen=[f"tcp/127.0.0.1:{port}"],
        connect=[f"tcp/127.0.0.1:{p}" for j, p in peers.items() if j != aid],
        **kw,
    )


def _publish_rounds(meshes: list[Mesh], rounds: int, rate_hz: float = 50.0) -> dict[int, int]:
    """Every mesh publishes ``rounds`` states at ``rate_hz``; returns the last seq per agent."""
    last = {}
    period = 1.0 / rate_hz
    t_next = time.monotonic()
    for k in range(rounds):
        for m in meshes:
            s = m.next_state([m.agent_id, k * 0.01, 5.0], [0.1, 0.0, 0.0], Phase.FORMATION,
                             Health.LINK_OK)
            m.publish(s)
            last[m.agent_id] = s.seq
        t_next += period
        time.sleep(max(0.0, t_next - time.monotonic()))
    return last


# ---- configuration from the mission file --------------------------------------------------


def test_mesh_config_for_peer_mode_connects_to_every_watched_agent(tmp_path):
    m = _mission(tmp_path, 17400)
    c = mesh_config_for(m, 3)
    assert c.prefix == "ftest" and c.mission == "mesh-test" and c.agent_id == 3
    assert c.mode == "peer" and c.multicast_interface == ""
    assert c.listen == ["tcp/127.0.0.1:17402"]  # index 2
    assert c.connect == ["tcp/127.0.0.1:17400", "tcp/127.0.0.1:17401", "tcp/127.0.0.1:17403"]
    assert c.lease_ms == 1000 and c.stale_after_ms == 250 and c.lost_after_ms == 1000
    assert c.state_key(7) == "ftest/mesh-test/agent/7/state"
    assert c.alive_key(3) == "ftest/mesh-test/alive/3" and c.cmd_key == "ftest/mesh-test/cmd"
    zc = c.zenoh_config()
    assert json.loads(zc.get_json("scouting/multicast/enabled")) is False
    assert json.loads(zc.get_json("transport/link/tx/lease")) == 1000
    assert json.loads(zc.get_json("listen/endpoints")) == ["tcp/127.0.0.1:17402"]
    # neighbour-only watching connects only there; base port override moves everything
    c2 = mesh_config_for(m, 1, base_port_override=17420, watch_ids=[2])
    assert c2.listen == ["tcp/127.0.0.1:17420"] and c2.connect == ["tcp/127.0.0.1:17421"]
    # the operator listens nowhere and connects to every agent
    op = mesh_config_for(m, None)
    assert op.agent_id == 0 and op.listen == [] and len(op.connect) == 4


def test_mesh_config_for_client_and_field_modes(tmp_path):
    m = _mission(tmp_path, 17400, 'mode = "client"\nendpoints = ["tcp/127.0.0.1:17449"]')
    c = mesh_config_for(m, 2)
    assert c.mode == "client" and c.listen == [] and c.connect == ["tcp/127.0.0.1:17449"]
    assert json.loads(c.zenoh_config().get_json("mode")) == "client"
    f = _mission(tmp_path, 7447, 'multicast_interface = "lo"')
    cf = mesh_config_for(f, 2)
    assert cf.listen == ["tcp/0.0.0.0:7448"] and cf.connect == []
    zc = cf.zenoh_config()
    assert json.loads(zc.get_json("scouting/multicast/enabled")) is True
    assert json.loads(zc.get_json("scouting/multicast/interface")) == "lo"


def test_mesh_config_for_unknown_agent_is_a_user_error(tmp_path):
    m = _mission(tmp_path)
    with pytest.raises(UserError, match=r"mission.toml: agents: no agent with id 9"):
        mesh_config_for(m, 9)


def test_mesh_config_rejects_unusable_key_chunks():
    with pytest.raises(ValueError, match="mission name"):
        MeshConfig(prefix="p", mission="a/b", agent_id=1)
    with pytest.raises(ValueError, match="prefix"):
        MeshConfig(prefix="p/*", mission="m", agent_id=1)


def test_port_in_use_is_one_clear_error():
    with Mesh(_cfg(1, 17448, {}), []):
        with pytest.raises(MeshError, match="Address already in use"):
            Mesh(_cfg(2, 17448, {}), [])


# ---- exchange ---------------------------------------------------------------------------


def test_two_sessions_exchange_latest_state_at_50hz():
    ports = {1: 17405, 2: 17406}
    with Mesh(_cfg(1, 17405, ports), [2]) as a, Mesh(_cfg(2, 17406, ports), [1]) as b:
        assert a.wait_for_peers([2], 5.0) == {2} and b.wait_for_peers([1], 5.0) == {1}
        last = _publish_rounds([a, b], 50)
        time.sleep(0.05)
        now = time.monotonic_ns()
        va, vb = a.table(now)[2], b.table(now)[1]
        assert va.state.seq == last[2] and vb.state.seq == last[1]  # the latest arrived
        assert va.status == PeerStatus.FRESH and vb.status == PeerStatus.FRESH
        assert va.age_ns < 100e6 and vb.age_ns < 100e6
        assert 0 < va.latency_ns < 50e6  # same host: sender clock = receiver clock
        np.testing.assert_allclose(va.state.pos_enu_m, [2.0, 0.49, 5.0])
        ca = a.counters
        assert ca["accepted"] >= 45 and ca["published"] == 50
        assert ca["dropped_malformed"] == ca["dropped_out_of_order"] == 0
        assert set(a.table()) == {2}


def test_four_sessions_from_the_mission_file_full_mesh(tmp_path):
    mission = _mission(tmp_path, 17410)
    meshes = [Mesh(mesh_config_for(mission, i), IDS) for i in IDS]
    try:
        for m in meshes:
            assert m.wait_for_peers(IDS, 5.0) == set(IDS) - {m.agent_id}
        last = _publish_rounds(meshes, 50)
        time.sleep(0.05)
        now = time.monotonic_ns()
        for m in meshes:
            views = m.table(now)
            assert set(views) == set(IDS) - {m.agent_id}
            for j, v in views.items():
                assert v.state.seq == last[j], (m.agent_id, j)
                assert v.age_ns < 150e6 and v.alive
            own = np.array([m.agent_id, 0.49, 5.0])
            r = m.relative_positions(own, IDS, now)
            expect = np.array([[j - m.agent_id, 0.0, 0.0] for j in IDS])
            np.testing.assert_allclose(r, expect, atol=1e-9)
    finally:
        t0 = time.monotonic()
        for m in meshes:
            m.close()
        assert time.monotonic() - t0 < 2.0


def test_closed_neighbour_is_lost_quickly_and_its_rows_become_nan():
    ports = {1: 17415, 2: 17416}
    a = Mesh(_cfg(1, 17415, ports), [2])
    b = Mesh(_cfg(2, 17416, ports), [1])
    try:
        assert a.wait_for_peers([2], 5.0) == {2}
        _publish_rounds([b], 10)
        assert a.wait_for_states([2], 2.0) == {2}
        b.close()
        t0 = time.monotonic()
        while a.table()[2].status != PeerStatus.LOST and time.monotonic() - t0 < 3.0:
            time.sleep(0.005)
        assert a.table()[2].status == PeerStatus.LOST
        assert time.monotonic() - t0 < 1.0
        assert 2 not in a.alive()
        assert np.all(np.isnan(a.relative_positions([0, 0, 0], (1, 2))[1]))
        assert a.counters["liveliness_lost"] == 1
        events = a.poll_liveliness_events()
        assert [(aid, alive) for aid, alive, _ in events] == [(2, True), (2, False)]
        assert a.poll_liveliness_events() == []
    finally:
        a.close()
        b.close()


def test_client_mode_through_a_router(tmp_path):
    """Two clients under a (Python) router exchange states and see each other's tokens."""
    router_conf = zenoh.Config.from_json5(json.dumps({
        "mode": "router",
        "listen": {"endpoints": ["tcp/127.0.0.1:17446"]},
        "scouting": {"multicast": {"enabled": False}, "delay": 0},
    }))
    extra = 'mode = "client"\nendpoints = ["tcp/127.0.0.1:17446"]'
    mission = _mission(tmp_path, 17400, extra)
    ca, cb = mesh_config_for(mission, 1), mesh_config_for(mission, 2)
    with zenoh.open(router_conf):
        with Mesh(ca, [2]) as a, Mesh(cb, [1]) as b:
            assert a.wait_for_peers([2], 5.0) == {2} and b.wait_for_peers([1], 5.0) == {1}
            last = _publish_rounds([a, b], 10)
            assert a.wait_for_states([2], 2.0) == {2}
            assert b.wait_for_states([1], 2.0) == {1}
            assert a.table()[2].state.seq == last[2] and b.table()[1].state.seq == last[1]
            b.close()
            t0 = time.monotonic()
            while 2 in a.alive() and time.monotonic() - t0 < 3.0:
                time.sleep(0.005)
            assert a.table()[2].status == PeerStatus.LOST


def test_injected_malformed_samples_are_dropped_counted_and_good_stream_flows():
    ports = {1: 17420, 2: 17421}
    key2 = "ftest/unit/agent/2/state"
    with Mesh(_cfg(1, 17420, ports), [2]) as victim, Mesh(_cfg(2, 17421, ports), [1]) as good:
        assert victim.wait_for_peers([2], 5.0) == {2}
        conf = zenoh.Config.from_json5(json.dumps({
            "mode": "peer",
            "connect": {"endpoints": ["tcp/127.0.0.1:17420"]},
            "scouting": {"multicast": {"enabled": False}, "delay": 50},
        }))
        bad_nan = struct.pack(STATE_FORMAT, 1, 7, 0, 2, 10**9, 5, math.nan, 0, 0, 0, 0, 0)
        bad_version = b"\x09" + bytes(71)
        miskeyed = encode_state(AgentState(3, 10**9, time.time_ns(), (9, 9, 9), (0, 0, 0)))
        replay_old = encode_state(AgentState(2, 1, 0, (9, 9, 9), (0, 0, 0)))
        injected = [b"", b"short", bytes(73), bad_version, bad_nan, miskeyed, b"\xff" * 72]
        with zenoh.open(conf) as rogue:
            pub = rogue.declare_publisher(key2)
            deadline = time.monotonic() + 5.0
            while not pub.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.01)
            seq_before = None
            for k in range(60):  # 1.2 s: good stream at 50 Hz, garbage in between
                s = good.next_state([2.0, 0.0, 5.0], [0, 0, 0], Phase.FORMATION, Health.LINK_OK)
                good.publish(s)
                if k == 10:
                    seq_before = s.seq
                    for payload in injected:
                        pub.put(payload)
                if k == 30:
                    pub.put(replay_old)
                time.sleep(0.02)
            time.sleep(0.1)
            pub.undeclare()
        c = victim.counters
        assert c["dropped_malformed"] == 5  # empty, short, long, bad version, 0xff... (bad phase)
        assert c["dropped_nonfinite"] == 1
        assert c["dropped_miskeyed"] == 1
        assert c["dropped_out_of_order"] == 1
        assert c["callback_errors"] == 0
        v = victim.table()[2]
        assert v.status == PeerStatus.FRESH and v.state.seq == s.seq > seq_before
        np.testing.assert_allclose(v.state.pos_enu_m, [2.0, 0.0, 5.0])  # never the rogue's
        assert c["accepted"] >= 55


def test_operator_commands_reach_every_agent_and_targets_only_theirs(tmp_path):
    mission = _mission(tmp_path, 17430)
    meshes = [Mesh(mesh_config_for(mission, i), IDS) for i in IDS]
    try:
        for m in meshes:
            m.wait_for_peers(IDS, 5.0)
        reached = send_operator_command(mission, "land", timeout_s=5.0)
        assert reached == set(IDS)
        assert send_operator_command(mission, "abort", target=3, timeout_s=5.0) == {3}
        time.sleep(0.2)
        got = {m.agent_id: m.poll_commands() for m in meshes}
        assert got == {1: ["land"], 2: ["land"], 3: ["land", "abort"], 7: ["land"]}
        assert meshes[0].counters["commands_duplicate"] >= 1  # repeats were deduplicated
        assert all(m.poll_commands() == [] for m in meshes)
        # an agent can broadcast too (e.g. an abort); it hears its own command
        meshes[1].send_command("abort")
        time.sleep(0.2)
        assert [m.poll_command_messages()[0].sender for m in meshes] == [2, 2, 2, 2]
        with pytest.raises(ValueError, match="unknown command"):
            meshes[0].send_command("flip")
    finally:
        for m in meshes:
            m.close()


def test_close_is_idempotent_and_publish_after_close_is_a_noop():
    m = Mesh(_cfg(1, 17440, {}), [2])
    s = m.next_state([0, 0, 0], [0, 0, 0], Phase.INIT, Health.NONE)
    m.publish(s)
    t0 = time.monotonic()
    m.close()
    m.close()
    assert time.monotonic() - t0 < 1.0 and m.closed
    m.publish(m.next_state([0, 0, 0], [0, 0, 0], Phase.INIT, Health.NONE))
    assert m.counters["published"] == 1 and m.poll_commands() == []
    with pytest.raises(ValueError):
        m.publish(AgentState(5, 1, 0, (0, 0, 0), (0, 0, 0)))  # not this agent's state
