"""Zenoh mesh benchmark: publish-to-table latency and CPU per agent, N agent processes, loopback.

Each agent is a separate process (``--worker``) with its own :class:`companion.mesh.Mesh`
(peer mode, full mesh, multicast scouting off), publishing its state at ``--rate`` Hz and
watching every other agent. Measured in each agent over ``--duration`` s after a warm-up:

- publish-to-table latency: receiver wall clock when the sample is accepted into the neighbour
  table minus the sender's ``t_ns`` (taken just before ``put()``); same host, so one clock;
- neighbour age as the control loop sees it: at each tick, before publishing, the age of the
  oldest neighbour sample in the table (what the law would use);
- CPU: process time / wall time over the window (% of one core), the ``publish()`` call time.

Usage: ``python benchmarks/bench_mesh.py [--agents 4] [--rate 50] [--duration 20]``
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def _pct(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q / 100 * (len(xs) - 1))))]


def worker(args: argparse.Namespace) -> None:
    from companion.mesh import Mesh, MeshConfig, install_signal_handlers
    from companion.status import Health, Phase

    install_signal_handlers()
    if args.switch_interval_ms > 0:
        sys.setswitchinterval(args.switch_interval_ms / 1e3)
    n, i = args.agents, args.index
    ids = list(range(1, n + 1))
    me = ids[i]
    cfg = MeshConfig(
        prefix="bench",
        mission="mesh",
        agent_id=me,
        listen=[f"tcp/127.0.0.1:{args.base_port + i}"],
        connect=[f"tcp/127.0.0.1:{args.base_port + j}" for j in range(n) if j != i],
    )
    latencies_us: list[float] = []
    recording = [False]
    with Mesh(cfg, ids) as mesh:
        table = mesh.neighbours
        offer = table.offer

        def recording_offer(aid, payload, rx_ns=None, rx_wall_ns=None):  # type: ignore[no-untyped-def]
            ok = offer(aid, payload, rx_ns, rx_wall_ns)
            if ok and recording[0]:
                latencies_us.append(table.view(aid).latency_ns / 1e3)
            return ok

        table.offer = recording_offer  # type: ignore[method-assign]
        present = mesh.wait_for_peers(ids, 20.0)
        if present != set(ids) - {me}:
            print(json.dumps({"agent": me, "error": f"peers missing: {present}"}), flush=True)
            return
        period = 1.0 / args.rate
        t_start = args.start_at  # common wall-clock start
        t_start += i * period / n  # agents tick out of phase, as independent processes do
        while time.time() < t_start:
            time.sleep(0.001)
        t_next = time.monotonic()
        t_measure = t_next + args.warmup
        t_end = t_measure + args.duration
        ages_ms: list[float] = []
        put_us: list[float] = []
        cpu0 = wall0 = None
        ticks = 0
        while True:
            now = time.monotonic()
            if now >= t_end:
                break
            if cpu0 is None and now >= t_measure:
                cpu0, wall0 = time.process_time(), now
                recording[0] = True
            views = mesh.table()
            if recording[0]:
                ages = [v.age_ns for v in views.values() if v.age_ns is not None]
                if len(ages) == n - 1:
                    ages_ms.append(max(ages) / 1e6)
            if args.busy_ms > 0:  # stand-in for the control law: pure Python holding the GIL
                t_busy = time.perf_counter() + args.busy_ms / 1e3
                while time.perf_counter() < t_busy:
                    pass
            s = mesh.next_state([me, 0.0, 5.0], [0.0, 0.0, 0.0], Phase.FORMATION, Health.LINK_OK)
            t0 = time.perf_counter()
            mesh.publish(s)
            if recording[0]:
                put_us.append((time.perf_counter() - t0) * 1e6)
                ticks += 1
            t_next += period
            time.sleep(max(0.0, t_next - time.monotonic()))
        recording[0] = False
        cpu = (time.process_time() - cpu0) / (time.monotonic() - wall0) * 100.0
        counters = mesh.counters
    print(
        json.dumps(
            {
                "agent": me,
                "latencies_us": latencies_us,
                "ages_ms": ages_ms,
                "put_us_p50": _pct(put_us, 50),
                "put_us_p99": _pct(put_us, 99),
                "cpu_pct": cpu,
                "ticks": ticks,
                "counters": counters,
            }
        ),
        flush=True,
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=4)
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--warmup", type=float, default=2.0)
    ap.add_argument("--base-port", type=int, default=17480)
    ap.add_argument("--busy-ms", type=float, default=0.0,
                    help="pure-Python work per tick in each agent's loop (GIL contention)")
    ap.add_argument("--switch-interval-ms", type=float, default=0.0,
                    help="sys.setswitchinterval in the agents (0 = Python default 5 ms)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--index", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--start-at", type=float, default=0.0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args)
        return 0

    start_at = time.time() + 3.0
    env = dict(os.environ, PYTHONPATH=str(REPO))
    procs = [
        subprocess.Popen(
            [sys.executable, __file__, "--worker", "--index", str(i), "--agents", str(args.agents),
             "--rate", str(args.rate), "--duration", str(args.duration), "--warmup",
             str(args.warmup), "--base-port", str(args.base_port), "--start-at", str(start_at),
             "--busy-ms", str(args.busy_ms), "--switch-interval-ms", str(args.switch_interval_ms)],
            stdout=subprocess.PIPE, text=True, env=env,
        )
        for i in range(args.agents)
    ]
    results = []
    try:
        for p in procs:
            out, _ = p.communicate(timeout=args.duration + args.warmup + 60)
            results.append(json.loads(out.strip().splitlines()[-1]))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    errors = [r for r in results if "error" in r]
    if errors:
        print(errors)
        return 1
    lat = [x for r in results for x in r["latencies_us"]]
    ages = [x for r in results for x in r["ages_ms"]]
    expected = args.agents * (args.agents - 1) * args.rate * args.duration
    print(f"bench_mesh: {args.agents} agents (processes), {args.rate:g} Hz, {args.duration:g} s, "
          f"peer full mesh on loopback, callback -> locked table, busy {args.busy_ms:g} ms/tick, "
          f"switch interval {args.switch_interval_ms or 5:g} ms")
    print(f"  deliveries recorded {len(lat)} (expected ~{expected:.0f})")
    print(f"  publish-to-table latency us: p50 {_pct(lat, 50):.0f}  p90 {_pct(lat, 90):.0f}  "
          f"p99 {_pct(lat, 99):.0f}  max {max(lat):.0f}")
    print(f"  oldest-neighbour age at loop tick ms: p50 {_pct(ages, 50):.2f}  "
          f"p99 {_pct(ages, 99):.2f}  max {max(ages):.2f}")
    for r in sorted(results, key=lambda r: r["agent"]):
        c = r["counters"]
        drops = sum(v for k, v in c.items() if k.startswith("dropped_"))
        print(f"  agent {r['agent']}: CPU {r['cpu_pct']:.1f} % of a core, publish() p50 "
              f"{r['put_us_p50']:.0f} us p99 {r['put_us_p99']:.0f} us, ticks {r['ticks']}, "
              f"accepted {c['accepted']}, dropped {drops}, callback_errors {c['callback_errors']}")
    print(f"  mean CPU per agent {statistics.mean(r['cpu_pct'] for r in results):.1f} % of a core")
    return 0


if __name__ == "__main__":
    sys.exit(main())
