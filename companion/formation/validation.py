"""Validation of a formation and its gains: precise one-line errors, warnings and notes.

Errors name the agents/edge involved and the fix; a caller (the mission loader) prefixes the
file and field. Geometry in metres, volumes in m^3. Checks (RECONSTRUCTION references):
gains; d_ij > c_ij (E5); non-neighbour R_ij (E8, A2); connectivity (A1); triangle
inequalities and a least-squares 3-D realisation of the distances (A3); volume tuples
(degenerate, Cayley-Menger consistency with their six distances, joint realisability);
rigidity (rank of the rigidity matrix extended by the volume rows, at a generic
configuration, must be 3N-6); warnings for d/c < sqrt(3) (7.2) and k_v/k_a below the known
spurious-minimum threshold (7.2) and for a volume tuple with no face of edges (it pins no
fold); notes when more than one shape can satisfy the constraints
(5.2, 7.4).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from .spec import DEGENERATE_FRACTION, VOLUME_POTENTIALS, FormationSpec, Gains
from .volume import cayley_menger_volume_sq, regular_tetrahedron_volume, signed_volume

#: Known k_v/k_a thresholds for the regular K4 tetrahedron with d = 2 m, quadratic V
#: (RECONSTRUCTION 7.2): {d/c: threshold}. A spurious stable minimum exists below them.
QUADRATIC_THRESHOLDS_D2 = {2.0: 1.286, 4.0: 0.329}
#: Known k_v (k_a = 1) thresholds for the pseudo-Huber V at d = 2 m, d/c = 2: {delta: threshold}.
HUBER_THRESHOLDS_D2_DC2 = {0.5: 7.91, 1.0: 4.54, 2.0: 3.18}

SQRT3 = float(np.sqrt(3.0))
#: A least-squares realisation counts as exact when every distance residual (and volume
#: residual / d_max^2) is below this fraction of the largest d_ij: tolerant of constraints
#: typed with 4 significant digits, strict enough to catch real contradictions (2 mm at 2 m).
REALISE_TOL = 1e-3
#: A non-rigid formation's error suggests an edge; at most this many missing pairs are tried.
HINT_PAIRS_MAX = 60


@dataclass
class ValidationReport:
    """Outcome of :func:`validate`. ``ok`` iff there is no error."""

    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    rigid: bool = False
    realisable: bool = False
    unique_shape_note: str | None = None
    rigidity_rank: int = 0
    rigidity_required: int = 0
    spurious_threshold: float | None = None  # known/interpolated k_v/k_a threshold, if any
    realisation_enu_m: np.ndarray | None = None

    @property
    def ok(self) -> bool:
        """True when there are no errors (warnings and notes allowed)."""
        return not self.errors


def _lbl(spec: FormationSpec, *idx: int) -> str:
    return "(" + ", ".join(str(spec.ids[i]) for i in idx) + ")"


def required_rank(n: int) -> int:
    """Rank of the rigidity matrix of a rigid framework of n points in 3-D."""
    return {1: 0, 2: 1}.get(n, 3 * n - 6)


def rigidity_matrix(spec: FormationSpec, x: np.ndarray, volumes: bool = True) -> np.ndarray:
    """Rows: d(r_e^2)/dx for every edge, and (optionally) d(alpha_s)/dx for every tuple."""
    return _rigidity_sparse(spec, x, volumes).toarray()


def _rigidity_sparse(spec: FormationSpec, x: np.ndarray, volumes: bool = True):  # noqa: ANN202
    """:func:`rigidity_matrix` as a scipy.sparse CSR matrix (6 entries per edge row, 12 per
    volume row): O(E + T) memory instead of O((E + T) N)."""
    from scipy import sparse

    n = spec.n
    x = np.asarray(x, float)
    e = np.asarray(spec.edges, int).reshape(-1, 2)
    ne = len(e)
    rows = [np.repeat(np.arange(ne), 6)]
    cols = [(3 * e[:, [0, 0, 0, 1, 1, 1]] + np.array([0, 1, 2, 0, 1, 2])).ravel()]
    dx = x[e[:, 0]] - x[e[:, 1]]
    vals = [np.hstack([dx, -dx]).ravel()]
    nrow = ne
    if volumes and len(spec.volumes):
        from .volume import volume_gradients

        t = np.asarray(spec.volumes, int)
        g = volume_gradients(*(x[t[:, v]] for v in range(4)))  # 4 x (T, 3)
        nt = len(t)
        rows.append(np.repeat(np.arange(ne, ne + nt), 12))
        cols.append((3 * np.repeat(t, 3, axis=1) + np.tile([0, 1, 2], 4)).ravel())
        vals.append(np.stack(g, axis=1).reshape(nt, 12).ravel())
        nrow += nt
    return sparse.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(nrow, 3 * n),
    )  # duplicate (row, col) entries (none here) would be summed


#: rigidity matrices with more cells than this get their rank from the Gram matrix (below)
DENSE_RANK_MAX_CELLS = 200_000
#: with the Gram matrix, singular values below this fraction of the largest count as zero
GRAM_RANK_RTOL = 1e-5


def _rank(m, tol: float = 1e-8) -> int:  # noqa: ANN001
    """Numerical rank of a sparse (R, C) rigidity matrix: singular values > ``tol`` (dense
    SVD) when R C <= DENSE_RANK_MAX_CELLS, else the eigenvalues of the sparse Gram matrix
    m^T m (C x C, O(nnz) to form): singular values above max(tol, GRAM_RANK_RTOL x the
    largest) count (the Gram matrix resolves about 1.5e-7 x the largest, so the threshold
    stays 60x above its rounding; generic configurations sit far above it)."""
    r, c = m.shape
    if r == 0 or c == 0:
        return 0
    if r * c <= DENSE_RANK_MAX_CELLS:
        return int(np.linalg.matrix_rank(m.toarray(), tol=tol))
    gram = np.asarray((m.T @ m).toarray())
    w = np.linalg.eigvalsh(gram)
    sv = np.sqrt(np.clip(w, 0.0, None))
    return int(np.count_nonzero(sv > max(tol, GRAM_RANK_RTOL * float(sv.max()))))


def _generic_rank(spec: FormationSpec, volumes: bool, extra: tuple[int, int] | None = None) -> int:
    from scipy import sparse

    rng = np.random.default_rng(12345)
    best = 0
    for _ in range(3):
        x = rng.normal(size=(spec.n, 3))
        m = _rigidity_sparse(spec, x, volumes)
        if extra is not None:
            i, j = extra
            row = np.zeros((spec.n, 3))
            row[i], row[j] = x[i] - x[j], x[j] - x[i]
            m = sparse.vstack([m, sparse.csr_matrix(row.reshape(1, -1))]).tocsr()
        best = max(best, _rank(m))
    return best


def _components(spec: FormationSpec) -> list[list[int]]:
    seen = [-1] * spec.n
    comps: list[list[int]] = []
    for s in range(spec.n):
        if seen[s] >= 0:
            continue
        stack, comp = [s], []
        seen[s] = len(comps)
        while stack:
            a = stack.pop()
            comp.append(a)
            for b in spec.neighbours(a):
                if seen[b] < 0:
                    seen[b] = len(comps)
                    stack.append(int(b))
        comps.append(sorted(comp))
    return comps


def _mds(dist: np.ndarray) -> np.ndarray:
    n = len(dist)
    J = np.eye(n) - 1.0 / n
    G = -0.5 * J @ (dist**2) @ J
    w, v = np.linalg.eigh(G)
    w, v = w[::-1][:3], v[:, ::-1][:, :3]
    x = v * np.sqrt(np.maximum(w, 0.0))
    if x.shape[1] < 3:
        x = np.hstack([x, np.zeros((n, 3 - x.shape[1]))])
    return x


def _shortest_paths(spec: FormationSpec) -> np.ndarray:
    D = np.where(spec.is_edge, spec.desired_distance_m, np.inf)
    np.fill_diagonal(D, 0.0)
    for k in range(spec.n):
        D = np.minimum(D, D[:, k : k + 1] + D[k : k + 1, :])
    finite = np.isfinite(D)
    return np.where(finite, D, D[finite].max() if finite.any() else 1.0)


def _residuals(spec, x, scale, volumes):
    ei, ej = spec.edges[:, 0], spec.edges[:, 1]
    diff = x[ej] - x[ei]
    r = np.linalg.norm(diff, axis=1)
    res = [r - spec.distances_m]
    jac = np.zeros((len(ei), spec.n, 3))
    u = diff / np.maximum(r, 1e-12)[:, None]
    jac[np.arange(len(ei)), ei] = -u
    jac[np.arange(len(ei)), ej] = u
    jacs = [jac.reshape(len(ei), -1)]
    if volumes and len(spec.volumes):
        from .volume import volume_gradients

        vj = np.zeros((len(spec.volumes), spec.n, 3))
        al = []
        for k, t in enumerate(spec.volumes):
            pts = [x[v] for v in t]
            al.append(float(signed_volume(*pts)))
            for v, gv in zip(t, volume_gradients(*pts), strict=True):
                vj[k, v] += gv / scale**2
        res.append((np.array(al) - spec.volumes_m3) / scale**2)
        jacs.append(vj.reshape(len(spec.volumes), -1))
    return np.concatenate(res), np.vstack(jacs)


def _lm(spec, x0, scale, volumes, iters=200):
    x = x0.copy()
    res, J = _residuals(spec, x, scale, volumes)
    cost = float(res @ res)
    lam = 1e-3
    for _ in range(iters):
        if cost < 1e-24 * scale**2:
            break
        A = J.T @ J
        g = J.T @ res
        step = np.linalg.solve(A + lam * (np.diag(np.diag(A)) + 1e-9 * np.eye(len(A))), -g)
        xn = x + step.reshape(x.shape)
        rn, Jn = _residuals(spec, xn, scale, volumes)
        cn = float(rn @ rn)
        if cn < cost:
            x, res, J, cost = xn, rn, Jn, cn
            lam = max(lam / 3.0, 1e-12)
        else:
            lam *= 4.0
            if lam > 1e12:
                break
    return x, res


def realise(
    spec: FormationSpec, volumes: bool = True, tol: float = 1e-3, seed: int = 0
) -> np.ndarray | None:
    """A configuration (N, 3) ENU m meeting every distance (and volume) to ``tol`` relative,
    or None if none was found (least squares from an MDS start plus seeded restarts).

    Returns ``spec.target_enu_m`` when the spec has a target shape.
    """
    if spec.target_enu_m is not None:
        return np.array(spec.target_enu_m, float)
    x, res = _best_embedding(spec, volumes, seed)
    scale = float(np.max(spec.distances_m)) if len(spec.distances_m) else 1.0
    return x if np.max(np.abs(res), initial=0.0) <= tol * scale else None


def _best_embedding(spec: FormationSpec, volumes: bool, seed: int = 0):
    scale = float(np.max(spec.distances_m)) if len(spec.distances_m) else 1.0
    rng = np.random.default_rng(seed)
    x0 = _mds(_shortest_paths(spec)) + 1e-3 * scale * rng.normal(size=(spec.n, 3))
    best = None
    for attempt in range(12):
        start = x0 if attempt == 0 else rng.normal(scale=scale, size=(spec.n, 3))
        x, res = _lm(spec, start, scale, volumes)
        worst = float(np.max(np.abs(res), initial=0.0))
        if best is None or worst < best[2]:
            best = (x, res, worst)
        if worst <= 1e-9 * scale:
            break
    return best[0], best[1]


def _spurious_threshold(spec: FormationSpec, gains: Gains) -> tuple[float | None, str]:
    """(threshold on k_v/k_a, explanation) for a regular K4 target, else (None, why unknown)."""
    unknown = (
        "the spurious-minimum threshold of k_v/k_a is only known for a regular 4-agent "
        "tetrahedron (RECONSTRUCTION 7.2); it is unknown for this formation"
    )
    if spec.n != 4 or len(spec.edges) != 6 or len(spec.volumes) != 1:
        return None, unknown
    d = spec.distances_m
    c = spec.collision_distance_m[spec.edges[:, 0], spec.edges[:, 1]]
    if np.ptp(d) > 0.01 * d.mean() or np.ptp(c) > 0.01 * c.mean():
        return None, unknown
    dm, cm = float(d.mean()), float(c.mean())
    ratio = dm / cm if cm > 0 else np.inf
    scale = (2.0 / dm) ** 6  # V scales as d^6 while phi is scale-free (exact scaling)
    if gains.volume_potential == "quadratic":
        lo, hi = 2.0, 4.0
        if abs(ratio - lo) < 0.01 * lo:
            return QUADRATIC_THRESHOLDS_D2[lo] * scale, "known (d/c = 2)"
        if abs(ratio - hi) < 0.01 * hi:
            return QUADRATIC_THRESHOLDS_D2[hi] * scale, "known (d/c = 4)"
        if lo < ratio < hi:
            a, b = np.log(QUADRATIC_THRESHOLDS_D2[lo]), np.log(QUADRATIC_THRESHOLDS_D2[hi])
            th = float(np.exp(a + (b - a) * (ratio - lo) / (hi - lo)))
            return th * scale, f"interpolated between d/c = 2 and 4 (d/c = {ratio:.3g})"
        return None, (
            f"the spurious-minimum threshold is known only for d/c in [2, 4] "
            f"(RECONSTRUCTION 7.2); unknown for d/c = {ratio:.3g}"
        )
    if abs(ratio - 2.0) < 0.02:
        delta = gains.huber_delta_m3 * (2.0 / dm) ** 3
        for dl, th in HUBER_THRESHOLDS_D2_DC2.items():
            if abs(delta - dl) < 0.01 * dl:
                return th * scale, f"known (pseudo-Huber, d/c = 2, delta = {dl:g} at d = 2)"
    return None, (
        "the pseudo-Huber spurious-minimum threshold is known only for d/c = 2 and "
        "delta/d^3 in {0.5, 1, 2}/8 (RECONSTRUCTION 7.2); unknown here"
    )


@dataclass
class _Findings:
    """The one-line errors, warnings and notes of one check, in the order it found them."""

    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def add_to(self, rep: ValidationReport) -> None:
        """Append these findings to ``rep``'s lists."""
        rep.errors.extend(self.errors)
        rep.warnings.extend(self.warnings)
        rep.notes.extend(self.notes)


