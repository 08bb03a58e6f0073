"""Operator commands cannot be replayed: freshness window + nonce (issue 11.1, command part).

Unit checks of :class:`companion.mesh.messages.CommandGate`, then real Zenoh sessions on
loopback (multicast scouting off): a command captured off the wire by a foreign session and
put again later is ignored, a stale or pre-dated one is ignored, a version-1 command is
refused, a fresh one acts. Zenoh ports used here: 19050-19059.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
import zenoh

from companion.config import load_mission
from companion.mesh import Mesh, mesh_config_for, send_operator_command
from companion.mesh.messages import (
    Command,
    CommandGate,
    CommandKind,
    CommandVerdict,
    encode_command,
    new_nonce,
)

MISSION = """
[mission]
name = "cmd-fresh"

[transport]
prefix = "ffault"
base_port = {base_port}
command_window_ms = {window_ms}
endpoints = ["tcp/127.0.0.1:{tap_port}"]

[[agents]]
id = 1
start = [0.0, 0.0, 5.0]
[[agents]]
id = 2
start = [2.0, 0.0, 5.0]
[[agents]]
id = 3
start = [1.0, 1.732, 5.0]

[formation.shape]
"1" = [0.0, 0.0, 0.0]
"2" = [2.0, 0.0, 0.0]
"3" = [1.0, 1.732, 0.0]
"""

S = 1_000_000_000  # ns per s


def _cmd(t_ns: int, nonce: int | None = None, kind: CommandKind = CommandKind.LAND) -> Command:
    return Command(kind, sender=0, target=0, seq=1, t_ns=t_ns,
                   nonce=new_nonce() if nonce is None else nonce)


# ---- the gate (pure) ----------------------------------------------------------------------


def test_gate_accepts_a_fresh_command_once_and_refuses_stale_future_and_replays():
    g = CommandGate(window_ns=2 * S)
    now = 1_000 * S
    c = _cmd(now - S // 2)
    assert g.check(c, now) == CommandVerdict.ACCEPT
    assert g.check(c, now + S // 10) == CommandVerdict.DUPLICATE  # replay inside the window
    assert g.check(c, now + 3 * S) == CommandVerdict.STALE  # the same replay, later
    assert g.check(_cmd(now - 3 * S), now) == CommandVerdict.STALE
    assert g.check(_cmd(now + 3 * S), now) == CommandVerdict.FUTURE
    # same nonce from another sender is another command
    assert g.check(Command(CommandKind.LAND, sender=5, t_ns=now, nonce=c.nonce), now) == "accept"


def test_gate_memory_is_bounded_under_a_nonce_flood_and_forgets_nothing_replayable():
    g = CommandGate(window_ns=5 * S, max_nonces=1000)
    now = 1_000 * S
    first = _cmd(now)
    assert g.check(first, now) == CommandVerdict.ACCEPT
    for k in range(20_000):  # a flood of random nonces, all inside the window
        g.check(_cmd(now + k), now)
        assert len(g) <= 1000
    # the first command's nonce was forgotten, yet its replay is still refused (floor rose)
    assert g.check(first, now) != CommandVerdict.ACCEPT
    # a genuinely new command (newer than the flood) still acts
    assert g.check(_cmd(now + S), now + S) == CommandVerdict.ACCEPT
    # entries leave with the window: later, memory is small again
    g.check(_cmd(now + 20 * S), now + 20 * S)
    assert len(g) == 1


# ---- real Zenoh ---------------------------------------------------------------------------


def _mission(tmp_path: Path, base_port: int, window_ms: int):
    p = tmp_path / "mission.toml"
    p.write_text(MISSION.format(base_port=base_port, window_ms=window_ms,
                                tap_port=base_port + 5))
    return load_mission(p)


def _raw_session(port: int) -> zenoh.Session:
    """A foreign node listening on ``port``: the mission's extra endpoint, so every session of
    the mission (agents, operator) links to it (zenoh >= 1.9 peers do not relay)."""
    conf = {
        "mode": "peer",
        "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))


def _wait(pred, timeout_s: float = 3.0) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


@pytest.fixture
def rig(tmp_path):
    base = 19050
    mission = _mission(tmp_path, base, window_ms=1000)
    cfg = mesh_config_for(mission, 1)
    raw = _raw_session(base + 5)  # a foreign node that reaches the agent (captures and replays)
    captured: list[bytes] = []
    sub = raw.declare_subscriber(cfg.cmd_key, lambda s: captured.append(s.payload.to_bytes()))
    agent = None
    try:
        agent = Mesh(cfg, watch_ids=[2, 3], known_ids=[1, 2, 3])
        time.sleep(0.3)
        yield mission, agent, raw, captured
    finally:
        if agent is not None:
            agent.close()
        sub.undeclare()
        raw.close()


def _drain(agent: Mesh, until, timeout_s: float = 3.0) -> list[str]:
    """Poll the agent's commands (counters move on a poll) until ``until(counters)``."""
    got: list[str] = []
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        got += agent.poll_commands()
        if until(agent.counters):
            break
        time.sleep(0.02)
    time.sleep(0.1)  # anything else in flight arrives too
    return got + agent.poll_commands()


