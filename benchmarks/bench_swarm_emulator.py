"""One `sim-bridge swarm` process with 16/32/64 vehicles under the companions' traffic.

For each vehicle count N the script starts the real CLI, ``python -m sim_bridge swarm --count N
--instance-base B --gcs-port 0 --tick-hz 100`` (the tick `sim-bridge fly` uses for a swarm),
and a load generator in ANOTHER process that plays N companions over real UDP: it listens
where each vehicle sends (``sim_bridge.ports.api_target_port``), asks for the telemetry a
companion asks for (SET_MESSAGE_INTERVAL: LOCAL_POSITION_NED 50 Hz, GLOBAL_POSITION_INT 5 Hz,
ATTITUDE 5 Hz, ATTITUDE_QUATERNION 1 Hz, as ``MavsdkLink._request_streams``), sends a GCS
heartbeat at 1 Hz, arms, takes off, then streams SET_POSITION_TARGET_LOCAL_NED acceleration
setpoints (type mask 3135, a gentle per-vehicle sinusoid) at 50 Hz per vehicle and switches
to OFFBOARD. Once every vehicle is in OFFBOARD it measures for ``--seconds``:

- the swarm process's CPU (utime + stime from ``/proc/<pid>/stat``) as % of one core, and
  that divided by the integrated factor (CPU per simulated second: what it needs at real time,
  the figure that stays meaningful when a loaded machine starves it);
- the real-time factor: vehicle clock (LOCAL_POSITION_NED ``time_boot_ms``) advanced / wall
  time, the smallest over the vehicles (1.0 also when the loop skipped ahead), and the
  integrated factor: the same counting only steps < 100 ms, i.e. without the skips;
- the telemetry each vehicle delivered (datagrams/s, LOCAL_POSITION_NED/s, smallest and mean);
- at the end, the swarm's own line: ticks, wall time (achieved tick rate), overruns.

Instances B..B+N-1 bind their ports on 127.0.0.1 (``sim_bridge/ports.py``): run it in a
private network namespace (``ip netns add X; ip netns exec X ip link set lo up; ip netns exec
X python3 benchmarks/bench_swarm_emulator.py``) or with a --instance-base nobody uses.

    python3 benchmarks/bench_swarm_emulator.py --counts 16,32,64 --seconds 20
    python3 benchmarks/bench_swarm_emulator.py --in-process --counts 64 --seconds 5
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import selectors
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pymavlink.dialects.v20 import common as mav2  # noqa: E402

from sim_bridge.ports import api_target_port  # noqa: E402

CLK = os.sysconf("SC_CLK_TCK")
STREAMS_HZ = {32: 50.0, 33: 5.0, 30: 5.0, 31: 1.0}  # what the companion asks for
SETPOINT_HZ = 50.0
ACCEL_MASK = 3135  # accel only, LOCAL_NED (the companion's set_acceleration_ned)
PX4_OFFBOARD = (1 | 8 | 16 | 128, 6)  # base mode (custom, guided, stabilize, armed), main 6


def cpu_s(pid: int) -> float:
    """utime + stime of ``pid`` [s]."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK


class Companion:
    """One fake companion: a socket where the vehicle sends, an encoder, counters."""

    def __init__(self, instance: int) -> None:
        self.instance = instance
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", api_target_port(instance)))
        self.sock.setblocking(False)
        self.peer: tuple[str, int] | None = None
        self.out: list[bytes] = []
        self.mav = mav2.MAVLink(self, srcSystem=245, srcComponent=190)
        self.rx = mav2.MAVLink(None)
        self.n_dgrams = self.n_local = 0
        self.integrated_ms = 0  # vehicle time advanced in steps < 100 ms (not skipped ahead)
        self.first_local: tuple[float, int] | None = None
        self.last_local: tuple[float, int] | None = None
        self.mode = (0, 0)

    def write(self, buf: bytes) -> None:
        self.out.append(bytes(buf))

    def flush(self) -> None:
        if self.peer is not None:
            for buf in self.out:
                self.sock.sendto(buf, self.peer)
        self.out.clear()

    def command(self, cmd: int, *p: float) -> None:
        q = list(p) + [0.0] * (7 - len(p))
        self.mav.command_long_send(self.instance + 1, 1, cmd, 0, *q)

    def read(self, now: float, parse: bool) -> None:
        for _ in range(256):
            try:
                data, addr = self.sock.recvfrom(4096)
            except BlockingIOError:
                return
            self.peer = addr
            self.n_dgrams += 1
            msgid = data[7] | data[8] << 8 | data[9] << 16 if data[0] == 0xFD else -1
            if msgid == 32:
                self.n_local += 1
                t_ms = int.from_bytes(data[10:14], "little")
                if self.last_local is not None and 0 < t_ms - self.last_local[1] < 100:
                    self.integrated_ms += t_ms - self.last_local[1]
                self.last_local = (now, t_ms)
                if self.first_local is None:
                    self.first_local = self.last_local
            elif parse and msgid == 0:
                for m in self.rx.parse_buffer(data) or []:
                    if m.get_type() == "HEARTBEAT":
                        self.mode = (m.base_mode, (m.custom_mode >> 16) & 0xFF)


