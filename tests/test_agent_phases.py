"""Unit tests of the mission phase machine (pure, no sockets)."""

from __future__ import annotations

from pathlib import Path

from companion.phases import Action, Control, PhaseInputs, PhaseMachine, PhaseTimeouts
from companion.status import Phase

TO = PhaseTimeouts(
    connect_s=5, healthy_s=5, takeoff_s=10, barrier_s=8, formation_s=30, hold_s=2, land_s=20,
    land_descent_s=0.0,  # land_mode = "direct": the controlled descent has its own tests
    start_settle_s=0.0,  # READY at once at the start point (test_settle_at_the_start_... below)
)
PEERS = (2, 3, 4)


def _machine() -> PhaseMachine:
    return PhaseMachine(1, (1, *PEERS), TO)


def _fly_to_ready(m: PhaseMachine) -> float:
    s = m.step(PhaseInputs(t_s=0.0))
    assert s.phase == Phase.CONNECT and Action.CONNECT in s.actions
    s = m.step(PhaseInputs(t_s=0.5, events=("connect_ok",)))
    assert s.phase == Phase.WAIT_HEALTHY and Action.WAIT_HEALTHY in s.actions
    s = m.step(PhaseInputs(t_s=1.0, healthy=True))
    assert s.phase == Phase.ARM and Action.ARM in s.actions
    s = m.step(PhaseInputs(t_s=1.5, healthy=True, armed=True))
    assert s.phase == Phase.TAKEOFF and Action.TAKEOFF in s.actions and s.control == Control.NONE
    s = m.step(PhaseInputs(t_s=2.0, armed=True, in_air=True))
    assert s.phase == Phase.TAKEOFF
    s = m.step(PhaseInputs(t_s=4.0, armed=True, in_air=True, at_takeoff_alt=True))
    assert s.phase == Phase.GOTO_START and Action.START_OFFBOARD in s.actions
    assert s.control == Control.GOTO_START
    s = m.step(PhaseInputs(t_s=5.0, armed=True, in_air=True, at_start=True))
    assert s.phase == Phase.READY and s.control == Control.GOTO_START
    return 5.0


def _air(t: float, peers: dict, conv: dict | None = None, **kw) -> PhaseInputs:
    return PhaseInputs(
        t_s=t, armed=True, in_air=True, peer_phases=peers, converged=conv or {}, **kw
    )


def test_settle_at_the_start_point_before_ready():
    """READY only after start_settle_s continuously near the start point: passing through it
    does not count, leaving it restarts the clock, a noisy speed test does not (the speed
    must only be low at the step that ends the settling)."""
    m = PhaseMachine(1, (1, *PEERS), PhaseTimeouts(**{**TO.__dict__, "start_settle_s": 2.0}))
    m.step(PhaseInputs(t_s=0.0))
    m.step(PhaseInputs(t_s=0.5, events=("connect_ok",)))
    m.step(PhaseInputs(t_s=1.0, healthy=True))
    m.step(PhaseInputs(t_s=1.5, healthy=True, armed=True))
    s = m.step(PhaseInputs(t_s=2.0, armed=True, in_air=True, at_takeoff_alt=True))
    assert s.phase == Phase.GOTO_START
    near = {"near_start": True}
    assert m.step(_air(3.0, {}, at_start=True, **near)).phase == Phase.GOTO_START
    assert m.step(_air(4.0, {})).phase == Phase.GOTO_START  # moved off it: clock restarts
    assert m.step(_air(4.5, {}, at_start=True, **near)).phase == Phase.GOTO_START
    assert m.step(_air(5.5, {}, **near)).phase == Phase.GOTO_START  # speed noise: still near
    assert m.step(_air(6.4, {}, at_start=True, **near)).phase == Phase.GOTO_START  # 1.9 s
    assert m.step(_air(6.5, {}, **near)).phase == Phase.GOTO_START  # 2 s but too fast now
    assert m.step(_air(6.52, {}, at_start=True, **near)).phase == Phase.READY  # settled


def test_nominal_mission_completes_ok():
    m = _machine()
    t = _fly_to_ready(m)
    # barrier: waits while one peer is still going to its start
    peers = {2: Phase.READY, 3: Phase.GOTO_START, 4: Phase.FORMATION}
    assert m.step(_air(t + 1, peers)).phase == Phase.READY
    peers = {2: Phase.READY, 3: Phase.READY, 4: Phase.FORMATION}
    s = m.step(_air(t + 2, peers))
    assert s.phase == Phase.FORMATION and s.control == Control.FORMATION
    assert ("barrier", "every agent READY") in s.events
    conv = {1: True, 2: True, 3: True, 4: True}
    peers = dict.fromkeys(PEERS, Phase.FORMATION)
    s = m.step(_air(t + 5, peers, conv))
    assert s.phase == Phase.HOLD and s.control == Control.FORMATION
    # convergence lost -> back to formation, the hold restarts
    s = m.step(_air(t + 6, peers, {**conv, 3: False}))
    assert s.phase == Phase.FORMATION
    s = m.step(_air(t + 7, peers, conv))
    assert s.phase == Phase.HOLD
    s = m.step(_air(t + 8.9, peers, conv))
    assert s.phase == Phase.HOLD
    s = m.step(_air(t + 9.1, peers, conv))
    assert s.phase == Phase.LAND and Action.LAND in s.actions and s.control == Control.NONE
    s = m.step(PhaseInputs(t_s=t + 15, armed=True, in_air=False, landed=True))
    assert s.phase == Phase.LAND  # still armed
    s = m.step(PhaseInputs(t_s=t + 16, armed=False, landed=True))
    assert s.phase == Phase.LANDED and s.done and s.ok is True