def test_fresh_command_acts_and_its_replay_is_ignored(rig):
    mission, agent, raw, captured = rig
    assert send_operator_command(mission, "land", target=1, timeout_s=5.0) == {1}
    got = _drain(agent, lambda c: c["commands_received"] + c["commands_duplicate"] == 3)
    assert got == ["land"]  # the fresh one acts, once (sent 3 times)
    assert agent.counters["commands_duplicate"] == 2
    assert _wait(lambda: len(captured) >= 1)  # the attacker captured it off the wire
    # replayed at once (inside the window): the nonce was seen
    raw.put(agent.cfg.cmd_key, captured[0])
    assert _drain(agent, lambda c: c["commands_duplicate"] == 3) == []
    # replayed later than the window (1 s): stale
    time.sleep(1.3)
    raw.put(agent.cfg.cmd_key, captured[0])
    assert _drain(agent, lambda c: c["commands_stale"] == 1) == []
    c = agent.counters
    assert (c["commands_received"], c["commands_duplicate"], c["commands_stale"]) == (1, 3, 1)


def test_stale_future_and_version1_commands_are_ignored_and_counted(rig):
    _mission_, agent, raw, _ = rig
    now = time.time_ns()
    key = agent.cfg.cmd_key
    raw.put(key, encode_command(_cmd(now - 3 * S, kind=CommandKind.ABORT)))  # stale forgery
    raw.put(key, encode_command(_cmd(now + 3 * S, kind=CommandKind.ABORT)))  # pre-dated
    v1 = bytes([1, int(CommandKind.ABORT), 0, 0]) + bytes(12) + now.to_bytes(8, "little")
    assert len(v1) == 24
    raw.put(key, v1)  # the old format (no nonce)
    assert _drain(agent, lambda c: c["commands_obsolete"] == 1) == []
    c = agent.counters
    assert (c["commands_stale"], c["commands_future"], c["commands_received"]) == (1, 1, 0)
    # a fresh command from the same node acts
    raw.put(key, encode_command(_cmd(time.time_ns(), kind=CommandKind.ABORT)))
    assert _drain(agent, lambda c: c["commands_received"] == 1) == ["abort"]


def test_ctl_sends_version_2_with_a_random_nonce(rig):
    mission, agent, _raw, captured = rig
    for _ in range(2):
        assert send_operator_command(mission, "abort", target=1, timeout_s=5.0) == {1}
    assert _wait(lambda: len(captured) == 6)
    assert all(len(b) == 32 and b[0] == 2 for b in captured)
    nonces = {b[24:32] for b in captured}
    assert len(nonces) == 2  # one nonce per command, shared by its repeats
    assert _drain(agent, lambda c: c["commands_received"] == 2) == ["abort", "abort"]
