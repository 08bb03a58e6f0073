"""Fit the physical constants of the px4_sih and arducopter responses to REAL_SITL.md §1.

The model is ``flightmodel.response.PointMassBatch`` (the response plus the emulator's attitude
lag: it moves like the emulator's vehicle, see tests/test_flightmodel_response.py). The probe
(``benchmarks/probe_figures.py``) is run for every candidate on a small grid of the physical
constants; the cost is the sum of squared figure errors, each in units of its tolerance (20 %
of the real value, at least 0.1 m/s / 0.2 m).

- px4_sih: drag [1/s] x lag [s] on a grid (the limits are PX4's defaults and do not engage);
  for each candidate, the probe vehicle's bias (b_e, b_n, b_u) by weighted linear least squares
  (the figures are linear in it: four runs per candidate give the unbiased figures and the
  sensitivity to each bias component). Target: PX4 SIH ground truth.
- arducopter: jerk limit [m/s^3] x lag [s] x drag [1/s], no bias. Target: ArduCopter SITL.

Usage: python3 benchmarks/fit_response.py [--top 5]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.probe_figures import (  # noqa: E402
    ARDUCOPTER,
    FIGURES,
    PX4_TRUTH,
    point_mass_figures,
    tolerance,
)
from flightmodel.response import ARDUCOPTER as AC_PARAMS  # noqa: E402
from flightmodel.response import PX4_SIH, PointMassBatch, ResponseParams  # noqa: E402


def px4_candidate(drag: float, lag: float) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Cost, fitted probe-vehicle bias (ENU), figures with it and without it, for px4_sih with
    ``drag`` [1/s] and ``lag`` [s]."""
    tol = tolerance(PX4_TRUTH)
    unit = 0.1
    biases = np.array([[0, 0, 0], [unit, 0, 0], [0, unit, 0], [0, 0, unit]], float)
    p = dataclasses.replace(PX4_SIH, drag_per_s=float(drag), lag_s=float(lag))
    f = point_mass_figures(lambda: PointMassBatch(p, (4,), bias_enu=biases))
    m0 = f[0]
    sens = (f[1:] - m0).T / unit  # (8 figures, 3 bias components)
    b, *_ = np.linalg.lstsq(sens / tol[:, None], (PX4_TRUTH - m0) / tol, rcond=None)
    m = m0 + sens @ b
    e = (m - PX4_TRUTH) / tol
    return float(e @ e), b, m, m0


def arducopter_candidate(jerk: float, lag: float, drag: float) -> tuple[float, np.ndarray]:
    """Cost and figures of arducopter with ``jerk`` [m/s^3], ``lag`` [s], ``drag`` [1/s]."""
    p = dataclasses.replace(AC_PARAMS, jerk_max_hor_mps3=jerk, jerk_max_vert_mps3=jerk,
                            lag_s=lag, drag_per_s=drag)
    m = point_mass_figures(lambda: PointMassBatch(p, ()))
    e = (m - ARDUCOPTER) / tolerance(ARDUCOPTER)
    return float(e @ e), m


def fit_px4(top: int) -> tuple[ResponseParams, np.ndarray]:
    """Grid over (drag, lag), bias by linear least squares; prints the best candidates."""
    tol = tolerance(PX4_TRUTH)
    rows = []
    for drag in np.round(np.arange(0.6, 1.41, 0.1), 3):
        for lag in np.round(np.arange(0.0, 0.41, 0.05), 3):
            cost, b, m, m0 = px4_candidate(float(drag), float(lag))
            rows.append((cost, float(drag), float(lag), b, m, m0))
    rows.sort(key=lambda r: r[0])
    print("px4_sih vs PX4 SIH truth: best (drag, lag) with the fitted probe-vehicle bias")
    print("| cost | drag 1/s | lag s | bias E, N, U m/s^2 (|hor|) | max |err|/tol |")
    print("|---|---|---|---|---|")
    for cost, drag, lag, b, m, _ in rows[:top]:
        mx = np.max(np.abs(m - PX4_TRUTH) / tol)
        print(f"| {cost:.3f} | {drag:.1f} | {lag:.2f} | {b[0]:+.3f}, {b[1]:+.3f}, {b[2]:+.3f} "
              f"({math.hypot(b[0], b[1]):.2f}) | {mx:.2f} |")
    _, drag, lag, b, m, m0 = rows[0]
    print("\nfigures at the best fit (with bias / without), vs PX4 truth:")
    for name, x, x0, r in zip(FIGURES, m, m0, PX4_TRUTH, strict=True):
        print(f"  {name:32s} {x:+7.3f} / {x0:+7.3f}   truth {r:+7.3f}")
    best = dataclasses.replace(PX4_SIH, drag_per_s=drag, lag_s=lag)
    return best, b


def fit_arducopter(top: int) -> ResponseParams:
    """Grid over (jerk, lag, drag); prints the best candidates."""
    tol = tolerance(ARDUCOPTER)
    rows = []
    for jerk in (3.0, 4.0, 5.0, 5.5, 6.0, 6.5, 7.0, 8.0, 10.0, math.inf):
        for lag in (0.0, 0.05, 0.1, 0.15):
            for drag in (0.0, 0.02, 0.05, 0.1):
                cost, m = arducopter_candidate(jerk, lag, drag)
                rows.append((cost, jerk, lag, drag, m))
    rows.sort(key=lambda r: r[0])
    print("\narducopter vs ArduCopter SITL: best (jerk, lag, drag)")
    print("| cost | jerk m/s^3 | lag s | drag 1/s | max |err|/tol |")
    print("|---|---|---|---|---|")
    for cost, jerk, lag, drag, m in rows[:top]:
        mx = np.max(np.abs(m - ARDUCOPTER) / tol)
        print(f"| {cost:.3f} | {jerk:g} | {lag:.2f} | {drag:.2f} | {mx:.2f} |")
    _, jerk, lag, drag, m = rows[0]
    print("\nfigures at the best fit, vs ArduCopter:")
    for name, x, r in zip(FIGURES, m, ARDUCOPTER, strict=True):
        print(f"  {name:32s} {x:+7.3f}   real {r:+7.3f}")
    return dataclasses.replace(AC_PARAMS, jerk_max_hor_mps3=jerk, jerk_max_vert_mps3=jerk,
                               lag_s=lag, drag_per_s=drag)


def main() -> int:
    """Run both fits; print the constants to compare with flightmodel/response.py."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--top", type=int, default=5, help="candidates to list per fit")
    args = ap.parse_args()
    px4, bias = fit_px4(args.top)
    ac = fit_arducopter(args.top)
    print("\nfitted constants:")
    print(f"  px4_sih:    drag_per_s={px4.drag_per_s:g}, lag_s={px4.lag_s:g}; probe-vehicle bias "
          f"ENU=({bias[0]:+.2f}, {bias[1]:+.2f}, {bias[2]:+.2f}) m/s^2")
    print(f"  arducopter: jerk={ac.jerk_max_hor_mps3:g} m/s^3, lag_s={ac.lag_s:g}, "
          f"drag_per_s={ac.drag_per_s:g}")
    print(f"  committed:  px4_sih drag {PX4_SIH.drag_per_s:g} lag {PX4_SIH.lag_s:g}; arducopter "
          f"jerk {AC_PARAMS.jerk_max_hor_mps3:g} lag {AC_PARAMS.lag_s:g} drag "
          f"{AC_PARAMS.drag_per_s:g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
