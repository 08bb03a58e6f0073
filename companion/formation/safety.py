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
  braking is the most one agent can do).
- **inside the gap** (g < 0; the estimates or a disturbance put the pair closer than
  c_ij + margin) a pair that does not close (v <= 0) must separate: with s = -v its separation
  speed and s* = min(recovery_per_s (-g), recovery_speed_mps) the speed it should have, agent
  i imposes n . a_i <= -(s* - s) / (2 recovery_time_s) while s < s* (its half of the pair's
  s' = (s* - s) / recovery_time_s), floored at -max_accel; no constraint once s >= s*. Without
  this rule a pair inside the gap kept its (noisy) closing speed at about zero and the nominal
  command could walk it further in (flown GOTO_START on EKF2-grade estimates: 0.33 m inside a
  0.66 m gap). No constraint for v <= 0 outside the gap (separating).

The command is then the point closest to the nominal command ``u`` that satisfies every pair's
n . a <= b and |a| <= max_accel (Dykstra's alternating projections, a fixed bounded number of
rounds, ending with the projection on the ball, so the limit always holds). If ``u`` already
satisfies everything (the usual case far from contact) it is returned UNCHANGED, so the
paper's behaviour is reproduced wherever no limit binds. If the constraints conflict (an agent
squeezed between several fast neighbours) the result is the best compromise the rounds reach,
always finite and within the limit.

**Ground and ceiling** (also OURS): the same braking-distance barrier on the agent's own
altitude z (mission ENU m) against a floor ``z_min`` and a ceiling ``z_max`` (the mission's
``limits.geofence_min_alt_m`` / ``geofence_max_alt_m``):

- floor: descent speed v = -z', gap g = z - z_min - alt_margin; ceiling: v = z',
  g = z_max - alt_margin - z;
