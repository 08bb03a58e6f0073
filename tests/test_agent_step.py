"""The agent step (observe -> decide -> act) against a fake vehicle link and a fake mesh.

The fakes stand in for the layer below (MAVSDK, Zenoh) only: the neighbour table inside the
fake mesh is the real :class:`companion.mesh.table.NeighbourTable`, the agent, phase machine,
supervisor, law, flown command and safety filter are the real ones. Each test runs in
milliseconds; the same paths over real UDP / Zenoh are flown by tests/test_agent_sitl.py.
"""

from __future__ import annotations

import asyncio
import copy
import dataclasses
import time
from pathlib import Path

import numpy as np
import pytest

from companion.agent import Agent, AgentMesh
from companion.config import load_mission
from companion.control.command import observer_step, view_formation_command
from companion.flightlog import read_log
from companion.formation.safety import safe_commands_view
from companion.mesh.messages import AgentState
from companion.mesh.table import NeighbourTable
from companion.phases import Action, Control
from companion.status import Health, Phase
from companion.step import Event, LogEvent, decide, observe
from companion.supervisor import Override
from companion.vehicle.link import LinkError, Telemetry, VehicleLink
from tests.conftest import REPO_ROOT

PAPER = REPO_ROOT / "configs" / "paper_tetrahedron.toml"
PERIOD_S = 0.02


class FakeLink:
    """A vehicle that does at once what it is told (take-off: it is at its start point)."""

    autopilot = "px4"

    def __init__(self, start: np.ndarray) -> None:
        self.start = np.array(start, float)
        self.pos = np.array(start, float) - np.array([0.0, 0.0, self.start[2]])
        self.vel = np.zeros(3)
        self.armed = self.in_air = self.offboard = False
        self.landed = True
        self.calls: list[str] = []
        self.setpoints: list[np.ndarray] = []
        self.refuse_setpoints = False
        self.fault_text: str | None = None
        self.pending_events: list[str] = []
        self.counters: dict[str, int] = {"accel_setpoints": 0}

    async def connect(self, timeout_s: float = 30.0) -> None:
        self.calls.append("connect")

    async def wait_healthy(self, timeout_s: float = 30.0) -> None:
        self.calls.append("wait_healthy")

    async def arm(self) -> None:
        self.calls.append("arm")
        self.armed = True

    async def disarm(self) -> None:
        self.calls.append("disarm")
        self.armed = False

    async def takeoff(self, alt_m: float) -> None:
        self.calls.append("takeoff")
        self.pos = self.start.copy()
        self.in_air, self.landed = True, False

    async def start_offboard(self) -> None:
        self.calls.append("start_offboard")
        self.offboard = True

    async def set_acceleration_enu(self, a_enu_mps2) -> None:
        if self.refuse_setpoints:
            raise LinkError("set_acceleration_enu: refused")
        self.setpoints.append(np.array(a_enu_mps2, float))
        self.counters["accel_setpoints"] += 1

    async def set_velocity_enu(self, v_enu_mps) -> None:
        self.calls.append("set_velocity_enu")

    async def neutralise(self) -> None:
        self.calls.append("neutralise")

    async def hold(self) -> None:
        self.calls.append("hold")

    async def land(self) -> None:
        self.calls.append("land")

    async def wait_landed_disarmed(self, timeout_s: float = 60.0) -> None:
        self.calls.append("wait_landed_disarmed")

    async def close(self) -> None:
        self.calls.append("close")

    def telemetry(self) -> Telemetry:
        return Telemetry(
            t_ns=time.monotonic_ns(), pos_enu_m=self.pos.copy(), vel_enu_mps=self.vel.copy(),
            attitude_rad=(0.0, 0.0, 0.0), armed=self.armed,
            flight_mode="OFFBOARD" if self.offboard else "HOLD", in_air=self.in_air,
            landed=self.landed, health_ok=True, offboard=self.offboard, local_position_ok=True,
        )

    def fault(self) -> str | None:
        return self.fault_text

    def events(self) -> list[str]:
        ev, self.pending_events = self.pending_events, []
        return ev