def _check_gains(gains: Gains) -> _Findings:
    """Finite, positive gains; a known volume potential; positive delta and barrier epsilon."""
    f = _Findings()
    for name in ("k_a", "k_r", "k_v", "k_d", "huber_delta_m3", "barrier_epsilon_m"):
        v = getattr(gains, name)
        if not np.isfinite(v):
            f.errors.append(f"gain {name} = {v} is not finite; give a finite number")
    if gains.k_a <= 0:
        f.errors.append(f"gain k_a = {gains.k_a:g} must be > 0 (edge potential gain)")
    if gains.k_d <= 0:
        f.errors.append(f"gain k_d = {gains.k_d:g} must be > 0 (damping; E13 needs it)")
    for name in ("k_r", "k_v"):
        if getattr(gains, name) < 0:
            f.errors.append(f"gain {name} = {getattr(gains, name):g} must be >= 0")
    if gains.volume_potential not in VOLUME_POTENTIALS:
        f.errors.append(
            f"volume_potential {gains.volume_potential!r} unknown; use one of "
            + " | ".join(repr(v) for v in VOLUME_POTENTIALS)
        )
    if gains.huber_delta_m3 <= 0:
        f.errors.append(f"huber_delta_m3 = {gains.huber_delta_m3:g} must be > 0")
    if gains.barrier_epsilon_m <= 0:
        f.errors.append(
            f"barrier_epsilon_m = {gains.barrier_epsilon_m:g} must be > 0 (the saturated "
            "barrier force is its value at r = c + eps); use e.g. 0.01"
        )
    return f


