"""From a mission to the flown command: gains, schedule and parameters (pure, no I/O).

``companion run`` and ``companion simulate --model flight`` both call :func:`flight_setup`,
so they fly the same gains. The schedule is computed for the vehicle response the mission
names (``[vehicle] response`` and ``autopilot``: the emulator's model of that autopilot, the
one definition in :mod:`flightmodel.response`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from companion.control.command import FlightParams, formation_scale, normalised_gains
from companion.control.stability import (
    LoopModel,
    Stability,
    damping_matrix,
    loop_stability,
    scaled_gains,
    schedule,
    stiffness_matrix,
)
from companion.formation.safety import DEFAULT_SAFETY, SafetyParams, reaction_time_s
from companion.formation.spec import FormationSpec, Gains
from flightmodel.response import ResponseParams, response_params

#: the emulator's attitude-tracking lag 2 zeta / omega_n (omega_n = 15 rad/s, zeta = 1), s
ATTITUDE_LAG_S = 2.0 / 15.0
#: neighbour delay assumed by the schedule: one control period plus transport, s
TRANSPORT_DELAY_S = 0.005
#: in GOTO_START / READY the clearance covers this many sigma (start_safety_margin_m)
START_MARGIN_SIGMAS = 3.0
#: the safety filter's clearance beyond c_ij covers this many sigma of the relative error of
#: two vehicles' estimates (flightmodel.estimate.relative_position_sigma_m)
ESTIMATE_MARGIN_SIGMAS = 2.0


@dataclass(frozen=True)
class FlightSetup:
    """What the flown command needs, derived from the mission."""

    params: FlightParams
    gains: Gains  # the law's gains as flown (normalised, lead, scheduled)
    scale: float  # s = L / 2 m
    kappa: float  # the schedule's factor on k_a, k_r, k_v
    stability: Stability | None  # the worst mode with the flown gains (None: no target shape)
    anchor_m: np.ndarray  # (3,) ENU anchor point c*
    response: ResponseParams  # the vehicle response the schedule assumed
    loop: LoopModel
    safety: SafetyParams  # the braking-distance filter's constants for this vehicle
    start_safety: SafetyParams  # the same in GOTO_START / READY: the transit clearance


def relative_position_sigma_m(mission: Any, response: str | None = None,
                              autopilot: str | None = None) -> float:
    """1-sigma error (m) of the relative position of two vehicles as their estimates give it:
    sqrt 2 x the worst horizontal position std of the mission's ``[vehicle] estimate`` model
    (:func:`flightmodel.estimate.expected_figures`); 0 for a perfect estimate."""
    from flightmodel.estimate import estimate_params
    from flightmodel.estimate import relative_position_sigma_m as sigma_of

    v = mission.vehicle
    return sigma_of(estimate_params(v.estimate, autopilot or v.autopilot, response or v.response))


def safety_margin_m(mission: Any, response: str | None = None,
                    autopilot: str | None = None) -> float:
    """Clearance (m) the safety filter keeps beyond c_ij: above the emergency margin (the filter
    acts first: 2 x ``collision_margin_m``, at least 0.1 m) and above
    :data:`ESTIMATE_MARGIN_SIGMAS` x the relative error of two vehicles' estimates (the filter
    sees estimates; the truth may be that much closer)."""
    sigma = relative_position_sigma_m(mission, response, autopilot)
    return max(DEFAULT_SAFETY.margin_m, 2.0 * float(mission.limits.collision_margin_m),
               ESTIMATE_MARGIN_SIGMAS * sigma)


def start_safety_margin_m(mission: Any, margin_m: float, response: str | None = None,
                          autopilot: str | None = None) -> float:
    """Clearance (m) the safety filter keeps beyond c_ij in GOTO_START and READY (the transit
    to the start points): :data:`START_MARGIN_SIGMAS` x the relative error of two estimates, but
    never less than the formation's ``margin_m`` and never more than the starts allow (the
    smallest start pair's clearance r - c_ij, less 0.2 m, so every start stays reachable).
    In transit no formation needs the agents close, so the filter keeps them wider apart: the
    2-sigma formation clearance let flown transits of 8-10 agents on EKF2-grade estimates
    cross at 0.07-0.2 m of true margin (docs/benchmarks.md)."""
    sigma = relative_position_sigma_m(mission, response, autopilot)
    want = max(float(margin_m), START_MARGIN_SIGMAS * sigma)
    starts = np.array([a.start for a in mission.agents], dtype=float)
    diam = np.array([a.diameter_m for a in mission.agents], dtype=float)
    n = len(starts)
    if n < 2:
        return want
    iu, ju = np.triu_indices(n, 1)
    room = (np.linalg.norm(starts[ju] - starts[iu], axis=-1) - 0.5 * (diam[iu] + diam[ju])).min()
    return max(float(margin_m), min(want, float(room) - 0.2))


def loop_model(mission: Any, response: ResponseParams, k_d: float) -> LoopModel:
    """The linearised-loop model of a mission's vehicle and command path."""
    c = mission.controller
    rate = max(10.0, float(mission.mission.rate_hz))
    return LoopModel(
        k_d=k_d,
        lag_s=response.lag_s,
        drag_per_s=response.drag_per_s,
        delay_s=1.0 / rate + TRANSPORT_DELAY_S,
        rate_hz=rate,
        # the observer's velocity follows with time constant T_v / 2 (command.observe)
        velocity_filter_s=0.5 * float(c.velocity_filter_s) if c.law == "flight" else 1e-4,
        k_i=0.0,
        k_anchor=float(c.k_anchor) if (c.law == "flight" and c.anchor == "centroid") else 0.0,
    )


