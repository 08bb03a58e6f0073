"""One class per emulated autopilot flavour, and the registry that names them.

``flavour_for("px4")`` / ``flavour_for("ardupilot")`` (the names the CLI's ``--autopilot`` and
the mission's ``[vehicle] autopilot`` use) return the :class:`Flavour` whose frozen
:class:`Profile` (dialect, MAV_AUTOPILOT id, stream rates, capabilities, mode tables, parameter
defaults and encoding, warm-up timing) and behaviour methods (set-mode decoding, setpoint
acceptance, take-off, arming, landing and auto-disarm, failsafes) the shared mode machine
(:mod:`sim_bridge.autopilot`) and the endpoint (:mod:`sim_bridge.endpoint`) delegate to.
A third flavour is a subclass of :class:`Flavour` passed to :func:`register`.
"""

from __future__ import annotations

from sim_bridge.flavours.ardupilot import ArduPilotFlavour
from sim_bridge.flavours.base import Flavour, LoopLimits, Profile
from sim_bridge.flavours.px4 import Px4Flavour

__all__ = ["ArduPilotFlavour", "Flavour", "LoopLimits", "Profile", "Px4Flavour", "flavour_for",
           "flavour_names", "register"]

_REGISTRY: dict[str, type[Flavour]] = {}


def register(cls: type[Flavour]) -> type[Flavour]:
    """Register the flavour class ``cls`` under ``cls.name`` (usable as a class decorator).

    ValueError if the name is taken by another class or differs from ``cls.profile.name``."""
    name = cls.name
    if name != cls.profile.name:
        raise ValueError(f"flavour {cls.__name__}: name {name!r} != profile name "
                         f"{cls.profile.name!r}")
    other = _REGISTRY.get(name)
    if other is not None and other is not cls:
        raise ValueError(f"autopilot flavour {name!r} is already registered ({other.__name__})")
    _REGISTRY[name] = cls
    return cls


def flavour_names() -> tuple[str, ...]:
    """The registered flavour names, in registration order."""
    return tuple(_REGISTRY)


def flavour_for(name: str | Flavour) -> Flavour:
    """The :class:`Flavour` called ``name`` (a Flavour is returned as it is).

    ValueError naming the known flavours on an unknown name."""
    if isinstance(name, Flavour):
        return name
    cls = _REGISTRY.get(name)
    if cls is None:
        raise ValueError(f"unknown autopilot flavour {name!r}; use "
                         + " or ".join(_REGISTRY))
    return cls()


register(Px4Flavour)
register(ArduPilotFlavour)
