"""Two receive rates: the selection rule (pure), the table's far thresholds, and real Zenoh.

Zenoh ports used here: 19600-19649 (loopback, multicast scouting off).
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from companion.formation.spec import FormationSpec
from companion.mesh import Mesh, MeshConfig, NeighbourTable, PeerStatus
from companion.mesh.messages import AgentState, encode_state
from companion.mesh.selection import SWITCH_S, SelectionParams, always_full, full_rate_mask
from companion.status import Health, Phase

P = SelectionParams(period_s=0.02, max_accel_mps2=4.0, brake_mps2=2.0, reaction_s=0.3,
                    safety_margin_m=0.15)


def _line(n: int = 6, spacing: float = 2.0, rr: float = 2.5) -> FormationSpec:
    """Agents 1..n on the x axis, a chain of edges, no volumes, R_ij = ``rr``."""
    shape = [[spacing * k, 0.0, 0.0] for k in range(n)]
    edges = [(k, k + 1) for k in range(1, n)]
    return FormationSpec.from_shape(list(range(1, n + 1)), [0.5] * n, shape, edges=edges,
                                    volumes=[], repulsion_range_m=rr)


def _mask(spec: FormationSpec, rel: np.ndarray, *, age: float = 0.0, vel: np.ndarray | None = None,
          own_vel: np.ndarray | None = None, current: np.ndarray | None = None) -> np.ndarray:
    n = spec.n
    vel = np.zeros((n, 3)) if vel is None else vel
    own_vel = np.zeros(3) if own_vel is None else own_vel
    current = np.zeros(n, bool) if current is None else current
    return full_rate_mask(spec, 0, P, own_vel, rel, vel, np.full(n, age), current)


def _rel_x(xs: list[float]) -> np.ndarray:
    return np.array([[x, 0.0, 0.0] for x in xs])


# ---- the rule (pure) ----------------------------------------------------------------------


def test_neighbours_and_volume_partners_are_always_full_rate() -> None:
    spec = _line()
    far = _rel_x([0.0, 50.0, 100.0, 150.0, 200.0, 250.0])
    m = _mask(spec, far)
    assert m.tolist() == [False, True, False, False, False, False]  # own row False, agent 2 full
    # a volume tuple makes its members partners even without an edge
    tet = FormationSpec.from_shape([1, 2, 3, 4], [0.5] * 4,
                                   [[0, 0, 0], [2, 0, 0], [1, 1.7, 0], [1, 0.6, 1.6]],
                                   edges=[(1, 2)], volumes=[(1, 2, 3, 4)], repulsion_range_m=2.5)
    assert always_full(tet, 0).tolist() == [False, True, True, True]
    assert _mask(tet, _rel_x([0, 90, 90, 90])).tolist() == [False, True, True, True]


def test_far_non_neighbour_is_far_and_a_near_one_full_rate() -> None:
    spec = _line()
    # agent 3 at 2.55 m: outside R = 2.5 but it can be inside within T; agents 4-6 at 6-10 m
    m = _mask(spec, _rel_x([0.0, 2.0, 2.55, 6.0, 8.0, 10.0]))
    assert m.tolist() == [False, True, True, False, False, False]


def test_the_bound_is_the_head_on_worst_case() -> None:
    """Far means: even if both agents accelerate at a_max straight at each other from their
    seen speeds for the whole horizon T = age + period + switch, the distance stays above the
    range. Find the switching distance and check it against that motion, integrated."""
    spec = _line(rr=2.5)
    age = 0.2
    t = age + P.period_s + P.switch_s
    v_end = 2 * P.max_accel_mps2 * t  # closing speed reached
    reach = 0.5 + P.safety_margin_m + v_end * P.reaction_s + v_end**2 / (2 * P.brake_mps2)
    # integrate the head-on approach numerically
    dt = 1e-4
    x = v = 0.0
    for _ in range(int(round(t / dt))):
        v += 2 * P.max_accel_mps2 * dt
        x += v * dt
    switch_at = max(2.5, reach) + x  # any closer: the agents could be in range by then
    inside = _mask(spec, _rel_x([0, 2, 100, switch_at - 0.01, 100, 100]), age=age)
    outside = _mask(spec, _rel_x([0, 2, 100, switch_at + 0.01, 100, 100]), age=age)
    assert inside[3] and not outside[3]


def test_an_old_far_view_turns_full_rate_by_itself() -> None:
    spec = _line()
    rel = _rel_x([0.0, 2.0, 100.0, 4.5, 100.0, 100.0])
    assert not _mask(spec, rel, age=0.0)[3]
    assert _mask(spec, rel, age=0.6)[3]  # no far sample for 0.6 s: the margin grew


def test_speed_and_closing_speed_widen_the_bound() -> None:
    spec = _line()
    rel = _rel_x([0.0, 2.0, 100.0, 3.0, 100.0, 100.0])
    assert not _mask(spec, rel)[3]
    toward = np.zeros((6, 3))
    toward[3] = [-1.5, 0.0, 0.0]  # agent 4 flies at agent 1
    assert _mask(spec, rel, vel=toward)[3]
    assert _mask(spec, rel, own_vel=np.array([2.0, 0.0, 0.0]))[3]


def test_a_full_rate_view_goes_far_only_if_it_stays_clear_at_the_far_age() -> None:
    """No flapping: a full-rate view is young, a far one up to a far period old; the way back
    to the far rate is judged at that age."""
    spec = _line()
    p = SelectionParams(period_s=0.02, max_accel_mps2=4.0, brake_mps2=2.0, reaction_s=0.17,
                        safety_margin_m=0.1, far_period_s=0.2)
    rel = _rel_x([0.0, 2.0, 100.0, 2.83, 100.0, 100.0])  # the lattice's second shell
    zero, age = np.zeros((6, 3)), np.full(6, 0.02)
    far_now = full_rate_mask(spec, 0, p, np.zeros(3), rel, zero, age, np.zeros(6, bool))
    cur = np.zeros(6, bool)
    cur[3] = True
    stay = full_rate_mask(spec, 0, p, np.zeros(3), rel, zero, age, cur)
    assert not far_now[3] and stay[3]
    # at 0.2 s of age (a far sample just before the next) the far agent comes in
    assert full_rate_mask(spec, 0, p, np.zeros(3), rel, zero, np.full(6, 0.2),
                          np.zeros(6, bool))[3]


def test_hysteresis_and_unknown_rows_keep_the_current_rate() -> None:
    spec = _line()
    base = _rel_x([0.0, 2.0, 100.0, 100.0, 100.0, 100.0])
    # the switching distance for agent 4 (fresh view, hovering)
    lo, hi = 2.0, 10.0
    for _ in range(40):
        mid = (lo + hi) / 2
        rel = base.copy()
        rel[3, 0] = mid
        lo, hi = (mid, hi) if _mask(spec, rel)[3] else (lo, mid)
    rel = base.copy()
    rel[3, 0] = hi + 0.1  # just outside: far if far, full if full (within the hysteresis)
    cur = np.zeros(6, bool)
    assert not _mask(spec, rel, current=cur)[3]
    cur[3] = True
    assert _mask(spec, rel, current=cur)[3]
    rel[3, 0] = hi + P.hysteresis_m + 0.1
    assert not _mask(spec, rel, current=cur)[3]
    unknown = base.copy()
    unknown[3] = np.nan
    assert _mask(spec, unknown, current=cur)[3]
    assert not _mask(spec, unknown)[3]


# ---- the table ----------------------------------------------------------------------------


def _st(aid: int, seq: int, phase: Phase = Phase.FORMATION) -> AgentState:
    return AgentState(aid, seq, time.time_ns(), (1.0, 2.0, 3.0), (0.0, 0.0, 0.0), phase)


def test_far_thresholds_until_the_first_full_rate_sample() -> None:
    ms = 1_000_000
    t = NeighbourTable([2], own_id=1, stale_after_ns=250 * ms, lost_after_ns=1000 * ms)
    assert t.offer(2, encode_state(_st(2, 1)), rx_ns=0)
    assert t.view(2, now_ns=300 * ms).status == PeerStatus.STALE
    t.set_far(2, True, 200 * ms)
    v = t.view(2, now_ns=300 * ms)
    assert v.status == PeerStatus.FRESH and v.slow
    assert t.view(2, now_ns=451 * ms).status == PeerStatus.STALE
    assert t.view(2, now_ns=1201 * ms).status == PeerStatus.LOST
    # back to the full rate: the far sample keeps its far thresholds ...
    t.set_far(2, False)
    assert t.view(2, now_ns=300 * ms).slow
    assert t.offer(2, encode_state(_st(2, 2)), rx_ns=400 * ms, full_rate=False)
    assert t.view(2, now_ns=650 * ms).status == PeerStatus.FRESH  # still far thresholds
    # ... until a full-rate sample arrives
    assert t.offer(2, encode_state(_st(2, 3)), rx_ns=700 * ms, full_rate=True)
    v = t.view(2, now_ns=960 * ms)
    assert not v.slow and v.status == PeerStatus.STALE


# ---- real Zenoh ---------------------------------------------------------------------------


def _cfg(aid: int, base: int, n: int = 3, far_hz: float = 5.0) -> MeshConfig:
    return MeshConfig(
        prefix="ftiers", mission=f"m{base}", agent_id=aid,
        listen=[f"tcp/127.0.0.1:{base + aid - 1}"],
        connect=[f"tcp/127.0.0.1:{base + j - 1}" for j in range(1, n + 1) if j != aid],
        far_rate_hz=far_hz,
    )  # fmt: skip


def _pump(meshes: dict[int, Mesh], seconds: float, rate_hz: float = 50.0,
          phase: dict[int, Phase] | None = None, probe=None) -> None:
    """Publish every mesh's state at ``rate_hz`` for ``seconds`` (a deadline schedule)."""
    period = 1.0 / rate_hz
    t_next = time.monotonic()
    t_end = t_next + seconds
    while time.monotonic() < t_end:
        for aid, m in meshes.items():
            ph = (phase or {}).get(aid, Phase.FORMATION)
            m.publish(m.next_state((float(aid), 0.0, 3.0), (0.0, 0.0, 0.0), ph, Health.NONE))
        if probe is not None:
            probe()
        t_next += period
        time.sleep(max(0.0, t_next - time.monotonic()))


