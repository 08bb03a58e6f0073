"""What a pymavlink vehicle link would cost per drone, against the MAVSDK link's measured cost.

No vehicle, no network beyond one loopback UDP socket: it measures, on this machine, the Python
CPU time (``time.thread_time``) of the work a pymavlink-based ``VehicleLink`` would do in the
companion's own process at 50 Hz:

- encode and send one SET_POSITION_TARGET_LOCAL_NED (accel-only, LOCAL_NED, type mask 3135)
  per step (``mav.set_position_target_local_ned_send`` over ``udpout`` to a loopback port);
- parse the telemetry the companion asks for (``MavsdkLink._request_streams``): per second
  50 LOCAL_POSITION_NED, 5 GLOBAL_POSITION_INT, 5 ATTITUDE, 1 ATTITUDE_QUATERNION, 1 HEARTBEAT,
  5 EXTENDED_SYS_STATE, 2 SYS_STATUS, as frames received from the autopilot (``parse_buffer``
  on the bytes an emulator would send).

It prints the CPU per second of flight, as % of one core. The MAVSDK link's figures (its
native threads and the setter call) come from ``benchmarks/bench_sitl_scale.py`` (per-thread
CPU) and ``benchmarks/bench_vehicle_link.py`` (the setter's call time).

Run:  python benchmarks/bench_link_floor.py [--seconds 5] [--rate 50]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

MIX = {  # messages per second the companion asks for (PX4 / ArduPilot, as MavsdkLink)
    "LOCAL_POSITION_NED": 50, "GLOBAL_POSITION_INT": 5, "ATTITUDE": 5,
    "ATTITUDE_QUATERNION": 1, "HEARTBEAT": 1, "EXTENDED_SYS_STATE": 5, "SYS_STATUS": 2,
}


def telemetry_second() -> bytes:
    """One second of the autopilot's telemetry as MAVLink 2 bytes (sysid 1, compid 1)."""
    m = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    out = bytearray()
    msgs = {
        "LOCAL_POSITION_NED": lambda: m.local_position_ned_encode(1000, 1.0, 2.0, -3.0, 0.1,
                                                                   0.2, -0.3),
        "GLOBAL_POSITION_INT": lambda: m.global_position_int_encode(1000, 473977420, 85455940,
                                                                     491000, 3000, 1, 2, 3, 0),
        "ATTITUDE": lambda: m.attitude_encode(1000, 0.01, 0.02, 1.5, 0.0, 0.0, 0.0),
        "ATTITUDE_QUATERNION": lambda: m.attitude_quaternion_encode(1000, 1.0, 0.0, 0.0, 0.0,
                                                                     0.0, 0.0, 0.0),
        "HEARTBEAT": lambda: m.heartbeat_encode(2, 12, 157, 393216, 4),
        "EXTENDED_SYS_STATE": lambda: m.extended_sys_state_encode(0, 2),
        "SYS_STATUS": lambda: m.sys_status_encode(0, 0, 0, 500, 12000, -1, 100, 0, 0, 0, 0, 0,
                                                  0),
    }
    for name, n in MIX.items():
        for _ in range(n):
            out += msgs[name]().pack(m)
    return bytes(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=int, default=5)
    ap.add_argument("--rate", type=float, default=50.0)
    args = ap.parse_args()
    conn = mavutil.mavlink_connection("udpout:127.0.0.1:9", source_system=1,
                                      source_component=191)  # fmt: skip
    steps = int(args.rate * args.seconds)
    t0 = time.thread_time()
    for _ in range(steps):
        conn.mav.set_position_target_local_ned_send(
            0, 1, 1, mavutil.mavlink.MAV_FRAME_LOCAL_NED, 3135,
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1, -0.2, 0.05, 0.0, 0.0)
    send_s = time.thread_time() - t0
    raw = telemetry_second()
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    n = 0
    t0 = time.thread_time()
    for _ in range(args.seconds):
        for k in range(0, len(raw), 280):  # datagram-sized chunks, as recvfrom hands them
            msgs = parser.parse_buffer(raw[k:k + 280]) or []
            n += len(msgs)
    parse_s = time.thread_time() - t0
    per_s = args.seconds
    print(f"pymavlink, {args.rate:g} Hz setpoints: encode+send {1e6 * send_s / steps:.0f} us per "
          f"setpoint = {100 * send_s / per_s:.2f} % of a core")
    print(f"pymavlink, telemetry parse: {n / per_s:.0f} msg/s, {1e6 * parse_s / max(n, 1):.0f} us "
          f"per message = {100 * parse_s / per_s:.2f} % of a core")
    print(f"pymavlink link floor (send + parse, no callbacks/sanitiser): "
          f"{100 * (send_s + parse_s) / per_s:.2f} % of a core; load {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
