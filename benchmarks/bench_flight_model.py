"""`companion simulate --model flight` against a real `sim-bridge fly`, config by config.

For every mission file given (default: every ``configs/*.toml``), every response (default
``ideal realistic``) and every autopilot flavour (default ``px4 ardupilot``) it runs

* ``sim-bridge fly MISSION --response R --autopilot A --timing fast --no-plots`` (the real
  multi-process SITL: emulated vehicles, companions, Zenoh on loopback), one flight at a time;
* ``companion simulate MISSION --model flight --response R --autopilot A --runs 1`` (the
  deployed loop vectorised, from the same configured starts),

and prints one row per combination: verdict, convergence time (s from the start of the
formation phase) and smallest true pair margin of both, and the relative difference of the
convergence time ``|t_sim - t_fly| / t_fly`` (issue 9's target: within 30 %). The SITL margin
is given over the formation window (the simulator's span, from the truth logs) and over the
whole flight (take-off and landing included: report.json's ``min_margin_m``).

With a noisy response (anything but ``ideal``) one flight is one draw of the noise, and the time
to converge (to enter a 0.3 m tolerance on estimates whose relative error is of that order) is
spread over a factor of 3-5 between draws. So for those the benchmark compares distributions:
``--fly-seeds`` flights (default 0 1 2: ``sim-bridge fly --seed S``) against one
``companion simulate --runs --sim-runs --starts configured`` batch (default 40 runs from the
mission's starts, each its own biases and estimate errors), and the relative difference is the
one of the medians; the table also gives every flight's time and the simulator's p10-p90.

Flights are kept under ``--work`` (default ``runs/bench_flight_model``): a combination whose
``fly/report.json`` already exists is not flown again unless ``--refly``.

Run:  python benchmarks/bench_flight_model.py [MISSION ...] [--responses ideal realistic]
      [--autopilots px4 ardupilot] [--instance-base 4] [--zenoh-base-port 18600]
      [--max-agents 8] [--markdown]
Loopback only. Missions with more agents than ``--max-agents`` (the instance range you may use)
are simulated but not flown.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _agents(mission: Path) -> int:
    with mission.open("rb") as f:
        return len(tomllib.load(f).get("agents", []))


def _load() -> str:
    return "/".join(f"{x:.2f}" for x in os.getloadavg())


def fly(mission: Path, response: str, autopilot: str, out: Path, args: argparse.Namespace,
        seed: int | None = None) -> dict | None:
    """One ``sim-bridge fly`` (``--seed`` if given); its report.json (None if it wrote none)."""
    rep = out / "report.json"
    if rep.exists() and not args.refly:
        return json.loads(rep.read_text())
    out.mkdir(parents=True, exist_ok=True)
    time.sleep(3.0)  # let the previous flight's processes release their UDP ports
    cmd = [sys.executable, "-m", "sim_bridge", "fly", str(mission), "--out", str(out),
           "--response", response, "--autopilot", autopilot, "--timing", args.timing,
           "--instance-base", str(args.instance_base),
           "--zenoh-base-port", str(args.zenoh_base_port), "--no-progress", "--no-plots"]
    if seed is not None:
        cmd += ["--seed", str(seed)]
    t0 = time.perf_counter()
    with (out / "bench.log").open("w") as log:
        try:
            subprocess.run(cmd, cwd=REPO, env=_env(), stdout=log, stderr=subprocess.STDOUT,
                           timeout=args.fly_timeout, check=False)
        except subprocess.TimeoutExpired:
            print(f"  fly timed out after {args.fly_timeout:g} s", file=sys.stderr)
    print(f"  fly {mission.name} {response} {autopilot}: {time.perf_counter() - t0:.0f} s "
          f"(load {_load()})", file=sys.stderr, flush=True)
    return json.loads(rep.read_text()) if rep.exists() else None


def simulate(mission: Path, response: str, autopilot: str, out: Path, runs: int = 1,
             reuse: bool = True) -> dict | None:
    """One ``companion simulate --model flight --runs R --starts configured``; its
    report.json (with ``convergence_times_s``: every converged run's time)."""
    rep = out / "report.json"
    if reuse and rep.exists():
        return json.loads(rep.read_text())
    out.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "companion", "simulate", str(mission), "--model", "flight",
           "--response", response, "--autopilot", autopilot, "--runs", str(runs),
           "--starts", "configured", "--no-plots", "--out", str(out)]
    subprocess.run(cmd, cwd=REPO, env=_env(), stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL, timeout=900, check=False)
    return json.loads(rep.read_text()) if rep.exists() else None


def formation_margin(mission: Path, fly_dir: Path) -> float | None:
    """Smallest TRUE pair margin of a flight inside its formation window (the simulator's
    span), from the truth logs with ``sitl.report`` (None without them)."""
    sys.path.insert(0, str(REPO))
    from companion.config import load_mission
    from sitl import report as rpt

    m = load_mission(mission)
    g = rpt.Geometry.from_spec(m.formation_spec())
    try:
        run = rpt.load_run(fly_dir, g, origin=m.mission.origin)
    except (OSError, ValueError):
        return None
    if not run.has_truth or run.window is None or run.truth_t is None:
        return None
    sel = (run.truth_t >= run.window[0]) & (run.truth_t <= run.window[1])
    if not sel.any():
        return None
    return float(np.min(rpt.pair_margins(run.truth_q[sel], g.collision_m)))


def _f(v: float | None, fmt: str = "{:.1f}") -> str:
    return "-" if v is None else fmt.format(v)


