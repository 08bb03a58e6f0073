"""The abstract autopilot flavour: a frozen :class:`Profile` (what a firmware looks like on the
wire) and behaviour methods (how it reacts to commands and setpoints), used by the shared mode
machine (:class:`sim_bridge.autopilot.Autopilot`) and the endpoint (:mod:`sim_bridge.endpoint`).

A flavour object is stateless: every per-vehicle state (mode, arming, targets, timers) stays in
the :class:`~sim_bridge.autopilot.Autopilot` it is given; the behaviour methods read and change
that state through the Autopilot's helpers (``_set_mode``, ``_refuse``, ``_drop``, ``_say``,
``_out``, ``_idle``, ``_hold_or_idle``, ``_pos_vel_loop``, ``_p``). Frames: local NED from home,
metres, seconds, radians, like the mode machine.

A new flavour subclasses :class:`Flavour`, sets ``name`` and ``profile`` and is registered with
:func:`sim_bridge.flavours.register`; nothing in the mode machine or the endpoint changes.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType, ModuleType
from typing import TYPE_CHECKING, ClassVar, NamedTuple

import numpy as np

from sim_bridge.autopilot_types import Output, Result, WarmupStage
from sim_bridge.params import Param, ParamTable

if TYPE_CHECKING:
    from sim_bridge.autopilot import Autopilot


def frozen_rates(rates: Mapping[int, float]) -> Mapping[int, float]:
    """A read-only copy of a {message id: rate Hz} table."""
    return MappingProxyType(dict(rates))


@dataclass(frozen=True)
class Profile:
    """What one autopilot firmware looks like on the wire (all fields read-only).

    Rates are {MAVLink message id: Hz}; ``streamable`` are the message ids
    MAV_CMD_SET_MESSAGE_INTERVAL / REQUEST_MESSAGE accept. "real timing" flags apply only
    with the autopilot's ``timing == "real"``.
    """

    name: str  # registry name, as the CLI and the mission spell it ("px4", "ardupilot")
    dialect: ModuleType  # pymavlink dialect module the endpoint encodes/decodes with
    mav_autopilot: int  # HEARTBEAT.autopilot (MAV_AUTOPILOT)
    capabilities: int  # AUTOPILOT_VERSION.capabilities (MAV_PROTOCOL_CAPABILITY bits)
    sw_version: int  # AUTOPILOT_VERSION flight/middleware_sw_version (major<<24|minor<<16|..)
    api_rates_hz: Mapping[int, float]  # default streams of the API (onboard) link
    gcs_rates_hz: Mapping[int, float]  # default streams of the GCS link
    streamable: frozenset[int]
    reset_rates_hz: Mapping[int, float]  # SET_MESSAGE_INTERVAL 0 (default) for a message the
    # link does not stream by default: this rate, else 1 Hz
    boot_mode: str  # the mode after boot and reboot
    modes: tuple[str, ...]  # every mode name the flavour knows
    holding_modes: frozenset[str]  # modes that hold position where they were entered
    param_bytewise_ints: bool  # PARAM_VALUE int32 sent byte-wise in the float (PX4)
    warmup: tuple[WarmupStage, ...]  # estimator start-up stages (real timing)
    inflight_align_texts: tuple[str, ...]  # STATUSTEXTs once airborne (real timing)
    armed_text: str  # STATUSTEXT on arming
    set_mode_ack_command: int  # COMMAND_ACK.command answering a SET_MODE message
    legacy_data_streams: bool  # REQUEST_DATA_STREAM honoured (else dropped as unhandled)
    info_texts_as_events: bool  # real timing: severity >= NOTICE not sent as STATUSTEXT
    heartbeat_on_mode_change: bool  # real timing: a mode change sends a HEARTBEAT at once
    home_float32: bool  # real timing: the reported home is rounded to float32 (lat, lon)
    home_params: tuple[str, str] | None  # (lat, lon) parameters set from the vehicle's home
    global_position_needs_home: bool  # no GLOBAL_POSITION_INT before the estimator's position
    gps_fix_before_warmup: bool  # GPS_RAW_INT reports a 3D fix before the warm-up's GPS stage
    gps_present_before_fix: bool  # SYS_STATUS reports the GPS present/enabled before its fix
    home_unset_result: int  # MAV_RESULT of a home request before the home is set


class LoopLimits(NamedTuple):
    """Gains and limits of the cascaded position/velocity loops (NED, SI units).

    Position P gains [1/s], velocity P gains [1/s], default speed limits [m/s] and
    acceleration limits [m/s^2] (up = -z, down = +z). A NamedTuple: built on every loop
    call (parameters may change), so cheaper than a frozen dataclass."""

    kp_xy: float
    kp_z: float
    kv_xy: float
    kv_z: float
    vmax_xy: float
    vmax_up: float
    vmax_dn: float
    amax_xy: float
    amax_up: float
    amax_dn: float


class Flavour(ABC):
    """One autopilot firmware: its :class:`Profile` and its behaviour.

    Subclasses set the class attributes ``name`` and ``profile`` and implement the abstract
    methods; ``ap`` arguments are the :class:`~sim_bridge.autopilot.Autopilot` whose state
    the method reads and changes, ``now_s`` its clock [s].
    """

    name: ClassVar[str]
    profile: ClassVar[Profile]

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"

    # ------------------------------------------------------------------ mode encoding
    @abstractmethod
    def custom_mode(self, mode: str) -> int:
        """HEARTBEAT.custom_mode of ``mode`` (KeyError on a mode the flavour lacks)."""

    @abstractmethod
    def decode_mode(self, custom_main: int, custom_sub: int = 0) -> str | None:
        """The mode that MAV_CMD_DO_SET_MODE param2/param3 select, None if none."""

    @abstractmethod
    def split_custom_mode(self, custom_mode: int) -> tuple[int, int]:
        """(custom_main, custom_sub) of a 32-bit custom_mode (SET_MODE, HEARTBEAT)."""

    def set_mode_message_base(self, base_mode: int) -> int:
        """The base_mode a SET_MODE message's ``base_mode`` stands for (default: itself)."""
        return int(base_mode)

    @abstractmethod
    def base_mode(self, mode: str, armed: bool) -> int:
        """HEARTBEAT.base_mode (MAV_MODE_FLAG bits) in ``mode``."""

    # ------------------------------------------------------------------ parameters
    @abstractmethod
    def default_params(self, sysid: int) -> list[Param]:
        """The default parameter table, in PARAM_VALUE index order, for system ``sysid``."""

    def param_table(self, sysid: int) -> ParamTable:
        """A fresh :class:`ParamTable` of the defaults with the flavour's wire encoding."""
        return ParamTable(self.default_params(sysid),
                          bytewise_ints=self.profile.param_bytewise_ints)

    # ------------------------------------------------------------------ home
    def reported_home(self, home: tuple[float, float, float],
                      real: bool) -> tuple[float, float, float]:
        """The home (lat deg, lon deg, alt m AMSL) the vehicle reports for ``home``."""
        if real and self.profile.home_float32:
            return (float(np.float32(home[0])), float(np.float32(home[1])), float(home[2]))
        return (float(home[0]), float(home[1]), float(home[2]))

    # ------------------------------------------------------------------ loops and profiles
    @abstractmethod
    def loop_limits(self, params: ParamTable) -> LoopLimits:
        """Gains and default limits of the position/velocity loops from ``params``."""

    @abstractmethod
    def land_speed(self, params: ParamTable, height_m: float, real: bool) -> float:
        """Descent speed [m/s, > 0 down] in LAND at ``height_m`` above home."""

    @abstractmethod
    def rtl_profile(self, params: ParamTable) -> tuple[float, float]:
        """(return altitude above home [m], return cruise speed [m/s]) of RTL."""

    @abstractmethod
    def land_detector_trigger_s(self, params: ParamTable) -> float:
        """Real timing: seconds on the ground before the land detector says "landed"."""

    # ------------------------------------------------------------------ behaviour
    @abstractmethod
    def arm_refusal(self, ap: Autopilot, now_s: float, force: bool) -> Result | None:
        """Why arming a disarmed ``ap`` is refused now (a Result from ``ap._refuse``), or
        None to arm."""

    @abstractmethod
    def disarm_refusal(self, ap: Autopilot) -> Result:
        """The refusal of a non-forced disarm in the air."""

    @abstractmethod
    def on_disarm(self, ap: Autopilot, now_s: float) -> None:
        """Called after ``ap`` disarmed (mode changes a disarm implies)."""

    @abstractmethod
    def takeoff(self, ap: Autopilot, now_s: float, param7: float) -> Result:
        """MAV_CMD_NAV_TAKEOFF with its param7 (altitude; meaning per flavour)."""

    @abstractmethod
    def set_mode(self, ap: Autopilot, now_s: float, custom_main: int, custom_sub: int) -> Result:
        """Switch to the custom mode (main, sub); the base_mode custom flag is already checked."""

    @abstractmethod
    def reposition(self, ap: Autopilot, now_s: float, target_ned_m: np.ndarray) -> Result:
        """MAV_CMD_DO_REPOSITION of a flying ``ap`` to ``target_ned_m`` (local NED, m)."""

    @abstractmethod
    def accept_setpoint(self, ap: Autopilot, now_s: float, frame: int, type_mask: int,
                        pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, yaw: float,
                        yaw_rate: float) -> Result:
        """Take (or drop) a decoded SET_POSITION_TARGET_LOCAL_NED: NaN = not given, in the
        message's ``frame``; on acceptance set ``ap.setpoint`` and count it."""

    @abstractmethod
    def enter_mode(self, ap: Autopilot, mode: str, now_s: float) -> None:
        """Set up a flavour-specific ``mode`` (not a holding mode, LAND or RTL) on entry,
        also when re-entered (arming in it)."""

    @abstractmethod
    def mode_output(self, ap: Autopilot, now_s: float, dt_s: float) -> Output | None:
        """The command of an armed ``ap`` in a flavour-specific mode (PX4 OFFBOARD/TAKEOFF,
        ArduPilot GUIDED, including their failsafes), None for the shared modes."""

    def link_failsafe(self, ap: Autopilot, now_s: float) -> None:
        """Ground-station / companion link failsafe of an armed ``ap`` (default: none; PX4's
        offboard loss is part of OFFBOARD in :meth:`mode_output`)."""
        return None

    @abstractmethod
    def auto_disarm(self, ap: Autopilot, now_s: float) -> None:
        """Auto-disarm policy of an armed ``ap`` that has been landed since
        ``ap.landed_since_s``."""