def _check_indices(spec: FormationSpec) -> _Findings:
    """Edge and volume-tuple indices within 0..N-1 (at most one error: nothing else can be
    checked without them)."""
    f = _Findings()
    n = spec.n
    if len(spec.edges) and (spec.edges.min() < 0 or spec.edges.max() >= n):
        f.errors.append(f"edge index out of range 0..{n - 1}; build specs with agent ids")
    elif len(spec.volumes) and (spec.volumes.min() < 0 or spec.volumes.max() >= n):
        f.errors.append(f"volume tuple index out of range 0..{n - 1}")
    return f


def _check_edges(spec: FormationSpec, gains: Gains) -> _Findings:
    """Every edge: d_ij > c_ij (E5), d/c >= sqrt(3) (7.2), barrier epsilon below d - c."""
    f = _Findings()
    C = spec.collision_distance_m
    for e, (i, j) in enumerate(spec.edges):
        d, c = float(spec.distances_m[e]), float(C[i, j])
        if d <= c:
            f.errors.append(
                f"edge {_lbl(spec, i, j)}: desired distance {d:g} m <= collision distance "
                f"c = {c:g} m (mean of the two diameters); make d larger than {c:g} m or the "
                "diameters smaller"
            )
        elif d < SQRT3 * c:
            f.warnings.append(
                f"edge {_lbl(spec, i, j)}: d/c = {d / c:.3g} < sqrt(3): a vertex crossing the "
                f"opposite face during an orientation flip passes within {d / SQRT3 - c:.3g} m "
                "(RECONSTRUCTION 7.2); increase d or reduce the diameters"
            )
        elif gains.barrier_epsilon_m >= d - c:
            f.errors.append(
                f"edge {_lbl(spec, i, j)}: barrier_epsilon_m = {gains.barrier_epsilon_m:g} m "
                f">= d - c = {d - c:g} m; use a much smaller barrier_epsilon_m"
            )
    return f


