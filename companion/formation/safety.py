"""Decentralised braking-distance safety filter for the formation command (numpy, ENU m, s).

Why: under an acceleration limit the paper's clearance guarantee (E14) is void. Keeping the
repulsion first (:func:`companion.formation.law.saturate`) is necessary but not enough: near
contact the repulsion alone, held at the limit, cannot stop a pair that closes too fast
(RECONSTRUCTION 5.4: from the B- start with rho = 1 at 4 m/s^2 both plain clipping and priority
saturation let a pair touch). This layer is OURS, not the paper's.

The law, per agent i and every other agent j it senses (a control-barrier-function condition
on a braking distance):

- x = q_j - q_i, r = |x|, n = x / r (unit vector from i towards j), w = p_j - p_i;
- closing speed v = -n . w (m/s, > 0 when approaching), gap g = r - c_ij - margin (m);
- a_b = brake_fraction * max_accel: the deceleration agent i can guarantee ALONE;
- barrier h = g - max(v, 0)^2 / (2 a_b) (m): h >= 0 means that i, braking at a_b while j
  does not accelerate towards it, stops before r = c_ij + margin;
- keep h' >= -gamma h. For v > 0, with v' = n . a_i - n . a_j (the tangential term
  -|w_perp|^2 / r only helps and is ignored, conservatively), this is
  v' <= B = a_b (gamma h / v - 1). Agent i imposes n . a_i <= b = min(B, B / 2) (half the
  allowance when B > 0, the full braking when B <= 0), so that two agents both running the
  filter satisfy the pair's condition together, and one agent alone satisfies it if the
  other does not accelerate towards it (n . a_j >= 0). b is floored at -max_accel (full
  braking is the most one agent can do). No constraint for v <= 0 (separating).

The command is then the point closest to the nominal command ``u`` that satisfies every pair's
n . a <= b and |a| <= max_accel (Dykstra's alternating projections, a fixed bounded number of
rounds, ending with the projection on the ball, so the limit always holds). If ``u`` already
satisfies everything (the usual case far from contact) it is returned UNCHANGED, so the
paper's behaviour is reproduced wherever no limit binds. If the constraints conflict (an agent
squeezed between several fast neighbours) the result is the best compromise the rounds reach,
always finite and within the limit.

Inputs it needs beyond the paper's law: the neighbours' velocities (the law itself uses only
relative positions and own velocity). The companion has them in the Zenoh state messages
(``AgentState.vel_enu_mps``); an unknown neighbour velocity (NaN) is taken as zero, i.e. the
closing speed from the agent's own motion only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .law import SEPARATION_AXIS

_TINY = 1e-12


@dataclass(frozen=True)
class SafetyParams:
    """Constants of the safety filter (see the module docstring).

    margin_m: clearance kept beyond c_ij (m); keep it above the mission's emergency
    ``collision_margin_m`` so the filter acts before the failsafe does.
    brake_fraction: a_brake = brake_fraction * max_accel (the rest of the budget is left to the
    formation law and to the other pairs); in (0, 1].
    gamma_per_s: CBF rate (1/s): how fast h may decay towards 0; gamma * control period << 1.
    rounds: Dykstra rounds (bound on the work per call); tolerance_mps2: early-exit change.
    """

    margin_m: float = 0.1
    brake_fraction: float = 0.5
    gamma_per_s: float = 5.0
    rounds: int = 40
    tolerance_mps2: float = 1e-9

    def __post_init__(self) -> None:
        if not 0.0 < self.brake_fraction <= 1.0:
            raise ValueError(f"brake_fraction {self.brake_fraction}: use a value in (0, 1]")
        if self.margin_m < 0.0 or self.gamma_per_s <= 0.0 or self.rounds < 1:
            raise ValueError("margin_m >= 0, gamma_per_s > 0 and rounds >= 1 are required")


DEFAULT_SAFETY = SafetyParams()


def pair_constraints(
    rel_pos_m: np.ndarray,
    rel_vel_mps: np.ndarray,
    collision_distance_m: np.ndarray,
    max_accel_mps2: float,
    params: SafetyParams = DEFAULT_SAFETY,
    coincident_sign: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Half-space constraints n . a <= b on one agent's acceleration, one per other agent.

    ``rel_pos_m`` (..., K, 3): q_j - q_i (ENU m); ``rel_vel_mps`` (..., K, 3): p_j - p_i (ENU
    m/s); ``collision_distance_m`` (..., K) c_ij (m). Rows with a non-finite position or c give
    no constraint (b = +inf); a non-finite relative velocity row must be resolved by the caller.
    ``coincident_sign`` (..., K): +1/-1, direction n = sign * SEPARATION_AXIS for r < 1e-12 m
    (default +1), as the law separates coincident agents. Returns (n (..., K, 3) unit vectors
    from i towards j, b (..., K) in m/s^2, +inf where inactive).
    """
    x = np.asarray(rel_pos_m, float)
    w = np.asarray(rel_vel_mps, float)
    c = np.asarray(collision_distance_m, float)
    amax = float(max_accel_mps2)
    ok = np.isfinite(x).all(axis=-1) & np.isfinite(c) & np.isfinite(w).all(axis=-1)
    x = np.where(ok[..., None], x, 0.0)
    w = np.where(ok[..., None], w, 0.0)
    r = np.sqrt(np.einsum("...k,...k->...", x, x))
    sign = np.ones_like(r) if coincident_sign is None else np.broadcast_to(coincident_sign, r.shape)
    safe_r = np.where(r > _TINY, r, 1.0)
    n = np.where((r > _TINY)[..., None], x / safe_r[..., None], sign[..., None] * SEPARATION_AXIS)
    v = -np.einsum("...k,...k->...", n, w)
    a_b = params.brake_fraction * amax
    g = r - np.where(ok, c, 0.0) - params.margin_m
    vp = np.maximum(v, 0.0)
    h = g - vp * vp / (2.0 * a_b)
    closing = ok & (v > 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        big_b = a_b * (params.gamma_per_s * h / np.where(closing, v, 1.0) - 1.0)
    b = np.minimum(big_b, 0.5 * big_b)
    b = np.maximum(b, -amax)
    b = np.where(closing & np.isfinite(b), b, np.inf)
    return n, b


def filter_command(
    u_mps2: np.ndarray,
    normals: np.ndarray,
    bounds_mps2: np.ndarray,
    max_accel_mps2: float,
    params: SafetyParams = DEFAULT_SAFETY,
) -> np.ndarray:
    """Closest point to ``u`` (..., 3) with normals[k] . a <= bounds[k] for every k and
    |a| <= max_accel (ENU m/s^2). ``normals`` (..., K, 3) unit, ``bounds`` (..., K) (+inf =
    inactive). Rows of ``u`` that satisfy everything are returned unchanged; a non-finite
    ``u`` row is treated as 0. Always finite, always within the limit."""
    u = np.array(u_mps2, dtype=float)
    u = np.where(np.isfinite(u).all(axis=-1, keepdims=True), u, 0.0)
    nrm = np.asarray(normals, float)
    bnd = np.asarray(bounds_mps2, float)
    amax = float(max_accel_mps2)
    lead = u.shape[:-1]
    nrm = np.broadcast_to(nrm, lead + nrm.shape[-2:]).reshape(-1, nrm.shape[-2], 3)
    bnd = np.broadcast_to(bnd, lead + bnd.shape[-1:]).reshape(-1, bnd.shape[-1])
    flat = u.reshape(-1, 3)
    slack = np.einsum("mkc,mc->mk", nrm, flat) - bnd
    norm2 = np.einsum("mc,mc->m", flat, flat)
    bad = (slack > 1e-12).any(axis=-1) | (norm2 > amax * amax)
    if not bad.any():
        return u
    idx = np.flatnonzero(bad)
    n_b, b_b = nrm[idx], bnd[idx]
    x = flat[idx].copy()
    k_sets = n_b.shape[1]
    y = np.zeros((len(idx), k_sets + 1, 3))  # Dykstra increments (half-spaces, then ball)
    for _ in range(params.rounds):
        x_prev = x
        for k in range(k_sets):
            z = x + y[:, k]
            over = np.einsum("mc,mc->m", n_b[:, k], z) - b_b[:, k]
            x = z - np.maximum(over, 0.0)[:, None] * n_b[:, k]
            y[:, k] = z - x
        z = x + y[:, k_sets]
        nz = np.sqrt(np.einsum("mc,mc->m", z, z))
        x = z * np.minimum(1.0, amax / np.where(nz > 0, nz, 1.0))[:, None]
        y[:, k_sets] = z - x
        if np.abs(x - x_prev).max() <= params.tolerance_mps2:
            break
    # the ball projection came last: |x| <= amax holds; guard the rounding
    nx = np.sqrt(np.einsum("mc,mc->m", x, x))
    x = x * np.minimum(1.0, amax / np.where(nx > 0, nx, 1.0))[:, None]
    flat = flat.copy()
    flat[idx] = x
    return flat.reshape(u.shape)


def safe_command(
    u_mps2: np.ndarray,
    i: int,
    rel_pos_m: np.ndarray,
    own_vel_mps: np.ndarray,
    nbr_vel_mps: np.ndarray,
    collision_distance_m: np.ndarray,
    max_accel_mps2: float,
    params: SafetyParams = DEFAULT_SAFETY,
) -> np.ndarray:
    """What agent index ``i`` sends: its command ``u`` (3,) ENU m/s^2 after the safety filter.

    ``rel_pos_m`` (N, 3): row j = q_j - q_i (ENU m), NaN = unknown (no constraint), row i
    ignored; ``own_vel_mps`` (3,) ENU m/s; ``nbr_vel_mps`` (N, 3): each agent's ENU velocity
    (m/s) as last received, NaN = unknown (taken as 0); ``collision_distance_m`` (N,) c_ij.
    Returns (3,) with |result| <= max_accel_mps2; equal to ``u`` when no constraint binds.
    """
    if _inactive(u_mps2, i, rel_pos_m, own_vel_mps, nbr_vel_mps, collision_distance_m,
                 max_accel_mps2, params):
        return np.array(u_mps2, dtype=float)
    rel = np.array(rel_pos_m, dtype=float)
    n_ag = len(rel)
    rel[i] = np.nan
    vj = np.nan_to_num(np.asarray(nbr_vel_mps, float), nan=0.0, posinf=0.0, neginf=0.0)
    vi = np.nan_to_num(np.asarray(own_vel_mps, float), nan=0.0, posinf=0.0, neginf=0.0)
    sign = np.where(np.arange(n_ag) > i, 1.0, -1.0)
    n, b = pair_constraints(
        rel, vj - vi, np.asarray(collision_distance_m, float), max_accel_mps2, params, sign
    )
    return filter_command(u_mps2, n, b, max_accel_mps2, params)


def _fin(x: float) -> float:
    return x if math.isfinite(x) else 0.0


def _inactive(u, i, rel_pos_m, own_vel_mps, nbr_vel_mps, c_row, amax, params) -> bool:
    """Scalar fast path of :func:`safe_command`: True if ``u`` is finite, within the limit and
    satisfies every pair's constraint (the same test as :func:`filter_command`)."""
    ux, uy, uz = (float(v) for v in u)
    amax = float(amax)
    if not (math.isfinite(ux) and math.isfinite(uy) and math.isfinite(uz)):
        return False
    if ux * ux + uy * uy + uz * uz > amax * amax:
        return False
    a_b = params.brake_fraction * amax
    vi = [_fin(float(v)) for v in own_vel_mps]
    for j, (x, vj, c) in enumerate(zip(np.asarray(rel_pos_m, float).tolist(),
                                       np.asarray(nbr_vel_mps, float).tolist(),
                                       np.asarray(c_row, float).tolist(), strict=True)):
        if j == i or not (math.isfinite(x[0]) and math.isfinite(x[1]) and math.isfinite(x[2])):
            continue
        if not math.isfinite(c):
            continue
        r = math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
        if r <= _TINY:
            return False  # coincident: let the vectorised path decide
        n = (x[0] / r, x[1] / r, x[2] / r)
        w = [_fin(vj[k]) - vi[k] for k in range(3)]
        v = -(n[0] * w[0] + n[1] * w[1] + n[2] * w[2])
        if not v > 0.0:
            continue
        h = r - c - params.margin_m - v * v / (2.0 * a_b)
        big_b = a_b * (params.gamma_per_s * h / v - 1.0)
        b = max(min(big_b, 0.5 * big_b), -amax)
        if n[0] * ux + n[1] * uy + n[2] * uz - b > 1e-12:
            return False
    return True


def safe_commands(
    q_m: np.ndarray,
    p_mps: np.ndarray,
    u_mps2: np.ndarray,
    collision_distance_m: np.ndarray,
    max_accel_mps2: float,
    params: SafetyParams = DEFAULT_SAFETY,
) -> np.ndarray:
    """Vectorised :func:`safe_command` for every agent with exact states: ``q_m``, ``p_mps``,
    ``u_mps2`` (..., N, 3) ENU m, m/s, m/s^2 (leading axes = runs); ``collision_distance_m``
    (N, N) c_ij. Returns the filtered commands (..., N, 3)."""
    q = np.asarray(q_m, float)
    p = np.asarray(p_mps, float)
    n_ag = q.shape[-2]
    x = q[..., None, :, :] - q[..., :, None, :]  # [..., i, j] = q_j - q_i
    w = p[..., None, :, :] - p[..., :, None, :]
    c = np.array(collision_distance_m, float)
    c[np.eye(n_ag, dtype=bool)] = np.nan  # no constraint on itself
    sign = np.where(np.arange(n_ag)[None, :] > np.arange(n_ag)[:, None], 1.0, -1.0)
    n, b = pair_constraints(x, w, c, max_accel_mps2, params, sign)
    return filter_command(u_mps2, n, b, max_accel_mps2, params)
