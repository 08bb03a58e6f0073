"""The companion process of one drone: the real-time loop, the mission phases, the failsafes.

One asyncio task runs the loop at the mission rate on a monotonic deadline schedule (the next
deadline is the previous one plus the period, so sleeps do not accumulate drift; after an
overrun of more than one period the schedule restarts from now instead of bursting). Each step
is observe -> decide -> act (:mod:`companion.step`):

1. read: the vehicle telemetry, the neighbour table's snapshot, the operator commands, the
   link's events and fault (non-blocking reads);
2. :func:`companion.step.observe` (pure): own state in the mission ENU frame, the peers seen
   (positions, velocities, ages, fresh / stale / lost), r_ij (N, 3) with NaN rows for
   unknown/stale agents;
3. :func:`companion.step.decide` (pure, no I/O, no clock): the phase machine
   (:mod:`companion.phases`) and the failsafes (:mod:`companion.supervisor`), then the command:
   FORMATION/HOLD: ``agent_control`` -> ``saturate`` (repulsion first) -> + motion reference
   (added to the damping term, before saturation), or for ``law = "flight"`` the flown command
   (:func:`companion.control.command.view_formation_command`); GOTO_START/READY: a
   speed-limited PD to the start point with the law's repulsive terms kept first; failsafe
   hold / emergency from the supervisor; LAND (controlled descent): :mod:`companion.landing`
   through a speed loop, repulsion first, until the autopilot's LAND takes over; then, on
   every path, the braking-distance safety filter
   (:func:`companion.formation.safety.safe_command`, with the neighbours' positions and
   velocities from their state messages, fresh or stale, and the geofence altitudes as floor
   and ceiling);
4. :meth:`Agent.act` (the only awaits): the flight-log events, the one-shot actions, the Zenoh
   publication of the own state (phase, health bits included), ``neutralise`` or
   ``set_acceleration_enu`` on the link, the disarm request, the flight log's state line
   (every step in flying phases, 10 Hz otherwise).

Slow one-shot actions (connect, arm, take-off, offboard start, land, hold) run as separate
tasks; the loop keeps its rate meanwhile. The vehicle link's own watchdog thread replaces an
acceleration that is not refreshed within 0.3 s by zero velocity (controller stall).

Signals (SIGTERM, SIGHUP, SIGINT): the loop stops at its next step; if the vehicle is airborne
under the companion's control (TAKEOFF to HOLD, or the controlled descent of LAND) the agent
first asks the autopilot for ``phases.on_signal`` (``"hold"``: Hold / LOITER; ``"land"``:
LAND, then the autopilot disarms; always LAND during a landing), publishes its state as
ABORTED (the peers leave the formation and land), logs a ``signal`` event, writes the summary
and exits 1. A second signal while that runs exits at once (summary line, exit 1).
"""

from __future__ import annotations

import asyncio
import dataclasses
import os
import signal
import time
from collections.abc import Coroutine
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from companion.convergence import ConvergenceRule, ConvergenceTracker
from companion.flightlog import FlightLog
from companion.mesh.messages import AgentState
from companion.mesh.selection import SelectionParams, always_full, full_rate_mask
from companion.mesh.table import PeerView
from companion.phases import Action, PhaseMachine, PhaseTimeouts
from companion.status import Health, Phase
from companion.step import (
    AT_START_MAX_SPEED_MPS,
    DISARM_AFTER_LANDED_S,
    FAIL_EVENT,
    Decision,
    Event,
    LogEvent,
    StepConfig,
    StepState,
    decide,
    observe,
    record_sent,
)
from companion.supervisor import Supervisor, SupervisorConfig
from companion.vehicle.link import VehicleLink

__all__ = [
    "AT_START_MAX_SPEED_MPS",
    "DISARM_AFTER_LANDED_S",
    "Agent",
    "AgentMesh",
    "default_mavlink_url",
    "run_agent",
]


