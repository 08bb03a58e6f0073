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

from companion.formation.law import view_control_parts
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
    return _jacobian(spec, gains, h_m, wrt="q")


def damping_matrix(spec: FormationSpec, gains: Gains, h_mps: float = 1e-6) -> np.ndarray:
    """D (3N, 3N) = d u / d p of the law at the target and rest (the volume lead's damping,
    zero for the paper's law), 1/s."""
    if gains.volume_lead_s <= 0.0:
        return np.zeros((3 * spec.n, 3 * spec.n))
    return _jacobian(spec, gains, h_mps, wrt="p")


def _jacobian(spec: FormationSpec, gains: Gains, h: float, wrt: str) -> np.ndarray:
    """Central differences of the law's u (no damping) at the target, at rest, w.r.t. every
    position (``wrt = "q"``) or velocity (``"p"``) coordinate: (3N, 3N)."""
    tgt = np.asarray(spec.target_enu_m, dtype=float)
    n = spec.n
    d = np.zeros((2 * 3 * n, n, 3))
    for k in range(3 * n):
        d[2 * k].flat[k] = h
        d[2 * k + 1].flat[k] = -h
    q = tgt[None] + d if wrt == "q" else np.broadcast_to(tgt, d.shape)
    v = np.zeros_like(d) if wrt == "q" else d
    rep, res = view_control_parts(spec, gains, q, q, v, v)
    u = (rep + res).reshape(3 * n, 2, 3 * n)
    return ((u[:, 0] - u[:, 1]) / (2.0 * h)).T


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


def loop_stability(K: np.ndarray, m: LoopModel, kappa: float = 1.0,
                   D: np.ndarray | None = None) -> Stability:
    """Worst non-rigid mode of the loop with potential gains scaled by ``kappa``."""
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
    for kappa in KAPPAS:
        st = loop_stability(K, m, kappa, D)
        if st.zeta >= min_zeta:
            return st
        if best is None or st.zeta > best.zeta:
            best = st
    assert best is not None
    return best


def scaled_gains(gains: Gains, kappa: float) -> Gains:
    """``gains`` with k_a, k_r, k_v multiplied by ``kappa`` (k_d and the rest unchanged)."""
    return replace(gains, k_a=gains.k_a * kappa, k_r=gains.k_r * kappa, k_v=gains.k_v * kappa)
