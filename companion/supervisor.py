"""Failsafes of one companion (pure: no I/O, no clock; the agent loop feeds it every step).

Each fault has one defined behaviour (the flight-log event name in brackets):

(a) **Agent stale / lost** [``neighbour_stale``, ``neighbour_fresh``, ``neighbour_lost``].
    Stale (sample older than ``stale_after_ms``): the agent's row is NaN, so the law drops its
    terms; logged once per transition, no other action (a short gap is normal on a radio).
    Lost (older than ``lost_after_ms`` or its liveliness token gone) in a flying phase
    (GOTO_START .. HOLD): **hold** the current position (a speed-limited PD to the point where
    the loss was seen), keeping the repulsion from every fresh agent AND from the lost agent's
    last known position (its autopilot holds there after its own offboard loss), for
    ``lost_hold_s``; then **land**; the mission fails. Why: continuing the formation without a
    member leaves its partners chasing terms that cannot be satisfied; holding is the stable
    state whose only risk is the lost vehicle, which we keep repelling; landing bounds the time
    spent without a full picture. An agent that had already left (LAND, LANDED, ABORTED,
    FAILSAFE) is not a fault when its token goes: the phase machine handles it.
(b) **Vehicle link lost** [``link_lost``]: stop commanding (no setpoint can reach the vehicle
    anyway; the loop neutralises MAVSDK's replay with a zero-velocity setpoint on a best-effort
    basis and then closes the link, which stops the replay); phase FAILSAFE: the autopilot's own
    failsafe (PX4 offboard loss -> Hold/Land, ArduCopter GUID_TIMEOUT -> hover) takes over.
(c) **Autopilot left offboard by itself** [``offboard_lost``] (RC override, its own failsafe,
    a GCS): do not fight it: stop commanding (one zero-velocity setpoint so that nothing stale
    is left to replay if offboard is re-entered), no mode change, phase FAILSAFE, report.
(d) **Pair too close** [``collision_risk``, ``collision_clear``]: some pair with r_ij <
    c_ij + ``collision_margin_m`` (this agent's view, every agent with a known position, stale
    ones included): **emergency**: only the repulsive terms, pushed to ``max_accel_mps2``, plus
    damping in what is left; leaves the emergency with hysteresis (margin above twice the
    threshold). Does not end the mission by itself.
(e) **Geofence** [``geofence``]: horizontal distance from the origin above
    ``geofence_radius_m``, or z above ``geofence_max_alt_m`` (flying phases), or below
    ``geofence_min_alt_m`` (READY, FORMATION, HOLD): hold (brake) for ``geofence_hold_s``, then
    land; the mission fails.
(f) **Controller stall** [``stall``]: a loop period above ``stall_s`` (max(0.2 s, 5 nominal
    periods), at most 0.5 s). MAVSDK would replay the last acceleration for the whole stall, so
    the vehicle link runs a watchdog thread that replaces an acceleration older than its
    ``stale_setpoint_s`` by zero velocity (reported as the link event ``stale_setpoint``). The
    supervisor logs the stall; the next step sends a fresh setpoint computed from fresh data.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from companion.status import Health, Phase

FLYING = frozenset({Phase.GOTO_START, Phase.READY, Phase.FORMATION, Phase.HOLD})
FORMATION_PHASES = frozenset({Phase.READY, Phase.FORMATION, Phase.HOLD})
_LEFT = frozenset({Phase.LAND, Phase.LANDED, Phase.ABORTED, Phase.FAILSAFE})
_TERMINAL = frozenset({Phase.LANDED, Phase.ABORTED, Phase.FAILSAFE})


class Override(StrEnum):
    """What the loop streams instead of (or as) the phase's own control."""

    NONE = "none"  # the phase's control
    HOLD = (
        "hold"  # PD to ``hold_point`` plus repulsion (fresh agents + lost agents' last positions)
    )
    EMERGENCY = "emergency"  # repulsion at max accel plus damping
    STOP = "stop"  # send nothing more (after one neutralising zero-velocity setpoint)


@dataclass(frozen=True)
class SupervisorConfig:
    """Thresholds (s, m, m/s^2). Build with :meth:`from_mission`."""

    rate_hz: float = 50.0
    collision_margin_m: float = 0.05
    geofence_radius_m: float = 100.0
    geofence_min_alt_m: float = 0.5
    geofence_max_alt_m: float = 40.0
    lost_hold_s: float = 3.0
    geofence_hold_s: float = 1.0
    stall_s: float = 0.2

    @classmethod
    def from_mission(cls, mission, lost_hold_s: float = 3.0) -> SupervisorConfig:
        """Thresholds from a loaded mission's [limits] and [mission] sections."""
        lim = mission.limits
        rate = float(mission.mission.rate_hz)
        return cls(
            rate_hz=rate,
            collision_margin_m=float(lim.collision_margin_m),
            geofence_radius_m=float(lim.geofence_radius_m),
            geofence_min_alt_m=float(lim.geofence_min_alt_m),
            geofence_max_alt_m=float(lim.geofence_max_alt_m),
            lost_hold_s=lost_hold_s,
            stall_s=stall_threshold_s(rate),
        )


