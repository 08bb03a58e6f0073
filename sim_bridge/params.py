"""Parameter table of an emulated vehicle (PX4 or ArduCopter names and defaults).

A small, real subset of each autopilot's parameters: the ones the emulator's autopilot reads
(takeoff altitude, failsafe timeouts, speed and acceleration limits, controller gains) and the
identity ones clients look at. Values are kept as Python floats/ints; the MAVLink wire
encoding (PX4 sends int32 parameters byte-wise inside the float field, ArduPilot casts them)
is done here too so the endpoint stays thin.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

PARAM_TYPE_INT32 = 6  # MAV_PARAM_TYPE_INT32
PARAM_TYPE_REAL32 = 9  # MAV_PARAM_TYPE_REAL32


@dataclass
class Param:
    """One parameter: name (<= 16 chars), MAV_PARAM_TYPE, value, and optional bounds."""

    name: str
    ptype: int
    value: float
    minimum: float = -math.inf
    maximum: float = math.inf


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
        # set from the vehicle's home by ParamTable.set_home
        Param("SIH_LOC_LAT0", f, 47.397742, -90.0, 90.0),
        Param("SIH_LOC_LON0", f, 8.545594, -180.0, 180.0),
    ]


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
    ]


class ParamTable:
    """Ordered parameter table; ``get``/``set`` by name, wire encoding for PARAM_VALUE."""

    def __init__(self, params: list[Param], bytewise_ints: bool) -> None:
        self._params: dict[str, Param] = {p.name: p for p in params}
        self._order = [p.name for p in params]
        self.bytewise_ints = bytewise_ints

    @classmethod
    def for_autopilot(cls, autopilot: str, sysid: int) -> ParamTable:
        """Default table of ``autopilot`` ("px4" | "ardupilot") for system id ``sysid``."""
        if autopilot == "ardupilot":
            return cls(_ardupilot_defaults(sysid), bytewise_ints=False)
        return cls(_px4_defaults(sysid), bytewise_ints=True)

    def __len__(self) -> int:
        return len(self._order)

    def __contains__(self, name: str) -> bool:
        return name in self._params

    def names(self) -> list[str]:
        """Parameter names in table order (the PARAM_VALUE param_index order)."""
        return list(self._order)

    def index(self, name: str) -> int:
        """0-based index of ``name`` (KeyError if absent)."""
        return self._order.index(name)

    def by_index(self, idx: int) -> Param | None:
        """Parameter at ``idx`` or None when out of range."""
        if 0 <= idx < len(self._order):
            return self._params[self._order[idx]]
        return None

    def param(self, name: str) -> Param | None:
        """The Param named ``name`` or None."""
        return self._params.get(name)

    def get(self, name: str) -> float:
        """Current value of ``name`` as a float (KeyError if absent)."""
        return float(self._params[name].value)

    def set(self, name: str, value: float) -> bool:
        """Set ``name`` to ``value`` (ints rounded); False if unknown, NaN or out of range."""
        p = self._params.get(name)
        if p is None or not math.isfinite(value):
            return False
        if not (p.minimum <= value <= p.maximum):
            return False
        p.value = int(round(value)) if p.ptype == PARAM_TYPE_INT32 else float(value)
        return True

    def wire_value(self, p: Param) -> float:
        """The float to put in PARAM_VALUE.param_value for ``p``.

        PX4 (PARAM_ENCODE_BYTEWISE) puts an int32's raw bytes into the float field; ArduPilot
        sends the int cast to float.
        """
        if p.ptype == PARAM_TYPE_INT32 and self.bytewise_ints:
            return struct.unpack("<f", struct.pack("<i", int(p.value)))[0]
        return float(p.value)

    def decode_set(self, p: Param, wire: float) -> float:
        """Decode PARAM_SET.param_value for ``p`` (byte-wise int32 or a plain cast).

        A byte-wise small int is a denormal float that is never integral, so an integral float
        is taken as a cast value (what pymavlink/MAVProxy send), anything else byte-wise.
        """
        if p.ptype != PARAM_TYPE_INT32:
            return float(wire)
        if math.isfinite(wire) and wire == int(wire):
            return float(int(wire))
        return float(struct.unpack("<i", struct.pack("<f", wire))[0])
