"""Mesh traffic per agent as N grows: state deliveries per second with and without the far rate.

No vehicles: N companions' meshes (real :class:`companion.mesh.Mesh` sessions, peer mode, TCP on
loopback, multicast scouting off, built by :func:`mesh_config_for` from the mission exactly as
``companion run`` builds them) hover at the points of the lattice mission that
``benchmarks/bench_sitl_scale.py`` writes (its target shape lifted 3 m, 2 cm of noise per
sample). Every agent runs what the companion runs each period, minus the vehicle: the table
snapshot, :func:`companion.step.observe` on a telemetry sample at its point, the full-rate rule
(:meth:`companion.agent.Agent._select_rates`, :mod:`companion.mesh.selection`), then publishes
its state. The agents are spread over ``--procs`` worker processes (each agent keeps its own
Zenoh session; they meet only over TCP).

Measured per agent over ``--duration`` s after a warm-up: state samples delivered to it
(the mesh counters ``received_full`` + ``received_slow``) per second, how many peers it
received at the full rate, the age p99 of its full-rate peers' samples (``nbr_age_ms``, what
the flight log's ``neighbour_age_ms_p99`` is made of) and of its far ones, and the rate at
which the workers really published. Mode ``far``: ``[transport] far_rate_hz`` (default 5);
mode ``all``: ``far_rate_hz = 0`` (every agent at the full rate, the behaviour before).

Run:  python benchmarks/bench_mesh_traffic.py --agents 4 8 16 32 [--rate-hz 50]
      [--far-rate-hz 5] [--modes far all] [--duration 10] [--procs 2]
      [--repulsion-range-m 2.5] [--base-port 19650]
      python benchmarks/bench_mesh_traffic.py --rule-only --agents 4 8 16 32 64
Loopback only; agent index k listens on base-port + k.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))


def _pct(xs: list[float], q: float) -> float | None:
    return float(np.percentile(xs, q)) if xs else None


def worker(args: argparse.Namespace) -> None:
    import companion.control.setup as setup
    from companion.agent import Agent
    from companion.config import load_mission
    from companion.mesh import Mesh, install_signal_handlers, mesh_config_for
    from companion.status import Health, Phase
    from companion.step import observe
    from companion.vehicle.link import Telemetry

    install_signal_handlers()
    mission = load_mission(args.mission)
    # the flown gains and schedule are the mission's, the same for every agent: compute them
    # once per worker, not once per hosted agent (start-up time only)
    one = setup.flight_setup(mission)
    setup.flight_setup = lambda m, response=None, autopilot=None: one  # noqa: ARG005
    ids = [int(x) for x in args.ids.split(",")]
    log_dir = tempfile.mkdtemp(prefix="bench_traffic_")
    rng = np.random.default_rng(ids[0])
    hosted = []
    for aid in ids:
        ag = Agent(mission, aid, log_dir=log_dir, mesh=object())  # mesh replaced below
        full = [i for k, i in enumerate(ag.cfg.ids) if ag._full_mask[k]]
        mesh = Mesh(mesh_config_for(mission, aid), watch_ids=ag.cfg.peers, full_rate_ids=full)
        ag._mesh = mesh
        home = np.asarray(mission.agents[ag.index].start, float)
        hosted.append((ag, mesh, home))
    print(json.dumps({"ready": ids}), flush=True)
    sys.stdin.readline()  # "go"
    t_wait = time.monotonic() + 60.0
    for ag, mesh, _ in hosted:
        got = mesh.wait_for_peers(ag.cfg.peers, max(0.0, t_wait - time.monotonic()))
        if len(got) < len(ag.cfg.peers):
            print(f"agent {ag.agent_id}: {len(got)} of {len(ag.cfg.peers)} peers after 60 s",
                  file=sys.stderr, flush=True)
    period = 1.0 / args.rate_hz
    t_next = time.monotonic()
    t_measure = t_next + args.warmup
    t_end = t_measure + args.duration
    c0: dict[int, dict[str, int]] = {}
    ages: dict[int, list[float]] = {ag.agent_id: [] for ag, _, _ in hosted}
    far_ages: dict[int, list[float]] = {ag.agent_id: [] for ag, _, _ in hosted}
    steps = 0
    while True:
        now = time.monotonic()
        if now >= t_end:
            break
        measuring = now >= t_measure
        if measuring and not c0:
            c0 = {ag.agent_id: dict(mesh.counters) for ag, mesh, _ in hosted}
            steps = 0
        for ag, mesh, home in hosted:
            now_ns = time.monotonic_ns()
            pos = home + rng.normal(0.0, 0.02, 3)
            tel = Telemetry(t_ns=now_ns, pos_enu_m=pos, vel_enu_mps=np.zeros(3),
                            attitude_rad=(0.0, 0.0, 0.0), armed=True, flight_mode="OFFBOARD",
                            in_air=True, landed=False, health_ok=True, offboard=True)
            obs = observe(ag.cfg, now, now_ns, period, tel, mesh.table(now_ns))
            ag._select_rates(mesh, obs)
            mesh.publish(mesh.next_state(pos, np.zeros(3), Phase.FORMATION, Health.NONE))
            if measuring:
                a = [v for v in obs.nbr_age_ms.values() if v is not None]
                if a:
                    ages[ag.agent_id].append(max(a))
                if obs.far_age_ms is not None:
                    far_ages[ag.agent_id].append(obs.far_age_ms)
        if measuring:
            steps += 1
        t_next += period
        if t_next < time.monotonic() - period:
            t_next = time.monotonic()
        time.sleep(max(0.0, t_next - time.monotonic()))
    window = time.monotonic() - t_measure
    out = []
    for ag, mesh, _ in hosted:
        c = mesh.counters
        d = {k: c[k] - c0.get(ag.agent_id, {}).get(k, 0) for k in c}
        out.append({
            "agent": ag.agent_id,
            "deliveries_per_s": (d["received_full"] + d["received_slow"]) / window,
            "full_per_s": d["received_full"] / window,
            "far_per_s": d["received_slow"] / window,
            "full_rate_peers": len(mesh.full_rate_ids),
            "peers": len(ag.cfg.peers),
            "switches": d["rate_switches"],
            "publish_hz": steps / window,
            "nbr_age_p99_ms": _pct(ages[ag.agent_id], 99),
            "far_age_p99_ms": _pct(far_ages[ag.agent_id], 99),
        })  # fmt: skip
    print(json.dumps({"agents": out}), flush=True)
    sys.stdin.readline()  # "stop": every worker measured; now close
    for _, mesh, _ in hosted:
        mesh.close()


def rule_only(n: int, args: argparse.Namespace, work: Path) -> dict:
    """The rule alone (no Zenoh): on the hovering lattice, with every far view at its oldest
    (one far period), how many peers each agent takes at the full rate, and the deliveries per
    period that implies: k + (N - 1 - k) far_rate / rate."""
    from bench_sitl_scale import mission_toml

    import companion.control.setup as setup
    from companion.agent import selection_params
    from companion.config import load_mission
    from companion.mesh.selection import full_rate_mask
    from companion.step import StepConfig

    path = work / f"rule{n}.toml"
    path.write_text(mission_toml(n, args.rate_hz, 15.0, repulsion_range_m=args.repulsion_range_m,
                                 far_rate_hz=args.far_rate_hz))
    mission = load_mission(path)
    one = setup.flight_setup(mission)
    real = setup.flight_setup
    setup.flight_setup = lambda m, response=None, autopilot=None: one  # noqa: ARG005
    try:
        cfgs = [StepConfig.from_mission(mission, a.id) for a in mission.agents]
    finally:
        setup.flight_setup = real
    q = np.array([a.start for a in mission.agents], float)
    ks = []
    for c in cfgs:
        p = selection_params(c, args.far_rate_hz)
        age = np.full(n, p.far_period_s + 0.01)
        m = full_rate_mask(c.spec, c.index, p, np.zeros(3), q - q[c.index], np.zeros((n, 3)),
                           age, np.zeros(n, bool))
        ks.append(int(m.sum()))
    per = [k + (n - 1 - k) * args.far_rate_hz / args.rate_hz for k in ks]
    return {"agents": n, "full_rate_peers_mean": round(float(np.mean(ks)), 1),
            "full_rate_peers_max": max(ks),
            "deliveries_per_agent_per_period": round(float(np.mean(per)), 2),
            "all_per_period": n - 1}  # fmt: skip


def run(n: int, mode: str, args: argparse.Namespace, work: Path) -> dict:
    from bench_sitl_scale import mission_toml

    far = args.far_rate_hz if mode == "far" else 0.0
    text = mission_toml(n, args.rate_hz, 15.0, repulsion_range_m=args.repulsion_range_m,
                        far_rate_hz=far)
    text += f"base_port = {args.base_port}\n"
    path = work / f"lattice{n}_{mode}.toml"
    path.write_text(text)
    ids = list(range(1, n + 1))
    groups = [g for g in np.array_split(ids, min(args.procs, n)) if len(g)]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    procs = []
    load0 = os.getloadavg()[0]
    for g in groups:
        cmd = [sys.executable, __file__, "--worker", "--mission", str(path),
               "--ids", ",".join(str(int(i)) for i in g), "--rate-hz", str(args.rate_hz),
               "--duration", str(args.duration), "--warmup", str(args.warmup)]  # fmt: skip
        procs.append(subprocess.Popen(cmd, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                      text=True))  # fmt: skip
    rows: list[dict] = []
    try:
        for p in procs:
            json.loads(p.stdout.readline())  # ready
        for p in procs:
            p.stdin.write("go\n")
            p.stdin.flush()
        for p in procs:
            line = p.stdout.readline()
            rows += json.loads(line)["agents"]
        for p in procs:
            p.stdin.write("stop\n")
            p.stdin.flush()
        for p in procs:
            p.wait(timeout=60)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    d = [r["deliveries_per_s"] for r in rows]
    pub = float(np.mean([r["publish_hz"] for r in rows]))
    ages = [r["nbr_age_p99_ms"] for r in rows if r["nbr_age_p99_ms"] is not None]
    fages = [r["far_age_p99_ms"] for r in rows if r["far_age_p99_ms"] is not None]
    return {
        "agents": n,
        "mode": mode,
        "rate_hz": args.rate_hz,
        "far_rate_hz": far,
        "deliveries_per_agent_per_s_mean": round(float(np.mean(d)), 1),
        "deliveries_per_agent_per_s_max": round(float(np.max(d)), 1),
        # per publication period of the others (the workers may publish below --rate-hz)
        "deliveries_per_agent_per_period": round(float(np.mean(d)) / pub, 2),
        "mean_publish_hz": round(pub, 1),
        "full_rate_peers_mean": round(float(np.mean([r["full_rate_peers"] for r in rows])), 1),
        "full_rate_peers_max": int(max(r["full_rate_peers"] for r in rows)),
        "min_publish_hz": round(min(r["publish_hz"] for r in rows), 1),
        "nbr_age_p99_ms_max": round(max(ages), 1) if ages else None,
        "far_age_p99_ms_max": round(max(fages), 1) if fages else None,
        "switches": int(sum(r["switches"] for r in rows)),
        "load_avg_1min_before_after": [round(load0, 2), round(os.getloadavg()[0], 2)],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--agents", type=int, nargs="+", default=[4, 8, 16, 32])
    ap.add_argument("--rate-hz", type=float, default=50.0)
    ap.add_argument("--far-rate-hz", type=float, default=5.0)
    ap.add_argument("--modes", nargs="+", choices=("far", "all"), default=["far", "all"])
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--warmup", type=float, default=3.0)
    ap.add_argument("--procs", type=int, default=2)
    ap.add_argument("--repulsion-range-m", type=float, default=2.5,
                    help="[controller] repulsion_range_m of the lattice (the default of "
                    "bench_sitl_scale.py, R_ij = the shape distance, puts every pair in reach)")
    ap.add_argument("--base-port", type=int, default=19650)
    ap.add_argument("--rule-only", action="store_true",
                    help="no Zenoh: the rule's full-rate peers on the hovering lattice, every far "
                    "view one far period old, and the deliveries per period they imply")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--mission", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--ids", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args)
        return 0
    if args.rule_only:
        with tempfile.TemporaryDirectory(prefix="bench_traffic_") as tmp:
            print(f"{'N':>3} {'full peers mean/max':>19} {'deliv/period':>12} {'all':>4}")
            for n in args.agents:
                r = rule_only(n, args, Path(tmp))
                print(f"{n:>3} {r['full_rate_peers_mean']:>14.1f}/{r['full_rate_peers_max']:<4} "
                      f"{r['deliveries_per_agent_per_period']:>12.2f} {r['all_per_period']:>4}",
                      flush=True)  # fmt: skip
        return 0
    with tempfile.TemporaryDirectory(prefix="bench_traffic_") as tmp:
        print(f"{'N':>3} {'mode':>4} {'deliv/s/agent':>13} {'max':>7} {'/period':>7} "
              f"{'full peers':>10} "
              f"{'pub Hz':>6} {'age p99':>7} {'far p99':>7}  load")  # fmt: skip
        for n in args.agents:
            for mode in args.modes:
                r = run(n, mode, args, Path(tmp))
                print(f"{n:>3} {mode:>4} {r['deliveries_per_agent_per_s_mean']:>13.1f} "
                      f"{r['deliveries_per_agent_per_s_max']:>7.1f} "
                      f"{r['deliveries_per_agent_per_period']:>7.2f} "
                      f"{r['full_rate_peers_mean']:>5.1f}/{r['full_rate_peers_max']:<4} "
                      f"{r['min_publish_hz']:>6.1f} {r['nbr_age_p99_ms_max'] or 0:>7.1f} "
                      f"{r['far_age_p99_ms_max'] or 0:>7.1f}  "
                      f"{r['load_avg_1min_before_after']}", flush=True)  # fmt: skip
                print("   " + json.dumps(r), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