@runtime_checkable
class AgentMesh(Protocol):
    """What the loop uses of :class:`companion.mesh.mesh.Mesh` (times: monotonic ns)."""

    counters: dict[str, int]

    def table(self, now_ns: int | None = None) -> dict[int, PeerView]:
        """The watched agents' views at ``now_ns``."""

    def poll_commands(self) -> list[str]:
        """Operator commands since the last poll (``land``, ``abort``...)."""

    def next_state(self, pos_enu_m: Any, vel_enu_mps: Any, phase: Phase,
                   health: Health) -> AgentState:
        """This agent's next state message (ENU m, m/s)."""

    def publish(self, state: AgentState) -> bool | None:
        """Publish this agent's state; ValueError if not encodable; False if it was not
        handed to the network (counted and logged by the agent)."""

    def close(self) -> None:
        """Release the session (idempotent)."""


#: the signals that stop ``companion run`` (through the hold / land of ``phases.on_signal``)
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
#: phases in which the companion itself controls an airborne vehicle (LAND: only while it
#: streams the controlled descent)
_SIGNAL_ACT_PHASES = frozenset(
    (Phase.TAKEOFF, Phase.GOTO_START, Phase.READY, Phase.FORMATION, Phase.HOLD, Phase.LAND)
)
SIGNAL_ACTION_TIMEOUT_S = 6.0  # bound of the hold / land request after a signal


def selection_params(cfg: StepConfig, far_rate_hz: float = 0.0) -> SelectionParams:
    """The full-rate rule's constants (:mod:`companion.mesh.selection`) of an agent: its
    control period, ``limits.max_accel_mps2``, its safety filter's braking deceleration,
    reaction time and margin (:class:`companion.formation.safety.SafetyParams`) and the far
    period (``far_rate_hz``, Hz; 0: none)."""
    safety = cfg.flight.safety
    return SelectionParams(
        period_s=1.0 / cfg.rate_hz,
        max_accel_mps2=cfg.max_accel_mps2,
        brake_mps2=safety.brake_fraction * cfg.max_accel_mps2,
        reaction_s=safety.reaction_s,
        safety_margin_m=safety.margin_m,
        far_period_s=1.0 / far_rate_hz if far_rate_hz > 0 else 0.0,
    )


def default_mavlink_url(index: int) -> str:
    """PX4 SITL convention: agent index i listens on udpin://0.0.0.0:(14540 + i)."""
    return f"udpin://0.0.0.0:{14540 + index}"


