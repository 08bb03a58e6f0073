"""The formation control law u_i (RECONSTRUCTION E12, section 2), numpy, ENU metres, seconds.

u_i = k_a sum_{j in N_i} f_ij r_ij + k_r sum_{j not in N_i} g_ij r_ij
      - k_v sum_{s in M, i in s} dV_s/dalpha grad_{q_i} alpha_s - k_d p_i          (E12 [I])

with r_ij = q_j - q_i. Agent i needs only the relative positions of its neighbours, of the
other members of its volume tuples and of sensed non-neighbours, plus its own velocity.

Log barrier (pitfall 7.1): for r_ij <= c_ij + eps (eps = ``Gains.barrier_epsilon_m``, at least
1e-6 m) a pair's force is held at its value at r = c + eps, i.e. the maximal repulsion
k (c + eps - d)/((d - c) eps) along the pair's axis. It never becomes NaN, inf or attractive.
Coincident agents (r < 1e-12 m) are separated along the fixed unit vector
:data:`SEPARATION_AXIS`: the lower index is pushed towards -axis, the higher towards +axis.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np

from .potentials import edge_force_magnitude, repulsion_force_magnitude
from .spec import VOLUME_POTENTIALS, FormationSpec, Gains
from .volume import cross, volume_gradients

#: Separation direction for coincident agents (unit vector, ENU), see the module docstring.
SEPARATION_AXIS = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
_TINY = 1e-12


@dataclass(frozen=True)
class ControlTerms:
    """The decomposed acceleration of ONE agent, each (3,) ENU m/s^2 (unsaturated)."""

    edge_attraction: np.ndarray  # neighbour phi terms with r > d (pull together)
    edge_repulsion: np.ndarray  # neighbour phi terms with r < d (push apart), barrier-saturated
    nonneighbour_repulsion: np.ndarray  # psi terms (E8)
    volume: np.ndarray  # signed-volume terms (E9, E10)
    damping: np.ndarray  # -k_d * p_i
    total: np.ndarray  # sum of the above
    min_margin_m: float  # min over sensed agents j of r_ij - c_ij (inf if none)
    barrier_violation: bool  # some potential-carrying pair at r <= c_ij + barrier_epsilon
    missing: tuple[int, ...]  # needed indices (neighbours, tuple partners) whose row was NaN

    @property
    def repulsive(self) -> np.ndarray:
        """edge_repulsion + nonneighbour_repulsion (kept first by :func:`saturate`)."""
        return self.edge_repulsion + self.nonneighbour_repulsion

    @property
    def other(self) -> np.ndarray:
        """edge_attraction + volume + damping (scaled down first by :func:`saturate`)."""
        return self.edge_attraction + self.volume + self.damping


def volume_slope(err_m3: np.ndarray, gains: Gains) -> np.ndarray:
    """dV/dalpha at alpha - alpha* = ``err_m3`` for the chosen volume potential.

    "quadratic" (E10 [I]): V = e^2 -> 2 e.  "pseudo_huber" (E10 variant):
    V = delta^2 (sqrt(1 + (e/delta)^2) - 1) -> e / sqrt(1 + (e/delta)^2), bounded by delta.
    """
    if gains.volume_potential == "quadratic":
        return 2.0 * err_m3
    if gains.volume_potential == "pseudo_huber":
        dl = gains.huber_delta_m3
        return err_m3 / np.sqrt(1.0 + (err_m3 / dl) ** 2)
    raise ValueError(
        f"volume_potential {gains.volume_potential!r} unknown; use one of {VOLUME_POTENTIALS}"
    )


def volume_potential_value(err_m3: np.ndarray, gains: Gains) -> np.ndarray:
    """V(alpha - alpha*) for the chosen volume potential (m^6 for the quadratic)."""
    if gains.volume_potential == "quadratic":
        return err_m3**2
    dl = gains.huber_delta_m3
    return dl**2 * (np.sqrt(1.0 + (err_m3 / dl) ** 2) - 1.0)


# ------------------------------------------------------------ one agent
@dataclass(frozen=True)
class _AgentTable:
    nb: tuple  # ((j, d_ij, c_ij, sign), ...) neighbours
    nn: tuple  # ((j, R_ij, c_ij, sign), ...) non-neighbours with R_ij > c_ij
    tup: tuple  # ((members (4,), slot of i, alpha*), ...) tuples containing i
    others: tuple  # ((j, c_ij), ...) every other agent (for the margin)


_agent_cache: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _agent_table(spec: FormationSpec, i: int) -> _AgentTable:
    per = _agent_cache.get(spec)
    if per is None:
        per = {}
        _agent_cache[spec] = per
    t = per.get(i)
    if t is None:
        c = spec.collision_distance_m[i]
        R = spec.repulsion_range_m[i]
        D = spec.desired_distance_m[i]
        others = [j for j in range(spec.n) if j != i]
        t = _AgentTable(
            nb=tuple(
                (int(j), float(D[j]), float(c[j]), 1.0 if j > i else -1.0)
                for j in spec.neighbours(i)
            ),
            nn=tuple(
                (j, float(R[j]), float(c[j]), 1.0 if j > i else -1.0)
                for j in others
                if not spec.is_edge[i, j] and R[j] > c[j]
            ),
            tup=tuple(
                (tuple(int(v) for v in spec.volumes[s]),
                 int(np.argmax(spec.volumes[s] == i)), float(spec.volumes_m3[s]))
                for s in spec.tuples_of(i)
            ),
            others=tuple((j, float(c[j])) for j in others),
        )
        per[i] = t
    return t


def _units(rel: np.ndarray, r: np.ndarray, sign: np.ndarray) -> np.ndarray:
    """rel / r, or sign * SEPARATION_AXIS where r < 1e-12 (coincident agents)."""
    safe = np.where(r > _TINY, r, 1.0)
    u = rel / safe[..., None]
    return np.where((r > _TINY)[..., None], u, sign[..., None] * SEPARATION_AXIS)


_AX = tuple(float(v) for v in SEPARATION_AXIS)


def _cross(a: tuple, b: tuple) -> tuple:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _sub(a: tuple, b: tuple) -> tuple:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _pair_force(x: tuple, mag: float, sign: float) -> tuple:
    r = math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
    if r > _TINY:
        k = mag / r
        return (k * x[0], k * x[1], k * x[2])
    k = mag * sign
    return (k * _AX[0], k * _AX[1], k * _AX[2])


def agent_control(
    spec: FormationSpec,
    gains: Gains,
    i: int,
    rel_pos_m: np.ndarray,
    velocity_mps: np.ndarray,
) -> ControlTerms:
    """What agent index ``i`` computes (E12): its decomposed acceleration command, ENU m/s^2.

    ``rel_pos_m``: (N, 3), row j = q_j - q_i in ENU metres as agent i senses it; NaN rows are
    unknown/stale (their terms are skipped and, if agent i needs them, listed in ``missing``);
    row i is ignored. Non-neighbours are repelled when r_ij < R_ij (E8). ``velocity_mps``: the
    agent's own ENU velocity. Uses nothing else. (Scalar code: the per-agent sums are small,
    so plain floats beat numpy here; :func:`all_controls` is the vectorised equivalent.)
    """
    t = _agent_table(spec, i)
    rows = np.asarray(rel_pos_m, dtype=float).tolist()
    rows[i] = [0.0, 0.0, 0.0]
    known = [v[0] == v[0] and v[1] == v[1] and v[2] == v[2] for v in rows]  # NaN != NaN
    eps = max(float(gains.barrier_epsilon_m), 1e-6)
    missing: set[int] = set()
    violation = False
    att = [0.0, 0.0, 0.0]
    rep = [0.0, 0.0, 0.0]
    nnr = [0.0, 0.0, 0.0]
    vol = [0.0, 0.0, 0.0]
    ka, kr, kv = float(gains.k_a), float(gains.k_r), float(gains.k_v)

    for j, d, c, sign in t.nb:
        if not known[j]:
            missing.add(j)
            continue
        x = rows[j]
        r = math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
        if r <= c + eps:
            violation = True
        re = r if r > c + eps else c + eps
        mag = ka * (re - d) / ((d - c) * (re - c))
        f = _pair_force(x, mag, sign)
        acc = att if mag > 0 else rep
        acc[0] += f[0]
        acc[1] += f[1]
        acc[2] += f[2]

    if kr != 0.0:
        for j, R, c, sign in t.nn:
            if not known[j]:
                continue
            x = rows[j]
            r = math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
            if r >= R:
                continue
            if r <= c + eps:
                violation = True
            re = r if r > c + eps else c + eps
            mag = min(kr * (re - R) / ((R - c) * (re - c)), 0.0)
            f = _pair_force(x, mag, sign)
            nnr[0] += f[0]
            nnr[1] += f[1]
            nnr[2] += f[2]

    for members, slot, a_star in t.tup:
        if not all(known[v] for v in members):
            missing.update(v for v in members if not known[v])
            continue
        if kv == 0.0:
            continue
        Xa, Xb, Xc, Xm = (rows[v] for v in members)
        ab, ac, am = _sub(Xb, Xa), _sub(Xc, Xa), _sub(Xm, Xa)
        cr = _cross(ac, am)
        alpha = (ab[0] * cr[0] + ab[1] * cr[1] + ab[2] * cr[2]) / 6.0
        if slot == 0:
            g = _cross(_sub(Xm, Xb), _sub(Xc, Xb))
        elif slot == 1:
            g = cr
        elif slot == 2:
            g = _cross(am, ab)
        else:
            g = _cross(ab, ac)
        w = -kv * float(volume_slope(alpha - a_star, gains)) / 6.0
        vol[0] += w * g[0]
        vol[1] += w * g[1]
        vol[2] += w * g[2]

    margin = math.inf
    for j, c in t.others:
        if known[j]:
            x = rows[j]
            m = math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2]) - c
            if m < margin:
                margin = m
    damp = -float(gains.k_d) * np.asarray(velocity_mps, dtype=float)
    att_a, rep_a, nnr_a, vol_a = np.array(att), np.array(rep), np.array(nnr), np.array(vol)
    return ControlTerms(
        edge_attraction=att_a,
        edge_repulsion=rep_a,
        nonneighbour_repulsion=nnr_a,
        volume=vol_a,
        damping=damp,
        total=att_a + rep_a + nnr_a + vol_a + damp,
        min_margin_m=margin,
        barrier_violation=violation,
        missing=tuple(sorted(missing)),
    )


# ------------------------------------------------------------ saturation
def saturate_parts(
    repulsive: np.ndarray, other: np.ndarray, max_accel_mps2: float
) -> np.ndarray:
    """Priority saturation of (..., 3) accelerations, vectorised (see :func:`saturate`).

    If |repulsive| >= max: repulsive scaled to max (direction kept). Else repulsive +
    s * other with the largest s in [0, 1] such that the norm is <= max.
    """
    rep = np.asarray(repulsive, float)
    oth = np.asarray(other, float)
    amax = float(max_accel_mps2)
    nr2 = np.einsum("...k,...k->...", rep, rep)
    no2 = np.einsum("...k,...k->...", oth, oth)
    ro = np.einsum("...k,...k->...", rep, oth)
    nr = np.sqrt(nr2)
    # largest s >= 0 with |rep + s oth|^2 = amax^2 (rep inside the ball so a root exists)
    disc = np.maximum(ro**2 - no2 * (nr2 - amax**2), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(no2 > 0, (-ro + np.sqrt(disc)) / no2, 1.0)
    s = np.clip(s, 0.0, 1.0)
    inside = rep + s[..., None] * oth
    scale = np.where(nr > amax, amax / np.where(nr > 0, nr, 1.0), 1.0)
    return np.where((nr >= amax)[..., None], rep * scale[..., None], inside)


def saturate(terms: ControlTerms, max_accel_mps2: float) -> np.ndarray:
    """Priority saturation of one agent's command to |u| <= max_accel_mps2 (ENU m/s^2).

    The repulsive parts (edge_repulsion + nonneighbour_repulsion) are kept first, clipped to
    the limit only if they alone exceed it; attraction + volume + damping are scaled down by a
    common factor to fit in what is left. The repulsion is never scaled down to make room for
    the other terms (plain norm clipping would, RECONSTRUCTION 5.4).
    """
    return saturate_parts(terms.repulsive, terms.other, max_accel_mps2)


def clip_norm(u: np.ndarray, max_accel_mps2: float) -> np.ndarray:
    """Plain saturation: scale (..., 3) vectors with norm > max down to max (for comparison)."""
    u = np.asarray(u, float)
    n = np.linalg.norm(u, axis=-1, keepdims=True)
    return u * np.minimum(1.0, max_accel_mps2 / np.where(n > 0, n, 1.0))


# ------------------------------------------------------------ all agents, many runs
@dataclass(frozen=True)
class _BatchTable:
    ei: np.ndarray
    ej: np.ndarray
    ed: np.ndarray
    ec: np.ndarray
    B_e: np.ndarray  # (N, E)
    ni: np.ndarray
    nj: np.ndarray
    nR: np.ndarray
    nc: np.ndarray
    B_n: np.ndarray  # (N, P)
    tup: np.ndarray  # (L, 4)
    alpha: np.ndarray
    B_v: np.ndarray  # (N, 4L)


_batch_cache: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _incidence(n: int, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    B = np.zeros((n, len(i)))
    B[i, np.arange(len(i))] = 1.0
    B[j, np.arange(len(i))] = -1.0
    return B


def _batch_table(spec: FormationSpec) -> _BatchTable:
    t = _batch_cache.get(spec)
    if t is None:
        n = spec.n
        C = spec.collision_distance_m
        ei, ej = spec.edges[:, 0], spec.edges[:, 1]
        pr = spec.pairs
        sel = np.array(
            [not spec.is_edge[a, b] and spec.repulsion_range_m[a, b] > C[a, b] for a, b in pr],
            bool,
        ).reshape(-1)
        pn = pr[sel].reshape(-1, 2)
        ni, nj = pn[:, 0], pn[:, 1]
        tup = spec.volumes
        L = len(tup)
        B_v = np.zeros((n, 4 * L))
        for v in range(4):
            B_v[tup[:, v], v * L + np.arange(L)] = 1.0
        t = _BatchTable(
            ei=ei, ej=ej, ed=spec.distances_m, ec=C[ei, ej], B_e=_incidence(n, ei, ej),
            ni=ni, nj=nj, nR=spec.repulsion_range_m[ni, nj], nc=C[ni, nj],
            B_n=_incidence(n, ni, nj),
            tup=tup, alpha=spec.volumes_m3, B_v=B_v,
        )
        _batch_cache[spec] = t
    return t


#: one-hot scatters with more columns than this are summed with bincount (O(K) per run)
#: instead of the dense (N, K) matmul (O(N K)): large formations only
SCATTER_DENSE_MAX_K = 512
_SCATTER_IDX: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # id(B) -> (B, row of each column)


def _scatter(B: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(N, K) @ (..., K, 3) -> (..., N, 3) for a one-hot B (column k has its 1 at row
    idx[k]); above SCATTER_DENSE_MAX_K columns by bincount on idx, the same sums."""
    n, k = B.shape
    if k <= SCATTER_DENSE_MAX_K:
        return np.matmul(B, F)
    key = id(B)
    hit = _SCATTER_IDX.get(key)
    if hit is None or hit[0] is not B:
        if len(_SCATTER_IDX) > 64:
            _SCATTER_IDX.clear()
        hit = _SCATTER_IDX[key] = (B, np.argmax(B, axis=0))
    idx = hit[1]
    lead = F.shape[:-2]
    runs = int(np.prod(lead)) if lead else 1
    Ff = np.ascontiguousarray(F).reshape(runs, k, 3)
    flat = (np.arange(runs)[:, None] * n + idx[None, :]).ravel()
    out = np.stack([np.bincount(flat, weights=Ff[..., c].ravel(), minlength=runs * n)
                    for c in range(3)], axis=-1)
    return out.reshape(*lead, n, 3)