def _check_non_neighbours(spec: FormationSpec) -> _Findings:
    """Every pair without an edge: a repulsion range R_ij > c_ij (E8), at most their distance
    in the target shape (A2, 7.5)."""
    f = _Findings()
    C = spec.collision_distance_m
    for i, j in itertools.combinations(range(spec.n), 2):
        if spec.is_edge[i, j]:
            continue
        R, c = float(spec.repulsion_range_m[i, j]), float(C[i, j])
        if R == 0.0:
            f.warnings.append(
                f"pair {_lbl(spec, i, j)}: no edge and no repulsion range, so nothing keeps "
                "them apart (RECONSTRUCTION 7.5); set a repulsion range > c"
            )
        elif R <= c:
            f.errors.append(
                f"pair {_lbl(spec, i, j)}: repulsion range R = {R:g} m <= collision distance "
                f"c = {c:g} m; use R > {c:g} m (at most their distance in the formation)"
            )
        elif spec.target_enu_m is not None:
            dt = float(np.linalg.norm(spec.target_enu_m[j] - spec.target_enu_m[i]))
            if R > dt * (1 + 1e-9):
                f.warnings.append(
                    f"pair {_lbl(spec, i, j)}: repulsion range R = {R:g} m exceeds their "
                    f"distance {dt:.4g} m in the target shape, so the target is not an "
                    "equilibrium (RECONSTRUCTION 7.5); use R <= that distance"
                )
    return f


