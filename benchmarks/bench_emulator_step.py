"""CPU cost of the emulator's quadcopter physics (sim_bridge.airframe.Airframe.step).

Measures, on this machine, in one Python process:
1. microseconds of CPU per simulated second for one vehicle (500 Hz RK4 physics with the
   linearization re-evaluated every substep), for autopilot ticks of 250 Hz and 50 Hz and for
   the ideal, realistic (px4 flavour: px4_sih) and arducopter responses, and the percent of one
   core that is at real time;
2. the same physics written with small numpy arrays (state as a (12,) array) instead of
   tuples of floats, to justify the choice of plain floats on the hot path;
3. how many airframes one process can step in real time: the estimate 1 s / (cost of one
   vehicle-second), then a check: N airframes stepped together at a 250 Hz tick for a few
   wall-clock seconds, reporting the worst lag behind wall time.

Usage: python3 benchmarks/bench_emulator_step.py [--seconds 10] [--check-seconds 3]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sim_bridge.airframe import Airframe  # noqa: E402
from sim_bridge.dynamics import QuadParams  # noqa: E402
from sim_bridge.linearization import Linearization  # noqa: E402


def manoeuvre(t: float) -> np.ndarray:
    """A formation-like command: 0.25 Hz sinusoids, ENU m/s^2."""
    w = 2 * math.pi * 0.25
    return np.array([1.5 * math.sin(w * t), 1.0 * math.sin(2 * w * t), 0.3 * math.sin(w * t)])


def cost_per_sim_second(response: str, tick_hz: float, sim_seconds: float) -> float:
    """CPU seconds per simulated second of one Airframe (process time)."""
    a = Airframe(response=response)
    a.reset((0.0, 0.0, 10.0))
    dt = 1.0 / tick_hz
    n = int(sim_seconds * tick_hz)
    cmds = [manoeuvre(k * dt) for k in range(n)]
    t0 = time.process_time()
    for c in cmds:
        a.step(dt, c, 0.0, True)
    return (time.process_time() - t0) / sim_seconds


# ---- the same physics with (12,) numpy arrays, for comparison ---------------------------


def derivatives_np(s: np.ndarray, thrust: float, tau: np.ndarray, p: QuadParams) -> np.ndarray:
    """Q1-Q3 on a numpy state (scalar trigonometry, array arithmetic)."""
    phi, theta, psi = s[6], s[7], s[8]
    w = s[9:12]
    cph, sph, cth, sth = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta)
    cps, sps = math.cos(psi), math.sin(psi)
    out = np.empty(12)
    out[0:3] = s[3:6]
    a = thrust / p.mass_kg
    out[3:6] = a * np.array(
        [cps * sth * cph + sps * sph, sps * sth * cph - cps * sph, cth * cph]
    ) - np.array([0.0, 0.0, p.g_mps2])
    wmat = np.array(
        [[1.0, sph * sth / cth, cph * sth / cth], [0.0, cph, -sph], [0.0, sph / cth, cph / cth]]
    )
    out[6:9] = wmat @ w
    inertia = np.array(p.inertia_kgm2)
    out[9:12] = (tau - np.cross(w, inertia * w)) / inertia
    return out


def cost_numpy_variant(sim_seconds: float) -> float:
    """CPU seconds per simulated second: 500 Hz RK4 on numpy arrays + the same linearization."""
    p = QuadParams()
    lin = Linearization(p)
    s = np.array([0.0, 0.0, 10.0] + [0.0] * 9)
    h = 1.0 / p.physics_rate_hz
    n = int(sim_seconds * p.physics_rate_hz)
    cmds = [manoeuvre(k * h).tolist() for k in range(n)]
    t0 = time.process_time()
    for c in cmds:
        thrust, tx, ty, tz, _ = lin.evaluate(tuple(s.tolist()), c[0], c[1], c[2], 0.0)
        tau = np.array([tx, ty, tz])
        k1 = derivatives_np(s, thrust, tau, p)
        k2 = derivatives_np(s + 0.5 * h * k1, thrust, tau, p)
        k3 = derivatives_np(s + 0.5 * h * k2, thrust, tau, p)
        k4 = derivatives_np(s + h * k3, thrust, tau, p)
        s = s + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
    return (time.process_time() - t0) / sim_seconds


def realtime_check(n_vehicles: int, seconds: float, tick_hz: float = 250.0) -> tuple[float, float]:
    """Step ``n_vehicles`` airframes at ``tick_hz`` against the wall clock.

    Returns (worst lag behind wall time [s], CPU seconds per wall second).
    """
    fleet = [Airframe() for _ in range(n_vehicles)]
    for i, a in enumerate(fleet):
        a.reset((float(i), 0.0, 10.0))
    dt = 1.0 / tick_hz
    start = time.perf_counter()
    cpu0 = time.process_time()
    worst = 0.0
    k = 0
    while True:
        due = start + k * dt
        now = time.perf_counter()
        if now - start >= seconds:
            break
        if now < due:
            time.sleep(due - now)
        else:
            worst = max(worst, now - due)
        c = manoeuvre(k * dt)
        for a in fleet:
            a.step(dt, c, 0.0, True)
        k += 1
    return worst, (time.process_time() - cpu0) / (time.perf_counter() - start)


def main() -> int:
    """Run the measurements and print a Markdown summary."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per case")
    ap.add_argument("--check-seconds", type=float, default=3.0, help="wall seconds, fleet check")
    args = ap.parse_args()
    rate = QuadParams().physics_rate_hz
    load = os.getloadavg()[0]
    print(
        f"physics {rate:.0f} Hz RK4, linearization every substep; {args.seconds:g} s simulated; "
        f"{os.cpu_count()} cores, load average {load:.2f} at start"
    )
    print("| case | CPU us per simulated s | us per substep | % of one core at real time |")
    print("|---|---|---|---|")
    costs = {}
    for response in ("ideal", "realistic", "arducopter"):
        for tick in (250.0, 50.0):
            # best of 3: the machine is shared, the minimum is the physics' own cost
            c = min(cost_per_sim_second(response, tick, args.seconds / 3) for _ in range(3))
            costs[(response, tick)] = c
            print(
                f"| Airframe, {response}, {tick:.0f} Hz tick | {c * 1e6:,.0f} | "
                f"{c * 1e6 / rate:.1f} | {100 * c:.2f} % |"
            )
    c_np = cost_numpy_variant(min(args.seconds, 4.0))
    print(
        f"| same physics with (12,) numpy arrays, no Airframe | {c_np * 1e6:,.0f} | "
        f"{c_np * 1e6 / rate:.1f} | {100 * c_np:.2f} % |"
    )
    worst_cost = costs[("ideal", 250.0)]
    n_est = int(1.0 / worst_cost)
    print(f"\nestimated airframes per process in real time (one core): {n_est}")
    for frac in (0.25, 0.5, 0.65, 0.8):
        n = max(1, int(n_est * frac))
        lag, cpu = realtime_check(n, args.check_seconds)
        print(
            f"real-time check: {n} airframes, 250 Hz tick, {args.check_seconds:g} s: "
            f"worst lag behind wall time {lag * 1e3:.1f} ms, CPU {100 * cpu:.0f} % of a core"
        )
    print(f"load average at the end: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