def all_control_parts(
    spec: FormationSpec, gains: Gains, q: np.ndarray, p: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(repulsive, other) accelerations of every agent, each (..., N, 3) ENU m/s^2.

    repulsive = edge repulsion + non-neighbour repulsion, other = edge attraction + volume +
    damping; their sum is :func:`all_controls`. ``q``, ``p``: (..., N, 3) positions (m) and
    velocities (m/s); the leading axes (e.g. runs) broadcast. Same barrier rule as
    :func:`agent_control`.
    """
    t = _batch_table(spec)
    q = np.asarray(q, float)
    eps = gains.barrier_epsilon_m
    shape = q.shape
    rep = np.zeros(shape)
    oth = -gains.k_d * np.asarray(p, float)
    if len(t.ei):
        x = q[..., t.ej, :] - q[..., t.ei, :]
        r = np.sqrt(np.einsum("...k,...k->...", x, x))
        mag = gains.k_a * edge_force_magnitude(r, t.ed, t.ec, eps)
        F = mag[..., None] * _units(x, r, np.ones_like(r))
        neg = (mag < 0)[..., None]
        rep = rep + _scatter(t.B_e, np.where(neg, F, 0.0))
        oth = oth + _scatter(t.B_e, np.where(neg, 0.0, F))
    if len(t.ni) and gains.k_r != 0.0:
        x = q[..., t.nj, :] - q[..., t.ni, :]
        r = np.sqrt(np.einsum("...k,...k->...", x, x))
        mag = gains.k_r * repulsion_force_magnitude(r, t.nR, t.nc, eps)
        rep = rep + _scatter(t.B_n, mag[..., None] * _units(x, r, np.ones_like(r)))
    if len(t.tup) and gains.k_v != 0.0:
        qa, qb, qc, qm = (q[..., t.tup[:, v], :] for v in range(4))
        g = volume_gradients(qa, qb, qc, qm)
        a_now = np.einsum("...k,...k->...", qb - qa, cross(qc - qa, qm - qa)) / 6.0
        w = -gains.k_v * volume_slope(a_now - t.alpha, gains)
        G = np.concatenate([w[..., None] * gv for gv in g], axis=-2)
        oth = oth + _scatter(t.B_v, G)
    return rep, oth


def all_controls(spec: FormationSpec, gains: Gains, q: np.ndarray, p: np.ndarray) -> np.ndarray:
    """u for every agent (E12), (..., N, 3) ENU m/s^2, from q, p (..., N, 3) (m, m/s).

    Vectorised over agents and any leading axes (runs); equals :func:`agent_control` applied
    to each agent with exact relative positions (unsaturated ``total``).
    """
    rep, oth = all_control_parts(spec, gains, q, p)
    return rep + oth


def potential(spec: FormationSpec, gains: Gains, q: np.ndarray) -> np.ndarray:
    """Total potential P(q) of E11, (...) from q (..., N, 3); +inf if a potential pair r <= c."""
    from .potentials import phi, psi

    t = _batch_table(spec)
    q = np.asarray(q, float)
    P = np.zeros(q.shape[:-2])
    if len(t.ei):
        r = np.linalg.norm(q[..., t.ej, :] - q[..., t.ei, :], axis=-1)
        P = P + gains.k_a * phi(r, t.ed, t.ec).sum(axis=-1)
    if len(t.ni):
        r = np.linalg.norm(q[..., t.nj, :] - q[..., t.ni, :], axis=-1)
        P = P + gains.k_r * psi(r, t.nR, t.nc).sum(axis=-1)
    if len(t.tup):
        qa, qb, qc, qm = (q[..., t.tup[:, v], :] for v in range(4))
        a_now = np.einsum("...k,...k->...", qb - qa, cross(qc - qa, qm - qa)) / 6.0
        P = P + gains.k_v * volume_potential_value(a_now - t.alpha, gains).sum(axis=-1)
    return P


# ------------------------------------------------------------ every agent from its own view
@dataclass(frozen=True)
class _ViewTable:
    ea: np.ndarray  # directed edges a -> b (a feels b): a, b, d, c, coincident sign
    eb: np.ndarray
    ed: np.ndarray
    ec: np.ndarray
    es: np.ndarray
    B_e: np.ndarray  # (N, 2E') scatter onto a
    na: np.ndarray  # directed non-neighbour pairs
    nb: np.ndarray
    nR: np.ndarray
    nc: np.ndarray
    ns: np.ndarray
    B_n: np.ndarray
    tup: np.ndarray  # (K, 4) tuples, one row per (tuple, slot) with the slot's agent in rows
    slot: np.ndarray  # (K,)
    alpha: np.ndarray  # (K,)
    B_v: np.ndarray  # (N, K)


_view_cache: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _view_table(spec: FormationSpec, rows: tuple[int, ...] | None) -> _ViewTable:
    per = _view_cache.get(spec)
    if per is None:
        per = {}
        _view_cache[spec] = per
    vt = per.get(rows)
    if vt is None:
        t = _batch_table(spec)
        n = spec.n
        keep = np.ones(n, bool) if rows is None else np.isin(np.arange(n), rows)

        def directed(i, j, *cols):
            a = np.concatenate([i, j])
            b = np.concatenate([j, i])
            sg = np.concatenate([np.ones(len(i)), -np.ones(len(i))])
            m = keep[a] if len(a) else np.zeros(0, bool)
            return (a[m], b[m], *(np.concatenate([c, c])[m] for c in cols), sg[m])

        ea, eb, ed, ec, es = directed(t.ei, t.ej, t.ed, t.ec)
        na, nb, nR, nc, ns = directed(t.ni, t.nj, t.nR, t.nc)
        L = len(t.tup)
        tup = np.repeat(t.tup, 4, axis=0).reshape(-1, 4) if L else np.zeros((0, 4), int)
        slot = np.tile(np.arange(4), L)
        alpha = np.repeat(t.alpha, 4)
        me = tup[np.arange(len(tup)), slot] if L else np.zeros(0, int)
        m = keep[me] if L else np.zeros(0, bool)
        vt = _ViewTable(
            ea=ea, eb=eb, ed=ed, ec=ec, es=es, B_e=_onehot(n, ea),
            na=na, nb=nb, nR=nR, nc=nc, ns=ns, B_n=_onehot(n, na),
            tup=tup[m], slot=slot[m], alpha=alpha[m], B_v=_onehot(n, me[m]),
        )
        per[rows] = vt
    return vt


def view_control_parts(
    spec: FormationSpec,
    gains: Gains,
    q_own: np.ndarray,
    q_seen: np.ndarray,
    v_own: np.ndarray | None = None,
    v_seen: np.ndarray | None = None,
    rows: tuple[int, ...] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(repulsive, restoring) of every agent from ITS OWN view, each (..., N, 3) ENU m/s^2.

    Agent i uses r_ij = q_seen_j - q_own_i: its own position ``q_own[..., i]`` (e.g. its
    current estimate) and the others' as it last received them, ``q_seen`` (e.g. delayed
    estimates). With ``q_seen = q_own`` this equals :func:`all_control_parts` without damping.
    Row i equals :func:`agent_control` of agent i on those relative positions (no damping):
    repulsive = edge repulsion + non-neighbour repulsion, restoring = edge attraction +
    volume. ``q_own``, ``q_seen``: (..., N, 3) m; leading axes broadcast (runs). A NaN row of
    ``q_seen`` is an agent not seen: its pair and tuple terms are dropped (as
    :func:`agent_control` drops them). ``rows``: compute only these agents' rows (the others
    are zero): one companion computes its own row.
    ``v_own``, ``v_seen`` (m/s, same layout) are used only with ``gains.volume_lead_s`` > 0:
    each volume error is then taken at alpha + lead * d(alpha)/dt, with d(alpha)/dt from the
    velocities as the agent sees them (a lead on the volume term, ours, not the paper's).
    """
    vt = _view_table(spec, None if rows is None else tuple(sorted(int(r) for r in rows)))
    qo = np.asarray(q_own, float)
    qs = np.asarray(q_seen, float)
    eps = gains.barrier_epsilon_m
    shape = np.broadcast_shapes(qo.shape, qs.shape)
    rep = np.zeros(shape)
    res = np.zeros(shape)
    if len(vt.ea):
        x = qs[..., vt.eb, :] - qo[..., vt.ea, :]  # what agent a sees of b
        r = np.sqrt(np.einsum("...k,...k->...", x, x))
        mag = gains.k_a * edge_force_magnitude(r, vt.ed, vt.ec, eps)
        F = mag[..., None] * _units(x, r, np.broadcast_to(vt.es, r.shape))
        F = np.where(np.isfinite(F), F, 0.0)  # unknown (NaN) agents: terms dropped
        neg = (mag < 0)[..., None]
        rep += _scatter(vt.B_e, np.where(neg, F, 0.0))
        res += _scatter(vt.B_e, np.where(neg, 0.0, F))
    if len(vt.na) and gains.k_r != 0.0:
        x = qs[..., vt.nb, :] - qo[..., vt.na, :]
        r = np.sqrt(np.einsum("...k,...k->...", x, x))
        mag = gains.k_r * repulsion_force_magnitude(r, vt.nR, vt.nc, eps)
        F = mag[..., None] * _units(x, r, np.broadcast_to(vt.ns, r.shape))
        rep += _scatter(vt.B_n, np.where(np.isfinite(F), F, 0.0))
    lead = float(gains.volume_lead_s)
    if lead > 0.0 and (v_own is None or v_seen is None):
        raise ValueError("view_control_parts: volume_lead_s > 0 needs v_own and v_seen")
    if len(vt.tup) and gains.k_v != 0.0:
        k = np.arange(len(vt.tup))
        me = vt.tup[k, vt.slot]
        X = [qs[..., vt.tup[:, v], :] - qo[..., me, :] for v in range(4)]
        own = [(vt.slot == v)[:, None] for v in range(4)]
        X = [np.where(own[v], 0.0, X[v]) for v in range(4)]
        grads = volume_gradients(*X)
        g = sum(np.where(own[v], grads[v], 0.0) for v in range(4))
        a_now = np.einsum("...k,...k->...", X[1] - X[0], cross(X[2] - X[0], X[3] - X[0]))
        err = a_now / 6.0 - vt.alpha
        if lead > 0.0:
            vo = np.asarray(v_own, float)
            vs = np.asarray(v_seen, float)
            V = [np.where(own[v], vo[..., me, :], vs[..., vt.tup[:, v], :]) for v in range(4)]
            rate = sum(np.einsum("...k,...k->...", grads[v], V[v]) for v in range(4))
            err = err + lead * np.nan_to_num(rate)
        w = -gains.k_v * volume_slope(err, gains)
        G = w[..., None] * g
        res += _scatter(vt.B_v, np.where(np.isfinite(G), G, 0.0))
    return rep, res


def _onehot(n: int, idx: np.ndarray) -> np.ndarray:
    """(N, K) matrix with a 1 at (idx[k], k): scatters K per-item vectors onto N agents."""
    B = np.zeros((n, len(idx)))
    B[idx, np.arange(len(idx))] = 1.0
    return B


def pair_force_jacobians(
    spec: FormationSpec, gains: Gains, q: np.ndarray, h_m: float = 1e-6
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The pair terms of :func:`view_control_parts` linearised at positions ``q`` (N, 3) ENU m:
    for the directed edges and (with k_r != 0) the directed non-neighbour pairs, ``(a, b, J)``
    with J (P, 3, 3) = d F_ab / d x_ab, F_ab the force (m/s^2) of b on a and x_ab = q_b - q_a
    (central differences of step ``h_m`` on x). The pair part of d u_a / d q_b is J_ab and of
    d u_a / d q_a it is -sum_b J_ab: O(pairs) work, where differencing the whole law costs
    O(N x pairs). The volume terms are not included."""
    vt = _view_table(spec, None)
    q = np.asarray(q, float)
    eps = gains.barrier_epsilon_m
    out = []
    terms = [(vt.ea, vt.eb, lambda r: gains.k_a * edge_force_magnitude(r, vt.ed, vt.ec, eps),
              vt.es)]
    if gains.k_r != 0.0:
        terms.append((vt.na, vt.nb,
                      lambda r: gains.k_r * repulsion_force_magnitude(r, vt.nR, vt.nc, eps),
                      vt.ns))
    for a, b, magnitude, sign in terms:
        if not len(a):
            continue
        x0 = q[b] - q[a]

        def force(x: np.ndarray, magnitude=magnitude, sign=sign) -> np.ndarray:
            r = np.sqrt(np.einsum("...k,...k->...", x, x))
            F = magnitude(r)[..., None] * _units(x, r, sign)
            return np.where(np.isfinite(F), F, 0.0)

        J = np.empty((len(a), 3, 3))
        for c in range(3):
            xp, xm = x0.copy(), x0.copy()
            xp[:, c] += h_m
            xm[:, c] -= h_m
            J[:, :, c] = (force(xp) - force(xm)) / (2.0 * h_m)
        out.append((a, b, J))
    return out


def volume_term_jacobian(
    spec: FormationSpec, gains: Gains, q: np.ndarray, wrt: str = "q", h: float = 1e-6
) -> np.ndarray:
    """(3N, 3N) Jacobian of the volume terms of :func:`view_control_parts` (every agent's own
    view, ``q_seen = q_own = q``, at rest) w.r.t. every position (``wrt = "q"``, 1/s^2) or
    velocity (``"p"``, 1/s: the volume lead) coordinate; rows and columns agent-major, ENU.

    ``q``: (N, 3) ENU m. Central differences of step ``h`` (m or m/s), each (tuple, slot) term
    differenced on the 12 coordinates of its own four agents only: O(tuples), where
    differencing the whole law costs O(N x tuples). The same numbers as differencing the law
    (the terms of other tuples cancel exactly there), up to the order of the final sums."""
    if wrt not in ("q", "p"):
        raise ValueError(f"volume_term_jacobian: wrt must be 'q' or 'p', not {wrt!r}")
    n = spec.n
    J = np.zeros((3 * n, 3 * n))
    vt = _view_table(spec, None)
    if not len(vt.tup) or gains.k_v == 0.0:
        return J
    q = np.asarray(q, float)
    R = len(vt.tup)
    d = np.zeros((24, 4, 3))  # perturbation 2 * (3 v + c) + (0: +h, 1: -h)
    for v in range(4):
        for c in range(3):
            d[2 * (3 * v + c), v, c] = h
            d[2 * (3 * v + c) + 1, v, c] = -h
    P0 = q[vt.tup]  # (R, 4, 3)
    if wrt == "q":
        P = P0[:, None] + d[None]  # (R, 24, 4, 3)
        V = np.zeros_like(P)
    else:
        P = np.broadcast_to(P0[:, None], (R, 24, 4, 3))
        V = np.broadcast_to(d[None], (R, 24, 4, 3))
    r = np.arange(R)
    mine = P[r, :, vt.slot]  # (R, 24, 3) the own position
    own = [(vt.slot == v)[:, None, None] for v in range(4)]
    X = [np.where(own[v], 0.0, P[:, :, v] - mine) for v in range(4)]
    grads = volume_gradients(*X)
    g = sum(np.where(own[v], grads[v], 0.0) for v in range(4))
    a_now = np.einsum("...k,...k->...", X[1] - X[0], cross(X[2] - X[0], X[3] - X[0]))
    err = a_now / 6.0 - vt.alpha[:, None]
    lead = float(gains.volume_lead_s)
    if lead > 0.0:
        rate = sum(np.einsum("...k,...k->...", grads[v], V[:, :, v]) for v in range(4))
        err = err + lead * np.nan_to_num(rate)
    w = -gains.k_v * volume_slope(err, gains)
    G = w[..., None] * g
    G = np.where(np.isfinite(G), G, 0.0).reshape(R, 12, 2, 3)
    vals = (G[:, :, 0] - G[:, :, 1]) / (2.0 * h)  # (R, 12, 3): d G_row / d (agent v, coord c)
    me = vt.tup[r, vt.slot]
    rows = 3 * me[:, None, None] + np.arange(3)[None, None, :]  # (R, 1, 3)
    cols = (3 * vt.tup[:, :, None] + np.arange(3)[None, None, :]).reshape(R, 12, 1)
    np.add.at(J, (rows, cols), vals)
    return J
