"""The emulator's autopilot mode machine, shared by every flavour. Pure: no sockets, no clock.

Every call takes ``now_s`` (the vehicle clock, seconds) and returns results; the caller (the
endpoint and the vehicle loop) does all I/O. Frames: this module works in the vehicle's local
NED frame (x north, y east, z down, metres, origin = the vehicle's home), like the MAVLink
messages it serves; :meth:`Autopilot.update` returns the acceleration command in NED m/s^2 and
a yaw target in NED radians, which ``sim_bridge.vehicle`` converts to the airframe's ENU.

What differs between autopilots lives in one class per flavour (:mod:`sim_bridge.flavours`:
:class:`~sim_bridge.flavours.px4.Px4Flavour`, the default, and
:class:`~sim_bridge.flavours.ardupilot.ArduPilotFlavour`): mode tables and custom_mode
encoding, arming policy, take-off, set-mode and setpoint rules, the flavour-specific modes with
their failsafes (PX4 OFFBOARD and its offboard loss after COM_OF_LOSS_T, AUTO.TAKEOFF;
ArduCopter GUIDED and GUID_TIMEOUT), auto-disarm, loop gains, landing speeds, the RTL profile,
the land-detector time and the estimator warm-up. This module keeps what is shared: the mode
and arming state, the holding modes, LAND, RTL, the land detector, the cascaded loops, events.

Timing (``timing``): "fast" (the default here) is instantly healthy and switches everything at
once. "real" behaves like the real autopilots in time (REAL_SITL.md section 2), from mechanisms:
an estimator warm-up (:class:`Warmup`: PX4's heading estimate settles after ~4 s, ArduCopter's
EKF3 is armable after ~23 s and has a position after ~41 s, each stage announced as ArduPilot
does), take-offs that spool up and ramp (PX4 COM_SPOOLUP_TIME, MPC_TKO_RAMP_T from a zero-thrust
velocity, MPC_TKO_SPEED; ArduCopter MOT_SPOOL_TIME, TKOFF_SLEW_TIME, WPNAV_ACCEL_Z, WPNAV_SPEED_UP
with a square-root approach), PX4's landing speed profile (MPC_LAND_ALT1/2/3, MPC_LAND_SPEED,
MPC_LAND_CRWL), land detectors (PX4 LNDMC_TRIG_TIME: ground contact, maybe landed, landed;
ArduCopter 1 s) and spool-down before ArduCopter's LAND disarm.

All position/velocity loops are cascaded: position error -> P (limited speed) -> velocity error
-> P plus feed-forward (limited acceleration), the flavour's gains (PX4 MPC_*, ArduCopter
PSC_*/WPNAV_*); their output is an acceleration for the same linearization that tracks offboard
acceleration setpoints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sim_bridge.autopilot_types import (  # noqa: F401 - re-exported: callers use ap.<NAME>
    ACCEPTED,
    DENIED,
    EKF_ATTITUDE,
    EKF_CONST_POS_MODE,
    EKF_POS_HORIZ_ABS,
    EKF_POS_HORIZ_REL,
    EKF_POS_VERT_ABS,
    EKF_PRED_POS_HORIZ_ABS,
    EKF_PRED_POS_HORIZ_REL,
    EKF_VELOCITY_HORIZ,
    EKF_VELOCITY_VERT,
    FAILED,
    FORCE_DISARM_MAGIC,
    FRAME_BODY_NED,
    FRAME_BODY_OFFSET_NED,
    FRAME_LOCAL_NED,
    FRAME_LOCAL_OFFSET_NED,
    G_MPS2,
    IDLE_DOWN_ACCEL_MPS2,
    LANDED_IN_AIR,
    LANDED_LANDING,
    LANDED_ON_GROUND,
    LANDED_TAKEOFF,
    LANDED_UNDEFINED,
    READY_STAGE,
    SEV_CRITICAL,
    SEV_ERROR,
    SEV_INFO,
    SEV_NOTICE,
    SEV_WARNING,
    STATE_ACTIVE,
    STATE_STANDBY,
    TEMPORARILY_REJECTED,
    TIMINGS,
    TM_AX,
    TM_AY,
    TM_AZ,
    TM_FORCE,
    TM_VX,
    TM_VY,
    TM_VZ,
    TM_X,
    TM_Y,
    TM_YAW,
    TM_YAW_RATE,
    TM_Z,
    UNSUPPORTED,
    Counters,
    Output,
    Result,
    Setpoint,
    StatusText,
    VehicleState,
    Warmup,
    WarmupStage,
    limit_norm,
)
from sim_bridge.flavours import Flavour, flavour_for
from sim_bridge.params import ParamTable

_NAN3 = np.full(3, np.nan)  # 'no feed-forward' (read-only: shared by every call)
_NAN3.flags.writeable = False

_INFLIGHT_ALIGN_HEIGHT_M = 1.5  # real timing: in-flight yaw alignment texts above this height


@dataclass
class _Guidance:
    """Targets of the current mode's position/velocity loop (NED; NaN = free axis)."""

    pos: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    yaw: float = 0.0


