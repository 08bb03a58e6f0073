"""The mission phase machine of one companion (pure: no I/O, no clock, no sockets).

The agent loop feeds :meth:`PhaseMachine.step` with the time, the vehicle's telemetry flags,
what it hears of its peers and the events of the step; the machine returns the phase, the
one-shot actions to start, the kind of setpoint the loop must stream and the outcome once
the mission is over. Every wait is bounded; each timeout has a defined outcome:

===============  =====================================  =========================  =============
phase            leaves when                            timeout (mission field)    on timeout
===============  =====================================  =========================  =============
CONNECT          ``connect_ok`` event                   phases.connect_timeout_s   ABORTED (fail)
WAIT_HEALTHY     ``healthy`` flag                       phases.healthy_timeout_s   ABORTED (fail)
ARM              ``armed`` flag                         ``ARM_TIMEOUT_S``          ABORTED (fail)
TAKEOFF          ``at_takeoff_alt`` flag                phases.takeoff_timeout_s   LAND (fail)
GOTO_START       near the start for start_settle_s      phases.takeoff_timeout_s   LAND (fail)
                 (``settle_step``), then ``at_start``
READY            every peer READY, FORMATION or HOLD    phases.barrier_timeout_s   LAND (fail)
FORMATION        every agent CONVERGED (-> HOLD)        mission.duration_s         LAND (fail)
HOLD             converged continuously for hold_s      mission.duration_s         LAND (fail)
LAND (descent)   ``descent_done`` event (-> LAND)       phases.land_descent_       plain LAND
                                                        timeout_s                  (autopilot)
LAND             ``landed`` and not ``armed``           phases.land_timeout_s      FAILSAFE (fail)
===============  =====================================  =========================  =============

Landing the formation (``phases.land_mode = "formation"``, the default): LAND entered from a
phase under offboard control (GOTO_START, READY, FORMATION, HOLD) for any reason but a
supervisor fault starts with a controlled descent (``Control.LAND``: the companion keeps
offboard control and streams :func:`companion.landing.descent_velocity` through the speed
loop, the repulsion and the safety filter); the machine then asks for the autopilot's LAND
(``Action.LAND``) when the agent reports ``descent_done`` (low, with a clear footprint), or on
``descent_fault`` (offboard lost, setpoints refused) or after ``land_descent_timeout_s``. The
``land_timeout_s`` clock starts at that handover. Supervisor landings (``fault_land``: a lost
agent or a geofence breach held too long, a step error) descend the same way: the agent's own
link works (a dead link is ``fault_failsafe``), and a plain LAND from a formation with agents
stacked one above the other (a cube, a prism) puts the upper one on the lower one: SITL,
cube8 with a falsely lost neighbour under CPU load, two agents -0.35 m apart on the ground.
Landings from TAKEOFF or after a refused offboard start, and ``land_mode = "direct"``, go to the
autopilot's LAND at once.

FORMATION and HOLD share one clock (``duration_s`` bounds both together). HOLD falls back to
FORMATION as soon as any agent stops reporting CONVERGED (the hold timer restarts). A peer
that moves from HOLD to LAND finished its hold (it saw the same convergence a few ms earlier):
the others then land with success too. Any other peer leaving the formation (LAND from
FORMATION, ABORTED, FAILSAFE, LANDED) makes the formation impossible: land, mission failed.

Operator commands: ``land`` -> LAND (mission failed: it was cut short; on the ground it just
ends); ``abort`` -> ABORTED: stop commanding at once and hand the vehicle to the autopilot's Hold
(the pilot/GCS is in charge). Supervisor faults (``fault_land``, ``fault_failsafe``) come in as
events (see :mod:`companion.supervisor`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from companion.status import Phase

ARM_TIMEOUT_S = 10.0  # arming is one command; PX4 itself disarms 10 s after arming on the ground
AT_START_MAX_SPEED_MPS = 0.5  # READY needs the agent settled at its start point


START_EXIT_FACTOR = 2.0
"""The settle clock's hysteresis: it starts within ``start_tolerance_m`` of the start point and
restarts only when the agent is further than this many times that tolerance from it. A PX4
EKF2 estimate wanders 0.15-0.36 m (std, east) about a held point, so with one radius the
clock restarted every second and an agent never settled for 2 s (SITL, realistic PX4: "start
point not reached within takeoff_timeout_s")."""


def start_flags(pos_m: np.ndarray, vel_mps: np.ndarray, start_m: np.ndarray,
                tolerance_m: float, max_speed_mps: float = AT_START_MAX_SPEED_MPS
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GOTO_START's tests on the estimate (ENU m, m/s; arrays (..., 3), any batch shape):
    ``near_start`` = within ``tolerance_m`` of the start point; ``at_start`` = near and the
    estimated speed at most ``max_speed_mps``; ``inside_start`` = within
    :data:`START_EXIT_FACTOR` x ``tolerance_m``. Returns three bool arrays of shape (...)."""
    dist = np.linalg.norm(np.asarray(pos_m, float) - np.asarray(start_m, float), axis=-1)
    near = dist <= tolerance_m
    slow = np.linalg.norm(np.asarray(vel_mps, float), axis=-1) <= max_speed_mps
    return near, near & slow, dist <= START_EXIT_FACTOR * tolerance_m


def settle_step(since_s: np.ndarray | float, t_s: float, near_start: np.ndarray | bool,
                at_start: np.ndarray | bool, settle_s: float,
                inside_start: np.ndarray | bool = False) -> tuple[np.ndarray, np.ndarray]:
    """One step of GOTO_START's settle clock (s; scalars or arrays of one shape).

    ``since_s``: since when the agent has been at its start point (NaN: not there). The clock
    runs on the position alone: it starts when the agent is within the tolerance
    (``near_start`` or ``at_start``) and keeps running while it is within the exit radius
    (``inside_start``, or within the tolerance); further out it restarts. Returns (new
    ``since_s``, settled): settled = ``at_start`` now (the speed low at this step) and the
    clock at ``settle_s`` or more: the step that goes to READY. The phase machine calls it for
    one agent, the flight-model simulator for every agent of every run
    (:mod:`companion.control.flightsim`)."""
    there = np.logical_or(near_start, at_start)
    keep = np.logical_or(there, inside_start)
    since = np.asarray(since_s, dtype=float)
    since = np.where(keep, np.where(np.isnan(since), np.where(there, t_s, np.nan), since),
                     np.nan)
    with np.errstate(invalid="ignore"):
        settled = np.logical_and(at_start, t_s - since >= settle_s)
    return since, settled

_READY_OR_LATER = frozenset({Phase.READY, Phase.FORMATION, Phase.HOLD})
_FORMATION_PHASES = frozenset({Phase.FORMATION, Phase.HOLD})
_LEFT = frozenset({Phase.LAND, Phase.LANDED, Phase.ABORTED, Phase.FAILSAFE})
# phases in which the vehicle is (or may be) in the air under our offboard control
AIRBORNE_PHASES = frozenset(
    {Phase.TAKEOFF, Phase.GOTO_START, Phase.READY, Phase.FORMATION, Phase.HOLD}
)
TERMINAL_PHASES = frozenset({Phase.LANDED, Phase.ABORTED, Phase.FAILSAFE})


class Action(StrEnum):
    """One-shot actions the loop starts when the machine asks (each bounded by its timeout)."""

    CONNECT = "connect"  # link.connect(connect_timeout_s); report "connect_ok"/"connect_failed"
    WAIT_HEALTHY = "wait_healthy"  # link.wait_healthy(...); the ``healthy`` flag follows
    ARM = "arm"  # link.arm()
    TAKEOFF = "takeoff"  # link.takeoff(alt)
    START_OFFBOARD = "start_offboard"  # first setpoint, then link.start_offboard()
    LAND = "land"  # link.land() (stop streaming setpoints first)
    HOLD = "hold"  # stop commanding; link.hold() (autopilot Hold/Loiter)


class Control(StrEnum):
    """What the loop streams every step in this phase."""

    NONE = "none"  # no setpoint (autopilot in charge: takeoff, land, hold)
    GOTO_START = "goto_start"  # speed-limited PD to the start point plus repulsion
    FORMATION = "formation"  # the paper's law, saturated, plus the motion reference
    LAND = "land"  # controlled descent of the formation (companion.landing), before LAND


@dataclass(frozen=True)
class PhaseTimeouts:
    """Timeouts in seconds (from the mission's [phases] and [mission] sections)."""

    connect_s: float = 30.0
    healthy_s: float = 60.0  # ArduCopter's EKF3 has a position ~41 s after boot
    takeoff_s: float = 30.0
    barrier_s: float = 60.0
    formation_s: float = 60.0  # mission.duration_s
    hold_s: float = 5.0
    land_s: float = 60.0
    arm_s: float = ARM_TIMEOUT_S
    land_descent_s: float = 60.0  # controlled descent; 0 = no descent (plain LAND at once)
    start_settle_s: float = 2.0  # at the start point this long, continuously, before READY

    @classmethod
    def from_mission(cls, mission) -> PhaseTimeouts:
        """Read the timeouts from a loaded :class:`companion.config.Mission`."""
        ph = mission.phases
        return cls(
            connect_s=float(ph.connect_timeout_s),
            healthy_s=float(ph.healthy_timeout_s),
            takeoff_s=float(ph.takeoff_timeout_s),
            barrier_s=float(ph.barrier_timeout_s),
            formation_s=float(mission.mission.duration_s),
            hold_s=float(ph.hold_s),
            land_s=float(ph.land_timeout_s),
            start_settle_s=float(getattr(ph, "start_settle_s", 2.0)),
            land_descent_s=(
                float(getattr(ph, "land_descent_timeout_s", 60.0))
                if getattr(ph, "land_mode", "formation") == "formation" else 0.0
            ),
        )


@dataclass(frozen=True)
class PhaseInputs:
    """Everything the machine looks at in one step.

    ``t_s`` is a monotonic time in seconds. ``peer_phases`` maps every OTHER agent's id to the
    phase it last published (absent = never heard); ``converged`` maps every agent id,
    including this one, to its CONVERGED health bit. ``events`` are names of things that
    happened since the last step (the agent's :class:`companion.step.Event` values):
    ``connect_ok``, ``connect_failed``, ``healthy_failed``,
    ``arm_failed``, ``takeoff_failed``, ``offboard_failed``, ``land_failed``, ``hold_done``,
    ``cmd_land``, ``cmd_abort``, ``descent_done``, ``descent_fault``, ``mission_failed`` (a
    fault doomed the mission: the outcome
    is fixed now, with ``fault_reason``, whatever ends the flight later), ``fault_land``
    (supervisor: land now, mission failed),
    ``fault_failsafe`` (supervisor: stop commanding, autopilot in charge).
    """

    t_s: float
    healthy: bool = False
    armed: bool = False
    in_air: bool = False
    landed: bool = False
    at_takeoff_alt: bool = False
    at_start: bool = False
    near_start: bool = False  # within the start tolerance (position only: the settle clock)
    inside_start: bool = False  # within START_EXIT_FACTOR x the tolerance (the clock runs on)
    peer_phases: Mapping[int, Phase] = field(default_factory=dict)
    converged: Mapping[int, bool] = field(default_factory=dict)
    events: tuple[str, ...] = ()
    fault_reason: str = ""  # why the supervisor asked for fault_land / fault_failsafe


@dataclass(frozen=True)
class PhaseStep:
    """Result of one step: the phase now, actions to start, what to stream, and news."""

    phase: Phase
    control: Control
    actions: tuple[Action, ...] = ()
    events: tuple[tuple[str, str], ...] = ()  # (event name, detail) for the flight log
    done: bool = False  # the mission is over for this process (terminal phase)
    ok: bool | None = None  # outcome once known: True = mission completed
    reason: str = ""


_OFFBOARD_PHASES = frozenset({Phase.GOTO_START, Phase.READY, Phase.FORMATION, Phase.HOLD})

_CONTROL = {
    Phase.GOTO_START: Control.GOTO_START,
    Phase.READY: Control.GOTO_START,
    Phase.FORMATION: Control.FORMATION,
    Phase.HOLD: Control.FORMATION,
}


class PhaseMachine:
    """connect -> healthy -> arm -> takeoff -> go to start -> READY barrier -> formation ->
    hold -> land -> landed and disarmed (see the module docstring for every timeout)."""

    def __init__(self, agent_id: int, peer_ids, timeouts: PhaseTimeouts) -> None:
        self.agent_id = agent_id
        self.peer_ids = tuple(int(p) for p in peer_ids if int(p) != agent_id)
        self.timeouts = timeouts
        self.phase = Phase.INIT
        self.entered_s = 0.0
        self.formation_start_s: float | None = None
        self.hold_start_s: float | None = None
        self.ok: bool | None = None
        self.reason = ""
        self._last_peer: dict[int, Phase] = {}
        self._pending: list[Action] = []
        self._news: list[tuple[str, str]] = []
        self.descending = False  # LAND: controlled descent before the autopilot's LAND
        self._descent_wanted = False
        self._at_start_since: float | None = None  # GOTO_START: at the start point since

    # -- helpers -------------------------------------------------------------------------
    def _go(self, phase: Phase, t_s: float, detail: str = "") -> None:
        if phase == self.phase:
            return
        text = f"{self.phase.name} -> {phase.name}" + (f": {detail}" if detail else "")
        self._news.append(("phase", text))
        self.phase = phase
        self.entered_s = t_s
        if phase == Phase.CONNECT:
            self._pending.append(Action.CONNECT)
        elif phase == Phase.WAIT_HEALTHY:
            self._pending.append(Action.WAIT_HEALTHY)
        elif phase == Phase.ARM:
            self._pending.append(Action.ARM)
        elif phase == Phase.TAKEOFF:
            self._pending.append(Action.TAKEOFF)
        elif phase == Phase.GOTO_START:
            self._pending.append(Action.START_OFFBOARD)
        elif phase == Phase.FORMATION and self.formation_start_s is None:
            self.formation_start_s = t_s
        elif phase == Phase.LAND:
            if self._descent_wanted and self.timeouts.land_descent_s > 0.0:
                self.descending = True
                self._news.append(("land_descent", "controlled descent of the formation"))
            else:
                self._pending.append(Action.LAND)
        elif phase == Phase.ABORTED:
            self._pending.append(Action.HOLD)

    def _fail(self, reason: str) -> None:
        if self.ok is None:
            self.ok = False
            self.reason = reason

    def _handover(self, t_s: float, why: str) -> None:
        """End of the controlled descent: the autopilot's LAND (its clock starts now)."""
        self.descending = False
        self.entered_s = t_s
        self._pending.append(Action.LAND)
        self._news.append(("land_handover", why))

    def _land(
        self, t_s: float, ok: bool, reason: str, armed: bool, in_air: bool, descend: bool = True
    ) -> None:
        self._descent_wanted = descend and self.phase in _OFFBOARD_PHASES
        if ok:
            if self.ok is None:
                self.ok, self.reason = True, reason
        else:
            self._fail(reason)
        if not armed and not in_air:
            self._go(Phase.LANDED, t_s, reason)  # on the ground already: nothing to land
        else:
            self._go(Phase.LAND, t_s, reason)

    # -- the step ------------------------------------------------------------------------
    def step(self, x: PhaseInputs) -> PhaseStep:
        """Advance the machine with the inputs of one loop step (``x.t_s`` monotonic s)."""
        t = x.t_s
        ev = set(x.events)
        to = self.timeouts
        ph = self.phase
        elapsed = t - self.entered_s

        if ph == Phase.INIT:
            self._go(Phase.CONNECT, t)
            ph, elapsed = self.phase, 0.0

        if "mission_failed" in ev:  # a fault doomed the mission; its handling follows
            self._fail(x.fault_reason or "failsafe")
        # operator commands and supervisor faults take precedence over normal progress
        if ph not in TERMINAL_PHASES:
            if "cmd_abort" in ev and ph != Phase.ABORTED:
                self._fail("operator abort")
                if x.armed or x.in_air:
                    self._go(Phase.ABORTED, t, "operator abort")
                else:
                    self._pending.clear()
                    self._go(Phase.ABORTED, t, "operator abort (on the ground)")
                    self._pending.clear()
            elif "fault_failsafe" in ev:
                self._fail(x.fault_reason or "failsafe")
                self._go(Phase.FAILSAFE, t, "supervisor failsafe")
            elif ph != Phase.LAND and ("cmd_land" in ev or "fault_land" in ev):
                why = "operator land" if "cmd_land" in ev else (x.fault_reason or "failsafe land")
                if ph in (Phase.CONNECT, Phase.WAIT_HEALTHY, Phase.ARM) and not x.armed:
                    self._fail(why)
                    self._go(Phase.ABORTED, t, why + " before take-off")
                    self._pending.clear()
                else:
                    self._land(t, False, why, x.armed, x.in_air)
            ph = self.phase
            elapsed = t - self.entered_s

        if ph == Phase.CONNECT:
            if "connect_ok" in ev:
                self._go(Phase.WAIT_HEALTHY, t)
            elif "connect_failed" in ev or elapsed > to.connect_s:
                self._fail("no vehicle link within connect_timeout_s")
                self._go(Phase.ABORTED, t, self.reason)
                self._pending.clear()
        elif ph == Phase.WAIT_HEALTHY:
            if x.healthy:
                self._go(Phase.ARM, t)
            elif "healthy_failed" in ev or elapsed > to.healthy_s:
                self._fail("vehicle not healthy within healthy_timeout_s")
                self._go(Phase.ABORTED, t, self.reason)
                self._pending.clear()
        elif ph == Phase.ARM:
            if x.armed:
                self._go(Phase.TAKEOFF, t)
            elif "arm_failed" in ev or elapsed > to.arm_s:
                self._fail("arming refused or timed out")
                self._go(Phase.ABORTED, t, self.reason)
                self._pending.clear()
        elif ph == Phase.TAKEOFF:
            if x.at_takeoff_alt and x.in_air:
                self._go(Phase.GOTO_START, t)
            elif "takeoff_failed" in ev or elapsed > to.takeoff_s:
                self._land(t, False, "take-off failed or timed out", x.armed, x.in_air)
        elif ph == Phase.GOTO_START:
            since, settled = settle_step(
                math.nan if self._at_start_since is None else self._at_start_since, t,
                x.near_start, x.at_start, to.start_settle_s, x.inside_start)
            # left the start point: the settle clock restarts
            self._at_start_since = None if math.isnan(float(since)) else float(since)
            if "offboard_failed" in ev:
                self._land(t, False, "offboard start refused", x.armed, x.in_air, descend=False)
            elif bool(settled):
                # settled at the start (not just passing through it): the formation then
                # starts from rest, with the observer's bias estimate warm. The clock runs on
                # the position alone (an EKF's velocity noise flickers the speed test: PX4
                # EKF2 0.3-0.4 m/s RMS); the speed must be low at the step that ends it
                self._go(Phase.READY, t)
            elif elapsed > to.takeoff_s:
                why = "start point not reached within takeoff_timeout_s"
                self._land(t, False, why, True, True)
        elif ph == Phase.READY:
            gone = [p for p in self.peer_ids if x.peer_phases.get(p) in _LEFT]
            if gone:
                self._land(t, False, f"agent {gone[0]} left before the barrier", True, True)
            elif all(x.peer_phases.get(p) in _READY_OR_LATER for p in self.peer_ids):
                self._news.append(("barrier", "every agent READY"))
                self._go(Phase.FORMATION, t)
            elif elapsed > to.barrier_s:
                missing = [p for p in self.peer_ids if x.peer_phases.get(p) not in _READY_OR_LATER]
                self._land(t, False, f"barrier timeout: agents {missing} not ready", True, True)
        elif ph in _FORMATION_PHASES:
            self._formation_step(x)
        elif ph == Phase.LAND and self.descending:
            if x.landed and not x.armed:
                self.descending = False
                if self.ok is None:
                    self._fail("landed without a completed formation")
                self._go(Phase.LANDED, t, "landed and disarmed")
            elif "descent_fault" in ev:
                self._handover(t, "descent fault: plain LAND")
            elif "descent_done" in ev:
                self._handover(t, "low and clear: autopilot LAND")
            elif elapsed > to.land_descent_s:
                self._handover(t, "descent timeout: plain LAND")
        elif ph == Phase.LAND:
            if x.landed and not x.armed:
                if self.ok is None:
                    self._fail("landed without a completed formation")
                self._go(Phase.LANDED, t, "landed and disarmed")
            elif "land_failed" in ev or elapsed > to.land_s:
                self._fail(self.reason or "landing timed out")
                self._news.append(("land_timeout", "not landed and disarmed in land_timeout_s"))
                self._go(Phase.FAILSAFE, t, "land timeout")
        elif ph == Phase.ABORTED:
            pass

        for p, v in x.peer_phases.items():
            self._last_peer[p] = v
        return self._emit()

    def _formation_step(self, x: PhaseInputs) -> None:
        t = x.t_s
        peers = x.peer_phases
        finished = [
            p
            for p in self.peer_ids
            if peers.get(p) in (Phase.LAND, Phase.LANDED) and self._last_peer.get(p) == Phase.HOLD
        ]
        left = [p for p in self.peer_ids if peers.get(p) in _LEFT and p not in finished]
        all_conv = all(x.converged.get(a, False) for a in (self.agent_id, *self.peer_ids))
        assert self.formation_start_s is not None
        if finished and (self.phase == Phase.HOLD or not left):
            why = f"formation held (agent {finished[0]} completed its hold)"
            self._land(t, True, why, True, True)
            return
        if left:
            why = f"agent {left[0]} left the formation ({peers[left[0]].name})"
            self._land(t, False, why, True, True)
            return
        if self.phase == Phase.FORMATION and all_conv:
            self.hold_start_s = t
            self._go(Phase.HOLD, t, "every agent converged")
        elif self.phase == Phase.HOLD and not all_conv:
            self.hold_start_s = None
            self._go(Phase.FORMATION, t, "convergence lost")
        elif self.phase == Phase.HOLD and self.hold_start_s is not None:
            if t - self.hold_start_s >= self.timeouts.hold_s:
                self._land(t, True, "formation converged and held", True, True)
                return
        over = t - self.formation_start_s > self.timeouts.formation_s
        if self.phase in _FORMATION_PHASES and over:
            self._land(t, False, "formation not converged and held within duration_s", True, True)

    def _emit(self) -> PhaseStep:
        control = _CONTROL.get(self.phase, Control.NONE)
        if self.phase == Phase.LAND and self.descending:
            control = Control.LAND
        step = PhaseStep(
            phase=self.phase,
            control=control,
            actions=tuple(self._pending),
            events=tuple(self._news),
            done=self.phase in TERMINAL_PHASES,
            ok=self.ok if self.phase in TERMINAL_PHASES else None,
            reason=self.reason,
        )
        self._pending = []
        self._news = []
        return step