def _check_connectivity(spec: FormationSpec) -> _Findings:
    """The distance graph is connected (A1)."""
    f = _Findings()
    if spec.n > 1:
        comps = _components(spec)
        if len(comps) > 1:
            parts = " | ".join(",".join(str(spec.ids[v]) for v in c) for c in comps)
            a, b = comps[0][0], comps[1][0]
            f.errors.append(
                f"distance graph not connected: groups {parts} share no edge; add an edge "
                f"between the groups, e.g. {_lbl(spec, a, b)}"
            )
    return f


def _check_triangles(spec: FormationSpec) -> _Findings:
    """Triangle inequalities of every triangle of edges (A3); an error means no shape has
    these distances. Vectorised over the third vertex: O(N^3) arithmetic, O(N^2) memory."""
    f = _Findings()
    n = spec.n
    D = spec.desired_distance_m
    A = spec.is_edge
    found: list[tuple[int, ...]] = []  # (i, j, k, pos, a, b, m)
    upper = np.triu(A, 1)
    for m in range(n):
        bad = upper & A[:, m][:, None] & A[m, :][None, :]
        if not bad.any():
            continue
        with np.errstate(invalid="ignore"):
            bad &= D > D[:, m][:, None] + D[m, :][None, :] + 1e-9
        for a, b in zip(*np.nonzero(bad), strict=True):
            a, b = int(a), int(b)
            i, j, k = sorted((a, b, m))
            pos = [(i, j), (i, k), (j, k)].index((a, b))
            found.append((i, j, k, pos, a, b, m))
    for *_, a, b, m in sorted(found):
        f.errors.append(
            f"edge {_lbl(spec, a, b)}: d = {D[a, b]:g} m exceeds "
            f"d{_lbl(spec, a, m)} + d{_lbl(spec, m, b)} = {D[a, m] + D[m, b]:g} m "
            "(triangle inequality): no shape has these distances; fix one of them"
        )
    return f


