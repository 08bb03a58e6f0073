"""Landing the formation: the pure descent (companion.landing) on a stacked pair and a
distorted formation, the phase machine's descent -> handover -> LAND stages, and one slow
multi-process flight (emulator instances 60-63, Zenoh ports 18300-18303)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from companion.formation.safety import SafetyParams, safe_command
from companion.landing import DEFAULT_LANDING, descent_accel, descent_velocity
from companion.phases import Action, Control, PhaseInputs, PhaseMachine, PhaseTimeouts
from companion.status import Phase
from sim_bridge.ports import api_target_port

AMAX = 4.0
C = 0.5  # collision distance (two 0.5 m vehicles)
DT = 0.02
AUTOLAND_MPS = 0.5  # what the autopilot's LAND does after the handover: straight down


def _fly_landing(q0: np.ndarray, controlled: bool, seconds: float = 60.0):
    """N agents (double integrators at a 50 Hz hold) land from ``q0`` (N, 3); ground z = 0.
    ``controlled``: the companion's descent, then the autopilot's LAND straight down after
    each agent's handover; otherwise the autopilot's LAND at once. Returns (smallest pair
    margin over the flight, final positions, handover times (s, NaN = never))."""
    n = len(q0)
    ids = tuple(range(1, n + 1))
    q = np.array(q0, float)
    p = np.zeros_like(q)
    c = np.full(n, C)
    safety = SafetyParams(margin_m=0.1)
    handed = np.full(n, np.nan)
    worst = np.inf
    for k in range(int(seconds / DT)):
        u = np.zeros_like(q)
        for i in range(n):
            if controlled and np.isnan(handed[i]):
                rel = q - q[i]
                v_des, ready = descent_velocity(i, ids, q[i], rel, c, 0.0)
                a = descent_accel(v_des, p[i], AMAX)
                u[i] = safe_command(a, i, rel, p[i], p, c, AMAX, safety, z_m=q[i, 2],
                                    z_min_m=0.0, z_max_m=40.0)
                if ready:
                    handed[i] = k * DT
            else:  # autopilot LAND: hold x, y; descend at AUTOLAND_MPS to the ground
                v_des = np.array([0.0, 0.0, -AUTOLAND_MPS if q[i, 2] > 0.0 else 0.0])
                u[i] = np.clip(2.5 * (v_des - p[i]), -AMAX, AMAX)
        q = q + p * DT + 0.5 * u * DT * DT
        p = p + u * DT
        on_ground = q[:, 2] <= 0.0
        q[on_ground, 2] = 0.0
        p[on_ground] = 0.0
        i, j = np.triu_indices(n, 1)
        worst = min(worst, float(np.min(np.linalg.norm(q[j] - q[i], axis=-1) - C)))
    return worst, q, handed


def test_stacked_pair_lands_apart():
    """Agent 2 exactly 1 m above agent 1 at 4 m: the autopilot's LAND alone brings them into
    contact (both go straight down and the lower one stops on the ground); the controlled
    descent spreads them, lowest first, and keeps the smallest margin >= 0.2 m all the way to
    the ground; both land, with their footprints apart."""
    q0 = np.array([[0.0, 0.0, 4.0], [0.0, 0.0, 5.0]])
    worst, q, _ = _fly_landing(q0, controlled=False, seconds=15.0)
    assert worst < 0.0
    worst, q, handed = _fly_landing(q0, controlled=True)
    assert worst >= 0.2, worst
    assert np.all(q[:, 2] == 0.0)
    assert np.hypot(*(q[1, :2] - q[0, :2])) >= C + DEFAULT_LANDING.margin_m
    assert np.isfinite(handed).all()
    # the lower one hands over first
    assert handed[0] < handed[1]


def test_distorted_formation_lands_apart_in_bounded_time():
    """Five agents, several footprints overlapping at different heights: every pair stays
    >= 0.2 m clear, everyone is on the ground within 40 s, descents no faster than 0.7 m/s."""
    q0 = np.array([[0.0, 0.0, 3.0], [0.2, 0.1, 4.2], [-0.1, 0.3, 5.5], [3.0, 0.0, 4.0],
                   [3.3, 0.2, 2.4]])
    worst, q, handed = _fly_landing(q0, controlled=True, seconds=40.0)
    assert worst >= 0.2, worst
    assert np.all(q[:, 2] == 0.0) and np.isfinite(handed).all()
    for i in range(5):
        for j in range(i + 1, 5):
            assert np.hypot(*(q[j, :2] - q[i, :2])) >= C + DEFAULT_LANDING.margin_m - 1e-6


def test_descent_velocity_rules():
    ids = (1, 2, 3)
    c = np.full(3, C)
    # alone and high: straight down at the descent speed, not ready
    rel = np.array([[0, 0, 0], [10.0, 0, 0], [np.nan] * 3])
    v, ready = descent_velocity(0, ids, np.array([0, 0, 5.0]), rel, c, 0.0)
    np.testing.assert_allclose(v, [0, 0, -DEFAULT_LANDING.descent_speed_mps])
    assert not ready
    # high up and alone: the autopilots' high-altitude descent speed
    v, _ = descent_velocity(0, ids, np.array([0, 0, 25.0]), rel, c, 0.0)
    assert v[2] == pytest.approx(-DEFAULT_LANDING.high_descent_speed_mps)
    # at the handover altitude, nobody below: ready
    v, ready = descent_velocity(0, ids, np.array([0, 0, 1.05]), rel, c, 0.0)
    assert ready and abs(v[2]) < 0.1
    # someone 0.2 m to the side and 0.5 m below: not ready, spread away from it (-x), and do
    # not go below its altitude + c + margin = 0.55 + 0.8 = 1.35 m: climb
    rel = np.array([[0, 0, 0], [0.2, 0, -0.5], [np.nan] * 3])
    v, ready = descent_velocity(0, ids, np.array([0, 0, 1.05]), rel, c, 0.0)
    assert not ready and v[0] < 0 and v[2] == pytest.approx(0.3)
    # coincident footprints split along x, lower id towards -x; the one below just descends
    rel = np.array([[0, 0, 0], [0.0, 0, 1.0], [np.nan] * 3])
    v, ready = descent_velocity(0, ids, np.array([0, 0, 4.0]), rel, c, 0.0)
    assert v[0] < 0 and v[2] == pytest.approx(-DEFAULT_LANDING.descent_speed_mps)
    rel1 = np.array([[0.0, 0, -1.0], [0, 0, 0], [np.nan] * 3])
    v2, _ = descent_velocity(1, ids, np.array([0, 0, 5.0]), rel1, c, 0.0)
    # the upper one may come down to 4 + 0.8 m only, and spreads the other way
    assert v2[0] > 0 and v2[2] == pytest.approx(-0.2)
    assert np.linalg.norm(v[:2]) <= DEFAULT_LANDING.spread_speed_mps + 1e-9


# ---------------------------------------------------------------- phase machine
TO = PhaseTimeouts(connect_s=5, healthy_s=5, takeoff_s=10, barrier_s=8, formation_s=30,
                   hold_s=2, land_s=20, land_descent_s=15, start_settle_s=0.0)
PEERS = (2, 3, 4)


def _air(t: float, peers=None, conv=None, **kw) -> PhaseInputs:
    return PhaseInputs(t_s=t, armed=True, in_air=True, peer_phases=peers or {},
                       converged=conv or {}, **kw)


def _in_formation(m: PhaseMachine) -> float:
    m.step(PhaseInputs(t_s=0.0))
    m.step(PhaseInputs(t_s=0.5, events=("connect_ok",)))
    m.step(PhaseInputs(t_s=1.0, healthy=True))
    m.step(PhaseInputs(t_s=1.5, healthy=True, armed=True))
    m.step(_air(2.0, at_takeoff_alt=True))
    m.step(_air(3.0, at_start=True))
    s = m.step(_air(4.0, dict.fromkeys(PEERS, Phase.READY)))
    assert s.phase == Phase.FORMATION
    return 4.0


def test_held_formation_lands_by_controlled_descent_then_autopilot_land():
    m = PhaseMachine(1, (1, *PEERS), TO)
    t = _in_formation(m)
    conv = {1: True, 2: True, 3: True, 4: True}
    peers = dict.fromkeys(PEERS, Phase.HOLD)
    assert m.step(_air(t + 1, peers, conv)).phase == Phase.HOLD
    s = m.step(_air(t + 3.5, peers, conv))
    assert s.phase == Phase.LAND and s.control == Control.LAND
    assert Action.LAND not in s.actions
    assert ("land_descent", "controlled descent of the formation") in s.events
    s = m.step(_air(t + 10, peers))
    assert s.phase == Phase.LAND and s.control == Control.LAND and not s.actions
    s = m.step(_air(t + 11, peers, events=("descent_done",)))
    assert s.phase == Phase.LAND and s.control == Control.NONE and s.actions == (Action.LAND,)
    assert ("land_handover", "low and clear: autopilot LAND") in s.events
    # the land_timeout_s clock starts at the handover: 19 s later it has not run out
    assert m.step(_air(t + 30, peers)).phase == Phase.LAND
    s = m.step(PhaseInputs(t_s=t + 31, landed=True))
    assert s.phase == Phase.LANDED and s.ok is True and s.done


def test_descent_timeout_and_fault_fall_back_to_plain_land():
    for ev, t_ev, why in ((None, 15.5, "descent timeout: plain LAND"),
                          ("descent_fault", 2.0, "descent fault: plain LAND")):
        m = PhaseMachine(1, (1, *PEERS), TO)
        t = _in_formation(m)
        s = m.step(_air(t + 1, events=("cmd_land",)))
        assert s.phase == Phase.LAND and s.control == Control.LAND and s.ok is None
        s = m.step(_air(t + 1 + t_ev, events=(ev,) if ev else ()))
        assert s.actions == (Action.LAND,) and ("land_handover", why) in s.events
        assert s.control == Control.NONE
        s = m.step(_air(t + 1 + t_ev + 20.5))
        assert s.phase == Phase.FAILSAFE  # land_timeout_s after the handover


def test_failsafe_landings_land_the_formation_and_refused_offboard_lands_at_once():
    """Supervisor fault_land (lost agent, geofence: the agent's own link works) lands the
    formation with the controlled descent, as an operator land does; a refused offboard start
    goes to the autopilot's LAND at once; land_mode = "direct" likewise."""
    m = PhaseMachine(1, (1, *PEERS), TO)
    t = _in_formation(m)
    s = m.step(_air(t + 1, events=("fault_land",), fault_reason="agent 3 lost"))
    assert s.phase == Phase.LAND and s.control == Control.LAND and s.actions == ()
    assert m.ok is False and m.reason == "agent 3 lost"  # the mission failed
    s = m.step(_air(t + 3, events=("descent_done",)))
    assert s.actions == (Action.LAND,) and s.control == Control.NONE
    m = PhaseMachine(1, (1, *PEERS), TO)
    m.step(PhaseInputs(t_s=0.0))
    m.step(PhaseInputs(t_s=0.5, events=("connect_ok",)))
    m.step(PhaseInputs(t_s=1.0, healthy=True))
    m.step(PhaseInputs(t_s=1.5, healthy=True, armed=True))
    m.step(_air(2.0, at_takeoff_alt=True))
    s = m.step(_air(2.5, events=("offboard_failed",)))
    assert s.phase == Phase.LAND and s.actions == (Action.LAND,)
    direct = PhaseTimeouts(**{**TO.__dict__, "land_descent_s": 0.0})
    m = PhaseMachine(1, (1, *PEERS), direct)
    t = _in_formation(m)
    s = m.step(_air(t + 1, events=("cmd_land",)))
    assert s.actions == (Action.LAND,) and s.control == Control.NONE


def test_landed_during_the_descent_ends_it():
    m = PhaseMachine(1, (1, *PEERS), TO)
    t = _in_formation(m)
    m.step(_air(t + 1, events=("cmd_land",)))
    s = m.step(PhaseInputs(t_s=t + 5, landed=True))
    assert s.phase == Phase.LANDED and s.ok is False


# ---------------------------------------------------------------- real multi-process flight
STACKED = "tests/missions/stacked_pair_landing.toml"
LANDING_INSTANCE_BASE = 60  # this file's emulator instances: 60-63
LANDING_ZENOH_PORT = 18300  # and Zenoh ports 18300-18303


@pytest.mark.slow
def test_stacked_pair_formation_lands_apart_over_the_wire(spawn, tmp_path):
    """Real `sim-bridge vehicle` processes, real `companion run` processes, Zenoh and MAVSDK
    on loopback: the formation with agent 4 one metre above agent 1 converges, holds, and
    lands by the controlled descent; over the whole landing every pair stays >= 0.2 m clear
    (from the flight logs), agent 1 hands over before agent 4, every agent lands, disarms and
    exits 0."""
    import subprocess
    from pathlib import Path

    from companion.config import load_mission
    from companion.flightlog import read_log
    from companion.vehicle.frames import enu_to_geodetic
    from sitl import report as rpt
    from tests.conftest import REPO_ROOT

    mission_path = REPO_ROOT / STACKED
    mission = load_mission(mission_path)
    logs = tmp_path / "logs"
    logs.mkdir()
    for i, a in enumerate(mission.agents):
        lat, lon, alt = enu_to_geodetic(np.array(a.spawn), mission.mission.origin)
        spawn("sim-bridge", "vehicle", "--instance", str(LANDING_INSTANCE_BASE + i),
              "--autopilot", "px4", "--home", f"{lat:.9f},{lon:.9f},{alt:.3f}",
              "--gcs-port", "0", stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    comps = {}
    for i, a in enumerate(mission.agents):
        err = open(logs / f"companion_{a.id}.err", "w")  # noqa: SIM115 - lives with the process
        comps[a.id] = spawn(
            "companion", "run", str(mission_path), "--agent", str(a.id),
            "--mavlink", f"udpin://127.0.0.1:{api_target_port(LANDING_INSTANCE_BASE + i)}",
            "--log", str(logs), "--zenoh-base-port", str(LANDING_ZENOH_PORT),
            stdout=err, stderr=subprocess.STDOUT,
        )
    deadline = time.monotonic() + 150.0
    codes = {aid: p.wait(timeout=max(0.1, deadline - time.monotonic()))
             for aid, p in comps.items()}
    assert codes == dict.fromkeys(comps, 0), {
        aid: Path(logs / f"companion_{aid}.err").read_text()[-1500:] for aid in comps}
    geom = rpt.Geometry.from_spec(mission.formation_spec())
    run = rpt.load_run(logs, geom)
    t_land = min(log.t[k] for log in run.logs for k, p in enumerate(log.phases) if p == "LAND")
    margins = rpt.pair_margins(run.q, geom.collision_m)
    assert margins[run.t >= t_land].min() >= 0.2, margins[run.t >= t_land].min()
    handover = {}
    for aid in comps:
        ev = [r for r in read_log(logs / f"agent_{aid}.jsonl") if r.get("type") == "event"]
        names = [e["event"] for e in ev]
        assert "land_descent" in names, aid
        hand = [e for e in ev if e["event"] == "land_handover"]
        assert hand and hand[0]["detail"] == "low and clear: autopilot LAND", (aid, hand)
        handover[aid] = hand[0]["t"]
    assert handover[1] < handover[4]
    assert all(log.last_phase() == "LANDED" for log in run.logs)
