"""The convergence criterion of a formation (one definition, used by the companion and the report).

A formation is judged on its edges and its volume tuples (ENU m, m^3, s):

- edge (i, j) with desired length d_ij and measured r_ij: error e_ij = r_ij - d_ij (m);
  tolerance ``tol_ij = max(distance_tol_m, distance_tol * d_ij)``;
- volume tuple with desired signed volume alpha* and measured alpha: error alpha - alpha* (m^3);
  tolerance ``tol_v = max(volume_tol_m * g, volume_tol * |alpha*|)`` where g (m^2) is the
  largest |d alpha / d q_k| over the tuple's four vertices at the measured positions (one third
  of the largest face area): ``volume_tol_m * g`` is the most one vertex moved by
  ``volume_tol_m`` metres can change the volume, so ``volume_tol_m`` is the position-equivalent
  of ``distance_tol_m`` (an edge changes by at most the distance one endpoint moves);
  and the filtered volume has alpha*'s sign;
- the errors are low-passed first (first-order, time constant ``filter_s``, signed errors, so
  zero-mean estimate noise averages out; the first sample initialises the filter);
- hysteresis: CONVERGED is entered when every filtered error is within its tolerance and left
  only when some filtered error exceeds ``exit_factor`` times its tolerance (or the sign is
  wrong, or a needed position is unknown). One noisy sample does not flip it.

Defaults (mission ``[phases]``): relative 1 % / 2 % (``converged_distance_tol`` /
``converged_volume_tol``, as before) and absolute 0.3 m / 0.3 m (``converged_distance_tol_m`` /
``converged_volume_tol_m``), 1 s filter (``converged_filter_s``), exit at 2 x. The absolute
floor is what a GPS-grade estimate (about 0.2 m position noise per vehicle, so about 0.28 m on
an edge) can show; with an RTK-grade estimate set it to a few cm. ``converged_distance_tol_m =
converged_volume_tol_m = converged_filter_s = 0`` gives the old purely relative, unfiltered test.

Pure: numpy in, numpy out, no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

CONVERGED_EXIT_FACTOR = 2.0  # leave CONVERGED above 2 x the tolerance (hysteresis)

RULE_TEXT = (
    "edge ok if |filtered(r - d)| <= max(distance_tolerance_m, distance_tolerance * d); "
    "volume ok if |filtered(alpha - alpha*)| <= max(volume_tolerance_m * g, "
    "volume_tolerance * |alpha*|) with g = max_k |d alpha/d q_k| and alpha*'s sign; "
    "first-order filter of time constant convergence_filter_s on the signed errors; "
    "converged when all ok, left when some error exceeds convergence_exit_factor x its tolerance"
)


@dataclass(frozen=True)
class ConvergenceRule:
    """Tolerances of the criterion (module docstring). Relative ones are fractions; absolute
    ones metres; ``filter_s`` seconds (0 = no filter); ``exit_factor`` >= 1."""

    distance_tol: float = 0.01
    volume_tol: float = 0.02
    distance_tol_m: float = 0.3
    volume_tol_m: float = 0.3
    filter_s: float = 1.0
    exit_factor: float = CONVERGED_EXIT_FACTOR

    @classmethod
    def from_phases(cls, phases: Any) -> ConvergenceRule:
        """From a mission's ``[phases]`` section (``companion.config.PhasesSection``)."""
        d = cls()
        return cls(
            distance_tol=float(getattr(phases, "converged_distance_tol", d.distance_tol)),
            volume_tol=float(getattr(phases, "converged_volume_tol", d.volume_tol)),
            distance_tol_m=float(getattr(phases, "converged_distance_tol_m", d.distance_tol_m)),
            volume_tol_m=float(getattr(phases, "converged_volume_tol_m", d.volume_tol_m)),
            filter_s=float(getattr(phases, "converged_filter_s", d.filter_s)),
        )

    @classmethod
    def relative(cls, distance_tol: float, volume_tol: float) -> ConvergenceRule:
        """The old criterion: relative tolerances only, no filter, no hysteresis."""
        return cls(distance_tol, volume_tol, 0.0, 0.0, 0.0, 1.0)

    def report_fields(self) -> dict[str, Any]:
        """The report.json fields that say which criterion was used."""
        return {
            "distance_tolerance": self.distance_tol,
            "volume_tolerance": self.volume_tol,
            "distance_tolerance_m": self.distance_tol_m,
            "volume_tolerance_m": self.volume_tol_m,
            "convergence_filter_s": self.filter_s,
            "convergence_exit_factor": self.exit_factor,
            "convergence_rule": RULE_TEXT,
        }


