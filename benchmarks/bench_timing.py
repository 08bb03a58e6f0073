"""Protocol timing of the emulator as a MAVSDK client sees it (REAL_SITL.md section 2 rows).

One flight per (flavour, timing): start ``sim-bridge vehicle`` (its own process, stopped by PID),
connect MAVSDK-Python (COMPANION_COMPUTER config, the companion's ``set_rate_*`` requests plus
imu/raw_imu), wait until every health flag is true, arm, take off to 5 m, hover, land and wait
for the disarm, counting STATUSTEXTs. Every time is wall-clock seconds:

* ``connect_s``: process start -> first autopilot; ``armable_s`` / ``local_ok_s`` / ``healthy_s``:
  process start -> ``is_armable`` / ``is_local_position_ok`` / all 7 health flags;
* ``armed_seen_s``: arm ACK -> ``armed()`` true; ``takeoff_4m_s``: ``action.takeoff()`` called
  (right after the arm ACK) -> 4 m up;
* ``land_mode_seen_s``: land ACK -> flight mode LAND; ``on_ground_s``: land ACK -> ``in_air()``
  false; ``disarm_after_s``: on ground -> ``armed()`` false.

Run: ``python3 benchmarks/bench_timing.py [--instance 50] [--autopilot px4|ardupilot]
[--timing real|fast]`` (default: all four combinations, instances 50 and 51); prints a
markdown table.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sim_bridge.ports import api_target_port  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
TAKEOFF_ALT_M = 5.0


@dataclass
class Timing:
    """What one probe flight measured (seconds; see the module docstring)."""

    autopilot: str
    timing: str
    connect_s: float = float("nan")
    armable_s: float = float("nan")
    local_ok_s: float = float("nan")
    healthy_s: float = float("nan")
    armed_seen_s: float = float("nan")
    takeoff_4m_s: float = float("nan")
    takeoff_call_s: float = float("nan")  # how long action.takeoff() took to return
    mode_after_takeoff: str = ""
    land_mode_seen_s: float = float("nan")
    on_ground_s: float = float("nan")
    disarm_after_s: float = float("nan")
    statustexts: int = 0
    rates: dict[str, str] = field(default_factory=dict)
    texts: list[str] = field(default_factory=list)


def _wait(cond, timeout_s: float, what: str, poll_s: float = 0.02) -> float:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout_s:
            raise TimeoutError(f"timeout after {timeout_s:.0f} s: {what}")
        time.sleep(poll_s)
    return time.monotonic()


def start_vehicle(instance: int, autopilot: str, timing: str, *extra: str) -> subprocess.Popen:
    """Start ``sim-bridge vehicle`` from this checkout (no GCS link)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    cmd = [sys.executable, "-m", "sim_bridge", "vehicle", "--instance", str(instance),
           "--autopilot", autopilot, "--timing", timing, "--gcs-port", "0", *extra]
    return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)