@pytest.fixture
def trio():
    base = 19600
    m1 = Mesh(_cfg(1, base), [2, 3], full_rate_ids=[2])
    m2 = Mesh(_cfg(2, base), [1, 3])
    m3 = Mesh(_cfg(3, base), [1, 2])
    try:
        assert m1.wait_for_peers([2, 3], 10.0) == {2, 3}
        assert m2.wait_for_peers([1, 3], 10.0) == {1, 3}
        assert m3.wait_for_peers([1, 2], 10.0) == {1, 2}
        time.sleep(0.3)  # subscriptions propagated
        yield m1, m2, m3
    finally:
        for m in (m1, m2, m3):
            m.close()


def test_a_far_agent_arrives_at_the_far_rate_and_a_near_one_at_the_full_rate(trio) -> None:
    m1, m2, m3 = trio
    assert m1.full_rate_ids == frozenset({2}) and m1.far_rate_hz == 5.0
    statuses: list[PeerStatus] = []

    def probe() -> None:
        v = m1.table()[3]
        if v.state is not None:
            statuses.append(v.status)

    _pump({2: m2, 3: m3}, 0.3)
    c0, p2, p3 = m1.counters, m2.counters["published"], m3.counters["published_slow"]
    _pump({2: m2, 3: m3}, 2.0, probe=probe)
    time.sleep(0.05)
    c1 = m1.counters
    full = c1["received_full"] - c0["received_full"]
    slow = c1["received_slow"] - c0["received_slow"]
    sent_full = m2.counters["published"] - p2  # agent 2: every state, ~100 in 2 s
    sent_slow = m3.counters["published_slow"] - p3  # agent 3's far-rate key: 5 Hz, ~10
    # the far key is on a wall-clock schedule (5 Hz); a starved pump that catches up in a burst
    # publishes many full-rate states in little time, so fewer far ones on a loaded machine
    assert sent_full >= 60 and 3 <= sent_slow <= 12, (sent_full, sent_slow)
    assert 0.9 * sent_full <= full <= sent_full, (full, sent_full)  # only agent 2's stream
    assert sent_slow - 1 <= slow <= sent_slow, (slow, sent_slow)  # only agent 3's far one
    # between its far samples agent 3 stays FRESH (its normal gap is a far period), marked slow
    # (a starved publisher, on a loaded machine, makes a far sample late now and then)
    fresh = sum(s == PeerStatus.FRESH for s in statuses)
    assert statuses and fresh >= 0.9 * len(statuses), (fresh, len(statuses))
    assert m1.table()[3].slow and not m1.table()[2].slow


