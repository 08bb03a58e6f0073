"""PX4-like (or ArduCopter-like) autopilot mode machine of the emulator. Pure: no sockets, no clock.

Every call takes ``now_s`` (the vehicle clock, seconds) and returns results; the caller (the
endpoint and the vehicle loop) does all I/O. Frames: this module works in the vehicle's local
NED frame (x north, y east, z down, metres, origin = the vehicle's home), like the MAVLink
messages it serves; :meth:`Autopilot.update` returns the acceleration command in NED m/s^2 and
a yaw target in NED radians, which ``sim_bridge.vehicle`` converts to the airframe's ENU.

PX4 flavour (default): modes HOLD (AUTO.LOITER, the boot mode), TAKEOFF (AUTO.TAKEOFF), LAND
(AUTO.LAND), RTL (AUTO.RTL) and OFFBOARD. Offboard is refused (TEMPORARILY_REJECTED) without a
valid setpoint newer than COM_OF_LOSS_T and left for HOLD when the stream stops for longer than
that. Auto-disarm after COM_DISARM_PRFLT without takeoff and COM_DISARM_LAND after landing.

ArduPilot flavour: ArduCopter mode numbers (STABILIZE 0 at boot, ALT_HOLD 2, GUIDED 4, LOITER 5,
RTL 6, LAND 9, POSHOLD 16, BRAKE 17); setpoints only in GUIDED; acceleration setpoints ignored
while landed (NAV_TAKEOFF in GUIDED first); velocity/acceleration targets older than
GUID_TIMEOUT are zeroed (the vehicle stops and hovers, still GUIDED); LAND disarms on touchdown;
DISARM_DELAY auto-disarm on the ground. Without RC, the pilot modes (STABILIZE, ALT_HOLD,
POSHOLD, LOITER, BRAKE) hold position when airborne.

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
-> P plus feed-forward (limited acceleration), PX4 MPC_* gains by default; their output is an
acceleration for the same linearization that tracks offboard acceleration setpoints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sim_bridge.params import ParamTable

G_MPS2 = 9.80665

# MAV_RESULT
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
# MAV_SEVERITY
SEV_CRITICAL, SEV_ERROR, SEV_WARNING, SEV_NOTICE, SEV_INFO = 2, 3, 4, 5, 6
# MAV_LANDED_STATE
LANDED_UNDEFINED, LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 0, 1, 2, 3, 4
# MAV_STATE
STATE_STANDBY, STATE_ACTIVE = 3, 4
# POSITION_TARGET_TYPEMASK bits
TM_X, TM_Y, TM_Z = 1, 2, 4
TM_VX, TM_VY, TM_VZ = 8, 16, 32
TM_AX, TM_AY, TM_AZ = 64, 128, 256
TM_FORCE, TM_YAW, TM_YAW_RATE = 512, 1024, 2048
# MAV_FRAME
FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED = 1, 7, 8, 9

FORCE_DISARM_MAGIC = 21196

# PX4 custom modes (main, sub) by mode name
PX4_MODES: dict[str, tuple[int, int]] = {
    "HOLD": (4, 3),
    "TAKEOFF": (4, 2),
    "LAND": (4, 6),
    "RTL": (4, 5),
    "OFFBOARD": (6, 0),
}
PX4_MODE_BY_MAIN_SUB = {v: k for k, v in PX4_MODES.items()}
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
_HOLDING_MODES = {"HOLD", "STABILIZE", "ALT_HOLD", "LOITER", "POSHOLD", "BRAKE"}
_AP_LAND_DETECTOR_TRIGGER_S = 1.0  # ArduCopter LAND_DETECTOR_TRIGGER_SEC (a constant)
_IDLE_DOWN_ACCEL_MPS2 = 3.0  # NED z, commanded while idling on the ground: thrust < weight


@dataclass(frozen=True)
class Result:
    """Outcome of a command: a MAV_RESULT code and, for refusals, the STATUSTEXT saying why."""

    code: int
    text: str = ""

    @property
    def ok(self) -> bool:
        """True when the command was accepted."""
        return self.code == ACCEPTED


@dataclass
class VehicleState:
    """What the autopilot estimates (here: the truth), local NED from home, SI units."""

    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray
    yaw_ned_rad: float = 0.0
    on_ground: bool = True
    attitude_ned_rad: tuple[float, float, float] | None = None  # roll, pitch, yaw (FRD in NED)


@dataclass(frozen=True)
class Output:
    """Command for the airframe: acceleration NED m/s^2 (kinematic, no gravity), yaw NED rad."""

    accel_ned_mps2: np.ndarray
    yaw_ned_rad: float
    motors_on: bool
    shaped: bool = False  # True: a client's raw acceleration setpoint (the response model
    # shapes it); False: the autopilot's own position/velocity loops (bypass the shaping)


@dataclass(frozen=True)
class StatusText:
    """A STATUSTEXT to send: MAV_SEVERITY and text (<= 50 chars)."""

    severity: int
    text: str


@dataclass
class Setpoint:
    """A decoded SET_POSITION_TARGET_LOCAL_NED in local NED; NaN = not given on that axis."""

    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    yaw: float
    yaw_rate: float
    received_s: float

    @property
    def has_acc(self) -> bool:
        return bool(np.isfinite(self.acc).any())

    @property
    def has_vel(self) -> bool:
        return bool(np.isfinite(self.vel).any())

    @property
    def has_pos(self) -> bool:
        return bool(np.isfinite(self.pos).any())


@dataclass
class Counters:
    """Setpoint and failsafe counters (reported by the endpoint and tests)."""

    setpoints_accepted: int = 0
    setpoints_rejected: int = 0
    offboard_losses: int = 0
    guided_timeouts: int = 0
    auto_disarms: int = 0


def _yaw_rot(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _euler_rot(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation FRD body -> NED from ZYX Euler angles."""
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    pitch_roll = np.array([[cp, sp * sr, sp * cr], [0.0, cr, -sr], [-sp, cp * sr, cp * cr]])
    return _yaw_rot(yaw) @ pitch_roll


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _limit_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(math.hypot(v[0], v[1]))
    if n > limit > 0.0:
        v = v.copy()
        v[:2] *= limit / n
    return v