def stall_threshold_s(rate_hz: float) -> float:
    """Loop period (s) above which the controller counts as stalled: max(0.2, 5/rate), <= 0.5."""
    return min(0.5, max(0.2, 5.0 / rate_hz))


@dataclass(frozen=True)
class PeerInfo:
    """What the loop knows about one other agent this step.

    ``status``: "unknown" | "fresh" | "stale" | "lost" (mesh PeerStatus names, lower case);
    ``pos_enu_m``: last known position (any age) or None; ``phase``: last published phase.
    """

    status: str
    pos_enu_m: np.ndarray | None = None
    phase: Phase | None = None


@dataclass(frozen=True)
class SupervisorInputs:
    """One step's facts. ``t_s`` monotonic s; ``pos_enu_m`` own position (ENU m);
    ``min_margin_m``: min over pairs (this agent and every agent with a known position, stale
    included) of r_ij - c_ij (inf if none); ``link_fault``: ``VehicleLink.fault()``;
    ``period_s``: time since the previous step started."""

    t_s: float
    phase: Phase
    pos_enu_m: np.ndarray | None
    peers: Mapping[int, PeerInfo] = field(default_factory=dict)
    min_margin_m: float = math.inf
    link_fault: str | None = None
    period_s: float = 0.0


@dataclass(frozen=True)
class Verdict:
    """The supervisor's decision for one step."""

    override: Override = Override.NONE
    hold_point: np.ndarray | None = None  # ENU m, for Override.HOLD
    obstacles: Mapping[int, np.ndarray] = field(default_factory=dict)  # lost agents' last pos
    events: tuple[tuple[str, str], ...] = ()
    request: str | None = None  # "fault_land" | "fault_failsafe" (a PhaseInputs event)
    failure: str | None = None  # set on the step a fault dooms the mission (first cause)
    health: Health = Health.NONE  # NEIGHBOURS_OK | BARRIER_FAULT | GEOFENCE bits


