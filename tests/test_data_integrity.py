"""Data integrity: report.json strict and atomic, flight logs fsynced, own-state publish and
disarm failures counted and logged (issue 11)."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

from cliutil.jsonio import json_safe, write_json_atomic
from companion.flightlog import FlightLog, read_log
from companion.status import Phase
from companion.step import LogEvent


def _strict_load(text: str):
    def refuse(name: str):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


def test_report_json_is_strict_json_with_non_finite_values_as_null(tmp_path):
    report = {"a": math.nan, "b": [1.0, math.inf, -math.inf], "c": np.float64(np.nan),
              "d": np.array([1.5, np.nan]), "e": (np.int64(3), True, None, "x"), 7: 2.5}
    path = write_json_atomic(tmp_path / "report.json", report)
    data = _strict_load(path.read_text(encoding="utf-8"))
    assert data == {"a": None, "b": [1.0, None, None], "c": None, "d": [1.5, None],
                    "e": [3, True, None, "x"], "7": 2.5}
    assert json_safe({"k": [math.nan]}) == {"k": [None]}


def test_report_json_replaces_the_old_file_whole_and_leaves_no_temp_file(tmp_path):
    path = tmp_path / "report.json"
    path.write_text('{"old": true}\n', encoding="utf-8")
    inode_before = os.stat(path).st_ino
    write_json_atomic(path, {"new": list(range(1000))})
    assert _strict_load(path.read_text()) == {"new": list(range(1000))}
    assert os.stat(path).st_ino != inode_before  # a new file renamed over, not rewritten
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.json"]


def test_a_failed_report_write_keeps_the_old_report_and_leaves_no_temp_file(tmp_path):
    path = tmp_path / "report.json"
    path.write_text('{"old": true}\n', encoding="utf-8")

    class Unserialisable:
        pass

    with pytest.raises(TypeError):
        write_json_atomic(path, {"x": Unserialisable()})
    assert _strict_load(path.read_text()) == {"old": True}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.json"]


def test_sitl_write_report_is_strict(tmp_path):
    from sitl.report import write_report

    path = write_report(tmp_path, {"metrics": {"min_margin_m": math.nan, "t": [math.inf]}})
    assert _strict_load(path.read_text()) == {"metrics": {"min_margin_m": None, "t": [None]}}


def test_flight_log_events_and_close_are_fsynced(tmp_path, monkeypatch):
    synced: list[int] = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd))[1])
    log = FlightLog(tmp_path, 3)
    log.state(phase="FORMATION", pos=[0, 0, 1], vel=[0, 0, 0], u=None, min_margin_m=None,
              nbr_age_ms={}, period_ms=20.0, compute_ms=1.0)
    assert synced == []  # state lines are flushed, not fsynced (the loop cost stays flat)
    log.event("phase", "INIT -> CONNECT", "CONNECT")
    assert len(synced) == 1
    log.close()
    assert len(synced) == 2
    assert [r["type"] for r in read_log(tmp_path / "agent_3.jsonl")] == ["state", "event"]


# ---------------------------------------------------------------- the agent's act stage


@pytest.fixture
def rig(tmp_path):
    from companion.config import load_mission
    from tests.test_agent_step import PAPER, Rig

    m = load_mission(PAPER)
    m.phases = m.phases.model_copy(update={"start_settle_s": 0.0})  # READY on arrival
    return Rig(m, tmp_path)


def test_an_own_state_that_the_mesh_cannot_hand_on_is_counted_and_logged(rig):
    rig.fly_to(Phase.FORMATION)
    rig.mesh.publish = lambda state: False  # a Zenoh put error (Mesh.publish returns False)
    for _ in range(3):
        rig.step()
    errors = rig.events(LogEvent.PUBLISH_ERROR)
    assert len(errors) == 1 and "not published" in errors[0]["detail"]
    assert rig.agent._publish_errors >= 3


def test_an_unencodable_own_state_is_counted_and_logged(rig):
    rig.fly_to(Phase.FORMATION)

    def refuse(state):
        raise ValueError("state is not finite")

    rig.mesh.publish = refuse
    rig.step()
    errors = rig.events(LogEvent.PUBLISH_ERROR)
    assert [e["detail"] for e in errors] == [
        "own state not published (ValueError: state is not finite); 1 so far"]


def test_a_failed_disarm_is_counted_and_logged(rig):
    import asyncio

    async def broken_disarm() -> None:
        raise RuntimeError("COMMAND_DENIED")

    rig.link.disarm = broken_disarm
    asyncio.run(rig.agent._disarm())
    assert rig.agent._disarm_errors == 1
    assert [e["detail"] for e in rig.events(LogEvent.DISARM_FAILED)] == [
        "RuntimeError: COMMAND_DENIED"]