def _agree(flights: list, sim: dict | None) -> str:
    """Do the verdicts agree? Flight: most flights succeeded; simulator: most runs converged
    (each a majority; "-" without both)."""
    if not flights or not sim or not sim.get("runs"):
        return "-"
    fly_ok = 2 * sum(bool(fr and fr.get("success")) for fr, _ in flights) > len(flights)
    sim_ok = 2 * int(sim["converged"]) > int(sim["runs"])
    return ("yes" if fly_ok == sim_ok else "no") + f" ({'success' if fly_ok else 'failure'})"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("missions", nargs="*", type=Path)
    ap.add_argument("--responses", nargs="+", default=["ideal", "realistic"])
    ap.add_argument("--autopilots", nargs="+", default=["px4", "ardupilot"])
    ap.add_argument("--work", type=Path, default=REPO / "runs" / "bench_flight_model")
    ap.add_argument("--instance-base", type=int, default=4)
    ap.add_argument("--zenoh-base-port", type=int, default=18600)
    ap.add_argument("--max-agents", type=int, default=8,
                    help="fly only missions with at most this many agents (your instances)")
    ap.add_argument("--timing", default="fast", help="sim-bridge fly --timing (default fast)")
    ap.add_argument("--fly-timeout", type=float, default=400.0)
    ap.add_argument("--refly", action="store_true", help="fly again even if a report exists")
    ap.add_argument("--no-fly", action="store_true", help="only reuse existing flights")
    ap.add_argument("--markdown", action="store_true", help="print a Markdown table")
    ap.add_argument("--fly-seeds", nargs="+", type=int, default=[0, 1, 2],
                    help="noisy responses: fly once per seed (sim-bridge fly --seed)")
    ap.add_argument("--sim-runs", type=int, default=40,
                    help="noisy responses: simulated runs from the configured starts")
    ap.add_argument("--resim", action="store_true", help="simulate again even if a report "
                    "exists")
    args = ap.parse_args()
    missions = args.missions or sorted((REPO / "configs").glob("*.toml"))
    load0 = _load()
    rows = []
    for m in missions:
        m = m.resolve()
        n = _agents(m)
        for resp in args.responses:
            for apn in args.autopilots:
                base = args.work / f"{m.stem}-{resp}-{apn}"
                noisy = resp != "ideal"
                sim = simulate(m, resp, apn, base / ("sim" if not noisy else "sim-dist"),
                               args.sim_runs if noisy else 1, not args.resim)
                flights = []
                if n <= args.max_agents:
                    for s in (args.fly_seeds if noisy else [None]):
                        d = base / ("fly" if s is None else f"fly-s{s}")
                        if args.no_fly and not (d / "report.json").exists():
                            continue
                        fr = fly(m, resp, apn, d, args, s)
                        flights.append((fr, formation_margin(m, d) if fr else None))
                rows.append((m.stem, resp, apn, flights, sim))
    load1 = _load()
    hdr = ("config", "response", "autopilot", "fly success", "fly t_conv s (median: each)",
           "fly margin m (formation / flight, smallest)", "sim conv",
           "sim t_conv s (median [p10-p90])", "sim margin m (min / p50)",
           "|t_sim - t_fly| / t_fly (medians)", "verdicts agree")
    lines = []
    for name, resp, apn, flights, sim in rows:
        frs = [fr for fr, _ in flights if fr]
        tfs = [fr["convergence_time_s"] for fr in frs if fr.get("convergence_time_s")]
        tf = float(np.median(tfs)) if tfs else None
        ts = sim.get("median_convergence_time_s") if sim else None
        rel = abs(ts - tf) / tf if (tf and ts is not None) else None
        fms = [fm for _, fm in flights if fm is not None]
        fls = [fr.get("min_margin_m") for fr in frs if fr.get("min_margin_m") is not None]
        each = ", ".join(_f(fr.get("convergence_time_s")) for fr in frs)
        spread = ""
        if sim and sim.get("p10_convergence_time_s") is not None and sim["runs"] > 1:
            spread = (f" [{sim['p10_convergence_time_s']:.1f}-"
                      f"{sim['p90_convergence_time_s']:.1f}]")
        lines.append((
            name, resp, apn,
            "-" if not flights else f"{sum(bool(fr and fr.get('success')) for fr, _ in flights)}"
            f"/{len(flights)}",
            "-" if tf is None else (f"{tf:.1f}" + (f": {each}" if len(frs) > 1 else "")),
            "-" if not frs else f"{_f(min(fms) if fms else None, '{:.3f}')} / "
            f"{_f(min(fls) if fls else None, '{:.3f}')}",
            "-" if not sim else f"{sim['converged']}/{sim['runs']}",
            "-" if ts is None else f"{ts:.1f}{spread}",
            "-" if not sim else (f"{sim['min_margin_m']:.3f}" + (
                f" / {sim['min_margin_p50_m']:.3f}" if sim["runs"] > 1 else "")),
            "-" if rel is None else f"{100 * rel:.0f} %",
            _agree(flights, sim),
        ))
    if args.markdown:
        print("| " + " | ".join(hdr) + " |")
        print("|" + "---|" * len(hdr))
        for r in lines:
            print("| " + " | ".join(r) + " |")
    else:
        w = [max(len(h), *(len(r[i]) for r in lines)) for i, h in enumerate(hdr)]
        print("  ".join(h.ljust(w[i]) for i, h in enumerate(hdr)))
        for r in lines:
            print("  ".join(c.ljust(w[i]) for i, c in enumerate(r)))
    print(f"\nload average (1/5/15 min) before {load0}, after {load1}")
    for name, resp, apn, flights, _ in rows:
        for fr, _ in flights:
            if fr is not None and not fr.get("success"):
                print(f"{name} {resp} {apn}: fly: {fr.get('reason')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