class FakeMesh:
    """The mesh's interface to the loop around a real NeighbourTable (no Zenoh)."""

    def __init__(self, agent_id: int, peers: tuple[int, ...], mission) -> None:
        t = mission.transport
        self.agent_id = agent_id
        self.neighbours = NeighbourTable(
            watch_ids=peers, own_id=agent_id, stale_after_ns=int(t.stale_after_ms) * 1_000_000,
            lost_after_ns=int(t.lost_after_ms) * 1_000_000,
        )
        self.published: list[AgentState] = []
        self.commands: list[str] = []
        self.counters: dict[str, int] = {}
        self._seq: dict[int, int] = {}

    def put(self, pid: int, pos, phase: Phase, health: Health = Health.LINK_OK,
            age_s: float = 0.0) -> None:
        """Agent ``pid``'s state as received ``age_s`` seconds ago."""
        self._seq[pid] = self._seq.get(pid, 0) + 1
        st = AgentState(pid, self._seq[pid], time.time_ns(), np.asarray(pos, float),
                        np.zeros(3), phase, health)
        self.neighbours.insert(st, rx_ns=time.monotonic_ns() - int(age_s * 1e9))

    def table(self, now_ns: int | None = None):
        return self.neighbours.views(now_ns)

    def poll_commands(self) -> list[str]:
        c, self.commands = self.commands, []
        return c

    def next_state(self, pos, vel, phase, health) -> AgentState:
        self._seq[self.agent_id] = self._seq.get(self.agent_id, 0) + 1
        return AgentState(self.agent_id, self._seq[self.agent_id], time.time_ns(),
                          np.asarray(pos, float), np.asarray(vel, float), phase, health)

    def publish(self, state: AgentState) -> None:
        self.published.append(state)

    def close(self) -> None:
        pass


@pytest.fixture(scope="module")
def mission():
    m = load_mission(PAPER)
    # READY at the first step at the start point (the settle time has its own phase test)
    m.phases = m.phases.model_copy(update={"start_settle_s": 0.0})
    return m


class Rig:
    """Agent 1 with the fakes; the peers sit in the target formation around its start."""

    def __init__(self, mission, log_dir: Path) -> None:
        self.mission = mission
        a1 = mission.agents[0]
        self.link = FakeLink(np.array(a1.start, float))
        ids = tuple(a.id for a in mission.agents)
        self.mesh = FakeMesh(a1.id, ids[1:], mission)
        self.agent = Agent(mission, a1.id, log_dir=log_dir, link=self.link, mesh=self.mesh)
        self.log_path = log_dir / f"agent_{a1.id}.jsonl"
        tgt = np.asarray(self.agent.cfg.spec.target_enu_m, float)
        start = np.array(a1.start, float)
        self.q = {a.id: start + tgt[i] - tgt[0] for i, a in enumerate(mission.agents)}
        self.peer_phase = Phase.READY
        self.peer_health = Health.LINK_OK
        self.stale: dict[int, float] = {}

    def publish_peers(self) -> None:
        for pid in self.agent.cfg.peers:
            self.mesh.put(pid, self.q[pid], self.peer_phase, self.peer_health,
                          age_s=self.stale.get(pid, 0.0))

    def step(self):
        """One loop step (peers refreshed first), then let the one-shot actions run."""
        async def go():
            self.publish_peers()
            done = await self.agent.step(time.monotonic(), PERIOD_S)
            for _ in range(5):
                await asyncio.sleep(0)
            return done
        done = asyncio.run(go())
        self.agent.state.steps += 1
        return done

    def fly_to(self, phase: Phase, max_steps: int = 40) -> list[Phase]:
        seen = [self.agent.phase]
        for _ in range(max_steps):
            if self.agent.phase == phase:
                return seen
            assert self.step() is None
            if self.agent.phase != seen[-1]:
                seen.append(self.agent.phase)
        raise AssertionError(f"not in {phase.name} after {max_steps} steps: {seen}")

    def log(self) -> list[dict]:
        return read_log(self.log_path)

    def events(self, name: str) -> list[dict]:
        return [r for r in self.log() if r["type"] == "event" and r["event"] == name]

    def flightsim_command(self, law_view: dict[int, np.ndarray | None], v_own, bias):
        """Agent 1's setpoint as the flight-model simulator computes it (every agent's row at
        once, companion.control.flightsim's calls): the law on ``law_view`` (None = not seen),
        the safety filter on every peer's position."""
        cfg = self.agent.cfg
        fs = cfg.flight
        ids = cfg.ids
        own = self.q[ids[0]]
        q_law = np.array([own if k == 0 else (law_view[p] if law_view[p] is not None
                                              else np.full(3, np.nan))
                          for k, p in enumerate(ids)])
        q_all = np.array([self.q[p] for p in ids])
        v = np.zeros((len(ids), 3))
        v[0] = v_own
        u = view_formation_command(cfg.spec, fs.gains, fs.params, q_law[None], q_law[None],
                                   v[None], v[None], bias, fs.anchor_m)
        u = safe_commands_view(q_all[None], q_all[None], v[None], v[None], u,
                               np.asarray(cfg.spec.collision_distance_m, float),
                               cfg.max_accel_mps2, fs.safety, cfg.geofence_min_alt_m,
                               cfg.geofence_max_alt_m)
        return u[0, 0]

    def observer_preview(self):
        """The flown command's observer output for the next step (on a copy of its state)."""
        cs = copy.deepcopy(self.agent.state.cmd_state)
        return observer_step(cs, self.link.pos, self.link.vel, PERIOD_S,
                             self.agent.cfg.flight.params)


