"""One control step of a companion as observe -> decide -> act (sans-I/O core of the loop).

:func:`observe` and :func:`decide` do no I/O and read no clock (the time comes in with the
telemetry and the neighbour-table snapshot); the agent's coroutine
(:meth:`companion.agent.Agent.act`) awaits the I/O the :class:`Decision` asks for. One step:

1. :func:`observe`: the latest telemetry sample (mission ENU) and the neighbour table's views
   at the step's time -> an :class:`Observation`: own position and velocity, telemetry health
   bits, every peer's status (fresh / stale / lost / unknown), its last position, velocity and
   phase, the relative positions r_ij of the FRESH peers (NaN rows otherwise: the law drops
   them) and of every peer with a fresh or stale sample (the safety filter and the
   supervisor's margin keep those), the operator commands and link events drained this step;
2. :func:`decide`: the flown command's observer (:func:`companion.control.command.
   observer_step`), the law's terms, the supervisor (:mod:`companion.supervisor`), the own
   convergence, the phase machine (:mod:`companion.phases`), then the command of the phase
   (go-to-start PD, formation law, failsafe hold / emergency, controlled descent) through the
   braking-distance safety filter -> a :class:`Decision`: the flight-log events, the one-shot
   actions to start, the state to publish, the setpoint to send (or none), neutralise or
   disarm requests, the state line to log and the outcome once the mission is over. It
   advances the state machines held in :class:`StepState` (deterministic: same inputs, same
   state, same decision);
3. act: the link and Zenoh calls and the log lines, in that order.

The formation command of ``law = "flight"`` is
:func:`companion.control.command.view_formation_command`, the function the flight-model
simulator (:mod:`companion.control.flightsim`) calls for every run and agent at once.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from companion import guidance, landing
from companion.control import command as flown
from companion.control.setup import FlightSetup
from companion.convergence import ConvergenceTracker
from companion.formation.safety import SafetyParams, safe_command
from companion.formation.spec import FormationSpec, Gains
from companion.mesh.table import PeerStatus, PeerView
from companion.phases import (
    AT_START_MAX_SPEED_MPS as AT_START_MAX_SPEED_MPS,  # re-exported (companion.agent)
)
from companion.phases import (
    Action,
    Control,
    PhaseInputs,
    PhaseMachine,
    start_flags,
)
from companion.status import Health, Phase
from companion.supervisor import (
    FLYING,
    Override,
    PeerInfo,
    Supervisor,
    SupervisorInputs,
    Verdict,
)
from companion.vehicle.link import Telemetry

DISARM_AFTER_LANDED_S = 4.0  # if the autopilot does not auto-disarm after landing
LINK_FRESH_S = 0.5  # telemetry younger than this sets Health.LINK_OK


class Event(StrEnum):
    """News of one step for the phase machine's next step (:attr:`PhaseInputs.events`).

    The values are the event names :class:`companion.phases.PhaseMachine` reads."""

    CONNECT_OK = "connect_ok"
    CONNECT_FAILED = "connect_failed"
    HEALTHY_FAILED = "healthy_failed"
    ARM_FAILED = "arm_failed"
    TAKEOFF_FAILED = "takeoff_failed"
    OFFBOARD_FAILED = "offboard_failed"
    LAND_FAILED = "land_failed"
    HOLD_FAILED = "hold_failed"
    CMD_LAND = "cmd_land"
    CMD_ABORT = "cmd_abort"
    DESCENT_DONE = "descent_done"
    DESCENT_FAULT = "descent_fault"
    MISSION_FAILED = "mission_failed"
    FAULT_LAND = "fault_land"
    FAULT_FAILSAFE = "fault_failsafe"


#: the event a failed one-shot action reports
FAIL_EVENT: Mapping[Action, Event] = {
    Action.CONNECT: Event.CONNECT_FAILED,
    Action.WAIT_HEALTHY: Event.HEALTHY_FAILED,
    Action.ARM: Event.ARM_FAILED,
    Action.TAKEOFF: Event.TAKEOFF_FAILED,
    Action.START_OFFBOARD: Event.OFFBOARD_FAILED,
    Action.LAND: Event.LAND_FAILED,
    Action.HOLD: Event.HOLD_FAILED,
}


class LogEvent(StrEnum):
    """Names of the flight-log ``event`` lines the agent itself writes (public: the flight log,
    ``companion status`` and the SITL report read them). The supervisor's and the phase
    machine's own event names (``neighbour_lost``, ``phase``, ...) come from those modules;
    a link event ``e`` is logged as ``link_<e>`` (as ``e`` if it starts with ``link``), the
    part before a ``": "`` only (``"telemetry_rejected: ..."`` -> ``link_telemetry_rejected``)."""

    LINK = "link"
    OFFBOARD = "offboard"
    LAND_RETRY = "land_retry"
    ACTION_FAILED = "action_failed"
    SIGNAL = "signal"
    STEP_ERROR = "step_error"
    INTERNAL_ERROR = "internal_error"
    COMMAND = "command"
    SETPOINT_ERROR = "setpoint_error"
    DISARM = "disarm"
    DISARM_FAILED = "disarm_failed"
    PUBLISH_ERROR = "publish_error"


def link_event_name(e: str) -> str:
    """The flight-log event name of the link event ``e``: ``link_<e>``, or ``e`` itself if it
    already starts with ``link``; a detail after ``": "`` is not part of the name."""
    name = e.split(": ", 1)[0]
    return "link_" + name if not name.startswith("link") else name


@dataclass(frozen=True)
class StepConfig:
    """What a step needs of the mission, fixed for the flight (ENU m, s, m/s, m/s^2).

    Build with :meth:`from_mission`."""

    agent_id: int
    index: int
    ids: tuple[int, ...]
    peers: tuple[int, ...]
    spec: FormationSpec
    gains: Gains  # the paper's gains (law = "paper" and the supervisor's margin)
    flight: FlightSetup  # the flown command: gains, schedule, safety filter constants
    rate_hz: float
    start_m: np.ndarray  # (3,) start point
    spawn_m: np.ndarray  # (3,) spawn point (its z: the ground)
    takeoff_z_m: float
    motion_mps: np.ndarray  # (3,) the mission's motion reference (from HOLD on)
    c_row_m: np.ndarray  # (N,) collision distances c_ij of this agent
    obstacle_range_m: np.ndarray  # (N,) a lost agent's repulsion range
    max_accel_mps2: float
    max_speed_mps: float
    geofence_min_alt_m: float
    geofence_max_alt_m: float
    start_tolerance_m: float
    converged_distance_tol: float
    converged_volume_tol: float
    landing: landing.LandingParams

    @classmethod
    def from_mission(cls, mission: Any, agent_id: int, response: str | None = None,
                     autopilot: str | None = None) -> StepConfig:
        """From a loaded :class:`companion.config.Mission`; ``response`` / ``autopilot``: the
        vehicle the flown command's schedule assumes (default: the mission's)."""
        from companion.control.setup import flight_setup, relative_position_sigma_m

        index = mission.agent_index(int(agent_id))
        a = mission.agents[index]
        spec = mission.formation_spec()
        ids = tuple(int(x.id) for x in mission.agents)
        ph = mission.phases
        lim = mission.limits
        start = np.array(a.start, dtype=float)
        spawn = np.array(a.spawn, dtype=float)
        climb_to = float(ph.takeoff_alt_m) if ph.takeoff_alt_m > 0 else start[2]
        big_r = np.asarray(spec.repulsion_range_m, dtype=float)[index]
        # obstacle range for a lost agent: its repulsion range, or the pair's desired distance
        d_row = np.asarray(spec.desired_distance_m, dtype=float)[index]
        # landing footprints kept apart by 3 sigma of two estimates more than the default
        # margin: the autopilot's own LAND after the hand-over holds position on its (noisy)
        # estimate
        lp = landing.LandingParams.from_phases(ph)
        sigma = relative_position_sigma_m(mission, response, autopilot)
        return cls(
            agent_id=int(agent_id),
            index=index,
            ids=ids,
            peers=tuple(i for i in ids if i != int(agent_id)),
            spec=spec,
            gains=mission.gains(),
            flight=flight_setup(mission, response, autopilot),
            rate_hz=max(10.0, float(mission.mission.rate_hz)),
            start_m=start,
            spawn_m=spawn,
            takeoff_z_m=float(climb_to),
            motion_mps=np.array(mission.motion.velocity_mps, dtype=float),
            c_row_m=np.asarray(spec.collision_distance_m)[index],
            obstacle_range_m=np.where(np.isfinite(d_row), d_row, big_r),
            max_accel_mps2=float(lim.max_accel_mps2),
            max_speed_mps=float(lim.max_speed_mps),
            geofence_min_alt_m=float(lim.geofence_min_alt_m),
            geofence_max_alt_m=float(lim.geofence_max_alt_m),
            start_tolerance_m=float(ph.start_tolerance_m),
            converged_distance_tol=float(ph.converged_distance_tol),
            converged_volume_tol=float(ph.converged_volume_tol),
            landing=dataclasses.replace(lp, margin_m=max(lp.margin_m, 3.0 * sigma)),
        )

    @property
    def takeoff_rel_m(self) -> float:
        """The take-off altitude above the spawn point (m, at least 0.5)."""
        return max(0.5, self.takeoff_z_m - float(self.spawn_m[2]))


@dataclass
class StepState:
    """The agent's control and phase state that :func:`decide` advances, and the flags the
    one-shot actions set (``healthy``, ``offboard_ok``) and the events they report."""

    machine: PhaseMachine
    supervisor: Supervisor
    convergence: ConvergenceTracker
    cmd_state: flown.CommandState = field(default_factory=flown.CommandState.zeros)
    phase: Phase = Phase.INIT
    events: list[str] = field(default_factory=list)  # for the phase machine's next step
    healthy: bool = False
    offboard_ok: bool = False
    stopped_commanding: bool = False
    motion_active: bool = False
    motion_t0_s: float | None = None
    landed_since_s: float | None = None
    disarm_sent: bool = False
    steps: int = 0
    slow_period_s: float = 0.0  # peak-hold of the loop period (decays: STALL_MEMORY_S)

    @property
    def commanding(self) -> bool:
        """The companion streams setpoints to the vehicle (offboard started, not stopped)."""
        return self.offboard_ok and not self.stopped_commanding


@dataclass(frozen=True)
class Observation:
    """What one step knows (mission ENU m, m/s; monotonic s / ns).

    ``pos_m`` / ``vel_mps``: own estimate, None without a finite telemetry position;
    ``peers``: every other agent's status and last known position and phase;
    ``rel_m`` (N, 3): r_ij = q_j - q_i of the FRESH peers, NaN rows otherwise, own row 0
    (None without a position); ``known_rel_m`` / ``known_vel_mps`` (N, 3): positions relative
    to this agent and velocities of every peer with a fresh or stale sample (NaN otherwise);
    ``nbr_age_ms``: age of the latest sample of each peer received at the full rate (None if
    never heard; the far-rate peers are not in it: their normal age is a far period);
    ``known_age_s`` (N,): age of the sample behind each ``known_rel_m`` row (s, NaN where that
    row is NaN); ``far``: the peers received at the far rate (:mod:`companion.mesh.selection`);
    ``far_age_ms``: the oldest far-rate sample's age (None without one); ``stale`` /
    ``lost``: the peers in that state; ``commands``: operator commands (``land``, ``abort``);
    ``link_events``: the link's events drained this step; ``link_fault``: ``link.fault()``.
    """

    t_s: float
    period_s: float
    telemetry: Telemetry | None
    pos_m: np.ndarray | None
    vel_mps: np.ndarray | None
    health: Health
    peers: Mapping[int, PeerInfo]
    peer_phases: Mapping[int, Phase]
    peer_converged: Mapping[int, bool]
    nbr_age_ms: Mapping[int, float | None]
    rel_m: np.ndarray | None
    known_rel_m: np.ndarray
    known_vel_mps: np.ndarray
    stale: frozenset[int] = frozenset()
    lost: frozenset[int] = frozenset()
    commands: tuple[str, ...] = ()
    link_events: tuple[str, ...] = ()
    link_fault: str | None = None
    known_age_s: np.ndarray | None = None
    far: frozenset[int] = frozenset()
    far_age_ms: float | None = None

    @property
    def armed(self) -> bool:
        """The vehicle reports armed."""
        return bool(self.telemetry.armed) if self.telemetry is not None else False

    @property
    def in_air(self) -> bool:
        """The vehicle reports in the air."""
        return bool(self.telemetry.in_air) if self.telemetry is not None else False

    @property
    def landed(self) -> bool:
        """The vehicle reports on the ground."""
        return bool(self.telemetry.landed) if self.telemetry is not None else False


@dataclass(frozen=True)
class Publish:
    """An own state message to publish on Zenoh (ENU m, m/s)."""

    pos_m: np.ndarray
    vel_mps: np.ndarray
    phase: Phase
    health: Health
    repeats: int = 1


@dataclass(frozen=True)
class Decision:
    """What one step does, in the order :meth:`companion.agent.Agent.act` does it.

    ``log_events``: (event, detail, phase name) flight-log lines written first; ``actions``:
    one-shot actions to start; ``publish``: own state after the phase update; ``neutralise``:
    the companion stops commanding now (one zero-velocity setpoint first); ``setpoint_mps2``:
    the acceleration to send (ENU m/s^2, after the safety filter) or None; ``observer_ran``:
    the flown command's observer ran (the command sent, or zero, is its next model input);
    ``disarm``: landed but still armed for ``DISARM_AFTER_LANDED_S``; ``log_state``: the flight
    log's state line (``u`` and ``compute_ms`` are filled in by act) or None;
    ``final_publish``: the LANDED state repeated before exit; ``done``: (ok, reason) once the
    mission is over for this process."""

    log_events: tuple[tuple[str, str, str], ...] = ()
    actions: tuple[Action, ...] = ()
    publish: Publish | None = None
    neutralise: bool = False
    setpoint_mps2: np.ndarray | None = None
    observer_ran: bool = False
    disarm: bool = False
    log_state: Mapping[str, Any] | None = None
    final_publish: Publish | None = None
    done: tuple[bool, str] | None = None
    phase: Phase = Phase.INIT  # the phase after this step
    control: Control = Control.NONE
    override: Override = Override.NONE
    min_margin_m: float = math.inf


# ----------------------------------------------------------------------------- observe
def observe(
    cfg: StepConfig,
    t_s: float,
    now_ns: int,
    period_s: float,
    telemetry: Telemetry | None,
    views: Mapping[int, PeerView],
    commands: Sequence[str] = (),
    link_events: Sequence[str] = (),
    link_fault: str | None = None,
) -> Observation:
    """The step's view of the world: the latest telemetry sample (mission ENU), the neighbour
    table's views at ``now_ns`` (``Mesh.table(now_ns)``), the operator commands and the link's
    events and fault string, read by the caller at ``t_s`` (monotonic s) / ``now_ns``
    (monotonic ns, the clock of the telemetry and table receive times). ``period_s``: time
    since the previous step started. No I/O, no clock."""
    pos = vel = None
    health = Health.NONE
    tel = telemetry
    if tel is not None and np.all(np.isfinite(tel.pos_enu_m)):
        pos = np.asarray(tel.pos_enu_m, dtype=float)
        vel = np.nan_to_num(np.asarray(tel.vel_enu_mps, dtype=float))
        if (now_ns - tel.t_ns) * 1e-9 < LINK_FRESH_S:
            health |= Health.LINK_OK
        if tel.local_position_ok or tel.health_ok:
            health |= Health.POSITION_OK
        if tel.armed:
            health |= Health.ARMED
        if tel.offboard:
            health |= Health.OFFBOARD

    n = cfg.spec.n
    peer_info: dict[int, PeerInfo] = {}
    peer_phases: dict[int, Phase] = {}
    converged: dict[int, bool] = {}
    nbr_age_ms: dict[int, float | None] = {}
    known_rel = np.full((n, 3), np.nan)
    known_vel = np.full((n, 3), np.nan)
    known_age = np.full(n, np.nan)
    far: set[int] = set()
    far_age: float | None = None
    rel = None
    if pos is not None:
        rel = np.full((n, 3), np.nan)
        rel[cfg.index] = 0.0
    stale: set[int] = set()
    lost: set[int] = set()
    for pid in cfg.peers:
        v = views.get(pid)
        st = v.state if v is not None else None
        status = v.status.name.lower() if v is not None else "unknown"
        if status == "stale":
            stale.add(pid)
        elif status == "lost":
            lost.add(pid)
        peer_info[pid] = PeerInfo(
            status, st.pos_enu_m if st is not None else None, st.phase if st else None
        )
        if v is not None and v.slow:
            far.add(pid)
        if st is not None:
            peer_phases[pid] = st.phase
            converged[pid] = bool(st.health & Health.CONVERGED) and status == "fresh"
            age_ms = v.age_ns * 1e-6 if v.age_ns is not None else None
            if not v.slow:
                nbr_age_ms[pid] = age_ms
            elif age_ms is not None:
                far_age = age_ms if far_age is None else max(far_age, age_ms)
            if pos is not None and status in ("fresh", "stale"):
                j = cfg.spec.index(pid)
                known_rel[j] = st.pos_enu_m - pos
                known_vel[j] = st.vel_enu_mps
                if age_ms is not None:
                    known_age[j] = age_ms * 1e-3
                if v.status == PeerStatus.FRESH:
                    rel[j] = st.pos_enu_m - pos
        elif not far or pid not in far:
            nbr_age_ms[pid] = None
    return Observation(
        t_s=float(t_s),
        period_s=float(period_s),
        telemetry=tel,
        pos_m=pos,
        vel_mps=vel,
        health=health,
        peers=peer_info,
        peer_phases=peer_phases,
        peer_converged=converged,
        nbr_age_ms=nbr_age_ms,
        rel_m=rel,
        known_rel_m=known_rel,
        known_vel_mps=known_vel,
        stale=frozenset(stale),
        lost=frozenset(lost),
        commands=tuple(c for c in commands if c in ("land", "abort")),
        link_events=tuple(link_events),
        link_fault=link_fault,
        known_age_s=known_age,
        far=frozenset(far),
        far_age_ms=far_age,
    )


# ------------------------------------------------------------------------------ decide
def decide(cfg: StepConfig, state: StepState, obs: Observation) -> Decision:
    """The step's decision from its observation (see the module docstring). Advances
    ``state`` (the observer, supervisor, convergence tracker and phase machine, the flags of
    the command path); no I/O, no clock (``obs.t_s`` is the time)."""
    t0 = obs.t_s
    pos, vel, rel = obs.pos_m, obs.vel_mps, obs.rel_m
    logs: list[tuple[str, str, str]] = []
    before = state.phase.name

    # operator commands, link events
    for cmd in obs.commands:
        state.events.append(Event.CMD_LAND if cmd == "land" else Event.CMD_ABORT)
        logs.append((LogEvent.COMMAND.value, f"operator {cmd}", before))
    for e in obs.link_events:
        logs.append((link_event_name(e), e, before))

    # the flown command's observer: runs while the companion commands the vehicle
    fs = cfg.flight
    obs_v: np.ndarray | None = None
    bias = np.zeros(3)
    if pos is not None and state.commanding and fs.params.flight:
        obs_v, bias = flown.observer_step(state.cmd_state, pos, vel, min(obs.period_s, 0.2),
                                          fs.params)
    elif not state.commanding:
        flown.reset(state.cmd_state)

    # control terms (needed for the supervisor's margin and for the command)
    terms = None
    margin = math.inf
    closest = None
    if pos is not None:
        from companion.formation import agent_control

        terms = agent_control(cfg.spec, cfg.gains, cfg.index, rel, vel)
        m_known, j_known = guidance.min_margin_m(obs.known_rel_m, cfg.c_row_m, cfg.index)
        margin = min(terms.min_margin_m, m_known)
        closest = j_known
    sv = state.supervisor.step(
        SupervisorInputs(
            t_s=t0,
            phase=state.phase,
            pos_enu_m=pos,
            peers=obs.peers,
            min_margin_m=margin,
            link_fault=obs.link_fault,
            period_s=obs.period_s,
        )
    )
    logs.extend((name, detail, before) for name, detail in sv.events)
    health = obs.health | sv.health
    fault_reason = state.supervisor.failed_reason
    if sv.failure:
        state.events.append(Event.MISSION_FAILED)
    if sv.request:
        state.events.append(sv.request)
        fault_reason = fault_reason or (sv.events[-1][1] if sv.events else "")

    # own convergence
    conv_d = conv_v = None
    own_conv = False
    if rel is not None and state.phase in (Phase.FORMATION, Phase.HOLD):
        errs = guidance.own_errors(cfg.spec, cfg.index, rel)
        _, conv_d, conv_v = guidance.own_convergence(
            cfg.spec, cfg.index, rel, cfg.converged_distance_tol, cfg.converged_volume_tol,
            errors=errs,
        )
        own_conv = state.convergence.update(t0, *errs)
    else:
        state.convergence.reset()
    if own_conv:
        health |= Health.CONVERGED
    converged = dict(obs.peer_converged)
    converged[cfg.agent_id] = own_conv

    # phases
    at_start = near_start = inside_start = False
    at_alt = False
    if pos is not None:
        near, at, inside = start_flags(pos, vel, cfg.start_m, cfg.start_tolerance_m)
        near_start, at_start, inside_start = bool(near), bool(at), bool(inside)
        climb = cfg.takeoff_z_m - cfg.spawn_m[2]
        at_alt = bool(pos[2] >= cfg.takeoff_z_m - max(0.3, 0.2 * climb))
    events, state.events = tuple(state.events), []
    step = state.machine.step(
        PhaseInputs(
            t_s=t0,
            healthy=state.healthy,
            armed=obs.armed,
            in_air=obs.in_air,
            landed=obs.landed,
            at_takeoff_alt=at_alt,
            at_start=at_start,
            near_start=near_start,
            inside_start=inside_start,
            peer_phases=obs.peer_phases,
            converged=converged,
            events=events,
            fault_reason=fault_reason,
        )
    )
    logs.extend((name, detail, before) for name, detail in step.events)
    state.phase = step.phase
    if step.phase == Phase.HOLD:
        state.motion_active = True

    # publish own state (after the phase update, so peers see the current phase)
    publish = None
    if pos is not None:
        publish = Publish(pos, obs_v if obs_v is not None else vel, state.phase, health)

    # command
    u = None
    neutralise = False
    flying = state.phase in FLYING and step.control != Control.NONE
    if sv.override == Override.STOP or state.phase == Phase.FAILSAFE:
        if not state.stopped_commanding:
            state.stopped_commanding = True
            neutralise = state.offboard_ok
            state.offboard_ok = False
    elif step.control == Control.LAND and not (
        state.offboard_ok and terms is not None and pos is not None
    ):
        state.events.append(Event.DESCENT_FAULT)  # next step: plain LAND
    elif (flying or step.control == Control.LAND) and state.offboard_ok \
            and terms is not None and pos is not None:
        z_min = cfg.geofence_min_alt_m
        if step.control == Control.LAND:
            u = _descent_command(cfg, state, obs, terms, obs_v, bias)
            z_min = float(cfg.spawn_m[2])  # the ground: the descent goes below the fence
        else:
            u = _command(cfg, state, obs, step.control, sv, terms, closest, obs_v, bias)
        own_v = obs_v if obs_v is not None else vel
        # GOTO_START / READY (the transit to the start points): the wider transit clearance
        prm = fs.start_safety if step.control == Control.GOTO_START else fs.safety
        prm = stall_safety(prm, state, obs.period_s, cfg.rate_hz)
        u = safe_command(
            u, cfg.index, obs.known_rel_m, own_v, obs.known_vel_mps, aged_collision_row_m(cfg, obs),
            cfg.max_accel_mps2, prm,
            z_m=float(pos[2]), z_min_m=z_min, z_max_m=cfg.geofence_max_alt_m,
        )

    # landing: disarm if the autopilot does not do it by itself
    disarm = False
    tel = obs.telemetry
    if state.phase == Phase.LAND and tel is not None and tel.landed and tel.armed:
        if state.landed_since_s is None:
            state.landed_since_s = t0
        elif t0 - state.landed_since_s > DISARM_AFTER_LANDED_S and not state.disarm_sent:
            state.disarm_sent = True
            disarm = True

    log_state = None
    in_formation = state.phase in FLYING or step.control != Control.NONE
    every = max(1, round(cfg.rate_hz / 10.0))
    if in_formation or step.done or state.steps % every == 0:
        log_state = dict(
            phase=state.phase.name,
            pos=pos,
            vel=vel,
            min_margin_m=margin if math.isfinite(margin) else None,
            nbr_age_ms=obs.nbr_age_ms,
            period_ms=obs.period_s * 1e3,
            record_timing=state.phase in (Phase.FORMATION, Phase.HOLD),
            override=sv.override.value,
            health=int(health),
            dist_err=conv_d,
            vol_err=conv_v,
        )
        if obs.far:  # the far-rate peers: how many, and their oldest sample (nbr_age_ms: full)
            log_state.update(far=len(obs.far), far_age_ms=obs.far_age_ms)
    done = None
    final_publish = None
    if step.done:
        if state.phase == Phase.LANDED and pos is not None:
            # let the peers see LANDED before the token goes
            final_publish = Publish(pos, vel, state.phase, health, repeats=3)
        done = (bool(step.ok), step.reason or state.phase.name)
    return Decision(
        log_events=tuple(logs),
        actions=step.actions,
        publish=publish,
        neutralise=neutralise,
        setpoint_mps2=u,
        observer_ran=obs_v is not None,
        disarm=disarm,
        log_state=log_state,
        final_publish=final_publish,
        done=done,
        phase=state.phase,
        control=step.control,
        override=sv.override,
        min_margin_m=margin,
    )


#: time constant (s) over which a loop stall stops lengthening the filter's reaction time
STALL_MEMORY_S = 2.0


def stall_safety(prm: SafetyParams, state: StepState, period_s: float,
                 rate_hz: float) -> SafetyParams:
    """The safety filter's constants for this step: ``prm`` with its reaction time lengthened
    by how late this companion's loop has recently been (s). A setpoint is held by the
    autopilot until the next one, so a loop that ran every 300 ms instead of 20 ms reacts up to
    280 ms later than the braking distance of ``prm.reaction_s`` counts (a starved host: loads
    of 30 on 2 cores gave 200-500 ms periods and a pair closing at 2 m/s touched). The peak of
    the recent periods is held and decays to the nominal period with time constant
    :data:`STALL_MEMORY_S`, so a single stall makes the filter cautious for a while, not for one
    step. Unchanged (``prm`` itself) while the loop keeps its rate."""
    nominal = 1.0 / max(float(rate_hz), 1e-3)
    p = float(period_s) if math.isfinite(period_s) else nominal
    held = nominal + (state.slow_period_s - nominal) * math.exp(-max(p, 0.0) / STALL_MEMORY_S)
    state.slow_period_s = max(p, held, nominal)
    extra = min(state.slow_period_s - nominal, 1.0)
    if extra <= 0.25 * nominal:
        return prm
    return dataclasses.replace(prm, reaction_s=min(prm.reaction_s + extra, 10.0))


def aged_collision_row_m(cfg: StepConfig, obs: Observation) -> np.ndarray:
    """The collision distances (N,) the safety filter uses this step (m): c_ij grown by how far
    agent j can have moved since its sample beyond the delay the filter's reaction time already
    counts (``delay_s`` = the loop model's neighbour delay + half a period): with
    ``e = max(0, age - delay_s)``, ``c_ij + |p_j| e + a_max e^2 / 2`` (``p_j`` its velocity in
    that sample, ``a_max`` = ``limits.max_accel_mps2``). A full-rate fresh sample (age about
    one period) leaves c_ij unchanged; a far-rate or stale one is a ball that holds j now. So
    the filter never takes an old view at face value."""
    c = cfg.c_row_m
    age = obs.known_age_s
    if age is None:
        return c
    delay = float(cfg.flight.loop.delay_s) + 0.5 / cfg.rate_hz
    with np.errstate(invalid="ignore"):
        e = np.maximum(np.nan_to_num(age, nan=0.0) - delay, 0.0)
    if not np.any(e > 0.0):
        return c
    speed = np.linalg.norm(np.nan_to_num(obs.known_vel_mps), axis=1)
    return c + speed * e + 0.5 * cfg.max_accel_mps2 * e * e


def record_sent(state: StepState, d: Decision, sent_mps2: np.ndarray | None) -> None:
    """After act: the acceleration that reached the vehicle this step (None: nothing, or the
    send failed) becomes the flown command's model input for the next step."""
    if sent_mps2 is not None:
        flown.sent(state.cmd_state, sent_mps2)
    elif d.observer_ran:
        flown.sent(state.cmd_state, np.zeros(3))  # nothing of ours reached the vehicle


def _lost_repulsion(cfg: StepConfig, sv: Verdict, pos: np.ndarray, gains: Gains) -> np.ndarray:
    """Repulsion (ENU m/s^2) from the lost agents' last positions (``sv.obstacles``)."""
    ids = list(sv.obstacles)
    idx = [cfg.spec.index(i) for i in ids]
    pts = np.array([sv.obstacles[i] - pos for i in ids])
    return guidance.obstacle_repulsion(
        pts, cfg.c_row_m[idx], cfg.obstacle_range_m[idx], float(gains.k_r),
        float(gains.barrier_epsilon_m),
    )


def _descent_command(cfg: StepConfig, state: StepState, obs: Observation, terms: Any,
                     obs_v: np.ndarray | None, bias: np.ndarray) -> np.ndarray:
    """LAND, controlled descent (:mod:`companion.landing`): the descent velocity through
    the speed loop, the law's repulsion first. Reports ``descent_done`` when low and clear,
    ``descent_fault`` when the autopilot left offboard."""
    pos = obs.pos_m
    assert pos is not None and obs.vel_mps is not None
    rel_last = np.full((cfg.spec.n, 3), np.nan)  # last known positions, any age
    for pid, info in obs.peers.items():
        if info.pos_enu_m is not None:
            rel_last[cfg.spec.index(pid)] = np.asarray(info.pos_enu_m, float) - pos
    v_des, ready = landing.descent_velocity(
        cfg.index, cfg.ids, pos, rel_last, cfg.c_row_m, float(cfg.spawn_m[2]), cfg.landing
    )
    fault = obs.link_fault or ""
    if fault.startswith("offboard_lost"):
        state.events.append(Event.DESCENT_FAULT)
    elif ready:
        state.events.append(Event.DESCENT_DONE)
    amax = cfg.max_accel_mps2
    v_obs = obs_v if obs_v is not None else obs.vel_mps
    a = landing.descent_accel(v_des, v_obs, amax, cfg.landing) - bias
    return guidance.with_repulsion(np.asarray(terms.repulsive, float), a, amax)


def _command(cfg: StepConfig, state: StepState, obs: Observation, control: Control,
             sv: Verdict, terms: Any, closest: int | None, obs_v: np.ndarray | None,
             bias: np.ndarray) -> np.ndarray:
    """The acceleration to send this step (ENU m/s^2), limited to max_accel_mps2."""
    pos, vel, rel = obs.pos_m, obs.vel_mps, obs.rel_m
    assert pos is not None and vel is not None and rel is not None
    amax = cfg.max_accel_mps2
    vmax = cfg.max_speed_mps
    rep = np.asarray(terms.repulsive, dtype=float)
    if sv.obstacles:
        rep = rep + _lost_repulsion(cfg, sv, pos, cfg.gains)
    if sv.override == Override.EMERGENCY:
        away = -rel[closest] if closest is not None else None
        return guidance.emergency_accel(rep, terms.damping, away, amax)
    v_obs = obs_v if obs_v is not None else vel
    if sv.override == Override.HOLD and sv.hold_point is not None:
        pd = guidance.point_pd_accel(sv.hold_point, pos, v_obs, vmax, amax) - bias
        return guidance.with_repulsion(rep, pd, amax)
    if control == Control.GOTO_START:
        pd = guidance.point_pd_accel(cfg.start_m, pos, v_obs, vmax, amax) - bias
        return guidance.with_repulsion(rep, pd, amax)
    if cfg.flight.params.flight:
        return _flown_formation(cfg, state, obs, sv, v_obs, bias)
    # formation, law = "paper": the paper's law; the motion reference rides on the damping
    from companion.formation import saturate

    if state.motion_active and np.any(cfg.motion_mps != 0.0):
        extra = float(cfg.gains.k_d) * cfg.motion_mps
        terms = dataclasses.replace(
            terms, damping=terms.damping + extra, total=terms.total + extra
        )
    if sv.obstacles:
        terms = dataclasses.replace(
            terms,
            nonneighbour_repulsion=terms.nonneighbour_repulsion + (rep - terms.repulsive),
        )
    return np.asarray(saturate(terms, amax), dtype=float)


def _flown_formation(cfg: StepConfig, state: StepState, obs: Observation, sv: Verdict,
                     v_obs: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """The flown formation command (companion.control): this agent's row of
    :func:`companion.control.command.view_formation_command` (the function the flight-model
    simulator calls) on its view: its own estimate and the peers' last fresh states, the lost
    agents' last positions repelling, the anchor moving with the motion reference from HOLD
    on. ENU m/s^2, before the safety filter."""
    pos, rel = obs.pos_m, obs.rel_m
    assert pos is not None and rel is not None
    fs = cfg.flight
    i = cfg.index
    q_seen = pos + rel  # NaN rows: not seen (stale or unknown)
    q_seen[i] = pos
    q_own = np.where(np.isfinite(q_seen), q_seen, 0.0)
    v_seen = np.where(np.isfinite(obs.known_vel_mps), obs.known_vel_mps, 0.0)
    v_seen[i] = v_obs
    extra = None
    if sv.obstacles:  # lost agents' last positions keep repelling
        extra = np.zeros((1, cfg.spec.n, 3))
        extra[0, i] = _lost_repulsion(cfg, sv, pos, fs.gains)
    anchor_pt = fs.anchor_m
    v_ref = None
    if state.motion_active and np.any(cfg.motion_mps != 0.0):
        if state.motion_t0_s is None:
            state.motion_t0_s = obs.t_s
        anchor_pt = anchor_pt + cfg.motion_mps * (obs.t_s - state.motion_t0_s)
        v_ref = cfg.motion_mps
    u = flown.view_formation_command(
        cfg.spec, fs.gains, fs.params, q_own[None], q_seen[None], v_seen[None], v_seen[None],
        bias, anchor_pt, rows=(i,), v_ref_mps=v_ref, extra_repulsion_mps2=extra,
    )
    return np.asarray(u[0, i], dtype=float)
