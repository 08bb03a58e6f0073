"""The flown formation command: the paper's law made to fly on real autopilots (numpy, ENU).

The paper's law (E12, :func:`companion.formation.law.agent_control`) assumes an exact double
integrator, a perfect state estimate and no acceleration limit. A real vehicle has none of
these (``shared/reference/REAL_SITL.md`` §3: 0 of 4 real-SITL flights converged with it). The
flown command, per agent and control step of ``dt`` seconds, is OURS (the paper is silent):

1. **Size-normalised gains** (:func:`normalised_gains`): the law is evaluated as in the
   paper's own 2 m formation, scaled by s = L / 2 m, where L is the median desired neighbour
   distance. Evaluating E12 in coordinates q / s and scaling the result by s is the same as
   gains k_a s^2, k_r s^2, k_v / s^4 (pseudo-Huber delta s^3), k_d unchanged. Every formation
   then has the paper's time constants; without it the volume term's stiffness grows like L^4
   and the edges' falls like 1 / L^2 (in flight the 3 m bipyramid limit-cycled and the 4 m
   tetrahedron diverged).
2. **Observed velocity**: the damping uses an observer's velocity, not the EKF's raw one. Its
   input is a complementary velocity (:func:`blend_velocity`: the velocity estimate
   high-passed plus the GPS-anchored position estimate's derivative low-passed, which removes
   the slow wander of an EKF's velocity error, the part that moves a formation), and its model
   is the command sent the step before through the response's modelled lag and drag
   (:func:`observe`), so it filters without lagging the commanded motion.
3. **Realisation-bias rejection**: the same observer estimates the steady difference between
   the commanded and the realised acceleration (0.16-0.42 m/s^2 on PX4 SIH: tilt and
   hover-thrust estimate errors), slowly (``bias_filter_s``), and the command subtracts it.
   A PD law without it leaves standing errors of bias / stiffness (over 1 m on PX4).
4. **Anchor of the common mode** (``anchor = "centroid"``): the law is translation-invariant,
   so on a biased vehicle the whole formation drifts (10 m in 60 s on PX4). Every agent adds
   the same a_anchor = -k_anchor (c - c*), c = the centroid of the agents it sees (its own
   estimate and the others' last states), c* = the anchor point (default: the centroid of the
   mission's start points, moving with the mission's motion reference). Equal for every agent
   that sees the same states, so it moves the formation without distorting it.
5. **Priority saturation** to ``max_accel``: repulsion (minus the bias) first, then the
   damping, then the restoring and anchor terms (each level scaled to fit what is left), so
   the command keeps its damping under saturation (no bang-bang limit cycle).
6. **Volume lead and gain schedule** (:mod:`companion.control.setup`): the volume error is
   taken at alpha + ``volume_lead_s`` d(alpha)/dt, which damps the stiff volume mode, and
   k_a, k_r, k_v are scaled by the largest factor that keeps the linearised flown loop's
   worst mode damped (:mod:`companion.control.stability`) on the mission's vehicle response.

The safety filter (:mod:`companion.formation.safety`) runs after this, on every path.

``law = "paper"`` selects the exact E12 with priority saturation (repulsion first) and no
observer, lead, schedule or anchor: the paper's behaviour, kept selectable.

Every function is vectorised over leading axes (runs, agents): the companion calls it with
one agent's (3,) arrays, the flight-model simulator with (runs, N, 3) arrays.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from companion.formation.law import view_control_parts
from companion.formation.spec import FormationSpec, Gains

#: The paper's formation size: the scale at which the default gains were tuned (d = 2 m).
REFERENCE_EDGE_M = 2.0
LAWS = ("flight", "paper")
ANCHORS = ("centroid", "none")


@dataclass(frozen=True)
class FlightParams:
    """Constants of the flown command (see the module docstring). Units: s, 1/s, m/s^2."""

    law: str = "flight"
    k_d: float = 2.0
    """damping on the agent's own (filtered) velocity, 1/s (the mission's k_d)"""
    max_accel_mps2: float = 4.0
    velocity_filter_s: float = 1.0
    """observer time constant 1 / omega_o (s): velocity filter and bias estimate"""
    bias_filter_s: float = 3.0
    """time constant of the bias estimate (s): biases are steady, so slower than the
    velocity filter, which keeps the EKF's velocity noise out of it"""
    bias_limit_mps2: float = 1.0
    """bound on each component of the estimated realisation bias (m/s^2)"""
    position_blend_s: float = 0.6
    """complementary velocity: below 1 / position_blend_s rad/s the velocity comes from the
    position estimate's derivative (GPS-anchored), above it from the velocity estimate, s"""
    lag_s: float = 0.25
    """modelled lag from command to realised acceleration (autopilot + attitude), s"""
    drag_per_s: float = 0.0
    """modelled linear drag of the vehicle response, 1/s"""
    anchor: str = "centroid"
    k_anchor: float = 0.2
    """anchor stiffness, 1/s^2"""

    def __post_init__(self) -> None:
        if self.law not in LAWS:
            raise ValueError(f"law {self.law!r}: use one of {', '.join(LAWS)}")
        if self.anchor not in ANCHORS:
            raise ValueError(f"anchor {self.anchor!r}: use one of {', '.join(ANCHORS)}")

    @property
    def flight(self) -> bool:
        """True for the flown command, False for the paper's exact law."""
        return self.law == "flight"