def distance_tolerance_m(rule: ConvergenceRule, d_m: np.ndarray) -> np.ndarray:
    """Tolerance (m) of edges of desired length ``d_m`` (...): max(abs, rel * d)."""
    return np.maximum(rule.distance_tol_m, rule.distance_tol * np.abs(np.asarray(d_m, float)))


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of 3-vectors (..., 3), component by component (``np.cross`` costs ~2.5x more on
    the few small arrays of one control step)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0), axis=-1)


def volume_gradient_m2(q4_m: np.ndarray) -> np.ndarray:
    """g = max_k |d alpha / d q_k| (m^2) of ordered tuples ``q4_m`` (..., 4, 3) ENU m, with
    alpha = r_12 . (r_13 x r_14) / 6: one third of the tuple's largest face area. -> (...)."""
    q = np.asarray(q4_m, float)
    r2, r3, r4 = (q[..., k, :] - q[..., 0, :] for k in (1, 2, 3))
    g2 = cross3(r3, r4) / 6.0
    g3 = cross3(r4, r2) / 6.0
    g4 = cross3(r2, r3) / 6.0
    g1 = -(g2 + g3 + g4)
    grads = np.stack([g1, g2, g3, g4], axis=-2)
    return np.sqrt(np.max(np.einsum("...k,...k->...", grads, grads), axis=-1))


def volume_tolerance_m3(
    rule: ConvergenceRule, alpha_star_m3: np.ndarray, gradient_m2: np.ndarray
) -> np.ndarray:
    """Tolerance (m^3) of volumes alpha* (...) with gradients g (...):
    max(volume_tol_m * g, volume_tol * |alpha*|)."""
    a = np.abs(np.asarray(alpha_star_m3, float))
    return np.maximum(rule.volume_tol_m * np.asarray(gradient_m2, float), rule.volume_tol * a)


def within(
    rule: ConvergenceRule,
    dist_err_m: np.ndarray,
    d_m: np.ndarray,
    vol_err_m3: np.ndarray,
    alpha_star_m3: np.ndarray,
    gradient_m2: np.ndarray,
    factor: float = 1.0,
) -> np.ndarray:
    """Every edge and volume within ``factor`` x its tolerance, volumes with alpha*'s sign.

    ``dist_err_m`` (..., E) = r - d, ``d_m`` (E,); ``vol_err_m3`` (..., L) = alpha - alpha*,
    ``alpha_star_m3`` (L,), ``gradient_m2`` (..., L). NaN errors are not within. -> (...) bool.
    """
    e = np.asarray(dist_err_m, float)
    v = np.asarray(vol_err_m3, float)
    a = np.asarray(alpha_star_m3, float)
    with np.errstate(invalid="ignore"):
        ok = np.all(np.abs(e) <= factor * distance_tolerance_m(rule, d_m), axis=-1)
        if a.size:
            tol_v = volume_tolerance_m3(rule, a, gradient_m2)
            ok &= np.all(np.abs(v) <= factor * tol_v, axis=-1)
            ok &= np.all(np.sign(a + v) == np.sign(a), axis=-1)
    return ok


def filter_alpha(dt_s: float, filter_s: float) -> float:
    """Weight of a new sample in the first-order filter: 1 - exp(-dt / filter_s) (1 if off)."""
    if filter_s <= 0.0 or not math.isfinite(dt_s):
        return 1.0
    return 1.0 - math.exp(-max(dt_s, 0.0) / filter_s)


