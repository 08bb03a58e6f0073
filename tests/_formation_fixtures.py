"""Shared shapes for the formation tests (RECONSTRUCTION S1, S2, S4, S5)."""

from __future__ import annotations

import numpy as np

from companion.formation import FormationSpec

S3 = float(np.sqrt(3.0))
H = float(2.0 * np.sqrt(2.0 / 3.0))
#: Regular right-handed tetrahedron, edge 2 m (RECONSTRUCTION 7.4): alpha_1234 = +0.9428.
TETRA = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [1.0, S3, 0.0], [1.0, S3 / 3, H]])
#: Triangular bipyramid of S4.
BIPYRAMID = np.vstack([TETRA, [[1.0, S3 / 3, -H]]])
BIPYRAMID_EDGES = [(1, 2), (1, 3), (2, 3), (4, 1), (4, 2), (4, 3), (5, 1), (5, 2), (5, 3)]
#: S5 starts (m): M+, B+, and the flips M-, B- (R2 and R3 swapped).
M_PLUS = np.array([(0, 0, 5), (0.5, 2.6, 5.2), (2.6, 0.4, 4.8), (1, 1, 3.6)], float)
B_PLUS = np.array([(0, 0, 5), (3.5, 0.5, 5.5), (1, 3, 4.5), (1.5, 1.2, 7)], float)
M_MINUS = M_PLUS[[0, 2, 1, 3]]
B_MINUS = B_PLUS[[0, 2, 1, 3]]


def tetra(rho: float = 0.5) -> FormationSpec:
    """The paper mission: K4, d = 2 m, diameters rho, one tuple (1, 2, 3, 4)."""
    return FormationSpec.from_shape([1, 2, 3, 4], [rho] * 4, TETRA)


def bipyramid(rho: float = 0.5) -> FormationSpec:
    """S4: 5 agents, 9 edges, non-neighbour pair (4, 5) with psi."""
    return FormationSpec.from_shape([1, 2, 3, 4, 5], [rho] * 5, BIPYRAMID, edges=BIPYRAMID_EDGES)