def formation_scale(spec: FormationSpec) -> float:
    """s = L / 2 m, L = median desired neighbour distance of ``spec`` (m); 1 for the paper."""
    d = np.asarray(spec.distances_m, dtype=float)
    if d.size == 0:
        return 1.0
    return float(np.median(d)) / REFERENCE_EDGE_M


def normalised_gains(gains: Gains, scale: float) -> Gains:
    """The gains that evaluate E12 as in a formation ``scale`` times smaller (see item 1).

    k_a s^2, k_r s^2, k_v / s^4, huber_delta s^3; k_d and the barrier epsilon unchanged.
    """
    s = float(scale)
    return replace(
        gains,
        k_a=gains.k_a * s**2,
        k_r=gains.k_r * s**2,
        k_v=gains.k_v / s**4,
        huber_delta_m3=gains.huber_delta_m3 * s**3,
    )


@dataclass
class CommandState:
    """Memory of the flown command, arrays (..., 3) ENU: observed velocity (m/s), estimated
    realisation bias (m/s^2), modelled realised acceleration (m/s^2), last command sent
    (m/s^2); ``started`` (...) False until the first step."""

    v_filt: np.ndarray
    bias: np.ndarray
    a_model: np.ndarray
    last_u: np.ndarray
    p_hat: np.ndarray
    started: np.ndarray

    @classmethod
    def zeros(cls, shape: tuple[int, ...] = ()) -> CommandState:
        """A fresh state for arrays of leading shape ``shape`` (() for one agent)."""
        z = np.zeros((*shape, 3))
        return cls(z.copy(), z.copy(), z.copy(), z.copy(), z.copy(),
                   np.zeros(shape, dtype=bool))


def blend_velocity(state: CommandState, p_meas_m: np.ndarray, v_meas_mps: np.ndarray,
                   dt_s: float, p: FlightParams) -> np.ndarray:
    """Complementary velocity (ENU m/s): v_c = v_meas + (p_meas - p_hat) / T, p_hat' = v_c,
    T = ``position_blend_s``; i.e. the velocity estimate high-passed plus the position
    estimate's derivative low-passed at 1 / T. An EKF's velocity error wanders slowly while its
    GPS-anchored position error stays bounded, so this removes the slow part of the velocity
    error, the part that moves a formation. Updates ``state.p_hat``."""
    pm = np.asarray(p_meas_m, dtype=float)
    v = np.asarray(v_meas_mps, dtype=float)
    ok = np.isfinite(pm) & np.isfinite(v)
    st = state.started[..., None]
    p_hat = np.where(st & ok, state.p_hat, np.where(ok, pm, 0.0))
    T = max(p.position_blend_s, dt_s)
    vc = np.where(ok, v + (np.where(ok, pm, 0.0) - p_hat) / T, np.nan)
    state.p_hat = np.where(ok, p_hat + dt_s * vc, p_hat)
    return vc


