"""Pure guidance helpers of the agent loop (numpy in, numpy out; ENU metres, seconds).

- :func:`point_pd_accel`: speed-limited PD to a point (go to start, hold).
- :func:`with_repulsion`: add a motion acceleration to the repulsive terms, repulsion first.
- :func:`emergency_accel`: repulsion pushed to the acceleration limit, damping in what is left.
- :func:`obstacle_repulsion`: psi-like repulsion from fixed points (lost agents' last positions).
- :func:`min_margin_m`: min over agents of r_ij - c_ij from this agent's view.
- :func:`own_errors`: raw errors of this agent's edges and volume tuples.
- :func:`own_convergence`: this agent's edges and volume tuples within tolerance.
"""

from __future__ import annotations

import math

import numpy as np

POINT_KP = 1.0  # 1/s: desired speed per metre of position error
POINT_KV = 2.5  # 1/s: acceleration per m/s of speed error


def _clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    """Scale (..., 3) vectors longer than ``limit`` down to it; non-finite rows -> 0."""
    v = np.asarray(v, float)
    if v.ndim == 1:
        n = float(np.linalg.norm(v))
        if not math.isfinite(n):
            return np.zeros(3)
        return v * (limit / n) if n > limit else v
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    ok = np.isfinite(n)
    scale = np.where(n > limit, limit / np.where(ok & (n > 0), n, 1.0), 1.0)
    return np.where(ok, v * scale, 0.0)


def point_pd_accel(
    target_enu_m: np.ndarray,
    pos_enu_m: np.ndarray,
    vel_enu_mps: np.ndarray,
    max_speed_mps: float,
    max_accel_mps2: float,
    kp: float = POINT_KP,
    kv: float = POINT_KV,
) -> np.ndarray:
    """Acceleration (ENU m/s^2) that flies to ``target`` at no more than ``max_speed_mps``:
    v_des = clip(kp * (target - pos), max_speed); a = clip(kv * (v_des - vel), max_accel).
    Vectorised over leading axes ((..., 3) arrays)."""
    err = np.asarray(target_enu_m, float) - np.asarray(pos_enu_m, float)
    v_des = _clip_norm(kp * err, max_speed_mps)
    return _clip_norm(kv * (v_des - np.asarray(vel_enu_mps, float)), max_accel_mps2)


def with_repulsion(repulsion: np.ndarray, motion: np.ndarray, max_accel_mps2: float) -> np.ndarray:
    """Priority sum (ENU m/s^2): the repulsion is kept (clipped to the limit only if it alone
    exceeds it); ``motion`` is scaled down to fit in what is left of ``max_accel_mps2``."""
    rep = _clip_norm(np.nan_to_num(np.asarray(repulsion, float)), max_accel_mps2)
    mot = np.nan_to_num(np.asarray(motion, float))
    # largest s in [0, 1] with |rep + s * mot| <= max
    a = float(mot @ mot)
    if a == 0.0:
        return rep
    total = rep + mot
    if float(np.linalg.norm(total)) <= max_accel_mps2:
        return total
    b = 2.0 * float(rep @ mot)
    c = float(rep @ rep) - max_accel_mps2**2
    disc = max(0.0, b * b - 4 * a * c)
    s = (-b + math.sqrt(disc)) / (2 * a)
    return rep + min(1.0, max(0.0, s)) * mot


def emergency_accel(
    repulsion: np.ndarray,
    damping: np.ndarray,
    away_from_closest: np.ndarray | None,
    max_accel_mps2: float,
) -> np.ndarray:
    """Emergency command (ENU m/s^2): the repulsive terms scaled up to ``max_accel_mps2`` (or,
    if they vanish, the unit vector away from the closest agent at max), plus the damping
    in what is left of the limit."""
    rep = np.nan_to_num(np.asarray(repulsion, float))
    n = float(np.linalg.norm(rep))
    if n < 1e-9 and away_from_closest is not None:
        rep = np.asarray(away_from_closest, float)
        n = float(np.linalg.norm(rep))
    push = rep * (max_accel_mps2 / n) if n > 1e-9 else np.zeros(3)
    return with_repulsion(0.999 * push, damping, max_accel_mps2)


def obstacle_repulsion(
    obstacles_rel_m: np.ndarray,
    c_m: np.ndarray,
    range_m: np.ndarray,
    k_r: float,
    epsilon_m: float = 0.01,
) -> np.ndarray:
    """Repulsion (ENU m/s^2) from fixed points at relative positions ``obstacles_rel_m`` (K, 3)
    (obstacle - own), collision distances ``c_m`` (K,), active below ``range_m`` (K,):
    magnitude k_r * (R - r) / ((R - c)(r - c)) along the unit vector away from the point; r is
    floored at c + ``epsilon_m`` (saturated maximal push, never the flipped sign of the log
    barrier below c). Zero at and beyond R."""
    out = np.zeros(3)
    for rel, c, big_r in zip(np.atleast_2d(obstacles_rel_m), c_m, range_m, strict=True):
        r = float(np.linalg.norm(rel))
        if not math.isfinite(r) or r >= big_r or big_r <= c:
            continue
        rr = max(r, c + epsilon_m)
        mag = k_r * (big_r - rr) / ((big_r - c) * (rr - c))
        direction = -rel / r if r > 1e-9 else np.array([0.0, 0.0, 1.0])
        out += mag * direction
    return out


