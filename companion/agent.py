"""The companion process of one drone: the real-time loop, the mission phases, the failsafes.

One asyncio task runs the loop at the mission rate on a monotonic deadline schedule (the next
deadline is the previous one plus the period, so sleeps do not accumulate drift; after an
overrun of more than one period the schedule restarts from now instead of bursting). Each step:

1. own state from the vehicle telemetry (mission ENU);
2. publish it on Zenoh (phase, health bits included);
3. the neighbour table -> relative positions r_ij (N, 3), NaN rows for unknown/stale agents;
4. the phase machine (:mod:`companion.phases`) and the failsafes (:mod:`companion.supervisor`);
5. the command: FORMATION/HOLD: ``agent_control`` -> ``saturate`` (repulsion first) -> + motion
   reference (added to the damping term, before saturation); GOTO_START/READY: a speed-limited
   PD to the start point with the law's repulsive terms kept first; failsafe hold / emergency
   from the supervisor; LAND (controlled descent): :mod:`companion.landing` through a speed
   loop, repulsion first, until the autopilot's LAND takes over; then, on every path, the
   braking-distance safety filter
   (:func:`companion.formation.safety.safe_command`, with the neighbours' positions and
   velocities from their state messages, fresh or stale, and the geofence altitudes as floor
   and ceiling) -> ``set_acceleration_enu``;
6. the flight log line (state every step in flying phases, 10 Hz otherwise).

Slow one-shot actions (connect, arm, take-off, offboard start, land, hold) run as separate
tasks; the loop keeps its rate meanwhile. The vehicle link's own watchdog thread replaces an
acceleration that is not refreshed within 0.3 s by zero velocity (controller stall).
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np

from companion import guidance, landing
from companion.control import command as flown
from companion.control.setup import flight_setup
from companion.convergence import ConvergenceRule, ConvergenceTracker
from companion.flightlog import FlightLog
from companion.formation.safety import safe_command
from companion.phases import (
    Action,
    Control,
    PhaseInputs,
    PhaseMachine,
    PhaseTimeouts,
)
from companion.status import Health, Phase
from companion.supervisor import (
    FLYING,
    Override,
    PeerInfo,
    Supervisor,
    SupervisorConfig,
    SupervisorInputs,
)

_FAIL_EVENT = {
    Action.CONNECT: "connect_failed",
    Action.WAIT_HEALTHY: "healthy_failed",
    Action.ARM: "arm_failed",
    Action.TAKEOFF: "takeoff_failed",
    Action.START_OFFBOARD: "offboard_failed",
    Action.LAND: "land_failed",
    Action.HOLD: "hold_failed",
}
AT_START_MAX_SPEED_MPS = 0.5  # READY needs the agent settled at its start point
DISARM_AFTER_LANDED_S = 4.0  # if the autopilot does not auto-disarm after landing


def default_mavlink_url(index: int) -> str:
    """PX4 SITL convention: agent index i listens on udpin://0.0.0.0:(14540 + i)."""
    return f"udpin://0.0.0.0:{14540 + index}"


