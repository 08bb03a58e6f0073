"""`sim-bridge report DIR --export mcap|csv`: the flight logs for Foxglove and PlotJuggler.

Fast tests build a run directory with the real writers (companion.flightlog.FlightLog for the
companions' logs, sim_bridge.truth.TruthLog for the emulators' truth, times given explicitly)
and read the export back with the mcap library's reader and the csv module. The slow test
exports a real `sim-bridge fly` run (emulator instances 20-23, Zenoh ports 19500-19549).
"""

from __future__ import annotations

import csv
import json
import math
import shutil
from collections import defaultdict
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from companion import flightlog
from companion.config import load_mission
from companion.flightlog import FlightLog, read_log
from companion.status import Phase
from sim_bridge.truth import TruthLog
from sitl.export import AGENT_COLUMNS, AGENT_TOPICS, TRUTH_COLUMNS, TRUTH_TOPICS
from sitl.launcher import vehicle_homes
from sitl.report import read_truth_log
from tests.conftest import REPO_ROOT, run_cli

PAPER = REPO_ROOT / "configs" / "paper_tetrahedron.toml"
T0 = 1_797_000_000.0  # UNIX s of the synthetic flight's first line
PHASES = ["CONNECT", "TAKEOFF", "GOTO_START", "FORMATION", "HOLD", "LAND"]


# ------------------------------------------------------------------------------- helpers
class FakeTime:
    """Stands in for the ``time`` module of companion.flightlog: every line's ``t`` is ours."""

    def __init__(self) -> None:
        self.now = T0

    def time(self) -> float:
        return self.now


