"""Shared vocabulary of the emulator's autopilot: MAVLink codes, the data the mode machine
exchanges (results, states, outputs, setpoints, counters), the estimator warm-up machine and
small geometry/speed helpers. Pure: no sockets, no clock.

Used by :mod:`sim_bridge.autopilot` (the shared mode machine, which re-exports these names)
and :mod:`sim_bridge.flavours` (one class per autopilot firmware), so the flavours need not
import the mode machine. Frames: local NED (x north, y east, z down, metres from home).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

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

IDLE_DOWN_ACCEL_MPS2 = 3.0  # NED z, commanded while idling on the ground: thrust < weight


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
    gcs_failsafes: int = 0  # ArduPilot FS_GCS_ENABLE: the GCS (companion) heartbeat was lost
    auto_disarms: int = 0


def yaw_rot(yaw: float) -> np.ndarray:
    """Rotation about NED z by ``yaw`` (rad): a yaw-aligned frame -> NED."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def euler_rot(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation FRD body -> NED from ZYX Euler angles."""
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    pitch_roll = np.array([[cp, sp * sr, sp * cr], [0.0, cr, -sr], [-sp, cp * sr, cp * cr]])
    return yaw_rot(yaw) @ pitch_roll


def wrap(a: float) -> float:
    """``a`` (rad) wrapped to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def limit_norm(v: np.ndarray, limit: float) -> np.ndarray:
    """``v`` with its horizontal (x, y) part scaled down to norm ``limit`` if longer."""
    n = float(math.hypot(v[0], v[1]))
    if n > limit > 0.0:
        v = v.copy()
        v[:2] *= limit / n
    return v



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


READY_STAGE = WarmupStage(0.0, aligned=True, gps=True, armable=True, position=True)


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


def braking_speed(jerk: float, accel: float, dist_m: float) -> float:
    """Largest speed (m/s) from which a jerk- and acceleration-limited profile stops within
    ``dist_m``: the positive root of v^2 + (4 a^2 / j) v - 2 a d = 0 (PX4's auto trajectory)."""
    if dist_m <= 0.0:
        return 0.0
    b = 4.0 * accel * accel / jerk
    return 0.5 * (-b + math.sqrt(b * b + 8.0 * accel * dist_m))


def sqrt_speed(err_m: float, kp: float, accel: float) -> float:
    """ArduPilot's square-root controller: speed (m/s) towards a target ``err_m`` away."""
    if err_m <= 0.0:
        return 0.0
    linear = accel / (kp * kp)
    if err_m <= linear:
        return kp * err_m
    return math.sqrt(2.0 * accel * (err_m - 0.5 * linear))