def warmup_for(flavour: str | Flavour, timing: str) -> Warmup:
    """The :class:`Warmup` of ``flavour`` (a name or a Flavour) with ``timing``."""
    if timing == "fast":
        return Warmup((READY_STAGE,))
    return Warmup(flavour_for(flavour).profile.warmup)


class Autopilot:
    """The mode machine. Feed it commands and setpoints; call :meth:`update` every tick.

    ``flavour`` is "px4" or "ardupilot" (any name :func:`sim_bridge.flavours.flavour_for`
    knows, or a :class:`~sim_bridge.flavours.Flavour`); ``params`` its :class:`ParamTable`;
    ``home_alt_amsl_m`` converts PX4's AMSL takeoff altitude to a height above home;
    ``timing`` is "fast" (instant start-up and switches) or "real" (see the module docstring).
    ``flavour`` is kept as the name; ``flav`` is the Flavour object it delegates to.
    """

    def __init__(self, flavour: str | Flavour, params: ParamTable, home_alt_amsl_m: float = 0.0,
                 timing: str = "fast") -> None:
        flav = flavour_for(flavour)
        if timing not in TIMINGS:
            raise ValueError(f"unknown timing {timing!r}")
        self.flav: Flavour = flav
        self.flavour = flav.name
        self.timing = timing
        self.real = timing == "real"
        self.warmup = warmup_for(flav, timing)
        self.boot_s: float | None = None
        self._takeoff_start_s = 0.0
        self._takeoff_vz = 0.0  # ArduCopter take-off climb-rate target (NED, m/s)
        self._contact_since_s: float | None = None  # land detector: on the ground since
        self._land_complete_s: float | None = None
        self._last_update_s: float | None = None
        self._inflight_aligned = False
        self.params = params
        self._limits_cache: tuple[int, object] | None = None  # (params.version, LoopLimits)
        self.home_alt_amsl_m = float(home_alt_amsl_m)
        self.mode = flav.profile.boot_mode
        self.armed = False
        self.armed_at_s = 0.0
        self.taken_off = False  # since arming
        self.landed_since_s: float | None = None
        self.setpoint: Setpoint | None = None
        self.last_setpoint_s = -math.inf
        self.counters = Counters()
        self._events: list[StatusText] = []
        self._changed = False
        self._state = VehicleState(np.zeros(3), np.zeros(3))
        self._guid = _Guidance()
        self._takeoff_target: np.ndarray | None = None  # NED position target of a takeoff
        self._rtl_stage = ""
        self._guided_stopped = False
        self.peer_heartbeat_s: dict[int, float] = {}  # HEARTBEAT sender sysid -> last time (s)
        self.gcs_failsafe = False  # ArduPilot GCS failsafe latched (until the heartbeat is back)

    def peer_heartbeat(self, sysid: int, now_s: float) -> None:
        """A HEARTBEAT from system ``sysid`` (a GCS or companion) arrived at ``now_s``."""
        self.peer_heartbeat_s[int(sysid)] = now_s

    # ------------------------------------------------------------------ reporting
    def drain_events(self) -> tuple[bool, list[StatusText]]:
        """(mode or arming changed since the last drain, STATUSTEXTs to send); clears both."""
        changed, events = self._changed, self._events
        self._changed, self._events = False, []
        return changed, events

    def _say(self, severity: int, text: str) -> None:
        self._events.append(StatusText(severity, text[:50]))

    def custom_mode(self) -> int:
        """HEARTBEAT custom_mode: PX4 main<<16 | sub<<24, ArduCopter the mode number."""
        return self.flav.custom_mode(self.mode)

    def base_mode(self) -> int:
        """HEARTBEAT base_mode: PX4 29 (+128 armed); ArduCopter 81, 89 in GUIDED (+128)."""
        return self.flav.base_mode(self.mode, self.armed)

    def system_status(self) -> int:
        """HEARTBEAT system_status: ACTIVE when armed, else STANDBY."""
        return STATE_ACTIVE if self.armed else STATE_STANDBY

    def landed_state(self) -> int:
        """EXTENDED_SYS_STATE landed_state (MAV_LANDED_STATE)."""
        if not self.armed or self.landed():
            return LANDED_ON_GROUND
        if self.mode == "LAND" or (self.mode == "RTL" and self._rtl_stage == "land"):
            return LANDED_LANDING
        if self.mode == "TAKEOFF" or self._takeoff_target is not None:
            return LANDED_TAKEOFF
        return LANDED_IN_AIR

    def mode_name(self) -> str:
        """Current mode name (PX4: HOLD/TAKEOFF/LAND/RTL/OFFBOARD; ArduCopter names)."""
        return self.mode

    def health(self) -> WarmupStage:
        """What the estimator and pre-arm checks report now (see :class:`Warmup`)."""
        return self.warmup.state

    def landed(self) -> bool:
        """The land detector's verdict: on the ground (real timing: after its trigger time)."""
        if not self.real:
            return self._state.on_ground
        return self._land_complete_s is not None or (
            self._contact_since_s is not None and not self.taken_off)

    # ------------------------------------------------------------------ helpers
    def _p(self, name: str) -> float:
        return self.params.get(name)

    def _set_mode(self, mode: str, now_s: float) -> None:
        if mode != self.mode:
            self.mode = mode
            self._changed = True
        self._enter(mode, now_s)

    def _enter(self, mode: str, now_s: float) -> None:
        s = self._state
        self._guid.yaw = s.yaw_ned_rad
        if mode in self.flav.profile.holding_modes:
            self._guid.pos = s.pos_ned_m.copy()
            self._takeoff_target = None
            self._guided_stopped = False
        elif mode == "LAND":
            self._guid.pos = s.pos_ned_m.copy()
            self._takeoff_target = None
        elif mode == "RTL":
            self._rtl_stage = "climb"
            self._takeoff_target = None
        else:
            self.flav.enter_mode(self, mode, now_s)

    # ------------------------------------------------------------------ commands
    def arm(self, now_s: float, force: bool = False) -> Result:
        """MAV_CMD_COMPONENT_ARM_DISARM param1=1 (``force`` = param2 21196)."""
        if self.armed:
            return Result(ACCEPTED)
        refusal = self.flav.arm_refusal(self, now_s, force)
        if refusal is not None:
            return refusal
        self.armed = True
        self.armed_at_s = now_s
        self.taken_off = not self._state.on_ground
        self.landed_since_s = now_s if self._state.on_ground else None
        self._changed = True
        self._enter(self.mode, now_s)
        self._say(SEV_INFO, self.flav.profile.armed_text)
        return Result(ACCEPTED)

    def disarm(self, now_s: float, force: bool = False) -> Result:
        """MAV_CMD_COMPONENT_ARM_DISARM param1=0; in the air only with ``force`` (kill)."""
        if not self.armed:
            return Result(ACCEPTED)
        if not self._state.on_ground and not force:
            return self.flav.disarm_refusal(self)
        self._do_disarm(now_s, "Disarmed by external command")
        return Result(ACCEPTED)

    def _do_disarm(self, now_s: float, why: str) -> None:
        self.armed = False
        self.taken_off = False
        self.landed_since_s = None
        self._takeoff_target = None
        self._changed = True
        self._say(SEV_INFO, why)
        self.flav.on_disarm(self, now_s)

    def _refuse(self, code: int, text: str) -> Result:
        self._say(SEV_CRITICAL if code != TEMPORARILY_REJECTED else SEV_WARNING, text)
        return Result(code, text)

    def takeoff(self, now_s: float, param7: float) -> Result:
        """MAV_CMD_NAV_TAKEOFF. PX4: param7 AMSL (NaN = MIS_TAKEOFF_ALT above home);
        ArduPilot: param7 metres above home, GUIDED and armed on the ground required."""
        return self.flav.takeoff(self, now_s, param7)

    def land(self, now_s: float) -> Result:
        """MAV_CMD_NAV_LAND: switch to LAND (no-op while disarmed on the ground)."""
        if not self.armed and self._state.on_ground:
            return Result(ACCEPTED)
        self._set_mode("LAND", now_s)
        return Result(ACCEPTED)

    def return_to_launch(self, now_s: float) -> Result:
        """MAV_CMD_NAV_RETURN_TO_LAUNCH: switch to RTL."""
        if not self.armed:
            return self._refuse(DENIED, "RTL denied: not armed")
        self._set_mode("RTL", now_s)
        return Result(ACCEPTED)

    def set_mode(
        self, now_s: float, base_mode: int, custom_main: int, custom_sub: int = 0
    ) -> Result:
        """MAV_CMD_DO_SET_MODE / SET_MODE. PX4: custom main/sub; ArduPilot: main = mode number."""
        if not (int(base_mode) & 1):
            return Result(UNSUPPORTED, "only custom modes are supported")
        return self.flav.set_mode(self, now_s, int(custom_main), int(custom_sub))

    def reposition(self, now_s: float, target_ned_m: tuple[float, float, float]) -> Result:
        """MAV_CMD_DO_REPOSITION: fly to ``target_ned_m`` (local NED) and hold there.

        PX4 switches to HOLD at the target; ArduPilot switches to GUIDED with a position target.
        """
        if not self.armed or self._state.on_ground:
            return self._refuse(TEMPORARILY_REJECTED, "Reposition denied: not flying")
        tgt = np.array([float(c) for c in target_ned_m])
        return self.flav.reposition(self, now_s, tgt)

    def reboot(self, now_s: float) -> Result:
        """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: back to the boot state (only when disarmed)."""
        if self.armed:
            return self._refuse(DENIED, "Reboot denied: vehicle armed")
        self.setpoint = None
        self.last_setpoint_s = -math.inf
        self.warmup = warmup_for(self.flav, self.timing)
        self.boot_s = now_s
        self._set_mode(self.flav.profile.boot_mode, now_s)
        return Result(ACCEPTED)

    # ------------------------------------------------------------------ setpoints
    def set_position_target(
        self,
        now_s: float,
        frame: int,
        type_mask: int,
        pos: tuple[float, float, float],
        vel: tuple[float, float, float],
        acc: tuple[float, float, float],
        yaw: float = math.nan,
        yaw_rate: float = math.nan,
    ) -> Result:
        """SET_POSITION_TARGET_LOCAL_NED (already addressed to this vehicle).

        Ignore bits and NaN both mean "not given" per axis. PX4: frames LOCAL_NED and
        BODY_NED; FORCE with acceleration dropped; an accepted setpoint is the offboard
        keep-alive (also while disarmed, when its acceleration is not applied). ArduPilot:
        only in GUIDED; frames 1, 7, 8, 9; FORCE with acceleration stops the vehicle.
        Returns ACCEPTED or the reason it was dropped (no ACK goes on the wire).
        """
        tm = int(type_mask)
        p = np.array([np.nan if tm & b else x for b, x in zip((TM_X, TM_Y, TM_Z), pos,
                                                              strict=True)], dtype=float)
        v = np.array([np.nan if tm & b else x for b, x in zip((TM_VX, TM_VY, TM_VZ), vel,
                                                              strict=True)], dtype=float)
        a = np.array([np.nan if tm & b else x for b, x in zip((TM_AX, TM_AY, TM_AZ), acc,
                                                              strict=True)], dtype=float)
        y = math.nan if tm & TM_YAW else float(yaw)
        yr = math.nan if tm & TM_YAW_RATE else float(yaw_rate)
        return self.flav.accept_setpoint(self, now_s, frame, tm, p, v, a, y, yr)

    def _drop(self, why: str) -> Result:
        self.counters.setpoints_rejected += 1
        return Result(DENIED, why)

    # ------------------------------------------------------------------ loops
    def _pos_vel_loop(
        self,
        pos_sp: np.ndarray,
        vel_ff: np.ndarray,
        acc_ff: np.ndarray,
        vmax_xy: float | None = None,
        vmax_up: float | None = None,
        vmax_dn: float | None = None,
    ) -> np.ndarray:
        """Cascaded P (position) -> P + feed-forward (velocity) -> limited acceleration, NED.

        Per axis: a position target gives a velocity target (plus velocity feed-forward), a
        velocity-only axis uses it directly, an axis with nothing brakes to zero velocity.
        Gains and default limits: the flavour's :meth:`~sim_bridge.flavours.Flavour.loop_limits`.
        """
        s = self._state
        cached = self._limits_cache
        if cached is None or cached[0] != self.params.version:  # the parameters changed
            cached = self._limits_cache = (self.params.version,
                                           self.flav.loop_limits(self.params))
        lim = cached[1]
        vmax_xy = lim.vmax_xy if vmax_xy is None else vmax_xy
        vmax_up = lim.vmax_up if vmax_up is None else vmax_up
        vmax_dn = lim.vmax_dn if vmax_dn is None else vmax_dn
        kp = np.array([lim.kp_xy, lim.kp_xy, lim.kp_z])
        kv = np.array([lim.kv_xy, lim.kv_xy, lim.kv_z])
        v_sp = np.zeros(3)
        fin_p, fin_v = np.isfinite(pos_sp), np.isfinite(vel_ff)
        v_sp[fin_p] = kp[fin_p] * (pos_sp[fin_p] - s.pos_ned_m[fin_p])
        v_sp[fin_v] += vel_ff[fin_v]
        v_sp = limit_norm(v_sp, vmax_xy)
        v_sp[2] = min(max(v_sp[2], -vmax_up), vmax_dn)
        a = kv * (v_sp - s.vel_ned_mps)
        fin_a = np.isfinite(acc_ff)
        a[fin_a] += acc_ff[fin_a]
        a = limit_norm(a, lim.amax_xy)
        a[2] = min(max(a[2], -lim.amax_up), lim.amax_dn)
        return a

    def _hold_output(self) -> np.ndarray:
        return self._pos_vel_loop(self._guid.pos, _NAN3, _NAN3)

    def _idle(self) -> Output:
        return Output(np.array([0.0, 0.0, IDLE_DOWN_ACCEL_MPS2]), self._guid.yaw, self.armed)

    def _out(self, a: np.ndarray) -> Output:
        return Output(a, self._guid.yaw, True)

    def _land_output(self, xy_target: np.ndarray) -> np.ndarray:
        height = -self._state.pos_ned_m[2]
        speed = self.flav.land_speed(self.params, height, self.real)
        target = np.array([xy_target[0], xy_target[1], np.nan])
        return self._pos_vel_loop(target, np.array([np.nan, np.nan, speed]), _NAN3)

    def _climb_start_s(self, spool_s: float) -> float:
        """When a take-off may start climbing: after the motors spun up since arming."""
        return max(self.armed_at_s + spool_s, self._takeoff_start_s)

    def update(self, now_s: float, state: VehicleState) -> Output:
        """Advance the mode machine to ``now_s`` with the vehicle ``state``; return the command."""
        self._state = state
        if self.boot_s is None:
            self.boot_s = now_s
        for text in self.warmup.advance(now_s - self.boot_s):
            self._say(SEV_INFO, text.format(alt=self.home_alt_amsl_m))
        inflight_texts = self.flav.profile.inflight_align_texts
        if (self.real and inflight_texts and not self._inflight_aligned
                and self.armed and -state.pos_ned_m[2] > _INFLIGHT_ALIGN_HEIGHT_M):
            self._inflight_aligned = True
            for text in inflight_texts:
                self._say(SEV_INFO, text)
        dt = now_s - self._last_update_s if self._last_update_s is not None else 0.0
        self._last_update_s = now_s
        self._check_ground(now_s)
        if not self.armed:
            self._guid.yaw = state.yaw_ned_rad
            return Output(np.zeros(3), state.yaw_ned_rad, False)
        self.flav.link_failsafe(self, now_s)
        if not self.armed:  # the failsafe disarmed a landed vehicle
            return Output(np.zeros(3), state.yaw_ned_rad, False)
        out = self.flav.mode_output(self, now_s, dt)
        if out is not None:
            return out
        mode = self.mode
        if mode == "LAND":
            if state.on_ground:
                return self._idle()
            return self._out(self._land_output(self._guid.pos))
        if mode == "RTL":
            return self._rtl_output(now_s)
        return self._hold_or_idle()

    def _hold_or_idle(self) -> Output:
        if self._state.on_ground:
            return self._idle()
        return self._out(self._hold_output())

    def _rtl_output(self, now_s: float) -> Output:
        s = self._state
        rtl_alt, cruise = self.flav.rtl_profile(self.params)
        alt = max(-s.pos_ned_m[2], rtl_alt)
        if self._rtl_stage == "climb":
            tgt = np.array([s.pos_ned_m[0], s.pos_ned_m[1], -alt])
            if not math.isfinite(self._guid.pos[0]) or self._guid.pos[2] != -alt:
                self._guid.pos = tgt
            if -s.pos_ned_m[2] >= rtl_alt - 0.3:
                self._rtl_stage = "return"
                self._guid.pos = np.array([0.0, 0.0, s.pos_ned_m[2]])
            return self._out(self._pos_vel_loop(self._guid.pos, _NAN3, _NAN3))
        if self._rtl_stage == "return":
            if math.hypot(s.pos_ned_m[0], s.pos_ned_m[1]) < 0.5:
                self._rtl_stage = "land"
                self._guid.pos = np.array([0.0, 0.0, np.nan])
            return self._out(self._pos_vel_loop(self._guid.pos, _NAN3, _NAN3, vmax_xy=cruise))
        if s.on_ground:
            return self._idle()
        return self._out(self._land_output(np.zeros(3)))

    # ------------------------------------------------------------------ ground / auto-disarm
    def _land_detector(self, now_s: float) -> None:
        """Real timing: declare "landed" after the flavour's detector trigger time on the
        ground (PX4: ground contact, maybe landed, landed = LNDMC_TRIG_TIME / 3 + / 3 + 1x;
        ArduCopter: LAND_DETECTOR_TRIGGER_SEC = 1 s)."""
        if not self._state.on_ground:
            self._contact_since_s = None
            self._land_complete_s = None
            return
        if self._contact_since_s is None:
            self._contact_since_s = now_s
        trigger = self.flav.land_detector_trigger_s(self.params)
        if self._land_complete_s is None and now_s - self._contact_since_s >= trigger:
            self._land_complete_s = now_s

    def _check_ground(self, now_s: float) -> None:
        s = self._state
        if self.real:
            self._land_detector(now_s)
        if not self.armed:
            return
        if not s.on_ground:
            self.taken_off = True
        if not (self.landed() if self.real else s.on_ground):
            self.landed_since_s = None
            return
        if self.landed_since_s is None:
            self.landed_since_s = now_s
            if self.taken_off:
                self._say(SEV_INFO, "Landing detected")
        self.flav.auto_disarm(self, now_s)
