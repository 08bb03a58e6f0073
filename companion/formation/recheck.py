"""Accurate re-check of single runs under the EXACT closed loop (E1 + E12), ENU m, s.

The batch simulator (:mod:`companion.formation.batch`) integrates with fixed-step RK4 and a
*saturated* barrier (below r = c + eps the pair force is held constant, pitfall 7.1). Where a
run comes near contact that is no longer the paper's law, and a reported touch (r <= c) can be
an artefact of the cap or of the fixed step. This module re-simulates such a run with an
adaptive stiff-capable integrator (``scipy.integrate.solve_ivp``, LSODA by default, rtol 1e-10)
on the exact, uncapped law:

* edges: -grad phi_ij = k_a (r - d)/((d - c)(r - c)) r_ij / r (E7), no cap;
* non-neighbours with R_ij > c_ij: k_r (r - R)/((R - c)(r - c)) r_ij / r for r < R (E8);
* volume terms and damping as in :func:`companion.formation.law.all_controls` (E9, E10, E12).

Events: every pair's local distance minimum (radial speed crosses 0 upwards) is located on the
dense output, so the minimum margin r_ij - c_ij is the true one, not a sample; a terminal event
stops the run when some pair reaches r = c ("touch", possible only for a pair carrying no
potential, or as an integrator failure). If the integrator cannot continue (required step below
the spacing of doubles) the run is "below_resolution": its gap is smaller than double precision
can follow, and E14 is what certifies it.

E14 (certified clearance): every pair carrying a potential keeps
r - c >= (d - c) exp(-1 - V(0)/k_a) (neighbours) or (R - c) exp(-1 - V(0)/k_r) (non-neighbours
inside R), with V(0) = 1/2 sum |p_i|^2 + P(q(0)). It is reported in log10 as well because it
underflows double precision for V(0) above about 700 k_a.

Pure: numpy + scipy, no I/O, no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from .law import potential, volume_slope
from .spec import FormationSpec, Gains
from .volume import cross

RecheckStatus = Literal["clear", "touch", "below_resolution", "incomplete"]

#: A clamp for r - c inside the exact force: only reached at rejected trial points beyond
#: contact (the force there is huge and repulsive, never the flipped attraction of 7.1).
_GAP_FLOOR = 1e-200


class _Budget(Exception):
    pass


@dataclass(frozen=True)
class E14Bound:
    """The certified clearance of E14 for one start: min over potential-carrying pairs.

    ``bound_m`` = 0.0 if it underflows; ``log10_bound`` is exact (-inf if some pair carries
    no potential, so nothing is certified for it); ``v0`` = V(0) (m^2/s^2 per unit gain).
    """

    v0: float
    bound_m: float
    log10_bound: float
    unprotected_pairs: int


@dataclass(frozen=True)
class RecheckResult:
    """Outcome of :func:`recheck_run` for one run (ENU m, s).

    status: "clear" (min margin resolved and > ``resolution_m``), "touch" (some pair reached
    r <= c), "below_resolution" (the integrator stalled, or the min margin is below
    ``resolution_m``, i.e. below what the tolerances resolve), "incomplete" (the evaluation
    budget ran out first). ``min_margin_m``: smallest r_ij - c_ij seen (at pair minima and
    steps); ``min_margin_pair``: its (i, j) agent indices; final-shape figures are at ``t_end_s``.
    """

    run: int
    status: RecheckStatus
    min_margin_m: float
    min_margin_time_s: float
    min_margin_pair: tuple[int, int]
    e14: E14Bound
    t_end_s: float
    touch_time_s: float | None
    converged: bool
    wrong_orientation: bool
    final_max_distance_error_m: float
    final_max_volume_error_m3: float
    steps: int
    evaluations: int
    message: str

    @property
    def touches(self) -> bool:
        """True if the exact law (as integrated) brought some pair to r <= c."""
        return self.status == "touch"

    def as_dict(self) -> dict:
        """JSON-ready summary."""
        return {
            "run": self.run,
            "status": self.status,
            "min_margin_m": self.min_margin_m,
            "min_margin_time_s": self.min_margin_time_s,
            "min_margin_pair": list(self.min_margin_pair),
            "e14_bound_m": self.e14.bound_m,
            "e14_log10_bound": (self.e14.log10_bound
                                if math.isfinite(self.e14.log10_bound) else None),
            "v0": self.e14.v0,
            "t_end_s": self.t_end_s,
            "touch_time_s": self.touch_time_s,
            "converged": self.converged,
            "wrong_orientation": self.wrong_orientation,
            "final_max_distance_error_m": self.final_max_distance_error_m,
            "final_max_volume_error_m3": self.final_max_volume_error_m3,
            "steps": self.steps,
            "evaluations": self.evaluations,
            "message": self.message,
        }


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (L, 3) arrays."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


class _ExactLaw:
    """Exact (uncapped) E12 right-hand side for one run; state y = [q (3N), p (3N)]."""

    def __init__(self, spec: FormationSpec, gains: Gains) -> None:
        self.n = spec.n
        self.gains = gains
        C = spec.collision_distance_m
        R = spec.repulsion_range_m
        pr = spec.pairs.reshape(-1, 2)
        self.pi, self.pj = pr[:, 0], pr[:, 1]
        self.pc = C[self.pi, self.pj]
        edge = spec.is_edge[self.pi, self.pj]
        nn = (~edge) & (R[self.pi, self.pj] > C[self.pi, self.pj]) & (gains.k_r != 0.0)
        self.protected = (edge & (gains.k_a > 0.0)) | nn
        # per pair: gain k, target (d or R), attractive part allowed (edges only)
        self.k = np.where(edge, gains.k_a, np.where(nn, gains.k_r, 0.0))
        self.d = np.where(edge, spec.desired_distance_m[self.pi, self.pj],
                          np.where(nn, R[self.pi, self.pj], np.inf))
        self.edge = edge
        self.nn = nn
        B = np.zeros((self.n, len(self.pi)))
        B[self.pi, np.arange(len(self.pi))] = 1.0
        B[self.pj, np.arange(len(self.pi))] = -1.0
        self.B = B
        self.tup = spec.volumes.reshape(-1, 4)
        self.alpha = np.asarray(spec.volumes_m3, float)
        self.L = len(self.tup)
        self.B_v = np.zeros((self.n, 4 * self.L))
        for v in range(4):
            self.B_v[self.tup[:, v], v * self.L + np.arange(self.L)] = 1.0
        self.dc = np.where(self.protected, self.d - self.pc, 1.0)
        self.no_force = ~self.protected
        self.d = np.where(self.protected, self.d, 0.0)
        self.evaluations = 0
        self.budget = 0

    def gaps(self, q: np.ndarray) -> np.ndarray:
        x = q[self.pj] - q[self.pi]
        return np.sqrt(np.einsum("ik,ik->i", x, x)) - self.pc

    def accel(self, q: np.ndarray, p: np.ndarray) -> np.ndarray:
        g = self.gains
        x = q[self.pj] - q[self.pi]
        r = np.sqrt((x * x).sum(axis=1))
        gap = np.maximum(r - self.pc, _GAP_FLOOR)
        mag = self.k * (r - self.d) / (self.dc * gap)
        mag[self.no_force | (self.nn & (r >= self.d))] = 0.0
        u = self.B @ ((mag / np.where(r > 0, r, 1.0))[:, None] * x) - g.k_d * p
        if self.L and g.k_v != 0.0:
            t = self.tup
            qa, qb, qc, qm = q[t[:, 0]], q[t[:, 1]], q[t[:, 2]], q[t[:, 3]]
            ab, ac, am = qb - qa, qc - qa, qm - qa
            gb = _cross3(ac, am)
            gc = _cross3(am, ab)
            gm = _cross3(ab, ac)
            a_now = (ab * gb).sum(axis=1) / 6.0
            w = (-g.k_v / 6.0) * volume_slope(a_now - self.alpha, g)
            gw = np.concatenate([-(gb + gc + gm), gb, gc, gm]) * np.tile(w, 4)[:, None]
            u += self.B_v @ gw
        return u

    def rhs(self, _t: float, y: np.ndarray) -> np.ndarray:
        self.evaluations += 1
        if self.budget and self.evaluations > self.budget:
            raise _Budget
        n3 = 3 * self.n
        q = y[:n3].reshape(self.n, 3)
        p = y[n3:].reshape(self.n, 3)
        with np.errstate(over="ignore", invalid="ignore"):  # rejected trial points only
            return np.concatenate([y[n3:], self.accel(q, p).reshape(-1)])


def e14_bound(spec: FormationSpec, gains: Gains, q0_m: np.ndarray,
              p0_mps: np.ndarray | None = None) -> E14Bound:
    """E14 certified clearance of the exact law from (q0, p0) (ENU m, m/s): see the module."""
    q0 = np.asarray(q0_m, float)
    p0 = np.zeros_like(q0) if p0_mps is None else np.asarray(p0_mps, float)
    v0 = 0.5 * float(np.einsum("ik,ik->", p0, p0)) + float(potential(spec, gains, q0))
    law = _ExactLaw(spec, gains)
    if (~law.protected).any() or not np.isfinite(v0):
        return E14Bound(v0=v0, bound_m=0.0, log10_bound=-math.inf,
                        unprotected_pairs=int((~law.protected).sum()))
    logs = []
    for pr in range(len(law.pi)):
        k = gains.k_a if law.edge[pr] else gains.k_r
        logs.append(math.log10(law.d[pr] - law.pc[pr]) - (1.0 + v0 / k) / math.log(10.0))
    lb = min(logs) if logs else math.inf
    return E14Bound(v0=v0, bound_m=10.0**lb if lb > -320 else 0.0, log10_bound=lb,
                    unprotected_pairs=0)


def recheck_run(
    spec: FormationSpec,
    gains: Gains,
    q0_m: np.ndarray,
    p0_mps: np.ndarray | None = None,
    duration_s: float = 60.0,
    run: int = 0,
    methods: tuple[str, ...] = ("LSODA", "Radau"),
    rtol: float = 1e-10,
    atol: float = 1e-13,
    resolution_m: float = 1e-9,
    distance_tol: float = 0.01,
    volume_tol: float = 0.02,
    max_evaluations: int = 30_000,
) -> RecheckResult:
    """Re-simulate one run of the exact (uncapped) law with ``solve_ivp`` (ENU m, s).

    ``q0_m``/``p0_mps``: (N, 3) start. ``methods``: tried in order ("LSODA", then "Radau");
    the next one is tried when a method runs out of its ``max_evaluations`` budget (LSODA can
    spin without progress at an unresolvable gap, where Radau reports a stall).
    ``resolution_m``: a min margin at or below this counts as "below_resolution" (the
    tolerances cannot certify it; E14 does). Final shape: edges within ``distance_tol`` of
    d_ij, volumes within ``volume_tol`` of |alpha*| with the right sign, at the end time.
    """
    res = None
    for m in methods:
        res = _recheck_once(spec, gains, q0_m, p0_mps, duration_s, run, m, rtol, atol,
                            resolution_m, distance_tol, volume_tol, max_evaluations)
        if res.status != "incomplete":
            return res
    assert res is not None
    return res


def _recheck_once(
    spec: FormationSpec, gains: Gains, q0_m: np.ndarray, p0_mps: np.ndarray | None,
    duration_s: float, run: int, method: str, rtol: float, atol: float, resolution_m: float,
    distance_tol: float, volume_tol: float, max_evaluations: int,
) -> RecheckResult:
    from scipy.integrate import solve_ivp  # here: scipy.integrate costs ~0.4 s to import

    law = _ExactLaw(spec, gains)
    law.budget = int(max_evaluations)
    q0 = np.asarray(q0_m, float)
    p0 = np.zeros_like(q0) if p0_mps is None else np.asarray(p0_mps, float)
    bound = e14_bound(spec, gains, q0, p0)
    n3 = 3 * spec.n
    y0 = np.concatenate([q0.reshape(-1), p0.reshape(-1)])
    P = len(law.pi)

    def radial(k: int):
        a, b = int(law.pi[k]), int(law.pj[k])

        def ev(_t: float, y: np.ndarray) -> float:
            dx = y[3 * b:3 * b + 3] - y[3 * a:3 * a + 3]
            dv = y[n3 + 3 * b:n3 + 3 * b + 3] - y[n3 + 3 * a:n3 + 3 * a + 3]
            return float(dx @ dv)

        ev.direction = 1.0  # closing -> opening: a local minimum of r_ij
        return ev

    def touch(_t: float, y: np.ndarray) -> float:
        return float(law.gaps(y[:n3].reshape(spec.n, 3)).min())

    touch.terminal = True
    touch.direction = -1.0
    events = [radial(k) for k in range(P)] + [touch]
    status: RecheckStatus
    try:
        with np.errstate(over="ignore", invalid="ignore"):  # norms of rejected trial steps
            sol = solve_ivp(law.rhs, (0.0, float(duration_s)), y0, method=method, rtol=rtol,
                            atol=atol, events=events if P else None)
    except _Budget:
        sol = None
    if sol is None:
        return RecheckResult(
            run=run, status="incomplete", min_margin_m=math.nan, min_margin_time_s=math.nan,
            min_margin_pair=(-1, -1), e14=bound, t_end_s=math.nan, touch_time_s=None,
            converged=False, wrong_orientation=False, final_max_distance_error_m=math.nan,
            final_max_volume_error_m3=math.nan, steps=0, evaluations=law.evaluations,
            message=f"{method}: stopped after {max_evaluations} right-hand-side evaluations",
        )
    # candidate states: every accepted step and every located pair minimum
    ts = [sol.t]
    ys = [sol.y.T]
    if P:
        for te, ye in zip(sol.t_events, sol.y_events, strict=True):
            if len(te):
                ts.append(np.asarray(te))
                ys.append(np.asarray(ye))
    t_all = np.concatenate(ts)
    y_all = np.concatenate(ys)
    gaps = np.array([law.gaps(y[:n3].reshape(spec.n, 3)) for y in y_all]) if P else None
    if P:
        flat = int(np.argmin(gaps))
        s, k = divmod(flat, P)
        mmin = float(gaps[s, k])
        tmin = float(t_all[s])
        pair = (int(law.pi[k]), int(law.pj[k]))
    else:
        mmin, tmin, pair = math.inf, math.nan, (-1, -1)
    touch_t = None
    if P and len(sol.t_events[-1]):
        touch_t = float(sol.t_events[-1][0])
    msg0 = f"{method} rtol {rtol:g} atol {atol:g}: "
    if touch_t is not None or mmin <= 0.0:
        status = "touch"
        t_hit = touch_t if touch_t is not None else tmin
        msg = msg0 + f"pair {pair} reached r <= c at t = {t_hit:.6g} s"
    elif sol.status == -1:
        status = "below_resolution"
        msg = msg0 + f"integrator stalled at t = {sol.t[-1]:.6g} s: {sol.message}"
    elif mmin <= resolution_m:
        status = "below_resolution"
        msg = msg0 + f"min margin {mmin:.3g} m <= resolution {resolution_m:g} m"
    else:
        status = "clear"
        msg = msg0 + "completed"
    qf = sol.y[:n3, -1].reshape(spec.n, 3)
    d = np.asarray(spec.distances_m, float)
    e = spec.edges.reshape(-1, 2)
    r_e = np.linalg.norm(qf[e[:, 1]] - qf[e[:, 0]], axis=-1)
    a_star = np.asarray(spec.volumes_m3, float)
    if len(a_star):
        qa, qb, qc, qm = (qf[law.tup[:, v]] for v in range(4))
        al = np.einsum("ik,ik->i", qb - qa, cross(qc - qa, qm - qa)) / 6.0
    else:
        al = np.zeros(0)
    dist_ok = bool(np.all(np.abs(r_e - d) <= distance_tol * d))
    vol_ok = bool(np.all(np.abs(al - a_star) <= volume_tol * np.abs(a_star)))
    sign_ok = bool(np.all(al * a_star > 0))
    return RecheckResult(
        run=run,
        status=status,
        min_margin_m=mmin,
        min_margin_time_s=tmin,
        min_margin_pair=pair,
        e14=bound,
        t_end_s=float(sol.t[-1]),
        touch_time_s=touch_t,
        converged=dist_ok and vol_ok and status != "touch" and sol.status == 0,
        wrong_orientation=dist_ok and not sign_ok,
        final_max_distance_error_m=float(np.abs(r_e - d).max()) if len(d) else 0.0,
        final_max_volume_error_m3=float(np.abs(al - a_star).max()) if len(a_star) else 0.0,
        steps=len(sol.t) - 1,
        evaluations=law.evaluations,
        message=msg,
    )


def runs_to_recheck(min_margin_m: np.ndarray, threshold_m: float) -> np.ndarray:
    """Indices of runs whose batch min margin is at or below ``threshold_m`` (m).

    Use the batch's ``barrier_epsilon_used_m`` as the threshold: below c + eps the batch
    simulated the capped force, not the exact law, so its trajectory there is not the law's.
    """
    return np.flatnonzero(~(np.asarray(min_margin_m, float) > threshold_m))


def recheck_runs(
    spec: FormationSpec,
    gains: Gains,
    q0_m: np.ndarray,
    runs: np.ndarray,
    p0_mps: np.ndarray | None = None,
    duration_s: float = 60.0,
    **kw: object,
) -> list[RecheckResult]:
    """:func:`recheck_run` for each index in ``runs`` of the (R, N, 3) starts ``q0_m``."""
    q0 = np.asarray(q0_m, float)
    out = []
    for k in np.asarray(runs, int).reshape(-1):
        p0 = None if p0_mps is None else np.broadcast_to(p0_mps, q0.shape)[k]
        out.append(recheck_run(spec, gains, q0[k], p0, duration_s=duration_s, run=int(k), **kw))
    return out