def stop(proc: subprocess.Popen) -> None:
    """SIGTERM by PID, SIGKILL after 5 s."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5.0)


def probe(autopilot: str, timing: str, instance: int, fly: bool = True) -> Timing:
    """Fly one probe flight against a fresh emulator process; returns what it measured."""
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.telemetry import Telemetry

    res = Timing(autopilot, timing)
    t_start = time.monotonic()
    proc = start_vehicle(instance, autopilot, timing)
    m = None
    try:
        m = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
        m.add_any_connection(f"udpin://127.0.0.1:{api_target_port(instance)}")
        system = m.first_autopilot(30.0)  # process start-up is slow on a loaded machine
        if system is None:
            raise RuntimeError("MAVSDK: no autopilot")
        res.connect_s = time.monotonic() - t_start
        tel, action = Telemetry(system), Action(system)
        lock = threading.Lock()

        def on_text(st, _ud=None) -> None:  # noqa: ANN001
            with lock:
                res.texts.append(st.text)

        tel.subscribe_status_text(on_text)
        for name, fn, hz in (("position_velocity_ned", tel.set_rate_position_velocity_ned, 50.0),
                             ("position", tel.set_rate_position, 5.0),
                             ("in_air", tel.set_rate_in_air, 5.0),
                             ("health", tel.set_rate_health, 5.0),
                             ("imu", tel.set_rate_imu, 5.0),
                             ("raw_imu", tel.set_rate_raw_imu, 5.0)):
            try:
                fn(hz)
                res.rates[name] = "ACCEPTED"
            except Exception as exc:  # noqa: BLE001 - record what MAVSDK said
                res.rates[name] = getattr(getattr(exc, "_result", None), "result",
                                          type(exc).__name__).__str__()

        def health():  # noqa: ANN202
            return tel.health()

        deadline = 90.0
        while time.monotonic() - t_start < deadline:
            h = health()
            now = time.monotonic() - t_start
            if h.is_armable and res.armable_s != res.armable_s:
                res.armable_s = now
            if h.is_local_position_ok and res.local_ok_s != res.local_ok_s:
                res.local_ok_s = now
            if all((h.is_gyrometer_calibration_ok, h.is_accelerometer_calibration_ok,
                    h.is_magnetometer_calibration_ok, h.is_local_position_ok,
                    h.is_global_position_ok, h.is_home_position_ok, h.is_armable)):
                res.healthy_s = now
                break
            time.sleep(0.02)
        else:
            raise TimeoutError("not healthy in 90 s")
        if not fly:
            return res
        action.set_takeoff_altitude(TAKEOFF_ALT_M)
        armed_at: list[float] = []
        tel.subscribe_armed(lambda armed, _ud=None: armed and not armed_at
                            and armed_at.append(time.monotonic()))
        action.arm()
        t_ack = time.monotonic()
        action.takeoff()  # at once, as the REAL_SITL.md probe did
        t_tko = t_ack
        res.takeoff_call_s = time.monotonic() - t_ack
        _wait(lambda: bool(armed_at), 5.0, "armed flag")
        res.armed_seen_s = armed_at[0] - t_ack
        t_ack = t_tko
        res.takeoff_4m_s = _wait(lambda: tel.position_velocity_ned().position.down_m < -4.0,
                                 30.0, "4 m") - t_ack
        time.sleep(3.0)
        res.mode_after_takeoff = tel.flight_mode().name
        action.land()
        t_ack = time.monotonic()
        res.land_mode_seen_s = _wait(lambda: tel.flight_mode().name == "LAND", 5.0,
                                     "mode LAND") - t_ack
        t_ground = _wait(lambda: not tel.in_air(), 60.0, "on ground")
        res.on_ground_s = t_ground - t_ack
        res.disarm_after_s = _wait(lambda: not tel.armed(), 30.0, "disarmed") - t_ground
        time.sleep(0.5)
        with lock:
            res.statustexts = len(res.texts)
        return res
    finally:
        if m is not None:
            del m
        stop(proc)


def table(rows: list[Timing]) -> str:
    """Markdown table of ``rows`` (one column per probe)."""
    def f(x: float) -> str:
        return "-" if x != x else f"{x:.2f}"

    head = "| item | " + " | ".join(f"{r.autopilot} {r.timing}" for r in rows) + " |"
    lines = [head, "|---" * (len(rows) + 1) + "|"]
    for label, key in (("connect (first HEARTBEAT), s", "connect_s"),
                       ("armable, s after start", "armable_s"),
                       ("local position ok, s after start", "local_ok_s"),
                       ("boot to healthy (all 7 flags), s", "healthy_s"),
                       ("healthy after the first HEARTBEAT, s", "healthy_after_hb_s"),
                       ("armed flag after ACK, s", "armed_seen_s"),
                       ("take-off to 4 m, s", "takeoff_4m_s"),
                       ("mode after take-off", "mode_after_takeoff"),
                       ("LAND mode seen after ACK, s", "land_mode_seen_s"),
                       ("land (from 5 m) to on-ground, s", "on_ground_s"),
                       ("on-ground to disarmed, s", "disarm_after_s"),
                       ("STATUSTEXT in the flight", "statustexts")):
        vals = [r.healthy_s - r.connect_s if key == "healthy_after_hb_s" else getattr(r, key)
                for r in rows]
        cells = [f(v) if isinstance(v, float) else str(v) for v in vals]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines.append("| set_rate_imu/health/raw_imu | " + " | ".join(
        ", ".join(r.rates.get(k, "?") for k in ("imu", "health", "raw_imu")) for r in rows)
        + " |")
    return "\n".join(lines)


def main() -> int:
    """CLI: run the probes, print the table (and each result as a dict)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--instance", type=int, default=50, help="emulator instance (default 50)")
    ap.add_argument("--autopilot", choices=("px4", "ardupilot"), default=None)
    ap.add_argument("--timing", choices=("real", "fast"), default=None)
    args = ap.parse_args()
    rows = []
    for autopilot in [args.autopilot] if args.autopilot else ["px4", "ardupilot"]:
        for timing in [args.timing] if args.timing else ["real", "fast"]:
            r = probe(autopilot, timing, args.instance)
            print({k: v for k, v in asdict(r).items() if k != "texts"}, flush=True)
            rows.append(r)
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
