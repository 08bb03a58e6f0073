"""Signed tetrahedron volume (eq. 3 / E3) and its gradients (E9), numpy, metres.

alpha_ijkm = (1/6) r_ij . (r_ik x r_im) = (1/6) det[q_j - q_i, q_k - q_i, q_m - q_i] (m^3).
alpha > 0 iff i -> j -> k is counter-clockwise seen from m, in a RIGHT-HANDED frame (ENU).
Swapping two labels flips the sign (RECONSTRUCTION 7.3).
"""

from __future__ import annotations

import numpy as np


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis (..., 3); faster than np.cross for small arrays."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0), axis=-1)


def signed_volume(qi: np.ndarray, qj: np.ndarray, qk: np.ndarray, qm: np.ndarray) -> np.ndarray:
    """Signed volume alpha_ijkm (eq. 3) of four points (..., 3) in metres -> (...) m^3."""
    a = np.asarray(qj, float) - qi
    b = np.asarray(qk, float) - qi
    c = np.asarray(qm, float) - qi
    return np.einsum("...k,...k->...", a, cross(b, c)) / 6.0


def volume_gradients(
    qi: np.ndarray, qj: np.ndarray, qk: np.ndarray, qm: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Gradients of alpha_ijkm w.r.t. q_i, q_j, q_k, q_m (E9), each (..., 3) in m^2.

    grad_j = (1/6) r_ik x r_im, grad_k = (1/6) r_im x r_ij, grad_m = (1/6) r_ij x r_ik,
    grad_i = (1/6) (q_m - q_j) x (q_k - q_j) = -(grad_j + grad_k + grad_m).
    Only relative positions enter, so the four gradients sum to zero.
    """
    rij = np.asarray(qj, float) - qi
    rik = np.asarray(qk, float) - qi
    rim = np.asarray(qm, float) - qi
    gj = cross(rik, rim) / 6.0
    gk = cross(rim, rij) / 6.0
    gm = cross(rij, rik) / 6.0
    gi = cross(rim - rij, rik - rij) / 6.0
    return gi, gj, gk, gm


def regular_tetrahedron_volume(edge_m: float) -> float:
    """|alpha| of a regular tetrahedron of edge a: a^3 / (6 sqrt 2) (RECONSTRUCTION 7.3), m^3."""
    return float(edge_m) ** 3 / (6.0 * np.sqrt(2.0))


def cayley_menger_volume_sq(dist: np.ndarray) -> float:
    """Squared volume (m^6) of a tetrahedron from its 4x4 symmetric distance matrix (metres).

    288 V^2 = det of the bordered Cayley-Menger matrix. A negative result means the six
    distances cannot be realised in 3-D.
    """
    d2 = np.asarray(dist, float) ** 2
    cm = np.ones((5, 5))
    cm[0, 0] = 0.0
    cm[1:, 1:] = d2
    return float(np.linalg.det(cm) / 288.0)