def observe(state: CommandState, v_meas_mps: np.ndarray, dt_s: float, p: FlightParams
            ) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and realisation-bias observer (ENU), updates ``state``; returns (v, bias).

    Model: v' = a_model - drag v + b, a_model' = (u_sent - a_model) / lag (the command sent
    the step before), b' = 0. Observer on the innovation e = v_meas - v_pred:
    v += (2 / T_v) e dt, b += e dt / (T_v T_b), T_v = ``velocity_filter_s``,
    T_b = ``bias_filter_s``: for T_b >> T_v the velocity follows in about T_v / 2 and the bias
    in about 2 T_b (poles near -2 / T_v and -1 / (2 T_b)). b is clamped to
    +-``bias_limit_mps2``. The first call
    (``started`` False) takes the measurement as it is; a non-finite measurement keeps the
    prediction.
    """
    v = np.asarray(v_meas_mps, dtype=float)
    tv = max(p.velocity_filter_s, dt_s)
    tb = max(p.bias_filter_s, dt_s)
    k_lag = dt_s / max(p.lag_s, dt_s)
    state.a_model = state.a_model + k_lag * (state.last_u - state.a_model)
    pred = state.v_filt + dt_s * (state.a_model - p.drag_per_s * state.v_filt + state.bias)
    ok = np.isfinite(v)
    e = np.where(ok, np.where(ok, v, 0.0) - pred, 0.0)
    new_v = pred + min(1.0, 2.0 * dt_s / tv) * e
    new_b = np.clip(state.bias + dt_s / (tv * tb) * e, -p.bias_limit_mps2, p.bias_limit_mps2)
    st = state.started[..., None]
    state.v_filt = np.where(st, new_v, np.where(ok, v, 0.0))
    state.bias = np.where(st, new_b, 0.0)
    return state.v_filt, state.bias


def saturate_levels(levels: tuple[np.ndarray, ...], max_accel_mps2: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Priority saturation of (..., 3) accelerations to |sum| <= max (ENU m/s^2).

    Level k is scaled by the largest s_k in [0, 1] that keeps |a_0 + ... + s_k a_k| <= max,
    given the levels before it (the first level alone is clipped to the limit). Returns the
    sum and the scale of the LAST level (..., ), 1 when nothing was cut.
    """
    amax = float(max_accel_mps2)
    acc = np.zeros(np.shape(levels[0]))
    s = np.ones(np.shape(levels[0])[:-1])
    for x in levels:
        x = np.asarray(x, dtype=float)
        a2 = np.einsum("...k,...k->...", acc, acc)
        x2 = np.einsum("...k,...k->...", x, x)
        ax = np.einsum("...k,...k->...", acc, x)
        disc = np.maximum(ax**2 - x2 * (a2 - amax**2), 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(x2 > 0, (-ax + np.sqrt(disc)) / np.where(x2 > 0, x2, 1.0), 1.0)
        s = np.clip(np.where(a2 >= amax**2, 0.0, s), 0.0, 1.0)
        acc = acc + s[..., None] * x
    n = np.sqrt(np.einsum("...k,...k->...", acc, acc))
    acc = acc * np.minimum(1.0, amax / np.where(n > 0, n, 1.0))[..., None]
    return acc, s


def anchor_accel(centroid_seen_m: np.ndarray, anchor_m: np.ndarray, k_anchor: float
                 ) -> np.ndarray:
    """Common-mode anchor -k_anchor (c - c*) (ENU m/s^2) from the seen centroid c (..., 3)."""
    return -float(k_anchor) * (np.asarray(centroid_seen_m, float) - np.asarray(anchor_m, float))


def observer_step(state: CommandState, p_meas_m: np.ndarray, v_meas_mps: np.ndarray,
                  dt_s: float, p: FlightParams) -> tuple[np.ndarray, np.ndarray]:
    """Run once per control step in flight, whatever the phase: the blended velocity
    (:func:`blend_velocity`) into the observer (:func:`observe`). Returns (velocity ENU m/s,
    realisation bias ENU m/s^2). Then call :func:`sent` with what was sent."""
    v_c = blend_velocity(state, p_meas_m, v_meas_mps, dt_s, p)
    v, bias = observe(state, v_c, dt_s, p)
    state.started = np.ones(state.started.shape, dtype=bool)
    return v, bias


def sent(state: CommandState, u_mps2: np.ndarray) -> None:
    """Record the acceleration actually sent this step (after the safety filter; 0 where
    nothing was sent): the observer's model input for the next step."""
    state.last_u = np.nan_to_num(np.asarray(u_mps2, dtype=float))


def formation_command(
    repulsive: np.ndarray,
    restoring: np.ndarray,
    v_mps: np.ndarray,
    bias_mps2: np.ndarray,
    anchor_mps2: np.ndarray | None,
    p: FlightParams,
    v_ref_mps: np.ndarray | None = None,
) -> np.ndarray:
    """The formation acceleration (..., 3) ENU m/s^2, before the safety filter.

    ``repulsive``: the law's repulsive parts (edge repulsion + non-neighbour repulsion);
    ``restoring``: edge attraction + volume terms (both from the law without damping, with
    the flown gains); ``v_mps``, ``bias_mps2``: from :func:`observer_step` (for
    ``law = "paper"``: the raw velocity estimate and zero); ``anchor_mps2``:
    :func:`anchor_accel` or None; ``v_ref_mps``: the mission's motion reference (the damping
    acts on v - v_ref). ``law = "flight"``: priority levels (repulsion - bias, damping,
    restoring + anchor); ``law = "paper"``: (repulsion, restoring + damping), as
    :func:`companion.formation.law.saturate`.
    """
    rep = np.asarray(repulsive, dtype=float)
    res = np.asarray(restoring, dtype=float)
    vref = 0.0 if v_ref_mps is None else np.asarray(v_ref_mps, dtype=float)
    damping = -p.k_d * (np.nan_to_num(np.asarray(v_mps, dtype=float)) - vref)
    if not p.flight:
        u, _ = saturate_levels((rep, res + damping), p.max_accel_mps2)
        return u
    drive = res + (0.0 if anchor_mps2 is None else np.asarray(anchor_mps2, dtype=float))
    u, _ = saturate_levels((rep - np.asarray(bias_mps2, float), damping, drive),
                           p.max_accel_mps2)
    return u


def view_formation_command(
    spec: FormationSpec,
    gains: Gains,
    p: FlightParams,
    q_own_m: np.ndarray,
    q_seen_m: np.ndarray,
    v_own_mps: np.ndarray,
    v_seen_mps: np.ndarray,
    bias_mps2: np.ndarray,
    anchor_m: np.ndarray,
    *,
    rows: tuple[int, ...] | None = None,
    v_ref_mps: np.ndarray | None = None,
    extra_repulsion_mps2: np.ndarray | None = None,
) -> np.ndarray:
    """The formation command of every agent from ITS OWN view (..., N, 3) ENU m/s^2, before
    the safety filter: the law's parts (:func:`companion.formation.law.view_control_parts`
    with the flown ``gains``), plus ``extra_repulsion_mps2`` (..., N, 3) in the repulsive
    level (e.g. lost agents' last positions), the anchor on the centroid agent i sees (the
    others' ``q_seen_m`` with its own ``q_own_m``; none where it sees a NaN row) towards
    ``anchor_m`` (3,) when ``p.anchor == "centroid"``, then :func:`formation_command`.
    ``q_own_m``, ``q_seen_m``: (..., N, 3) m; ``v_own_mps``, ``v_seen_mps``: m/s, same layout
    (``v_own_mps`` is also the damping's velocity); ``bias_mps2``: from
    :func:`observer_step`; ``rows``: only these agents' rows are meaningful (one companion
    computes its own row). The companion's step and the flight-model simulator call it."""
    rep, res = view_control_parts(spec, gains, q_own_m, q_seen_m, v_own_mps, v_seen_mps,
                                  rows=rows)
    if extra_repulsion_mps2 is not None:
        rep = rep + extra_repulsion_mps2
    anc = None
    if p.flight and p.anchor == "centroid":
        qs = np.asarray(q_seen_m, float)
        seen = (qs.sum(axis=-2, keepdims=True) - qs + np.asarray(q_own_m, float)) / qs.shape[-2]
        anc = anchor_accel(seen, anchor_m, p.k_anchor)
        anc = np.where(np.isfinite(seen).all(axis=-1, keepdims=True), anc, 0.0)
    return formation_command(rep, res, v_own_mps, bias_mps2, anc, p, v_ref_mps)


def reset(state: CommandState, mask: np.ndarray | None = None) -> None:
    """Forget the observer and last command (all, or where ``mask`` (...) is True)."""
    if mask is None:
        for a in (state.v_filt, state.bias, state.a_model, state.last_u, state.p_hat):
            a[...] = 0.0
        state.started[...] = False
        return
    m = np.asarray(mask, dtype=bool)
    for a in (state.v_filt, state.bias, state.a_model, state.last_u, state.p_hat):
        a[m] = 0.0
    state.started[m] = False