- a_z = brake_fraction * min(max_accel, VERTICAL_ACCEL_CAP_MPS2): the vertical deceleration the
  agent can guarantee. The cap (0.3 g) is the gravity-side limit: braking a descent needs
  thrust above hover, and a multicopter with a thrust-to-weight ratio of 1.3 or more always
  has 0.3 g of it (PX4's MPC_ACC_UP_MAX default is 4 m/s^2, MPC_ACC_DOWN_MAX 3 m/s^2);
- h = g - max(v, 0)^2 / (2 a_z); for v > 0 keep h' >= -gamma h, i.e. n . a <= B with
  n = (0, 0, -1) (floor) or (0, 0, +1) (ceiling) and B = a_z (gamma h / v - 1), floored at
  -max_accel. The agent alone is responsible (a floor does not brake), so it takes the FULL
  allowance, not half as for a pair;
- inside the margin band (g < 0) and not moving towards the limit (v <= 0):
  n . a <= gamma (-v) (v' <= -gamma v: the speed may decay towards 0 but never turns towards the
  limit), so a command that points at the floor cannot start a descent there.

Priority: pairs and altitude limits are all hard constraints of the same projection. If they
conflict (a pair above pushing an agent down while it is at its floor) the altitude limit
WINS: after the rounds, a result that breaks an altitude constraint is projected exactly onto
that constraint and the ball (always feasible: |B| <= max_accel), and the pair constraint is
met only as far as what is left allows; the other agent of the pair runs the same filter and
brakes by itself (its own half plus the slack). The ground is certain; the pair's partner can act.
Floor and ceiling conflict only if the band is narrower than two margins or a climb is too
fast for the budget from under the floor; then the floor wins (it is enforced last).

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
G_MPS2 = 9.80665
VERTICAL_ACCEL_CAP_MPS2 = 0.3 * G_MPS2  # gravity-side limit of the vertical braking (see above)
_DOWN = np.array([0.0, 0.0, -1.0])
_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class SafetyParams:
    """Constants of the safety filter (see the module docstring).

    margin_m: clearance kept beyond c_ij (m); keep it above the mission's emergency
    ``collision_margin_m`` so the filter acts before the failsafe does.
    brake_fraction: a_brake = brake_fraction * max_accel (the rest of the budget is left to the
    formation law and to the other pairs); in (0, 1].
    gamma_per_s: CBF rate (1/s): how fast h may decay towards 0; gamma * control period << 1.
    rounds: Dykstra rounds (bound on the work per call); tolerance_mps2: early-exit change.
    alt_margin_m: clearance kept above the floor and below the ceiling (m).
    reaction_s: how long the vehicle takes to realise a braking command (s): the autopilot's
    lag, the attitude loop, the neighbour delay, the time its jerk limit needs to reverse the
    acceleration (:func:`reaction_time_s`). The barrier then counts the distance covered
    meanwhile: h = g - v reaction_s - v^2 / (2 a_b), and the bound becomes
    v' <= (gamma h - v) / (reaction_s + v / a_b) (the same as above for reaction_s = 0).
    recovery_per_s (1/s), recovery_speed_mps (m/s), recovery_time_s (s): inside the gap, the
    separation speed s* = min(recovery_per_s (-g), recovery_speed_mps) a pair is driven to,
    with time constant recovery_time_s (module docstring).
    """

    margin_m: float = 0.1
    brake_fraction: float = 0.5
    gamma_per_s: float = 5.0
    rounds: int = 40
    tolerance_mps2: float = 1e-9
    alt_margin_m: float = 0.2
    reaction_s: float = 0.0
    recovery_per_s: float = 1.0
    recovery_speed_mps: float = 0.5
    recovery_time_s: float = 0.5

    def __post_init__(self) -> None:
        if not 0.0 < self.brake_fraction <= 1.0:
            raise ValueError(f"brake_fraction {self.brake_fraction}: use a value in (0, 1]")
        if self.margin_m < 0.0 or self.gamma_per_s <= 0.0 or self.rounds < 1:
            raise ValueError("margin_m >= 0, gamma_per_s > 0 and rounds >= 1 are required")
        if not self.alt_margin_m >= 0.0:
            raise ValueError(f"alt_margin_m {self.alt_margin_m}: use a value >= 0")
        if not 0.0 <= self.reaction_s <= 10.0:
            raise ValueError(f"reaction_s {self.reaction_s}: use a value in [0, 10] s")
        if not (self.recovery_per_s >= 0.0 and self.recovery_speed_mps >= 0.0
                and self.recovery_time_s > 0.0):
            raise ValueError("recovery_per_s >= 0, recovery_speed_mps >= 0 and "
                             "recovery_time_s > 0 are required")


def reaction_time_s(lag_s: float, delay_s: float, max_accel_mps2: float,
                    jerk_mps3: float = math.inf) -> float:
    """The safety filter's ``reaction_s`` for a vehicle that realises a command after a lag
    ``lag_s`` (autopilot + attitude, s) and ``delay_s`` (transport + hold, s), and whose jerk
    limit (m/s^3) needs max_accel / jerk to turn a full acceleration into braking."""
    t = max(0.0, lag_s) + max(0.0, delay_s)
    if math.isfinite(jerk_mps3) and jerk_mps3 > 0.0:
        t += float(max_accel_mps2) / jerk_mps3
    return t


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
    tau = params.reaction_s
    g = r - np.where(ok, c, 0.0) - params.margin_m
    vp = np.maximum(v, 0.0)
    h = g - vp * tau - vp * vp / (2.0 * a_b)
    closing = ok & (v > 0.0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        vc = np.where(closing, v, 1.0)
        big_b = (params.gamma_per_s * h - vc) / (tau + vc / a_b)
    b = np.minimum(big_b, 0.5 * big_b)
    b = np.maximum(b, -amax)
    b = np.where(closing & np.isfinite(b), b, np.inf)
    # inside the gap and not closing: drive the separation speed up to s*
    s_now = -v
    s_star = np.minimum(params.recovery_per_s * np.maximum(-g, 0.0), params.recovery_speed_mps)
    inside = ok & ~closing & (g < 0.0) & (s_now < s_star)
    b_in = np.maximum(-(s_star - s_now) / (2.0 * params.recovery_time_s), -amax)
    b = np.where(inside, b_in, b)
    return n, b


def vertical_brake_mps2(max_accel_mps2: float, params: SafetyParams = DEFAULT_SAFETY) -> float:
    """a_z (m/s^2): the vertical deceleration the altitude barrier counts on (module docstring)."""
    return params.brake_fraction * min(float(max_accel_mps2), VERTICAL_ACCEL_CAP_MPS2)


def altitude_constraints(
    z_m: np.ndarray,
    vz_mps: np.ndarray,
    z_min_m: np.ndarray | float,
    z_max_m: np.ndarray | float,
    max_accel_mps2: float,
    params: SafetyParams = DEFAULT_SAFETY,
) -> tuple[np.ndarray, np.ndarray]:
    """Floor and ceiling as half-spaces n . a <= b on one agent's acceleration (ENU m/s^2).

    ``z_m``, ``vz_mps`` (...): the agent's altitude (ENU z, m) and vertical speed (m/s, + up);
    ``z_min_m``, ``z_max_m`` (broadcastable to ``z_m``): floor and ceiling (m); -inf / +inf (or
    any non-finite value, or a non-finite z) = no constraint. Returns (n (..., 2, 3): (0, 0, -1)
    for the floor, (0, 0, +1) for the ceiling; b (..., 2) m/s^2, +inf where inactive).
    """
    z = np.asarray(z_m, float)
    vz = np.nan_to_num(np.asarray(vz_mps, float), nan=0.0, posinf=0.0, neginf=0.0)
    zlo = np.broadcast_to(np.asarray(z_min_m, float), z.shape)
    zhi = np.broadcast_to(np.asarray(z_max_m, float), z.shape)
    amax = float(max_accel_mps2)
    a_z = vertical_brake_mps2(amax, params)
    bs = []
    for v, gap in ((-vz, z - zlo - params.alt_margin_m), (vz, zhi - params.alt_margin_m - z)):
        ok = np.isfinite(gap)
        vp = np.maximum(v, 0.0)
        h = gap - vp * params.reaction_s - vp * vp / (2.0 * a_z)
        closing = ok & (v > 0.0)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            vc = np.where(closing, v, 1.0)
            big_b = (params.gamma_per_s * h - vc) / (params.reaction_s + vc / a_z)
        b = np.where(closing, np.maximum(big_b, -amax), np.inf)
        # inside the band, not closing: v' <= gamma (-v), so v never turns towards the limit
        band = np.maximum(-v, 0.0) * params.gamma_per_s
        b = np.where(ok & ~closing & (gap < 0.0), band, b)
        bs.append(np.where(np.isfinite(b) | ~ok, b, np.inf))
    b = np.stack(bs, axis=-1)
    n = np.broadcast_to(np.stack([_DOWN, _UP]), z.shape + (2, 3))
    return n, b


def _enforce_hard(
    u: np.ndarray, normals: np.ndarray, bounds: np.ndarray, amax: float
) -> np.ndarray:
    """Exact projection of each row of ``u`` (..., 3) that breaks one of the hard half-spaces
    ``normals`` (..., K, 3) . a <= ``bounds`` (..., K) onto that half-space and the ball
    |a| <= amax (the plane's disc when it binds), the last ones first: if two conflict, the
    first (the floor) wins."""
    x = np.array(u, dtype=float)
    for k in reversed(range(normals.shape[-2])):  # the first one (the floor) last: it wins
        nk = normals[..., k, :]
        bk = bounds[..., k]
        over = np.einsum("...c,...c->...", nk, x) - bk
        bad = over > 1e-12
        if not bad.any():
            continue
        on_plane = x - np.where(bad, over, 0.0)[..., None] * nk
        # clip the in-plane part so that the point stays in the ball
        bk_f = np.where(bad, bk, 0.0)
        t = on_plane - bk_f[..., None] * nk
        tn = np.sqrt(np.einsum("...c,...c->...", t, t))
        room = np.sqrt(np.maximum(amax * amax - bk_f * bk_f, 0.0))
        scale = np.minimum(1.0, room / np.where(tn > 0.0, tn, 1.0))
        proj = bk_f[..., None] * nk + scale[..., None] * t
        x = np.where(bad[..., None], proj, x)
    return x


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
    # a set with bound +inf on every row to project never moves a point (its Dykstra step
    # adds 0): leave those out (the same result, fewer steps; e.g. an agent's own row)
    live = ~np.isposinf(b_b).all(axis=0)
    if not live.all():
        n_b, b_b = n_b[:, live], b_b[:, live]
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
    *,
    z_m: float = math.nan,
    z_min_m: float = -math.inf,
    z_max_m: float = math.inf,
) -> np.ndarray:
    """What agent index ``i`` sends: its command ``u`` (3,) ENU m/s^2 after the safety filter.

    ``rel_pos_m`` (N, 3): row j = q_j - q_i (ENU m), NaN = unknown (no constraint), row i
    ignored; ``own_vel_mps`` (3,) ENU m/s; ``nbr_vel_mps`` (N, 3): each agent's ENU velocity
    (m/s) as last received, NaN = unknown (taken as 0); ``collision_distance_m`` (N,) c_ij.
    ``z_m``: own altitude (ENU z, m; NaN = unknown: no altitude constraint); ``z_min_m`` /
    ``z_max_m``: floor and ceiling (m, +-inf = none), kept with ``params.alt_margin_m``.
    Returns (3,) with |result| <= max_accel_mps2; equal to ``u`` when no constraint binds.
    """
    ba = _alt_bounds(float(z_m), float(own_vel_mps[2]), float(z_min_m), float(z_max_m),
                     float(max_accel_mps2), params)
    if _inactive(u_mps2, i, rel_pos_m, own_vel_mps, nbr_vel_mps, collision_distance_m,
                 max_accel_mps2, params, ba):
        return np.array(u_mps2, dtype=float)
    na = np.stack([_DOWN, _UP])
    ba = np.array(ba)
    rel = np.array(rel_pos_m, dtype=float)
    n_ag = len(rel)
    rel[i] = np.nan
    vj = np.nan_to_num(np.asarray(nbr_vel_mps, float), nan=0.0, posinf=0.0, neginf=0.0)
    vi = np.nan_to_num(np.asarray(own_vel_mps, float), nan=0.0, posinf=0.0, neginf=0.0)
    sign = np.where(np.arange(n_ag) > i, 1.0, -1.0)
    n, b = pair_constraints(
        rel, vj - vi, np.asarray(collision_distance_m, float), max_accel_mps2, params, sign
    )
    out = filter_command(
        u_mps2, np.concatenate([n, na]), np.concatenate([b, ba]), max_accel_mps2, params
    )
    return _enforce_hard(out, na, ba, float(max_accel_mps2))


def _alt_bounds(
    z: float, vz: float, z_min: float, z_max: float, amax: float, params: SafetyParams
) -> tuple[float, float]:
    """Scalar :func:`altitude_constraints` (the same formulas): (b_floor, b_ceiling)."""
    vz = _fin(vz)
    z, z_min, z_max = float(z), float(z_min), float(z_max)
    a_z = vertical_brake_mps2(amax, params)
    out = []
    for v, gap in ((-vz, z - z_min - params.alt_margin_m), (vz, z_max - params.alt_margin_m - z)):
        if not math.isfinite(gap):
            out.append(math.inf)
        elif v > 0.0:
            h = gap - v * params.reaction_s - v * v / (2.0 * a_z)
            out.append(max((params.gamma_per_s * h - v) / (params.reaction_s + v / a_z), -amax))
        elif gap < 0.0:
            out.append(max(-v, 0.0) * params.gamma_per_s)
        else:
            out.append(math.inf)
    return out[0], out[1]


def _fin(x: float) -> float:
    x = float(x)
    return x if math.isfinite(x) else 0.0


def _inactive(u, i, rel_pos_m, own_vel_mps, nbr_vel_mps, c_row, amax, params, alt_b) -> bool:
    """Scalar fast path of :func:`safe_command`: True if ``u`` is finite, within the limit and
    satisfies every pair's and the altitude constraints (the same test as
    :func:`filter_command`); ``alt_b`` (2,): floor and ceiling bounds."""
    ux, uy, uz = (float(v) for v in u)
    amax = float(amax)
    if not (math.isfinite(ux) and math.isfinite(uy) and math.isfinite(uz)):
        return False
    if ux * ux + uy * uy + uz * uz > amax * amax:
        return False
    b_lo, b_hi = (float(v) for v in alt_b)
    if -uz - b_lo > 1e-12 or uz - b_hi > 1e-12:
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
            g = r - c - params.margin_m
            if g < 0.0:
                s_star = min(params.recovery_per_s * -g, params.recovery_speed_mps)
                if -v < s_star:
                    b = max(-(s_star + v) / (2.0 * params.recovery_time_s), -amax)
                    if n[0] * ux + n[1] * uy + n[2] * uz - b > 1e-12:
                        return False
            continue
        tau = params.reaction_s
        h = r - c - params.margin_m - v * tau - v * v / (2.0 * a_b)
        big_b = (params.gamma_per_s * h - v) / (tau + v / a_b)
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
    z_min_m: np.ndarray | float = -math.inf,
    z_max_m: np.ndarray | float = math.inf,
) -> np.ndarray:
    """Vectorised :func:`safe_command` for every agent with exact states: ``q_m``, ``p_mps``,
    ``u_mps2`` (..., N, 3) ENU m, m/s, m/s^2 (leading axes = runs); ``collision_distance_m``
    (N, N) c_ij; ``z_min_m`` / ``z_max_m``: floor and ceiling (m, ENU z), scalars or
    broadcastable to (..., N) (+-inf = none). Returns the filtered commands (..., N, 3)."""
    return safe_commands_view(q_m, q_m, p_mps, p_mps, u_mps2, collision_distance_m,
                              max_accel_mps2, params, z_min_m, z_max_m)