def write_run(d: Path, steps: int = 120, truth: bool = True) -> dict[int, dict[str, Any]]:
    """A 4-agent run directory written with the real log writers; returns what was logged."""
    mission = load_mission(PAPER)
    shutil.copy(PAPER, d / "mission.toml")
    ids = [a.id for a in mission.agents]
    homes = vehicle_homes(mission)
    rng = np.random.default_rng(7)
    clock = FakeTime()
    logged: dict[int, dict[str, Any]] = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(flightlog, "time", clock)
        for a, agent in enumerate(ids):
            log = FlightLog(d, agent)
            clock.now = T0 + 0.013 * a  # the agents start at different times
            log.start(mission="paper-tetrahedron", index=a, rate_hz=50.0, mavlink="udpin://x")
            peers = [j for j in ids if j != agent]
            states, events = [], []
            for k in range(steps):
                clock.now = T0 + 0.013 * a + 0.1 + 0.02 * k
                phase = PHASES[min(k * len(PHASES) // steps, len(PHASES) - 1)]
                if k % 30 == 0:
                    log.event("phase", f"-> {phase}", phase)
                    events.append(dict(t=clock.now, detail=f"-> {phase}", phase=phase))
                    clock.now += 0.001
                pos = None if k < 5 else rng.normal(size=3) + [0, 0, 5]
                vel = None if k < 5 else rng.normal(size=3)
                u = None if k < 10 or k % 17 == 0 else rng.normal(size=3)
                ages = {j: (None if k < 8 + j else float(rng.uniform(0, 40))) for j in peers}
                log.state(phase=phase, pos=pos, vel=vel, u=u, min_margin_m=float(k) / 10,
                          nbr_age_ms=ages, period_ms=20.0, compute_ms=1.5,
                          override="hold" if k == steps - 2 else "none", health=31,
                          dist_err=None, vol_err=0.01)
                states.append(dict(t=clock.now, phase=phase, pos=pos, vel=vel, u=u, ages=ages))
            clock.now += 0.01
            log.summary(ok=True, reason="formation held", setpoints_sent=steps,
                        nominal_rate_hz=50)
            log.close()
            logged[agent] = {"states": states, "events": events, "peers": peers}
    if truth:
        for a, (agent, home) in enumerate(zip(ids, homes, strict=True)):
            ticks = iter(T0 - 0.5 + 0.05 * k for k in range(10_000))
            tl = TruthLog(d / f"truth_{agent}.jsonl", {"instance": a, "home": list(home)},
                          clock=lambda c=ticks: next(c))
            for k in range(steps // 2 + 20):
                p = np.array([0.01 * k, -0.02 * k, 0.1 * k])
                tl.write(0.05 * k, p, np.array([0.2, -0.4, 2.0]), p + 0.1, np.zeros(3),
                         {"armed": k > 5, "mode": "OFFBOARD" if k > 5 else "HOLD",
                          "landed": k <= 5})
            tl.close()
    return logged


def read_mcap(path: Path) -> tuple[Any, dict[str, list[tuple[int, dict]]]]:
    """The summary and every channel's (log_time, decoded JSON) in file order."""
    out: dict[str, list[tuple[int, dict]]] = defaultdict(list)
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        for _schema, channel, msg in reader.iter_messages(log_time_order=False):
            assert msg.log_time == msg.publish_time
            out[channel.topic].append((msg.log_time, json.loads(msg.data)))
    return summary, out


def read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], [dict(zip(rows[0], r, strict=True)) for r in rows[1:]]


def num(cell: str) -> float | None:
    return None if cell == "" else float(cell)


def export(d: Path, fmt: str, *extra: str) -> Any:
    res = run_cli("sim-bridge", "report", str(d), "--export", fmt, *extra, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr
    return res


# ------------------------------------------------------------------------------- fast: MCAP
@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[int, dict]]:
    d = tmp_path_factory.mktemp("run")
    return d, write_run(d)


def test_mcap_channels_schemas_and_values(synthetic: tuple[Path, dict[int, dict]]) -> None:
    d, logged = synthetic
    res = export(d, "mcap")
    assert str(d / "flight.mcap") in res.stdout
    summary, msgs = read_mcap(d / "flight.mcap")
    topics = {ch.topic: ch for ch in summary.channels.values()}
    expected = {f"/agent_{i}/{n}" for i in logged for n in AGENT_TOPICS}
    expected |= {f"/agent_{i}/truth/{n}" for i in logged for n in TRUTH_TOPICS}
    assert set(topics) == expected | {"/log"}
    for topic, ch in topics.items():
        schema = summary.schemas[ch.schema_id]
        assert ch.message_encoding == "json" and schema.encoding == "jsonschema"
        name = topic.rsplit("/", 1)[1]
        table = TRUTH_TOPICS if "/truth/" in topic else AGENT_TOPICS
        assert schema.name == ("foxglove.Log" if topic == "/log" else table[name])
        validator = jsonschema.Draft202012Validator(json.loads(schema.data))
        for ns, m in msgs[topic]:
            validator.validate(m)
            assert m["timestamp"]["sec"] * 10**9 + m["timestamp"]["nsec"] == ns
    for i, info in logged.items():
        states = info["states"]
        with_pos = [s for s in states if s["pos"] is not None]
        with_u = [s for s in states if s["u"] is not None]
        assert len(msgs[f"/agent_{i}/position"]) == len(with_pos)
        assert len(msgs[f"/agent_{i}/pose"]) == len(with_pos)
        assert len(msgs[f"/agent_{i}/setpoint"]) == len(with_u)
        assert len(msgs[f"/agent_{i}/phase"]) == len(states)
        assert len(msgs[f"/agent_{i}/neighbour_ages"]) == len(states)
        for (ns, m), s in zip(msgs[f"/agent_{i}/position"], with_pos, strict=True):
            assert ns == round(s["t"] * 1e9)
            assert [m["x"], m["y"], m["z"]] == [float(v) for v in s["pos"]]
            assert m["frame_id"] == "mission_enu"
        for (_, m), s in zip(msgs[f"/agent_{i}/setpoint"], with_u, strict=True):
            assert [m["x"], m["y"], m["z"]] == [float(v) for v in s["u"]]
        for (_, m), s in zip(msgs[f"/agent_{i}/phase"], states, strict=True):
            assert m["phase"] == s["phase"] and m["code"] == Phase[s["phase"]].value
        for (_, m), s in zip(msgs[f"/agent_{i}/neighbour_ages"], states, strict=True):
            assert {k: m[f"agent_{k}"] for k in info["peers"]} == s["ages"]
            known = [v for v in s["ages"].values() if v is not None]
            assert m["max_ms"] == (max(known) if known else None)
        status = [m for _, m in msgs[f"/agent_{i}/status"]]
        assert [m["override_code"] for m in status[-3:]] == [0, 1, 0]
        assert status[-1]["min_margin_m"] == pytest.approx((len(states) - 1) / 10)
        events = [m for _, m in msgs[f"/agent_{i}/events"]]
        assert [(ns, e["detail"], e["phase"]) for ns, e in msgs[f"/agent_{i}/events"]] == [
            (round(e["t"] * 1e9), e["detail"], e["phase"]) for e in info["events"]]
        assert len(events) == len(info["events"]) > 1
    logs = [m for _, m in msgs["/log"]]
    assert sum(m["message"].startswith("summary: ok") for m in logs) == len(logged)
    assert {m["name"] for m in logs} == {f"agent_{i}" for i in logged}


def test_mcap_truth_on_the_mission_frame_and_one_timeline(
    synthetic: tuple[Path, dict[int, dict]],
) -> None:
    d, logged = synthetic
    if not (d / "flight.mcap").exists():
        export(d, "mcap")
    _, msgs = read_mcap(d / "flight.mcap")
    origin = load_mission(d / "mission.toml").mission.origin
    all_times: list[int] = []
    for i in logged:
        ref = read_truth_log(d / f"truth_{i}.jsonl", i, origin)
        assert ref is not None
        got = msgs[f"/agent_{i}/truth/position"]
        assert len(got) == len(ref.t)
        np.testing.assert_allclose([[m["x"], m["y"], m["z"]] for _, m in got], ref.pos,
                                   atol=1e-9)
        np.testing.assert_allclose([ns / 1e9 for ns, _ in got], ref.t, atol=1e-6)
        est = [[m["x"], m["y"], m["z"]] for _, m in msgs[f"/agent_{i}/truth/estimate_position"]]
        np.testing.assert_allclose(est, ref.est_pos, atol=1e-9)
        st = [m for _, m in msgs[f"/agent_{i}/truth/status"]]
        assert st[0] == {"timestamp": st[0]["timestamp"], "armed": False, "landed": True,
                         "mode": "HOLD"}
        assert st[-1]["mode"] == "OFFBOARD" and st[-1]["armed"] is True
        for topic, series in msgs.items():
            if topic.startswith(f"/agent_{i}/"):
                times = [ns for ns, _ in series]
                assert times == sorted(times), topic
                all_times.append(times[0])
    # one clock: every channel's first message within the synthetic flight's first seconds
    assert (max(all_times) - min(all_times)) / 1e9 < 3.0
    assert min(all_times) == round((T0 - 0.5) * 1e9)  # the truth starts first


# ------------------------------------------------------------------------------- fast: CSV
def test_csv_set_columns_rows_and_values(synthetic: tuple[Path, dict[int, dict]]) -> None:
    d, logged = synthetic
    out = d / "plotjuggler"
    res = export(d, "csv", "--export-out", str(out))
    assert str(out) in res.stdout
    legend = json.loads((out / "legend.json").read_text())
    t0 = legend["time_origin_unix_s"]
    assert t0 == pytest.approx(T0 - 0.5)
    assert legend["phase"][str(Phase.FORMATION.value)] == "FORMATION"
    for i, info in logged.items():
        header, rows = read_csv(out / f"agent_{i}.csv")
        peers = info["peers"]
        assert header == [*AGENT_COLUMNS, *(f"nbr_age_{j}_ms" for j in peers),
                          "nbr_age_max_ms"]
        assert header[0] == "time"
        states = info["states"]
        assert len(rows) == len(states)
        times = [float(r["time"]) for r in rows]
        assert all(b > a for a, b in zip(times, times[1:], strict=False))
        for r, s in zip(rows, states, strict=True):
            assert float(r["time"]) + t0 == pytest.approx(s["t"], abs=2e-6)
            pos = [num(r[c]) for c in ("x", "y", "z")]
            assert pos == ([None] * 3 if s["pos"] is None else [float(v) for v in s["pos"]])
            vel = [num(r[c]) for c in ("vx", "vy", "vz")]
            assert vel == ([None] * 3 if s["vel"] is None else [float(v) for v in s["vel"]])
            u = [num(r[c]) for c in ("setpoint_ax", "setpoint_ay", "setpoint_az")]
            assert u == ([None] * 3 if s["u"] is None else [float(v) for v in s["u"]])
            assert legend["phase"][r["phase"]] == s["phase"]
            assert {j: num(r[f"nbr_age_{j}_ms"]) for j in peers} == s["ages"]
            for c in header[1:]:  # every column numeric or empty (PlotJuggler plots them)
                assert r[c] == "" or math.isfinite(float(r[c])), c
        assert legend["override"][rows[-2]["override"]] == "hold"
        theader, trows = read_csv(out / f"truth_{i}.csv")
        assert theader == list(TRUTH_COLUMNS)
        ref = read_truth_log(d / f"truth_{i}.jsonl", i,
                             load_mission(d / "mission.toml").mission.origin)
        assert ref is not None and len(trows) == len(ref.t)
        np.testing.assert_allclose([[float(r[c]) for c in ("x", "y", "z")] for r in trows],
                                   ref.pos, atol=1e-9)
        np.testing.assert_allclose([float(r["time"]) + t0 for r in trows], ref.t, atol=2e-6)
        assert [legend["mode"][r["mode"]] for r in (trows[0], trows[-1])] == ["HOLD", "OFFBOARD"]
        assert (trows[0]["armed"], trows[0]["landed"]) == ("0", "1")
    eheader, erows = read_csv(out / "events.csv")
    assert eheader == ["time", "agent", "phase", "event", "detail"]
    assert len(erows) == sum(len(info["events"]) for info in logged.values())
    etimes = [float(r["time"]) for r in erows]
    assert etimes == sorted(etimes)


def test_truncated_line_and_no_mission(tmp_path: Path) -> None:
    """A killed companion's cut last line is skipped; without the mission file the truth
    (whose frame needs the origin) is left out with a note, the rest is exported."""
    logged = write_run(tmp_path, steps=40)
    with open(tmp_path / "agent_1.jsonl", "a") as fh:
        fh.write('{"t": 1797000099.0, "type": "state", "pos": [1, 2')
    (tmp_path / "mission.toml").unlink()
    res = export(tmp_path, "csv")
    assert "note:" in res.stdout and "--mission" in res.stdout
    out = tmp_path / "csv"
    assert not list(out.glob("truth_*.csv"))
    _, rows = read_csv(out / "agent_1.csv")
    assert len(rows) == len(logged[1]["states"])
    res = export(tmp_path, "mcap", "--mission", str(PAPER))
    summary, msgs = read_mcap(tmp_path / "flight.mcap")
    assert len(msgs["/agent_1/truth/position"]) > 0
    assert len(msgs["/agent_1/phase"]) == len(logged[1]["states"])


# ------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--export", "bag"], "--export bag: unknown format"),
        (["--export-out", "x.mcap"], "--export-out x.mcap: needs --export"),
        (["--export", "mcap"], "no flight log (agent_<id>.jsonl)"),
    ],
)
def test_bad_input_one_line_exit_2(tmp_path: Path, args: list[str], needle: str) -> None:
    res = run_cli("sim-bridge", "report", str(tmp_path), *args)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], res.stderr
    if "no flight log" in needle:
        assert str(tmp_path) in lines[0]