@pytest.fixture
def rig(mission, tmp_path):
    return Rig(mission, tmp_path)


def test_the_mavsdk_link_and_the_fake_satisfy_the_link_protocol():
    from companion.vehicle.mavsdk_link import MavsdkLink

    assert isinstance(MavsdkLink("udpin://127.0.0.1:14999", (47.0, 8.0, 400.0)), VehicleLink)
    assert isinstance(FakeLink(np.zeros(3)), VehicleLink)
    assert not isinstance(object(), VehicleLink)


def test_the_fake_mesh_offers_what_the_loop_uses_of_the_real_one(mission):
    from companion.mesh.mesh import Mesh

    assert isinstance(FakeMesh(1, (2, 3, 4), mission), AgentMesh)
    assert all(hasattr(Mesh, n) for n in ("table", "poll_commands", "next_state", "publish",
                                          "close", "counters"))


def test_phases_advance_init_to_formation_through_the_link_calls(rig):
    seen = rig.fly_to(Phase.READY)
    assert seen == [Phase.INIT, Phase.CONNECT, Phase.WAIT_HEALTHY, Phase.ARM, Phase.TAKEOFF,
                    Phase.GOTO_START, Phase.READY]
    assert rig.link.calls == ["connect", "wait_healthy", "arm", "takeoff", "start_offboard"]
    # READY waits at the barrier while a peer is not READY yet ...
    rig.peer_phase = Phase.GOTO_START
    for _ in range(3):
        rig.step()
    assert rig.agent.phase == Phase.READY
    # ... and enters FORMATION on the step every peer is READY
    rig.peer_phase = Phase.READY
    rig.step()
    assert rig.agent.phase == Phase.FORMATION
    assert [e["detail"] for e in rig.events("barrier")] == ["every agent READY"]
    assert rig.events("phase")[-1]["detail"] == "READY -> FORMATION"
    # peers see the new phase in the state published on this very step
    assert rig.mesh.published[-1].phase == Phase.FORMATION
    np.testing.assert_allclose(rig.mesh.published[-1].pos_enu_m, rig.q[rig.agent.agent_id])


def test_formation_step_sends_the_law_of_the_neighbours_positions(rig):
    rig.fly_to(Phase.FORMATION)
    rig.peer_phase = Phase.FORMATION
    # agent 2 0.4 m further out along its edge: agent 1 is pulled towards it
    p2 = rig.agent.cfg.peers[0]
    edge = rig.q[p2] - rig.q[rig.agent.agent_id]
    n_edge = edge / np.linalg.norm(edge)
    u_prev = []
    for shift in (0.0, 0.4):
        rig.q[p2] = rig.q[rig.agent.agent_id] + edge + shift * n_edge
        v_own, bias = rig.observer_preview()
        sent_before = len(rig.link.setpoints)
        rig.step()
        assert len(rig.link.setpoints) == sent_before + 1  # one setpoint per step
        u = rig.link.setpoints[-1]
        expected = rig.flightsim_command({p: rig.q[p] for p in rig.agent.cfg.peers},
                                         v_own, bias)
        np.testing.assert_allclose(u, expected, atol=1e-9)
        u_prev.append(u)
    assert float(np.dot(u_prev[1] - u_prev[0], n_edge)) > 0.1
    state = [r for r in rig.log() if r["type"] == "state"][-1]
    assert state["phase"] == "FORMATION" and state["override"] == "none"
    np.testing.assert_allclose(state["u"], u_prev[1], atol=1e-9)
    assert state["compute_ms"] >= 0.0


