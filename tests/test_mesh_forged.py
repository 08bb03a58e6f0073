"""Forged, replayed and foreign packets cannot poison the neighbour table.

Unit tests of :class:`NeighbourTable`'s ordering rule, then one test with real Zenoh sessions on
loopback (ports 19350-19359, multicast scouting off): an attacker session injects
``seq = 2^64-1`` state packets for agent 2 and declares 2000 foreign liveliness tokens.
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import zenoh

from companion.mesh.mesh import Mesh, MeshConfig
from companion.mesh.messages import AgentState, encode_state
from companion.mesh.table import NeighbourTable, PeerStatus
from companion.status import Health, Phase

MS = 1_000_000
U64_MAX = 2**64 - 1
I64_MAX = 2**63 - 1
WALL0 = 1_800_000_000 * 10**9  # the receiver's wall clock in the unit tests (ns)


def _enc(aid: int, seq: int, t_ns: int, pos=(0.0, 0.0, 0.0)) -> bytes:
    return encode_state(AgentState(aid, seq, t_ns, pos, (0, 0, 0), Phase.FORMATION, Health.NONE))


class Clock:
    """Receiver clocks for the table: monotonic and wall advance together (ns)."""

    def __init__(self) -> None:
        self.mono = 0

    def wall(self) -> int:
        return WALL0 + self.mono


def _table(clock: Clock, **kw) -> NeighbourTable:
    return NeighbourTable((2, 3), own_id=1, stale_after_ns=250 * MS, lost_after_ns=1000 * MS,
                          clock=lambda: clock.mono, wall_clock=clock.wall, **kw)


def _genuine(t: NeighbourTable, clock: Clock, seq0: int, n: int, period_ms: int = 20) -> list:
    """Agent 2 publishing n samples at 50 Hz from seq0 (its clock = the receiver's)."""
    out = []
    for k in range(n):
        clock.mono += period_ms * MS
        out.append(t.offer(2, _enc(2, seq0 + k, clock.wall(), pos=(1.0, 2.0, 3.0))))
    return out


def test_three_max_seq_max_time_packets_change_nothing() -> None:
    """The issue's attack: three packets seq = 2^64-1, t_ns = int64 max."""
    c = Clock()
    t = _table(c)
    assert all(_genuine(t, c, 1, 50))
    for _ in range(3):
        assert not t.offer(2, _enc(2, U64_MAX, I64_MAX, pos=(50.0, 0.0, 0.0)))
    assert all(_genuine(t, c, 51, 50))  # every genuine sample still accepted
    v = t.view(2)
    assert v.status == PeerStatus.FRESH and v.state.seq == 100
    np.testing.assert_allclose(v.state.pos_enu_m, [1.0, 2.0, 3.0])
    assert t.counters()["dropped_future"] == 3


def test_max_seq_with_a_plausible_time_is_a_seq_jump() -> None:
    c = Clock()
    t = _table(c)
    _genuine(t, c, 1, 10)
    for dt in (0, 5 * MS, 10 * MS):  # now, and within the future bound
        assert not t.offer(2, _enc(2, U64_MAX, c.wall() + dt))
    assert all(_genuine(t, c, 11, 10))
    assert t.counters()["dropped_seq_jump"] == 3


def test_genuine_publisher_recovers_within_resync_after_any_forged_packet() -> None:
    """A forged "restart" (seq 1, time 1.9 s ahead) is accepted, but locks agent 2 out for at
    most resync_after_ns (125 ms): the agent never turns stale."""
    c = Clock()
    t = _table(c)
    _genuine(t, c, 5000, 200)  # a publisher well past the seq window (1000)
    assert t.offer(2, _enc(2, 1, c.wall() + 1_900 * MS, pos=(99.0, 0.0, 0.0)))  # forged
    accepted = []
    for k in range(20):
        accepted += _genuine(t, c, 5200 + k, 1)
        assert t.view(2).status == PeerStatus.FRESH  # never stale, let alone lost
    first_ok = accepted.index(True)
    assert all(accepted[first_ok:])
    assert (first_ok + 1) * 20 * MS <= t.resync_after_ns + 20 * MS
    np.testing.assert_allclose(t.view(2).state.pos_enu_m, [1.0, 2.0, 3.0])
    assert t.counters()["stream_resyncs"] == 1


def test_replayed_old_packets_are_dropped_while_the_publisher_lives() -> None:
    c = Clock()
    t = _table(c)
    captured = []
    for k in range(1, 30):
        c.mono += 20 * MS
        p = _enc(2, k, c.wall())
        captured.append(p)
        t.offer(2, p)
    for p in captured:  # replay the whole capture, interleaved with the live stream
        assert not t.offer(2, p)
    assert t.counters()["dropped_out_of_order"] == len(captured)
    assert t.view(2).state.seq == 29


def test_restart_and_clock_step_of_a_genuine_publisher_still_accepted() -> None:
    c = Clock()
    t = _table(c)
    _genuine(t, c, 500, 10)
    c.mono += 20 * MS
    assert t.offer(2, _enc(2, 1, c.wall()))  # restarted process: seq 1, later time
    c.mono += 20 * MS
    assert t.offer(2, _enc(2, 2, c.wall() - 3_000 * MS))  # its clock stepped back 3 s: seq rules
    assert t.counters()["publisher_restarts"] == 1


def test_unknown_ids_and_foreign_tokens_are_ignored_and_bounded() -> None:
    c = Clock()
    t = _table(c)
    for k in range(2000):
        assert not t.set_alive(1000 + k, True)
        assert not t.offer(1000 + k, _enc(1000 + k, 1, c.wall()))
    assert set(t.views()) == {2, 3}
    assert len(t._entries) == 3  # own, 2, 3: memory bounded by the mission
    assert t.alive_ids() == set()
    cnt = t.counters()
    assert cnt["ignored_tokens"] == 2000 and cnt["ignored_unknown"] == 2000
    assert t.set_alive(2, True) and t.alive_ids() == {2}


# ------------------------------------------------------------------------ real Zenoh sessions
PORT_1, PORT_2, PORT_ATTACKER = 19350, 19351, 19352


def _cfg(aid: int, listen: int, connect: list[int]) -> MeshConfig:
    return MeshConfig(prefix="hf", mission="forged", agent_id=aid,
                      listen=[f"tcp/127.0.0.1:{listen}"],
                      connect=[f"tcp/127.0.0.1:{p}" for p in connect])


def _attacker() -> zenoh.Session:
    conf = {
        "mode": "peer",
        "listen": {"endpoints": [f"tcp/127.0.0.1:{PORT_ATTACKER}"]},
        "connect": {"endpoints": [f"tcp/127.0.0.1:{PORT_1}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))


class Publisher(threading.Thread):
    """The genuine agent 2: its state at 50 Hz until stopped (bounded by ``max_s``)."""

    def __init__(self, mesh: Mesh, max_s: float = 60.0) -> None:
        super().__init__(name="agent-2", daemon=True)
        self.mesh, self.max_s = mesh, max_s
        self.stop = threading.Event()

    def run(self) -> None:
        t_end = time.monotonic() + self.max_s
        while not self.stop.is_set() and time.monotonic() < t_end:
            self.mesh.publish(self.mesh.next_state((1.0, 2.0, 3.0), (0.0, 0.0, 0.0),
                                                   Phase.FORMATION, Health.NONE))
            time.sleep(0.02)


def test_zenoh_forged_max_seq_and_token_flood_do_not_blind_agent_1() -> None:
    with Mesh(_cfg(1, PORT_1, [PORT_2]), [2], known_ids=(1, 2)) as m1, \
            Mesh(_cfg(2, PORT_2, [PORT_1]), [1], known_ids=(1, 2)) as m2:
        assert m1.wait_for_peers([2], 10.0) == {2}
        pub = Publisher(m2)
        pub.start()
        time.sleep(0.5)
        assert m1.table()[2].status == PeerStatus.FRESH
        att = _attacker()
        tokens = []
        try:
            deadline = time.monotonic() + 10.0
            while not att.info.peers_zid():
                assert time.monotonic() < deadline, "attacker never connected"
                time.sleep(0.02)
            key = m1.cfg.state_key(2)
            for _ in range(3):  # the attack
                att.put(key, _enc(2, U64_MAX, I64_MAX, pos=(50.0, 0.0, 0.0)))
            for _ in range(3):  # the same with a plausible time
                att.put(key, _enc(2, U64_MAX, time.time_ns(), pos=(50.0, 0.0, 0.0)))
            base = m1.cfg.base_key
            tokens = [att.liveliness().declare_token(f"{base}/alive/{1000 + k}")
                      for k in range(2000)]
            tokens.append(att.liveliness().declare_token(f"{base}/alive/not-an-id"))
            deadline = time.monotonic() + 15.0
            while m1.counters["ignored_tokens"] < 2001:
                assert time.monotonic() < deadline, m1.counters
                time.sleep(0.05)
            before = m1.counters["accepted"]
            time.sleep(1.0)
            c = m1.counters
            assert c["dropped_future"] == 3 and c["dropped_seq_jump"] == 3, c
            assert c["accepted"] - before >= 40, c  # ~50 genuine samples in 1 s, all taken
            view = m1.table()[2]
            assert view.status == PeerStatus.FRESH
            np.testing.assert_allclose(view.state.pos_enu_m, [1.0, 2.0, 3.0])
            assert view.state.seq < 1000  # the genuine sequence, not the forged one
            # the table did not grow: a lookup walks the mission's agents only
            assert set(m1.neighbours.views()) == {2} and len(m1.neighbours._entries) == 2
            assert m1.alive() == {2}
            assert all(aid == 2 for aid, _, _ in m1.poll_liveliness_events())
        finally:
            pub.stop.set()
            pub.join(2.0)
            for tok in tokens:
                tok.undeclare()
            att.close()