def _check_volume_tuples(spec: FormationSpec) -> tuple[_Findings, list[int]]:
    """Every volume tuple: not degenerate (|alpha*| m^3 against the regular tetrahedron on its
    longest side), and with all six edges, |alpha*| equal to its Cayley-Menger volume.

    Returns the findings (an error means a bad tuple) and the tuples lacking some edge."""
    f = _Findings()
    D = spec.desired_distance_m
    dmax_all = float(np.max(spec.distances_m)) if len(spec.distances_m) else 1.0
    missing_edge_tuples = []
    for s, t in enumerate(spec.volumes):
        a = float(spec.volumes_m3[s])
        sub = [(u, v) for u, v in itertools.combinations(t, 2)]
        known = [D[u, v] for u, v in sub if spec.is_edge[u, v]]
        if spec.target_enu_m is not None:
            x = spec.target_enu_m
            longest = max(float(np.linalg.norm(x[u] - x[v])) for u, v in sub)
        else:
            longest = max(known) if known else dmax_all
        ref = regular_tetrahedron_volume(longest)
        if abs(a) < DEGENERATE_FRACTION * ref or abs(a) < 1e-9:
            f.errors.append(
                f"volume tuple {spec.tuple_label(s)}: alpha* = {a:.4g} m^3 is (nearly) zero, "
                "a degenerate coplanar tuple that cannot fix an orientation; use 4 agents "
                "that are not coplanar in the formation, or drop the tuple"
            )
            continue
        if len(known) == 6:
            dm = D[np.ix_(t, t)].copy()
            np.fill_diagonal(dm, 0.0)
            v2 = cayley_menger_volume_sq(dm)
            if v2 < -1e-9 * ref**2:
                f.errors.append(
                    f"volume tuple {spec.tuple_label(s)}: its six distances cannot form a "
                    "tetrahedron in 3-D (Cayley-Menger determinant < 0); fix those distances"
                )
                continue
            v = float(np.sqrt(max(v2, 0.0)))
            if abs(abs(a) - v) > 0.01 * max(v, 1e-12) + 1e-9:
                sign = "+" if a > 0 else "-"
                f.errors.append(
                    f"volume tuple {spec.tuple_label(s)}: |alpha*| = {abs(a):.6g} m^3 but its "
                    f"six distances give a volume of {v:.6g} m^3 (Cayley-Menger); use "
                    f"volume_m3 = {sign}{v:.6g} or change the distances"
                )
        else:
            missing_edge_tuples.append(s)
    return f, missing_edge_tuples