def test_peer_that_finished_its_hold_ends_ours_with_success():
    m = _machine()
    t = _fly_to_ready(m)
    m.step(_air(t + 1, dict.fromkeys(PEERS, Phase.READY)))
    conv = {1: True, 2: True, 3: True, 4: True}
    m.step(_air(t + 2, dict.fromkeys(PEERS, Phase.HOLD), conv))
    s = m.step(_air(t + 3, {2: Phase.LAND, 3: Phase.HOLD, 4: Phase.HOLD}, conv))
    assert s.phase == Phase.LAND
    assert m.ok is True


def test_peer_leaving_the_formation_fails_the_mission():
    m = _machine()
    t = _fly_to_ready(m)
    m.step(_air(t + 1, dict.fromkeys(PEERS, Phase.READY)))
    s = m.step(_air(t + 2, {2: Phase.FORMATION, 3: Phase.FAILSAFE, 4: Phase.FORMATION}))
    assert s.phase == Phase.LAND and m.ok is False and "agent 3" in m.reason


def test_barrier_timeout_lands_and_fails():
    m = _machine()
    t = _fly_to_ready(m)
    assert m.step(_air(t + 7.9, {2: Phase.READY})).phase == Phase.READY
    s = m.step(_air(t + 8.1, {2: Phase.READY}))
    assert s.phase == Phase.LAND and m.ok is False and "barrier timeout" in m.reason
    assert "[3, 4]" in m.reason


def test_formation_duration_bounds_formation_and_hold():
    m = _machine()
    t = _fly_to_ready(m)
    m.step(_air(t + 1, dict.fromkeys(PEERS, Phase.READY)))
    s = m.step(_air(t + 1 + 29.9, dict.fromkeys(PEERS, Phase.FORMATION)))
    assert s.phase == Phase.FORMATION
    s = m.step(_air(t + 1 + 30.1, dict.fromkeys(PEERS, Phase.FORMATION)))
    assert s.phase == Phase.LAND and m.ok is False


def test_connect_timeout_aborts_without_flying():
    m = _machine()
    m.step(PhaseInputs(t_s=0.0))
    assert m.step(PhaseInputs(t_s=4.9)).phase == Phase.CONNECT
    s = m.step(PhaseInputs(t_s=5.1))
    assert s.phase == Phase.ABORTED and s.done and s.ok is False and s.actions == ()


def test_healthy_and_arm_timeouts_abort():
    m = _machine()
    m.step(PhaseInputs(t_s=0.0))
    m.step(PhaseInputs(t_s=0.1, events=("connect_ok",)))
    s = m.step(PhaseInputs(t_s=5.2))
    assert s.phase == Phase.ABORTED and s.ok is False and "healthy" in s.reason
    m = _machine()
    m.step(PhaseInputs(t_s=0.0))
    m.step(PhaseInputs(t_s=0.1, events=("connect_ok",)))
    m.step(PhaseInputs(t_s=0.2, healthy=True))
    s = m.step(PhaseInputs(t_s=0.3, healthy=True, events=("arm_failed",)))
    assert s.phase == Phase.ABORTED and s.ok is False


def test_takeoff_and_goto_timeouts_land():
    m = _machine()
    for t, kw in ((0.0, {}), (0.1, {"events": ("connect_ok",)}), (0.2, {"healthy": True})):
        m.step(PhaseInputs(t_s=t, **kw))
    m.step(PhaseInputs(t_s=0.3, armed=True))
    assert m.phase == Phase.TAKEOFF
    s = m.step(PhaseInputs(t_s=10.4, armed=True, in_air=True))
    assert s.phase == Phase.LAND and s.ok is None and m.ok is False
    m = _machine()
    _fly_to_ready(m)  # reaches READY at 5.0; new machine for goto
    m = _machine()
    for t, kw in ((0.0, {}), (0.1, {"events": ("connect_ok",)}), (0.2, {"healthy": True})):
        m.step(PhaseInputs(t_s=t, **kw))
    m.step(PhaseInputs(t_s=0.3, armed=True))
    m.step(PhaseInputs(t_s=1.0, armed=True, in_air=True, at_takeoff_alt=True))
    assert m.phase == Phase.GOTO_START
    s = m.step(PhaseInputs(t_s=11.1, armed=True, in_air=True))
    assert s.phase == Phase.LAND and "start point" in m.reason


