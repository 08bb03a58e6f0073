"""Selectable response of the emulated vehicle to an acceleration command.

The model is defined once, in :mod:`flightmodel.response` (also used by the companion's
flight-model simulator): named responses ``ideal``, ``realistic`` (by flavour), ``px4_sih`` and
``arducopter``, their fitted constants and how they were fitted on the three probes of
REAL_SITL.md §1. This module only builds the per-vehicle object the airframe calls at every
RK4 substep: :class:`IdealResponse` (the command passes unchanged: the paper's results
reproduce bit for bit) or :class:`flightmodel.response.ScalarResponse` (limits, lag, jerk limit
and the vehicle's realisation bias; its drag is added to the airframe's dynamics).

The autopilot's own position/velocity loops (takeoff, hold, land) bypass the shaping and the
bias (``Airframe.step(..., shaped=False)``: real autopilots remove the bias with the integral
action of those loops; drag still acts, being physical); the shaping state then tracks the
command, so switching back is bumpless.
"""

from __future__ import annotations

from typing import Protocol

from flightmodel.response import (
    AUTOPILOTS,
    RESPONSES,
    ResponseParams,
    ScalarResponse,
    draw_bias,
    response_params,
)

__all__ = ["AUTOPILOTS", "RESPONSES", "IdealResponse", "ResponseModel", "make_response",
           "vehicle_bias"]

Vec3 = tuple[float, float, float]


class ResponseModel(Protocol):
    """Shapes the commanded acceleration before the linearization."""

    drag_per_s: float
    """linear drag coefficient [1/s] the airframe adds to its dynamics"""
    bias: Vec3
    """the vehicle's realisation bias [m/s^2 ENU], added to shaped commands"""

    def reset(self) -> None:
        """Forget the internal state (e.g. on the ground, disarmed)."""

    def shape(self, ax: float, ay: float, az: float, h: float) -> Vec3:
        """Acceleration [ENU m/s^2] to feed the linearization for this substep of ``h`` s."""

    def track(self, ax: float, ay: float, az: float) -> None:
        """Set the internal state to a command passed through unshaped (bumpless switch)."""


class IdealResponse:
    """The paper's linearization: the command passes straight through, no drag, no bias."""

    drag_per_s = 0.0
    bias: Vec3 = (0.0, 0.0, 0.0)

    def reset(self) -> None:
        """Nothing to forget."""

    def track(self, ax: float, ay: float, az: float) -> None:
        """Nothing to track."""

    def shape(self, ax: float, ay: float, az: float, h: float) -> Vec3:
        """Return the command unchanged."""
        return ax, ay, az


def vehicle_bias(params: ResponseParams, key: int, seed: int = 0) -> Vec3:
    """The seeded realisation bias of the vehicle with key ``key`` (the emulator instance)
    [m/s^2 ENU]: element ``key`` of :func:`flightmodel.response.draw_bias`."""
    b = draw_bias(params, seed, key)
    return (float(b[0]), float(b[1]), float(b[2]))


def make_response(
    name: str,
    autopilot: str = "px4",
    bias_enu: Vec3 | None = None,
    key: int = 0,
    g_mps2: float = 9.81,
    seed: int = 0,
) -> ResponseModel:
    """The response model called ``name`` (one of :data:`RESPONSES`) for ``autopilot``.

    ``bias_enu``: this vehicle's realisation bias [m/s^2 ENU]; None = the draw for element
    ``key`` of a run seeded ``seed`` (zero for ``ideal`` and ``arducopter``). ValueError on a
    bad name.
    """
    params = response_params(name, autopilot)
    if g_mps2 != params.g_mps2:
        import dataclasses

        params = dataclasses.replace(params, g_mps2=g_mps2)
    if bias_enu is None:
        bias = vehicle_bias(params, key, seed)
    else:
        bias = (float(bias_enu[0]), float(bias_enu[1]), float(bias_enu[2]))
    if params.passthrough and params.drag_per_s == 0.0 and not any(bias):
        return IdealResponse()
    return ScalarResponse(params, bias)  # type: ignore[return-value]
