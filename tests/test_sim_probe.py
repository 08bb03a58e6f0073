"""The probe of REAL_SITL.md §1, flown by a real MAVSDK client against the real emulator process
over UDP: every figure within +-20 % of the real autopilot's (PX4: SIH ground truth), or within
0.1 m/s / 0.2 m where the real value is near zero (``benchmarks/probe_figures.tolerance``).

Ports: emulator instances 40 (px4 flavour) and 41 (ardupilot flavour), flown concurrently.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from benchmarks.probe_figures import FIGURES, REFERENCE, tolerance
from benchmarks.probe_mavsdk import ProbeClient
from flightmodel.response import PX4_SIH_PROBE_BIAS_ENU
from tests.test_sim_mavlink import wait_ready

VEHICLE_OPTIONS: list[str] = ["--estimate", "none", "--timing", "fast"]
"""Extra command-line options for every probed vehicle: the probe measures the response, so the
estimate errors are off (the figures are compared with PX4's ground truth) and the start-up is
fast (the real timing only makes the test wait)."""

_E, _N, _U = PX4_SIH_PROBE_BIAS_ENU
CASES = {
    # flavour: (instance, options). PX4: the real probe vehicle's bias (fitted on its figures by
    # benchmarks/fit_response.py), since the truth figures are that vehicle's; ArduCopter: none.
    "px4": (40, ["--response", "realistic", f"--response-bias={_N},{_E},{-_U}"]),
    "ardupilot": (41, ["--response", "realistic"]),
}


def _fly(spawn, flavour: str) -> np.ndarray:
    instance, options = CASES[flavour]
    proc = spawn("sim-bridge", "vehicle", "--instance", str(instance), "--autopilot", flavour,
                 "--gcs-port", "0", *options, *VEHICLE_OPTIONS)
    wait_ready(proc)
    client = ProbeClient(instance)
    try:
        return client.probe()
    finally:
        client.close()


@pytest.mark.slow
def test_probe_realistic_matches_the_real_autopilots(spawn) -> None:
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = {f: pool.submit(_fly, spawn, f) for f in CASES}
        got = {f: fut.result(timeout=180.0) for f, fut in futures.items()}
    bad = []
    for flavour, figs in got.items():
        ref = REFERENCE[flavour]
        for name, x, r, tol in zip(FIGURES, figs, ref, tolerance(ref), strict=True):
            assert math.isfinite(x)
            if abs(x - r) > tol:
                bad.append(f"{flavour} {name}: {x:+.3f}, real {r:+.3f} (+-{tol:.3f})")
    assert not bad, bad
