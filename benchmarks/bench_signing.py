"""CPU cost of MAVLink 2 signing per frame: signing one outgoing frame (pymavlink's encoder, as
the emulator sends) and checking one incoming frame (:meth:`sim_bridge.signing.Signing.check`,
as the emulator receives), against the same frames unsigned.

Frames: LOCAL_POSITION_NED (the emulator's most frequent telemetry, 41 + 13 bytes signed) and
SET_POSITION_TARGET_LOCAL_NED (a companion's setpoint). Per-frame process time, best of
``--repeat`` runs of ``--frames`` frames each; the whole receive path (parse + check) is timed
too, through an ``Endpoint``-like parse with pymavlink.

    python3 benchmarks/bench_signing.py [--frames 20000] [--repeat 5]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pymavlink.dialects.v20 import common  # noqa: E402

from sim_bridge import signing as sg  # noqa: E402

KEY = bytes(range(1, 33))


def _codec(sign: bool) -> common.MAVLink:
    mav = common.MAVLink(None, srcSystem=1, srcComponent=1)
    if sign:
        mav.signing.secret_key = KEY
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = sg.timestamp_at(time.time())
    return mav


def _local(mav: common.MAVLink):
    return mav.local_position_ned_encode(123456, 1.5, -2.25, -10.0, 0.1, 0.2, -0.05)


def _setpoint(mav: common.MAVLink):
    return mav.set_position_target_local_ned_encode(
        0, 1, 1, common.MAV_FRAME_LOCAL_NED, 0b0000_1001_1100_0111, 0, 0, 0, 0.4, -0.2, 0.1,
        0, 0, 0, 0, 0)


def time_pack(sign: bool, make, n: int) -> float:
    """Process-time seconds per frame to encode (and sign) ``n`` frames."""
    mav = _codec(sign)
    msgs = [make(mav) for _ in range(n)]
    t0 = time.process_time()
    for m in msgs:
        m.pack(mav)
    return (time.process_time() - t0) / n


def time_receive(sign: bool, n: int) -> tuple[float, float]:
    """(parse + check, check alone) process-time seconds per incoming setpoint frame."""
    tx = _codec(sign)
    frames = [_setpoint(tx).pack(tx) for _ in range(n)]
    rx = common.MAVLink(None, srcSystem=2, srcComponent=1)
    rx.robust_parsing = True
    check = sg.Signing(KEY, sg.ACCEPT_UNSIGNED["px4"], time.time())
    t0 = time.process_time()
    msgs = []
    for f in frames:
        msgs.extend(rx.parse_buffer(f) or [])
    t1 = time.process_time()
    for m in msgs:
        if sign:
            assert check.check(m.get_msgbuf(), m.get_msgId()) is None
    t2 = time.process_time()
    return (t2 - t0) / n, (t2 - t1) / n


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20000, help="frames per run")
    ap.add_argument("--repeat", type=int, default=5, help="runs; the best is reported")
    args = ap.parse_args()
    n = args.frames
    out: dict[str, float] = {}
    for name, make in (("local_position_ned", _local), ("setpoint", _setpoint)):
        for sign in (False, True):
            key = f"pack_{name}_{'signed' if sign else 'unsigned'}_us"
            out[key] = round(min(time_pack(sign, make, n) for _ in range(args.repeat)) * 1e6, 2)
    for sign in (False, True):
        runs = [time_receive(sign, n) for _ in range(args.repeat)]
        tag = "signed" if sign else "unsigned"
        out[f"receive_setpoint_{tag}_us"] = round(min(r[0] for r in runs) * 1e6, 2)
        if sign:
            out["check_setpoint_signed_us"] = round(min(r[1] for r in runs) * 1e6, 2)
    print(json.dumps({"frames": n, "repeat": args.repeat, **out}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