def test_switching_a_far_agent_to_the_full_rate_is_bounded(trio) -> None:
    m1, m2, m3 = trio
    _pump({2: m2, 3: m3}, 0.5)
    assert m1.table()[3].slow
    seen: list[float] = []
    t_switch = [0.0]

    def probe() -> None:
        if t_switch[0] and not seen and not m1.table()[3].slow:
            seen.append(time.monotonic() - t_switch[0])

    t_switch[0] = time.monotonic()
    assert m1.set_full_rate([2, 3]) == 1
    c0, p3 = m1.counters, m3.counters["published"]
    _pump({2: m2, 3: m3}, 1.0, probe=probe)
    time.sleep(0.05)
    c1 = m1.counters
    assert m1.full_rate_ids == frozenset({2, 3})
    assert seen and seen[0] < SWITCH_S * 3, seen  # 0.01-0.03 s on an idle machine
    assert c1["received_slow"] - c0["received_slow"] <= 1
    sent3 = m3.counters["published"] - p3
    # both at the full rate now: about twice agent 3's count (less its first few samples)
    assert c1["received_full"] - c0["received_full"] >= 1.6 * sent3, (c1, sent3)
    assert c1["rate_switches"] == 1
    # and back: agent 3 far again, at the far rate
    assert m1.set_full_rate([2]) == 1
    _pump({2: m2, 3: m3}, 0.3)
    c2, p3 = m1.counters, m3.counters["published_slow"]
    _pump({2: m2, 3: m3}, 1.0)
    time.sleep(0.05)
    c3 = m1.counters
    sent = m3.counters["published_slow"] - p3
    assert 4 <= sent <= 6 and sent - 1 <= c3["received_slow"] - c2["received_slow"] <= sent
    assert m1.table()[3].slow and m1.table()[3].status == PeerStatus.FRESH


