"""Vectorised double-integrator simulation of many runs at once (E1 + E12), ENU m, s.

State per run: q, p (N, 3). Two integrators (``simulate(integrator=...)``), both with *step
guarding* per run, so no step jumps across the barrier (pitfall 7.1):

"rk4" (fixed step, the integrator of before): classical RK4 at the outer step dt (0.01 s):
1. before a step, a run whose smallest pair margin m = min(r_ij - c_ij) is small is split into
   2^L substeps with h <= 0.2 m / max(v_close, sqrt(2 max(k_a, k_r))) (closing speed, and
   the barrier's local stiffness ~ 2k/m^2 so that h omega <= 0.2), L <= ``max_refine``,
   taken in lock-step rounds (each run with its own h);
   (margins below the barrier epsilon count as epsilon: the guarded force is constant there);
2. after a (sub)step, a run whose margin fell below half its value at the start of that step
   is redone as two half steps, recursively (total depth <= ``max_refine``).
Far from contact this is plain RK4 at dt; near contact it resolves the stiff barrier.
The minimum margin is sampled at every (sub)step end.

"adaptive" (default): Dormand-Prince 5(4) with its own step size per run (error per step <=
atol + rtol |y| on every position and velocity component; a rejected step is redone shorter),
vectorised over runs, the steps ending on the grid k dt:
* a run that the guard above would split (h < dt needed: near contact) takes the fixed-step
  guarded RK4 step of dt instead, with the same substeps and margin-halving rule, so near
  contact it simulates what "rk4" simulates;
* elsewhere the step is also bounded by h <= 0.2 m / v_close (no step closes more than a
  fifth of the smallest gap at the current closing speed), and a step whose end margin fell
  below half the start margin is redone shorter;
* every figure is sampled on the same grid k dt as the fixed-step run: inside a long step the
  positions come from the quintic Hermite interpolant of (q, p, u) at both step ends (exact at
  the ends, error O(h^6)); the convergence test at the last grid sample of each step, and at
  every grid sample of the step where that sample is good but one of the step's two samples has
  an error above half its tolerance; the margin at the step ends, and at every grid sample
  of a step in which some pair turns from closing to opening (a distance minimum inside).
With the default rtol 1e-8, atol 1e-9 the paper batch's report equals the fixed-step one's to
the grid (every convergence time equal in the 1000-run batch) at about a quarter of the cost.

Convergence (as in the mission file defaults): every edge within ``distance_tol`` (1 %) of
d_ij and every volume within ``volume_tol`` (2 %) of |alpha*| with the right sign, and staying
there until the end; the convergence time is the first grid time after which that holds.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from .law import _batch_table, clip_norm, saturate_parts, volume_slope
from .potentials import barrier_distance, repulsion_force_magnitude
from .safety import DEFAULT_SAFETY, SafetyParams, safe_commands
from .spec import FormationSpec, Gains
from .volume import cross

Saturation = Literal["priority", "clip", "safety"]
Integrator = Literal["adaptive", "rk4"]
INTEGRATORS: tuple[str, ...] = ("adaptive", "rk4")


@dataclass(frozen=True)
class Trajectory:
    """Decimated record of one run: sample times (T,), q, p, u (T, N, 3) ENU m, m/s, m/s^2
    (u after saturation), edge distances (T, E) m, volumes (T, L) m^3, min margin (T,) m."""

    run: int
    t_s: np.ndarray
    q_m: np.ndarray
    p_mps: np.ndarray
    u_mps2: np.ndarray
    distances_m: np.ndarray
    volumes_m3: np.ndarray
    min_margin_m: np.ndarray


@dataclass(frozen=True)
class BatchResult:
    """Per-run outcome of :func:`simulate` (arrays of length R)."""

    duration_s: float
    dt_s: float
    converged: np.ndarray  # bool: within tolerance at the end and since convergence_time_s
    convergence_time_s: np.ndarray  # float, NaN if not converged
    wrong_orientation: np.ndarray  # bool: distances within tolerance, some volume sign wrong
    collision: np.ndarray  # bool: some pair at r <= c_ij at some (sub)step
    min_margin_m: np.ndarray  # smallest r_ij - c_ij over all pairs and (sub)steps
    final_max_distance_error_m: np.ndarray  # max_e |r_e - d_e| at the end (m)
    final_max_volume_error_m3: np.ndarray  # max_s |alpha_s - alpha*_s| at the end (m^3)
    final_volume_sign_ok: np.ndarray  # bool: every alpha_s has the sign of alpha*_s
    final_speed_mps: np.ndarray  # max_i |p_i| at the end
    final_q_m: np.ndarray  # (R, N, 3)
    final_p_mps: np.ndarray  # (R, N, 3)
    refined_steps: int  # number of (run, step) pairs that needed barrier-guard substeps
    trajectory: Trajectory | None
    barrier_epsilon_used_m: float = 0.0  # the barrier epsilon actually simulated
    diverged: np.ndarray | None = None  # bool: the state became non-finite (should not happen)
    integrator: str = "rk4"  # "adaptive" (Dormand-Prince 5(4), step per run) or "rk4" (fixed)
    accepted_steps: np.ndarray | None = None  # int per run: integration steps taken
    rejected_steps: np.ndarray | None = None  # int per run: steps redone smaller (adaptive)

    @property
    def runs(self) -> int:
        """Number of runs R."""
        return len(self.converged)

    def summary(self) -> dict[str, float | int | None]:
        """Aggregate figures (counts, medians, extremes), JSON-ready."""
        ct = self.convergence_time_s[self.converged]
        return {
            "runs": self.runs,
            "converged": int(self.converged.sum()),
            "wrong_orientation": int(self.wrong_orientation.sum()),
            "collisions": int(self.collision.sum()),
            "median_convergence_time_s": float(np.median(ct)) if len(ct) else None,
            "p90_convergence_time_s": float(np.percentile(ct, 90)) if len(ct) else None,
            "max_convergence_time_s": float(ct.max()) if len(ct) else None,
            "max_final_distance_error_m": float(self.final_max_distance_error_m.max()),
            "max_final_volume_error_m3": float(self.final_max_volume_error_m3.max()),
            "min_margin_m": float(self.min_margin_m.min()),
            "refined_steps": int(self.refined_steps),
            "diverged": int(self.diverged.sum()) if self.diverged is not None else 0,
            "barrier_epsilon_used_m": self.barrier_epsilon_used_m,
        }


def _pair_tables(spec: FormationSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    pr = spec.pairs
    c = spec.collision_distance_m[pr[:, 0], pr[:, 1]]
    lookup = {(int(a), int(b)): k for k, (a, b) in enumerate(pr)}
    e_pair = np.array([lookup[(int(a), int(b))] for a, b in spec.edges], int)
    return pr[:, 0], pr[:, 1], c, e_pair


def _volumes(spec: FormationSpec, q: np.ndarray) -> np.ndarray:
    if len(spec.volumes) == 0:
        return np.zeros(q.shape[:-2] + (0,))
    qa, qb, qc, qm = (q[..., spec.volumes[:, v], :] for v in range(4))
    return np.einsum("...k,...k->...", qb - qa, cross(qc - qa, qm - qa)) / 6.0


def _scatter_table(B: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Incidence B (N, K) as per-slot gathers: slot j holds, for every agent n, its j-th
    nonzero column (in column order) and value, padded with column 0 and value 0."""
    cols = [np.flatnonzero(B[n]) for n in range(len(B))]
    deg = max((len(c) for c in cols), default=0)
    idx = np.zeros((deg, len(B)), int)
    val = np.zeros((deg, len(B)))
    for n, c in enumerate(cols):
        idx[: len(c), n] = c
        val[: len(c), n] = B[n, c]
    return list(idx), [v[:, None] for v in val]


