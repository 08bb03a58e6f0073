"""Formation specification and controller gains (pure data, numpy, metres).

A :class:`FormationSpec` holds what every agent stores on board (RECONSTRUCTION section 2):
the agents and their diameters, the edges with desired distances d_ij, the ORDERED volume
tuples with desired signed volumes alpha* (m^3, right-handed ENU frame), and the activation
radius R_ij of the non-neighbour repulsion. Build one with :meth:`FormationSpec.from_shape`
(target coordinates) or :meth:`FormationSpec.from_constraints` (explicit d_ij and alpha*);
structural mistakes raise :class:`SpecError` (one line), geometric ones are reported by
:func:`validate` (re-exported from :mod:`companion.formation.validation`).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import numpy as np

from .volume import signed_volume

VOLUME_POTENTIALS = ("quadratic", "pseudo_huber")

#: A tuple whose |alpha| is below this fraction of the regular-tetrahedron volume built on its
#: longest pair is treated as degenerate (coplanar): skipped by volumes="auto", an error when
#: given explicitly.
DEGENERATE_FRACTION = 0.01


class SpecError(ValueError):
    """A structural error in a formation description; the message is one line.

    ``where`` is "ids", "diameters", "shape", "edges", "volumes" or "repulsion_range" and
    ``item`` the 0-based position of the offending entry in that list (or None), so that a
    caller can prefix the file and field path.
    """

    def __init__(self, message: str, where: str = "", item: int | None = None) -> None:
        super().__init__(message)
        self.where = where
        self.item = item


@dataclass(frozen=True)
class Gains:
    """Controller gains and the [I] choices of the reconstruction (E10-E12).

    k_a: edge potential gain (m^2/s^2 per unit potential), k_r: non-neighbour repulsion gain,
    k_v: volume gain (1/(m^4 s^2) for the quadratic term), k_d: damping on the agent's own
    velocity (1/s). ``volume_potential``: "quadratic" V = (alpha - alpha*)^2 (E10 [I]) or
    "pseudo_huber" V = delta^2 (sqrt(1 + (e/delta)^2) - 1) with delta = ``huber_delta_m3``.
    ``barrier_epsilon_m``: for r_ij <= c_ij + eps a pair's force is held at its value at
    r = c + eps (maximal repulsion along the pair's axis; RECONSTRUCTION 7.1).
    """

    k_a: float = 1.0
    k_r: float = 1.0
    k_v: float = 2.0
    k_d: float = 2.0
    volume_potential: str = "quadratic"
    huber_delta_m3: float = 1.0
    barrier_epsilon_m: float = 0.01
    volume_lead_s: float = 0.0
    """flown law only (:func:`companion.formation.law.view_control_parts`): the volume error is
    taken at alpha + volume_lead_s * d(alpha)/dt (a lead: damping on the stiff volume mode);
    0 = the paper's law"""


def _as_array(x: object, dtype: type = float) -> np.ndarray:
    a = np.array(x, dtype=dtype)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class FormationSpec:
    """The formation: agents, edges with d_ij, ordered volume tuples with alpha*, R_ij.

    Indices are 0-based positions in ``ids``. Arrays are read-only. See the module docstring.
    """

    ids: tuple[int, ...]
    diameters_m: np.ndarray
    edges: np.ndarray
    distances_m: np.ndarray
    volumes: np.ndarray
    volumes_m3: np.ndarray
    repulsion_range_m: np.ndarray
    target_enu_m: np.ndarray | None = None

    # ----------------------------------------------------------------- helpers
    @property
    def n(self) -> int:
        """Number of agents N."""
        return len(self.ids)

    def index(self, agent_id: int) -> int:
        """0-based index of ``agent_id``; raises SpecError for an unknown id."""
        try:
            return self.ids.index(int(agent_id))
        except ValueError:
            raise SpecError(
                f"unknown agent id {agent_id}; known ids are {_fmt_ids(self.ids)}", "ids"
            ) from None

    @cached_property
    def collision_distance_m(self) -> np.ndarray:
        """(N, N) matrix of c_ij = (rho_i + rho_j)/2 (eq. 5), metres (diagonal = rho_i)."""
        rho = np.asarray(self.diameters_m, float)
        return _as_array((rho[:, None] + rho[None, :]) / 2.0)

    @cached_property
    def is_edge(self) -> np.ndarray:
        """(N, N) symmetric bool adjacency of the distance graph."""
        a = np.zeros((self.n, self.n), bool)
        if len(self.edges):
            a[self.edges[:, 0], self.edges[:, 1]] = True
            a[self.edges[:, 1], self.edges[:, 0]] = True
        a.setflags(write=False)
        return a

    @cached_property
    def desired_distance_m(self) -> np.ndarray:
        """(N, N) matrix of d_ij on edges, NaN elsewhere."""
        m = np.full((self.n, self.n), np.nan)
        if len(self.edges):
            m[self.edges[:, 0], self.edges[:, 1]] = self.distances_m
            m[self.edges[:, 1], self.edges[:, 0]] = self.distances_m
        m.setflags(write=False)
        return m

    def neighbours(self, i: int) -> np.ndarray:
        """Indices of the neighbours N_i of agent index ``i`` (sorted)."""
        return np.flatnonzero(self.is_edge[i])

    def tuples_of(self, i: int) -> np.ndarray:
        """Indices (into ``volumes``) of the volume tuples that contain agent index ``i``."""
        if len(self.volumes) == 0:
            return np.zeros(0, int)
        return np.flatnonzero((self.volumes == i).any(axis=1))

    def needed_by(self, i: int) -> np.ndarray:
        """Indices agent ``i`` must sense every cycle: its neighbours and tuple partners."""
        need = set(self.neighbours(i).tolist())
        for s in self.tuples_of(i):
            need.update(int(v) for v in self.volumes[s])
        need.discard(i)
        return np.array(sorted(need), int)

    @cached_property
    def pairs(self) -> np.ndarray:
        """(N(N-1)/2, 2) all index pairs i < j, in lexicographic order."""
        return _as_array(list(itertools.combinations(range(self.n), 2)) or np.zeros((0, 2)), int)

    def edge_label(self, e: int) -> str:
        """'(id_i, id_j)' of edge number ``e`` for messages."""
        i, j = self.edges[e]
        return f"({self.ids[i]}, {self.ids[j]})"

    def tuple_label(self, s: int) -> str:
        """'(id, id, id, id)' of volume tuple number ``s`` for messages."""
        return "(" + ", ".join(str(self.ids[v]) for v in self.volumes[s]) + ")"

    # ------------------------------------------------------------ construction
    @classmethod
    def from_shape(
        cls,
        ids: Sequence[int],
        diameters_m: Sequence[float] | np.ndarray,
        shape_enu_m: Sequence[Sequence[float]] | np.ndarray,
        edges: Literal["all"] | Sequence[tuple[int, int]] = "all",
        volumes: Literal["auto"] | Sequence[tuple[int, int, int, int]] = "auto",
        repulsion_range_m: float | np.ndarray | None = None,
    ) -> FormationSpec:
        """Spec from target coordinates (N, 3) ENU metres; d_ij and alpha* come from the shape.

        ``edges``: "all" (complete graph) or (id, id) pairs. ``volumes``: "auto" (a few
        non-degenerate tuples chosen so every agent is in one, preferring tuples whose six
        pairs are all edges; sorted index order, sign taken from the shape; above
        AUTO_ALL_SUBSETS_MAX_N agents only tuples of an agent and 3 of its AUTO_NEAREST
        nearest target neighbours are considered) or ordered
        (id, id, id, id) tuples. ``repulsion_range_m``: None or 0 -> R_ij = the pair's distance
        in the shape; a float > 0 -> that R for every non-neighbour pair; or an (N, N) matrix.
        """
        ids_t = _check_ids(ids)
        n = len(ids_t)
        rho = _check_diameters(diameters_m, n)
        try:
            shape = np.array(shape_enu_m, dtype=float)
        except (TypeError, ValueError):
            raise SpecError("shape must be a list of [x, y, z] points in metres", "shape") from None
        if shape.shape != (n, 3):
            raise SpecError(
                f"shape has {shape.shape} coordinates, expected one [x, y, z] per agent "
                f"({n} x 3)", "shape"
            )
        if not np.all(np.isfinite(shape)):
            raise SpecError("shape has a non-finite coordinate; use finite metres", "shape")
        if edges == "all":
            e_idx = list(itertools.combinations(range(n), 2))
        else:
            e_idx = _parse_edges(ids_t, [(p, None) for p in edges])
        dist = [float(np.linalg.norm(shape[j] - shape[i])) for i, j in e_idx]
        for k, ((i, j), dk) in enumerate(zip(e_idx, dist, strict=True)):
            if dk <= 0.0:
                raise SpecError(
                    f"edge ({ids_t[i]}, {ids_t[j]}): agents {ids_t[i]} and {ids_t[j]} have the "
                    "same target position; give them distinct coordinates", "edges", k
                )
        adj = np.zeros((n, n), bool)
        for i, j in e_idx:
            adj[i, j] = adj[j, i] = True
        if volumes == "auto":
            v_idx = _auto_volumes(shape, adj)
        else:
            v_idx = _parse_tuples(ids_t, list(volumes))
        alpha = [float(signed_volume(*(shape[v] for v in t))) for t in v_idx]
        rr = _repulsion(n, adj, repulsion_range_m, shape=shape, dist=dist)
        return cls(
            ids=ids_t,
            diameters_m=_as_array(rho),
            edges=_as_array(np.array(e_idx, int).reshape(-1, 2), int),
            distances_m=_as_array(dist),
            volumes=_as_array(np.array(v_idx, int).reshape(-1, 4), int),
            volumes_m3=_as_array(alpha),
            repulsion_range_m=_as_array(rr),
            target_enu_m=_as_array(shape),
        )

    @classmethod
    def from_constraints(
        cls,
        ids: Sequence[int],
        diameters_m: Sequence[float] | np.ndarray,
        edges: Sequence[tuple[tuple[int, int], float]],
        volumes: Sequence[tuple[tuple[int, int, int, int], float]] = (),
        repulsion_range_m: float | np.ndarray | None = None,
    ) -> FormationSpec:
        """Spec from explicit constraints: [((id, id), d_m)], [((id, id, id, id), alpha_m3)].

        Tuples keep the order given (it fixes the sign of alpha*). ``repulsion_range_m``: None
        or 0 -> R_ij = the smallest d_ij for every non-neighbour pair; a float > 0 -> that R;
        or an (N, N) matrix. ``target_enu_m`` is None.
        """
        ids_t = _check_ids(ids)
        n = len(ids_t)
        rho = _check_diameters(diameters_m, n)
        e_idx = _parse_edges(ids_t, list(edges))
        dist = []
        for k, item in enumerate(edges):
            dk = _finite(item[1], f"edge {tuple(item[0])}: distance", "edges", k)
            if dk <= 0.0:
                raise SpecError(
                    f"edge {tuple(item[0])}: distance {dk:g} m must be > 0", "edges", k
                )
            dist.append(dk)
        v_idx = _parse_tuples(ids_t, [t for t, _ in volumes])
        alpha = [
            _finite(a, f"volume tuple {tuple(t)}: volume", "volumes", k)
            for k, (t, a) in enumerate(volumes)
        ]
        adj = np.zeros((n, n), bool)
        for i, j in e_idx:
            adj[i, j] = adj[j, i] = True
        rr = _repulsion(n, adj, repulsion_range_m, shape=None, dist=dist)
        return cls(
            ids=ids_t,
            diameters_m=_as_array(rho),
            edges=_as_array(np.array(e_idx, int).reshape(-1, 2), int),
            distances_m=_as_array(dist),
            volumes=_as_array(np.array(v_idx, int).reshape(-1, 4), int),
            volumes_m3=_as_array(alpha),
            repulsion_range_m=_as_array(rr),
            target_enu_m=None,
        )


# ---------------------------------------------------------------- internals
def _fmt_ids(ids: Sequence[int]) -> str:
    return ", ".join(str(i) for i in ids)


def _finite(x: object, what: str, where: str, item: int) -> float:
    try:
        v = float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise SpecError(f"{what} {x!r} is not a number; give metres", where, item) from None
    if not np.isfinite(v):
        raise SpecError(f"{what} {v} is not finite; give a finite value", where, item)
    return v


def _check_ids(ids: Sequence[int]) -> tuple[int, ...]:
    out = []
    for k, a in enumerate(ids):
        if isinstance(a, bool) or int(a) != a or int(a) <= 0:
            raise SpecError(f"agent id {a!r} must be a positive integer", "ids", k)
        out.append(int(a))
    if len(out) == 0:
        raise SpecError("no agents; list at least one agent", "ids")
    seen: set[int] = set()
    for k, a in enumerate(out):
        if a in seen:
            raise SpecError(f"agent id {a} appears twice; ids must be unique", "ids", k)
        seen.add(a)
    return tuple(out)


def _check_diameters(diameters: Sequence[float] | np.ndarray, n: int) -> np.ndarray:
    rho = np.array(diameters, dtype=float).reshape(-1)
    if rho.shape != (n,):
        raise SpecError(f"{rho.size} diameters for {n} agents; give one per agent", "diameters")
    for k, v in enumerate(rho):
        if not np.isfinite(v) or v < 0.0:
            raise SpecError(f"diameter {v} m must be finite and >= 0", "diameters", k)
    return rho


def _lookup(ids: tuple[int, ...], a: object, what: str, where: str, item: int) -> int:
    try:
        return ids.index(int(a))  # type: ignore[call-overload]
    except (ValueError, TypeError):
        raise SpecError(
            f"{what}: unknown agent id {a}; known ids are {_fmt_ids(ids)}; use one of them",
            where, item,
        ) from None


def _parse_edges(ids: tuple[int, ...], items: list) -> list[tuple[int, int]]:
    out: list[tuple[int, int]] = []
    seen: dict[tuple[int, int], int] = {}
    for k, (pair, _) in enumerate(items):
        pair = tuple(pair)
        if len(pair) != 2:
            raise SpecError(f"edge {pair}: an edge joins exactly 2 agents", "edges", k)
        i = _lookup(ids, pair[0], f"edge {pair}", "edges", k)
        j = _lookup(ids, pair[1], f"edge {pair}", "edges", k)
        if i == j:
            raise SpecError(f"edge {pair}: joins agent {ids[i]} to itself; remove it", "edges", k)
        key = (min(i, j), max(i, j))
        if key in seen:
            raise SpecError(
                f"edge {pair}: duplicate of edge number {seen[key] + 1}; give each pair once",
                "edges", k,
            )
        seen[key] = k
        out.append(key)
    return out


def _parse_tuples(ids: tuple[int, ...], items: list) -> list[tuple[int, int, int, int]]:
    out = []
    for k, t in enumerate(items):
        t = tuple(t)
        if len(t) != 4:
            raise SpecError(f"volume tuple {t}: needs exactly 4 agents", "volumes", k)
        idx = tuple(_lookup(ids, a, f"volume tuple {t}", "volumes", k) for a in t)
        if len(set(idx)) != 4:
            raise SpecError(
                f"volume tuple {t}: an agent appears twice; use 4 distinct agents", "volumes", k
            )
        out.append(idx)
    return out


#: volumes="auto" enumerates every 4-agent subset up to this many agents (C(12, 4) = 495);
#: above it, the candidates of each agent are the subsets of it and AUTO_NEAREST of its nearest
#: target neighbours (C(AUTO_NEAREST, 3) per agent: O(N) candidates, bounded memory).
AUTO_ALL_SUBSETS_MAX_N = 12
AUTO_NEAREST = 6


def _auto_candidates(shape: np.ndarray) -> np.ndarray:
    """(C, 4) sorted index tuples volumes="auto" chooses from (see AUTO_ALL_SUBSETS_MAX_N)."""
    n = len(shape)
    if n <= AUTO_ALL_SUBSETS_MAX_N:
        return np.array(list(itertools.combinations(range(n), 4)), int)
    k = min(AUTO_NEAREST, n - 1)
    d2 = np.einsum("ijk,ijk->ij", shape[:, None] - shape[None], shape[:, None] - shape[None])
    np.fill_diagonal(d2, np.inf)
    near = np.argsort(d2, axis=1, kind="stable")[:, :k]  # (N, k) nearest first
    trip = np.array(list(itertools.combinations(range(k), 3)), int)  # (T, 3)
    own = np.repeat(np.arange(n), len(trip))[:, None]
    cand = np.hstack([own, near[:, trip].reshape(-1, 3)])
    return np.unique(np.sort(cand, axis=1), axis=0)


def _auto_volumes(shape: np.ndarray, adj: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Greedy choice of tuples covering every agent (see FormationSpec.from_shape).

    Candidates: every 4-subset for N <= AUTO_ALL_SUBSETS_MAX_N, else each agent with 3 of its
    AUTO_NEAREST nearest target neighbours. Tuples whose six pairs are all edges first, then
    by quality |alpha| / (regular tetrahedron on the longest pair); degenerate ones skipped.
    """
    n = len(shape)
    if n < 4:
        return []
    combos = _auto_candidates(shape)
    pts = shape[combos]  # (C, 4, 3)
    alpha = signed_volume(pts[:, 0], pts[:, 1], pts[:, 2], pts[:, 3])
    diff = pts[:, :, None, :] - pts[:, None, :, :]
    longest = np.linalg.norm(diff, axis=-1).max(axis=(1, 2))
    ref = longest**3 / (6.0 * np.sqrt(2.0))
    quality = np.abs(alpha) / np.where(ref > 0, ref, 1.0)
    sub = adj[combos[:, :, None], combos[:, None, :]]
    clique = sub.sum(axis=(1, 2)) == 12
    ok = quality >= DEGENERATE_FRACTION
    order = np.lexsort((-quality, ~clique))
    covered: set[int] = set()
    chosen = []
    for c in order:
        if not ok[c]:
            continue
        members = set(combos[c].tolist())
        if members - covered:
            chosen.append(tuple(int(v) for v in combos[c]))
            covered |= members
        if len(covered) == n:
            break
    return sorted(chosen)


def _repulsion(
    n: int,
    adj: np.ndarray,
    value: float | np.ndarray | None,
    shape: np.ndarray | None,
    dist: list[float],
) -> np.ndarray:
    non = ~adj & ~np.eye(n, dtype=bool)
    if value is None or (np.ndim(value) == 0 and float(value) == 0.0):
        if shape is not None:
            rr = np.linalg.norm(shape[:, None, :] - shape[None, :, :], axis=-1)
        else:
            rr = np.full((n, n), min(dist) if dist else 0.0)
    elif np.ndim(value) == 0:
        v = float(value)  # type: ignore[arg-type]
        if not np.isfinite(v) or v < 0:
            raise SpecError(f"repulsion range {v} m must be finite and >= 0", "repulsion_range")
        rr = np.full((n, n), v)
    else:
        rr = np.array(value, dtype=float)
        if rr.shape != (n, n) or not np.all(np.isfinite(rr)) or np.any(rr < 0):
            raise SpecError(
                f"repulsion range matrix must be a finite, >= 0 ({n} x {n}) array",
                "repulsion_range",
            )
        rr = np.maximum(rr, rr.T)
    return np.where(non, rr, 0.0)


def validate(spec: FormationSpec, gains: Gains | None = None):  # noqa: ANN201
    """Validate ``spec`` with ``gains``; see :func:`companion.formation.validation.validate`."""
    from .validation import validate as _validate

    return _validate(spec, gains)