class Supervisor:
    """Stateful failsafe logic; :meth:`step` once per loop step (see the module docstring)."""

    def __init__(self, agent_id: int, peer_ids, cfg: SupervisorConfig) -> None:
        self.agent_id = agent_id
        self.peer_ids = tuple(int(p) for p in peer_ids if int(p) != agent_id)
        self.cfg = cfg
        self._status: dict[int, str] = {}
        self._lost: dict[int, np.ndarray] = {}
        self._hold_point: np.ndarray | None = None
        self._hold_since: float | None = None
        self._hold_limit_s = 0.0
        self._hold_reason = ""
        self._emergency = False
        self._stopped = False
        self._geofence = False
        self._land_requested = False
        self._failure: str | None = None
        self.counts: dict[str, int] = {}

    def _event(self, out: list, name: str, detail: str) -> None:
        out.append((name, detail))
        self.counts[name] = self.counts.get(name, 0) + 1

    def _start_hold(self, x: SupervisorInputs, limit_s: float, reason: str) -> None:
        if self._failure is None:
            self._failure = reason
        if self._hold_since is None:
            self._hold_point = _finite_point(x.pos_enu_m)  # None: taken at the next finite one
            self._hold_since = x.t_s
            self._hold_limit_s = limit_s
            self._hold_reason = reason
        else:
            self._hold_limit_s = min(self._hold_limit_s, limit_s)

    def step(self, x: SupervisorInputs) -> Verdict:
        """Evaluate every failsafe for one loop step."""
        ev: list[tuple[str, str]] = []
        cfg = self.cfg
        had_failure = self._failure is not None
        health = Health.NONE
        request: str | None = None
        flying = x.phase in FLYING

        # (f) stall: report (the link's watchdog has already replaced the stale setpoint)
        if x.phase not in _TERMINAL and x.period_s > cfg.stall_s:
            self._event(
                ev, "stall", f"loop period {x.period_s * 1e3:.0f} ms > {cfg.stall_s * 1e3:.0f} ms"
            )

        # (a) stale / lost agents
        all_fresh = True
        for pid in self.peer_ids:
            info = x.peers.get(pid, PeerInfo("unknown"))
            prev = self._status.get(pid, "unknown")
            st = info.status
            if st != "fresh":
                all_fresh = False
            if st != prev:
                if st == "stale" and prev == "fresh":
                    self._event(ev, "neighbour_stale", f"agent {pid} stale")
                elif st == "fresh" and prev in ("stale", "lost"):
                    self._event(ev, "neighbour_fresh", f"agent {pid} fresh again")
                elif st == "lost" and prev != "unknown":
                    left = info.phase in _LEFT
                    if left or not flying:
                        self._event(
                            ev, "neighbour_gone", f"agent {pid} gone ({_pname(info.phase)})"
                        )
                    else:
                        self._event(ev, "neighbour_lost", f"agent {pid} lost in {x.phase.name}")
                        if info.pos_enu_m is not None:
                            self._lost[pid] = np.array(info.pos_enu_m, dtype=float)
                        self._start_hold(x, cfg.lost_hold_s, f"agent {pid} lost")
                self._status[pid] = st
        if all_fresh:
            health |= Health.NEIGHBOURS_OK

        # (b), (c) link faults: stop commanding, the autopilot is in charge
        if x.link_fault and x.phase not in _TERMINAL and not self._stopped:
            if x.link_fault.startswith("offboard_lost"):
                if flying:
                    self._event(ev, "offboard_lost", x.link_fault)
                    self._stopped = True
            else:
                self._event(ev, "link_lost", x.link_fault)
                self._stopped = True
            if self._stopped:
                request = "fault_failsafe"
                self._failure = self._failure or x.link_fault
        new_failure = self._failure if (self._failure and not had_failure) else None
        if self._stopped:
            return Verdict(
                Override.STOP, events=tuple(ev), request=request, health=health,
                failure=new_failure,
            )  # fmt: skip

        # (e) geofence
        if flying and x.pos_enu_m is not None:
            p = np.asarray(x.pos_enu_m, dtype=float)
            r_h = float(math.hypot(p[0], p[1]))
            why = ""
            if r_h > cfg.geofence_radius_m:
                why = f"{r_h:.1f} m from the origin > {cfg.geofence_radius_m} m"
            elif p[2] > cfg.geofence_max_alt_m:
                why = f"z {p[2]:.2f} m > {cfg.geofence_max_alt_m} m"
            elif x.phase in FORMATION_PHASES and p[2] < cfg.geofence_min_alt_m:
                why = f"z {p[2]:.2f} m < {cfg.geofence_min_alt_m} m"
            if why:
                health |= Health.GEOFENCE
                if not self._geofence:
                    self._geofence = True
                    self._event(ev, "geofence", why)
                    self._start_hold(x, cfg.geofence_hold_s, "geofence: " + why)

        # (d) collision risk, with hysteresis
        if flying:
            thr = cfg.collision_margin_m
            if not self._emergency and x.min_margin_m < thr:
                self._emergency = True
                self._event(ev, "collision_risk", f"min margin {x.min_margin_m:.3f} m < {thr} m")
            elif self._emergency and x.min_margin_m > 2.0 * thr:
                self._emergency = False
                self._event(ev, "collision_clear", f"min margin {x.min_margin_m:.3f} m")
        else:
            self._emergency = False
        if self._emergency:
            health |= Health.BARRIER_FAULT

        # a hold started without a finite own position takes its point from the first one
        if self._hold_since is not None and self._hold_point is None:
            self._hold_point = _finite_point(x.pos_enu_m)

        # hold timer -> land
        if self._hold_since is not None and flying and not self._land_requested:
            if x.t_s - self._hold_since >= self._hold_limit_s:
                self._land_requested = True
                request = "fault_land"
                self._event(
                    ev, "failsafe_land", f"{self._hold_reason}: held {self._hold_limit_s:g} s"
                )

        if not flying:
            override = Override.NONE
        elif self._emergency:
            override = Override.EMERGENCY
        elif self._hold_since is not None:
            override = Override.HOLD
        else:
            override = Override.NONE
        return Verdict(
            override=override,
            hold_point=self._hold_point,
            obstacles=dict(self._lost),
            events=tuple(ev),
            request=request,
            health=health,
            failure=self._failure if (self._failure and not had_failure) else None,
        )

    @property
    def failed_reason(self) -> str:
        """Why the supervisor ended the mission ('' if it did not)."""
        return self._failure or ""


def _finite_point(p: np.ndarray | None) -> np.ndarray | None:
    """A copy of the ENU position ``p`` (m) if it is a finite 3-vector, else None: a hold
    point never comes from a missing or non-finite estimate (it would be the origin or NaN)."""
    if p is None:
        return None
    a = np.array(p, dtype=float).reshape(-1)
    return a if a.shape == (3,) and bool(np.all(np.isfinite(a))) else None


def _pname(p: Phase | None) -> str:
    return p.name if p is not None else "unknown phase"