def test_not_a_directory_and_csv_onto_a_file(tmp_path: Path) -> None:
    res = run_cli("sim-bridge", "report", str(tmp_path / "nope"), "--export", "csv")
    assert res.returncode == 2 and "not a directory" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    write_run(tmp_path, steps=20, truth=False)
    (tmp_path / "file.txt").write_text("x")
    res = run_cli("sim-bridge", "report", str(tmp_path), "--export", "csv", "--export-out",
                  str(tmp_path / "file.txt"))
    assert res.returncode == 2 and "is not a folder" in res.stderr
    assert "Traceback" not in res.stderr


# ------------------------------------------------------------------------------- slow: a flight
@pytest.mark.slow
def test_export_of_a_real_flight(tmp_path: Path) -> None:
    """Fly the paper mission (emulator instances 20-23, Zenoh 19500+), export both formats and
    check them against the run's own logs."""
    run = tmp_path / "run"
    res = run_cli("sim-bridge", "fly", str(PAPER), "--out", str(run), "--instance-base", "20",
                  "--zenoh-base-port", "19500", "--no-progress", "--no-plots", timeout=400)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    export(run, "mcap")
    summary, msgs = read_mcap(run / "flight.mcap")
    origin = load_mission(run / "mission.toml").mission.origin
    ids = [1, 2, 3, 4]
    firsts = []
    for i in ids:
        lines = read_log(run / f"agent_{i}.jsonl")
        states = [r for r in lines if r["type"] == "state"]
        with_pos = [r for r in states if r["pos"] is not None]
        assert len(msgs[f"/agent_{i}/phase"]) == len(states) > 500
        assert len(msgs[f"/agent_{i}/position"]) == len(with_pos)
        assert len(msgs[f"/agent_{i}/setpoint"]) == sum(r["u"] is not None for r in states)
        assert len(msgs[f"/agent_{i}/events"]) == sum(r["type"] == "event" for r in lines)
        for (ns, m), r in zip(msgs[f"/agent_{i}/position"], with_pos, strict=True):
            assert ns == round(r["t"] * 1e9) and [m["x"], m["y"], m["z"]] == r["pos"]
        phases = [m["phase"] for _, m in msgs[f"/agent_{i}/phase"]]
        assert "FORMATION" in phases and phases[-1] == "LANDED"
        for topic, series in msgs.items():
            if topic.startswith(f"/agent_{i}/"):
                times = [ns for ns, _ in series]
                assert times == sorted(times), topic
        firsts.append(msgs[f"/agent_{i}/phase"][0][0])
        # one timeline and one frame: the true position at the companion's state times is
        # where the companion's (ideal, no estimate error) position says it was
        truth = read_truth_log(run / f"truth_{i}.jsonl", i, origin)
        assert truth is not None
        tp = np.array([[m["x"], m["y"], m["z"]] for _, m in msgs[f"/agent_{i}/truth/position"]])
        tt = np.array([ns / 1e9 for ns, _ in msgs[f"/agent_{i}/truth/position"]])
        np.testing.assert_allclose(tp, truth.pos, atol=1e-9)
        est = np.array([r["pos"] for r in with_pos])
        te = np.array([r["t"] for r in with_pos])
        at = np.stack([np.interp(te, tt, tp[:, k]) for k in range(3)], axis=-1)
        assert np.max(np.linalg.norm(at - est, axis=1)) < 0.3
    assert (max(firsts) - min(firsts)) / 1e9 < 5.0
    export(run, "csv")
    legend = json.loads((run / "csv" / "legend.json").read_text())
    for i in ids:
        header, rows = read_csv(run / "csv" / f"agent_{i}.csv")
        assert header[0] == "time" and "nbr_age_max_ms" in header
        states = [r for r in read_log(run / f"agent_{i}.jsonl") if r["type"] == "state"]
        assert len(rows) == len(states)
        times = [float(r["time"]) for r in rows]
        assert all(b > a for a, b in zip(times, times[1:], strict=False))
        for r, s in zip(rows, states, strict=True):
            assert num(r["z"]) == (None if s["pos"] is None else s["pos"][2])
            assert legend["phase"][r["phase"]] == s["phase"]
        _, trows = read_csv(run / "csv" / f"truth_{i}.csv")
        assert len(trows) == sum(1 for line in open(run / f"truth_{i}.jsonl")) - 1