def flight_setup(mission: Any, response: str | None = None,
                 autopilot: str | None = None) -> FlightSetup:
    """The flown gains and parameters of ``mission`` (a loaded :class:`Mission`), for its
    ``[vehicle]`` response and autopilot unless ``response`` / ``autopilot`` are given."""
    spec: FormationSpec = mission.formation_spec()
    c = mission.controller
    base = mission.gains()
    resp = response_params(response or mission.vehicle.response,
                           autopilot or mission.vehicle.autopilot)
    flight = c.law == "flight"
    s = formation_scale(spec) if (flight and c.normalise) else 1.0
    g = normalised_gains(base, s) if flight else base
    if flight:
        g = replace(g, volume_lead_s=float(c.volume_lead_s))
    lm = loop_model(mission, resp, float(base.k_d))
    st: Stability | None = None
    kappa = 1.0
    if spec.target_enu_m is not None:
        K = stiffness_matrix(spec, g)
        D = damping_matrix(spec, g)
        if flight and c.schedule:
            st = schedule(K, lm, float(c.min_damping), D)
            kappa = st.kappa
        else:
            st = loop_stability(K, lm, 1.0, D)
    g = scaled_gains(g, kappa)
    starts = np.array([a.start for a in mission.agents], dtype=float)
    anchor = (np.asarray(c.anchor_point, dtype=float) if c.anchor_point is not None
              else starts.mean(axis=0))
    params = FlightParams(
        law=c.law,
        k_d=float(base.k_d),
        max_accel_mps2=float(mission.limits.max_accel_mps2),
        velocity_filter_s=float(c.velocity_filter_s),
        position_blend_s=float(c.position_blend_s),
        bias_limit_mps2=float(c.bias_limit_mps2),
        bias_filter_s=float(c.bias_filter_s),
        lag_s=resp.lag_s + ATTITUDE_LAG_S,
        drag_per_s=resp.drag_per_s,
        anchor=c.anchor,
        k_anchor=float(c.k_anchor),
    )
    # safety filter: the clearance of safety_margin_m; the reaction time of this vehicle (lag,
    # attitude, delay and hold, jerk limit) in its braking distance
    safety = SafetyParams(
        margin_m=safety_margin_m(mission, response, autopilot),
        reaction_s=reaction_time_s(params.lag_s, lm.delay_s + 0.5 / lm.rate_hz,
                                   params.max_accel_mps2, resp.jerk_max_hor_mps3),
    )
    start_safety = replace(safety, margin_m=start_safety_margin_m(
        mission, safety.margin_m, response, autopilot))
    return FlightSetup(params=params, gains=g, scale=s, kappa=kappa, stability=st,
                       anchor_m=anchor, response=resp, loop=lm, safety=safety,
                       start_safety=start_safety)
