"""The probe of REAL_SITL.md §1 against the emulator, per flavour and response, over MAVSDK.

For each response (ideal, realistic) the px4 flavour (instance 40) and the ardupilot flavour
(instance 41) are flown at the same time, each as its own `sim-bridge vehicle` process, by a
real MAVSDK client (``benchmarks/probe_mavsdk.py``). The px4 flavour's realistic response is
flown twice: with the bias fitted for REAL_SITL's probe vehicle (the truth figures are that
vehicle's) and with the instance's own seeded bias (``--response-bias auto``, the default).
Every vehicle runs with ``--estimate none --timing fast`` (the response alone, quick start).
Prints a Markdown table: emulator vs REAL_SITL.md, and the figures outside the test tolerance.

Usage: python3 benchmarks/bench_probe.py
"""

from __future__ import annotations

import os
import select
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.probe_figures import (  # noqa: E402
    ARDUCOPTER,
    FIGURES,
    PX4_EKF,
    PX4_TRUTH,
    tolerance,
)
from benchmarks.probe_mavsdk import ProbeClient  # noqa: E402
from flightmodel.response import PX4_SIH_PROBE_BIAS_ENU  # noqa: E402

_E, _N, _U = PX4_SIH_PROBE_BIAS_ENU
PROBE_BIAS = f"--response-bias={_N},{_E},{-_U}"
COMMON = ["--estimate", "none", "--timing", "fast"]
"""The probe measures the response: no estimate errors (PX4's figures are ground truth), fast
start-up."""


def fly(flavour: str, instance: int, options: list[str]) -> tuple[np.ndarray, str]:
    """Start one emulator process, probe it, stop it by PID; (figures, its ready line)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge", "vehicle", "--instance", str(instance),
         "--autopilot", flavour, "--gcs-port", "0", *options, *COMMON],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready = ""
        deadline = time.monotonic() + 15.0
        while "ready" not in ready:
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError(f"vehicle {instance} not ready: {proc.stderr.read()[:300]}")
            if select.select([proc.stdout], [], [], 0.2)[0]:
                ready = proc.stdout.readline()
        client = ProbeClient(instance)
        try:
            return client.probe(), ready.strip()
        finally:
            client.close()
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5.0)


def main() -> int:
    """Fly every case and print the table."""
    load0 = os.getloadavg()
    rounds = [
        [("px4 ideal", "px4", 40, ["--response", "ideal"]),
         ("ardupilot ideal", "ardupilot", 41, ["--response", "ideal"])],
        [("px4 realistic, probe-vehicle bias", "px4", 40, ["--response", "realistic",
                                                            PROBE_BIAS]),
         ("ardupilot realistic", "ardupilot", 41, ["--response", "realistic"])],
        [("px4 realistic, own seeded bias", "px4", 40, ["--response", "realistic"])],
    ]
    got: dict[str, np.ndarray] = {}
    for cases in rounds:
        with ThreadPoolExecutor(max_workers=len(cases)) as pool:
            futs = {name: pool.submit(fly, fl, inst, opts) for name, fl, inst, opts in cases}
            for name, fut in futs.items():
                got[name], ready = fut.result(timeout=240.0)
                print(f"{name}: {ready}", file=sys.stderr)
    print(f"2 vehicles at a time, 2 cores; load average {load0[0]:.2f} at start, "
          f"{os.getloadavg()[0]:.2f} at the end\n")
    print("### px4 flavour vs PX4 SIH (REAL_SITL.md §1)")
    print("| figure | PX4 truth | PX4 EKF | emulator realistic, probe-vehicle bias | emulator "
          "realistic, own seeded bias | emulator ideal |")
    print("|---|---|---|---|---|---|")
    keys = ["px4 realistic, probe-vehicle bias", "px4 realistic, own seeded bias", "px4 ideal"]
    for i, f in enumerate(FIGURES):
        cells = " | ".join(_cell(got[k][i], PX4_TRUTH[i], tolerance(PX4_TRUTH)[i]) for k in keys)
        print(f"| {f} | {PX4_TRUTH[i]:.3f} | {PX4_EKF[i]:.3f} | {cells} |")
    print("\n### ardupilot flavour vs ArduCopter SITL (REAL_SITL.md §1)")
    print("| figure | ArduCopter | emulator realistic | emulator ideal |")
    print("|---|---|---|---|")
    keys = ["ardupilot realistic", "ardupilot ideal"]
    for i, f in enumerate(FIGURES):
        cells = " | ".join(_cell(got[k][i], ARDUCOPTER[i], tolerance(ARDUCOPTER)[i])
                           for k in keys)
        print(f"| {f} | {ARDUCOPTER[i]:.3f} | {cells} |")
    print("\n(* = outside the test tolerance: 20 % of the real value, at least 0.1 m/s / 0.2 m)")
    return 0


def _cell(x: float, ref: float, tol: float) -> str:
    return f"{x:.3f}{'' if abs(x - ref) <= tol else ' *'}"


if __name__ == "__main__":
    sys.exit(main())