def filter_series(t_s: np.ndarray, x: np.ndarray, filter_s: float) -> np.ndarray:
    """First-order low-pass of ``x`` (T, ...) sampled at ``t_s`` (T,) s, time constant
    ``filter_s`` (s; 0 = unchanged), initialised with the first sample. -> (T, ...)."""
    x = np.asarray(x, float)
    if filter_s <= 0.0 or len(x) == 0:
        return x.copy()
    t = np.asarray(t_s, float)
    w = 1.0 - np.exp(-np.maximum(np.diff(t), 0.0) / filter_s)
    y = np.empty_like(x)
    y[0] = x[0]
    for k in range(1, len(x)):
        y[k] = y[k - 1] + w[k - 1] * (x[k] - y[k - 1])
    return y


def hysteresis(enter: np.ndarray, stay: np.ndarray) -> np.ndarray:
    """State (T, ...) bool along axis 0: becomes True where ``enter``, stays True while
    ``stay`` (``enter`` implies ``stay``), False otherwise; other axes (runs) independent."""
    enter = np.asarray(enter, bool)
    stay = np.asarray(stay, bool) | enter
    out = np.zeros(enter.shape, bool)
    state = np.zeros(enter.shape[1:], bool)
    for k in range(len(enter)):
        state = enter[k] | (state & stay[k])
        out[k] = state
    return out


def converged_series(
    rule: ConvergenceRule,
    t_s: np.ndarray,
    dist_err_m: np.ndarray,
    d_m: np.ndarray,
    vol_err_m3: np.ndarray,
    alpha_star_m3: np.ndarray,
    gradient_m2: np.ndarray,
) -> np.ndarray:
    """The CONVERGED state at every sample of a time series (T,) (filter + hysteresis), from
    the raw errors (T, E) and (T, L) and the gradients (T, L) (see :func:`within`)."""
    e = filter_series(t_s, dist_err_m, rule.filter_s)
    v = filter_series(t_s, vol_err_m3, rule.filter_s)
    enter = within(rule, e, d_m, v, alpha_star_m3, gradient_m2)
    stay = within(rule, e, d_m, v, alpha_star_m3, gradient_m2, rule.exit_factor)
    return hysteresis(enter, stay)


class ConvergenceTracker:
    """The same criterion sample by sample (the companion's own edges and tuples).

    :meth:`update` with the time and this step's raw errors; returns the CONVERGED state. A
    step with an unknown (NaN) error is not converged and restarts the filter.
    """

    def __init__(self, rule: ConvergenceRule) -> None:
        self.rule = rule
        self._t: float | None = None
        self._e: np.ndarray | None = None
        self._v: np.ndarray | None = None
        self.state = False

    def reset(self) -> None:
        """Forget the filter and the state (e.g. when the formation phase is left)."""
        self._t = self._e = self._v = None
        self.state = False

    def update(
        self,
        t_s: float,
        dist_err_m: np.ndarray,
        d_m: np.ndarray,
        vol_err_m3: np.ndarray,
        alpha_star_m3: np.ndarray,
        gradient_m2: np.ndarray,
    ) -> bool:
        """Feed one sample (t monotonic s; errors as in :func:`within`); -> converged."""
        e = np.asarray(dist_err_m, float)
        v = np.asarray(vol_err_m3, float)
        if not (np.all(np.isfinite(e)) and np.all(np.isfinite(v))):
            self.reset()
            return False
        if self._t is None or self._e is None or self._v is None or self._e.shape != e.shape \
                or self._v.shape != v.shape:
            self._e, self._v = e.copy(), v.copy()
        else:
            w = filter_alpha(t_s - self._t, self.rule.filter_s)
            self._e = self._e + w * (e - self._e)
            self._v = self._v + w * (v - self._v)
        self._t = t_s
        factor = self.rule.exit_factor if self.state else 1.0
        self.state = bool(
            within(self.rule, self._e, d_m, self._v, alpha_star_m3, gradient_m2, factor)
        )
        return self.state

    @property
    def filtered(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The filtered (distance, volume) errors of the last update (None before the first)."""
        return self._e, self._v
