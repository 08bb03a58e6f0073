"""Which peers an agent receives at the full rate, and which at the low (far) rate (pure numpy).

Why: with every agent subscribed to every other agent's state at the loop rate the mesh carries
N(N-1) deliveries per period. The law of agent i uses only its neighbours, its volume-tuple
partners and the non-neighbours inside their repulsion range R_ij; the safety filter acts only
on a pair that can close within its braking reach. Everything else is received at the far rate
(``[transport] far_rate_hz``, on the key ``agent/<id>/state/slow``, see
:mod:`companion.mesh.mesh`), so an agent of a formation of bounded degree receives
O(k) samples per period whatever N.

The rule (agent i, every other agent j, mission ENU m, s, m/s, m/s^2):

- **always full**: j a neighbour of i or a partner in one of i's volume tuples
  (:meth:`FormationSpec.needed_by`);
- otherwise j is received at the full rate when it *can* come within its range before a
  full-rate sample of it would arrive if i switched now. i's view of j is ``a`` old (the age of
  j's latest sample); i decides once per period ``P`` (its control period) and a switch takes at
  most ``t_switch`` (declare the full-rate subscriber, the next full-rate sample arrives:
  :data:`SWITCH_S`). Over the horizon ``T = a + P + t_switch`` the two agents approach by at
  most (both at their speeds s_i, s_j, then accelerating at ``a_max`` towards each other, a
  relative acceleration of 2 a_max)::

      margin = (s_i + s_j) T + a_max T^2

  and their closing speed grows to at most ``v_w = max(v_c, 0) + 2 a_max T`` (v_c the closing
  speed seen). The range of j is the larger of the law's repulsion range and the safety
  filter's braking reach at that closing speed::

      range = max(R_ij, c_ij + m_s + v_w tau + v_w^2 / (2 a_b))

  (``m_s``, ``tau``, ``a_b``: the filter's margin, reaction time and braking deceleration,
  :class:`companion.formation.safety.SafetyParams`). A far j becomes full-rate when
  ``r_ij - margin <= range`` with its actual age; a full-rate j goes back to the far rate only
  when ``r_ij - margin > range + hysteresis_m`` holds with the age its view will reach on the
  far stream (``a = max(a, far_period_s)``): otherwise the short age of a full-rate view would
  send it back at once and the far period's age bring it in again (flapping).

The acceleration bound, not the speed limit, carries the proof: ``limits.max_accel_mps2`` is
enforced on every command (the safety filter's last projection is on that ball), while
``limits.max_speed_mps`` only limits the go-to-start and hold guidance, not the formation law.
With the speed limit one would write ``margin = 2 v_max T`` (the sketch of the issue); at the
default 3 m/s and T = 0.32 s that is 1.9 m, against 0.36 m + (s_i + s_j) T from the acceleration
bound in a hovering formation. Because ``a`` grows while no sample arrives, an old far view
(a late or lost far-rate sample) makes j full-rate by itself: the rule needs no special case
for a far stream that stops.

A peer whose position is unknown (no sample, or lost) keeps its current rate: the supervisor's
lost-agent rules handle it, and the liveliness token (not the state stream) tells that an agent
is gone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.formation.spec import FormationSpec

#: bound on the time from a switch to the full rate to the first full-rate sample (s): the
#: subscriber declaration over a direct link (one message, ~1 ms on loopback) plus the next
#: full-rate publication (one period at 25-50 Hz), with room for a loaded 2-core machine
#: (tests/test_mesh_tiers.py measures it; 0.01-0.03 s on loopback)
SWITCH_S = 0.1


@dataclass(frozen=True)
class SelectionParams:
    """Constants of the rule (s, m/s^2, m; see the module docstring).

    ``period_s``: how often the rule runs (the control period); ``switch_s``: :data:`SWITCH_S`;
    ``max_accel_mps2``: a_max; ``brake_mps2``: a_b, the safety filter's braking deceleration;
    ``reaction_s``: tau, the filter's reaction time; ``safety_margin_m``: m_s, the filter's
    clearance beyond c_ij; ``hysteresis_m``: the extra distance before going back to the far
    rate; ``far_period_s``: 1 / the far rate (the age a far view reaches between samples)."""

    period_s: float
    max_accel_mps2: float
    brake_mps2: float
    reaction_s: float = 0.0
    safety_margin_m: float = 0.1
    switch_s: float = SWITCH_S
    hysteresis_m: float = 0.3
    far_period_s: float = 0.0

    def __post_init__(self) -> None:
        if not (self.period_s > 0 and self.max_accel_mps2 > 0 and self.brake_mps2 > 0):
            raise ValueError("period_s, max_accel_mps2 and brake_mps2 must be > 0")
        if min(self.reaction_s, self.safety_margin_m, self.switch_s, self.hysteresis_m,
               self.far_period_s) < 0:
            raise ValueError("reaction_s, safety_margin_m, switch_s, hysteresis_m, "
                             "far_period_s must be >= 0")


def always_full(spec: FormationSpec, index: int) -> np.ndarray:
    """(N,) bool: the agents agent index ``index``'s law needs every period (its neighbours and
    volume-tuple partners); its own entry is False."""
    m = np.zeros(spec.n, bool)
    m[spec.needed_by(index)] = True
    m[index] = False
    return m


def full_rate_mask(
    spec: FormationSpec,
    index: int,
    params: SelectionParams,
    own_vel_mps: np.ndarray,
    rel_m: np.ndarray,
    vel_mps: np.ndarray,
    age_s: np.ndarray,
    current: np.ndarray,
) -> np.ndarray:
    """(N,) bool: the agents agent index ``index`` must receive at the full rate now.

    ``own_vel_mps`` (3,): own velocity (ENU m/s); ``rel_m`` (N, 3): q_j - q_i from j's latest
    sample (ENU m, NaN rows: unknown); ``vel_mps`` (N, 3): j's velocity in that sample (NaN:
    taken as 0); ``age_s`` (N,): that sample's age (s; NaN: unknown); ``current`` (N,) bool:
    the rate each agent is received at now (True: full). Rows with an unknown position or age
    keep ``current``; the own row is False."""
    n = spec.n
    x = np.asarray(rel_m, float).reshape(n, 3)
    w = np.nan_to_num(np.asarray(vel_mps, float).reshape(n, 3))
    age = np.asarray(age_s, float).reshape(n)
    cur = np.asarray(current, bool).reshape(n)
    v_own = np.nan_to_num(np.asarray(own_vel_mps, float).reshape(3))
    known = np.isfinite(x).all(axis=1) & np.isfinite(age)
    xs = np.where(known[:, None], x, 0.0)
    r = np.linalg.norm(xs, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        unit = np.where((r > 1e-9)[:, None], xs / np.where(r > 1e-9, r, 1.0)[:, None], 0.0)
    closing = np.maximum(-np.einsum("ij,ij->i", unit, w - v_own), 0.0)
    speeds = np.linalg.norm(v_own) + np.linalg.norm(w, axis=1)
    c = np.asarray(spec.collision_distance_m, float)[index]
    big_r = np.asarray(spec.repulsion_range_m, float)[index]
    amax = params.max_accel_mps2

    def gap(a: np.ndarray) -> np.ndarray:
        t = a + params.period_s + params.switch_s
        margin = speeds * t + amax * t * t
        v_w = closing + 2.0 * amax * t
        reach = c + params.safety_margin_m + v_w * params.reaction_s + v_w * v_w / (
            2.0 * params.brake_mps2)
        return r - margin - np.maximum(big_r, reach)

    a_now = np.maximum(np.where(known, age, 0.0), 0.0)
    near = np.where(cur, gap(np.maximum(a_now, params.far_period_s)) <= params.hysteresis_m,
                    gap(a_now) <= 0.0)
    out = np.where(known, near, cur) | always_full(spec, index)
    out[index] = False
    return out