def _check_realisable(
    spec: FormationSpec, triangles_ok: bool, tuples_ok: bool
) -> tuple[_Findings, bool, np.ndarray | None]:
    """A 3-D shape (least squares) meeting the distances alone, then with the volumes.

    Returns the findings, whether the constraints are realisable and the shape found (N, 3)
    ENU m (the target shape when the spec has one; None when not searched)."""
    f = _Findings()
    if spec.target_enu_m is not None:
        return f, True, np.array(spec.target_enu_m, float)
    if not triangles_ok or not len(spec.edges):
        return f, False, None
    dmax_all = float(np.max(spec.distances_m))
    x, res = _best_embedding(spec, volumes=False)
    worst = int(np.argmax(np.abs(res)))
    if abs(res[worst]) > REALISE_TOL * dmax_all:
        f.errors.append(
            f"distances not realisable in 3-D: the best least-squares shape misses edge "
            f"{spec.edge_label(worst)} by {abs(res[worst]):.3g} m; check the distances"
        )
        return f, False, None
    if len(spec.volumes) and tuples_ok:
        xv, resv = _best_embedding(spec, volumes=True)
        worstv = float(np.max(np.abs(resv)))
        if worstv > REALISE_TOL * dmax_all:
            k = int(np.argmax(np.abs(resv[len(spec.edges) :]))) if len(resv) > len(
                spec.edges
            ) else 0
            f.errors.append(
                "volume tuples contradict the distances: no 3-D shape meets them all "
                f"(worst: tuple {spec.tuple_label(k)}); check its volume_m3 and sign"
            )
            return f, False, None
        return f, True, xv
    return f, tuples_ok, x


def _check_rigidity(
    spec: FormationSpec, shape_enu_m: np.ndarray | None
) -> tuple[_Findings, int, int]:
    """Generic rigidity in 3-D: the rank of the rigidity matrix extended by the volume rows
    must reach 3N-6; then infinitesimal rigidity at ``shape_enu_m`` (m), if given.

    Returns the findings (an error means not rigid), the rank and the rank required."""
    f = _Findings()
    n = spec.n
    need = required_rank(n)
    rank_d = _generic_rank(spec, volumes=False)
    rank_v = _generic_rank(spec, volumes=True)
    if rank_v < need:
        hint = ""
        tried = 0
        for i, j in itertools.combinations(range(n), 2):
            if tried >= HINT_PAIRS_MAX:
                break
            if not spec.is_edge[i, j]:
                tried += 1
                if _generic_rank(spec, True, (i, j)) > rank_v:
                    hint = f", e.g. {_lbl(spec, i, j)}"
                    break
        f.errors.append(
            f"constraints not rigid in 3-D: rigidity matrix rank {rank_v} < 3N-6 = {need}, so "
            f"the shape can deform at zero cost; add edges{hint}"
        )
        return f, rank_v, need
    if rank_d < need:
        f.notes.append(
            f"the distance graph alone is not rigid (rank {rank_d} < {need}); the volume "
            "tuples complete it, but distances plus volumes may still allow several shapes "
            "(RECONSTRUCTION 5.2)"
        )
    if shape_enu_m is not None and n >= 3:
        rk = _rank(_rigidity_sparse(spec, shape_enu_m))
        if rk < need:
            f.warnings.append(
                f"the target shape is not infinitesimally rigid (rank {rk} < {need}, e.g. "
                "coplanar or collinear agents): the formation is soft there; use a generic shape"
            )
    return f, rank_v, need


def _uniqueness_notes(spec: FormationSpec, missing_edge_tuples: list[int]) -> _Findings:
    """Notes where more than one shape can meet the constraints (5.2, 5.3, 7.4): no volume
    tuple, tuples lacking edges, agents in no tuple."""
    f = _Findings()
    n = spec.n
    if n >= 4 and len(spec.volumes) == 0:
        f.notes.append(
            "no volume tuple: the mirror image meets every distance, so the formation ends in "
            "either chirality (RECONSTRUCTION 7.4); add a volume tuple"
        )
    for s in missing_edge_tuples:
        miss = [
            _lbl(spec, u, v) for u, v in itertools.combinations(spec.volumes[s], 2)
            if not spec.is_edge[u, v]
        ]
        f.notes.append(
            f"volume tuple {spec.tuple_label(s)} lacks edge(s) {', '.join(miss)}: its "
            "distances and alpha* admit more than one shape (RECONSTRUCTION 5.2); add the edges"
        )
    if len(spec.volumes) and n > 4:
        inside = set(spec.volumes.ravel().tolist())
        out = [spec.ids[i] for i in range(n) if i not in inside]
        if out:
            f.notes.append(
                f"agents {', '.join(map(str, out))} are in no volume tuple, so they may settle "
                "in a mirrored or folded position (RECONSTRUCTION 5.3); add tuples with them"
            )
    return f