def test_operator_land_and_abort():
    m = _machine()
    t = _fly_to_ready(m)
    s = m.step(_air(t + 1, {}, events=("cmd_land",)))
    assert s.phase == Phase.LAND and Action.LAND in s.actions and m.ok is False
    assert m.reason == "operator land"
    m = _machine()
    t = _fly_to_ready(m)
    s = m.step(_air(t + 1, {}, events=("cmd_abort",)))
    assert s.phase == Phase.ABORTED and Action.HOLD in s.actions and s.done and s.ok is False
    # abort on the ground: nothing to hold
    m = _machine()
    m.step(PhaseInputs(t_s=0.0))
    s = m.step(PhaseInputs(t_s=0.1, events=("cmd_abort",)))
    assert s.phase == Phase.ABORTED and s.actions == ()


def test_supervisor_faults():
    m = _machine()
    t = _fly_to_ready(m)
    s = m.step(_air(t + 1, {}, events=("fault_land",), fault_reason="agent 2 lost"))
    assert s.phase == Phase.LAND and m.reason == "agent 2 lost"
    m = _machine()
    t = _fly_to_ready(m)
    s = m.step(_air(t + 1, {}, events=("fault_failsafe",), fault_reason="link_lost: x"))
    assert s.phase == Phase.FAILSAFE and s.done and s.ok is False and s.actions == ()


def test_land_timeout_is_a_failsafe():
    m = _machine()
    t = _fly_to_ready(m)
    m.step(_air(t + 1, {}, events=("cmd_land",)))
    s = m.step(_air(t + 21.5, {}))
    assert s.phase == Phase.FAILSAFE and s.ok is False
    assert any(e[0] == "land_timeout" for e in s.events)


def test_first_failure_cause_is_the_reason():
    m = _machine()
    t = _fly_to_ready(m)
    m.step(_air(t + 1, dict.fromkeys(PEERS, Phase.READY)))
    s = m.step(
        _air(t + 2, dict.fromkeys(PEERS, Phase.FORMATION), events=("mission_failed",),
             fault_reason="agent 4 lost")
    )  # fmt: skip
    assert s.phase == Phase.FORMATION  # the supervisor holds; the phase stays
    s = m.step(_air(t + 3, {2: Phase.LAND, 3: Phase.FORMATION, 4: Phase.FORMATION}))
    assert s.phase == Phase.LAND and m.ok is False and m.reason == "agent 4 lost"


def test_hold_then_land_succeeds_on_a_formation_as_good_as_a_gps_estimate_allows():
    """Every agent judges its own edges and volume with the mission's default criterion
    (companion.convergence, as the agent loop does) on an exact tetrahedron seen through a
    GPS-class estimate (0.2 m per-axis noise, 0.3 s correlation); the phase machine of agent 1
    reaches HOLD, holds 5 s and lands with success well inside duration_s. Under the old 1 %
    rule the same data never completes the hold (checked over 10 s: duration_s runs out)."""
    import math

    import numpy as np

    from companion.config import parse_mission
    from companion.convergence import ConvergenceRule, ConvergenceTracker
    from companion.guidance import own_errors

    path = Path(__file__).resolve().parent.parent / "configs" / "paper_tetrahedron.toml"
    mission = parse_mission(path.read_text(), str(path))
    spec = mission.formation_spec()
    target = np.array([[0.0, 0, 0], [2.0, 0, 0], [1.0, math.sqrt(3), 0],
                       [1.0, 1 / math.sqrt(3), 2 * math.sqrt(2 / 3)]]) + [0, 0, 5.0]
    for rule, should_land, duration in ((ConvergenceRule.from_phases(mission.phases), True, 60.0),
                                        (ConvergenceRule.relative(0.01, 0.02), False, 10.0)):
        timeouts = PhaseTimeouts(formation_s=duration, hold_s=5.0, land_descent_s=0.0,
                                 start_settle_s=0.0)
        rng = np.random.default_rng(11)
        trackers = [ConvergenceTracker(rule) for _ in range(4)]
        m = PhaseMachine(1, (1, *PEERS), timeouts)
        _fly_to_ready(m)
        m.step(_air(6.0, dict.fromkeys(PEERS, Phase.READY)))
        noise = rng.normal(0, 0.2, (4, 3))
        phi = math.exp(-0.02 / 0.3)
        t, s, hold_lost = 6.0, None, 0
        for k in range(int((duration + 1.0) / 0.02)):
            t = 6.0 + 0.02 * (k + 1)
            noise = phi * noise + math.sqrt(1 - phi * phi) * rng.normal(0, 0.2, (4, 3))
            q = target + noise
            conv = {}
            for a in range(4):
                conv[a + 1] = trackers[a].update(t, *own_errors(spec, a, q - q[a]))
            s = m.step(_air(t, {p: Phase.HOLD if m.phase == Phase.HOLD else Phase.FORMATION
                                for p in PEERS}, conv))
            hold_lost += any(n == ("phase", "HOLD -> FORMATION: convergence lost")
                             for n in s.events)
            if s.phase == Phase.LAND:
                break
        if should_land:
            assert s.phase == Phase.LAND and m.ok is True, (m.reason, hold_lost)
            assert t < 6.0 + 30.0
        else:
            assert m.ok is False and "not converged" in m.reason