@dataclass
class _Guidance:
    """Targets of the current mode's position/velocity loop (NED; NaN = free axis)."""

    pos: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    yaw: float = 0.0


TIMINGS = ("real", "fast")
# EKF_STATUS_REPORT flags (ArduPilot EKF_STATUS_FLAGS)
EKF_ATTITUDE, EKF_VELOCITY_HORIZ, EKF_VELOCITY_VERT = 1, 2, 4
EKF_POS_HORIZ_REL, EKF_POS_HORIZ_ABS, EKF_POS_VERT_ABS = 8, 16, 32
EKF_CONST_POS_MODE, EKF_PRED_POS_HORIZ_REL, EKF_PRED_POS_HORIZ_ABS = 128, 256, 512
_EKF_ALIGNED = EKF_ATTITUDE | EKF_VELOCITY_HORIZ | EKF_VELOCITY_VERT | EKF_POS_VERT_ABS
_EKF_POSITION = (EKF_POS_HORIZ_REL | EKF_POS_HORIZ_ABS | EKF_PRED_POS_HORIZ_REL
                 | EKF_PRED_POS_HORIZ_ABS)


@dataclass(frozen=True)
class WarmupStage:
    """One step of the estimator start-up: seconds after boot, what it makes true, its texts."""

    at_s: float
    aligned: bool = False  # attitude and velocity estimate (ArduPilot: EKF tilt/yaw aligned)
    gps: bool = False  # a GPS 3D fix (SYS_STATUS GPS present/health on ArduPilot)
    armable: bool = False  # pre-arm checks pass (SYS_STATUS PREARM_CHECK)
    position: bool = False  # the estimator navigates on a horizontal position
    texts: tuple[str, ...] = ()  # "{alt}" is the home altitude AMSL, m


# PX4 SIH (measured healthy 4-6 s after start): EKF2 aligns at once, but the pre-flight checks
# fail ("heading estimate not stable") until the yaw variance has settled, ~4 s; PX4 reports
# GPS and PREARM health together then. It sends no STATUSTEXT (events protocol).
PX4_WARMUP = (
    WarmupStage(0.0),
    WarmupStage(4.0, aligned=True, gps=True, armable=True, position=True),
)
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
_INFLIGHT_ALIGN_HEIGHT_M = 1.5
_READY_STAGE = WarmupStage(0.0, aligned=True, gps=True, armable=True, position=True)


class Warmup:
    """Estimator start-up state machine: which health facts hold at a time after boot.

    ``stages`` are ordered by time; the state is the last stage reached. "fast" timing uses a
    single stage that is ready at 0 s. Pure: :meth:`advance` takes the time, returns the texts.
    """

    def __init__(self, stages: tuple[WarmupStage, ...]) -> None:
        self.stages = stages
        self._next = 0
        self.state = WarmupStage(0.0)
        self.ready_at_s = max(st.at_s for st in stages if st.position)

    def advance(self, t_since_boot_s: float) -> list[str]:
        """Reach every stage due by ``t_since_boot_s``; the STATUSTEXTs they announce."""
        texts: list[str] = []
        while self._next < len(self.stages) and self.stages[self._next].at_s <= t_since_boot_s:
            self.state = self.stages[self._next]
            texts.extend(self.state.texts)
            self._next += 1
        return texts

    def ekf_flags(self) -> int:
        """EKF_STATUS_REPORT flags for the current state (ArduPilot semantics)."""
        st = self.state
        if not st.aligned:
            return 0
        return _EKF_ALIGNED | (_EKF_POSITION if st.position else EKF_CONST_POS_MODE)


def warmup_for(flavour: str, timing: str) -> Warmup:
    """The :class:`Warmup` of ``flavour`` ("px4" | "ardupilot") with ``timing``."""
    if timing == "fast":
        return Warmup((_READY_STAGE,))
    return Warmup(PX4_WARMUP if flavour == "px4" else AP_WARMUP)


def _braking_speed(jerk: float, accel: float, dist_m: float) -> float:
    """Largest speed (m/s) from which a jerk- and acceleration-limited profile stops within
    ``dist_m``: the positive root of v^2 + (4 a^2 / j) v - 2 a d = 0 (PX4's auto trajectory)."""
    if dist_m <= 0.0:
        return 0.0
    b = 4.0 * accel * accel / jerk
    return 0.5 * (-b + math.sqrt(b * b + 8.0 * accel * dist_m))


