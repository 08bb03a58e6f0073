"""Linear stability of the flown loop about the target formation, and the gain schedule.

The flown loop of every agent, linearised about the target (numpy, ENU, SI units). Per
coordinate of every agent: position q, velocity p, the autopilot's realised acceleration a
(first-order lag ``lag_s`` on the command, linear drag ``drag_per_s``), the attitude-tracking
lag of the linearization (second order, ``attitude_wn`` rad/s, damping 1), the transport
delay plus the zero-order hold (a first-order lag of delay + T/2), the velocity filter state
and the integral state. The law enters through its stiffness matrix K = d u / d q at the
target (:func:`stiffness_matrix`, finite differences of the law, exact rigid-motion zeros).

Modes with |s| < 1e-7 are the formation's neutral rigid motions (rotations: the law is
rotation-invariant; translations when no anchor holds them): they are excluded. The damping
ratio of a mode s is zeta = -Re(s) / |s| (1 for a real pole, < 0 for an unstable one).

The gain schedule (:func:`schedule`): the largest factor kappa in (0, 1] on the potential
gains (k_a, k_r, k_v) whose worst non-rigid mode has a damping ratio >= ``min_zeta``: the
paper's volume mode is stiff (7.1 1/s^2 for the paper tetrahedron against 0.44 for its
softest edge mode) and a 0.1-0.3 s autopilot lag leaves it undamped (REAL_SITL.md §3).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from companion.formation.law import (
    pair_force_jacobians,
    view_control_parts,
    volume_term_jacobian,
)
from companion.formation.spec import FormationSpec, Gains

#: the factors tried by :func:`schedule`, largest first
KAPPAS = (1.0, 0.8, 0.65, 0.5, 0.4, 0.32, 0.25, 0.2, 0.15, 0.1)
RIGID_TOL = 1e-7


@dataclass(frozen=True)
class LoopModel:
    """What the linearised loop needs of the vehicle and the command path (SI units)."""

    k_d: float = 2.0
    lag_s: float = 0.0
    drag_per_s: float = 0.0
    attitude_wn: float = 15.0
    delay_s: float = 0.02
    rate_hz: float = 50.0
    velocity_filter_s: float = 0.2
    k_i: float = 0.3
    k_anchor: float = 0.0


@dataclass(frozen=True)
class Stability:
    """Worst non-rigid mode of the linearised flown loop."""

    zeta: float  # its damping ratio
    omega_radps: float  # its natural frequency |s|
    slowest_rate_per_s: float  # smallest decay rate -Re(s) over the non-rigid modes
    kappa: float = 1.0  # the potential-gain factor this was computed with

    @property
    def stable(self) -> bool:
        """True if every non-rigid mode decays."""
        return self.zeta > 0.0


def stiffness_matrix(spec: FormationSpec, gains: Gains, h_m: float = 1e-6) -> np.ndarray:
    """K (3N, 3N) = d u / d q of the law (no damping) at the target, in 1/s^2 (ENU, row-major
    agent x coordinate). Raises ValueError if the spec has no target coordinates."""
    if spec.target_enu_m is None:
        raise ValueError("the formation has no target coordinates to linearise about")
    if 3 * spec.n <= MODAL_MIN_COORDS:
        return _jacobian(spec, gains, h_m, wrt="q")
    return _pairwise_stiffness(spec, gains, h_m)


def _pairwise_stiffness(spec: FormationSpec, gains: Gains, h_m: float) -> np.ndarray:
    """K assembled from the pair terms' 3 x 3 Jacobians (O(pairs)) plus the volume terms'
    (:func:`companion.formation.law.volume_term_jacobian`, O(tuples)): the same K as
    :func:`_jacobian` (to finite-difference rounding), for large formations."""
    n = spec.n
    tgt = np.asarray(spec.target_enu_m, dtype=float)
    K4 = np.zeros((n, n, 3, 3))
    for a, b, J in pair_force_jacobians(spec, gains, tgt, h_m):
        np.add.at(K4, (a, b), J)
        np.add.at(K4, (a, a), -J)
    K = K4.transpose(0, 2, 1, 3).reshape(3 * n, 3 * n)
    if len(spec.volumes) and gains.k_v != 0.0:
        K = K + volume_term_jacobian(spec, gains, tgt, "q", h_m)
    return K


def damping_matrix(spec: FormationSpec, gains: Gains, h_mps: float = 1e-6) -> np.ndarray:
    """D (3N, 3N) = d u / d p of the law at the target and rest (the volume lead's damping,
    zero for the paper's law), 1/s."""
    if gains.volume_lead_s <= 0.0 or len(spec.volumes) == 0 or gains.k_v == 0.0:
        return np.zeros((3 * spec.n, 3 * spec.n))
    # only the volume terms see velocities (the lead): each tuple's terms differenced on its
    # own four agents' velocities (the same D as differencing the whole law, O(tuples))
    return volume_term_jacobian(spec, gains, np.asarray(spec.target_enu_m, float), "p", h_mps)


def _jacobian(spec: FormationSpec, gains: Gains, h: float, wrt: str) -> np.ndarray:
    """Central differences of the law's u (no damping) at the target, at rest, w.r.t. every
    position (``wrt = "q"``) or velocity (``"p"``) coordinate: (3N, 3N)."""
    tgt = np.asarray(spec.target_enu_m, dtype=float)
    n = spec.n
    # coordinates per batch: the law's pair arrays stay below ~JACOBIAN_BATCH_ELEMENTS floats
    pairs = max(1, n * (n - 1) + 4 * len(spec.volumes))
    per = max(1, min(3 * n, JACOBIAN_BATCH_ELEMENTS // (2 * 3 * pairs)))
    J = np.empty((3 * n, 3 * n))
    for k0 in range(0, 3 * n, per):
        ks = range(k0, min(3 * n, k0 + per))
        d = np.zeros((2 * len(ks), n, 3))
        for r, k in enumerate(ks):
            d[2 * r].flat[k] = h
            d[2 * r + 1].flat[k] = -h
        q = tgt[None] + d if wrt == "q" else np.broadcast_to(tgt, d.shape)
        v = np.zeros_like(d) if wrt == "q" else d
        rep, res = view_control_parts(spec, gains, q, q, v, v)
        u = (rep + res).reshape(len(ks), 2, 3 * n)
        J[:, k0:k0 + len(ks)] = ((u[:, 0] - u[:, 1]) / (2.0 * h)).T
    return J


def loop_matrix(K: np.ndarray, m: LoopModel, D: np.ndarray | None = None) -> np.ndarray:
    """State matrix A of the linearised loop (see the module docstring), 1/s."""
    n = K.shape[0]
    I, Z = np.eye(n), np.zeros((n, n))  # noqa: E741 - the identity
    # states: q, p, a (realised), att, att', d (delayed command), vf, xi
    tau_d = max(m.delay_s + 0.5 / m.rate_hz, 1e-4)
    tau_a = max(m.lag_s, 1e-4)
    tau_f = max(m.velocity_filter_s, 1e-4)
    wn = m.attitude_wn
    anchor = -m.k_anchor * np.kron(np.full((n // 3, n // 3), 1.0 / (n // 3)), np.eye(3))
    Kd = K + anchor
    # command u = Kd q + D p - k_d vf + xi ; xi' = k_i Kd q ; vf' = u + (p - vf)/tau_f
    u_q, u_vf, u_xi = Kd, -m.k_d * I, I
    u_p = Z if D is None else D
    rows = [
        [Z, I, Z, Z, Z, Z, Z, Z],  # q' = p
        [Z, -m.drag_per_s * I, Z, I, Z, Z, Z, Z],  # p' = att - drag p
        [Z, Z, -I / tau_a, Z, Z, I / tau_a, Z, Z],  # a' = (d - a)/tau_a
        [Z, Z, Z, Z, I, Z, Z, Z],  # att' = att'
        [Z, Z, wn * wn * I, -wn * wn * I, -2 * wn * I, Z, Z, Z],  # att''
        [u_q / tau_d, u_p / tau_d, Z, Z, Z, -I / tau_d, u_vf / tau_d, u_xi / tau_d],  # d'
        [u_q, u_p + I / tau_f, Z, Z, Z, Z, u_vf - I / tau_f, u_xi],  # vf'
        [m.k_i * Kd, Z, Z, Z, Z, Z, Z, Z],  # xi'
    ]
    return np.block(rows)


#: above this many position coordinates (3N) the loop's modes come from K's eigenvalues
#: (:func:`modal_eigenvalues`): the full state matrix is 8 x 3N square (4800 at N = 200)
MODAL_MIN_COORDS = 3 * 24
#: eigenvalues of K below this fraction of its largest are its rigid-motion zeros (modal path)
RIGID_SNAP = 1e-3
#: bound on the floats of one batch of the finite-difference Jacobian (~8 MB per pair array)
JACOBIAN_BATCH_ELEMENTS = 1_000_000


def _mode_matrices(lam: np.ndarray, dd: np.ndarray, m: LoopModel) -> np.ndarray:
    """(M, 8, 8) state matrices of :func:`loop_matrix` for one mode each: K -> lam (with the
    anchor's share already in it), D -> dd, every identity block -> 1."""
    tau_d = max(m.delay_s + 0.5 / m.rate_hz, 1e-4)
    tau_a = max(m.lag_s, 1e-4)
    tau_f = max(m.velocity_filter_s, 1e-4)
    wn = m.attitude_wn
    A = np.zeros((len(lam), 8, 8), dtype=complex)
    A[:, 0, 1] = 1.0
    A[:, 1, 1], A[:, 1, 3] = -m.drag_per_s, 1.0
    A[:, 2, 2], A[:, 2, 5] = -1.0 / tau_a, 1.0 / tau_a
    A[:, 3, 4] = 1.0
    A[:, 4, 2], A[:, 4, 3], A[:, 4, 4] = wn * wn, -wn * wn, -2 * wn
    A[:, 5, 0], A[:, 5, 1], A[:, 5, 5] = lam / tau_d, dd / tau_d, -1.0 / tau_d
    A[:, 5, 6], A[:, 5, 7] = -m.k_d / tau_d, 1.0 / tau_d
    A[:, 6, 0], A[:, 6, 1] = lam, dd + 1.0 / tau_f
    A[:, 6, 6], A[:, 6, 7] = -m.k_d - 1.0 / tau_f, 1.0
    A[:, 7, 0] = m.k_i * lam
    return A


def _diag_in(Vi: np.ndarray, M: np.ndarray, V: np.ndarray) -> np.ndarray:
    """diag(Vi @ M @ V) with one matrix product (O(n^3) in BLAS, not a 3-operand einsum)."""
    return np.sum(Vi * (M @ V).T, axis=1)


class _Modes:
    """K's eigen-decomposition, computed once for every kappa of :func:`schedule`."""

    def __init__(self, K: np.ndarray, m: LoopModel, D: np.ndarray | None) -> None:
        n = K.shape[0]
        w, V = np.linalg.eig(K)
        Vi = np.linalg.inv(V)
        anchor = -m.k_anchor * np.kron(np.full((n // 3, n // 3), 1.0 / (n // 3)), np.eye(3))
        # K's rigid-motion zeros are exact, but eig of the non-symmetric K returns them as
        # ~1e-7 x its largest eigenvalue (a defective zero): snap them, or their 8 x 8 loops
        # report spurious slow real modes
        # a rigid formation's K has exactly 6 rigid-motion zeros: the 6 smallest |w|, when
        # below RIGID_SNAP x the largest
        small = np.argsort(np.abs(w))[: min(6, n)]
        rigid = np.zeros(n, bool)
        rigid[small] = np.abs(w[small]) < RIGID_SNAP * max(float(np.abs(w).max()), 1e-300)
        self.lam = np.where(rigid, 0.0, w)
        a = _diag_in(Vi, anchor, V).astype(complex)
        if rigid.any():
            # the rigid zeros are degenerate: eig's basis of them mixes translations and
            # rotations, in which the anchor is not diagonal. The anchor maps that subspace
            # into itself (onto the translations) and K is zero there: its eigenvalues on the
            # subspace (-k_anchor x 3 and 0 x 3) are the loop's exactly
            ar = np.linalg.eigvals(Vi[rigid] @ anchor @ V[:, rigid])
            a[rigid] = np.where(np.abs(ar) < 0.5 * m.k_anchor, 0.0, ar)
        self.anchor = a
        self.rigid = rigid
        self.d = np.zeros(n) if D is None else _diag_in(Vi, D, V)

    def eigenvalues(self, m: LoopModel, kappa: float) -> np.ndarray:
        lam = kappa * self.lam + self.anchor
        zero = self.rigid & (lam == 0.0)
        A = _mode_matrices(lam, kappa * self.d, m)
        # a mode with lam = 0 (a rigid rotation): q and the integral xi are exact zeros of its
        # loop (column q and row xi vanish); deflate them, eig would split the defective pair
        # into +-sqrt(eps)
        out = [np.linalg.eigvals(A[~zero]).ravel()]
        if zero.any():
            out.append(np.linalg.eigvals(A[zero][:, 1:7, 1:7]).ravel())
            out.append(np.zeros(2 * int(zero.sum())))
        return np.concatenate(out)


def modal_eigenvalues(K: np.ndarray, m: LoopModel, kappa: float = 1.0,
                      D: np.ndarray | None = None) -> np.ndarray:
    """Eigenvalues (1/s) of :func:`loop_matrix` (kappa K, m, kappa D) from the modes of K: one
    8 x 8 loop per eigenvalue of K, with the anchor and D replaced by their diagonal in K's
    eigenbasis. Every block of the loop is a polynomial in K when D and the anchor commute with
    K, and then this is exact (no volume lead: D = 0; the anchor's common mode is a zero mode
    of a translation-invariant K); otherwise the cross-coupling of modes through the volume
    lead is left out (a first-order approximation). O((3N)^3) once, instead of O((24N)^3)."""
    return _Modes(K, m, D).eigenvalues(m, kappa)


def loop_stability(K: np.ndarray, m: LoopModel, kappa: float = 1.0,
                   D: np.ndarray | None = None, modes: _Modes | None = None) -> Stability:
    """Worst non-rigid mode of the loop with potential gains scaled by ``kappa``; above
    :data:`MODAL_MIN_COORDS` coordinates from K's modes (:func:`modal_eigenvalues`)."""
    if modes is None and K.shape[0] > MODAL_MIN_COORDS:
        modes = _Modes(K, m, D)
    if modes is not None:
        e = modes.eigenvalues(m, kappa)
    else:
        e = np.linalg.eigvals(loop_matrix(kappa * K, m, None if D is None else kappa * D))
    e = e[np.abs(e) > RIGID_TOL]
    zeta = -e.real / np.abs(e)
    i = int(np.argmin(zeta))
    return Stability(
        zeta=float(zeta[i]),
        omega_radps=float(np.abs(e[i])),
        slowest_rate_per_s=float(np.min(-e.real)),
        kappa=float(kappa),
    )


def schedule(K: np.ndarray, m: LoopModel, min_zeta: float = 0.3,
             D: np.ndarray | None = None) -> Stability:
    """The largest kappa of :data:`KAPPAS` whose worst mode has zeta >= ``min_zeta`` (or the
    best-damped one if none does); see the module docstring."""
    best: Stability | None = None
    modes = _Modes(K, m, D) if K.shape[0] > MODAL_MIN_COORDS else None
    for kappa in KAPPAS:
        st = loop_stability(K, m, kappa, D, modes)
        if st.zeta >= min_zeta:
            return st
        if best is None or st.zeta > best.zeta:
            best = st
    assert best is not None
    return best


def scaled_gains(gains: Gains, kappa: float) -> Gains:
    """``gains`` with k_a, k_r, k_v multiplied by ``kappa`` (k_d and the rest unchanged)."""
    return replace(gains, k_a=gains.k_a * kappa, k_r=gains.k_r * kappa, k_v=gains.k_v * kappa)