def safe_commands_view(
    q_own_m: np.ndarray,
    q_seen_m: np.ndarray,
    p_own_mps: np.ndarray,
    p_seen_mps: np.ndarray,
    u_mps2: np.ndarray,
    collision_distance_m: np.ndarray,
    max_accel_mps2: float,
    params: SafetyParams = DEFAULT_SAFETY,
    z_min_m: np.ndarray | float = -math.inf,
    z_max_m: np.ndarray | float = math.inf,
) -> np.ndarray:
    """:func:`safe_commands` where every agent i filters with its OWN view: its own state
    ``q_own_m[..., i]``, ``p_own_mps[..., i]`` and the others' as it last received them,
    ``q_seen_m``, ``p_seen_mps`` (all (..., N, 3) ENU m, m/s); this is what each companion's
    :func:`safe_command` does (the flight-model simulator's call)."""
    qo = np.asarray(q_own_m, float)
    qs = np.asarray(q_seen_m, float)
    po = np.asarray(p_own_mps, float)
    ps = np.asarray(p_seen_mps, float)
    n_ag = qo.shape[-2]
    x = qs[..., None, :, :] - qo[..., :, None, :]  # [..., i, j] = q_j (seen) - q_i (own)
    w = ps[..., None, :, :] - po[..., :, None, :]
    eye = np.eye(n_ag, dtype=bool)[..., None]
    x = np.where(eye, 0.0, x)
    w = np.where(eye, 0.0, w)
    c = np.array(collision_distance_m, float)
    c[np.eye(n_ag, dtype=bool)] = np.nan  # no constraint on itself
    sign = np.where(np.arange(n_ag)[None, :] > np.arange(n_ag)[:, None], 1.0, -1.0)
    n, b = pair_constraints(x, w, c, max_accel_mps2, params, sign)
    na, ba = altitude_constraints(qo[..., 2], po[..., 2], z_min_m, z_max_m, max_accel_mps2,
                                  params)
    if not np.isfinite(ba).any():  # no altitude limit binds anywhere: the pairs alone
        return filter_command(u_mps2, n, b, max_accel_mps2, params)
    n_all = np.concatenate([np.broadcast_to(n, b.shape + (3,)), na], axis=-2)
    out = filter_command(u_mps2, n_all, np.concatenate([b, ba], axis=-1), max_accel_mps2, params)
    return _enforce_hard(out, na, ba, float(max_accel_mps2))