class Agent:
    """One companion. ``run()`` flies the mission and returns the exit status (0 = completed).

    ``link`` and ``mesh`` may be injected (tests); by default they are opened from the mission:
    ``open_link(mavlink_url, origin, autopilot)`` and ``Mesh(mesh_config_for(...))``.
    """

    def __init__(
        self,
        mission: Any,
        agent_id: int,
        mavlink_url: str | None = None,
        log_dir: str | Path = ".",
        zenoh_base_port: int | None = None,
        link: Any = None,
        mesh: Any = None,
        response: str | None = None,
        autopilot: str | None = None,
    ) -> None:
        self.mission = mission
        self.agent_id = int(agent_id)
        self.index = mission.agent_index(self.agent_id)
        self.cfg = mission.agents[self.index]
        self.mavlink_url = mavlink_url or self.cfg.mavlink or default_mavlink_url(self.index)
        self.spec = mission.formation_spec()
        self.gains = mission.gains()
        self.ids = tuple(int(a.id) for a in mission.agents)
        self.peers = tuple(i for i in self.ids if i != self.agent_id)
        self.rate_hz = max(10.0, float(mission.mission.rate_hz))
        self.period_s = 1.0 / self.rate_hz
        self.lim = mission.limits
        self.ph = mission.phases
        self.start = np.array(self.cfg.start, dtype=float)
        self.spawn = np.array(self.cfg.spawn, dtype=float)
        climb_to = float(self.ph.takeoff_alt_m) if self.ph.takeoff_alt_m > 0 else self.start[2]
        self.takeoff_z = climb_to
        self.takeoff_rel_m = max(0.5, climb_to - self.spawn[2])
        self.motion = np.array(mission.motion.velocity_mps, dtype=float)
        self.c_row = np.asarray(self.spec.collision_distance_m)[self.index]
        big_r = np.asarray(self.spec.repulsion_range_m, dtype=float)[self.index]
        # obstacle range for a lost agent: its repulsion range, or the pair's desired distance
        d_row = np.asarray(self.spec.desired_distance_m, dtype=float)[self.index]
        self.obstacle_range = np.where(np.isfinite(d_row), d_row, big_r)
        self.zenoh_base_port = zenoh_base_port
        # the flown command (companion.control): gains, schedule, observer state
        self.flight = flight_setup(mission, response, autopilot)
        # safety filter: margin above the emergency margin (the filter acts first) and the
        # vehicle's reaction time in the braking distance (companion.control.setup)
        self.safety = self.flight.safety
        self.cmd_state = flown.CommandState.zeros()
        self._obs_v: np.ndarray | None = None
        self._bias = np.zeros(3)
        self._known_vel = np.full((self.spec.n, 3), np.nan)
        self._motion_t0: float | None = None
        self.log = FlightLog(log_dir, self.agent_id)
        self._link = link
        self._mesh = mesh
        self.convergence = ConvergenceTracker(ConvergenceRule.from_phases(mission.phases))
        # landing footprints kept apart by 3 sigma of two estimates more than the default margin:
        # the autopilot's own LAND after the hand-over holds position on its (noisy) estimate
        from companion.control.setup import relative_position_sigma_m

        lp = landing.LandingParams.from_phases(mission.phases)
        sigma = relative_position_sigma_m(mission, response, autopilot)
        self.landing = dataclasses.replace(lp, margin_m=max(lp.margin_m, 3.0 * sigma))
        self.timeouts = PhaseTimeouts.from_mission(mission)
        self.machine = PhaseMachine(self.agent_id, self.ids, self.timeouts)
        self.supervisor = Supervisor(
            self.agent_id, self.ids, SupervisorConfig.from_mission(mission)
        )
        # loop state
        self.phase = Phase.INIT
        self._events: list[str] = []
        self._tasks: set[asyncio.Task] = set()
        self._healthy = False
        self._offboard_ok = False
        self._stopped_commanding = False
        self._stop_signal: str | None = None
        self._motion_active = False
        self._landed_since: float | None = None
        self._disarm_sent = False
        self.setpoints_sent = 0
        self.steps = 0
        self._setpoint_errors = 0
        self._last_tel_ns = 0

    # ---------------------------------------------------------------- plumbing
    def _open(self) -> None:
        if self._mesh is None:
            from companion.mesh.mesh import Mesh, mesh_config_for

            mcfg = mesh_config_for(self.mission, self.agent_id, self.zenoh_base_port)
            self._mesh = Mesh(mcfg, watch_ids=self.peers)
        if self._link is None:
            from companion.vehicle.link import open_link

            self._link = open_link(self.mavlink_url, self.mission.mission.origin, autopilot="auto")

    def _event(self, name: str, detail: str) -> None:
        self.log.event(name, detail, self.phase.name)

    def _spawn_action(self, action: Action) -> None:
        task = asyncio.create_task(self._do_action(action), name=f"action-{action.value}")
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _do_action(self, action: Action) -> None:
        from companion.vehicle.link import LinkError

        link = self._link
        to = self.timeouts
        try:
            if action == Action.CONNECT:
                await link.connect(to.connect_s)
                self._events.append("connect_ok")
                self._event("link", f"connected to {self.mavlink_url} ({link.autopilot})")
            elif action == Action.WAIT_HEALTHY:
                await link.wait_healthy(to.healthy_s)
                self._healthy = True
            elif action == Action.ARM:
                await link.arm()
            elif action == Action.TAKEOFF:
                await link.takeoff(self.takeoff_rel_m)
            elif action == Action.START_OFFBOARD:
                await link.start_offboard()
                self._offboard_ok = True
                self._event("offboard", "offboard control started")
            elif action == Action.LAND:
                self._offboard_ok = False
                for attempt in range(3):
                    try:
                        await link.land()
                        break
                    except LinkError as e:
                        if attempt == 2:
                            raise
                        self._event("land_retry", str(e))
                        await asyncio.sleep(0.5)
            elif action == Action.HOLD:
                self._offboard_ok = False
                await link.hold()
        except LinkError as e:
            self._events.append(_FAIL_EVENT[action])
            self._event("action_failed", f"{action.value}: {e}")
        except asyncio.CancelledError:
            raise
        except Exception as e:  # noqa: BLE001 - an action must never kill the loop
            self._events.append(_FAIL_EVENT[action])
            self._event("action_failed", f"{action.value}: {type(e).__name__}: {e}")

    def _on_signal(self, name: str) -> None:
        if self._stop_signal is None:
            self._stop_signal = name
        loop = asyncio.get_running_loop()
        for s in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.remove_signal_handler(s)
            except (ValueError, RuntimeError):
                pass

    # ---------------------------------------------------------------- the loop
    async def run(self) -> int:
        """Fly the mission; returns 0 if completed, 1 on a mission failure."""
        loop = asyncio.get_running_loop()
        for s in (signal.SIGINT, signal.SIGTERM):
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
            self._event("internal_error", reason)
        finally:
            await self._shutdown()
            counters = {}
            try:
                counters = dict(self._mesh.counters) if self._mesh is not None else {}
            except Exception:  # noqa: BLE001
                pass
            link_counters = dict(getattr(self._link, "counters", {}) or {})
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
            )
            self.log.close()
        return 0 if ok else 1

    async def _shutdown(self) -> None:
        for t in list(self._tasks):
            t.cancel()
        if self._tasks:
            await asyncio.wait(list(self._tasks), timeout=2.0)
        link = self._link
        if link is not None:
            if self._offboard_ok and not self._stopped_commanding:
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
                self._event("signal", f"{self._stop_signal}: stop commanding and exit")
                return False, f"stopped by {self._stop_signal} in {self.phase.name}"
            try:
                done = await self._step(start, period_s)
            except Exception as e:  # noqa: BLE001 - one bad step must not crash the process
                self._event("step_error", f"{type(e).__name__}: {e}")
                self._events.append("fault_land")
                done = None
            if done is not None:
                return done
            self.steps += 1
            next_t += period
            now = time.monotonic()
            if next_t < now - period:  # overrun by more than a period: restart the schedule
                next_t = now
            await asyncio.sleep(max(0.0, next_t - now))

    async def _step(self, t0: float, period_s: float) -> tuple[bool, str] | None:
        link, mesh = self._link, self._mesh
        now_ns = time.monotonic_ns()
        tel = link.telemetry()
        pos = vel = None
        health = Health.NONE
        if tel is not None and np.all(np.isfinite(tel.pos_enu_m)):
            pos = np.asarray(tel.pos_enu_m, dtype=float)
            vel = np.nan_to_num(np.asarray(tel.vel_enu_mps, dtype=float))
            if (now_ns - tel.t_ns) * 1e-9 < 0.5:
                health |= Health.LINK_OK
            if tel.local_position_ok or tel.health_ok:
                health |= Health.POSITION_OK
            if tel.armed:
                health |= Health.ARMED
            if tel.offboard:
                health |= Health.OFFBOARD

        # neighbour table
        views = mesh.table(now_ns)
        peer_info: dict[int, PeerInfo] = {}
        peer_phases: dict[int, Phase] = {}
        converged: dict[int, bool] = {}
        nbr_age_ms: dict[int, float | None] = {}
        known_rel = np.full((self.spec.n, 3), np.nan)
        known_vel = np.full((self.spec.n, 3), np.nan)
        for pid in self.peers:
            v = views.get(pid)
            st = v.state if v is not None else None
            status = v.status.name.lower() if v is not None else "unknown"
            peer_info[pid] = PeerInfo(
                status, st.pos_enu_m if st is not None else None, st.phase if st else None
            )
            if st is not None:
                peer_phases[pid] = st.phase
                converged[pid] = bool(st.health & Health.CONVERGED) and status == "fresh"
                nbr_age_ms[pid] = v.age_ns * 1e-6 if v.age_ns is not None else None
                if pos is not None and status in ("fresh", "stale"):
                    known_rel[self.spec.index(pid)] = st.pos_enu_m - pos
                    known_vel[self.spec.index(pid)] = st.vel_enu_mps
            else:
                nbr_age_ms[pid] = None

        # commands
        for cmd in mesh.poll_commands():
            if cmd in ("land", "abort"):
                self._events.append(f"cmd_{cmd}")
                self._event("command", f"operator {cmd}")

        # link events (stale setpoint replaced by the watchdog, offboard loss...)
        for e in link.events() if hasattr(link, "events") else ():
            self._event("link_" + e if not e.startswith("link") else e, e)

        # the flown command's observer: runs while the companion commands the vehicle
        commanding = self._offboard_ok and not self._stopped_commanding
        self._obs_v, self._bias = None, np.zeros(3)
        if pos is not None and commanding and self.flight.params.flight:
            self._obs_v, self._bias = flown.observer_step(
                self.cmd_state, pos, vel, min(period_s, 0.2), self.flight.params)
        elif not commanding:
            flown.reset(self.cmd_state)
        self._known_vel = known_vel

        # control terms (needed for the supervisor's margin and for the command)
        terms = None
        rel = None
        margin = math.inf
        closest = None
        if pos is not None:
            rel = mesh.relative_positions(pos, self.ids, now_ns)
            rel[self.index] = 0.0
            terms = _agent_control(self.spec, self.gains, self.index, rel, vel)
            m_known, j_known = guidance.min_margin_m(known_rel, self.c_row, self.index)
            margin = min(terms.min_margin_m, m_known)
            closest = j_known
        sv = self.supervisor.step(
            SupervisorInputs(
                t_s=t0,
                phase=self.phase,
                pos_enu_m=pos,
                peers=peer_info,
                min_margin_m=margin,
                link_fault=link.fault(),
                period_s=period_s,
            )
        )
        for name, detail in sv.events:
            self._event(name, detail)
        health |= sv.health
        fault_reason = self.supervisor.failed_reason
        if sv.failure:
            self._events.append("mission_failed")
        if sv.request:
            self._events.append(sv.request)
            fault_reason = fault_reason or (sv.events[-1][1] if sv.events else "")

        # own convergence
        conv_d = conv_v = None
        own_conv = False
        if rel is not None and self.phase in (Phase.FORMATION, Phase.HOLD):
            _, conv_d, conv_v = guidance.own_convergence(
                self.spec,
                self.index,
                rel,
                float(self.ph.converged_distance_tol),
                float(self.ph.converged_volume_tol),
            )
            own_conv = self.convergence.update(t0, *guidance.own_errors(self.spec, self.index, rel))
        else:
            self.convergence.reset()
        if own_conv:
            health |= Health.CONVERGED
        converged[self.agent_id] = own_conv

        # phases
        at_start = False
        at_alt = False
        landed = bool(tel.landed) if tel is not None else False
        if pos is not None:
            at_start = bool(
                np.linalg.norm(pos - self.start) <= float(self.ph.start_tolerance_m)
                and np.linalg.norm(vel) <= AT_START_MAX_SPEED_MPS
            )
            climb = self.takeoff_z - self.spawn[2]
            at_alt = bool(pos[2] >= self.takeoff_z - max(0.3, 0.2 * climb))
        events, self._events = tuple(self._events), []
        step = self.machine.step(
            PhaseInputs(
                t_s=t0,
                healthy=self._healthy,
                armed=bool(tel.armed) if tel is not None else False,
                in_air=bool(tel.in_air) if tel is not None else False,
                landed=landed,
                at_takeoff_alt=at_alt,
                at_start=at_start,
                peer_phases=peer_phases,
                converged=converged,
                events=events,
                fault_reason=fault_reason,
            )
        )
        for name, detail in step.events:
            self._event(name, detail)
        self.phase = step.phase
        for action in step.actions:
            self._spawn_action(action)
        if step.phase == Phase.HOLD:
            self._motion_active = True

        # publish own state (after the phase update, so peers see the current phase)
        if pos is not None:
            pub_v = self._obs_v if self._obs_v is not None else vel
            try:
                mesh.publish(mesh.next_state(pos, pub_v, self.phase, health))
            except ValueError:
                pass

        # command
        u = None
        flying = self.phase in FLYING and step.control != Control.NONE
        if sv.override == Override.STOP or self.phase == Phase.FAILSAFE:
            if not self._stopped_commanding:
                self._stopped_commanding = True
                if self._offboard_ok:
                    try:
                        await asyncio.wait_for(link.neutralise(), 0.5)
                    except Exception:  # noqa: BLE001 - link may be gone
                        pass
                self._offboard_ok = False
        elif step.control == Control.LAND and not (
            self._offboard_ok and terms is not None and pos is not None
        ):
            self._events.append("descent_fault")  # next step: plain LAND
        elif (flying or step.control == Control.LAND) and self._offboard_ok \
                and terms is not None and pos is not None:
            z_min = float(self.lim.geofence_min_alt_m)
            if step.control == Control.LAND:
                u = self._descent_command(terms, pos, vel, peer_info, link)
                z_min = float(self.spawn[2])  # the ground: the descent goes below the fence
            else:
                u = self._command(step.control, sv, terms, rel, pos, vel, closest)
            own_v = self._obs_v if self._obs_v is not None else vel
            u = safe_command(
                u, self.index, known_rel, own_v, known_vel, self.c_row,
                float(self.lim.max_accel_mps2), self.safety,
                z_m=float(pos[2]), z_min_m=z_min, z_max_m=float(self.lim.geofence_max_alt_m),
            )
            try:
                await link.set_acceleration_enu(u)
                flown.sent(self.cmd_state, u)
                self.setpoints_sent += 1
            except Exception as e:  # noqa: BLE001 - the supervisor sees the fault next step
                self._setpoint_errors += 1
                if self._setpoint_errors in (1, 10, 100):
                    self._event("setpoint_error", f"{type(e).__name__}: {e}")
                u = None

        if u is None and self._obs_v is not None:
            flown.sent(self.cmd_state, np.zeros(3))  # nothing of ours reached the vehicle

        # landing: disarm if the autopilot does not do it by itself
        if self.phase == Phase.LAND and tel is not None and tel.landed and tel.armed:
            if self._landed_since is None:
                self._landed_since = t0
            elif t0 - self._landed_since > DISARM_AFTER_LANDED_S and not self._disarm_sent:
                self._disarm_sent = True
                disarm = getattr(link, "disarm", None)
                if disarm is not None:
                    self._event("disarm", "landed but still armed: disarming")
                    task = asyncio.create_task(_quiet(disarm()))
                    self._tasks.add(task)
                    task.add_done_callback(self._tasks.discard)

        compute_ms = (time.monotonic() - t0) * 1e3
        in_formation = self.phase in FLYING or step.control != Control.NONE
        every = max(1, round(self.rate_hz / 10.0))
        if in_formation or step.done or self.steps % every == 0:
            self.log.state(
                phase=self.phase.name,
                pos=pos,
                vel=vel,
                u=u,
                min_margin_m=margin if math.isfinite(margin) else None,
                nbr_age_ms=nbr_age_ms,
                period_ms=period_s * 1e3,
                compute_ms=compute_ms,
                record_timing=self.phase in (Phase.FORMATION, Phase.HOLD),
                override=sv.override.value,
                health=int(health),
                dist_err=conv_d,
                vol_err=conv_v,
            )
        if step.done:
            if self.phase == Phase.LANDED and pos is not None:
                for _ in range(3):  # let the peers see LANDED before the token goes
                    mesh.publish(mesh.next_state(pos, vel, self.phase, health))
            return bool(step.ok), step.reason or self.phase.name
        return None

    def _descent_command(
        self, terms: Any, pos: np.ndarray, vel: np.ndarray, peers: dict, link: Any
    ) -> np.ndarray:
        """LAND, controlled descent (:mod:`companion.landing`): the descent velocity through
        the speed loop, the law's repulsion first. Reports ``descent_done`` when low and clear,
        ``descent_fault`` when the autopilot left offboard."""
        rel_last = np.full((self.spec.n, 3), np.nan)  # last known positions, any age
        for pid, info in peers.items():
            if info.pos_enu_m is not None:
                rel_last[self.spec.index(pid)] = np.asarray(info.pos_enu_m, float) - pos
        v_des, ready = landing.descent_velocity(
            self.index, self.ids, pos, rel_last, self.c_row, float(self.spawn[2]), self.landing
        )
        fault = link.fault() or ""
        if fault.startswith("offboard_lost"):
            self._events.append("descent_fault")
        elif ready:
            self._events.append("descent_done")
        amax = float(self.lim.max_accel_mps2)
        v_obs = self._obs_v if self._obs_v is not None else vel
        a = landing.descent_accel(v_des, v_obs, amax, self.landing) - self._bias
        return guidance.with_repulsion(np.asarray(terms.repulsive, float), a, amax)

    def _command(
        self,
        control: Control,
        sv: Any,
        terms: Any,
        rel: np.ndarray,
        pos: np.ndarray,
        vel: np.ndarray,
        closest: int | None,
    ) -> np.ndarray:
        """The acceleration to send this step (ENU m/s^2), limited to max_accel_mps2."""
        amax = float(self.lim.max_accel_mps2)
        vmax = float(self.lim.max_speed_mps)
        rep = np.asarray(terms.repulsive, dtype=float)
        if sv.obstacles:
            ids = list(sv.obstacles)
            idx = [self.spec.index(i) for i in ids]
            pts = np.array([sv.obstacles[i] - pos for i in ids])
            rep = rep + guidance.obstacle_repulsion(
                pts,
                self.c_row[idx],
                self.obstacle_range[idx],
                float(self.gains.k_r),
                float(self.gains.barrier_epsilon_m),
            )
        if sv.override == Override.EMERGENCY:
            away = -rel[closest] if closest is not None else None
            return guidance.emergency_accel(rep, terms.damping, away, amax)
        v_obs = self._obs_v if self._obs_v is not None else vel
        if sv.override == Override.HOLD and sv.hold_point is not None:
            pd = guidance.point_pd_accel(sv.hold_point, pos, v_obs, vmax, amax) - self._bias
            return guidance.with_repulsion(rep, pd, amax)
        if control == Control.GOTO_START:
            pd = guidance.point_pd_accel(self.start, pos, v_obs, vmax, amax) - self._bias
            return guidance.with_repulsion(rep, pd, amax)
        if self.flight.params.flight:
            return self._flown_formation(rel, pos, v_obs, sv)
        # formation, law = "paper": the paper's law; the motion reference rides on the damping
        from companion.formation import saturate

        if self._motion_active and np.any(self.motion != 0.0):
            extra = float(self.gains.k_d) * self.motion
            terms = dataclasses.replace(
                terms, damping=terms.damping + extra, total=terms.total + extra
            )
        if sv.obstacles:
            terms = dataclasses.replace(
                terms,
                nonneighbour_repulsion=terms.nonneighbour_repulsion + (rep - terms.repulsive),
            )
        return np.asarray(saturate(terms, amax), dtype=float)

    def _flown_formation(self, rel: np.ndarray, pos: np.ndarray, v_obs: np.ndarray,
                         sv: Any) -> np.ndarray:
        """The flown formation command (companion.control): the law from this agent's view
        (:func:`view_control_parts`, the function the flight-model simulator calls), the
        anchor, then :func:`formation_command`. ENU m/s^2, before the safety filter."""
        from companion.formation.law import view_control_parts

        fs = self.flight
        q_seen = pos + rel  # NaN rows: not seen (stale or unknown)
        q_seen[self.index] = pos
        q_own = np.where(np.isfinite(q_seen), q_seen, 0.0)
        v_seen = np.where(np.isfinite(self._known_vel), self._known_vel, 0.0)
        v_seen[self.index] = v_obs
        rep, res = view_control_parts(self.spec, fs.gains, q_own[None], q_seen[None],
                                      v_seen[None], v_seen[None], rows=(self.index,))
        rep_i, res_i = rep[0, self.index], res[0, self.index]
        if sv.obstacles:  # lost agents' last positions keep repelling
            ids = list(sv.obstacles)
            idx = [self.spec.index(i) for i in ids]
            pts = np.array([sv.obstacles[i] - pos for i in ids])
            rep_i = rep_i + guidance.obstacle_repulsion(
                pts, self.c_row[idx], self.obstacle_range[idx], float(fs.gains.k_r),
                float(fs.gains.barrier_epsilon_m))
        anchor_pt = fs.anchor_m
        v_ref = None
        if self._motion_active and np.any(self.motion != 0.0):
            now = time.monotonic()
            if self._motion_t0 is None:
                self._motion_t0 = now
            anchor_pt = anchor_pt + self.motion * (now - self._motion_t0)
            v_ref = self.motion
        anc = None
        if fs.params.anchor == "centroid" and np.isfinite(q_seen).all():
            anc = flown.anchor_accel(q_seen.mean(axis=0), anchor_pt, fs.params.k_anchor)
        return np.asarray(
            flown.formation_command(rep_i, res_i, v_obs, self._bias, anc, fs.params, v_ref),
            dtype=float,
        )


def _agent_control(spec, gains, i, rel, vel):
    from companion.formation import agent_control

    return agent_control(spec, gains, i, rel, vel)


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
