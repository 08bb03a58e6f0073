"""Pairwise potentials of the formation law (RECONSTRUCTION E4-E8), numpy in, numpy out.

All distances are in metres. ``r`` is the scalar distance ||q_j - q_i|| of a pair, ``d`` its
desired distance d_ij, ``c`` its collision distance c_ij (eq. 5) and ``R`` the activation
radius R_ij of the non-neighbour repulsion. Every function broadcasts over its arguments.

The closed forms are only defined for r > c (the log barrier). These functions return the
mathematical value there and ``+inf`` (potential) or the limiting sign (force) elsewhere; the
*guarded* coefficients used by the control law are :func:`edge_force_magnitude` and
:func:`repulsion_force_magnitude`, which saturate for r <= c + eps (pitfall 7.1).
"""

from __future__ import annotations

import numpy as np

ArrayLike = np.ndarray | float


def collision_distance(rho_i: ArrayLike, rho_j: ArrayLike) -> np.ndarray:
    """c_ij = (rho_i + rho_j) / 2 (eq. 5), metres, from the two robot diameters (metres)."""
    return (np.asarray(rho_i, dtype=float) + np.asarray(rho_j, dtype=float)) / 2.0


def phi(r: ArrayLike, d: ArrayLike, c: ArrayLike) -> np.ndarray:
    """Attractive-repulsive edge potential phi_ij(r) (eq. 4 / E4); +inf for r <= c.

    phi(r) = (r - d)/(d - c) - log((r - c)/(d - c)); phi(d) = phi'(d) = 0, phi >= 0.
    """
    r, d, c = (np.asarray(x, dtype=float) for x in (r, d, c))
    with np.errstate(divide="ignore", invalid="ignore"):
        val = (r - d) / (d - c) - np.log((r - c) / (d - c))
    return np.where(r > c, val, np.inf)


def phi_prime(r: ArrayLike, d: ArrayLike, c: ArrayLike) -> np.ndarray:
    """d phi / d r = 1/(d - c) - 1/(r - c) = (r - d)/((d - c)(r - c)) (E6), 1/m; r > c."""
    r, d, c = (np.asarray(x, dtype=float) for x in (r, d, c))
    return (r - d) / ((d - c) * (r - c))


def psi(r: ArrayLike, R: ArrayLike, c: ArrayLike) -> np.ndarray:
    """Repulsive non-neighbour potential psi_ij(r) (E8 [I]): phi with d -> R, zero for r >= R.

    [I] The paper's exact form is lost; this is the RECONSTRUCTION's choice (E8): C^1 at R,
    +inf for r <= c.
    """
    r, R, c = (np.asarray(x, dtype=float) for x in (r, R, c))
    with np.errstate(divide="ignore", invalid="ignore"):
        val = (r - R) / (R - c) - np.log((r - c) / (R - c))
    return np.where(r >= R, 0.0, np.where(r > c, val, np.inf))


def psi_prime(r: ArrayLike, R: ArrayLike, c: ArrayLike) -> np.ndarray:
    """d psi / d r (E8): (r - R)/((R - c)(r - c)) for c < r < R, 0 for r >= R (1/m)."""
    r, R, c = (np.asarray(x, dtype=float) for x in (r, R, c))
    with np.errstate(divide="ignore", invalid="ignore"):
        val = (r - R) / ((R - c) * (r - c))
    return np.where(r >= R, 0.0, val)


def grad_phi_qi(rel: np.ndarray, d: ArrayLike, c: ArrayLike) -> np.ndarray:
    """Gradient of phi_ij with respect to q_i (E7): -phi'(r) r_ij / r, for rel = r_ij = q_j - q_i.

    ``rel`` has shape (..., 3) in metres; returns (..., 3) in 1/m. The gradient w.r.t. q_j is the
    negative of this one. Valid for r > c.
    """
    rel = np.asarray(rel, dtype=float)
    r = np.linalg.norm(rel, axis=-1)
    return (-phi_prime(r, d, c) / r)[..., None] * rel


def grad_psi_qi(rel: np.ndarray, R: ArrayLike, c: ArrayLike) -> np.ndarray:
    """Gradient of psi_ij with respect to q_i (E8): -psi'(r) r_ij / r; zero beyond R."""
    rel = np.asarray(rel, dtype=float)
    r = np.linalg.norm(rel, axis=-1)
    return (-psi_prime(r, R, c) / r)[..., None] * rel


def barrier_distance(c: ArrayLike, eps: float) -> np.ndarray:
    """The distance c + eps below which the guarded force stops growing (metres).

    ``eps`` is ``Gains.barrier_epsilon_m``; values below 1e-6 m are raised to 1e-6 m so the
    saturated force stays finite.
    """
    return np.asarray(c, dtype=float) + max(float(eps), 1e-6)


def edge_force_magnitude(r: ArrayLike, d: ArrayLike, c: ArrayLike, eps: float) -> np.ndarray:
    """Guarded signed force of an edge along the unit vector r_ij / r (m/s^2 per unit gain).

    For r > c + eps this is -phi'(r) with the sign convention "positive = pull towards j":
    (r - d)/((d - c)(r - c)), i.e. -grad_{q_i} phi_ij = magnitude * r_ij / r.
    For r <= c + eps (including r <= c, where the closed form would flip to attraction, and
    r = 0) it is the value at r = c + eps: the maximal, negative (repulsive) force. Never NaN
    or inf for d > c.
    """
    r, d, c = (np.asarray(x, dtype=float) for x in (r, d, c))
    re = np.maximum(r, barrier_distance(c, eps))
    return (re - d) / ((d - c) * (re - c))


def repulsion_force_magnitude(r: ArrayLike, R: ArrayLike, c: ArrayLike, eps: float) -> np.ndarray:
    """Guarded signed force of a non-neighbour pair along r_ij / r (E8), <= 0 (repulsive).

    (r - R)/((R - c)(r - c)) for c + eps < r < R, 0 for r >= R, and the saturated value at
    r = c + eps for r <= c + eps. Pairs with R <= c carry no potential (0).
    """
    r, R, c = (np.asarray(x, dtype=float) for x in (r, R, c))
    re = np.maximum(r, barrier_distance(c, eps))
    active = (r < R) & (R > c)
    with np.errstate(divide="ignore", invalid="ignore"):
        val = (re - R) / ((R - c) * (re - c))
    return np.where(active, np.minimum(val, 0.0), 0.0)
