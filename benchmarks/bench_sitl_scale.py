"""How many agents `sim-bridge fly` flies in real time on this machine.

For each agent count N it writes a scaled mission (the N points of a regular tetrahedral lattice,
edge 2 m, nearest to the first tetrahedron's centre; edges = lattice neighbours, volumes "auto";
starts = the target shape lifted 3 m plus a 0.15 m random perturbation), runs
``sim-bridge fly`` on it, samples the CPU time of every process the run started (from
``/proc/<pid>/stat``, PIDs from the run's ``pids.json``; a companion's child processes, if any,
count as the companion's; a process hosting K companions counts once and its CPU is divided by
K for the per-drone figure; per-thread CPU from ``/proc/<pid>/task``) and reads
``report.json``.

"Real time" means: every agent flew the formation phase (converged, or its whole duration) with
no failsafe (link_lost, neighbour_lost, offboard_lost, stale setpoint), every agent's control loop
held >= 95 % of the nominal rate and every agent's neighbour-age p99 stayed under 100 ms.
``success`` (the mission's own verdict: converged, landed) is reported next to it.

Run:  python benchmarks/bench_sitl_scale.py --agents 4 8 12 16 [--vehicle-mode auto|one|per-agent]
      [--rate-hz 50] [--vehicle-tick-hz HZ] [--companions-per-process K]
      [--repulsion-range-m R] [--far-rate-hz HZ]
Also reported: Zenoh state deliveries per second per agent (``deliveries_per_agent_per_s``, from
the companions' summary mesh counters ``received_full`` + ``received_slow``).
Loopback only. Default ports: emulator instances from 12, Zenoh ports from 17740.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
CLK_TCK = os.sysconf("SC_CLK_TCK")
D = 2.0


def lattice(n: int) -> np.ndarray:
    """``n`` points of the tetrahedral (FCC) lattice with edge ``D``, nearest to the centre of
    the first tetrahedron, layers z >= 0; (n, 3) ENU m."""
    a1 = np.array([D, 0.0, 0.0])
    a2 = np.array([D / 2, D * math.sqrt(3) / 2, 0.0])
    a3 = np.array([D / 2, D / (2 * math.sqrt(3)), D * math.sqrt(2.0 / 3.0)])
    pts = [i * a1 + j * a2 + k * a3 for i, j, k in itertools.product(range(-4, 5), range(-4, 5),
                                                                       range(0, 4))]  # fmt: skip
    pts = np.array(pts)
    centre = (np.zeros(3) + a1 + a2 + a3) / 4.0
    order = np.argsort(np.linalg.norm(pts - centre, axis=1) + 1e-9 * np.arange(len(pts)))
    return pts[order[:n]]


def mission_toml(n: int, rate_hz: float, hold_s: float, seed: int = 0,
                 repulsion_range_m: float | None = None, far_rate_hz: float | None = None) -> str:
    """A mission of ``n`` agents on the lattice (see the module docstring). ``repulsion_range_m``:
    ``[controller] repulsion_range_m`` (None: the default, R_ij = the pair's distance in the
    shape, so every pair is within reach in formation); ``far_rate_hz``: ``[transport]
    far_rate_hz`` (None: the default)."""
    rng = np.random.default_rng(seed)
    shape = lattice(n)
    shape -= shape.mean(axis=0) * np.array([1.0, 1.0, 0.0])
    starts = shape + np.array([0.0, 0.0, 3.0]) + rng.uniform(-0.15, 0.15, shape.shape)
    edges = [
        (i + 1, j + 1)
        for i, j in itertools.combinations(range(n), 2)
        if abs(np.linalg.norm(shape[i] - shape[j]) - D) < 1e-6
    ]
    lines = [
        "[mission]",
        f'name = "lattice{n}"',
        f"rate_hz = {rate_hz}",
        "duration_s = 60.0",
        "[phases]",
        f"hold_s = {hold_s}",
        "[[agents]]",
    ]
    lines = lines[:-1]
    for k in range(n):
        lines += [
            "[[agents]]",
            f"id = {k + 1}",
            "diameter_m = 0.5",
            "start = [" + ", ".join(f"{v:.4f}" for v in starts[k]) + "]",
        ]
    shape_items = ", ".join(
        f'"{k + 1}" = [' + ", ".join(f"{v:.7f}" for v in shape[k]) + "]" for k in range(n)
    )
    lines += [
        "[formation]",
        f"shape = {{ {shape_items} }}",
        "edges = [" + ", ".join(f"[{i}, {j}]" for i, j in edges) + "]",
        'volumes = "auto"',
    ]
    if repulsion_range_m is not None:
        lines += ["[controller]", f"repulsion_range_m = {repulsion_range_m}"]
    if far_rate_hz is not None:
        lines += ["[transport]", f"far_rate_hz = {far_rate_hz}"]
    return "\n".join(lines) + "\n"


def cpu_s(pid: int) -> float | None:
    """utime + stime of ``pid`` in seconds (None if gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / CLK_TCK
    except (OSError, IndexError, ValueError):
        return None


def children(pid: int) -> list[int]:
    """Every descendant process of ``pid`` (from ``/proc/<pid>/task/*/children``)."""
    out: list[int] = []
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tasks:
        try:
            with open(f"/proc/{pid}/task/{tid}/children") as f:
                kids = [int(x) for x in f.read().split()]
        except (OSError, ValueError):
            continue
        for k in kids:
            out += [k, *children(k)]
    return out


def thread_cpu(pid: int) -> dict[str, float]:
    """CPU seconds of each thread of ``pid``, summed by thread name (``comm``)."""
    out: dict[str, float] = {}
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tasks:
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as f:
                raw = f.read()
        except OSError:
            continue
        name = raw[raw.index("(") + 1:raw.rindex(")")]
        name = "main" if tid == str(pid) else (name.rstrip("0123456789-_ ") or name)
        fields = raw.rsplit(")", 1)[1].split()
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / CLK_TCK
    return out


def machine_busy() -> tuple[float, float]:
    """(busy jiffies, total jiffies) from /proc/stat."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    idle = v[3] + v[4]
    return float(sum(v) - idle), float(sum(v))


def deliveries_per_s(out: Path) -> list[float]:
    """Per agent: Zenoh state samples delivered to it per second over its companion's life
    (the summary's mesh counters ``received_full`` + ``received_slow``, or ``received`` from a
    companion without them, over the time from its log's start line to its summary line)."""
    rates = []
    for log in sorted(out.glob("agent_*.jsonl")):
        t0 = summ = None
        for line in log.read_text().splitlines():
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if rec.get("type") == "start" and t0 is None:
                t0 = rec.get("t")
            elif rec.get("type") == "summary":
                summ = rec
        if t0 is None or summ is None or not summ.get("t") or summ["t"] <= t0:
            continue
        mesh = summ.get("mesh") or {}
        got = mesh.get("received_full", 0) + mesh.get("received_slow", 0) or mesh.get(
            "received", 0)
        rates.append(got / (summ["t"] - t0))
    return rates


def run_one(n: int, args: argparse.Namespace, work: Path) -> dict:
    mission = work / f"lattice{n}.toml"
    mission.write_text(mission_toml(n, args.rate_hz, args.hold_s,
                                    repulsion_range_m=args.repulsion_range_m,
                                    far_rate_hz=args.far_rate_hz))
    out = work / f"run{n}"
    cmd = [
        sys.executable, "-m", "sim_bridge", "fly", str(mission), "--out", str(out),
        "--instance-base", str(args.instance_base), "--zenoh-base-port", str(args.zenoh_base_port),
        "--no-progress", "--no-plots",
    ]  # fmt: skip
    if args.vehicles_in_one_process or args.vehicle_mode == "one":
        cmd.append("--vehicles-in-one-process")
    elif args.vehicle_mode == "per-agent":
        cmd.append("--vehicle-per-process")
    if args.vehicle_tick_hz is not None:
        cmd += ["--vehicle-tick-hz", str(args.vehicle_tick_hz)]
    if args.companions_per_process > 1:
        cmd += ["--companions-per-process", str(args.companions_per_process)]
    load0 = os.getloadavg()[0]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    b0, t0 = machine_busy()
    w0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    cpu: dict[int, float] = {}
    roles: dict[int, str] = {}
    hosted: dict[int, int] = {}  # process -> agents it flies
    threads: dict[int, dict[str, float]] = {}  # companion process -> thread name -> CPU s
    while proc.poll() is None:
        try:
            procs = json.loads((out / "pids.json").read_text())["processes"]
        except (OSError, ValueError, KeyError):
            procs = []
        seen: dict[int, int] = {}
        for p in procs:
            seen[p["pid"]] = seen.get(p["pid"], 0) + 1
        for p in procs:
            pid = p["pid"]
            if pid in roles and roles[pid] != p["role"]:
                continue
            roles[pid] = p["role"]
            hosted[pid] = seen[pid]
            c = cpu_s(pid)
            if c is not None:
                cpu[pid] = c
            if p["role"] == "companion":
                tc = thread_cpu(pid)
                if tc:
                    threads[pid] = tc
                for k in children(pid):  # a helper process of the companion, if any
                    ck = cpu_s(k)
                    if ck is not None:
                        roles[k] = "companion_child"
                        hosted[k] = seen[pid]
                        cpu[k] = ck
        time.sleep(0.5)
    stdout, stderr = proc.communicate()
    wall = time.monotonic() - w0
    b1, t1 = machine_busy()
    try:
        rep = json.loads((out / "report.json").read_text())
    except (OSError, ValueError):
        return {"agents": n, "ok": False, "reason": (stderr or stdout).strip()[-300:],
                "load_avg_1min_before_after": [round(load0, 2), round(os.getloadavg()[0], 2)]}
    per = rep["per_agent"].values()
    rates = [a["control_rate_hz"] for a in per if a.get("control_rate_hz") is not None]
    ages = [a["neighbour_age_ms_p99"] for a in per if a.get("neighbour_age_ms_p99") is not None]
    by_role: dict[str, list[float]] = {}
    for pid, c in cpu.items():
        by_role.setdefault(roles[pid], []).append(c)
    flight = rep.get("flight_duration_s") or wall
    # CPU per drone: every companion process (and its children) divided by the agents it flies
    comp_cpu = sum(c for pid, c in cpu.items() if roles[pid] in ("companion", "companion_child"))
    steps = 0  # control steps every agent ran (the summary lines' "steps")
    for k in range(1, n + 1):
        try:
            for line in (out / f"agent_{k}.jsonl").read_text().splitlines():
                if '"type":"summary"' in line:
                    steps += int(json.loads(line).get("steps") or 0)
        except (OSError, ValueError):
            pass
    by_thread: dict[str, float] = {}
    for tc in threads.values():
        for name, c in tc.items():
            by_thread[name] = by_thread.get(name, 0.0) + c
    res = {
        "agents": n,
        "success": rep["success"],
        "reason": rep["reason"],
        "converged": rep["converged"],
        "min_rate_hz": min(rates) if rates else None,
        "rate_fraction": (min(rates) / args.rate_hz) if rates else None,
        "max_nbr_age_p99_ms": max(ages) if ages else None,
        "wall_s": round(wall, 1),
        "machine_cpu_busy": round((b1 - b0) / max(t1 - t0, 1.0), 3),
        "load_avg_1min_before_after": [round(load0, 2), round(os.getloadavg()[0], 2)],
        "vehicles_in_one_process": rep.get("vehicles_in_one_process"),
        "convergence_time_s": rep.get("convergence_time_s"),
        "min_margin_m": rep.get("min_margin_m"),
        "companions_per_process": args.companions_per_process,
        "deliveries_per_agent_per_s": (
            round(float(np.mean(deliv)), 1) if (deliv := deliveries_per_s(out)) else None),
        "deliveries_per_agent_per_s_max": round(float(np.max(deliv)), 1) if deliv else None,
        "cpu_per_process_pct": {
            role: round(100.0 * float(np.mean(v)) / flight, 1) for role, v in by_role.items()
        },
        "companion_cpu_per_drone_pct": round(100.0 * comp_cpu / flight / n, 2),
        # CPU per control step, all companion processes over all steps (start-up included):
        # the work per step, less dependent on how long a starved run lasted than the % above;
        # x rate / 10 = % of a core per drone at that rate
        "companion_cpu_ms_per_step": round(1e3 * comp_cpu / steps, 3) if steps else None,
        "companion_steps": steps,
        "companion_threads_per_drone_pct": {
            k: round(100.0 * v / flight / n, 2)
            for k, v in sorted(by_thread.items(), key=lambda kv: -kv[1])
        },
    }
    faults = sorted({
        e for a in per for e in (a.get("events") or {})
        if e in ("link_lost", "neighbour_lost", "offboard_lost", "stale_setpoint")
    })  # fmt: skip
    res["fault_events"] = faults
    # Real time = the loops held their rate, the neighbour samples stayed fresh and no failsafe
    # fired; a formation that flew its whole duration without converging (a benchmark lattice
    # with a wrong equilibrium: a formation-design matter, not a CPU one) still counts.
    flew = rep["success"] or "not converged" in str(rep["reason"])
    res["real_time"] = bool(
        flew
        and not faults
        and res["rate_fraction"] is not None
        and res["rate_fraction"] >= 0.95
        and res["max_nbr_age_p99_ms"] is not None
        and res["max_nbr_age_p99_ms"] < 100.0
        and len(rates) == n
    )
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--agents", type=int, nargs="+", default=[4, 8, 12, 16])
    ap.add_argument("--rate-hz", type=float, default=50.0)
    ap.add_argument("--hold-s", type=float, default=15.0)
    ap.add_argument("--instance-base", type=int, default=12)
    ap.add_argument("--zenoh-base-port", type=int, default=17740)
    ap.add_argument("--vehicles-in-one-process", action="store_true",
                    help="same as --vehicle-mode one")
    ap.add_argument("--vehicle-mode", choices=("auto", "one", "per-agent"), default="auto",
                    help="emulator processes: sim-bridge fly's automatic choice (one process "
                    "from 8 agents), one swarm process, or one process per agent")
    ap.add_argument("--vehicle-tick-hz", type=float, default=None)
    ap.add_argument("--companions-per-process", type=int, default=1, metavar="K",
                    help="sim-bridge fly --companions-per-process K (default 1: one process "
                    "per drone)")
    ap.add_argument("--repulsion-range-m", type=float, default=None,
                    help="[controller] repulsion_range_m of the lattice (default: the mission "
                    "default, R_ij = the pair's distance in the shape: every pair within reach)")
    ap.add_argument("--far-rate-hz", type=float, default=None,
                    help="[transport] far_rate_hz (default: the mission default; 0 = every "
                    "agent at the full rate)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the runs in this directory")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_sitl_") as tmp:
        work = args.keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        print(f"{'N':>3} {'ok':>5} {'rt':>5} {'min Hz':>7} {'age p99':>8} {'cpu':>5} "
              f"{'deliv/s':>7}  cpu % per process (mean, of one core)  reason")  # fmt: skip
        for n in args.agents:
            r = run_one(n, args, work)
            print(
                f"{n:>3} {str(r.get('success')):>5} {str(r.get('real_time')):>5} "
                f"{r.get('min_rate_hz') or 0:7.1f} {r.get('max_nbr_age_p99_ms') or 0:8.1f} "
                f"{r.get('machine_cpu_busy', 0):5.2f} "
                f"{r.get('deliveries_per_agent_per_s') or 0:7.1f}  {r.get('cpu_per_process_pct')}  "
                f"{r.get('reason')}",
                flush=True,
            )
            print("   " + json.dumps(r), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
