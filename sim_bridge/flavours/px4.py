"""The PX4 flavour (PX4 SIH as measured in REAL_SITL.md): profile and behaviour.

Modes HOLD (AUTO.LOITER, the boot mode), TAKEOFF (AUTO.TAKEOFF), LAND (AUTO.LAND), RTL
(AUTO.RTL) and OFFBOARD; custom_mode = main << 16 | sub << 24. Offboard is refused
(TEMPORARILY_REJECTED) without a valid setpoint newer than COM_OF_LOSS_T; when the stream stops
for longer than that, the offboard-loss failsafe acts as PX4's commander does without RC
(``Failsafe::checkModeFallback``): COM_OBL_RC_ACT 3 Return, 4 Land, 5 Hold, 6 Terminate / 7
Disarm (motors off); 0-2 (Position, Altitude, Stabilized, default 0) need manual control, which
the emulator never has, so NAV_RCL_ACT decides (1 Hold, 2 Return: the default, 3 Land, 5/6
motors off, 7 Hold; 0: Position cannot run, Return). Auto-disarm after COM_DISARM_PRFLT without
takeoff and COM_DISARM_LAND after landing. MPC_* gains in the loops; int32 parameters byte-wise
on the wire; the common dialect; PX4's default "onboard" (API) and "normal" (GCS) stream profiles.
Frames: local NED from home (m, m/s, rad).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20 import common as common_dialect

from sim_bridge.autopilot_types import (
    ACCEPTED,
    DENIED,
    FRAME_BODY_NED,
    FRAME_LOCAL_NED,
    G_MPS2,
    IDLE_DOWN_ACCEL_MPS2,
    SEV_CRITICAL,
    SEV_INFO,
    TEMPORARILY_REJECTED,
    TM_FORCE,
    Output,
    Result,
    Setpoint,
    WarmupStage,
    braking_speed,
    euler_rot,
    wrap,
    yaw_rot,
)
from sim_bridge.flavours.base import Flavour, LoopLimits, Profile, frozen_rates
from sim_bridge.params import PARAM_TYPE_INT32, PARAM_TYPE_REAL32, Param, ParamTable

if TYPE_CHECKING:
    from sim_bridge.autopilot import Autopilot

_M = common_dialect
SYS_STATUS, GPS_RAW_INT = _M.MAVLINK_MSG_ID_SYS_STATUS, _M.MAVLINK_MSG_ID_GPS_RAW_INT
ATTITUDE, ATTITUDE_QUATERNION = _M.MAVLINK_MSG_ID_ATTITUDE, _M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
LOCAL_POSITION_NED = _M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
GLOBAL_POSITION_INT = _M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
VFR_HUD, BATTERY_STATUS = _M.MAVLINK_MSG_ID_VFR_HUD, _M.MAVLINK_MSG_ID_BATTERY_STATUS
HOME_POSITION, EXTENDED_SYS_STATE = (_M.MAVLINK_MSG_ID_HOME_POSITION,
                                     _M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE)
RAW_IMU, SCALED_IMU, HIGHRES_IMU = (_M.MAVLINK_MSG_ID_RAW_IMU, _M.MAVLINK_MSG_ID_SCALED_IMU,
                                    _M.MAVLINK_MSG_ID_HIGHRES_IMU)

# PX4 custom modes (main, sub) by mode name
PX4_MODES: dict[str, tuple[int, int]] = {
    "HOLD": (4, 3),
    "TAKEOFF": (4, 2),
    "LAND": (4, 6),
    "RTL": (4, 5),
    "OFFBOARD": (6, 0),
}
PX4_MODE_BY_MAIN_SUB = {v: k for k, v in PX4_MODES.items()}
MAIN_OFFBOARD = 6  # any sub mode of main mode 6 is OFFBOARD

# default stream rates [Hz] per link: PX4 "onboard" (API) and "normal" (GCS) profiles, trimmed
PX4_API_RATES = {
    SYS_STATUS: 2.0, EXTENDED_SYS_STATE: 5.0, LOCAL_POSITION_NED: 50.0,
    GLOBAL_POSITION_INT: 20.0, ATTITUDE: 30.0, ATTITUDE_QUATERNION: 10.0, GPS_RAW_INT: 5.0,
    BATTERY_STATUS: 1.0, HOME_POSITION: 0.5, VFR_HUD: 4.0,
}
PX4_GCS_RATES = {
    SYS_STATUS: 1.0, EXTENDED_SYS_STATE: 1.0, LOCAL_POSITION_NED: 5.0,
    GLOBAL_POSITION_INT: 5.0, ATTITUDE: 10.0, GPS_RAW_INT: 1.0, BATTERY_STATUS: 0.5,
    HOME_POSITION: 0.2, VFR_HUD: 4.0,
}
PX4_STREAMABLE = frozenset(PX4_API_RATES) | {ATTITUDE_QUATERNION, RAW_IMU, SCALED_IMU,
                                              HIGHRES_IMU}
PX4_CAPABILITIES = 0xE8FF  # 59647, what PX4 main advertises
PX4_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # 1.15.0 official
MAV_AUTOPILOT_PX4 = _M.MAV_AUTOPILOT_PX4
CMD_DO_SET_MODE = _M.MAV_CMD_DO_SET_MODE

# PX4 SIH (measured healthy 4-6 s after start): EKF2 aligns at once, but the pre-flight checks
# fail ("heading estimate not stable") until the yaw variance has settled, ~4 s; PX4 reports
# GPS and PREARM health together then. It sends no STATUSTEXT (events protocol).
PX4_WARMUP = (
    WarmupStage(0.0),
    WarmupStage(4.0, aligned=True, gps=True, armable=True, position=True),
)

PX4_PROFILE = Profile(
    name="px4",
    dialect=common_dialect,
    mav_autopilot=MAV_AUTOPILOT_PX4,
    capabilities=PX4_CAPABILITIES,
    sw_version=PX4_SW_VERSION,
    api_rates_hz=frozen_rates(PX4_API_RATES),
    gcs_rates_hz=frozen_rates(PX4_GCS_RATES),
    streamable=PX4_STREAMABLE,
    reset_rates_hz=frozen_rates(PX4_API_RATES),
    boot_mode="HOLD",
    modes=tuple(PX4_MODES),
    holding_modes=frozenset({"HOLD"}),
    param_bytewise_ints=True,
    warmup=PX4_WARMUP,
    inflight_align_texts=(),
    armed_text="Armed by external command",
    set_mode_ack_command=CMD_DO_SET_MODE,
    legacy_data_streams=False,
    info_texts_as_events=True,
    heartbeat_on_mode_change=False,
    home_float32=True,  # PX4 keeps its home in float32 parameters (SIH_LOC_LAT0/LON0)
    home_params=("SIH_LOC_LAT0", "SIH_LOC_LON0"),
    global_position_needs_home=True,
    gps_fix_before_warmup=True,
    gps_present_before_fix=True,
    home_unset_result=ACCEPTED,  # PX4 accepts and sends nothing
)


def _px4_defaults(sysid: int) -> list[Param]:
    f, i = PARAM_TYPE_REAL32, PARAM_TYPE_INT32
    return [
        Param("MAV_SYS_ID", i, sysid, 1, 250),
        Param("MAV_COMP_ID", i, 1, 1, 250),
        Param("MAV_TYPE", i, 2, 0, 30),
        Param("SYS_AUTOSTART", i, 10040, 0, 9999999),
        Param("MIS_TAKEOFF_ALT", f, 2.5, 0.0, 100.0),
        Param("COM_OF_LOSS_T", f, 1.0, 0.0, 60.0),
        Param("COM_OBL_RC_ACT", i, 0, 0, 7),
        Param("NAV_RCL_ACT", i, 2, 0, 7),  # manual control loss action (PX4 default Return)
        Param("COM_DISARM_LAND", f, 2.0, -1.0, 20.0),
        Param("COM_DISARM_PRFLT", f, 10.0, -1.0, 20.0),
        Param("COM_RC_IN_MODE", i, 1, 0, 4),
        Param("NAV_DLL_ACT", i, 0, 0, 6),
        Param("RTL_RETURN_ALT", f, 60.0, 0.0, 150.0),
        Param("RTL_DESCEND_ALT", f, 30.0, 2.0, 100.0),
        Param("MPC_XY_P", f, 0.95, 0.0, 2.0),
        Param("MPC_XY_VEL_P_ACC", f, 1.8, 1.2, 5.0),
        Param("MPC_Z_P", f, 1.0, 0.1, 1.5),
        Param("MPC_Z_VEL_P_ACC", f, 4.0, 2.0, 15.0),
        Param("MPC_XY_VEL_MAX", f, 12.0, 0.0, 20.0),
        Param("MPC_XY_CRUISE", f, 5.0, 3.0, 20.0),
        Param("MPC_Z_VEL_MAX_UP", f, 3.0, 0.5, 8.0),
        Param("MPC_Z_VEL_MAX_DN", f, 1.5, 0.5, 4.0),
        Param("MPC_ACC_HOR", f, 3.0, 2.0, 15.0),
        Param("MPC_ACC_UP_MAX", f, 4.0, 1.0, 15.0),
        Param("MPC_ACC_DOWN_MAX", f, 3.0, 1.0, 15.0),
        Param("MPC_TKO_SPEED", f, 1.5, 1.0, 5.0),
        Param("MPC_TKO_RAMP_T", f, 3.0, 0.0, 10.0),  # s, take-off velocity ramp
        Param("MPC_JERK_AUTO", f, 4.0, 1.0, 80.0),  # m/s^3, auto trajectory jerk limit
        Param("NAV_MC_ALT_RAD", f, 0.8, 0.05, 200.0),  # m, take-off altitude acceptance
        Param("COM_SPOOLUP_TIME", f, 1.0, 0.0, 30.0),  # s, motors spin up before a take-off
        Param("MPC_LAND_SPEED", f, 0.7, 0.6, 4.0),
        Param("MPC_LAND_ALT1", f, 10.0, 0.0, 122.0),  # m, below: land speed slows linearly
        Param("MPC_LAND_ALT2", f, 5.0, 0.0, 122.0),  # m, below: MPC_LAND_SPEED
        Param("MPC_LAND_ALT3", f, 1.0, 0.0, 122.0),  # m, below: MPC_LAND_CRWL
        Param("MPC_LAND_CRWL", f, 0.3, 0.1, 10.0),  # m/s, final slow phase
        Param("LNDMC_TRIG_TIME", f, 1.0, 0.1, 10.0),  # s, land detector trigger time
        Param("MPC_TILTMAX_AIR", f, 45.0, 20.0, 89.0),
        Param("BAT1_N_CELLS", i, 4, 1, 16),
        # SIH home (float32 like every PX4 float parameter: ~0.4 m steps in latitude);
        # set from the vehicle's home by the endpoint (Profile.home_params)
        Param("SIH_LOC_LAT0", f, 47.397742, -90.0, 90.0),
        Param("SIH_LOC_LON0", f, 8.545594, -180.0, 180.0),
    ]


class Px4Flavour(Flavour):
    """PX4 (SIH) behaviour: offboard rules, AUTO.TAKEOFF, COM_* arming and auto-disarm."""

    name = "px4"
    profile = PX4_PROFILE

    # ------------------------------------------------------------------ mode encoding
    def custom_mode(self, mode: str) -> int:
        """main << 16 | sub << 24."""
        main, sub = PX4_MODES[mode]
        return main << 16 | sub << 24

    def decode_mode(self, custom_main: int, custom_sub: int = 0) -> str | None:
        """(main, sub) -> mode name; main 6 is OFFBOARD whatever the sub mode."""
        key = (int(custom_main), int(custom_sub))
        if key[0] == MAIN_OFFBOARD:
            key = (MAIN_OFFBOARD, 0)
        return PX4_MODE_BY_MAIN_SUB.get(key)

    def split_custom_mode(self, custom_mode: int) -> tuple[int, int]:
        """(bits 16-23, bits 24-31)."""
        cm = int(custom_mode)
        return (cm >> 16) & 0xFF, (cm >> 24) & 0xFF

    def base_mode(self, mode: str, armed: bool) -> int:
        """29 (custom, auto, guided, stabilize), +128 when armed."""
        return 29 | (128 if armed else 0)

    # ------------------------------------------------------------------ parameters
    def default_params(self, sysid: int) -> list[Param]:
        """PX4 names and defaults (a small real subset)."""
        return _px4_defaults(sysid)

    # ------------------------------------------------------------------ loops and profiles
    def loop_limits(self, params: ParamTable) -> LoopLimits:
        """MPC_XY_P / MPC_Z_P, MPC_*_VEL_P_ACC, MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP/DN,
        MPC_ACC_HOR, MPC_ACC_UP_MAX, MPC_ACC_DOWN_MAX."""
        p = params.get
        return LoopLimits(p("MPC_XY_P"), p("MPC_Z_P"), p("MPC_XY_VEL_P_ACC"),
                          p("MPC_Z_VEL_P_ACC"), p("MPC_XY_VEL_MAX"), p("MPC_Z_VEL_MAX_UP"),
                          p("MPC_Z_VEL_MAX_DN"), p("MPC_ACC_HOR"), p("MPC_ACC_UP_MAX"),
                          p("MPC_ACC_DOWN_MAX"))

    def land_speed(self, params: ParamTable, height_m: float, real: bool) -> float:
        """Fast timing: MPC_LAND_SPEED below 10 m, MPC_Z_VEL_MAX_DN above. Real timing:
        MPC_Z_VEL_MAX_DN above MPC_LAND_ALT1, slowing linearly to MPC_LAND_SPEED at
        MPC_LAND_ALT2, MPC_LAND_CRWL below MPC_LAND_ALT3 (SIH has a distance sensor)."""
        p = params.get
        if not real:
            return p("MPC_LAND_SPEED") if height_m < 10.0 else p("MPC_Z_VEL_MAX_DN")
        v_hi, v_land = p("MPC_Z_VEL_MAX_DN"), p("MPC_LAND_SPEED")
        alt1, alt2 = p("MPC_LAND_ALT1"), p("MPC_LAND_ALT2")
        if height_m <= p("MPC_LAND_ALT3"):
            return min(p("MPC_LAND_CRWL"), v_land)
        if height_m <= alt2:
            return v_land
        if height_m >= alt1 or alt1 <= alt2:
            return v_hi
        return v_land + (v_hi - v_land) * (height_m - alt2) / (alt1 - alt2)

    def rtl_profile(self, params: ParamTable) -> tuple[float, float]:
        """(RTL_RETURN_ALT, MPC_XY_CRUISE)."""
        return params.get("RTL_RETURN_ALT"), params.get("MPC_XY_CRUISE")

    def land_detector_trigger_s(self, params: ParamTable) -> float:
        """Ground contact, maybe landed, landed: LNDMC_TRIG_TIME / 3 + / 3 + 1x."""
        return 5.0 / 3.0 * params.get("LNDMC_TRIG_TIME")

    # ------------------------------------------------------------------ behaviour
    def offboard_signal(self, ap: Autopilot, now_s: float) -> bool:
        """A setpoint arrived within COM_OF_LOSS_T."""
        return now_s - ap.last_setpoint_s <= ap._p("COM_OF_LOSS_T")

    def arm_refusal(self, ap: Autopilot, now_s: float, force: bool) -> Result | None:
        """Pre-flight checks (DENIED), LAND/RTL (DENIED), OFFBOARD without its signal."""
        if not ap.warmup.state.armable and not force:
            return ap._refuse(DENIED, "Preflight Fail: heading estimate not stable")
        if ap.mode in ("LAND", "RTL") and not force:
            return ap._refuse(DENIED, "Arming denied: flight mode prevents arming")
        if ap.mode == "OFFBOARD" and not self.offboard_signal(ap, now_s) and not force:
            return ap._refuse(TEMPORARILY_REJECTED, "Arming denied: offboard signal lost")
        return None

    def disarm_refusal(self, ap: Autopilot) -> Result:
        """DENIED "Disarming denied: not landed"."""
        return ap._refuse(DENIED, "Disarming denied: not landed")

    def on_disarm(self, ap: Autopilot, now_s: float) -> None:
        """A mode that prevents arming (LAND, RTL, TAKEOFF) is left for HOLD on disarm."""
        if ap.mode in ("LAND", "RTL", "TAKEOFF"):
            ap._set_mode("HOLD", now_s)

    def takeoff(self, ap: Autopilot, now_s: float, param7: float) -> Result:
        """AUTO.TAKEOFF to param7 AMSL (NaN = MIS_TAKEOFF_ALT above home); armed required."""
        if not ap.armed:
            return ap._refuse(TEMPORARILY_REJECTED, "Takeoff denied: vehicle not armed")
        if math.isfinite(param7):
            alt = param7 - ap.home_alt_amsl_m
        else:
            alt = ap._p("MIS_TAKEOFF_ALT")
        if not (0.5 <= alt <= 1000.0):
            return ap._refuse(DENIED, f"Takeoff denied: altitude {alt:.1f} m invalid")
        ap._set_mode("TAKEOFF", now_s)
        p = ap._state.pos_ned_m
        ap._takeoff_target = np.array([p[0], p[1], -alt])
        ap._takeoff_start_s = now_s
        ap._say(SEV_INFO, f"Takeoff to {alt:.1f} m above home")
        return Result(ACCEPTED)

    def set_mode(self, ap: Autopilot, now_s: float, custom_main: int, custom_sub: int) -> Result:
        """HOLD/LAND/RTL/OFFBOARD/TAKEOFF by (main, sub); OFFBOARD needs the setpoint stream,
        TAKEOFF/LAND/RTL an armed vehicle (TEMPORARILY_REJECTED otherwise)."""
        name = self.decode_mode(custom_main, custom_sub)
        if name is None:
            return ap._refuse(TEMPORARILY_REJECTED,
                              "Switching to this mode is currently not possible")
        if name == "OFFBOARD" and not self.offboard_signal(ap, now_s):
            return ap._refuse(TEMPORARILY_REJECTED,
                              "Switching to Offboard is currently not possible")
        if name == "TAKEOFF":
            if not ap.armed:
                return ap._refuse(TEMPORARILY_REJECTED, "Takeoff denied: vehicle not armed")
            return ap.takeoff(now_s, math.nan)
        if name in ("LAND", "RTL") and not ap.armed:
            return ap._refuse(TEMPORARILY_REJECTED, f"Switching to {name} not possible")
        ap._set_mode(name, now_s)
        return Result(ACCEPTED)

    def reposition(self, ap: Autopilot, now_s: float, target_ned_m: np.ndarray) -> Result:
        """HOLD at the target."""
        ap._set_mode("HOLD", now_s)
        ap._guid.pos = target_ned_m
        return Result(ACCEPTED)

    def accept_setpoint(self, ap: Autopilot, now_s: float, frame: int, type_mask: int,
                        pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, yaw: float,
                        yaw_rate: float) -> Result:
        """Frames LOCAL_NED and BODY_NED; FORCE with acceleration dropped; an accepted
        setpoint is the offboard keep-alive in any mode (also while disarmed, when its
        acceleration is not applied)."""
        p, v, a, y = pos, vel, acc, yaw
        has_p, has_v, has_a = (bool(np.isfinite(x).any()) for x in (p, v, a))
        s = ap._state
        if frame not in (FRAME_LOCAL_NED, FRAME_BODY_NED):
            return ap._drop("coordinate frame unsupported")
        if has_a and type_mask & TM_FORCE:
            return ap._drop("force setpoint not supported")
        if not (has_p or has_v or has_a):
            return ap._drop("setpoint has no position, velocity or acceleration")
        if frame == FRAME_BODY_NED:
            r_yaw = yaw_rot(s.yaw_ned_rad)
            if has_p:  # offset from the current position, rotated by yaw
                p = np.where(np.isfinite(p), s.pos_ned_m + r_yaw @ np.nan_to_num(p), np.nan)
            if has_v:
                v = np.where(np.isfinite(v), r_yaw @ np.nan_to_num(v), np.nan)
            if has_a:  # PX4 rotates body accelerations by the full attitude
                rot = euler_rot(*s.attitude_ned_rad) if s.attitude_ned_rad else r_yaw
                a = np.where(np.isfinite(a), rot @ np.nan_to_num(a), np.nan)
            if math.isfinite(y):
                y = wrap(y + s.yaw_ned_rad)
        ap.last_setpoint_s = now_s
        if has_a and not ap.armed:
            a = np.full(3, np.nan)
        ap.setpoint = Setpoint(p, v, a, y, yaw_rate, now_s)
        ap.counters.setpoints_accepted += 1
        return Result(ACCEPTED)

    def enter_mode(self, ap: Autopilot, mode: str, now_s: float) -> None:
        """OFFBOARD drops any take-off target (TAKEOFF sets its own)."""
        if mode == "OFFBOARD":
            ap._takeoff_target = None

    def mode_output(self, ap: Autopilot, now_s: float, dt_s: float) -> Output | None:
        """OFFBOARD (with the offboard-loss failsafe, :meth:`offboard_loss_action`) and
        TAKEOFF."""
        if ap.mode == "OFFBOARD":
            if not self.offboard_signal(ap, now_s):
                ap.counters.offboard_losses += 1
                action = self.offboard_loss_action(ap)
                if action == "DISARM":
                    ap._say(SEV_CRITICAL, "Failsafe: offboard control signal lost, Disarm")
                    ap._do_disarm(now_s, "Disarmed by failsafe")
                    ap._set_mode("HOLD", now_s)
                else:
                    label = {"RTL": "Return", "LAND": "Land", "HOLD": "Hold"}[action]
                    ap._say(SEV_CRITICAL, f"Failsafe: offboard control signal lost, {label}")
                    ap._set_mode(action, now_s)
                return ap.update(now_s, ap._state)
            return self._offboard_output(ap)
        if ap.mode == "TAKEOFF":
            return self._takeoff_mode_output(ap, now_s)
        return None

    @staticmethod
    def offboard_loss_action(ap: Autopilot) -> str:
        """The mode the offboard-loss failsafe switches to: "RTL", "LAND", "HOLD", or "DISARM"
        (motors off: Terminate / Disarm), from COM_OBL_RC_ACT and, for the manual-control
        fallbacks 0-2 (there is never RC here), NAV_RCL_ACT."""
        obl = int(ap._p("COM_OBL_RC_ACT"))
        by_obl = {3: "RTL", 4: "LAND", 5: "HOLD", 6: "DISARM", 7: "DISARM"}
        if obl in by_obl:
            return by_obl[obl]
        rcl = int(ap._p("NAV_RCL_ACT"))
        # NAV_RCL_ACT 0 (disabled): no action, but Position mode cannot run without manual
        # control, so the final can-run check returns
        return {1: "HOLD", 2: "RTL", 3: "LAND", 5: "DISARM", 6: "DISARM", 7: "HOLD"}.get(
            rcl, "RTL")

    def _offboard_output(self, ap: Autopilot) -> Output:
        sp = ap.setpoint
        if sp is None:
            return ap._hold_or_idle()
        if math.isfinite(sp.yaw):
            ap._guid.yaw = sp.yaw
        elif math.isfinite(sp.yaw_rate):
            ap._guid.yaw = wrap(ap._guid.yaw + sp.yaw_rate * 0.004)
        if sp.has_acc and not sp.has_pos and not sp.has_vel:
            a = np.where(np.isfinite(sp.acc), sp.acc, 0.0)
            free = ~np.isfinite(sp.acc)
            if free.any():  # axes with nothing: brake
                brake = ap._pos_vel_loop(np.full(3, np.nan), np.full(3, np.nan),
                                         np.full(3, np.nan))
                a[free] = brake[free]
            return Output(np.clip(a, -2.0 * G_MPS2, 2.0 * G_MPS2), ap._guid.yaw, True, True)
        if ap._state.on_ground and not (sp.has_vel and sp.vel[2] < 0) and not (
            sp.has_pos and sp.pos[2] < ap._state.pos_ned_m[2] - 0.1
        ):
            return ap._idle()
        return ap._out(ap._pos_vel_loop(sp.pos, sp.vel, sp.acc))

    def _takeoff_mode_output(self, ap: Autopilot, now_s: float) -> Output:
        state = ap._state
        tgt = ap._takeoff_target
        if tgt is None:
            ap._set_mode("HOLD", now_s)
            return ap._hold_or_idle()
        # real timing: the navigator's take-off item is reached within NAV_MC_ALT_RAD
        if (abs(state.pos_ned_m[2] - tgt[2]) < ap._p("NAV_MC_ALT_RAD") if ap.real else
                abs(state.pos_ned_m[2] - tgt[2]) < 0.15 and abs(state.vel_ned_mps[2]) < 0.3):
            ap._set_mode("HOLD", now_s)
            ap._guid.pos = tgt.copy()
            ap._takeoff_target = None
            ap._say(SEV_INFO, "Takeoff complete")
            return ap._hold_or_idle()
        if ap.real:
            return self._real_takeoff_output(ap, now_s, tgt)
        return ap._out(ap._pos_vel_loop(tgt, np.full(3, np.nan), np.full(3, np.nan),
                                        vmax_up=ap._p("MPC_TKO_SPEED")))

    def _real_takeoff_output(self, ap: Autopilot, now_s: float, tgt: np.ndarray) -> Output:
        """AUTO.TAKEOFF (real timing): COM_SPOOLUP_TIME at idle, then the vertical velocity
        setpoint ramps over MPC_TKO_RAMP_T from the zero-thrust value g / MPC_Z_VEL_P_ACC
        (down) to MPC_TKO_SPEED (up), never faster than the auto trajectory that brakes for the
        target altitude (MPC_JERK_AUTO, MPC_ACC_UP_MAX)."""
        p = ap._p
        start = ap._climb_start_s(p("COM_SPOOLUP_TIME"))
        if now_s < start:
            return Output(np.array([0.0, 0.0, IDLE_DOWN_ACCEL_MPS2]), ap._guid.yaw, True)
        s = ap._state
        kz, kvz = p("MPC_Z_P"), p("MPC_Z_VEL_P_ACC")
        v_tko = p("MPC_TKO_SPEED")
        ramp_t = p("MPC_TKO_RAMP_T")
        frac = min((now_s - start) / ramp_t, 1.0) if ramp_t > 0.0 else 1.0
        v_init = G_MPS2 / kvz
        v_ramp = v_init + (-v_tko - v_init) * frac  # NED, + down
        err = s.pos_ned_m[2] - tgt[2]  # > 0: below the target
        v_brake = braking_speed(p("MPC_JERK_AUTO"), p("MPC_ACC_UP_MAX"), err)
        v_pos = -min(v_brake, v_tko) if err > 0.0 else min(-kz * err, p("MPC_Z_VEL_MAX_DN"))
        v_sp = max(v_ramp, v_pos)
        a = ap._pos_vel_loop(np.array([tgt[0], tgt[1], np.nan]), np.full(3, np.nan),
                             np.full(3, np.nan))
        a[2] = min(max(kvz * (v_sp - s.vel_ned_mps[2]), -p("MPC_ACC_UP_MAX")),
                   p("MPC_ACC_DOWN_MAX"))
        return ap._out(a)

    def auto_disarm(self, ap: Autopilot, now_s: float) -> None:
        """COM_DISARM_LAND after landing, COM_DISARM_PRFLT after arming without a takeoff
        (<= 0: never)."""
        if ap.taken_off:
            delay = ap._p("COM_DISARM_LAND")
            if delay > 0 and now_s - ap.landed_since_s >= delay:
                ap.counters.auto_disarms += 1
                ap._do_disarm(now_s, "Disarmed by landing")
        else:
            delay = ap._p("COM_DISARM_PRFLT")
            if delay > 0 and now_s - ap.armed_at_s >= delay:
                ap.counters.auto_disarms += 1
                ap._do_disarm(now_s, "Disarmed: no takeoff after arming")
