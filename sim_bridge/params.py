"""Parameter table of an emulated vehicle (PX4 or ArduCopter names and defaults).

A small, real subset of each autopilot's parameters: the ones the emulator's autopilot reads
(takeoff altitude, failsafe timeouts, speed and acceleration limits, controller gains) and the
identity ones clients look at; each flavour (:mod:`sim_bridge.flavours`) holds its defaults
and whether its int32 parameters go byte-wise on the wire. Values are kept as Python
floats/ints; the MAVLink wire encoding (PX4 sends int32 parameters byte-wise inside the float
field, ArduPilot casts them) is done here so the endpoint stays thin.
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


class ParamTable:
    """Ordered parameter table; ``get``/``set`` by name, wire encoding for PARAM_VALUE."""

    def __init__(self, params: list[Param], bytewise_ints: bool) -> None:
        self._params: dict[str, Param] = {p.name: p for p in params}
        self._order = [p.name for p in params]
        self.bytewise_ints = bytewise_ints
        self.version = 0  # incremented by every set(): lets users cache derived values

    @classmethod
    def for_autopilot(cls, autopilot: str, sysid: int) -> ParamTable:
        """Default table of ``autopilot`` ("px4" | "ardupilot") for system id ``sysid``: the
        flavour's defaults and wire encoding (:meth:`sim_bridge.flavours.Flavour.param_table`).
        ValueError on an unknown flavour."""
        from sim_bridge.flavours import flavour_for  # the flavours build on this module

        return flavour_for(autopilot).param_table(sysid)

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
        self.version += 1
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