class Agent:
    """One companion. ``run()`` flies the mission and returns the exit status (0 = completed).

    ``link`` (a :class:`companion.vehicle.link.VehicleLink`) and ``mesh`` (an
    :class:`AgentMesh`, e.g. :class:`companion.mesh.mesh.Mesh`) may be injected (tests); by
    default they are opened from the mission: ``open_link(mavlink_url, origin, autopilot)``
    and ``Mesh(mesh_config_for(...))``.
    """

    def __init__(
        self,
        mission: Any,
        agent_id: int,
        mavlink_url: str | None = None,
        log_dir: str | Path = ".",
        zenoh_base_port: int | None = None,
        link: VehicleLink | None = None,
        mesh: AgentMesh | None = None,
        response: str | None = None,
        autopilot: str | None = None,
    ) -> None:
        self.mission = mission
        self.agent_id = int(agent_id)
        # the step's constants: formation, gains, the flown command (companion.control: gains,
        # schedule, observer, safety filter constants), limits, landing footprints
        self.cfg = StepConfig.from_mission(mission, self.agent_id, response, autopilot)
        self.index = self.cfg.index
        agent_cfg = mission.agents[self.index]
        self.mavlink_url = mavlink_url or agent_cfg.mavlink or default_mavlink_url(self.index)
        self.rate_hz = self.cfg.rate_hz
        self.period_s = 1.0 / self.rate_hz
        self.zenoh_base_port = zenoh_base_port
        self.log = FlightLog(log_dir, self.agent_id)
        self._link: VehicleLink | None = link
        self._mesh: AgentMesh | None = mesh
        self.timeouts = PhaseTimeouts.from_mission(mission)
        self.state = StepState(
            machine=PhaseMachine(self.agent_id, self.cfg.ids, self.timeouts),
            supervisor=Supervisor(
                self.agent_id, self.cfg.ids, SupervisorConfig.from_mission(mission)
            ),
            convergence=ConvergenceTracker(ConvergenceRule.from_phases(mission.phases)),
        )
        self._tasks: set[asyncio.Task] = set()
        self._stop_signal: str | None = None
        self.setpoints_sent = 0
        self._setpoint_errors = 0
        self._publish_errors = 0
        self._disarm_errors = 0
        self._last_publish: Any = None
        self._summary_written = False
        self.on_signal = str(getattr(mission.phases, "on_signal", "hold"))
        #: install the stop-signal handlers in run(); off when a host process flying several
        #: agents (``sitl.host``, SITL only) dispatches the signals to each of its agents
        self.handle_signals = True
        # which peers come at the full rate (companion.mesh.selection); the others at the far
        # rate when the mesh has one
        self.selection = selection_params(
            self.cfg, float(getattr(mission.transport, "far_rate_hz", 0.0)))
        self._full_mask = always_full(self.cfg.spec, self.index)

    @property
    def phase(self) -> Phase:
        """The mission phase now."""
        return self.state.phase

    @property
    def steps(self) -> int:
        """Loop steps completed."""
        return self.state.steps

    # ---------------------------------------------------------------- plumbing
    def _open(self) -> None:
        if self._mesh is None:
            from companion.mesh.mesh import Mesh, mesh_config_for

            mcfg = mesh_config_for(self.mission, self.agent_id, self.zenoh_base_port)
            full = [i for k, i in enumerate(self.cfg.ids) if self._full_mask[k]]
            self._mesh = Mesh(mcfg, watch_ids=self.cfg.peers, full_rate_ids=full)
            from companion.mesh.doctor import DoctorInfo
            from companion.preflight import mission_sha256

            # answers `companion doctor` of the other drones from start-up (before arming)
            self._mesh.serve_doctor(DoctorInfo(self.agent_id, self.mission.mission.name,
                                               mission_sha256(self.mission), "run",
                                               lambda: self.phase.name))
        if self._link is None:
            from companion.vehicle.link import open_link
            from companion.vehicle.sanitise import Plausibility

            self._link = open_link(self.mavlink_url, self.mission.mission.origin, autopilot="auto",
                                   plausibility=Plausibility.from_mission(self.mission))

    def _event(self, name: str, detail: str, phase: str | None = None) -> None:
        self.log.event(str(name), detail, self.phase.name if phase is None else phase)

    def _spawn(self, coro: Coroutine[Any, Any, None], name: str | None = None) -> None:
        task = asyncio.create_task(coro, name=name)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def _spawn_action(self, action: Action) -> None:
        self._spawn(self._do_action(action), name=f"action-{action.value}")

    async def _do_action(self, action: Action) -> None:
        from companion.vehicle.link import LinkError

        link = self._link
        assert link is not None
        st = self.state
        to = self.timeouts
        try:
            if action == Action.CONNECT:
                await link.connect(to.connect_s)
                st.events.append(Event.CONNECT_OK)
                self._event(LogEvent.LINK, f"connected to {self.mavlink_url} ({link.autopilot})")
            elif action == Action.WAIT_HEALTHY:
                await link.wait_healthy(to.healthy_s)
                st.healthy = True
            elif action == Action.ARM:
                await link.arm()
            elif action == Action.TAKEOFF:
                await link.takeoff(self.cfg.takeoff_rel_m)
            elif action == Action.START_OFFBOARD:
                await link.start_offboard()
                st.offboard_ok = True
                self._event(LogEvent.OFFBOARD, "offboard control started")
            elif action == Action.LAND:
                st.offboard_ok = False
                for attempt in range(3):
                    try:
                        await link.land()
                        break
                    except LinkError as e:
                        if attempt == 2:
                            raise
                        self._event(LogEvent.LAND_RETRY, str(e))
                        await asyncio.sleep(0.5)
            elif action == Action.HOLD:
                st.offboard_ok = False
                await link.hold()
        except LinkError as e:
            st.events.append(FAIL_EVENT[action])
            self._event(LogEvent.ACTION_FAILED, f"{action.value}: {e}")
        except asyncio.CancelledError:
            raise
        except Exception as e:  # noqa: BLE001 - an action must never kill the loop
            st.events.append(FAIL_EVENT[action])
            self._event(LogEvent.ACTION_FAILED, f"{action.value}: {type(e).__name__}: {e}")

    def _on_signal(self, name: str) -> None:
        if self._stop_signal is None:
            self._stop_signal = name  # the loop sees it at its next step
            return
        # a second signal: exit now (the hold / land request may be stuck on a dead link)
        self.second_signal(name)
        os._exit(1)

    def second_signal(self, name: str) -> None:
        """A second stop signal ``name``: log it and write the summary (the caller exits)."""
        self._event(LogEvent.SIGNAL, f"second signal {name}: exit at once")
        self._write_summary(False, f"stopped by {self._stop_signal}, then {name}: exit at once "
                                   f"in {self.phase.name}")

    def _write_summary(self, ok: bool, reason: str) -> None:
        if self._summary_written:
            return
        self._summary_written = True
        counters = {}
        try:
            counters = dict(self._mesh.counters) if self._mesh is not None else {}
        except Exception:  # noqa: BLE001
            pass
        link_counters: dict[str, Any] = {}
        try:
            link_counters = dict(self._link.counters) if self._link is not None else {}
        except Exception:  # noqa: BLE001
            pass
        self.log.summary(
            ok=ok,
            reason=reason,
            setpoints_sent=self.setpoints_sent,
            nominal_rate_hz=self.rate_hz,
            final_phase=self.phase.name,
            steps=self.steps,
            mesh=counters,
            link=link_counters,
            dropped_samples=sum(v for k, v in counters.items() if k.startswith("dropped_")),
            publish_errors=self._publish_errors,
            disarm_errors=self._disarm_errors,
        )
        self.log.close()

    async def _stop_on_signal(self, name: str) -> tuple[bool, str]:
        """After a stop signal: hold or land an airborne vehicle that the companion controls
        (``phases.on_signal``), tell the peers (ABORTED), log it; returns the outcome."""
        link = self._link
        phase = self.phase
        tel = link.telemetry() if link is not None else None
        airborne = tel is not None and bool(tel.armed) and bool(tel.in_air)
        st = self.state
        if link is None or not airborne or phase not in _SIGNAL_ACT_PHASES or (
            phase == Phase.LAND and not st.commanding
        ):
            why = "autopilot landing" if phase == Phase.LAND else (
                "not airborne" if not airborne else f"autopilot in charge in {phase.name}")
            self._event(LogEvent.SIGNAL, f"{name}: stop and exit ({why}; nothing commanded)")
            return False, f"stopped by {name} in {phase.name}"
        action = "land" if (self.on_signal == "land" or phase == Phase.LAND) else "hold"
        mode = action.upper()
        for t in list(self._tasks):  # no one-shot action may race the request
            t.cancel()
        detail = f"{name}: airborne in {phase.name}: {mode} commanded"
        t_end = time.monotonic() + SIGNAL_ACTION_TIMEOUT_S
        err = ""
        while True:
            try:
                call = link.land() if action == "land" else link.hold()
                await asyncio.wait_for(call, max(0.1, t_end - time.monotonic()))
                err = ""
                break
            except Exception as e:  # noqa: BLE001 - LinkError, timeout, a dead link
                err = f"{type(e).__name__}: {e}"
                if time.monotonic() + 0.5 >= t_end:
                    break
                await asyncio.sleep(0.3)
        st.offboard_ok = False
        st.stopped_commanding = True
        if self._last_publish is not None:
            p = dataclasses.replace(self._last_publish, phase=Phase.ABORTED)
            for _ in range(3):
                self._publish_own(p)
        if err:
            self._event(LogEvent.SIGNAL, f"{detail} but not confirmed ({err}); exit")
            return False, f"stopped by {name} in {phase.name}; {mode} not confirmed: {err}"
        self._event(LogEvent.SIGNAL, f"{detail} and confirmed; exit")
        return False, f"stopped by {name} in {phase.name}; vehicle in {mode}"

    # ---------------------------------------------------------------- the loop
    async def run(self) -> int:
        """Fly the mission; returns 0 if completed, 1 on a mission failure."""
        loop = asyncio.get_running_loop()
        for s in STOP_SIGNALS if self.handle_signals else ():
            try:
                loop.add_signal_handler(s, self._on_signal, s.name)
            except (ValueError, RuntimeError):  # not the main thread
                pass
        self.log.start(
            mission=self.mission.mission.name,
            index=self.index,
            rate_hz=self.rate_hz,
            mavlink=self.mavlink_url,
        )
        ok, reason = False, "not started"
        try:
            self._open()
            ok, reason = await self._loop()
        except Exception as e:  # noqa: BLE001 - report, then clean up
            ok, reason = False, f"internal error: {type(e).__name__}: {e}"
            self._event(LogEvent.INTERNAL_ERROR, reason)
        finally:
            await self._shutdown()
            self._write_summary(ok, reason)
        return 0 if ok else 1

    async def _shutdown(self) -> None:
        for t in list(self._tasks):
            t.cancel()
        if self._tasks:
            await asyncio.wait(list(self._tasks), timeout=2.0)
        link = self._link
        if link is not None:
            if self.state.commanding:
                try:
                    await asyncio.wait_for(link.neutralise(), 1.0)
                except Exception:  # noqa: BLE001 - best effort
                    pass
            try:
                await asyncio.wait_for(link.close(), 6.0)
            except Exception:  # noqa: BLE001
                pass
        if self._mesh is not None:
            try:
                self._mesh.close()
            except Exception:  # noqa: BLE001
                pass

    async def _loop(self) -> tuple[bool, str]:
        period = self.period_s
        next_t = time.monotonic()
        prev_start: float | None = None
        while True:
            start = time.monotonic()
            period_s = (start - prev_start) if prev_start is not None else period
            prev_start = start
            if self._stop_signal is not None:
                return await self._stop_on_signal(self._stop_signal)
            try:
                done = await self.step(start, period_s)
            except Exception as e:  # noqa: BLE001 - one bad step must not crash the process
                self._event(LogEvent.STEP_ERROR, f"{type(e).__name__}: {e}")
                self.state.events.append(Event.FAULT_LAND)
                done = None
            if done is not None:
                return done
            self.state.steps += 1
            next_t += period
            now = time.monotonic()
            if next_t < now - period:  # overrun by more than a period: restart the schedule
                next_t = now
            await asyncio.sleep(max(0.0, next_t - now))

    async def step(self, t0: float, period_s: float) -> tuple[bool, str] | None:
        """One step started at ``t0`` (monotonic s): read, observe, decide, act."""
        link, mesh = self._link, self._mesh
        assert link is not None and mesh is not None
        now_ns = time.monotonic_ns()
        obs = observe(
            self.cfg, t0, now_ns, period_s,
            telemetry=link.telemetry(),
            views=mesh.table(now_ns),
            commands=mesh.poll_commands(),
            link_events=link.events(),
            link_fault=link.fault(),
        )
        self._select_rates(mesh, obs)
        return await self.act(decide(self.cfg, self.state, obs), t0)

    def _select_rates(self, mesh: AgentMesh, obs: Any) -> None:
        """Move the peers between the full and the far rate (:mod:`companion.mesh.selection`)
        from this step's view; a mesh without a far rate (or a test double) is left alone."""
        setter = getattr(mesh, "set_full_rate", None)
        if setter is None or not getattr(mesh, "far_rate_hz", 0.0) or obs.vel_mps is None \
                or obs.known_age_s is None:
            return
        mask = full_rate_mask(self.cfg.spec, self.index, self.selection, obs.vel_mps,
                              obs.known_rel_m, obs.known_vel_mps, obs.known_age_s,
                              self._full_mask)
        if not np.array_equal(mask, self._full_mask):
            self._full_mask = mask
            setter([i for k, i in enumerate(self.cfg.ids) if mask[k]])

    async def act(self, d: Decision, t0: float) -> tuple[bool, str] | None:
        """Do what ``d`` asks, in this order: the flight-log events, start the one-shot
        actions, publish the own state, neutralise or send the setpoint, request a disarm,
        the state line (its ``compute_ms`` from ``t0``, the step's monotonic start in s).
        Returns (ok, reason) once the mission is over, else None."""
        link, mesh = self._link, self._mesh
        assert link is not None and mesh is not None
        for name, detail, phase in d.log_events:
            self._event(name, detail, phase)
        for action in d.actions:
            self._spawn_action(action)
        if d.publish is not None:
            self._publish_own(d.publish)

        u = d.setpoint_mps2
        if d.neutralise:
            try:
                await asyncio.wait_for(link.neutralise(), 0.5)
            except Exception:  # noqa: BLE001 - link may be gone
                pass
            self.state.offboard_ok = False  # an offboard start that ended meanwhile included
        elif u is not None:
            try:
                await link.set_acceleration_enu(u)
                self.setpoints_sent += 1
            except Exception as e:  # noqa: BLE001 - the supervisor sees the fault next step
                self._setpoint_errors += 1
                if self._setpoint_errors in (1, 10, 100):
                    self._event(LogEvent.SETPOINT_ERROR, f"{type(e).__name__}: {e}")
                u = None
        record_sent(self.state, d, u)

        if d.disarm:
            self._event(LogEvent.DISARM, "landed but still armed: disarming")
            self._spawn(self._disarm())

        if d.log_state is not None:
            compute_ms = (time.monotonic() - t0) * 1e3
            self.log.state(u=u, compute_ms=compute_ms, **d.log_state)
        if d.done is not None:
            if d.final_publish is not None:
                p = d.final_publish
                for _ in range(p.repeats):
                    self._publish_own(p)
            return d.done
        return None


    def _publish_own(self, p: Any) -> None:
        """Publish the own state ``p`` (a Decision's publish); a failure (non-encodable state,
        Zenoh put error) is counted in ``publish_errors`` and logged (1st, 10th, 100th...)."""
        mesh = self._mesh
        assert mesh is not None
        self._last_publish = p
        why = ""
        try:
            if mesh.publish(mesh.next_state(p.pos_m, p.vel_mps, p.phase, p.health)) is False:
                why = "Zenoh put failed or the session is closed"
        except ValueError as e:
            why = f"ValueError: {e}"
        if why:
            self._publish_errors += 1
            if self._publish_errors in (1, 10, 100, 1000):
                self._event(LogEvent.PUBLISH_ERROR,
                            f"own state not published ({why}); {self._publish_errors} so far")

    async def _disarm(self) -> None:
        """Ask the vehicle to disarm; a failure is counted (``disarm_errors``) and logged."""
        link = self._link
        assert link is not None
        try:
            await asyncio.wait_for(link.disarm(), 5.0)
        except Exception as e:  # noqa: BLE001 - counted and logged; the next step retries
            self._disarm_errors += 1
            self._event(LogEvent.DISARM_FAILED, f"{type(e).__name__}: {e}")


async def _quiet(coro) -> None:
    try:
        await asyncio.wait_for(coro, 5.0)
    except Exception:  # noqa: BLE001
        pass


def run_agent(
    mission: Any,
    agent_id: int,
    mavlink_url: str | None = None,
    log_dir: str | Path = ".",
    zenoh_base_port: int | None = None,
    response: str | None = None,
    autopilot: str | None = None,
) -> int:
    """Run one companion to the end (blocking); returns the exit status (0 = completed).
    ``response`` / ``autopilot``: the vehicle the flown command's schedule assumes (default:
    the mission's ``[vehicle]`` fields)."""
    agent = Agent(mission, agent_id, mavlink_url, log_dir, zenoh_base_port,
                  response=response, autopilot=autopilot)
    return asyncio.run(agent.run())
