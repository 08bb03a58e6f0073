"""The probe of REAL_SITL.md §1 and its reference figures (shared by the fit, the probe benchmark
and the tests).

Three profiles of accel-only setpoints from a hover at rest, NED as sent by MAVSDK
(``set_acceleration_ned``): (a) +1 m/s^2 north 3 s then -1 m/s^2 3 s; (b) +2 m/s^2 east 2 s then
0 for 2 s; (c) -0.5 m/s^2 down (climbing) 2 s. Eight figures, read at the step times, in the
table's units and signs (NED velocities m/s, distances m, altitude gained m).

The reference values are the *targets* of ``benchmarks/fit_response.py`` and of the tests'
tolerance; no model reads them.
"""

from __future__ import annotations

import numpy as np

# (name, [(accel NED (n, e, d) m/s^2, duration s), ...])
PROFILES: tuple[tuple[str, tuple[tuple[tuple[float, float, float], float], ...]], ...] = (
    ("a", (((1.0, 0.0, 0.0), 3.0), ((-1.0, 0.0, 0.0), 3.0))),
    ("b", (((0.0, 2.0, 0.0), 2.0), ((0.0, 0.0, 0.0), 2.0))),
    ("c", (((0.0, 0.0, -0.5), 2.0),)),
)

FIGURES: tuple[str, ...] = (
    "(a) v_n after +1 x 3 s",
    "(a) v_n at 6 s",
    "(a) north distance 0-6 s, m",
    "(b) v_e after +2 x 2 s",
    "(b) v_e at 4 s",
    "(b) east distance 0-4 s, m",
    "(c) v_d after -0.5 x 2 s",
    "(c) altitude gained 0-2 s, m",
)

IS_DISTANCE = np.array([False, False, True, False, False, True, False, True])

# REAL_SITL.md §1 (means)
PX4_TRUTH = np.array([0.850, -0.925, 0.59, 1.440, 0.093, 2.89, -0.399, 0.409])
PX4_EKF = np.array([0.684, -1.124, 0.04, 1.508, 0.001, 3.12, -0.373, 0.418])
ARDUCOPTER = np.array([2.783, 0.374, 9.61, 3.517, 4.113, 10.99, -0.978, 0.930])
REFERENCE = {"px4": PX4_TRUTH, "ardupilot": ARDUCOPTER}
"""What each flavour's emulator is compared with (PX4: SIH ground truth)."""


def tolerance(reference: np.ndarray) -> np.ndarray:
    """Allowed |emulator - real| per figure: 20 % of the real value, but at least 0.1 m/s for a
    velocity and 0.2 m for a distance (where the real value is near zero)."""
    floor = np.where(IS_DISTANCE, 0.2, 0.1)
    return np.maximum(0.2 * np.abs(reference), floor)


def figures_from_segments(segments: list[list[np.ndarray]]) -> np.ndarray:
    """The eight figures from, per profile, the local NED states ``[p(3), v(3)]`` sampled at
    the start of the profile and at the end of each of its steps."""
    (a0, a1, a2), (b0, b1, b2), (c0, c1) = segments
    return np.array([
        a1[3], a2[3], a2[0] - a0[0],
        b1[4], b2[4], b2[1] - b0[1],
        c1[5], -(c1[2] - c0[2]),
    ])  # fmt: skip


def point_mass_figures(model_factory) -> np.ndarray:
    """Run the probe on point masses: ``model_factory()`` returns a fresh
    ``flightmodel.response.PointMassBatch`` (any batch shape, at rest). Returns the figures,
    shape ``batch_shape + (8,)``. 500 Hz substeps."""
    h = 0.002
    segs = []
    for _, steps in PROFILES:
        m = model_factory()
        states = [_ned(m)]
        for a_ned, dur in steps:
            a_enu = np.array([a_ned[1], a_ned[0], -a_ned[2]])
            for _ in range(round(dur / h)):
                m.step(a_enu, h)
            states.append(_ned(m))
        segs.append(states)
    cols = [
        segs[0][1][..., 3], segs[0][2][..., 3], segs[0][2][..., 0] - segs[0][0][..., 0],
        segs[1][1][..., 4], segs[1][2][..., 4], segs[1][2][..., 1] - segs[1][0][..., 1],
        segs[2][1][..., 5], -(segs[2][1][..., 2] - segs[2][0][..., 2]),
    ]  # fmt: skip
    return np.stack(cols, axis=-1)


def _ned(m) -> np.ndarray:
    p, v = m.p, m.v
    return np.stack(
        (p[..., 1], p[..., 0], -p[..., 2], v[..., 1], v[..., 0], -v[..., 2]), axis=-1
    )


def airframe_figures(make_airframe) -> np.ndarray:
    """Run the probe in-process on emulator airframes: ``make_airframe()`` returns a fresh
    ``sim_bridge.airframe.Airframe``; it is put in a hover at rest at 5 m and driven at 50 Hz
    (the MAVSDK setpoint rate). Returns the eight figures."""
    dt = 0.02
    segs = []
    for _, steps in PROFILES:
        af = make_airframe()
        af.reset((0.0, 0.0, 5.0))
        states = [_ned_airframe(af)]
        for a_ned, dur in steps:
            a_enu = np.array([a_ned[1], a_ned[0], -a_ned[2]])
            for _ in range(round(dur / dt)):
                af.step(dt, a_enu, 0.0, True)
            states.append(_ned_airframe(af))
        segs.append(states)
    return figures_from_segments(segs)


def _ned_airframe(af) -> np.ndarray:
    x, y, z, vx, vy, vz = af.state[0:6]
    return np.array([y, x, -z, vy, vx, -vz])
