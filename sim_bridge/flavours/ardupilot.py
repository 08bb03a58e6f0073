"""The ArduPilot flavour (ArduCopter SITL as measured in REAL_SITL.md): profile and behaviour.

ArduCopter mode numbers (STABILIZE 0 at boot, ALT_HOLD 2, GUIDED 4, LOITER 5, RTL 6, LAND 9,
POSHOLD 16, BRAKE 17) as custom_mode; setpoints only in GUIDED; acceleration setpoints ignored
while landed (NAV_TAKEOFF in GUIDED first); velocity/acceleration targets older than
GUID_TIMEOUT are zeroed (the vehicle stops and hovers, still GUIDED: ArduCopter's default on a
lost companion); the GCS failsafe (FS_GCS_ENABLE, default 0 = off) watches the HEARTBEAT of
system SYSID_MYGCS once seen and after FS_GCS_TIMEOUT without it switches to RTL (1, 2, 3, 6)
or LAND (4, 5, 7), disarms a landed vehicle and lets a LAND go on; LAND disarms on touchdown;
DISARM_DELAY auto-disarm on the ground. Without RC, the pilot modes (STABILIZE, ALT_HOLD,
POSHOLD, LOITER, BRAKE) hold position when airborne. PSC_*/WPNAV_* gains and limits (cm, cm/s
parameters); int32 parameters cast to float on the wire; the ardupilotmega dialect; nothing
streamed but HEARTBEAT and a slow SYS_STATUS until asked. Frames: local NED from home.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as apm_dialect

from sim_bridge.autopilot_types import (
    ACCEPTED,
    FAILED,
    FRAME_BODY_NED,
    FRAME_BODY_OFFSET_NED,
    FRAME_LOCAL_NED,
    FRAME_LOCAL_OFFSET_NED,
    G_MPS2,
    IDLE_DOWN_ACCEL_MPS2,
    SEV_CRITICAL,
    TM_FORCE,
    Output,
    Result,
    Setpoint,
    WarmupStage,
    sqrt_speed,
    yaw_rot,
)
from sim_bridge.flavours.base import Flavour, LoopLimits, Profile, frozen_rates
from sim_bridge.flavours.px4 import PX4_API_RATES, PX4_STREAMABLE
from sim_bridge.params import PARAM_TYPE_INT32, PARAM_TYPE_REAL32, Param, ParamTable

if TYPE_CHECKING:
    from sim_bridge.autopilot import Autopilot

_M = apm_dialect

# ArduCopter mode numbers by name
AP_MODES: dict[str, int] = {
    "STABILIZE": 0,
    "ALT_HOLD": 2,
    "GUIDED": 4,
    "LOITER": 5,
    "RTL": 6,
    "LAND": 9,
    "POSHOLD": 16,
    "BRAKE": 17,
}
AP_MODE_BY_NUMBER = {v: k for k, v in AP_MODES.items()}
AP_RATES = {_M.MAVLINK_MSG_ID_SYS_STATUS: 0.2}
# the common streams plus EKF_STATUS_REPORT (ardupilotmega dialect only)
AP_STREAMABLE = PX4_STREAMABLE | {_M.MAVLINK_MSG_ID_EKF_STATUS_REPORT}
AP_CAPABILITIES = 0xFBEF
AP_SW_VERSION = (4 << 24) | (5 << 16) | (0 << 8) | 255  # 4.5.0 official
MAV_AUTOPILOT_ARDUPILOTMEGA = _M.MAV_AUTOPILOT_ARDUPILOTMEGA
MSG_ID_SET_MODE = _M.MAVLINK_MSG_ID_SET_MODE  # ArduPilot acks SET_MODE with command 11
LAND_DETECTOR_TRIGGER_S = 1.0  # ArduCopter LAND_DETECTOR_TRIGGER_SEC (a constant)

# ArduCopter SITL (measured armable at 23 s, position ok at 41 s): the boot banner, EKF3 on two
# IMU cores initialising, tilt and yaw alignment, the GPS detected and fixed, pre-arm checks
# passing, then the EKF origin set and GPS fused (position), each announced by STATUSTEXT.
AP_WARMUP = (
    WarmupStage(0.0, texts=("ArduCopter V4.7.0-dev (90700977)", "Frame: QUAD/PLUS",
                            "RCOut: PWM:1-12", "Barometer 1 calibration complete",
                            "Barometer 2 calibration complete", "Init ArduCopter")),
    WarmupStage(0.5, texts=("AHRS: DCM active", "ArduPilot Ready")),
    WarmupStage(1.0, texts=("EKF3 IMU0 initialised", "EKF3 IMU1 initialised",
                            "AHRS: EKF3 active")),
    WarmupStage(2.0, aligned=True, texts=("EKF3 IMU0 tilt alignment complete",
                                          "EKF3 IMU1 tilt alignment complete")),
    WarmupStage(2.5, aligned=True, texts=("EKF3 IMU0 MAG0 initial yaw alignment complete",
                                          "EKF3 IMU1 MAG0 initial yaw alignment complete")),
    WarmupStage(4.0, aligned=True, gps=True,
                texts=("GPS 1: detected u-blox at 230400 baud",
                       "u-blox 1 HW: 00080000 SW: 1.00 (59842)")),
    WarmupStage(22.5, aligned=True, gps=True, armable=True,
                texts=("Field Elevation Set: {alt:.0f}m",)),
    WarmupStage(40.5, aligned=True, gps=True, armable=True, position=True,
                texts=("EKF3 IMU0 origin set", "EKF3 IMU1 origin set",
                       "EKF3 IMU0 is using GPS", "EKF3 IMU1 is using GPS")),
)
# ArduCopter's EKF3 completes its yaw alignment again once airborne (both IMU cores)
AP_INFLIGHT_TEXTS = ("EKF3 IMU0 MAG0 in-flight yaw alignment complete",
                     "EKF3 IMU1 MAG0 in-flight yaw alignment complete")

AP_PROFILE = Profile(
    name="ardupilot",
    dialect=apm_dialect,
    mav_autopilot=MAV_AUTOPILOT_ARDUPILOTMEGA,
    capabilities=AP_CAPABILITIES,
    sw_version=AP_SW_VERSION,
    api_rates_hz=frozen_rates(AP_RATES),
    gcs_rates_hz=frozen_rates(AP_RATES),
    streamable=AP_STREAMABLE,
    # a SET_MESSAGE_INTERVAL of 0 restores the emulator's long-standing default table (PX4's)
    reset_rates_hz=frozen_rates(PX4_API_RATES),
    boot_mode="STABILIZE",
    modes=tuple(AP_MODES),
    holding_modes=frozenset({"STABILIZE", "ALT_HOLD", "LOITER", "POSHOLD", "BRAKE"}),
    param_bytewise_ints=False,
    warmup=AP_WARMUP,
    inflight_align_texts=AP_INFLIGHT_TEXTS,
    armed_text="Arming motors",
    set_mode_ack_command=MSG_ID_SET_MODE,
    legacy_data_streams=True,
    info_texts_as_events=False,
    heartbeat_on_mode_change=True,
    home_float32=False,
    home_params=None,
    global_position_needs_home=False,
    gps_fix_before_warmup=False,
    gps_present_before_fix=False,
    home_unset_result=FAILED,  # ArduPilot fails the request
)


def _ardupilot_defaults(sysid: int) -> list[Param]:
    f, i = PARAM_TYPE_REAL32, PARAM_TYPE_INT32
    return [
        Param("SYSID_THISMAV", i, sysid, 1, 255),
        Param("FRAME_CLASS", i, 1, 0, 20),
        Param("GUID_TIMEOUT", f, 3.0, 0.1, 5.0),
        Param("DISARM_DELAY", i, 10, 0, 127),
        Param("MOT_SPOOL_TIME", f, 0.5, 0.0, 2.0),  # s, spool up (and down) time
        Param("TKOFF_SLEW_TIME", f, 2.0, 0.25, 5.0),  # s, take-off throttle slew to hover
        Param("WPNAV_ACCEL_Z", f, 100.0, 50.0, 500.0),  # cm/s/s, take-off/landing accel
        Param("LAND_ALT_LOW", i, 1000, 100, 10000),  # cm, below: LAND_SPEED
        Param("PILOT_TKOFF_ALT", f, 0.0, 0.0, 1000.0),
        Param("RTL_ALT", i, 1500, 200, 300000),  # cm
        Param("LAND_SPEED", i, 50, 30, 200),  # cm/s
        Param("WPNAV_SPEED", f, 1000.0, 20.0, 2000.0),  # cm/s
        Param("WPNAV_SPEED_UP", f, 250.0, 10.0, 1000.0),  # cm/s
        Param("WPNAV_SPEED_DN", f, 150.0, 10.0, 500.0),  # cm/s
        Param("WPNAV_ACCEL", f, 250.0, 50.0, 500.0),  # cm/s/s
        Param("PSC_POSXY_P", f, 1.0, 0.5, 2.0),
        Param("PSC_VELXY_P", f, 2.0, 0.1, 6.0),
        Param("PSC_POSZ_P", f, 1.0, 1.0, 3.0),
        Param("PSC_VELZ_P", f, 5.0, 1.0, 8.0),
        Param("ANGLE_MAX", i, 3000, 1000, 8000),  # cdeg
        Param("FS_GCS_ENABLE", i, 0, 0, 7),
        Param("FS_GCS_TIMEOUT", f, 5.0, 2.0, 120.0),  # s
        Param("SYSID_MYGCS", i, 255, 1, 255),  # the GCS whose HEARTBEAT the failsafe watches
    ]


class ArduPilotFlavour(Flavour):
    """ArduCopter behaviour: GUIDED rules and GUID_TIMEOUT, GUIDED take-off, LAND disarm."""

    name = "ardupilot"
    profile = AP_PROFILE

    # ------------------------------------------------------------------ mode encoding
    def custom_mode(self, mode: str) -> int:
        """The ArduCopter mode number."""
        return AP_MODES[mode]

    def decode_mode(self, custom_main: int, custom_sub: int = 0) -> str | None:
        """Mode number -> name (the sub mode is ignored)."""
        return AP_MODE_BY_NUMBER.get(int(custom_main))

    def split_custom_mode(self, custom_mode: int) -> tuple[int, int]:
        """(the mode number, 0)."""
        return int(custom_mode), 0

    def set_mode_message_base(self, base_mode: int) -> int:
        """ArduPilot takes SET_MODE.custom_mode whatever the base_mode custom flag."""
        return int(base_mode) | 1

    def base_mode(self, mode: str, armed: bool) -> int:
        """81, 89 in GUIDED (+ the guided flag), +128 when armed."""
        return (89 if mode == "GUIDED" else 81) | (128 if armed else 0)

    # ------------------------------------------------------------------ parameters
    def default_params(self, sysid: int) -> list[Param]:
        """ArduCopter names and defaults (a small real subset)."""
        return _ardupilot_defaults(sysid)

    # ------------------------------------------------------------------ loops and profiles
    def loop_limits(self, params: ParamTable) -> LoopLimits:
        """PSC_POSXY_P / PSC_POSZ_P, PSC_VELXY_P / PSC_VELZ_P, WPNAV_SPEED(_UP/_DN) and
        WPNAV_ACCEL (cm -> m); vertical acceleration limit 2.5 x WPNAV_ACCEL."""
        p = params.get
        amax_xy = p("WPNAV_ACCEL") / 100.0
        return LoopLimits(p("PSC_POSXY_P"), p("PSC_POSZ_P"), p("PSC_VELXY_P"), p("PSC_VELZ_P"),
                          p("WPNAV_SPEED") / 100.0, p("WPNAV_SPEED_UP") / 100.0,
                          p("WPNAV_SPEED_DN") / 100.0, amax_xy, 2.5 * amax_xy, 2.5 * amax_xy)

    def land_speed(self, params: ParamTable, height_m: float, real: bool) -> float:
        """LAND_SPEED below the switch height, WPNAV_SPEED_DN above (cm/s -> m/s); the
        switch height is 10 m (fast timing) or LAND_ALT_LOW (real timing)."""
        p = params.get
        if not real:
            return p("LAND_SPEED") / 100.0 if height_m < 10.0 else p("WPNAV_SPEED_DN") / 100.0
        if height_m > p("LAND_ALT_LOW") / 100.0:
            return p("WPNAV_SPEED_DN") / 100.0
        return p("LAND_SPEED") / 100.0

    def rtl_profile(self, params: ParamTable) -> tuple[float, float]:
        """(RTL_ALT, WPNAV_SPEED), cm -> m."""
        return params.get("RTL_ALT") / 100.0, params.get("WPNAV_SPEED") / 100.0

    def land_detector_trigger_s(self, params: ParamTable) -> float:
        """LAND_DETECTOR_TRIGGER_SEC, 1 s."""
        return LAND_DETECTOR_TRIGGER_S

    # ------------------------------------------------------------------ behaviour
    def arm_refusal(self, ap: Autopilot, now_s: float, force: bool) -> Result | None:
        """Pre-arm checks and the LAND/RTL modes refuse with FAILED."""
        if not ap.warmup.state.armable and not force:
            return ap._refuse(FAILED, "Arm: Accels inconsistent")
        if ap.mode in ("LAND", "RTL") and not force:
            return ap._refuse(FAILED, "Arm: Mode not armable")
        return None

    def disarm_refusal(self, ap: Autopilot) -> Result:
        """FAILED "Disarm: not landed"."""
        return ap._refuse(FAILED, "Disarm: not landed")

    def on_disarm(self, ap: Autopilot, now_s: float) -> None:
        """Nothing: ArduCopter stays in its mode when disarmed."""

    def takeoff(self, ap: Autopilot, now_s: float, param7: float) -> Result:
        """GUIDED, armed and on the ground required; param7 metres above home (<= 0 or NaN:
        PILOT_TKOFF_ALT, at least 1 m). Any guided target is replaced."""
        if ap.mode != "GUIDED":
            return ap._refuse(FAILED, "Takeoff: mode does not support user takeoff")
        if not ap.armed:
            return ap._refuse(FAILED, "Takeoff: motors not armed")
        if not ap._state.on_ground:
            return ap._refuse(FAILED, "Takeoff: already flying")
        alt = param7 if math.isfinite(param7) and param7 > 0 else max(
            ap._p("PILOT_TKOFF_ALT") / 100.0, 1.0
        )
        p = ap._state.pos_ned_m
        ap._takeoff_target = np.array([p[0], p[1], -alt])
        ap._takeoff_start_s = now_s
        ap._takeoff_vz = 0.0
        ap._guid.pos = ap._takeoff_target.copy()
        ap.setpoint = None  # a takeoff replaces any guided target
        ap._changed = True
        return Result(ACCEPTED)

    def set_mode(self, ap: Autopilot, now_s: float, custom_main: int, custom_sub: int) -> Result:
        """Any known mode number (RTL only armed); leaving GUIDED drops the guided target."""
        name = self.decode_mode(custom_main, custom_sub)
        if name is None:
            return ap._refuse(FAILED, f"Mode change to {int(custom_main)} failed")
        if name == "RTL" and not ap.armed:
            return ap._refuse(FAILED, "Mode change to RTL failed: not armed")
        ap._set_mode(name, now_s)
        if name != "GUIDED":
            ap.setpoint = None
        return Result(ACCEPTED)

    def reposition(self, ap: Autopilot, now_s: float, target_ned_m: np.ndarray) -> Result:
        """GUIDED with a position target."""
        ap._set_mode("GUIDED", now_s)
        ap._takeoff_target = None
        ap.setpoint = Setpoint(target_ned_m, np.full(3, np.nan), np.full(3, np.nan), math.nan,
                               math.nan, now_s)
        return Result(ACCEPTED)

    def accept_setpoint(self, ap: Autopilot, now_s: float, frame: int, type_mask: int,
                        pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, yaw: float,
                        yaw_rate: float) -> Result:
        """Only in GUIDED; frames 1, 7, 8, 9; FORCE with acceleration stops the vehicle;
        only full position, position + velocity, velocity, or acceleration targets."""
        p, v, a = pos, vel, acc
        has_p, has_v, has_a = (bool(np.isfinite(x).any()) for x in (p, v, a))
        s = ap._state
        if ap.mode != "GUIDED":
            return ap._drop("not in GUIDED")
        if frame not in (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED,
                         FRAME_BODY_OFFSET_NED):
            return ap._drop("coordinate frame unsupported")
        full_p, full_v, full_a = (bool(np.isfinite(x).all()) for x in (p, v, a))
        if has_a and type_mask & TM_FORCE:
            ap._guid.pos = s.pos_ned_m.copy()
            ap.setpoint = None
            ap.counters.setpoints_accepted += 1
            return Result(ACCEPTED)
        if not ((full_p and not has_a) or (full_p and full_v) or (full_v and not has_p)
                or (full_a and not has_p and not has_v)):
            return ap._drop("setpoint combination not supported")
        r_yaw = yaw_rot(s.yaw_ned_rad)
        if frame in (FRAME_BODY_NED, FRAME_BODY_OFFSET_NED):
            if has_p:
                p = r_yaw @ p
            if has_v:
                v = r_yaw @ v
            if has_a:
                a = r_yaw @ a
        if has_p and frame != FRAME_LOCAL_NED:
            p = s.pos_ned_m + p
        ap.last_setpoint_s = now_s
        ap.setpoint = Setpoint(p, v, a, yaw, yaw_rate, now_s)
        ap._guided_stopped = False
        if not has_a or has_p:
            ap._takeoff_target = None
        ap.counters.setpoints_accepted += 1
        return Result(ACCEPTED)

    def enter_mode(self, ap: Autopilot, mode: str, now_s: float) -> None:
        """GUIDED holds where it was entered (a take-off target is kept) until a target."""
        if mode == "GUIDED":
            ap._guid.pos = ap._state.pos_ned_m.copy()
            ap._guided_stopped = False

    def link_failsafe(self, ap: Autopilot, now_s: float) -> None:
        """ArduCopter's GCS failsafe (``Copter::failsafe_gcs_check``): off with FS_GCS_ENABLE 0
        or before the first HEARTBEAT of SYSID_MYGCS; else latched once that HEARTBEAT is older
        than FS_GCS_TIMEOUT (cleared when it is back): a landed vehicle disarms, a LAND goes on,
        otherwise RTL (1 RTL, 2 continue-mission, 3 SmartRTL-or-RTL, 6 DO_LAND_START-or-RTL: the
        emulator has no mission nor SmartRTL path) or LAND (4 SmartRTL-or-Land, 5 Land, 7
        Brake-then-Land)."""
        action = int(ap._p("FS_GCS_ENABLE"))
        seen = ap.peer_heartbeat_s.get(int(ap._p("SYSID_MYGCS")))
        if action == 0 or seen is None:
            return
        if now_s - seen <= ap._p("FS_GCS_TIMEOUT"):
            ap.gcs_failsafe = False
            return
        if ap.gcs_failsafe:
            return
        ap.gcs_failsafe = True
        ap.counters.gcs_failsafes += 1
        if ap._state.on_ground:
            ap._say(SEV_CRITICAL, "GCS Failsafe - Disarming")
            ap._do_disarm(now_s, "Disarming motors")
            return
        if ap.mode == "LAND":
            ap._say(SEV_CRITICAL, "GCS Failsafe - Continuing Landing")
            return
        mode = "LAND" if action in (4, 5, 7) else "RTL"
        ap._say(SEV_CRITICAL, "GCS Failsafe")
        ap._set_mode(mode, now_s)

    def mode_output(self, ap: Autopilot, now_s: float, dt_s: float) -> Output | None:
        """GUIDED: the take-off, then the guided target with the GUID_TIMEOUT failsafe."""
        if ap.mode == "GUIDED":
            return self._guided_output(ap, now_s, dt_s)
        return None

    def _guided_output(self, ap: Autopilot, now_s: float, dt_s: float) -> Output:
        s = ap._state
        tgt = ap._takeoff_target
        sp = ap.setpoint
        if tgt is not None and (sp is None or not sp.has_acc or sp.has_pos):
            if abs(s.pos_ned_m[2] - tgt[2]) < 0.15 and abs(s.vel_ned_mps[2]) < 0.3:
                ap._takeoff_target = None
                ap._guid.pos = tgt.copy()
            elif ap.real:
                return self._real_takeoff_output(ap, now_s, tgt, dt_s)
            return ap._out(ap._pos_vel_loop(tgt, np.full(3, np.nan), np.full(3, np.nan)))
        if sp is None:
            return ap._hold_or_idle()
        if (sp.has_vel or sp.has_acc) and not sp.has_pos:
            if now_s - sp.received_s > ap._p("GUID_TIMEOUT"):
                if not ap._guided_stopped:
                    ap._guided_stopped = True
                    ap.counters.guided_timeouts += 1
                    ap._guid.pos = np.full(3, np.nan)
                # targets zeroed: brake to zero velocity, then hold where it stopped
                if np.linalg.norm(s.vel_ned_mps) < 0.1 and not np.isfinite(ap._guid.pos).all():
                    ap._guid.pos = s.pos_ned_m.copy()
                if s.on_ground:
                    return ap._idle()
                return ap._out(ap._pos_vel_loop(ap._guid.pos, np.full(3, np.nan),
                                                np.full(3, np.nan)))
        if sp.has_acc and not sp.has_pos and not sp.has_vel:
            if s.on_ground:
                return ap._idle()  # accel control on the ground only spools down
            return Output(np.clip(sp.acc, -2.0 * G_MPS2, 2.0 * G_MPS2), ap._guid.yaw, True,
                          True)
        if s.on_ground and not (sp.has_vel and sp.vel[2] < 0) and not (
            sp.has_pos and sp.pos[2] < s.pos_ned_m[2] - 0.1
        ):
            return ap._idle()
        return ap._out(ap._pos_vel_loop(sp.pos, sp.vel, sp.acc))

    def _real_takeoff_output(self, ap: Autopilot, now_s: float, tgt: np.ndarray,
                             dt_s: float) -> Output:
        """GUIDED take-off (real timing): MOT_SPOOL_TIME, TKOFF_SLEW_TIME of throttle slew to
        hover before lift-off, then a climb-rate target accelerated at WPNAV_ACCEL_Z up to
        WPNAV_SPEED_UP, limited by the square-root approach to the target altitude."""
        p = ap._p
        start = ap._climb_start_s(p("MOT_SPOOL_TIME")) + p("TKOFF_SLEW_TIME")
        if now_s < start:
            ap._takeoff_vz = 0.0
            return Output(np.array([0.0, 0.0, IDLE_DOWN_ACCEL_MPS2]), ap._guid.yaw, True)
        s = ap._state
        acc = p("WPNAV_ACCEL_Z") / 100.0
        v_up = min(p("WPNAV_SPEED_UP") / 100.0,
                   sqrt_speed(s.pos_ned_m[2] - tgt[2], p("PSC_POSZ_P"), acc))
        up = -ap._takeoff_vz
        up = min(v_up, up + acc * dt_s) if v_up > up else max(v_up, up - acc * dt_s)
        ap._takeoff_vz = -up
        return ap._out(ap._pos_vel_loop(np.array([tgt[0], tgt[1], np.nan]),
                                        np.array([np.nan, np.nan, -up]),
                                        np.full(3, np.nan)))

    def auto_disarm(self, ap: Autopilot, now_s: float) -> None:
        """LAND disarms on touchdown (real timing: after the MOT_SPOOL_TIME spool-down);
        otherwise DISARM_DELAY on the ground (0: never), not during a take-off."""
        if ap.mode == "LAND" and ap.taken_off:
            if not ap.real or now_s - ap.landed_since_s >= ap._p("MOT_SPOOL_TIME"):
                ap.counters.auto_disarms += 1
                ap._do_disarm(now_s, "Disarming motors: landed")
            return
        delay = ap._p("DISARM_DELAY")
        if delay > 0 and now_s - ap.landed_since_s >= delay and ap._takeoff_target is None:
            ap.counters.auto_disarms += 1
            ap._do_disarm(now_s, "Disarming motors: auto-disarm")