def _sqrt_speed(err_m: float, kp: float, accel: float) -> float:
    """ArduPilot's square-root controller: speed (m/s) towards a target ``err_m`` away."""
    if err_m <= 0.0:
        return 0.0
    linear = accel / (kp * kp)
    if err_m <= linear:
        return kp * err_m
    return math.sqrt(2.0 * accel * (err_m - 0.5 * linear))


class Autopilot:
    """The mode machine. Feed it commands and setpoints; call :meth:`update` every tick.

    ``flavour`` is "px4" or "ardupilot"; ``params`` its :class:`ParamTable`;
    ``home_alt_amsl_m`` converts PX4's AMSL takeoff altitude to a height above home;
    ``timing`` is "fast" (instant start-up and switches) or "real" (see the module docstring).
    """

    def __init__(self, flavour: str, params: ParamTable, home_alt_amsl_m: float = 0.0,
                 timing: str = "fast") -> None:
        if flavour not in ("px4", "ardupilot"):
            raise ValueError(f"unknown autopilot flavour {flavour!r}")
        if timing not in TIMINGS:
            raise ValueError(f"unknown timing {timing!r}")
        self.flavour = flavour
        self.timing = timing
        self.real = timing == "real"
        self.warmup = warmup_for(flavour, timing)
        self.boot_s: float | None = None
        self._takeoff_start_s = 0.0
        self._takeoff_vz = 0.0  # ArduCopter take-off climb-rate target (NED, m/s)
        self._contact_since_s: float | None = None  # land detector: on the ground since
        self._land_complete_s: float | None = None
        self._last_update_s: float | None = None
        self._inflight_aligned = False
        self.params = params
        self.home_alt_amsl_m = float(home_alt_amsl_m)
        self.mode = "HOLD" if flavour == "px4" else "STABILIZE"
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
        if self.flavour == "px4":
            main, sub = PX4_MODES[self.mode]
            return main << 16 | sub << 24
        return AP_MODES[self.mode]

    def base_mode(self) -> int:
        """HEARTBEAT base_mode: PX4 29 (+128 armed); ArduCopter 81, 89 in GUIDED (+128)."""
        if self.flavour == "px4":
            base = 29
        else:
            base = 89 if self.mode == "GUIDED" else 81
        return base | (128 if self.armed else 0)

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
        if mode in _HOLDING_MODES or mode == "GUIDED":
            self._guid.pos = s.pos_ned_m.copy()
            if mode != "GUIDED":
                self._takeoff_target = None
            self._guided_stopped = False
        elif mode == "LAND":
            self._guid.pos = s.pos_ned_m.copy()
            self._takeoff_target = None
        elif mode == "RTL":
            self._rtl_stage = "climb"
            self._takeoff_target = None
        elif mode == "OFFBOARD":
            self._takeoff_target = None

    def _offboard_signal(self, now_s: float) -> bool:
        return now_s - self.last_setpoint_s <= self._p("COM_OF_LOSS_T")

    # ------------------------------------------------------------------ commands
    def arm(self, now_s: float, force: bool = False) -> Result:
        """MAV_CMD_COMPONENT_ARM_DISARM param1=1 (``force`` = param2 21196)."""
        if self.armed:
            return Result(ACCEPTED)
        if not self.warmup.state.armable and not force:
            if self.flavour == "px4":
                return self._refuse(DENIED, "Preflight Fail: heading estimate not stable")
            return self._refuse(FAILED, "Arm: Accels inconsistent")
        if self.flavour == "px4":
            if self.mode in ("LAND", "RTL") and not force:
                return self._refuse(DENIED, "Arming denied: flight mode prevents arming")
            if self.mode == "OFFBOARD" and not self._offboard_signal(now_s) and not force:
                return self._refuse(
                    TEMPORARILY_REJECTED, "Arming denied: offboard signal lost"
                )
        elif self.mode in ("LAND", "RTL") and not force:
            return self._refuse(FAILED, "Arm: Mode not armable")
        self.armed = True
        self.armed_at_s = now_s
        self.taken_off = not self._state.on_ground
        self.landed_since_s = now_s if self._state.on_ground else None
        self._changed = True
        self._enter(self.mode, now_s)
        self._say(SEV_INFO, "Armed by external command" if self.flavour == "px4"
                  else "Arming motors")
        return Result(ACCEPTED)

    def disarm(self, now_s: float, force: bool = False) -> Result:
        """MAV_CMD_COMPONENT_ARM_DISARM param1=0; in the air only with ``force`` (kill)."""
        if not self.armed:
            return Result(ACCEPTED)
        if not self._state.on_ground and not force:
            text = "Disarming denied: not landed" if self.flavour == "px4" else "Disarm: not landed"
            return self._refuse(DENIED if self.flavour == "px4" else FAILED, text)
        self._do_disarm(now_s, "Disarmed by external command")
        return Result(ACCEPTED)

    def _do_disarm(self, now_s: float, why: str) -> None:
        self.armed = False
        self.taken_off = False
        self.landed_since_s = None
        self._takeoff_target = None
        self._changed = True
        self._say(SEV_INFO, why)
        if self.flavour == "px4" and self.mode in ("LAND", "RTL", "TAKEOFF"):
            self._set_mode("HOLD", now_s)  # a mode that prevents arming is left on disarm

    def _refuse(self, code: int, text: str) -> Result:
        self._say(SEV_CRITICAL if code != TEMPORARILY_REJECTED else SEV_WARNING, text)
        return Result(code, text)

    def takeoff(self, now_s: float, param7: float) -> Result:
        """MAV_CMD_NAV_TAKEOFF. PX4: param7 AMSL (NaN = MIS_TAKEOFF_ALT above home);
        ArduPilot: param7 metres above home, GUIDED and armed on the ground required."""
        if self.flavour == "px4":
            if not self.armed:
                return self._refuse(TEMPORARILY_REJECTED, "Takeoff denied: vehicle not armed")
            if math.isfinite(param7):
                alt = param7 - self.home_alt_amsl_m
            else:
                alt = self._p("MIS_TAKEOFF_ALT")
            if not (0.5 <= alt <= 1000.0):
                return self._refuse(DENIED, f"Takeoff denied: altitude {alt:.1f} m invalid")
            self._set_mode("TAKEOFF", now_s)
            p = self._state.pos_ned_m
            self._takeoff_target = np.array([p[0], p[1], -alt])
            self._takeoff_start_s = now_s
            self._say(SEV_INFO, f"Takeoff to {alt:.1f} m above home")
            return Result(ACCEPTED)
        if self.mode != "GUIDED":
            return self._refuse(FAILED, "Takeoff: mode does not support user takeoff")
        if not self.armed:
            return self._refuse(FAILED, "Takeoff: motors not armed")
        if not self._state.on_ground:
            return self._refuse(FAILED, "Takeoff: already flying")
        alt = param7 if math.isfinite(param7) and param7 > 0 else max(
            self._p("PILOT_TKOFF_ALT") / 100.0, 1.0
        )
        p = self._state.pos_ned_m
        self._takeoff_target = np.array([p[0], p[1], -alt])
        self._takeoff_start_s = now_s
        self._takeoff_vz = 0.0
        self._guid.pos = self._takeoff_target.copy()
        self.setpoint = None  # a takeoff replaces any guided target
        self._changed = True
        return Result(ACCEPTED)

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
        if self.flavour == "px4":
            key = (int(custom_main), int(custom_sub))
            if key[0] == 6:
                key = (6, 0)
            name = PX4_MODE_BY_MAIN_SUB.get(key)
            if name is None:
                return self._refuse(
                    TEMPORARILY_REJECTED,
                    "Switching to this mode is currently not possible",
                )
            if name == "OFFBOARD" and not self._offboard_signal(now_s):
                return self._refuse(
                    TEMPORARILY_REJECTED,
                    "Switching to Offboard is currently not possible",
                )
            if name in ("TAKEOFF",):
                if not self.armed:
                    return self._refuse(TEMPORARILY_REJECTED, "Takeoff denied: vehicle not armed")
                return self.takeoff(now_s, math.nan)
            if name in ("LAND", "RTL") and not self.armed:
                return self._refuse(TEMPORARILY_REJECTED, f"Switching to {name} not possible")
            self._set_mode(name, now_s)
            return Result(ACCEPTED)
        name = AP_MODE_BY_NUMBER.get(int(custom_main))
        if name is None:
            return self._refuse(FAILED, f"Mode change to {int(custom_main)} failed")
        if name == "RTL" and not self.armed:
            return self._refuse(FAILED, "Mode change to RTL failed: not armed")
        self._set_mode(name, now_s)
        if name != "GUIDED":
            self.setpoint = None
        return Result(ACCEPTED)

    def reposition(self, now_s: float, target_ned_m: tuple[float, float, float]) -> Result:
        """MAV_CMD_DO_REPOSITION: fly to ``target_ned_m`` (local NED) and hold there.

        PX4 switches to HOLD at the target; ArduPilot switches to GUIDED with a position target.
        """
        if not self.armed or self._state.on_ground:
            return self._refuse(TEMPORARILY_REJECTED, "Reposition denied: not flying")
        tgt = np.array([float(c) for c in target_ned_m])
        if self.flavour == "px4":
            self._set_mode("HOLD", now_s)
            self._guid.pos = tgt
        else:
            self._set_mode("GUIDED", now_s)
            self._takeoff_target = None
            self.setpoint = Setpoint(tgt, np.full(3, np.nan), np.full(3, np.nan), math.nan,
                                     math.nan, now_s)
        return Result(ACCEPTED)

    def reboot(self, now_s: float) -> Result:
        """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: back to the boot state (only when disarmed)."""
        if self.armed:
            return self._refuse(DENIED, "Reboot denied: vehicle armed")
        self.setpoint = None
        self.last_setpoint_s = -math.inf
        self.warmup = warmup_for(self.flavour, self.timing)
        self.boot_s = now_s
        self._set_mode("HOLD" if self.flavour == "px4" else "STABILIZE", now_s)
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
        has_p, has_v, has_a = (bool(np.isfinite(x).any()) for x in (p, v, a))
        s = self._state
        if self.flavour == "px4":
            if frame not in (FRAME_LOCAL_NED, FRAME_BODY_NED):
                return self._drop("coordinate frame unsupported")
            if has_a and tm & TM_FORCE:
                return self._drop("force setpoint not supported")
            if not (has_p or has_v or has_a):
                return self._drop("setpoint has no position, velocity or acceleration")
            if frame == FRAME_BODY_NED:
                r_yaw = _yaw_rot(s.yaw_ned_rad)
                if has_p:  # offset from the current position, rotated by yaw
                    p = np.where(np.isfinite(p), s.pos_ned_m + r_yaw @ np.nan_to_num(p), np.nan)
                if has_v:
                    v = np.where(np.isfinite(v), r_yaw @ np.nan_to_num(v), np.nan)
                if has_a:  # PX4 rotates body accelerations by the full attitude
                    rot = _euler_rot(*s.attitude_ned_rad) if s.attitude_ned_rad else r_yaw
                    a = np.where(np.isfinite(a), rot @ np.nan_to_num(a), np.nan)
                if math.isfinite(y):
                    y = _wrap(y + s.yaw_ned_rad)
            self.last_setpoint_s = now_s
            if has_a and not self.armed:
                a = np.full(3, np.nan)
            self.setpoint = Setpoint(p, v, a, y, yr, now_s)
            self.counters.setpoints_accepted += 1
            return Result(ACCEPTED)
        # ArduPilot
        if self.mode != "GUIDED":
            return self._drop("not in GUIDED")
        if frame not in (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED,
                         FRAME_BODY_OFFSET_NED):
            return self._drop("coordinate frame unsupported")
        full_p, full_v, full_a = (bool(np.isfinite(x).all()) for x in (p, v, a))
        if has_a and tm & TM_FORCE:
            self._guid.pos = s.pos_ned_m.copy()
            self.setpoint = None
            self.counters.setpoints_accepted += 1
            return Result(ACCEPTED)
        if not ((full_p and not has_a) or (full_p and full_v) or (full_v and not has_p)
                or (full_a and not has_p and not has_v)):
            return self._drop("setpoint combination not supported")
        r_yaw = _yaw_rot(s.yaw_ned_rad)
        if frame in (FRAME_BODY_NED, FRAME_BODY_OFFSET_NED):
            if has_p:
                p = r_yaw @ p
            if has_v:
                v = r_yaw @ v
            if has_a:
                a = r_yaw @ a
        if has_p and frame != FRAME_LOCAL_NED:
            p = s.pos_ned_m + p
        self.last_setpoint_s = now_s
        self.setpoint = Setpoint(p, v, a, y, yr, now_s)
        self._guided_stopped = False
        if not has_a or has_p:
            self._takeoff_target = None
        self.counters.setpoints_accepted += 1
        return Result(ACCEPTED)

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
        """
        s = self._state
        if self.flavour == "px4":
            kxy, kz = self._p("MPC_XY_P"), self._p("MPC_Z_P")
            kvxy, kvz = self._p("MPC_XY_VEL_P_ACC"), self._p("MPC_Z_VEL_P_ACC")
            vmax_xy = self._p("MPC_XY_VEL_MAX") if vmax_xy is None else vmax_xy
            vmax_up = self._p("MPC_Z_VEL_MAX_UP") if vmax_up is None else vmax_up
            vmax_dn = self._p("MPC_Z_VEL_MAX_DN") if vmax_dn is None else vmax_dn
            amax_xy, a_up, a_dn = (self._p("MPC_ACC_HOR"), self._p("MPC_ACC_UP_MAX"),
                                   self._p("MPC_ACC_DOWN_MAX"))
        else:
            kxy, kz = self._p("PSC_POSXY_P"), self._p("PSC_POSZ_P")
            kvxy, kvz = self._p("PSC_VELXY_P"), self._p("PSC_VELZ_P")
            vmax_xy = self._p("WPNAV_SPEED") / 100.0 if vmax_xy is None else vmax_xy
            vmax_up = self._p("WPNAV_SPEED_UP") / 100.0 if vmax_up is None else vmax_up
            vmax_dn = self._p("WPNAV_SPEED_DN") / 100.0 if vmax_dn is None else vmax_dn
            amax_xy = self._p("WPNAV_ACCEL") / 100.0
            a_up = a_dn = 2.5 * amax_xy
        kp = np.array([kxy, kxy, kz])
        kv = np.array([kvxy, kvxy, kvz])
        v_sp = np.zeros(3)
        fin_p, fin_v = np.isfinite(pos_sp), np.isfinite(vel_ff)
        v_sp[fin_p] = kp[fin_p] * (pos_sp[fin_p] - s.pos_ned_m[fin_p])
        v_sp[fin_v] += vel_ff[fin_v]
        v_sp = _limit_norm(v_sp, vmax_xy)
        v_sp[2] = min(max(v_sp[2], -vmax_up), vmax_dn)
        a = kv * (v_sp - s.vel_ned_mps)
        fin_a = np.isfinite(acc_ff)
        a[fin_a] += acc_ff[fin_a]
        a = _limit_norm(a, amax_xy)
        a[2] = min(max(a[2], -a_up), a_dn)
        return a

    def _hold_output(self) -> np.ndarray:
        return self._pos_vel_loop(self._guid.pos, np.full(3, np.nan), np.full(3, np.nan))

    def _idle(self) -> Output:
        return Output(np.array([0.0, 0.0, _IDLE_DOWN_ACCEL_MPS2]), self._guid.yaw, self.armed)

    def _out(self, a: np.ndarray) -> Output:
        return Output(a, self._guid.yaw, True)

    def _land_output(self, xy_target: np.ndarray) -> np.ndarray:
        s = self._state
        height = -s.pos_ned_m[2]
        if self.real:
            speed = self._real_land_speed(height)
        elif self.flavour == "px4":
            speed = self._p("MPC_LAND_SPEED") if height < 10.0 else self._p("MPC_Z_VEL_MAX_DN")
        else:
            speed = (self._p("LAND_SPEED") / 100.0 if height < 10.0
                     else self._p("WPNAV_SPEED_DN") / 100.0)
        target = np.array([xy_target[0], xy_target[1], np.nan])
        return self._pos_vel_loop(target, np.array([np.nan, np.nan, speed]), np.full(3, np.nan))

    def _real_land_speed(self, height_m: float) -> float:
        """Descent speed (m/s) at ``height_m`` above home in LAND, as the real autopilots do.

        PX4: MPC_Z_VEL_MAX_DN above MPC_LAND_ALT1, slowing linearly to MPC_LAND_SPEED at
        MPC_LAND_ALT2, MPC_LAND_CRWL below MPC_LAND_ALT3 (SIH has a distance sensor).
        ArduCopter: WPNAV_SPEED_DN above LAND_ALT_LOW, LAND_SPEED below."""
        if self.flavour == "px4":
            v_hi, v_land = self._p("MPC_Z_VEL_MAX_DN"), self._p("MPC_LAND_SPEED")
            alt1, alt2 = self._p("MPC_LAND_ALT1"), self._p("MPC_LAND_ALT2")
            if height_m <= self._p("MPC_LAND_ALT3"):
                return min(self._p("MPC_LAND_CRWL"), v_land)
            if height_m <= alt2:
                return v_land
            if height_m >= alt1 or alt1 <= alt2:
                return v_hi
            return v_land + (v_hi - v_land) * (height_m - alt2) / (alt1 - alt2)
        if height_m > self._p("LAND_ALT_LOW") / 100.0:
            return self._p("WPNAV_SPEED_DN") / 100.0
        return self._p("LAND_SPEED") / 100.0

    def _climb_start_s(self, spool_s: float) -> float:
        """When a take-off may start climbing: after the motors spun up since arming."""
        return max(self.armed_at_s + spool_s, self._takeoff_start_s)

    def _px4_takeoff_output(self, now_s: float, tgt: np.ndarray) -> Output:
        """PX4 AUTO.TAKEOFF (real timing): COM_SPOOLUP_TIME at idle, then the vertical velocity
        setpoint ramps over MPC_TKO_RAMP_T from the zero-thrust value g / MPC_Z_VEL_P_ACC
        (down) to MPC_TKO_SPEED (up), never faster than the auto trajectory that brakes for the
        target altitude (MPC_JERK_AUTO, MPC_ACC_UP_MAX)."""
        start = self._climb_start_s(self._p("COM_SPOOLUP_TIME"))
        if now_s < start:
            return Output(np.array([0.0, 0.0, _IDLE_DOWN_ACCEL_MPS2]), self._guid.yaw, True)
        s = self._state
        kz, kvz = self._p("MPC_Z_P"), self._p("MPC_Z_VEL_P_ACC")
        v_tko = self._p("MPC_TKO_SPEED")
        ramp_t = self._p("MPC_TKO_RAMP_T")
        frac = min((now_s - start) / ramp_t, 1.0) if ramp_t > 0.0 else 1.0
        v_init = G_MPS2 / kvz
        v_ramp = v_init + (-v_tko - v_init) * frac  # NED, + down
        err = s.pos_ned_m[2] - tgt[2]  # > 0: below the target
        v_brake = _braking_speed(self._p("MPC_JERK_AUTO"), self._p("MPC_ACC_UP_MAX"), err)
        v_pos = -min(v_brake, v_tko) if err > 0.0 else min(-kz * err,
                                                           self._p("MPC_Z_VEL_MAX_DN"))
        v_sp = max(v_ramp, v_pos)
        a = self._pos_vel_loop(np.array([tgt[0], tgt[1], np.nan]), np.full(3, np.nan),
                               np.full(3, np.nan))
        a[2] = min(max(kvz * (v_sp - s.vel_ned_mps[2]), -self._p("MPC_ACC_UP_MAX")),
                   self._p("MPC_ACC_DOWN_MAX"))
        return self._out(a)

    def _ap_takeoff_output(self, now_s: float, tgt: np.ndarray, dt_s: float) -> Output:
        """ArduCopter GUIDED take-off (real timing): MOT_SPOOL_TIME, TKOFF_SLEW_TIME of throttle
        slew to hover before lift-off, then a climb-rate target accelerated at WPNAV_ACCEL_Z up
        to WPNAV_SPEED_UP, limited by the square-root approach to the target altitude."""
        start = self._climb_start_s(self._p("MOT_SPOOL_TIME")) + self._p("TKOFF_SLEW_TIME")
        if now_s < start:
            self._takeoff_vz = 0.0
            return Output(np.array([0.0, 0.0, _IDLE_DOWN_ACCEL_MPS2]), self._guid.yaw, True)
        s = self._state
        acc = self._p("WPNAV_ACCEL_Z") / 100.0
        v_up = min(self._p("WPNAV_SPEED_UP") / 100.0,
                   _sqrt_speed(s.pos_ned_m[2] - tgt[2], self._p("PSC_POSZ_P"), acc))
        up = -self._takeoff_vz
        up = min(v_up, up + acc * dt_s) if v_up > up else max(v_up, up - acc * dt_s)
        self._takeoff_vz = -up
        return self._out(self._pos_vel_loop(np.array([tgt[0], tgt[1], np.nan]),
                                            np.array([np.nan, np.nan, -up]),
                                            np.full(3, np.nan)))

    def update(self, now_s: float, state: VehicleState) -> Output:
        """Advance the mode machine to ``now_s`` with the vehicle ``state``; return the command."""
        self._state = state
        if self.boot_s is None:
            self.boot_s = now_s
        for text in self.warmup.advance(now_s - self.boot_s):
            self._say(SEV_INFO, text.format(alt=self.home_alt_amsl_m))
        if (self.real and self.flavour == "ardupilot" and not self._inflight_aligned
                and self.armed and -state.pos_ned_m[2] > _INFLIGHT_ALIGN_HEIGHT_M):
            self._inflight_aligned = True
            for text in AP_INFLIGHT_TEXTS:
                self._say(SEV_INFO, text)
        dt = now_s - self._last_update_s if self._last_update_s is not None else 0.0
        self._last_update_s = now_s
        self._check_ground(now_s)
        if not self.armed:
            self._guid.yaw = state.yaw_ned_rad
            return Output(np.zeros(3), state.yaw_ned_rad, False)
        mode = self.mode
        if mode == "OFFBOARD":
            if not self._offboard_signal(now_s):
                self.counters.offboard_losses += 1
                self._say(SEV_CRITICAL, "Failsafe: offboard control signal lost, Hold")
                self._set_mode("HOLD", now_s)
                return self.update(now_s, state)
            return self._setpoint_output(now_s)
        if mode == "TAKEOFF":
            tgt = self._takeoff_target
            if tgt is None:
                self._set_mode("HOLD", now_s)
                return self._hold_or_idle()
            # real timing: the navigator's take-off item is reached within NAV_MC_ALT_RAD
            if (abs(state.pos_ned_m[2] - tgt[2]) < self._p("NAV_MC_ALT_RAD") if self.real else
                    abs(state.pos_ned_m[2] - tgt[2]) < 0.15 and abs(state.vel_ned_mps[2]) < 0.3):
                self._set_mode("HOLD", now_s)
                self._guid.pos = tgt.copy()
                self._takeoff_target = None
                self._say(SEV_INFO, "Takeoff complete")
                return self._hold_or_idle()
            if self.real:
                return self._px4_takeoff_output(now_s, tgt)
            return self._out(self._pos_vel_loop(tgt, np.full(3, np.nan), np.full(3, np.nan),
                                                vmax_up=self._p("MPC_TKO_SPEED")))
        if mode == "LAND":
            if state.on_ground:
                return self._idle()
            return self._out(self._land_output(self._guid.pos))
        if mode == "RTL":
            return self._rtl_output(now_s)
        if mode == "GUIDED":
            return self._guided_output(now_s, dt)
        return self._hold_or_idle()

    def _hold_or_idle(self) -> Output:
        if self._state.on_ground:
            return self._idle()
        return self._out(self._hold_output())

    def _setpoint_output(self, now_s: float) -> Output:
        sp = self.setpoint
        if sp is None:
            return self._hold_or_idle()
        if math.isfinite(sp.yaw):
            self._guid.yaw = sp.yaw
        elif math.isfinite(sp.yaw_rate):
            self._guid.yaw = _wrap(self._guid.yaw + sp.yaw_rate * 0.004)
        if sp.has_acc and not sp.has_pos and not sp.has_vel:
            a = np.where(np.isfinite(sp.acc), sp.acc, 0.0)
            free = ~np.isfinite(sp.acc)
            if free.any():  # axes with nothing: brake
                brake = self._pos_vel_loop(np.full(3, np.nan), np.full(3, np.nan),
                                           np.full(3, np.nan))
                a[free] = brake[free]
            return Output(np.clip(a, -2.0 * G_MPS2, 2.0 * G_MPS2), self._guid.yaw, True, True)
        if self._state.on_ground and not (sp.has_vel and sp.vel[2] < 0) and not (
            sp.has_pos and sp.pos[2] < self._state.pos_ned_m[2] - 0.1
        ):
            return self._idle()
        return self._out(self._pos_vel_loop(sp.pos, sp.vel, sp.acc))

    def _guided_output(self, now_s: float, dt_s: float = 0.0) -> Output:
        s = self._state
        tgt = self._takeoff_target
        sp = self.setpoint
        if tgt is not None and (sp is None or not sp.has_acc or sp.has_pos):
            if abs(s.pos_ned_m[2] - tgt[2]) < 0.15 and abs(s.vel_ned_mps[2]) < 0.3:
                self._takeoff_target = None
                self._guid.pos = tgt.copy()
            elif self.real:
                return self._ap_takeoff_output(now_s, tgt, dt_s)
            return self._out(self._pos_vel_loop(tgt, np.full(3, np.nan), np.full(3, np.nan)))
        if sp is None:
            return self._hold_or_idle()
        if (sp.has_vel or sp.has_acc) and not sp.has_pos:
            if now_s - sp.received_s > self._p("GUID_TIMEOUT"):
                if not self._guided_stopped:
                    self._guided_stopped = True
                    self.counters.guided_timeouts += 1
                    self._guid.pos = np.full(3, np.nan)
                # targets zeroed: brake to zero velocity, then hold where it stopped
                if np.linalg.norm(s.vel_ned_mps) < 0.1 and not np.isfinite(self._guid.pos).all():
                    self._guid.pos = s.pos_ned_m.copy()
                if s.on_ground:
                    return self._idle()
                return self._out(self._pos_vel_loop(self._guid.pos, np.full(3, np.nan),
                                                    np.full(3, np.nan)))
        if sp.has_acc and not sp.has_pos and not sp.has_vel:
            if s.on_ground:
                return self._idle()  # accel control on the ground only spools down
            return Output(np.clip(sp.acc, -2.0 * G_MPS2, 2.0 * G_MPS2), self._guid.yaw, True,
                          True)
        if s.on_ground and not (sp.has_vel and sp.vel[2] < 0) and not (
            sp.has_pos and sp.pos[2] < s.pos_ned_m[2] - 0.1
        ):
            return self._idle()
        return self._out(self._pos_vel_loop(sp.pos, sp.vel, sp.acc))

    def _rtl_output(self, now_s: float) -> Output:
        s = self._state
        if self.flavour == "px4":
            rtl_alt = self._p("RTL_RETURN_ALT")
            cruise = self._p("MPC_XY_CRUISE")
        else:
            rtl_alt = self._p("RTL_ALT") / 100.0
            cruise = self._p("WPNAV_SPEED") / 100.0
        alt = max(-s.pos_ned_m[2], rtl_alt)
        if self._rtl_stage == "climb":
            tgt = np.array([s.pos_ned_m[0], s.pos_ned_m[1], -alt])
            if not math.isfinite(self._guid.pos[0]) or self._guid.pos[2] != -alt:
                self._guid.pos = tgt
            if -s.pos_ned_m[2] >= rtl_alt - 0.3:
                self._rtl_stage = "return"
                self._guid.pos = np.array([0.0, 0.0, s.pos_ned_m[2]])
            return self._out(self._pos_vel_loop(self._guid.pos, np.full(3, np.nan),
                                                np.full(3, np.nan)))
        if self._rtl_stage == "return":
            if math.hypot(s.pos_ned_m[0], s.pos_ned_m[1]) < 0.5:
                self._rtl_stage = "land"
                self._guid.pos = np.array([0.0, 0.0, np.nan])
            return self._out(self._pos_vel_loop(self._guid.pos, np.full(3, np.nan),
                                                np.full(3, np.nan), vmax_xy=cruise))
        if s.on_ground:
            return self._idle()
        return self._out(self._land_output(np.zeros(3)))

    # ------------------------------------------------------------------ ground / auto-disarm
    def _land_detector(self, now_s: float) -> None:
        """Real timing: declare "landed" after the autopilot's detector trigger time on the
        ground (PX4: ground contact, maybe landed, landed = LNDMC_TRIG_TIME / 3 + / 3 + 1x;
        ArduCopter: LAND_DETECTOR_TRIGGER_SEC = 1 s)."""
        if not self._state.on_ground:
            self._contact_since_s = None
            self._land_complete_s = None
            return
        if self._contact_since_s is None:
            self._contact_since_s = now_s
        trigger = (5.0 / 3.0 * self._p("LNDMC_TRIG_TIME") if self.flavour == "px4"
                   else _AP_LAND_DETECTOR_TRIGGER_S)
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
        if self.flavour == "px4":
            if self.taken_off:
                delay = self._p("COM_DISARM_LAND")
                if delay > 0 and now_s - self.landed_since_s >= delay:
                    self.counters.auto_disarms += 1
                    self._do_disarm(now_s, "Disarmed by landing")
            else:
                delay = self._p("COM_DISARM_PRFLT")
                if delay > 0 and now_s - self.armed_at_s >= delay:
                    self.counters.auto_disarms += 1
                    self._do_disarm(now_s, "Disarmed: no takeoff after arming")
            return
        if self.mode == "LAND" and self.taken_off:
            # real timing: the motors spool down (MOT_SPOOL_TIME) before LAND disarms
            if not self.real or now_s - self.landed_since_s >= self._p("MOT_SPOOL_TIME"):
                self.counters.auto_disarms += 1
                self._do_disarm(now_s, "Disarming motors: landed")
            return
        delay = self._p("DISARM_DELAY")
        if delay > 0 and now_s - self.landed_since_s >= delay and self._takeoff_target is None:
            self.counters.auto_disarms += 1
            self._do_disarm(now_s, "Disarming motors: auto-disarm")
