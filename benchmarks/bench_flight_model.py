"""`companion simulate --model flight` against a real `sim-bridge fly`, config by config.

For every mission file given (default: every ``configs/*.toml``), every response (default
``ideal realistic``) and every autopilot flavour (default ``px4 ardupilot``) it runs

* ``sim-bridge fly MISSION --response R --autopilot A --timing fast --no-plots`` (the real
  multi-process SITL: emulated vehicles, companions, Zenoh on loopback), one flight at a time;
* ``companion simulate MISSION --model flight --response R --autopilot A --runs 1`` (the
  deployed loop vectorised, from the same configured starts),

and prints one row per combination: verdict, convergence time (s from the start of the
formation phase) and smallest pair margin of both, and the relative difference of the
convergence time ``|t_sim - t_fly| / t_fly`` (issue 9's target: within 30 %). The SITL margin
is over the whole flight (take-off and landing included, on the truth); the simulator's over the
formation phase (truth). Load averages are printed before and after.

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


def fly(mission: Path, response: str, autopilot: str, out: Path, args: argparse.Namespace
        ) -> dict | None:
    """One ``sim-bridge fly``; its report.json (None if it wrote none)."""
    rep = out / "report.json"
    if rep.exists() and not args.refly:
        return json.loads(rep.read_text())
    out.mkdir(parents=True, exist_ok=True)
    time.sleep(3.0)  # let the previous flight's processes release their UDP ports
    cmd = [sys.executable, "-m", "sim_bridge", "fly", str(mission), "--out", str(out),
           "--response", response, "--autopilot", autopilot, "--timing", args.timing,
           "--instance-base", str(args.instance_base),
           "--zenoh-base-port", str(args.zenoh_base_port), "--no-progress", "--no-plots"]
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


def simulate(mission: Path, response: str, autopilot: str, out: Path) -> dict | None:
    """One ``companion simulate --model flight --runs 1``; its report.json."""
    out.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "companion", "simulate", str(mission), "--model", "flight",
           "--response", response, "--autopilot", autopilot, "--runs", "1", "--no-plots",
           "--out", str(out)]
    subprocess.run(cmd, cwd=REPO, env=_env(), stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL, timeout=600, check=False)
    rep = out / "report.json"
    return json.loads(rep.read_text()) if rep.exists() else None


def _f(v: float | None, fmt: str = "{:.1f}") -> str:
    return "-" if v is None else fmt.format(v)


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
                sim = simulate(m, resp, apn, base / "sim")
                fr = None
                if n <= args.max_agents and not (args.no_fly and
                                                 not (base / "fly" / "report.json").exists()):
                    fr = fly(m, resp, apn, base / "fly", args)
                rows.append((m.stem, resp, apn, fr, sim))
    load1 = _load()
    hdr = ("config", "response", "autopilot", "fly success", "fly t_conv s", "fly margin m",
           "sim conv", "sim t_conv s", "sim margin m", "|dt|/t_fly")
    lines = []
    for name, resp, apn, fr, sim in rows:
        tf = fr.get("convergence_time_s") if fr else None
        ts = sim.get("median_convergence_time_s") if sim else None
        rel = abs(ts - tf) / tf if (tf and ts is not None) else None
        lines.append((
            name, resp, apn,
            "-" if fr is None else ("yes" if fr.get("success") else "no"),
            _f(tf), _f(fr.get("min_margin_m") if fr else None, "{:.3f}"),
            "-" if sim is None else f"{sim['converged']}/{sim['runs']}",
            _f(ts), _f(sim.get("min_margin_m") if sim else None, "{:.3f}"),
            "-" if rel is None else f"{100 * rel:.0f} %",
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
    for name, resp, apn, fr, _ in rows:
        if fr is not None and not fr.get("success"):
            print(f"{name} {resp} {apn}: fly: {fr.get('reason')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
