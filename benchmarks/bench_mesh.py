"""Zenoh mesh benchmark: publish-to-table latency and CPU per agent, N agent processes, loopback.

Each agent is a separate process (``--worker``) with its own :class:`companion.mesh.Mesh`
(peer mode, full mesh, multicast scouting off), publishing its state at ``--rate`` Hz and
watching every other agent. Measured in each agent over ``--duration`` s after a warm-up:

- publish-to-table latency: receiver wall clock when the sample is accepted into the neighbour
  table minus the sender's ``t_ns`` (taken just before ``put()``); same host, so one clock;
- neighbour age as the control loop sees it: at each tick, before publishing, the age of the
  oldest neighbour sample in the table (what the law would use);
- CPU: process time / wall time over the window (% of one core), the ``publish()`` call time.

Usage: ``python benchmarks/bench_mesh.py [--agents 4] [--rate 50] [--duration 20] [--secure]``

``--open-cost``: the start-up cost of the access-control list: build agent 1's config and open
its session, plain and secure, for fleets of 4, 200 and 1000 agents.

``--secure``: the same over the authenticated mesh (``[transport] security = "tls"``): mutual
TLS on ``tls/127.0.0.1`` with per-agent certificates of one fleet CA (made in a temporary
folder by :func:`companion.mesh.security.generate_fleet_keys`) and the fleet's access control
checked by every receiving session.

``--flood K`` instead measures the table lookup a control step makes (``Mesh.table()`` plus
``relative_positions``) in one process: agent 1 and agent 2 on real Zenoh sessions (loopback,
ports ``--base-port`` + 0..2), and an attacker session that declares K foreign liveliness tokens
and puts forged ``seq = 2^64-1`` states for agent 2; then the same lookup on an in-process
table that keeps every id it hears (what the table did before it was bounded to the mission).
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
    import companion.mesh.mesh as mesh_mod

    mesh_mod.STATE_EXPRESS = args.state_express == "on"
    if args.switch_interval_ms > 0:
        sys.setswitchinterval(args.switch_interval_ms / 1e3)
    n, i = args.agents, args.index
    ids = list(range(1, n + 1))
    me = ids[i]
    scheme = "tls" if args.keys else "tcp"
    tls = None
    if args.keys:
        from companion.mesh.security import agent_name, identity_in

        tls = identity_in(Path(args.keys), agent_name(me))
    cfg = MeshConfig(
        prefix="bench",
        mission="mesh",
        agent_id=me,
        listen=[f"{scheme}/127.0.0.1:{args.base_port + i}"],
        connect=[f"{scheme}/127.0.0.1:{args.base_port + j}" for j in range(n) if j != i],
        tls=tls,
        acl_ids=tuple(ids),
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


def _lookup_us(fn, n: int = 2000) -> tuple[float, float]:
    xs = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        xs.append((time.perf_counter() - t0) * 1e6)
    return _pct(xs, 50), _pct(xs, 99)


def open_cost(args: argparse.Namespace) -> int:
    """The ``--open-cost`` measurement: time to build agent 1's session config and open it, plain
    and secure (mTLS + the access-control list of an N-agent fleet), for N = 4, 200, 1000."""
    import tempfile

    import zenoh

    from companion.mesh import MeshConfig
    from companion.mesh.security import generate_fleet_keys, identity_in

    with tempfile.TemporaryDirectory(prefix="bench_mesh_keys_") as tmp:
        generate_fleet_keys(Path(tmp), [1])
        for n in (4, 200, 1000):
            row = []
            for secure in (False, True):
                scheme = "tls" if secure else "tcp"
                cfg = MeshConfig(prefix="bench", mission="open", agent_id=1,
                                 listen=[f"{scheme}/127.0.0.1:{args.base_port}"],
                                 tls=identity_in(Path(tmp), "agent-1") if secure else None,
                                 acl_ids=tuple(range(1, n + 1)))
                t0 = time.perf_counter()
                s = zenoh.open(cfg.zenoh_config())  # config (JSON5 + ACL) and open
                row.append((time.perf_counter() - t0) * 1e3)
                s.close()
            print(f"bench_mesh --open-cost: {n} agents: session open plain {row[0]:.0f} ms, "
                  f"secure {row[1]:.0f} ms")
    return 0


def flood(args: argparse.Namespace) -> int:
    """The ``--flood K`` measurement (see the module docstring)."""
    import zenoh

    from companion.mesh import Mesh, MeshConfig, NeighbourTable
    from companion.mesh.messages import AgentState, encode_state
    from companion.status import Health, Phase

    bp = args.base_port

    def cfg(aid: int, listen: int, connect: int) -> MeshConfig:
        return MeshConfig(prefix="bench", mission="flood", agent_id=aid,
                          listen=[f"tcp/127.0.0.1:{listen}"],
                          connect=[f"tcp/127.0.0.1:{connect}"])

    k = args.flood
    ids = [1, 2]
    with Mesh(cfg(1, bp, bp + 1), [2], known_ids=ids) as m1, \
            Mesh(cfg(2, bp + 1, bp), [1], known_ids=ids) as m2:
        m1.wait_for_peers([2], 10.0)
        conf = {"mode": "peer", "listen": {"endpoints": [f"tcp/127.0.0.1:{bp + 2}"]},
                "connect": {"endpoints": [f"tcp/127.0.0.1:{bp}"]},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}
        att = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
        stop = [False]

        def publish() -> None:
            while not stop[0]:
                m2.publish(m2.next_state([1.0, 0.0, 5.0], [0.0] * 3, Phase.FORMATION,
                                         Health.NONE))
                time.sleep(0.02)

        import threading

        th = threading.Thread(target=publish, daemon=True)
        th.start()
        try:
            time.sleep(0.5)
            base_p50, base_p99 = _lookup_us(
                lambda: (m1.table(), m1.relative_positions([0.0, 0.0, 5.0], ids)))
            t0 = time.perf_counter()
            toks = [att.liveliness().declare_token(f"bench/flood/alive/{1000 + i}")
                    for i in range(k)]
            forged = encode_state(AgentState(2, 2**64 - 1, 2**63 - 1, (50.0, 0, 0), (0, 0, 0),
                                             Phase.FORMATION, Health.NONE))
            for _ in range(3):
                att.put("bench/flood/agent/2/state", forged)
            deadline = time.monotonic() + 60.0
            while m1.counters["ignored_tokens"] < k and time.monotonic() < deadline:
                time.sleep(0.05)
            t_decl = time.perf_counter() - t0
            before, t_before = m1.counters["accepted"], time.monotonic()
            p50, p99 = _lookup_us(
                lambda: (m1.table(), m1.relative_positions([0.0, 0.0, 5.0], ids)))
            time.sleep(0.5)
            c = m1.counters
            accepted = c["accepted"] - before
            window_s = time.monotonic() - t_before
            for t in toks:
                t.undeclare()
        finally:
            stop[0] = True
            th.join(1.0)
            att.close()
    # the table that keeps every id it hears (the pre-bound behaviour), in-process
    big = NeighbourTable((2,), own_id=1, known_ids=range(1, 1000 + k))
    for i in range(k):
        big.set_alive(1000 + i, True)
    ub50, ub99 = _lookup_us(lambda: (big.views(), big.relative_positions([0.0] * 3, ids)),
                            max(20, min(200, 400_000 // max(k, 1))))
    print(f"bench_mesh --flood {k}: lookup = Mesh.table() + relative_positions (2 agents)")
    print(f"  no foreign tokens:        p50 {base_p50:.1f} us  p99 {base_p99:.1f} us")
    print(f"  {k} foreign tokens (ignored {c['ignored_tokens']}, table entries "
          f"{len(m1.neighbours.views())}): p50 {p50:.1f} us  p99 {p99:.1f} us; "
          f"tokens seen in {t_decl:.2f} s")
    print(f"  forged seq=2^64-1 packets: dropped_future {c['dropped_future']}; genuine samples "
          f"of agent 2 accepted afterwards: {accepted} in {window_s:.2f} s "
          f"({accepted / window_s:.0f} Hz of 50)")
    print(f"  unbounded table keeping all {k} ids (old behaviour): p50 {ub50:.1f} us  "
          f"p99 {ub99:.1f} us")
    return 0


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
    ap.add_argument("--flood", type=int, default=0, metavar="K",
                    help="measure the table lookup with K foreign liveliness tokens instead")
    ap.add_argument("--secure", action="store_true",
                    help="mutual TLS with per-agent certificates + access control")
    ap.add_argument("--keys", default="", help=argparse.SUPPRESS)
    ap.add_argument("--open-cost", action="store_true",
                    help="measure the session open time, plain vs secure, 4/200/1000 agents")
    ap.add_argument("--state-express", choices=("on", "off"), default="on",
                    help="the own-state publisher's Zenoh express flag (default on, as the "
                    "companion: companion.mesh.mesh.STATE_EXPRESS)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--index", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--start-at", type=float, default=0.0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args)
        return 0
    if args.flood:
        return flood(args)
    if args.open_cost:
        return open_cost(args)

    keys: list[str] = []
    tmp = None
    if args.secure:
        import tempfile

        from companion.mesh.security import generate_fleet_keys

        tmp = tempfile.TemporaryDirectory(prefix="bench_mesh_keys_")
        generate_fleet_keys(Path(tmp.name), list(range(1, args.agents + 1)))
        keys = ["--keys", tmp.name]
    start_at = time.time() + 3.0 + (2.0 if args.secure else 0.0)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    procs = [
        subprocess.Popen(
            [sys.executable, __file__, "--worker", "--index", str(i), "--agents", str(args.agents),
             "--rate", str(args.rate), "--duration", str(args.duration), "--warmup",
             str(args.warmup), "--base-port", str(args.base_port), "--start-at", str(start_at),
             "--busy-ms", str(args.busy_ms), "--switch-interval-ms", str(args.switch_interval_ms),
             "--state-express", args.state_express, *keys],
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
        if tmp is not None:
            tmp.cleanup()
    errors = [r for r in results if "error" in r]
    if errors:
        print(errors)
        return 1
    lat = [x for r in results for x in r["latencies_us"]]
    ages = [x for r in results for x in r["ages_ms"]]
    expected = args.agents * (args.agents - 1) * args.rate * args.duration
    print(f"bench_mesh: {args.agents} agents (processes), {args.rate:g} Hz, {args.duration:g} s, "
          f"peer full mesh on loopback ({'mTLS + access control' if args.secure else 'plain tcp'}),"
          f" callback -> locked table, busy {args.busy_ms:g} ms/tick, "
          f"switch interval {args.switch_interval_ms or 5:g} ms, state express "
          f"{args.state_express}")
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
