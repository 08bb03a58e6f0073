"""`sim-bridge vehicle`: run one emulated quadcopter (PX4 or ArduPilot flavour) until a signal."""

from __future__ import annotations

import argparse
import signal
import sys

from companion.errors import UserError


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``vehicle`` sub-command."""
    p = subparsers.add_parser(
        "vehicle",
        help="run one emulated MAVLink quadcopter (PX4 SITL ports) until SIGINT/SIGTERM",
    )
    add_vehicle_options(p)
    p.add_argument("--instance", default=None, metavar="I",
                   help="instance I >= 0: sysid I+1, binds 127.0.0.1:14580+I, sends to 14540+I")
    p.set_defaults(func=run)


def add_vehicle_options(p: argparse.ArgumentParser) -> None:
    """Options shared by ``vehicle`` and ``swarm`` (validated by :func:`vehicle_options`)."""
    p.add_argument("--autopilot", default="px4", metavar="px4|ardupilot",
                   help="autopilot flavour seen on the wire (default px4)")
    p.add_argument("--home", default=None, metavar="LAT,LON,ALT",
                   help="home (deg, deg, m AMSL); default PX4 SITL's 47.397742,8.545594,488")
    p.add_argument("--response", default="ideal", metavar="ideal|realistic",
                   help="ideal = the paper's linearization; realistic = PX4-like lag/limits")
    p.add_argument("--timing", default="auto", metavar="auto|real|fast",
                   help="start-up and switch timing: real = like the real autopilot (PX4 healthy "
                   "after ~4 s, ArduCopter after ~41 s, real take-off/landing profiles), fast = "
                   "healthy at once; auto (default) = fast for --response ideal, else real")
    p.add_argument("--gcs-port", default="14550", metavar="P",
                   help="GCS link target port on 127.0.0.1 (default 14550; 0 = no GCS link)")
    p.add_argument("--tick-hz", default="250", metavar="HZ",
                   help="autopilot/physics tick rate (default 250)")


def _int(value: str | None, option: str, lo: int, hi: int, fix: str) -> int:
    try:
        v = int(str(value))
    except ValueError:
        raise UserError(f"{option}: {value!r} is not an integer; {fix}") from None
    if not lo <= v <= hi:
        raise UserError(f"{option}: {v} out of range [{lo}, {hi}]; {fix}")
    return v


def vehicle_options(args: argparse.Namespace) -> dict:
    """Validate the shared options; returns keyword arguments (UserError on bad input)."""
    from sim_bridge.vehicle import DEFAULT_HOME, parse_home

    if args.autopilot not in ("px4", "ardupilot"):
        raise UserError(f"--autopilot: {args.autopilot!r} unknown; use px4 or ardupilot")
    if args.response not in ("ideal", "realistic"):
        raise UserError(f"--response: {args.response!r} unknown; use ideal or realistic")
    if args.timing not in ("auto", "real", "fast"):
        raise UserError(f"--timing: {args.timing!r} unknown; use auto, real or fast")
    home = DEFAULT_HOME
    if args.home is not None:
        try:
            home = parse_home(args.home)
        except ValueError as exc:
            raise UserError(
                f"--home: {exc}; give LAT,LON,ALT e.g. 47.397742,8.545594,488") from None
    gcs = _int(args.gcs_port, "--gcs-port", 0, 65535, "give a UDP port, or 0 to disable")
    try:
        tick = float(args.tick_hz)
    except ValueError:
        raise UserError(f"--tick-hz: {args.tick_hz!r} is not a number; e.g. 250") from None
    if not 50.0 <= tick <= 2000.0:
        raise UserError(f"--tick-hz: {tick:g} out of range [50, 2000]; e.g. 250")
    return {"autopilot": args.autopilot, "home": home, "response": args.response,
            "gcs_port": gcs, "tick_hz": tick, "timing": args.timing}


def check_ports(instances: list[int], gcs_port: int) -> None:
    """UserError if the GCS target port is some instance's API target port."""
    for i in instances:
        if gcs_port and gcs_port == 14540 + i:
            raise UserError(
                f"--gcs-port: {gcs_port} is the API port of instance {i} (14540+{i}); "
                "use --gcs-port 0 or another port")


class StopFlag:
    """Set by SIGINT/SIGTERM; the real-time loop polls it every tick."""

    def __init__(self) -> None:
        self.stop = False
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._on_signal)

    def _on_signal(self, signum, frame) -> None:  # noqa: ANN001
        self.stop = True

    def __call__(self) -> bool:
        return self.stop


def open_vehicles(instances: list[int], opts: dict, homes: list | None = None) -> list:
    """Create the vehicles, closing those already made if one fails (UserError, exit 1)."""
    from sim_bridge.vehicle import EmulatedVehicle

    made = []
    try:
        for k, i in enumerate(instances):
            home = homes[k] if homes else opts["home"]
            made.append(EmulatedVehicle(i, opts["autopilot"], home, opts["response"],
                                        opts["gcs_port"], timing=opts.get("timing", "fast")))
    except OSError as exc:
        for v in made:
            v.close()
        raise UserError(f"instance {i}: cannot bind its UDP ports ({exc.strerror}); "
                        "another vehicle or PX4 SITL is using them: stop it or pick another "
                        "--instance", exit_code=1) from None
    return made


def run_loop(vehicles: list, opts: dict, label: str, short: str) -> int:
    """Run ``vehicles`` in one real-time loop until a signal; print ready/stopped lines."""
    from sim_bridge.vehicle import RealTimeLoop

    stop = StopFlag()
    loop = RealTimeLoop(vehicles, tick_hz=opts["tick_hz"])
    try:
        print(f"sim-bridge {label} ready", flush=True)
        stats = loop.run(stop)
    finally:
        loop.close()
    bad = sum(v.endpoint.counters["malformed"] + v.endpoint.counters["unknown"]
              for v in vehicles)
    print(f"sim-bridge {short} stopped: {stats.ticks} ticks in {stats.wall_s:.1f} s, "
          f"overruns {stats.overruns} ({stats.skipped_s:.2f} s skipped), max lag "
          f"{stats.max_lag_s * 1000:.1f} ms, malformed/unknown messages {bad}", flush=True)
    return 0


def run(args: argparse.Namespace) -> int:
    """Handler: run one vehicle until SIGINT/SIGTERM; 0 on a clean stop."""
    if args.instance is None:
        raise UserError("--instance: required; give the instance number, e.g. --instance 0")
    inst = _int(args.instance, "--instance", 0, 254, "instance I gives sysid I+1 (0..254)")
    opts = vehicle_options(args)
    check_ports([inst], opts["gcs_port"])
    vehicles = open_vehicles([inst], opts)
    gcs = (f"gcs 127.0.0.1:{18570 + inst} -> 127.0.0.1:{opts['gcs_port']}"
           if opts["gcs_port"] else "gcs off")
    label = (f"vehicle: instance {inst} sysid {inst + 1} {opts['autopilot']} "
             f"{opts['response']} timing {vehicles[0].timing}: "
             f"api 127.0.0.1:{14580 + inst} -> 127.0.0.1:{14540 + inst}, "
             f"{gcs}, home {opts['home'][0]:.7f},{opts['home'][1]:.7f},{opts['home'][2]:.1f}")
    sys.stdout.flush()
    return run_loop(vehicles, opts, label, f"vehicle: instance {inst}")