def test_a_far_agent_phase_change_arrives_without_the_far_delay(trio) -> None:
    m1, m2, m3 = trio
    _pump({2: m2, 3: m3}, 0.5)
    assert m1.table()[3].state.phase == Phase.FORMATION
    got: list[float] = []
    t0 = [0.0]

    def probe() -> None:
        st = m1.table()[3].state
        if t0[0] and not got and st is not None and st.phase == Phase.LAND:
            got.append(time.monotonic() - t0[0])

    _pump({2: m2, 3: m3}, 0.11)  # off the far schedule's phase
    t0[0] = time.monotonic()
    _pump({2: m2, 3: m3}, 0.5, phase={3: Phase.LAND}, probe=probe)
    assert got and got[0] < 0.1, got  # one full-rate period or so, not up to 0.2 s


def test_without_a_far_rate_every_agent_is_full_rate() -> None:
    base = 19620
    m1 = Mesh(_cfg(1, base, 2, far_hz=0.0), [2], full_rate_ids=[])
    m2 = Mesh(_cfg(2, base, 2, far_hz=0.0), [1])
    try:
        assert m1.wait_for_peers([2], 10.0) == {2}
        assert m1.full_rate_ids == frozenset({2}) and m1.set_full_rate([]) == 0
        time.sleep(0.3)
        _pump({2: m2}, 1.0)
        time.sleep(0.05)
        c = m1.counters
        sent = m2.counters["published"]
        assert c["received_full"] >= 0.9 * sent and sent >= 20 and c["received_slow"] == 0
        assert m2.counters["published_slow"] == 0
    finally:
        m1.close()
        m2.close()