def min_margin_m(rel_pos_m: np.ndarray, c_row_m: np.ndarray, i: int) -> tuple[float, int | None]:
    """(min over j != i with a finite row of |rel_j| - c_ij, argmin index) from agent i's view."""
    best, arg = math.inf, None
    for j, rel in enumerate(rel_pos_m):
        if j == i or not np.all(np.isfinite(rel)):
            continue
        m = float(np.linalg.norm(rel)) - float(c_row_m[j])
        if m < best:
            best, arg = m, j
    return best, arg


def signed_volume(q: np.ndarray) -> float:
    """Signed volume (m^3) of the ordered tuple q (4, 3): (1/6) r_12 . (r_13 x r_14)."""
    return float(np.dot(q[1] - q[0], np.cross(q[2] - q[0], q[3] - q[0])) / 6.0)


def own_errors(
    spec, i: int, rel_pos_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Raw errors of agent i's own edges and volume tuples, from its view ``rel_pos_m`` (N, 3)
    (row j = q_j - q_i, ENU m; NaN = unknown).

    Returns (r - d (E_i,) m, d (E_i,) m, alpha - alpha* (L_i,) m^3, alpha* (L_i,) m^3,
    g (L_i,) m^2 = max_k |d alpha / d q_k|); unknown positions give NaN errors."""
    from companion.convergence import cross3, volume_gradient_m2

    rel = np.array(rel_pos_m, float)
    rel[i] = 0.0
    edges = np.asarray(spec.edges, dtype=int).reshape(-1, 2)
    own = np.flatnonzero((edges == i).any(axis=1))  # agent i's edges, in the spec's order
    d_des = np.asarray(spec.distances_m, float)[own]
    other = edges[own].sum(axis=1) - i  # the other end of each
    d_err = np.sqrt(np.einsum("ek,ek->e", rel[other], rel[other])) - d_des
    tuples = spec.tuples_of(i)
    if len(tuples) == 0:
        return d_err, d_des, np.zeros(0), np.zeros(0), np.zeros(0)
    # every tuple of agent i at once (L, 4, 3): one batched volume and gradient, not L calls
    q = rel[np.asarray(spec.volumes, dtype=int)[tuples]]
    v_des = np.asarray(spec.volumes_m3, float)[tuples]
    r2, r3, r4 = q[:, 1] - q[:, 0], q[:, 2] - q[:, 0], q[:, 3] - q[:, 0]
    v_err = np.einsum("lk,lk->l", r2, cross3(r3, r4)) / 6.0 - v_des
    return d_err, d_des, v_err, v_des, np.asarray(volume_gradient_m2(q), float)


def own_convergence(
    spec,
    i: int,
    rel_pos_m: np.ndarray,
    distance_tol: float,
    volume_tol: float,
    distance_tol_m: float = 0.0,
    volume_tol_m: float = 0.0,
    errors: tuple[np.ndarray, ...] | None = None,
) -> tuple[bool, float, float]:
    """Whether agent i's own edges and volume tuples are within tolerance (one sample).

    Returns (converged, max relative distance error, max relative volume error). The rule is
    :mod:`companion.convergence` on this one sample (no filter, no hysteresis): an edge (i, j)
    is within tolerance if | |r_ij| - d_ij | <= max(distance_tol_m, distance_tol * d_ij); a
    tuple containing i if |alpha - alpha*| <= max(volume_tol_m * g, volume_tol * |alpha*|) and
    sign(alpha) = sign(alpha*). Unknown rows (NaN) make it not converged. (The agent loop
    judges the time-filtered errors with :class:`companion.convergence.ConvergenceTracker`.)
    ``errors``: :func:`own_errors` of the same view if already computed (the step computes it
    once for this and for the tracker)."""
    from companion.convergence import ConvergenceRule, within

    e, d, v, a, g = own_errors(spec, i, rel_pos_m) if errors is None else errors
    if not np.all(np.isfinite(e)):
        return False, math.inf, math.inf
    d_rel = float(np.max(np.abs(e) / d)) if e.size else 0.0
    if not np.all(np.isfinite(v)):
        return False, d_rel, math.inf
    v_rel = float(np.max(np.abs(v) / np.maximum(np.abs(a), 1e-12))) if v.size else 0.0
    rule = ConvergenceRule(distance_tol, volume_tol, distance_tol_m, volume_tol_m, 0.0, 1.0)
    return bool(within(rule, e, d, v, a, g)), d_rel, v_rel