def _check_loose_tuples(spec: FormationSpec) -> _Findings:
    """Warn on a volume tuple none of whose four faces is a triangle of edges.

    Such a tuple's alpha* fixes no agent's height over an edge-fixed face: it cannot pin a
    fold of the distance graph, and a wide one (|alpha*| grows as size^3) adds a stiff volume
    mode that lowers the flown gain schedule. The tetrahedral lattice of 8 agents
    (docs/benchmarks.md) got one from volumes = "auto" and settled in a folded local minimum.
    """
    f = _Findings()
    adj = spec.is_edge
    for s, t in enumerate(spec.volumes):
        if any(adj[a, b] and adj[a, c] and adj[b, c] for a, b, c in itertools.combinations(t, 3)):
            continue
        f.warnings.append(
            f"volume tuple {spec.tuple_label(s)} has no face whose 3 pairs are edges: it pins "
            "no fold of the shape and can leave a stable folded equilibrium (docs/benchmarks.md, "
            "lattice8); choose tuples with an edge face (give volumes explicitly) or add edges"
        )
    return f


def _check_spurious_minimum(
    spec: FormationSpec, gains: Gains
) -> tuple[_Findings, float | None]:
    """k_v/k_a against the known spurious-minimum threshold (7.2). Returns the findings and
    the threshold (None when unknown or when there is no volume term)."""
    f = _Findings()
    if not len(spec.volumes):
        return f, None
    if gains.k_v == 0.0:
        f.notes.append("k_v = 0: the volume terms are off, orientation is not controlled")
        return f, None
    th, why = _spurious_threshold(spec, gains)
    ratio = gains.k_v / gains.k_a if gains.k_a > 0 else np.inf
    if th is None:
        f.notes.append(why)
    elif ratio < th:
        f.warnings.append(
            f"k_v/k_a = {ratio:.3g} is below the spurious-minimum threshold {th:.3g} "
            f"({why}; RECONSTRUCTION 7.2): some starts can stall in a shrunken mirrored "
            f"tetrahedron; raise k_v above {th:.3g} * k_a"
        )
    return f, th


def validate(spec: FormationSpec, gains: Gains | None = None) -> ValidationReport:
    """Check ``spec`` and ``gains``; return errors, warnings and notes (one line each).

    The checks run in this order, each adding its findings: gains, indices (nothing more is
    checked if they are out of range), edges, non-neighbours, connectivity, triangle
    inequalities, volume tuples, realisability, rigidity, uniqueness notes, volume tuples
    with no edge face, spurious minimum.
    """
    gains = gains or Gains()
    rep = ValidationReport()
    _check_gains(gains).add_to(rep)
    indices = _check_indices(spec)
    indices.add_to(rep)
    if indices.errors:
        return rep
    _check_edges(spec, gains).add_to(rep)
    _check_non_neighbours(spec).add_to(rep)
    _check_connectivity(spec).add_to(rep)
    triangles = _check_triangles(spec)
    triangles.add_to(rep)
    tuples, missing_edge_tuples = _check_volume_tuples(spec)
    tuples.add_to(rep)
    realisable, rep.realisable, rep.realisation_enu_m = _check_realisable(
        spec, triangles_ok=not triangles.errors, tuples_ok=not tuples.errors
    )
    realisable.add_to(rep)
    rigidity, rep.rigidity_rank, rep.rigidity_required = _check_rigidity(
        spec, rep.realisation_enu_m
    )
    rigidity.add_to(rep)
    rep.rigid = not rigidity.errors
    uniqueness = _uniqueness_notes(spec, missing_edge_tuples)
    uniqueness.add_to(rep)
    _check_loose_tuples(spec).add_to(rep)
    rep.unique_shape_note = uniqueness.notes[0] if uniqueness.notes else None
    spurious, rep.spurious_threshold = _check_spurious_minimum(spec, gains)
    spurious.add_to(rep)
    return rep
