"""`sim-bridge vehicle`: run one emulated quadcopter (PX4 or ArduPilot flavour) until a signal."""

from __future__ import annotations

import argparse
import signal
import sys

from cliutil import UserError


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``vehicle`` sub-command."""
    p = subparsers.add_parser(
        "vehicle",
        help="run one emulated MAVLink quadcopter (PX4 SITL ports) until SIGINT/SIGTERM",
    )
    add_vehicle_options(p)
    p.add_argument("--instance", default=None, metavar="I",
                   help="instance I in 0..254: sysid I+1; the API link binds 127.0.0.1:14580+I and "
                   "sends to 14540+I (PX4 SITL), from I = 40 on binds 16500+I, sends to 15500+I")
    p.add_argument("--truth-log", default=None, metavar="PATH",
                   help="write the ground truth (and the estimate) as JSON lines at 20 Hz")
    p.add_argument("--serial", default=None, metavar="serial:///dev/ttyX:BAUD",
                   help="also serve MAVLink on this serial device (8N1 raw, default 57600 "
                   "baud) with the API link's stream rates; the UDP links stay")
    p.set_defaults(func=run)


def add_vehicle_options(p: argparse.ArgumentParser) -> None:
    """Options shared by ``vehicle`` and ``swarm`` (validated by :func:`vehicle_options`)."""
    p.add_argument("--autopilot", default="px4", metavar="px4|ardupilot",
                   help="autopilot flavour seen on the wire (default px4)")
    p.add_argument("--home", default=None, metavar="LAT,LON,ALT",
                   help="home (deg, deg, m AMSL); default PX4 SITL's 47.397742,8.545594,488")
    p.add_argument("--response", default="ideal", metavar="NAME",
                   help="vehicle response: ideal (the paper's linearization, default), realistic "
                   "(like the flavour's real autopilot), px4_sih or arducopter")
    p.add_argument("--response-bias", default="auto", metavar="auto|none|N,E,D",
                   help="realisation bias of the accel setpoints in m/s^2 (NED): auto = the "
                   "response's draw for this instance and --seed (px4_sih: 0.16-0.42 "
                   "horizontal), none = 0, or explicit components (--response-bias=N,E,D)")
    p.add_argument("--timing", default="auto", metavar="auto|real|fast",
                   help="start-up and switch timing: real = like the real autopilot (PX4 healthy "
                   "after ~4 s, ArduCopter after ~41 s, real take-off/landing profiles), fast = "
                   "healthy at once; auto (default) = fast for --response ideal, else real")
    p.add_argument("--gcs-port", default="14550", metavar="P",
                   help="GCS link target port on 127.0.0.1 (default 14550; 0 = no GCS link)")
    p.add_argument("--tick-hz", default="250", metavar="HZ",
                   help="autopilot/physics tick rate (default 250)")
    p.add_argument("--estimate", default="auto", metavar="auto|none|px4_ekf2|ardupilot_ekf3",
                   help="state-estimate error model (default auto: none with the ideal "
                   "response, the flavour's EKF with any other)")
    p.add_argument("--link-loss", default=None, metavar="P",
                   help="injected fault: drop each datagram of the API (companion) link with "
                   "probability P (0..1), both directions, from --link-fault-at on")
    p.add_argument("--link-delay-ms", default=None, metavar="D",
                   help="injected fault: delay each datagram of the API link by D ms (0..5000), "
                   "both directions, from --link-fault-at on")
    p.add_argument("--link-fault-at", default=None, metavar="S|usr1",
                   help="when the link fault starts: S seconds after start (default 0) or usr1 "
                   "(when the process gets SIGUSR1)")
    p.add_argument("--telemetry-fault", default=None, metavar="nan|zero@S|usr1[+DUR]",
                   help="injected fault: corrupt the position telemetry of the API link for DUR "
                   "s (default 1) from S s after start or from SIGUSR1: nan = NaN "
                   "LOCAL_POSITION_NED, zero = zero LOCAL_POSITION_NED and GLOBAL_POSITION_INT "
                   "at lat = lon = 0; e.g. nan@usr1, zero@20+2")
    p.add_argument("--seed", default="0", metavar="N",
                   help="seed of the estimate errors and of the response's realisation bias "
                   "(default 0; each vehicle's are derived from it and its instance)")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing on: the secret key file (32 raw bytes or 64 hex "
                   "digits); frames sent are signed, unsigned/badly signed/replayed ones refused "
                   "(as PX4/ArduPilot do). swarm: a path with {instance} (one key per vehicle), "
                   "';'-separated paths, or one file for all")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="set an autopilot parameter at boot, like a saved parameter (repeat for "
                   "more), e.g. --param COM_OBL_RC_ACT=4 (PX4: land on offboard loss)")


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
    from flightmodel.response import RESPONSES

    if args.response not in RESPONSES:
        raise UserError(f"--response: {args.response!r} unknown; use one of "
                        f"{', '.join(RESPONSES)}")
    bias = parse_response_bias(args.response_bias)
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
    from flightmodel.estimate import ESTIMATES

    if args.estimate not in ESTIMATES:
        raise UserError(f"--estimate: {args.estimate!r} unknown; use one of "
                        f"{', '.join(ESTIMATES)}")
    seed = _int(args.seed, "--seed", 0, 999999, "give an integer 0..999999")
    from sim_bridge.faults import install_sigusr1, parse_fault_options

    try:
        faults = parse_fault_options(args.link_loss, args.link_delay_ms, args.link_fault_at,
                                     args.telemetry_fault)
    except ValueError as exc:
        raise UserError(f"{exc}; see --help") from None
    if faults.uses_signal:
        install_sigusr1()
    params = parse_params(getattr(args, "param", []) or [], args.autopilot)
    return {"params": params, "faults": faults if faults.any else None,
            "autopilot": args.autopilot, "home": home, "response": args.response,
            "gcs_port": gcs, "tick_hz": tick, "response_bias": bias,
            "estimate": args.estimate, "seed": seed,
            "timing": args.timing}


def parse_params(items: list[str], autopilot: str) -> list[tuple[str, float]]:
    """``--param NAME=VALUE`` items -> [(name, value)], checked against ``autopilot``'s table
    (UserError naming the item: unknown name, not a number, out of range)."""
    from sim_bridge.params import ParamTable

    table = ParamTable.for_autopilot(autopilot, 1)
    out: list[tuple[str, float]] = []
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip()
        p = table.param(name)
        if not sep or p is None:
            raise UserError(f"--param {item!r}: no {autopilot} parameter {name!r}; give "
                            "NAME=VALUE with a parameter the emulator has, e.g. "
                            + ("COM_OBL_RC_ACT=4" if autopilot == "px4" else "FS_GCS_ENABLE=5"))
        try:
            value = float(text)
        except ValueError:
            raise UserError(f"--param {item!r}: {text!r} is not a number") from None
        if not table.set(name, value):
            raise UserError(f"--param {item!r}: outside {p.minimum:g}..{p.maximum:g}")
        out.append((name, value))
    return out


def parse_response_bias(text: str) -> tuple[float, float, float] | None:
    """``--response-bias``: None for "auto", zeros for "none", else "N,E,D" m/s^2 -> ENU."""
    import math

    if text == "auto":
        return None
    if text == "none":
        return (0.0, 0.0, 0.0)
    fix = "give auto, none or N,E,D in m/s^2, e.g. --response-bias=-0.12,-0.25,0.03"
    try:
        n, e, d = (float(x) for x in text.split(","))
    except ValueError:
        raise UserError(f"--response-bias: {text!r} is not auto, none or N,E,D; {fix}") from None
    if not all(math.isfinite(x) and abs(x) <= 5.0 for x in (n, e, d)):
        raise UserError(f"--response-bias: {text!r}: each component must be within +-5; {fix}")
    return (e, n, -d)


def check_ports(instances: list[int], gcs_port: int) -> None:
    """UserError if the GCS target port is some instance's API target port."""
    from sim_bridge.ports import api_target_port

    for i in instances:
        if gcs_port and gcs_port == api_target_port(i):
            raise UserError(
                f"--gcs-port: {gcs_port} is the API port of instance {i}; "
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


def truth_log_paths(value: str | None, instances: list[int]) -> list[str] | None:
    """``--truth-log``: one path per vehicle (``;``-separated), or one path containing
    ``{instance}`` (one file per instance); a single plain path for a single vehicle."""
    if value is None:
        return None
    if "{instance}" in value:
        return [value.replace("{instance}", str(i)) for i in instances]
    items = [v.strip() for v in value.split(";") if v.strip()]
    if len(items) != len(instances):
        raise UserError(f"--truth-log: {len(items)} paths for {len(instances)} vehicles; give "
                        "one per vehicle (';'-separated) or a path with {instance}")
    return items


def signing_keys(value: str | None, instances: list[int]) -> list[bytes] | None:
    """``--signing-key``: the key of each vehicle (UserError naming the file and the fix):
    one path with ``{instance}``, one path per vehicle (``;``-separated), or one for all."""
    from sim_bridge.signing import load_key

    if value is None:
        return None
    if "{instance}" in value:
        paths = [value.replace("{instance}", str(i)) for i in instances]
    else:
        paths = [v.strip() for v in value.split(";") if v.strip()]
        if len(paths) == 1:
            paths = paths * len(instances)
        elif len(paths) != len(instances):
            raise UserError(f"--signing-key: {len(paths)} files for {len(instances)} vehicles; "
                            "give one per vehicle (';'-separated), a path with {instance}, "
                            "or one file for all")
    keys = []
    for path in paths:
        try:
            keys.append(load_key(path))
        except OSError as exc:
            raise UserError(f"--signing-key: {path}: cannot read ({exc.strerror}); give a "
                            "readable key file") from None
        except ValueError as exc:
            raise UserError(f"--signing-key: {exc}") from None
    return keys


def open_vehicles(instances: list[int], opts: dict, homes: list | None = None,
                  truth_logs: list[str] | None = None) -> list:
    """Create the vehicles, closing those already made if one fails (UserError: exit 1 on a
    taken port, 2 on a truth log that cannot be written)."""
    from sim_bridge.vehicle import EmulatedVehicle

    made = []
    i = instances[0] if instances else 0
    keys = opts.get("signing_keys")
    try:
        for k, i in enumerate(instances):
            home = homes[k] if homes else opts["home"]
            truth = truth_logs[k] if truth_logs else None
            serial = opts.get("serial")
            try:
                made.append(EmulatedVehicle(i, opts["autopilot"], home, opts["response"],
                                            opts["gcs_port"],
                                            response_bias_enu=opts.get("response_bias"),
                                            estimate=opts["estimate"],
                                            seed=opts["seed"], truth_log=truth,
                                            timing=opts.get("timing", "fast"), serial=serial,
                                            signing_key=keys[k] if keys else None,
                                            faults=opts.get("faults")))
                for name, value in opts.get("params", []):
                    made[-1].params.set(name, value)
            except OSError as exc:
                if serial is not None and exc.filename == opts["serial_path"]:
                    raise UserError(f"--serial: {exc.filename}: cannot open ({exc.strerror}); "
                                    "give an existing serial device, e.g. "
                                    "serial:///dev/ttyUSB0:57600") from None
                if truth is not None and exc.filename is not None:
                    raise UserError(f"--truth-log: {truth}: cannot write ({exc.strerror}); "
                                    "give a path in an existing, writable directory") from None
                raise
    except (OSError, UserError) as exc:
        for v in made:
            v.close()
        if isinstance(exc, UserError):
            raise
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
    refused = ""
    if opts.get("signing_keys"):
        n = sum(v.endpoint.counters["signing_refused"] for v in vehicles)
        refused = f", signing refused {n}"
    print(f"sim-bridge {short} stopped: {stats.ticks} ticks in {stats.wall_s:.1f} s, "
          f"overruns {stats.overruns} ({stats.skipped_s:.2f} s skipped), max lag "
          f"{stats.max_lag_s * 1000:.1f} ms, malformed/unknown messages {bad}{refused}",
          flush=True)
    return 0


def run(args: argparse.Namespace) -> int:
    """Handler: run one vehicle until SIGINT/SIGTERM; 0 on a clean stop."""
    if args.instance is None:
        raise UserError("--instance: required; give the instance number, e.g. --instance 0")
    inst = _int(args.instance, "--instance", 0, 254, "instance I gives sysid I+1 (0..254)")
    opts = vehicle_options(args)
    serial = ""
    if args.serial is not None:
        from sim_bridge.transport import parse_serial_url

        try:
            path, baud = parse_serial_url(args.serial)
        except ValueError as exc:
            raise UserError(f"--serial: {exc}; give serial:///dev/ttyX:BAUD, e.g. "
                            "serial:///dev/ttyUSB0:57600") from None
        opts["serial"], opts["serial_path"] = args.serial, path
        serial = f", serial {path} {baud} baud"
    check_ports([inst], opts["gcs_port"])
    opts["signing_keys"] = signing_keys(args.signing_key, [inst])
    vehicles = open_vehicles([inst], opts, truth_logs=truth_log_paths(args.truth_log, [inst]))
    from sim_bridge.ports import api_ports, gcs_bind_port

    bind, target = api_ports(inst)
    gcs = (f"gcs 127.0.0.1:{gcs_bind_port(inst)} -> 127.0.0.1:{opts['gcs_port']}"
           if opts["gcs_port"] else "gcs off")
    b = vehicles[0].airframe.response_bias_enu_mps2
    bias = f" (bias NED {b[1]:+.2f},{b[0]:+.2f},{-b[2]:+.2f} m/s^2)" if any(b) else ""
    label = (f"vehicle: instance {inst} sysid {inst + 1} {opts['autopilot']} "
             f"{opts['response']}{bias} estimate {opts['estimate']} timing {vehicles[0].timing}: "
             f"api 127.0.0.1:{bind} -> 127.0.0.1:{target}, "
             f"{gcs}{serial}, home {opts['home'][0]:.7f},{opts['home'][1]:.7f},"
             f"{opts['home'][2]:.1f}{', signed' if opts['signing_keys'] else ''}")
    sys.stdout.flush()
    return run_loop(vehicles, opts, label, f"vehicle: instance {inst}")
