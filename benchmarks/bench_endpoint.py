"""CPU cost of one emulated vehicle's MAVLink side, stepped on a simulated clock (no wall clock).

One ``EmulatedVehicle`` (PX4 flavour, ideal response, GCS link off) on a private port range
(binds 127.0.0.1:24900, sends to 25900 where this script drains a sink socket) is armed and
hovering; every 20 ms of simulated time a client socket sends it one
SET_POSITION_TARGET_LOCAL_NED (a companion's 50 Hz setpoint stream). The vehicle is stepped
tick by tick at 250 Hz: ``tick`` (autopilot + airframe), ``service`` (heartbeat, PX4 API-link
streams: ~130 messages/s encoded and sent over UDP) and, when a setpoint is waiting, ``receive``
(decode, handle). Reported: CPU microseconds per simulated second, for the whole vehicle and for
its MAVLink side alone (service + receive), best of ``--repeat`` runs (process time, so other
load on the machine matters little).

The script only uses ``EmulatedVehicle``'s ``tick``/``service``/``receive``/``sockets``, so the
same file copied into an older checkout's ``benchmarks/`` measures that checkout.

    python3 benchmarks/bench_endpoint.py [--seconds 20] [--repeat 5]
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pymavlink.dialects.v20 import common  # noqa: E402

from sim_bridge.vehicle import EmulatedVehicle  # noqa: E402

BIND_PORT, TARGET_PORT = 24900, 25900
TICK_S = 1.0 / 250.0


def run_once(sim_seconds: float) -> dict:
    """One measured run; CPU seconds of the whole vehicle and of its MAVLink side."""
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", TARGET_PORT))
    sink.setblocking(False)
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav = common.MAVLink(None, srcSystem=255, srcComponent=190)
    v = EmulatedVehicle(0, gcs_port=0, api_bind_port=BIND_PORT, api_target_port=TARGET_PORT)
    try:
        rx = v.sockets[0]
        v.autopilot.update(0.0, v.state_ned())
        assert v.autopilot.arm(0.0).ok and v.autopilot.takeoff(0.0, math.nan).ok
        t = 0.0
        for _ in range(int(4.0 / TICK_S)):  # climb to the hover
            v.tick(t, TICK_S)
            t += TICK_S
            v.service(t)
            _drain(sink)
        setpoint = mav.set_position_target_local_ned_encode(
            0, 1, 1, common.MAV_FRAME_LOCAL_NED, 0b0000_1001_1100_0111, 0, 0, 0, 0.0, 0, 0,
            0, 0, 0, 0, 0).pack(mav)
        n_ticks = int(sim_seconds / TICK_S)
        cpu_tick = cpu_mav = 0.0
        received = 0
        for k in range(n_ticks):
            if k % 5 == 0:
                client.sendto(setpoint, ("127.0.0.1", BIND_PORT))
            c0 = time.process_time()
            v.tick(t, TICK_S)
            c1 = time.process_time()
            t += TICK_S
            v.service(t)
            if k % 5 == 0:
                v.receive(rx, t)
                received += 1
            c2 = time.process_time()
            cpu_tick += c1 - c0
            cpu_mav += c2 - c1
            if k % 25 == 0:
                _drain(sink)
        setpoints = v.endpoint.counters["setpoints"]
        tx = v.endpoint.counters["tx"]
    finally:
        v.close()
        sink.close()
        client.close()
    return {"cpu_us_per_sim_s_vehicle": (cpu_tick + cpu_mav) / sim_seconds * 1e6,
            "cpu_us_per_sim_s_mavlink": cpu_mav / sim_seconds * 1e6,
            "setpoints_handled": setpoints, "receives": received,
            "messages_sent_per_sim_s": tx / (sim_seconds + 4.0)}


def _drain(sock: socket.socket) -> None:
    while True:
        try:
            sock.recv(4096)
        except BlockingIOError:
            return


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated seconds per run")
    ap.add_argument("--repeat", type=int, default=5, help="runs; the best is reported")
    args = ap.parse_args()
    runs = [run_once(args.seconds) for _ in range(args.repeat)]
    best = min(runs, key=lambda r: r["cpu_us_per_sim_s_mavlink"])
    out = {
        "sim_seconds": args.seconds, "repeat": args.repeat,
        "mavlink_us_per_sim_s_best": round(best["cpu_us_per_sim_s_mavlink"]),
        "mavlink_us_per_sim_s_all": [round(r["cpu_us_per_sim_s_mavlink"]) for r in runs],
        "vehicle_us_per_sim_s_best": round(min(r["cpu_us_per_sim_s_vehicle"] for r in runs)),
        "mavlink_cpu_percent_at_real_time": round(best["cpu_us_per_sim_s_mavlink"] / 1e4, 2),
        "setpoints_handled": best["setpoints_handled"],
        "messages_sent_per_sim_s": round(best["messages_sent_per_sim_s"], 1),
    }
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