def load_main(base: int, count: int, seconds: float, setup_s: float) -> dict:
    """The load generator (a separate process): N companions; returns the measured rates."""
    comps = [Companion(base + k) for k in range(count)]
    sel = selectors.DefaultSelector()
    for c in comps:
        sel.register(c.sock, selectors.EVENT_READ, c)
    t0 = time.monotonic()
    next_sp = next_hb = t0
    phase, t_phase = "connect", t0
    measure_t0: float | None = None
    k_sp = 0
    while True:
        now = time.monotonic()
        for key, _ in sel.select(max(0.0, min(next_sp, next_hb) - now)):
            key.data.read(now, parse=measure_t0 is None)
        now = time.monotonic()
        if now >= next_hb:
            next_hb += 1.0
            for c in comps:
                c.mav.heartbeat_send(6, 8, 0, 0, 4)
        if phase == "connect" and all(c.peer for c in comps):
            for c in comps:
                for msgid, hz in STREAMS_HZ.items():
                    c.command(mav2.MAV_CMD_SET_MESSAGE_INTERVAL, msgid, 1e6 / hz)
                c.command(mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
                c.command(mav2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                          math.nan)
            phase, t_phase = "takeoff", now
        elif phase == "takeoff" and now - t_phase > setup_s:
            phase, t_phase = "offboard", now
        elif phase == "offboard" and now - t_phase > 1.0 and k_sp % 25 == 0:
            for c in comps:
                if c.mode[1] != PX4_OFFBOARD[1]:
                    c.mav.command_long_send(c.instance + 1, 1, mav2.MAV_CMD_DO_SET_MODE, 0,
                                            PX4_OFFBOARD[0], PX4_OFFBOARD[1], 0, 0, 0, 0, 0)
            if all(c.mode[1] == PX4_OFFBOARD[1] for c in comps):
                phase, measure_t0 = "measure", now
                print("measure", flush=True)
                for c in comps:
                    c.n_dgrams = c.n_local = c.integrated_ms = 0
                    c.first_local = c.last_local = None
        elif phase == "measure" and now - measure_t0 >= seconds:
            break
        if now - t0 > setup_s + seconds + 60.0:
            return {"error": f"setup did not finish (phase {phase}, offboard "
                             f"{sum(c.mode[1] == 6 for c in comps)}/{count})"}
        if now >= next_sp:
            next_sp += 1.0 / SETPOINT_HZ
            k_sp += 1
            if phase in ("offboard", "measure"):
                t = k_sp / SETPOINT_HZ
                for c in comps:
                    w = 0.5 + 0.01 * c.instance
                    c.mav.set_position_target_local_ned_send(
                        int(t * 1000), c.instance + 1, 1, mav2.MAV_FRAME_LOCAL_NED, ACCEL_MASK,
                        0, 0, 0, 0, 0, 0, 0.3 * math.sin(w * t), 0.3 * math.cos(w * t), 0.0, 0, 0)
        for c in comps:
            c.flush()
    wall = time.monotonic() - measure_t0
    rtf = [((c.last_local[1] - c.first_local[1]) / 1000.0) / (c.last_local[0] - c.first_local[0])
           for c in comps if c.first_local and c.last_local[0] > c.first_local[0]]
    return {
        "measured_s": round(wall, 2),
        "telemetry_per_vehicle_hz": {"min": round(min(c.n_dgrams for c in comps) / wall, 1),
                                     "mean": round(sum(c.n_dgrams for c in comps)
                                                   / count / wall, 1)},
        "local_position_hz": {"min": round(min(c.n_local for c in comps) / wall, 1),
                              "mean": round(sum(c.n_local for c in comps) / count / wall, 1)},
        "real_time_factor_min": round(min(rtf), 4) if len(rtf) == count else None,
        # simulated time really integrated / wall (skips excluded), the smallest over vehicles
        "integrated_factor_min": round(min(c.integrated_ms for c in comps) / 1000.0 / wall, 4),
        "setpoints_per_vehicle_hz": SETPOINT_HZ,
    }


def run_count(count: int, base: int, seconds: float, tick_hz: float, setup_s: float,
              extra: list[str], nice: int | None = None) -> dict:
    """One swarm of ``count`` vehicles and its load generator; the figures as a dict."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    load1 = os.getloadavg()[0]
    swarm = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge", "swarm", "--count", str(count), "--instance-base",
         str(base), "--gcs-port", "0", "--tick-hz", f"{tick_hz:g}", *extra],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        start_new_session=True)  # its own autogroup, as under `sim-bridge fly`
    try:
        line = swarm.stdout.readline()
        if "ready" not in line:
            return {"vehicles": count, "error": line.strip()}
        c_ready = cpu_s(swarm.pid)  # start-up (imports, sockets) done; the loop starts now
        load = subprocess.Popen([sys.executable, __file__, "--load", "--count", str(count),
                                 "--instance-base", str(base), "--seconds", str(seconds),
                                 "--setup-s", str(setup_s)],
                                cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
        if nice is not None:
            from sitl.launcher import boost_priority

            boost_priority(swarm.pid, nice)  # as `sim-bridge fly` does for its swarm
        # the CPU window: while the load generator measures
        first = load.stdout.readline()
        c0, t0, lc0 = cpu_s(swarm.pid), time.monotonic(), cpu_s(load.pid)
        if first.strip() == "measure":
            last = load.stdout.readline()
            c1, t1, lc1 = cpu_s(swarm.pid), time.monotonic(), cpu_s(load.pid)
        else:
            last, c1, t1, lc1 = first, c0, t0 + 1e-9, lc0
        load.wait(timeout=60)
        res = json.loads(last)
        c_end = cpu_s(swarm.pid)
    finally:
        swarm.send_signal(signal.SIGTERM)
        tail, _ = swarm.communicate(timeout=30)
    m = re.search(r"(\d+) ticks in ([\d.]+) s, overruns (\d+) \(([\d.]+) s skipped\), max lag "
                  r"([\d.]+) ms", tail)
    stats = {}
    if m:
        ticks, wall = int(m.group(1)), float(m.group(2))
        stats = {"tick_rate_hz": round(ticks / wall, 1), "tick_hz": tick_hz,
                 # CPU per tick of the whole loop run (take-off and offboard) x the tick rate
                 "swarm_cpu_percent_per_tick_at_real_time": round(
                     100.0 * (c_end - c_ready) / ticks * tick_hz, 1),
                 "overruns": int(m.group(3)), "skipped_s": float(m.group(4)),
                 "max_lag_ms": float(m.group(5))}
    cpu = 100.0 * (c1 - c0) / (t1 - t0)
    integ = res.get("integrated_factor_min")
    return {"vehicles": count, "swarm_cpu_percent": round(cpu, 1),
            # CPU per simulated second integrated: what the swarm needs of a core at real time
            "swarm_cpu_percent_at_real_time": round(cpu / integ, 1) if integ else None,
            "load_generator_cpu_percent": round(100.0 * (lc1 - lc0) / (t1 - t0), 1),
            **stats, **res, "loadavg_1min": [round(load1, 2), round(os.getloadavg()[0], 2)]}


def in_process(count: int, seconds: float, batch: bool, port_base: int = 24000) -> dict:
    """``count`` hovering vehicles stepped on a simulated clock in THIS process (no wall
    clock, no client: the telemetry goes to unbound private ports 25000+k) at 100 Hz with the
    companion's stream rates and a 50 Hz setpoint each (handed to the endpoint as a transport
    would); CPU per simulated second, with the airframes batched or not."""
    from sim_bridge.vehicle import EmulatedVehicle

    if batch:
        from sim_bridge.airframe_batch import step_airframes

    vs = [EmulatedVehicle(k, gcs_port=0, api_bind_port=port_base + k,
                          api_target_port=port_base + 1000 + k) for k in range(count)]
    for v in vs:
        v.autopilot.update(0.0, v.state_ned())
        assert v.autopilot.arm(0.0).ok and v.autopilot.takeoff(0.0, math.nan).ok
        lk = v.endpoint.link("api")
        for msgid, hz in STREAMS_HZ.items():
            lk.set_rate(msgid, 1.0 / hz, 0.0)
    dt, t = 0.01, 0.0
    # one companion setpoint per vehicle every second tick (50 Hz), handed to the endpoint as
    # the UDP transport would (decode + autopilot, no socket)
    enc = mav2.MAVLink(None, srcSystem=245, srcComponent=190)
    frames = [(v.endpoint.link("api"), bytes(mav2.MAVLink_set_position_target_local_ned_message(
        0, v.sysid, 1, mav2.MAV_FRAME_LOCAL_NED, ACCEL_MASK, 0, 0, 0, 0, 0, 0, 0.1, -0.1, 0.0, 0,
        0).pack(enc))) for v in vs]
    peer = ("127.0.0.1", 1)
    k_tick = 0

    def run(ticks: int) -> None:
        nonlocal t, k_tick
        for _ in range(ticks):
            k_tick += 1
            if k_tick % 2 == 0:
                for v, (lk, frame) in zip(vs, frames, strict=True):
                    v.endpoint.receive(lk, frame, peer, t)
            if batch:
                step_airframes([v.airframe for v in vs], [v.control(t) for v in vs], dt)
            else:
                for v in vs:
                    v.tick(t, dt)
            t += dt
            for v in vs:
                v.service(t)

    try:
        run(400)  # take off, settle in HOLD
        c0 = time.process_time()
        run(int(seconds / dt))
        cpu = time.process_time() - c0
    finally:
        for v in vs:
            v.close()
    return {"vehicles": count, "batch": batch, "flying": sum(not v.airframe.on_ground
                                                             for v in vs),
            "cpu_percent_at_real_time": round(100.0 * cpu / seconds, 1),
            "loadavg_1min": round(os.getloadavg()[0], 2)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", default="16,32,64", help="vehicle counts (default 16,32,64)")
    ap.add_argument("--seconds", type=float, default=20.0, help="measured time per count [s]")
    ap.add_argument("--instance-base", type=int, default=0, help="first instance (default 0)")
    ap.add_argument("--tick-hz", type=float, default=100.0, help="swarm tick (default 100)")
    ap.add_argument("--setup-s", type=float, default=8.0, help="take-off time allowed [s]")
    ap.add_argument("--swarm-arg", action="append", default=[], help="extra swarm option")
    ap.add_argument("--nice", type=int, default=None,
                    help="renice the swarm (and its autogroup) as `sim-bridge fly` does (-10)")
    ap.add_argument("--in-process", action="store_true",
                    help="instead: step the vehicles in this process on a simulated clock, "
                    "batched and one by one, alternately (CPU per simulated second)")
    ap.add_argument("--no-batch", action="store_true",
                    help="--in-process: only the one-by-one stepping (runs on older code)")
    ap.add_argument("--load", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--count", type=int, default=1, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.load:
        print(json.dumps(load_main(args.instance_base, args.count, args.seconds, args.setup_s)))
        return 0
    if args.in_process:
        for n in (int(x) for x in args.counts.split(",") if x):
            for batch in (False, True)[:1 if args.no_batch else 2]:
                print(json.dumps(in_process(n, args.seconds, batch)), flush=True)
        return 0
    for n in (int(x) for x in args.counts.split(",") if x):
        print(json.dumps(run_count(n, args.instance_base, args.seconds, args.tick_hz,
                                   args.setup_s, args.swarm_arg, args.nice)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
