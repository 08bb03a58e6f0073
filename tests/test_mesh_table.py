"""Neighbour table: latest only, drops and counters, staleness, liveliness, relative positions."""

from __future__ import annotations

import math
import struct
import threading

import numpy as np
import pytest

from companion.mesh.messages import STATE_FORMAT, AgentState, encode_state
from companion.mesh.table import NeighbourTable, PeerStatus
from companion.status import Health, Phase

MS = 1_000_000


def _enc(aid, seq, t_ns=None, pos=(0.0, 0.0, 0.0)) -> bytes:
    t = 1_000 * MS + seq * 20 * MS if t_ns is None else t_ns
    return encode_state(AgentState(aid, seq, t, pos, (0, 0, 0), Phase.FORMATION, Health.LINK_OK))


def _table(**kw) -> NeighbourTable:
    kw.setdefault("watch_ids", (2, 3, 4))
    kw.setdefault("own_id", 1)
    return NeighbourTable(stale_after_ns=250 * MS, lost_after_ns=1000 * MS, **kw)


def test_keeps_only_the_latest_sample():
    t = _table()
    for seq in range(1, 6):
        assert t.offer(2, _enc(2, seq, pos=(seq, 0, 0)), rx_ns=seq * 20 * MS)
    v = t.view(2, now_ns=110 * MS)
    assert v.state.seq == 5 and v.state.pos_enu_m[0] == 5.0
    assert v.age_ns == 10 * MS and v.status == PeerStatus.FRESH
    assert t.counters()["accepted"] == 5 and t.counters()["received"] == 5


def test_out_of_order_and_duplicates_are_dropped_and_counted():
    t = _table()
    assert t.offer(2, _enc(2, 10), rx_ns=1 * MS)
    assert not t.offer(2, _enc(2, 9), rx_ns=2 * MS)  # older seq, older sender time
    assert not t.offer(2, _enc(2, 10), rx_ns=3 * MS)  # exact duplicate
    v = t.view(2, now_ns=4 * MS)
    assert v.state.seq == 10 and v.rx_ns == 1 * MS
    c = t.counters()
    assert c["dropped_out_of_order"] == 2 and c["accepted"] == 1 and c["publisher_restarts"] == 0


def test_restarted_publisher_is_accepted_by_sender_time_jump():
    t = _table()
    t.offer(2, _enc(2, 500, t_ns=10_000 * MS), rx_ns=1 * MS)
    # the process restarted: seq back to 1, its clock later than the last sample
    assert t.offer(2, _enc(2, 1, t_ns=12_000 * MS), rx_ns=2 * MS)
    assert t.offer(2, _enc(2, 2, t_ns=12_020 * MS), rx_ns=3 * MS)
    assert t.view(2, now_ns=3 * MS).state.seq == 2
    assert t.counters()["publisher_restarts"] == 1


def test_sequence_reset_after_liveliness_loss_is_accepted():
    t = _table()
    t.set_alive(2, True, now_ns=0)
    t.offer(2, _enc(2, 500, t_ns=10_000 * MS), rx_ns=1 * MS)
    t.set_alive(2, False, now_ns=2 * MS)
    assert t.view(2, now_ns=3 * MS).status == PeerStatus.LOST
    # even with an older sender time (clock stepped back), a reset after the loss is accepted
    assert t.offer(2, _enc(2, 1, t_ns=9_000 * MS), rx_ns=4 * MS)
    t.set_alive(2, True, now_ns=5 * MS)
    v = t.view(2, now_ns=6 * MS)
    assert v.state.seq == 1 and v.status == PeerStatus.FRESH and v.alive
    assert t.counters()["publisher_restarts"] == 1 and t.counters()["liveliness_lost"] == 1


def test_malformed_nonfinite_and_miskeyed_are_dropped_and_counted():
    t = _table()
    assert t.offer(2, _enc(2, 1), rx_ns=1 * MS)
    bad_nan = struct.pack(STATE_FORMAT, 1, 7, 0, 2, 2, 5, math.nan, 0, 0, 0, 0, 0)
    assert not t.offer(2, bad_nan, rx_ns=2 * MS)
    assert not t.offer(2, _enc(3, 3), rx_ns=2 * MS)  # agent 3's payload on agent 2's key
    assert not t.offer(2, b"garbage", rx_ns=2 * MS)
    assert not t.offer(2, b"\x07" + _enc(2, 4)[1:], rx_ns=2 * MS)  # version 7
    c = t.counters()
    assert c["dropped_nonfinite"] == 1
    assert c["dropped_miskeyed"] == 1
    assert c["dropped_malformed"] == 2
    assert c["received"] == 5 and c["accepted"] == 1
    assert t.view(2, now_ns=2 * MS).state.seq == 1
    assert t.view(3, now_ns=2 * MS).state is None  # the mis-keyed sample did not land on 3
    # decoded states from another source with NaN are refused too
    bad = AgentState(4, 1, 0, (0, 0, 0), (0, 0, 0))
    object.__setattr__(bad, "pos_enu_m", np.array([np.nan, 0, 0]))
    assert not t.insert(bad)
    assert t.counters()["dropped_nonfinite"] == 2