def test_stale_neighbour_is_dropped_from_the_law_but_kept_by_the_safety_filter(rig):
    rig.fly_to(Phase.FORMATION)
    rig.peer_phase = Phase.FORMATION
    p3 = rig.agent.cfg.peers[1]
    rig.q[p3] = rig.q[p3] + np.array([0.3, -0.2, 0.1])  # moved, then its samples stop
    rig.step()
    rig.stale[p3] = 0.4  # older than stale_after_ms (250), younger than lost_after_ms (1000)
    v_own, bias = rig.observer_preview()
    rig.step()
    assert [e["detail"] for e in rig.events("neighbour_stale")] == [f"agent {p3} stale"]
    assert rig.agent.phase == Phase.FORMATION  # a stale agent is no fault by itself
    view = {p: (None if p == p3 else rig.q[p]) for p in rig.agent.cfg.peers}
    np.testing.assert_allclose(rig.link.setpoints[-1], rig.flightsim_command(view, v_own, bias),
                               atol=1e-9)
    fresh = rig.flightsim_command({p: rig.q[p] for p in rig.agent.cfg.peers}, v_own, bias)
    assert np.linalg.norm(rig.link.setpoints[-1] - fresh) > 1e-3  # its terms are gone
    state = [r for r in rig.log() if r["type"] == "state"][-1]
    assert state["override"] == "none"
    assert state["nbr_age_ms"][str(p3)] >= 400.0


def test_lost_neighbour_holds_the_position_then_lands(rig):
    """Pure core: the loss seen at t, then lost_hold_s (3 s) later, without waiting 3 s."""
    rig.fly_to(Phase.FORMATION)
    rig.peer_phase = Phase.FORMATION
    rig.step()
    cfg, st = rig.agent.cfg, rig.agent.state
    p4 = cfg.peers[2]
    now_ns, t_s = time.monotonic_ns(), time.monotonic()
    seq = [10_000]

    def obs_at(dt_s: float):
        """The observation dt_s after agent 4's last sample; the others keep publishing."""
        t_ns = now_ns + int(dt_s * 1e9)
        for pid in cfg.peers[:2]:
            seq[0] += 1
            rig.mesh.neighbours.insert(
                AgentState(pid, seq[0], time.time_ns(), rig.q[pid], np.zeros(3),
                           Phase.FORMATION, Health.LINK_OK), rx_ns=t_ns)
        tel = dataclasses.replace(rig.link.telemetry(), t_ns=t_ns)
        return observe(cfg, t_s + dt_s, t_ns, PERIOD_S, tel, rig.mesh.table(t_ns))

    o = obs_at(1.5)  # agent 4's last sample is 1.5 s old: lost (lost_after_ms = 1000)
    assert o.lost == {p4} and not o.stale
    assert np.isnan(o.rel_m[cfg.spec.index(p4)]).all()
    d = decide(cfg, st, o)
    assert d.override == Override.HOLD and d.phase == Phase.FORMATION
    assert ("neighbour_lost", f"agent {p4} lost in FORMATION", "FORMATION") in d.log_events
    assert d.setpoint_mps2 is not None
    hold_point = rig.q[cfg.agent_id]
    d = decide(cfg, st, obs_at(1.5 + 2.9))
    assert d.override == Override.HOLD and d.phase == Phase.FORMATION and not d.actions
    # at the hold point the hold command is the repulsion alone: small next to max_accel
    assert np.linalg.norm(d.setpoint_mps2) < 0.5 * cfg.max_accel_mps2
    np.testing.assert_allclose(st.supervisor._hold_point, hold_point)
    d = decide(cfg, st, obs_at(1.5 + 3.1))  # lost_hold_s = 3 s later: land, mission failed
    assert ("failsafe_land", f"agent {p4} lost: held 3 s", "FORMATION") in d.log_events
    # the formation lands with the controlled descent (own link fine), not straight down
    assert d.phase == Phase.LAND and d.control == Control.LAND and Action.LAND not in d.actions
    assert d.setpoint_mps2 is not None  # the descent is commanded from this step on
    assert st.machine.ok is False and st.machine.reason == f"agent {p4} lost"
    assert rig.agent.phase == Phase.LAND


def test_offboard_lost_stops_commanding_once_and_ends_in_failsafe(rig):
    rig.fly_to(Phase.FORMATION)
    rig.peer_phase = Phase.FORMATION
    rig.step()
    n_sent = len(rig.link.setpoints)
    rig.link.fault_text = "offboard_lost: mode changed to POSCTL"
    done = rig.step()
    assert rig.agent.phase == Phase.FAILSAFE
    assert done is not None and done[0] is False
    assert rig.link.calls.count("neutralise") == 1
    assert len(rig.link.setpoints) == n_sent  # nothing more is sent
    assert [e["detail"] for e in rig.events("offboard_lost")] == [rig.link.fault_text]


