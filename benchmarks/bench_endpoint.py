"""CPU cost of one emulated vehicle's MAVLink side, stepped on a simulated clock (no wall clock).

One ``EmulatedVehicle`` (PX4 flavour, ideal response, GCS link off) on a private port range
(binds 127.0.0.1:24900, sends to 25900 where this script drains a sink socket) is armed and
hovering; every 20 ms of simulated time a client socket sends it one
SET_POSITION_TARGET_LOCAL_NED (a companion's 50 Hz setpoint stream). The vehicle is stepped
tick by tick at 250 Hz: ``tick`` (autopilot + airframe), ``service`` (heartbeat, PX4 API-link
streams: ~130 messages/s encoded and sent over UDP) and, when a setpoint is waiting, ``receive``
(decode, handle). Reported: CPU microseconds per simulated second, for the whole vehicle and for
its MAVLink side alone (service + receive), best of ``--repeat`` runs (process time, so other
load on the machine matters little). ``--vehicles N`` steps N such vehicles together (ports
24900+k / 25900+k), as ``sim-bridge swarm`` does; the figures stay per vehicle.

The script only uses ``EmulatedVehicle``'s ``tick``/``service``/``receive``/``sockets``, so the
same file copied into an older checkout's ``benchmarks/`` measures that checkout (without
``--signing``). ``--signing``: MAVLink 2 signing on (``signing_key``): every frame the vehicle
sends is signed, every setpoint is signed by the client (a fresh timestamp each, packed outside
the measured time) and verified by the vehicle; ``setpoints_handled`` shows none was refused.

    python3 benchmarks/bench_endpoint.py [--seconds 20] [--repeat 5] [--vehicles 1] [--signing]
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


KEY = bytes(range(1, 33))


def run_once(sim_seconds: float, count: int = 1, signing: bool = False) -> dict:
    """One measured run of ``count`` vehicles stepped together; CPU seconds of the whole
    vehicles and of their MAVLink side, per vehicle."""
    sinks, vehicles = [], []
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav = common.MAVLink(None, srcSystem=255, srcComponent=190)
    kw = {}
    if signing:
        kw["signing_key"] = KEY
        mav.signing.secret_key = KEY
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)
    try:
        for k in range(count):
            sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sink.bind(("127.0.0.1", TARGET_PORT + k))
            sink.setblocking(False)
            sinks.append(sink)
            vehicles.append(EmulatedVehicle(k, gcs_port=0, api_bind_port=BIND_PORT + k,
                                            api_target_port=TARGET_PORT + k, **kw))
        rxs = [v.sockets[0] for v in vehicles]
        for v in vehicles:
            v.autopilot.update(0.0, v.state_ned())
            assert v.autopilot.arm(0.0).ok and v.autopilot.takeoff(0.0, math.nan).ok
        t = 0.0
        for _ in range(int(4.0 / TICK_S)):  # climb to the hover
            for v in vehicles:
                v.tick(t, TICK_S)
            t += TICK_S
            for v in vehicles:
                v.service(t)
            for sink in sinks:
                _drain(sink)
        setpoints = [mav.set_position_target_local_ned_encode(
            0, k + 1, 1, common.MAV_FRAME_LOCAL_NED, 0b0000_1001_1100_0111, 0, 0, 0, 0.0, 0, 0,
            0, 0, 0, 0, 0) for k in range(count)]
        n_ticks = int(sim_seconds / TICK_S)
        cpu_tick = cpu_mav = 0.0
        for k in range(n_ticks):
            if k % 5 == 0:
                for j in range(count):  # packed each time: a signed frame is sent once
                    client.sendto(setpoints[j].pack(mav), ("127.0.0.1", BIND_PORT + j))
            c0 = time.process_time()
            for v in vehicles:
                v.tick(t, TICK_S)
            c1 = time.process_time()
            t += TICK_S
            for v in vehicles:
                v.service(t)
            if k % 5 == 0:
                for v, rx in zip(vehicles, rxs, strict=True):
                    v.receive(rx, t)
            c2 = time.process_time()
            cpu_tick += c1 - c0
            cpu_mav += c2 - c1
            if k % 25 == 0:
                for sink in sinks:
                    _drain(sink)
        setpoints_handled = sum(v.endpoint.counters["setpoints"] for v in vehicles)
        refused = sum(v.endpoint.counters["signing_refused"] for v in vehicles)
        tx = sum(v.endpoint.counters["tx"] for v in vehicles)
    finally:
        for v in vehicles:
            v.close()
        for sink in sinks:
            sink.close()
        client.close()
    per = sim_seconds * count
    return {"cpu_us_per_sim_s_vehicle": (cpu_tick + cpu_mav) / per * 1e6,
            "cpu_us_per_sim_s_mavlink": cpu_mav / per * 1e6,
            "setpoints_handled": setpoints_handled, "signing_refused": refused,
            "messages_sent_per_sim_s": tx / (sim_seconds + 4.0) / count}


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
    ap.add_argument("--vehicles", type=int, default=1,
                    help="vehicles stepped together, each with its own setpoint stream "
                    "(figures are per vehicle)")
    ap.add_argument("--signing", action="store_true",
                    help="MAVLink 2 signing on (vehicle and client)")
    args = ap.parse_args()
    kw = {"signing": True} if args.signing else {}
    runs = [run_once(args.seconds, args.vehicles, **kw) for _ in range(args.repeat)]
    best = min(runs, key=lambda r: r["cpu_us_per_sim_s_mavlink"])
    out = {
        "vehicles": args.vehicles, "sim_seconds": args.seconds, "repeat": args.repeat,
        "signing": args.signing,
        "mavlink_us_per_sim_s_best": round(best["cpu_us_per_sim_s_mavlink"]),
        "mavlink_us_per_sim_s_all": [round(r["cpu_us_per_sim_s_mavlink"]) for r in runs],
        "vehicle_us_per_sim_s_best": round(min(r["cpu_us_per_sim_s_vehicle"] for r in runs)),
        "mavlink_cpu_percent_at_real_time": round(best["cpu_us_per_sim_s_mavlink"] / 1e4, 2),
        "setpoints_handled": best["setpoints_handled"],
        "signing_refused": best["signing_refused"],
        "messages_sent_per_sim_s": round(best["messages_sent_per_sim_s"], 1),
    }
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