def test_stale_and_lost_by_age():
    t = _table()
    t.offer(2, _enc(2, 1), rx_ns=0)
    assert t.view(2, now_ns=250 * MS).status == PeerStatus.FRESH
    assert t.view(2, now_ns=251 * MS).status == PeerStatus.STALE
    assert t.view(2, now_ns=1000 * MS).status == PeerStatus.STALE
    assert t.view(2, now_ns=1001 * MS).status == PeerStatus.LOST
    assert t.view(3, now_ns=0).status == PeerStatus.UNKNOWN


def test_liveliness_loss_marks_lost_even_if_recent():
    t = _table()
    t.set_alive(3, True, now_ns=0)
    t.offer(3, _enc(3, 1), rx_ns=10 * MS)
    t.set_alive(3, False, now_ns=20 * MS)
    v = t.view(3, now_ns=30 * MS)
    assert v.status == PeerStatus.LOST and v.alive is False and not v.usable
    assert t.alive_ids() == set()
    t.set_alive(4, False, now_ns=0)  # token lost before any sample: lost, not unknown
    assert t.view(4, now_ns=1).status == PeerStatus.LOST


def test_views_cover_watched_ids_and_exclude_self():
    t = _table(known_ids=(1, 2, 3, 4, 5))
    t.offer(5, _enc(5, 1), rx_ns=0)  # an unwatched mission agent heard anyway
    t.offer(1, _enc(1, 1), rx_ns=0)  # own id
    assert not t.offer(9, _enc(9, 1), rx_ns=0)  # not in the mission: ignored
    assert set(t.views(now_ns=0)) == {2, 3, 4, 5}
    assert t.counters()["ignored_unknown"] == 1


def test_relative_positions_rows_in_spec_order_with_nan_for_unusable():
    t = _table(watch_ids=(2, 3, 4, 5))
    now = 2000 * MS
    t.offer(2, _enc(2, 1, pos=(3.0, 0.0, 5.0)), rx_ns=now - 10 * MS)  # fresh
    t.offer(3, _enc(3, 1, pos=(0.0, 4.0, 5.0)), rx_ns=now - 400 * MS)  # stale
    t.offer(4, _enc(4, 1, pos=(1.0, 1.0, 1.0)), rx_ns=now - 5 * MS)  # fresh, but token lost
    t.set_alive(4, False, now_ns=now - 1 * MS)
    # agent 5: never heard
    own = np.array([1.0, 1.0, 5.0])
    r = t.relative_positions(own, (1, 2, 3, 4, 5), now_ns=now)
    assert r.shape == (5, 3)
    np.testing.assert_array_equal(r[0], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(r[1], [2.0, -1.0, 0.0])
    assert np.all(np.isnan(r[2])) and np.all(np.isnan(r[3])) and np.all(np.isnan(r[4]))
    # a looser stale threshold makes agent 3 usable
    r2 = t.relative_positions(own, (3, 2), now_ns=now, stale_after_ns=500 * MS)
    np.testing.assert_allclose(r2[0], [-1.0, 3.0, 0.0])
    np.testing.assert_allclose(r2[1], [2.0, -1.0, 0.0])


def test_rejects_inconsistent_thresholds():
    with pytest.raises(ValueError):
        NeighbourTable((2,), stale_after_ns=500 * MS, lost_after_ns=100 * MS)


def test_concurrent_writers_and_reader_stay_consistent():
    t = _table(watch_ids=(2, 3, 4, 5))
    n = 2000

    def writer(aid: int) -> None:
        for seq in range(1, n + 1):
            t.offer(aid, _enc(aid, seq, pos=(seq, seq, seq)))

    threads = [threading.Thread(target=writer, args=(a,)) for a in (2, 3, 4, 5)]
    for th in threads:
        th.start()
    seen_bad = 0
    while any(th.is_alive() for th in threads):
        for v in t.views().values():
            if v.state is not None and not v.state.pos_enu_m[0] == v.state.seq:
                seen_bad += 1
    for th in threads:
        th.join()
    c = t.counters()
    assert seen_bad == 0
    assert c["accepted"] == 4 * n and c["received"] == 4 * n
    assert all(t.view(a).state.seq == n for a in (2, 3, 4, 5))