def test_refused_setpoint_is_logged_and_the_state_line_has_no_command(rig):
    rig.fly_to(Phase.FORMATION)
    rig.peer_phase = Phase.FORMATION
    sent = rig.agent.setpoints_sent
    rig.link.refuse_setpoints = True
    rig.step()
    rig.step()
    assert rig.agent.setpoints_sent == sent
    errors = rig.events(LogEvent.SETPOINT_ERROR)
    assert [e["detail"] for e in errors] == ["LinkError: set_acceleration_enu: refused"]
    assert [r for r in rig.log() if r["type"] == "state"][-1]["u"] is None
    # the observer's model input is zero: nothing of ours reached the vehicle
    assert np.array_equal(rig.agent.state.cmd_state.last_u, np.zeros(3))


def test_operator_land_starts_the_controlled_descent(rig):
    rig.fly_to(Phase.FORMATION)
    rig.peer_phase = Phase.FORMATION
    rig.mesh.commands.append("land")
    rig.step()
    assert [e["detail"] for e in rig.events("command")] == ["operator land"]
    assert rig.agent.phase == Phase.LAND and rig.agent.state.machine.descending
    n = len(rig.link.setpoints)
    rig.step()  # the descent streams setpoints: down, within the limit
    assert len(rig.link.setpoints) == n + 1
    u = rig.link.setpoints[-1]
    assert np.linalg.norm(u) <= rig.agent.cfg.max_accel_mps2 + 1e-9
    assert rig.agent.state.machine.ok is False  # the mission was cut short
    assert "land" not in rig.link.calls  # the autopilot's LAND comes at the hand-over


def test_link_events_are_logged_with_their_public_names(rig):
    rig.fly_to(Phase.GOTO_START)
    rig.link.pending_events = ["stale_setpoint", "link_lost"]
    rig.step()
    names = [r["event"] for r in rig.log() if r["type"] == "event"]
    assert "link_stale_setpoint" in names and "link_lost" in names
    # the step events keep the phase machine's strings (flight log, status, report)
    assert Event.CMD_LAND == "cmd_land" and f"{Event.FAULT_LAND}" == "fault_land"


def test_landed_but_armed_is_disarmed_after_the_delay(rig):
    from companion.step import DISARM_AFTER_LANDED_S

    rig.fly_to(Phase.FORMATION)
    rig.peer_phase = Phase.FORMATION
    rig.mesh.commands.append("land")
    rig.step()
    assert rig.agent.phase == Phase.LAND
    rig.link.landed, rig.link.in_air = True, False  # on the ground, still armed
    cfg, st = rig.agent.cfg, rig.agent.state
    rig.publish_peers()
    tel = rig.link.telemetry()
    t = time.monotonic()
    views = rig.mesh.table(tel.t_ns)
    decisions = [decide(cfg, st, observe(cfg, t + dt, tel.t_ns, PERIOD_S, tel, views))
                 for dt in (0.0, DISARM_AFTER_LANDED_S - 0.1, DISARM_AFTER_LANDED_S + 0.1,
                            DISARM_AFTER_LANDED_S + 0.2)]
    assert [d.disarm for d in decisions] == [False, False, True, False]
    # and act asks the link, with its flight-log line
    rig.agent.state.disarm_sent = False
    rig.agent.state.landed_since_s = 0.0
    rig.step()
    assert "disarm" in rig.link.calls
    assert [e["detail"] for e in rig.events("disarm")] == ["landed but still armed: disarming"]


def test_a_stalled_loop_lengthens_the_safety_filters_reaction_time() -> None:
    """A companion whose loop ran 300 ms late brakes as if it reacts 280 ms later, for a while
    after the stall too; at its nominal rate the filter's constants are left alone."""
    from types import SimpleNamespace

    from companion.formation.safety import SafetyParams
    from companion.step import STALL_MEMORY_S, stall_safety

    prm = SafetyParams(margin_m=0.66, reaction_s=0.2)
    st = SimpleNamespace(slow_period_s=0.0)  # the one StepState field it keeps
    for _ in range(50):
        assert stall_safety(prm, st, 0.02, 50.0) is prm  # type: ignore[arg-type]
    after = stall_safety(prm, st, 0.30, 50.0)
    assert after.reaction_s == pytest.approx(0.2 + 0.28)
    assert after.margin_m == prm.margin_m
    # one nominal step later it is still cautious, and it forgets within a few time constants
    assert stall_safety(prm, st, 0.02, 50.0).reaction_s > 0.2 + 0.27
    steps = int(5 * STALL_MEMORY_S / 0.02)
    for _ in range(steps):
        out = stall_safety(prm, st, 0.02, 50.0)
    assert out is prm