def _scatter_sum(table: tuple[list[np.ndarray], list[np.ndarray]], F: np.ndarray) -> np.ndarray:
    """(3, N, M): row n = sum_k B[n, k] F[:, k] for F (3, K, M), summed in column order (the
    same floating-point sum as the matmul of :func:`all_control_parts`; entries of B are
    +-1 or 0, so each product is exact and the padding adds exact zeros)."""
    idx, val = table
    out = val[0] * F[:, idx[0]]
    for k, b in zip(idx[1:], val[1:], strict=True):
        out += b * F[:, k]
    return out


def _fast_parts_cm(
    spec: FormationSpec, gains: Gains
) -> Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """:func:`companion.formation.law.all_control_parts` in the coordinate-major layout:
    ``parts(Q, P)`` with Q, P (3, N, M) (coordinate, agent, run) returns (repulsive, other),
    each (3, N, M) m/s^2; contiguous per-run vectors, no stacked small matmuls, and the same
    floating-point operations in the same order as the law, so the same numbers."""
    from .law import _TINY, SEPARATION_AXIS

    t = _batch_table(spec)
    eps = gains.barrier_epsilon_m
    ka, kr, kv, kd = gains.k_a, gains.k_r, gains.k_v, gains.k_d
    ed, ec = np.asarray(t.ed, float)[:, None], np.asarray(t.ec, float)[:, None]
    nR, nc = np.asarray(t.nR, float)[:, None], np.asarray(t.nc, float)[:, None]
    alpha = np.asarray(t.alpha, float)[:, None]
    bd_e = barrier_distance(ec, eps)
    dc_e = ed - ec
    rows_e, rows_n, rows_v = _scatter_table(t.B_e), _scatter_table(t.B_n), _scatter_table(t.B_v)
    ax = SEPARATION_AXIS[:, None, None]
    use_e = len(t.ei) > 0
    use_n = len(t.ni) > 0 and kr != 0.0
    use_v = len(t.tup) > 0 and kv != 0.0
    tv = [t.tup[:, v] for v in range(4)] if use_v else []
    nl = len(t.tup)

    def cr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        out = np.empty_like(a)
        np.subtract(a[1] * b[2], a[2] * b[1], out=out[0])
        np.subtract(a[2] * b[0], a[0] * b[2], out=out[1])
        np.subtract(a[0] * b[1], a[1] * b[0], out=out[2])
        return out

    def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        # the summation order of numpy's einsum "...k,...k->..." over k = 3 (checked bitwise)
        return (a[0] * b[0] + a[2] * b[2]) + a[1] * b[1]

    def units_force(X: np.ndarray, r: np.ndarray, mag: np.ndarray) -> np.ndarray:
        big = r > _TINY
        if big.all():
            U = X / r
        else:
            U = np.where(big, X / np.where(big, r, 1.0), ax)
        U *= mag
        return U

    def parts(Q: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rep = np.zeros(Q.shape)
        oth = -kd * P
        if use_e:
            X = Q[:, t.ej] - Q[:, t.ei]
            r = np.sqrt(dot(X, X))
            # edge_force_magnitude(r, ed, ec, eps), inlined with its constants precomputed
            re = np.maximum(r, bd_e)
            mag = ka * ((re - ed) / (dc_e * (re - ec)))
            F = units_force(X, r, mag)
            neg = mag < 0
            rep += _scatter_sum(rows_e, np.where(neg, F, 0.0))
            oth += _scatter_sum(rows_e, np.where(neg, 0.0, F))
        if use_n:
            X = Q[:, t.nj] - Q[:, t.ni]
            r = np.sqrt(dot(X, X))
            mag = kr * repulsion_force_magnitude(r, nR, nc, eps)
            rep += _scatter_sum(rows_n, units_force(X, r, mag))
        if use_v:
            qa, qb, qc, qm = (Q[:, v] for v in tv)
            rij, rik, rim = qb - qa, qc - qa, qm - qa
            # the four gradients (slots i, j, k, m; volume.volume_gradients) in one cross
            C = cr(
                np.concatenate((rim - rij, rik, rim, rij), axis=1),
                np.concatenate((rik - rij, rim, rij, rik), axis=1),
            )
            a_now = dot(rij, C[:, nl : 2 * nl]) / 6.0  # C[:, slot j] = r_ik x r_im
            w = -kv * volume_slope(a_now - alpha, gains)
            G = np.tile(w, (4, 1)) * (C / 6.0)
            oth += _scatter_sum(rows_v, G)
        return rep, oth

    return parts


def _fast_parts(
    spec: FormationSpec, gains: Gains
) -> Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """:func:`companion.formation.law.all_control_parts` for (M, N, 3) states, computed in a
    coordinate-major (3, N, M) layout by :func:`_fast_parts_cm`; the same numbers."""
    core = _fast_parts_cm(spec, gains)

    def parts(q: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        Q = np.ascontiguousarray(np.asarray(q, float).transpose(2, 1, 0))  # (3, N, M)
        P = np.ascontiguousarray(np.asarray(p, float).transpose(2, 1, 0))
        rep, oth = core(Q, P)
        # back to contiguous (M, N, 3): the callers' einsum sums depend on the memory layout
        return np.ascontiguousarray(rep.transpose(2, 1, 0)), np.ascontiguousarray(
            oth.transpose(2, 1, 0)
        )

    return parts


def simulate(
    spec: FormationSpec,
    gains: Gains,
    q0_m: np.ndarray,
    p0_mps: np.ndarray | None = None,
    duration_s: float = 60.0,
    dt_s: float = 0.01,
    max_accel_mps2: float | None = None,
    saturation: Saturation = "priority",
    distance_tol: float = 0.01,
    volume_tol: float = 0.02,
    record_run: int | None = None,
    record_every: int = 10,
    max_refine: int = 16,
    progress: Callable[[int, int], None] | None = None,
    safety: SafetyParams = DEFAULT_SAFETY,
    integrator: Integrator = "adaptive",
    rtol: float = 1e-8,
    atol: float = 1e-9,
) -> BatchResult:
    """Simulate R runs of the closed loop q' = p, p' = u(q, p) at once (ENU m, s).

    ``q0_m``: (R, N, 3) or (N, 3) initial positions; ``p0_mps`` initial velocities (default 0).
    ``max_accel_mps2``: None = no limit; otherwise each agent's u is limited to that norm by
    ``saturation`` = "priority" (:func:`companion.formation.law.saturate`, repulsion first) or
    "clip" (plain norm clipping of the total, which can cancel the repulsion) or "safety"
    (priority saturation, then the braking-distance filter of
    :mod:`companion.formation.safety` with ``safety`` parameters, every agent using the exact
    states of all others; needs ``max_accel_mps2``). Volume terms
    off: pass ``Gains(k_v=0)``. ``record_run``: index of a run whose trajectory is kept,
    every ``record_every`` steps. ``progress(step, steps)`` is called about 100 times.
    ``gains.barrier_epsilon_m`` below dt * 5 sqrt(2 max(k_a, k_r)) / 2^max_refine (1.1e-6 m
    by default) is raised to that value, the finest barrier the substeps resolve
    (``barrier_epsilon_used_m``). ``integrator``: "adaptive" (default; Dormand-Prince 5(4), a
    step per run, tolerances ``rtol``, ``atol`` in m and m/s, the guarded RK4 near contact) or
    "rk4" (fixed step dt everywhere, as before); see the module docstring. ``dt_s`` is the
    grid on which every figure is sampled (and the fixed step).
    """
    q = np.array(q0_m, dtype=float)
    if q.ndim == 2:
        q = q[None]
    R, N, _ = q.shape
    if N != spec.n:
        raise ValueError(f"q0 has {N} agents, spec has {spec.n}")
    p = np.zeros_like(q) if p0_mps is None else np.broadcast_to(p0_mps, q.shape).astype(float)
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(p))):
        raise ValueError("q0/p0 have non-finite values: give finite ENU metres and m/s")
    if not (np.all(np.isfinite(spec.distances_m)) and np.all(np.isfinite(spec.volumes_m3))):
        raise ValueError("the spec has non-finite distances or volumes")
    if saturation not in ("priority", "clip", "safety"):
        raise ValueError(f"saturation {saturation!r}: use 'priority', 'clip' or 'safety'")
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator {integrator!r}: use one of {INTEGRATORS}")
    if saturation == "safety" and max_accel_mps2 is None:
        raise ValueError("saturation 'safety' needs max_accel_mps2 (a_brake is a fraction of it)")
    c_matrix = spec.collision_distance_m
    pi, pj, pc, e_pair = _pair_tables(spec)
    # The finest substep dt / 2^max_refine can only resolve the barrier down to this margin;
    # a smaller barrier_epsilon_m would make explicit RK4 unstable there, so it is raised.
    resolvable = dt_s * 5.0 * np.sqrt(2.0 * max(gains.k_a, gains.k_r, 1e-12)) / 2.0**max_refine
    eps_used = max(float(gains.barrier_epsilon_m), float(resolvable))
    if eps_used != gains.barrier_epsilon_m:
        gains = replace(gains, barrier_epsilon_m=eps_used)
    d = np.asarray(spec.distances_m)
    a_star = np.asarray(spec.volumes_m3)

    parts = _fast_parts(spec, gains)

    def accel(qq: np.ndarray, pp: np.ndarray) -> np.ndarray:
        rep, oth = parts(qq, pp)
        if max_accel_mps2 is None:
            return rep + oth
        if saturation == "priority":
            return saturate_parts(rep, oth, max_accel_mps2)
        if saturation == "safety":
            u = saturate_parts(rep, oth, max_accel_mps2)
            return safe_commands(qq, pp, u, c_matrix, max_accel_mps2, safety)
        return clip_norm(rep + oth, max_accel_mps2)

    def margins(qq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = qq[..., pj, :] - qq[..., pi, :]
        r = np.sqrt(np.einsum("...k,...k->...", x, x))
        return r, r - pc

    def rk4(qq: np.ndarray, pp: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Classical RK4 step, h per run (M,)."""
        h = h[:, None, None]
        a1 = accel(qq, pp)
        q2, p2 = qq + 0.5 * h * pp, pp + 0.5 * h * a1
        a2 = accel(q2, p2)
        q3, p3 = qq + 0.5 * h * p2, pp + 0.5 * h * a2
        a3 = accel(q3, p3)
        q4, p4 = qq + h * p3, pp + h * a3
        a4 = accel(q4, p4)
        qn = qq + (h / 6.0) * (pp + 2 * p2 + 2 * p3 + p4)
        pn = pp + (h / 6.0) * (a1 + 2 * a2 + 2 * a3 + a4)
        return qn, pn

    refined = 0
    stiff = np.sqrt(2.0 * max(gains.k_a, gains.k_r, 1e-12))
    floor = max(gains.barrier_epsilon_m, 1e-6)  # below c + eps the guarded force is constant

    def margin_of(qq: np.ndarray) -> np.ndarray:
        _, m_all = margins(qq)
        return m_all.min(axis=-1) if m_all.shape[-1] else np.full(len(qq), np.inf)

    def advance(qq, pp, m0, h, depth):
        """One RK4 step of size h (M,); runs whose margin halved are redone as two halves."""
        nonlocal refined
        qn, pn = rk4(qq, pp, h)
        mn = margin_of(qn)
        step_min = mn.copy()
        bad = (np.maximum(mn, floor) < 0.5 * np.maximum(m0, floor)) & np.isfinite(m0)
        if depth < max_refine and bad.any():
            idx = np.flatnonzero(bad)
            refined += len(idx)
            qa, pa, ma = advance(qq[idx], pp[idx], m0[idx], h[idx] / 2, depth + 1)
            qb, pb, mb = advance(qa, pa, ma[1], h[idx] / 2, depth + 1)
            qn[idx], pn[idx] = qb, pb
            step_min[idx] = np.minimum(ma[0], mb[0])
            mn[idx] = mb[1]
        return qn, pn, (step_min, mn)

    def substeps(qq, pp, m0, base=dt_s):
        """Substeps per run (a power of two) so that h * closing speed <= margin / 5 and
        h * omega <= 0.2 with omega = sqrt(2 k) / margin (local barrier stiffness)."""
        if not len(pi):
            return np.ones(len(qq), int)
        v = pp[..., pj, :] - pp[..., pi, :]
        vmax = np.sqrt(np.einsum("...k,...k->...", v, v)).max(axis=-1)
        n_sub = base * 5.0 * np.maximum(vmax, stiff) / np.maximum(m0, floor)
        n_sub = np.nan_to_num(n_sub, nan=2.0**max_refine, posinf=2.0**max_refine)
        lv = np.clip(np.ceil(np.log2(np.maximum(n_sub, 1.0))), 0, max_refine)
        return (2 ** lv.astype(int)).astype(int)

    def guarded_step(qq, pp, m0, base=dt_s):
        """Advance every run by ``base`` (dt_s, or an array per run); refined runs take their
        substeps in lock-step rounds."""
        nonlocal refined
        n = substeps(qq, pp, m0, base)
        h = base / n
        if (n == 1).all():
            return advance(qq, pp, m0, h, 0)
        refined += int((n > 1).sum())
        qn, pn, mn, smin = qq.copy(), pp.copy(), m0.copy(), m0.copy()
        for k in range(int(n.max())):
            idx = np.flatnonzero(n > k)
            a, b, (c1, c2) = advance(qn[idx], pn[idx], mn[idx], h[idx], 0)
            qn[idx], pn[idx], mn[idx] = a, b, c2
            smin[idx] = np.minimum(smin[idx], c1)
        return qn, pn, (smin, mn)

    steps = int(round(duration_s / dt_s))
    r0, m_all0 = margins(q)
    m_now = m_all0.min(axis=-1) if m_all0.shape[-1] else np.full(R, np.inf)
    min_margin = m_now.copy()

    def check(qq: np.ndarray, rr: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        dist_ok = np.all(np.abs(rr[:, e_pair] - d) <= distance_tol * d, axis=-1)
        al = _volumes(spec, qq)
        vol_ok = np.all(np.abs(al - a_star) <= volume_tol * np.abs(a_star), axis=-1)
        return dist_ok, vol_ok, al

    dist_ok, vol_ok, _ = check(q, r0)
    ok_since = np.where(dist_ok & vol_ok, 0.0, np.nan)

    rec: dict[str, list] = {k: [] for k in ("t", "q", "p", "u", "d", "v", "m")}

    def record(step: int, qq: np.ndarray, pp: np.ndarray, rr: np.ndarray, mm: np.ndarray):
        k = record_run
        rec["t"].append(step * dt_s)
        rec["q"].append(qq[k].copy())
        rec["p"].append(pp[k].copy())
        rec["u"].append(accel(qq[k : k + 1], pp[k : k + 1])[0])
        rec["d"].append(rr[k, e_pair].copy())
        rec["v"].append(_volumes(spec, qq[k]))
        rec["m"].append(float(mm[k]))

    n_acc = n_rej = None
    if integrator == "adaptive":

        def accel_cm(Q: np.ndarray, P: np.ndarray) -> np.ndarray:
            if max_accel_mps2 is None:
                return lean(Q, P)
            u = accel(Q.transpose(2, 1, 0), P.transpose(2, 1, 0))
            return np.ascontiguousarray(u.transpose(2, 1, 0))

        lean = _lean_accel_cm(spec, gains)
        ad = _run_adaptive(
            q, p, accel_cm, pi, pj, pc, e_pair, spec.volumes.reshape(-1, 4), d, a_star,
            distance_tol, volume_tol, steps, dt_s, max_refine, floor, stiff, rtol, atol,
            record_run, record_every, progress, guarded_step,
        )
        q, p, min_margin, ok_since = ad.q, ad.p, ad.min_margin, ad.ok_since
        rec = ad.record  # refined: the guarded (near-contact) steps split into substeps
        n_acc, n_rej = ad.accepted, ad.rejected
    else:
        if record_run is not None:
            record(0, q, p, r0, m_now)
        report_every = max(1, steps // 100)
        for step in range(1, steps + 1):
            q, p, (smin, m_now) = guarded_step(q, p, m_now)
            np.minimum(min_margin, smin, out=min_margin)
            rr, _ = margins(q)
            dist_ok, vol_ok, _ = check(q, rr)
            good = dist_ok & vol_ok
            ok_since = np.where(good, np.where(np.isnan(ok_since), step * dt_s, ok_since), np.nan)
            if record_run is not None and (step % record_every == 0 or step == steps):
                record(step, q, p, rr, m_now)
            if progress is not None and (step % report_every == 0 or step == steps):
                progress(step, steps)
        n_acc = np.full(R, steps)

    rr, _ = margins(q)
    dist_ok, vol_ok, al = check(q, rr)
    sign_ok = np.all(al * a_star > 0, axis=-1)
    converged = dist_ok & vol_ok
    dist_err = np.abs(rr[:, e_pair] - d).max(axis=-1) if len(d) else np.zeros(R)
    vol_err = np.abs(al - a_star).max(axis=-1) if len(a_star) else np.zeros(R)
    traj = None
    if record_run is not None:
        traj = Trajectory(
            run=int(record_run),
            t_s=np.array(rec["t"]),
            q_m=np.array(rec["q"]),
            p_mps=np.array(rec["p"]),
            u_mps2=np.array(rec["u"]),
            distances_m=np.array(rec["d"]).reshape(len(rec["t"]), -1),
            volumes_m3=np.array(rec["v"]).reshape(len(rec["t"]), -1),
            min_margin_m=np.array(rec["m"]),
        )
    return BatchResult(
        duration_s=steps * dt_s,
        dt_s=dt_s,
        converged=converged,
        convergence_time_s=np.where(converged, ok_since, np.nan),
        wrong_orientation=dist_ok & ~sign_ok,
        collision=min_margin <= 0.0,
        min_margin_m=min_margin,
        final_max_distance_error_m=dist_err,
        final_max_volume_error_m3=vol_err,
        final_volume_sign_ok=sign_ok,
        final_speed_mps=np.linalg.norm(p, axis=-1).max(axis=-1),
        final_q_m=q,
        final_p_mps=p,
        refined_steps=refined,
        trajectory=traj,
        barrier_epsilon_used_m=eps_used,
        diverged=~np.isfinite(q).all(axis=(1, 2)),
        integrator=integrator,
        accepted_steps=n_acc,
        rejected_steps=n_rej,
    )


# ------------------------------------------------------------ initial conditions
def random_starts(
    spec: FormationSpec,
    runs: int,
    seed: int = 0,
    half_width_m: float = 3.0,
    center_m: np.ndarray | None = None,
    min_gap_m: float = 0.1,
    max_tries: int = 1000,
) -> np.ndarray:
    """(runs, N, 3) random starts, uniform in a cube of half-width ``half_width_m`` (S1).

    Every pair is more than c_ij + ``min_gap_m`` apart. Seeded (numpy default_rng(seed)).
    ``center_m`` defaults to the target centroid (or the origin without a target).
    """
    rng = np.random.default_rng(seed)
    n = spec.n
    if center_m is None:
        center_m = (
            np.zeros(3) if spec.target_enu_m is None else np.asarray(spec.target_enu_m).mean(0)
        )
    pi, pj, pc, _ = _pair_tables(spec)
    out = np.empty((runs, n, 3))
    todo = np.arange(runs)
    for _ in range(max_tries):
        if len(todo) == 0:
            return out
        cand = rng.uniform(-half_width_m, half_width_m, (len(todo), n, 3)) + center_m
        r = np.linalg.norm(cand[:, pj] - cand[:, pi], axis=-1)
        ok = np.all(r > pc + min_gap_m, axis=-1)
        out[todo[ok]] = cand[ok]
        todo = todo[~ok]
    raise ValueError(
        f"could not place {n} agents {min_gap_m} m clear of each other in a cube of half-width "
        f"{half_width_m} m; use a larger half_width_m"
    )


def mirror_start(
    spec: FormationSpec,
    runs: int = 1,
    seed: int = 0,
    perturbation_m: float = 0.01,
    normal: tuple[float, float, float] = (0.0, 0.0, 1.0),
) -> np.ndarray:
    """(runs, N, 3) mirror images of the target (every distance right, every sign wrong).

    The target (``spec.target_enu_m``, or a realisation of the constraints) is reflected
    through the plane through its centroid with the given ``normal``; then a seeded Gaussian
    perturbation of standard deviation ``perturbation_m`` per coordinate is added (an exactly
    symmetric mirrored start sits on a saddle, RECONSTRUCTION S2; 0 gives the exact mirror).
    """
    if spec.target_enu_m is not None:
        x = np.asarray(spec.target_enu_m, float)
    else:
        from .validation import realise

        x = realise(spec)
        if x is None:
            raise ValueError("the constraints have no 3-D realisation to mirror")
    nrm = np.asarray(normal, float)
    nrm = nrm / np.linalg.norm(nrm)
    cen = x.mean(axis=0)
    y = x - 2.0 * ((x - cen) @ nrm)[:, None] * nrm
    rng = np.random.default_rng(seed)
    return y[None] + rng.normal(0.0, perturbation_m, (runs, spec.n, 3))


# ------------------------------------------------------------ adaptive integrator
# Dormand-Prince 5(4) (J. R. Dormand, P. J. Prince, J. Comput. Appl. Math. 6, 1980): the
# published tableau; stage 7 is evaluated at the 5th-order solution (first same as last).
_DP_A: tuple[tuple[float, ...], ...] = (
    (),
    (1 / 5,),
    (3 / 40, 9 / 40),
    (44 / 45, -56 / 15, 32 / 9),
    (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
    (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
    (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84),
)
#: 5th-order weights minus the embedded 4th-order ones (the local error estimate / h).
_DP_E: tuple[float, ...] = (
    71 / 57600, 0.0, -71 / 16695, 71 / 1920, -17253 / 339200, 22 / 525, -1 / 40,
)


def _hermite5(theta: np.ndarray) -> tuple[np.ndarray, ...]:
    """Quintic Hermite basis on [0, 1] for (q0, h p0, h^2 a0, q1, h p1, h^2 a1)."""
    t = theta
    t2 = t * t
    t3 = t2 * t
    t4 = t3 * t
    t5 = t4 * t
    return (
        1.0 - 10.0 * t3 + 15.0 * t4 - 6.0 * t5,
        t - 6.0 * t3 + 8.0 * t4 - 3.0 * t5,
        0.5 * (t2 - 3.0 * t3 + 3.0 * t4 - t5),
        10.0 * t3 - 15.0 * t4 + 6.0 * t5,
        -4.0 * t3 + 7.0 * t4 - 3.0 * t5,
        0.5 * (t3 - 2.0 * t4 + t5),
    )


def _hermite5_dot(theta: np.ndarray) -> tuple[np.ndarray, ...]:
    """d/dtheta of :func:`_hermite5`."""
    t = theta
    t2 = t * t
    t3 = t2 * t
    t4 = t3 * t
    return (
        -30.0 * t2 + 60.0 * t3 - 30.0 * t4,
        1.0 - 18.0 * t2 + 32.0 * t3 - 15.0 * t4,
        0.5 * (2.0 * t - 9.0 * t2 + 12.0 * t3 - 5.0 * t4),
        30.0 * t2 - 60.0 * t3 + 30.0 * t4,
        -12.0 * t2 + 28.0 * t3 - 15.0 * t4,
        0.5 * (3.0 * t2 - 8.0 * t3 + 5.0 * t4),
    )


@dataclass
class _Adaptive:
    """Outcome of :func:`_run_adaptive` (per run, original order)."""

    q: np.ndarray  # (R, N, 3)
    p: np.ndarray
    min_margin: np.ndarray  # (R,)
    ok_since: np.ndarray  # (R,) s: first grid time after the last bad grid sample
    accepted: np.ndarray  # (R,) int
    rejected: np.ndarray  # (R,) int
    short: np.ndarray  # (R,) int: accepted steps shorter than dt (not the last one)
    record: dict[str, list]


def _run_adaptive(
    q0: np.ndarray,
    p0: np.ndarray,
    accel_cm: Callable[[np.ndarray, np.ndarray], np.ndarray],
    pi: np.ndarray,
    pj: np.ndarray,
    pc: np.ndarray,
    e_pair: np.ndarray,
    tup: np.ndarray,
    d: np.ndarray,
    a_star: np.ndarray,
    distance_tol: float,
    volume_tol: float,
    steps: int,
    dt_s: float,
    max_refine: int,
    floor: float,
    stiff: float,
    rtol: float,
    atol: float,
    record_run: int | None,
    record_every: int,
    progress: Callable[[int, int], None] | None,
    guarded: Callable[..., tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]],
) -> _Adaptive:
    """Dormand-Prince 5(4) with a step size per run and barrier step guarding (see
    :func:`simulate`); every figure is sampled on the grid k * dt_s by quintic Hermite
    interpolation (q, p, u at both step ends), as the fixed-step integrator samples it."""
    R, N, _ = q0.shape
    T = steps * dt_s
    h_min = dt_s / 2.0**max_refine
    npair = len(pi)
    pcol = pc[:, None]
    d_col = np.asarray(d, float)[:, None]
    a_col = np.asarray(a_star, float)[:, None]
    sd = distance_tol * np.abs(d_col)
    sv = volume_tol * np.abs(a_col)
    # a zero tolerance: only an exact match passes (b = inf otherwise)
    isd = np.where(sd > 0, 1.0 / np.where(sd > 0, sd, 1.0), np.inf)
    isv = np.where(sv > 0, 1.0 / np.where(sv > 0, sv, 1.0), np.inf)
    tv = [tup[:, v] for v in range(4)] if len(tup) else []
    A_rows = [np.asarray(r, float) for r in _DP_A]
    E_row = np.asarray(_DP_E, float)

    def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.einsum("c...,c...->...", a, b)

    def pair_x(Q: np.ndarray) -> np.ndarray:
        return Q[:, pj] - Q[:, pi]  # (3, P, K)

    def margin_of_x(X: np.ndarray) -> np.ndarray:
        if not npair:
            return np.full(X.shape[-1], np.inf)
        return (np.sqrt(dot(X, X)) - pcol).min(axis=0)

    def badness(Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(good, b) per column: the convergence test of the fixed-step integrator, and the
        largest error as a fraction of its tolerance."""
        K = Q.shape[-1]
        good = np.ones(K, bool)
        b = np.zeros(K)
        if len(d):
            X = Q[:, pj[e_pair]] - Q[:, pi[e_pair]]
            err = np.abs(np.sqrt(dot(X, X)) - d_col)
            good &= np.all(err <= sd, axis=0)
            with np.errstate(invalid="ignore"):
                b = np.maximum(b, (err * isd).max(axis=0))
        if len(tv):
            qa, qb, qc, qm = (Q[:, v] for v in tv)
            u, w = qc - qa, qm - qa
            x = qb - qa
            al = (x[0] * (u[1] * w[2] - u[2] * w[1]) + x[1] * (u[2] * w[0] - u[0] * w[2])
                  + x[2] * (u[0] * w[1] - u[1] * w[0])) / 6.0
            err = np.abs(al - a_col)
            good &= np.all(err <= sv, axis=0)
            with np.errstate(invalid="ignore"):
                b = np.maximum(b, (err * isv).max(axis=0))
        return good, np.nan_to_num(b, nan=np.inf)

    def interp(Y0: np.ndarray, F0: np.ndarray, Y1: np.ndarray, F1: np.ndarray,
               hh: np.ndarray, th: np.ndarray, cols: np.ndarray, velocity: bool = False
               ) -> np.ndarray:
        """q (or p) at theta ``th`` of the steps of columns ``cols``: quintic Hermite on
        (q, p, u) at both ends of each step; (3, N, K)."""
        h = hh[cols]
        w = (_hermite5_dot if velocity else _hermite5)(th)
        if velocity:
            w = [w[0] / h, w[1], w[2] * h, w[3] / h, w[4], w[5] * h]
        else:
            w = [w[0], w[1] * h, w[2] * h * h, w[3], w[4] * h, w[5] * h * h]
        out = w[0] * Y0[0][..., cols]
        for wk, ck in zip(w[1:], (Y0[1], F0[1], Y1[0], Y1[1], F1[1]), strict=True):
            out += wk * ck[..., cols]
        return out

    def fill(cnt: np.ndarray) -> np.ndarray:
        """0, 1, .., cnt[0]-1, 0, 1, .., cnt[1]-1, ... (offsets of ragged ranges)."""
        return np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)

    # working arrays (active runs only): Y = (q, p), K[s] = (p, u) at stage s; (2, 3, N, M)
    M = R
    Y = np.empty((2, 3, N, M))
    Y[0] = q0.transpose(2, 1, 0)
    Y[1] = p0.transpose(2, 1, 0)
    K = np.empty((7, 2, 3, N, M))
    K[0, 0] = Y[1]
    K[0, 1] = accel_cm(Y[0], Y[1])
    ids = np.arange(R)
    t = np.zeros(R)
    h = np.full(R, dt_s)
    X0 = pair_x(Y[0])
    m0 = margin_of_x(X0)
    V0 = pair_x(Y[1])
    xv0 = dot(X0, V0)
    vmax0 = np.sqrt(dot(V0, V0)).max(axis=0) if npair else np.zeros(R)
    mins = m0.copy()
    good0, b_last = badness(Y[0])
    last_bad = np.where(good0, -1, 0)
    n_acc = np.zeros(R, int)
    n_rej = np.zeros(R, int)
    n_short = np.zeros(R, int)
    out_q = np.empty((R, N, 3))
    out_p = np.empty((R, N, 3))
    out_mins = np.empty(R)
    out_last_bad = np.empty(R, int)
    out_acc = np.empty(R, int)
    out_rej = np.empty(R, int)
    out_short = np.empty(R, int)
    rec: dict[str, list] = {k: [] for k in ("t", "q", "p", "u", "d", "v", "m")}

    def record(Qs: np.ndarray, Ps: np.ndarray, ts: np.ndarray) -> None:
        """Append samples (3, N, K) of the recorded run at times ts (K,)."""
        U = accel_cm(np.ascontiguousarray(Qs), np.ascontiguousarray(Ps))
        r = np.sqrt(dot(pair_x(Qs), pair_x(Qs))) if npair else np.zeros((0, len(ts)))
        for k in range(len(ts)):
            qk = Qs[..., k].T.copy()
            rec["t"].append(float(ts[k]))
            rec["q"].append(qk)
            rec["p"].append(Ps[..., k].T.copy())
            rec["u"].append(U[..., k].T.copy())
            rec["d"].append(r[e_pair, k].copy())
            rec["v"].append(_volumes_of(tup, qk))
            rec["m"].append(float((r[:, k] - pc).min()) if npair else math.inf)

    if record_run is not None:
        record(Y[0][..., record_run : record_run + 1], Y[1][..., record_run : record_run + 1],
               np.zeros(1))
    next_report = 1
    b_deep = 0.5  # "deep inside the tolerance" at both grid samples of a step
    # bounded loop: near contact a round advances dt (the guarded substeps are inside it), so
    # only error-controlled steps shorter than dt and rejections add rounds beyond ``steps``
    max_rounds = 50 * steps + 10_000
    rounds = 0
    while M:
        rounds += 1
        if rounds > max_rounds:
            raise RuntimeError(
                f"adaptive integrator: {M} run(s) still at t = {t.min():.6g} s after "
                f"{max_rounds} rounds; use integrator='rk4' (or looser rtol/atol)")
        # step size: controller proposal, barrier guard, end of the run
        hh = h
        near = np.zeros(M, bool)
        if npair:
            mm = np.maximum(m0, floor)
            with np.errstate(divide="ignore", invalid="ignore"):
                cap = mm / (5.0 * np.maximum(vmax0, stiff))
                kin = mm / (5.0 * vmax0)
            # near contact (the guard asks for less than dt): the fixed-step guarded RK4 of
            # dt with its substeps; elsewhere only the closing speed bounds the step
            near = ~(cap >= dt_s)
            hh = np.minimum(hh, np.maximum(np.where(np.isnan(kin), dt_s, kin), dt_s))
        # steps end on the grid k * dt (a step of h >= dt is cut down to whole dt's)
        kt = np.floor(t / dt_s + 1e-9)
        nxt = (kt + 1.0) * dt_s
        hh = np.where(hh >= dt_s, np.floor((t + hh) / dt_s + 1e-9) * dt_s - t,
                      np.minimum(hh, nxt - t))
        hh = np.maximum(np.minimum(hh, T - t), min(h_min, 1e-12))
        nr = np.flatnonzero(near)
        if len(nr) < M:
            # Dormand-Prince stages (stage 7 at the 5th-order solution: first same as last)
            Kf = K.reshape(7, -1)
            with np.errstate(over="ignore", invalid="ignore"):  # rejected (or near) steps
                for s in range(1, 7):
                    Ys = Y + hh * (A_rows[s] @ Kf[:s]).reshape(Y.shape)
                    K[s, 0] = Ys[1]
                    K[s, 1] = accel_cm(Ys[0], Ys[1])
            Y1 = Ys
            errv = hh * (E_row @ Kf).reshape(Y.shape)
            sc = atol + rtol * np.maximum(np.abs(Y), np.abs(Y1))
            with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
                err = (np.abs(errv) / sc).max(axis=(0, 1, 2))
                X1 = pair_x(Y1[0])
                m1 = margin_of_x(X1)
                halved = (np.maximum(m1, floor) < 0.5 * np.maximum(m0, floor)) & np.isfinite(m0)
                acc = ((err <= 1.0) & ~halved) | (hh <= h_min * (1.0 + 1e-9))
                fac = np.clip(0.9 * np.maximum(err, 1e-10) ** -0.2, 0.2, 5.0)
            fac = np.where(np.isnan(fac), 0.2, fac)
            h = np.where(acc, hh * fac,
                         np.maximum(hh * np.minimum(fac, np.where(halved, 0.5, 0.9)), h_min))
        else:
            Y1 = np.empty_like(Y)
            m1 = np.empty(M)
            acc = np.ones(M, bool)
        smin_near = None
        if len(nr):
            base = np.minimum(nxt[nr] - t[nr], T - t[nr])
            qn, pn, (smin_near, mn) = guarded(
                Y[0][..., nr].transpose(2, 1, 0), Y[1][..., nr].transpose(2, 1, 0), m0[nr], base)
            Y1[0][..., nr] = qn.transpose(2, 1, 0)
            Y1[1][..., nr] = pn.transpose(2, 1, 0)
            K[6, 0][..., nr] = Y1[1][..., nr]
            K[6, 1][..., nr] = accel_cm(np.ascontiguousarray(Y1[0][..., nr]),
                                        np.ascontiguousarray(Y1[1][..., nr]))
            m1[nr] = mn
            hh = hh.copy()
            hh[nr] = base
            h[nr] = dt_s
            acc[nr] = True
            X1 = pair_x(Y1[0])
        n_rej += ~acc
        a = np.flatnonzero(acc)
        if len(a):
            ta = t[a]
            ha = hh[a]
            t1 = ta + ha
            on_grid = np.abs(t1 / dt_s - np.round(t1 / dt_s)) < 1e-7
            t1 = np.where(on_grid, np.round(t1 / dt_s) * dt_s, t1)
            t1 = np.where(ha >= T - ta, T, t1)
            n_acc[a] += 1
            n_short[a] += (ha < dt_s * (1.0 - 1e-9)) & (t1 < T) & ~near[a]
            F0, F1 = K[0], K[6]
            V1 = pair_x(Y1[1][..., a])
            xv1 = dot(X1[..., a], V1)
            # grid samples k * dt in (t0, t1]
            k_first = np.floor(ta / dt_s + 1e-9).astype(int) + 1
            k_last = np.minimum(np.floor(t1 / dt_s + 1e-9).astype(int), steps)
            g = np.flatnonzero(k_last >= k_first)
            if len(g):
                cols = a[g]
                kf, kl = k_first[g], k_last[g]
                th = np.clip((kl * dt_s - ta[g]) / ha[g], 0.0, 1.0)
                gd, bl = badness(interp(Y, F0, Y1, F1, hh, th, cols))
                last_bad[cols] = np.where(gd, last_bad[cols], kl)
                b_prev = b_last[cols]
                b_last[cols] = bl
                # the last sample is good: was an earlier sample of this step bad?
                need = np.flatnonzero(gd & ((b_prev > b_deep) | (bl > b_deep)) & (kl > kf))
                if len(need):
                    cnt = kl[need] - kf[need]
                    rep_i = np.repeat(need, cnt)
                    kk = kf[rep_i] + fill(cnt)
                    thk = (kk * dt_s - ta[g][rep_i]) / ha[g][rep_i]
                    gk, _ = badness(interp(Y, F0, Y1, F1, hh, thk, cols[rep_i]))
                    np.maximum.at(last_bad, cols[rep_i], np.where(gk, -1, kk))
                # minimum margin between step ends: grid samples where a pair turns round
                if npair:
                    turn = ((xv0[:, cols] <= 0) & (xv1[:, g] > 0)).any(axis=0)
                    need = np.flatnonzero(turn)
                    if len(need):
                        cnt = kl[need] - kf[need] + 1
                        rep_i = np.repeat(need, cnt)
                        kk = kf[rep_i] + fill(cnt)
                        thk = (kk * dt_s - ta[g][rep_i]) / ha[g][rep_i]
                        mk = margin_of_x(pair_x(interp(Y, F0, Y1, F1, hh, thk, cols[rep_i])))
                        np.minimum.at(mins, cols[rep_i], mk)
            mins[a] = np.minimum(mins[a], m1[a])
            if smin_near is not None:
                mins[nr] = np.minimum(mins[nr], smin_near)
            if record_run is not None:
                hit = np.flatnonzero(ids[a] == record_run)
                if len(hit):
                    j = int(hit[0])
                    kk = np.arange(k_first[j], k_last[j] + 1)
                    kk = kk[(kk % record_every == 0) | (kk == steps)]
                    if len(kk):
                        col = np.full(len(kk), a[j])
                        thk = np.clip((kk * dt_s - ta[j]) / ha[j], 0.0, 1.0)
                        record(interp(Y, F0, Y1, F1, hh, thk, col),
                               interp(Y, F0, Y1, F1, hh, thk, col, velocity=True), kk * dt_s)
            # advance the accepted runs
            Y[..., a] = Y1[..., a]
            K[0, ..., a] = K[6, ..., a]
            m0[a] = m1[a]
            xv0[:, a] = xv1
            if npair:
                vmax0[a] = np.sqrt(dot(V1, V1)).max(axis=0)
            t[a] = t1
        finite = np.isfinite(Y[0]).all(axis=(0, 1))
        done = (t >= T) | ~finite
        if progress is not None:
            frac = int(100 * t.min() / T)
            if frac >= next_report:
                progress(min(steps, int(round(frac * steps / 100))), steps)
                next_report = frac + 1
        if done.any():
            f = np.flatnonzero(done)
            o = ids[f]
            out_q[o] = Y[0][..., f].transpose(2, 1, 0)
            out_p[o] = Y[1][..., f].transpose(2, 1, 0)
            out_mins[o] = mins[f]
            out_last_bad[o] = np.where(finite[f], last_bad[f], steps)
            out_acc[o], out_rej[o], out_short[o] = n_acc[f], n_rej[f], n_short[f]
            k = np.flatnonzero(~done)
            M = len(k)
            Y = np.ascontiguousarray(Y[..., k])
            K = np.ascontiguousarray(K[..., k])
            xv0 = xv0[:, k]
            ids, t, h, m0, mins, b_last, last_bad, vmax0 = (
                x[k] for x in (ids, t, h, m0, mins, b_last, last_bad, vmax0))
            n_acc, n_rej, n_short = n_acc[k], n_rej[k], n_short[k]
    if progress is not None and next_report <= 100:
        progress(steps, steps)
    return _Adaptive(
        q=out_q, p=out_p, min_margin=out_mins,
        ok_since=np.where(out_last_bad >= 0, (out_last_bad + 1) * dt_s, 0.0),
        accepted=out_acc, rejected=out_rej, short=out_short, record=rec,
    )


def _volumes_of(tup: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Signed volumes (L,) m^3 of the tuples ``tup`` (L, 4) for positions q (N, 3)."""
    if len(tup) == 0:
        return np.zeros(0)
    qa, qb, qc, qm = (q[tup[:, v]] for v in range(4))
    return np.einsum("...k,...k->...", qb - qa, cross(qc - qa, qm - qa)) / 6.0


def _lean_accel_cm(
    spec: FormationSpec, gains: Gains
) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """The unsaturated law u = :func:`companion.formation.law.all_controls` for coordinate-major
    (3, N, M) states, with fewer numpy operations than :func:`_fast_parts_cm` (no split into
    repulsive and other parts; sums onto agents by one matmul per term kind). Equal to the law
    up to floating-point rounding (sums in another order); used by the adaptive integrator."""
    from .law import _TINY, SEPARATION_AXIS

    t = _batch_table(spec)
    eps = gains.barrier_epsilon_m
    ka, kr, kv, kd = gains.k_a, gains.k_r, gains.k_v, gains.k_d
    ed, ec = np.asarray(t.ed, float)[:, None], np.asarray(t.ec, float)[:, None]
    nR, nc = np.asarray(t.nR, float)[:, None], np.asarray(t.nc, float)[:, None]
    alpha = np.asarray(t.alpha, float)[:, None]
    bd_e = barrier_distance(ec, eps)
    kdc_e = (ed - ec) / ka if ka != 0.0 else None
    B_e = np.ascontiguousarray(t.B_e)
    B_n = np.ascontiguousarray(t.B_n)
    B_v = np.ascontiguousarray(t.B_v) / 6.0
    ax = SEPARATION_AXIS[:, None, None]
    use_e = len(t.ei) > 0 and ka != 0.0
    use_n = len(t.ni) > 0 and kr != 0.0
    use_v = len(t.tup) > 0 and kv != 0.0
    tv = [t.tup[:, v] for v in range(4)] if use_v else []
    nl = len(t.tup)

    def pull(X: np.ndarray, r: np.ndarray, coef: np.ndarray) -> np.ndarray:
        """coef * X / r, with the separation axis for coincident agents."""
        if (r > _TINY).all():
            return X * (coef / r)
        big = r > _TINY
        return np.where(big, X * (coef / np.where(big, r, 1.0)), coef * ax)

    def accel(Q: np.ndarray, P: np.ndarray) -> np.ndarray:
        u = P * -kd
        if use_e:
            X = Q[:, t.ej] - Q[:, t.ei]
            r = np.sqrt(np.einsum("cem,cem->em", X, X))
            re = np.maximum(r, bd_e)
            u += np.matmul(B_e, pull(X, r, (re - ed) / (kdc_e * (re - ec))))
        if use_n:
            X = Q[:, t.nj] - Q[:, t.ni]
            r = np.sqrt(np.einsum("cem,cem->em", X, X))
            u += np.matmul(B_n, pull(X, r, kr * repulsion_force_magnitude(r, nR, nc, eps)))
        if use_v:
            qa, qb, qc, qm = (Q[:, v] for v in tv)
            rij, rik, rim = qb - qa, qc - qa, qm - qa
            a = np.concatenate((rim - rij, rik, rim, rij), axis=1)
            b = np.concatenate((rik - rij, rim, rij, rik), axis=1)
            C = np.empty_like(a)
            np.subtract(a[1] * b[2], a[2] * b[1], out=C[0])
            np.subtract(a[2] * b[0], a[0] * b[2], out=C[1])
            np.subtract(a[0] * b[1], a[1] * b[0], out=C[2])
            a_now = np.einsum("clm,clm->lm", rij, C[:, nl : 2 * nl]) / 6.0
            w = -kv * volume_slope(a_now - alpha, gains)
            C *= np.tile(w, (4, 1))
            u += np.matmul(B_v, C)
        return u

    return accel
