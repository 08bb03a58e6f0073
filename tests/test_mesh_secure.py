"""The authenticated, authorised mesh: mutual TLS with the fleet CA and access control.

Real Zenoh sessions on loopback (ports 19000-19019, multicast scouting off), built from a mission
with ``[transport] security = "tls"`` and the key material of ``companion keys``:
certified agents exchange state; a node without a certificate or with one from another CA
cannot connect; agent 3's identity cannot publish agent 2's state or liveliness, nor a command
(dropped by the *receiving* session, whatever the sender's configuration); the operator can.
"""

from __future__ import annotations

import json
import os
import stat
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from companion.config import load_mission
from companion.mesh.mesh import Mesh, mesh_config_for
from companion.mesh.messages import AgentState, encode_state
from companion.mesh.security import generate_fleet_keys, identity_in, tls_link_config
from companion.status import Health, Phase
from tests.conftest import REPO_ROOT, run_cli

BASE_PORT = 19000  # agents 1..4 listen on 19000..19003
ATTACKER_PORT = 19010


def _secure_mission(folder: Path, extra: str = "") -> Path:
    text = (REPO_ROOT / "configs" / "paper_tetrahedron.toml").read_text()
    assert "[transport]\n" in text
    text = text.replace(
        "[transport]\n",
        f'[transport]\nsecurity = "tls"\nkeys_dir = "keys"\n{extra}',
    ).replace("base_port = 7447", f"base_port = {BASE_PORT}")
    path = folder / "secure.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> tuple[object, Path, Path]:
    """(mission, its keys dir, the keys of another fleet's CA)."""
    d = tmp_path_factory.mktemp("fleet")
    path = _secure_mission(d)
    mission = load_mission(path)
    generate_fleet_keys(d / "keys", [1, 2, 3, 4])
    generate_fleet_keys(d / "other", [1, 2, 3, 4])
    return mission, d / "keys", d / "other"


def _raw_session(
    identity_dir: Path | None, name: str, connect: list[str], listen: list[str] | None = None
) -> zenoh.Session:
    """A hand-configured session (no access control of its own: an attacker's)."""
    link: dict = {}
    if identity_dir is not None:
        link["tls"] = tls_link_config(identity_in(identity_dir, name))
    conf = {
        "mode": "peer",
        "listen": {"endpoints": listen or []},
        "connect": {"endpoints": connect},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": link},
    }
    return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))


def _until(cond: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def _state(aid: int, seq: int, pos: tuple[float, float, float]) -> bytes:
    return encode_state(
        AgentState(aid, seq, time.time_ns(), pos, (0.0, 0.0, 0.0), Phase.FORMATION, Health.NONE)
    )


class Victim:
    """Agent 1's session exactly as the companion configures it (mTLS + access control), with
    raw subscribers that record every sample Zenoh delivers on agent 2/3 state, alive, cmd."""

    def __init__(self, mission: object) -> None:
        cfg = mesh_config_for(mission, 1, watch_ids=[])
        self.cfg = cfg
        self.session = zenoh.open(cfg.zenoh_config())
        self.got: list[str] = []
        self.alive: list[str] = []
        b = cfg.base_key
        self._subs = [
            self.session.declare_subscriber(k, lambda s: self.got.append(str(s.key_expr)))
            for k in (cfg.state_key(2), cfg.state_key(3), cfg.slow_state_key(2),
                      cfg.slow_state_key(3), cfg.cmd_key)
        ]
        self._subs.append(
            self.session.liveliness().declare_subscriber(
                f"{b}/alive/*", lambda s: self.alive.append(str(s.key_expr))
            )
        )

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


def test_mesh_config_of_a_secure_mission_uses_tls_locators_and_the_agent_identity(fleet) -> None:
    mission, keys, _ = fleet
    cfg = mesh_config_for(mission, 2)
    assert cfg.listen == [f"tls/127.0.0.1:{BASE_PORT + 1}"]
    assert cfg.connect == [f"tls/127.0.0.1:{BASE_PORT + i}" for i in (0, 2, 3)]
    assert cfg.tls is not None and cfg.tls.certificate == keys / "agent-2.pem"
    op = mesh_config_for(mission, None)
    assert op.tls is not None and op.tls.certificate == keys / "operator.pem" and not op.listen


def test_certified_agents_exchange_state_and_liveliness(fleet) -> None:
    mission, _, _ = fleet
    with Mesh(mesh_config_for(mission, 1, watch_ids=[2]), [2]) as m1, \
            Mesh(mesh_config_for(mission, 2, watch_ids=[1]), [1]) as m2:  # fmt: skip
        assert m1.wait_for_peers([2], 10.0) == {2}
        assert m2.wait_for_peers([1], 10.0) == {1}

        def both() -> bool:
            m1.publish(m1.next_state((1.0, 0.0, 0.0), (0, 0, 0), Phase.FORMATION, Health.NONE))
            m2.publish(m2.next_state((0.0, 2.0, 0.0), (0, 0, 0), Phase.FORMATION, Health.NONE))
            return m1.table()[2].state is not None and m2.table()[1].state is not None

        assert _until(both, 10.0)
        assert tuple(m1.table()[2].state.pos_enu_m) == (0.0, 2.0, 0.0)
        assert tuple(m2.table()[1].state.pos_enu_m) == (1.0, 0.0, 0.0)
        assert m1.alive() == {2}
        m2.close()  # agent 2 leaves: its token's removal passes the access control too
        assert _until(lambda: m1.alive() == set(), 5.0)
        assert (2, False) in [(a, up) for a, up, _ in m1.poll_liveliness_events()]


def test_certified_agents_exchange_far_rate_state(fleet) -> None:
    mission, _, _ = fleet
    assert mission.transport.far_rate_hz == 5.0
    cfg1 = mesh_config_for(mission, 1, watch_ids=[2])
    assert cfg1.far_rate_hz == 5.0
    with Mesh(cfg1, [2], full_rate_ids=[]) as m1, \
            Mesh(mesh_config_for(mission, 2, watch_ids=[1]), [1]) as m2:  # fmt: skip
        assert m1.wait_for_peers([2], 10.0) == {2} and m1.full_rate_ids == frozenset()

        def heard() -> bool:
            m2.publish(m2.next_state((0.0, 2.0, 0.0), (0, 0, 0), Phase.FORMATION, Health.NONE))
            time.sleep(0.02)
            return m1.counters["received_slow"] >= 3

        assert _until(heard, 10.0)
        v = m1.table()[2]
        assert v.slow and tuple(v.state.pos_enu_m) == (0.0, 2.0, 0.0)
        assert m1.counters["received_full"] == 0


@pytest.mark.parametrize("who", ["no certificate", "another CA", "plain tcp"])
def test_a_node_outside_the_fleet_cannot_connect(fleet, who: str) -> None:
    mission, _, other = fleet
    victim = Victim(mission)
    ep = f"tls/127.0.0.1:{BASE_PORT}"
    if who == "no certificate":
        att = _raw_session(None, "", [ep])
    elif who == "another CA":
        att = _raw_session(other, "agent-3", [ep])
    else:
        att = _raw_session(None, "", [f"tcp/127.0.0.1:{BASE_PORT}"])
    try:
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            att.put(victim.cfg.state_key(3), _state(3, 1, (0.3, 0.0, 0.0)))
            time.sleep(0.05)
        assert list(victim.session.info.peers_zid()) == []
        assert list(att.info.peers_zid()) == []
        assert victim.got == []
    finally:
        att.close()
        victim.close()


def test_agent_3_cannot_publish_agent_2_state_or_alive_nor_cmd(fleet) -> None:
    mission, keys, _ = fleet
    victim = Victim(mission)
    # agent 3's genuine certificate, but a hand-made config without any access control
    att = _raw_session(keys, "agent-3", [f"tls/127.0.0.1:{BASE_PORT}"],
                       [f"tls/127.0.0.1:{ATTACKER_PORT}"])  # fmt: skip
    tokens = []
    try:
        assert _until(lambda: bool(list(att.info.peers_zid())), 10.0), "agent 3 never connected"
        tokens = [att.liveliness().declare_token(victim.cfg.alive_key(k)) for k in (3, 2)]
        for k in range(20):
            att.put(victim.cfg.state_key(2), _state(2, k + 1, (0.3, 0.0, 0.0)))
            att.put(victim.cfg.cmd_key, b"\x00" * 24)
            att.put(victim.cfg.state_key(3), _state(3, k + 1, (5.0, 0.0, 0.0)))
            att.put(victim.cfg.slow_state_key(2), _state(2, k + 1, (0.3, 0.0, 0.0)))
            att.put(victim.cfg.slow_state_key(3), _state(3, k + 1, (5.0, 0.0, 0.0)))
            time.sleep(0.02)
        # the link works: agent 3's own state and token arrive ...
        assert _until(lambda: victim.got.count(victim.cfg.state_key(3)) >= 15, 5.0), victim.got
        assert _until(lambda: victim.got.count(victim.cfg.slow_state_key(3)) >= 15, 5.0)
        assert _until(lambda: victim.cfg.alive_key(3) in victim.alive, 5.0)
        time.sleep(0.3)
        # ... but nothing it says on agent 2's keys (full or far rate) or on cmd is delivered
        assert set(victim.got) == {victim.cfg.state_key(3), victim.cfg.slow_state_key(3)}
        assert set(victim.alive) == {victim.cfg.alive_key(3)}
    finally:
        for t in tokens:
            t.undeclare()
        att.close()
        victim.close()


def test_operator_can_command_and_cannot_pose_as_an_agent(fleet) -> None:
    mission, _, _ = fleet
    with Mesh(mesh_config_for(mission, 1, watch_ids=[]), [2], known_ids=[1, 2]) as m1, \
            Mesh(mesh_config_for(mission, None), (), known_ids=[1, 2, 3, 4]) as op:  # fmt: skip
        assert op.wait_for_peers([1], 10.0) == {1}
        op.send_command("land", repeats=3)
        got: list[str] = []
        assert _until(lambda: bool(got.extend(m1.poll_commands()) or got), 5.0)
        assert got == ["land"]
        # the operator identity may not publish agent state
        for k in range(10):
            op._session.put(m1.cfg.state_key(2), _state(2, k + 1, (0.3, 0.0, 0.0)))
            time.sleep(0.02)
        time.sleep(0.3)
        assert m1.table()[2].state is None and m1.counters["accepted"] == 0


def test_companion_keys_cli_files_modes_and_refusal(tmp_path: Path) -> None:
    mission = _secure_mission(tmp_path, extra='operators = ["operator", "gcs-2"]\n')
    r = run_cli("companion", "keys", str(mission), "--out", str(tmp_path / "k"))
    assert r.returncode == 0, r.stderr
    names = {p.name for p in (tmp_path / "k").iterdir()}
    expected = {"ca.pem", "ca.key", "operator.pem", "operator.key", "gcs-2.pem", "gcs-2.key"}
    expected |= {f"agent-{i}.{e}" for i in (1, 2, 3, 4) for e in ("pem", "key")}
    assert names == expected
    for p in (tmp_path / "k").glob("*.key"):
        assert stat.S_IMODE(os.stat(p).st_mode) == 0o600, p
    from cryptography import x509

    cert = x509.load_pem_x509_certificate((tmp_path / "k" / "agent-3.pem").read_bytes())
    assert cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)[0].value == "agent-3"
    before = (tmp_path / "k" / "ca.pem").read_bytes()
    r = run_cli("companion", "keys", str(mission), "--out", str(tmp_path / "k"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "--force" in r.stderr and (tmp_path / "k" / "ca.pem").read_bytes() == before
    r = run_cli("companion", "keys", str(mission), "--out", str(tmp_path / "k"), "--force")
    assert r.returncode == 0 and (tmp_path / "k" / "ca.pem").read_bytes() != before
    # default: the mission's keys_dir next to the mission file
    r = run_cli("companion", "keys", str(mission))
    assert r.returncode == 0 and (tmp_path / "keys" / "agent-1.key").is_file()


def test_missing_or_bad_key_files_are_one_line_errors(tmp_path: Path) -> None:
    mission = _secure_mission(tmp_path)
    r = run_cli("companion", "run", str(mission), "--agent", "1", "--mavlink",
                "udpin://127.0.0.1:14548")  # fmt: skip
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "transport.keys_dir" in r.stderr and "keys/ca.pem not found" in r.stderr
    assert "companion keys" in r.stderr
    generate_fleet_keys(tmp_path / "keys", [1, 2, 3, 4])
    (tmp_path / "keys" / "agent-1.key").write_text("not a key\n")
    r = run_cli("companion", "run", str(mission), "--agent", "1", "--mavlink",
                "udpin://127.0.0.1:14548")  # fmt: skip
    assert r.returncode == 2 and "private key" in r.stderr and "agent-1.key" in r.stderr
    os.replace(tmp_path / "keys" / "agent-2.key", tmp_path / "keys" / "agent-1.key")
    r = run_cli("companion", "run", str(mission), "--agent", "1", "--mavlink",
                "udpin://127.0.0.1:14548")  # fmt: skip
    assert r.returncode == 2 and "does not belong to certificate" in r.stderr, r.stderr
    r = run_cli("companion", "ctl", str(mission), "land", "--identity", "mallory")
    assert r.returncode == 2 and "transport.operators" in r.stderr, r.stderr
    r = run_cli("companion", "ctl", str(mission), "land", "--keys", str(tmp_path / "nowhere"))
    assert r.returncode == 2 and "--keys" in r.stderr and "nowhere/ca.pem" in r.stderr, r.stderr


def test_tls_mission_with_a_tcp_endpoint_is_refused(tmp_path: Path) -> None:
    mission = _secure_mission(tmp_path, extra='endpoints = ["tcp/10.0.0.1:7447"]\n')
    r = run_cli("companion", "check", str(mission))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "transport.endpoints[0]" in r.stderr and "tls/" in r.stderr


@pytest.mark.slow
def test_paper_mission_flies_secure_to_success(tmp_path: Path) -> None:
    """`sim-bridge fly --secure` (emulator instances 8-11, Zenoh 19020-19023): the run's fleet
    keys are made in the run directory and every companion flies on them."""
    out = tmp_path / "run"
    res = run_cli("sim-bridge", "fly", "configs/paper_tetrahedron.toml", "--secure",
                  "--out", str(out), "--instance-base", "8", "--zenoh-base-port", "19020",
                  "--no-progress", "--no-plots", timeout=400)  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["success"] and report["converged"] and report["mesh_security"] == "tls"
    keys = out / "keys"
    for i in (1, 2, 3, 4):
        assert stat.S_IMODE(os.stat(keys / f"agent-{i}.key").st_mode) == 0o600
    comps = [p for p in json.loads((out / "pids.json").read_text())["processes"]
             if p["role"] == "companion"]  # fmt: skip
    assert len(comps) == 4
    for p in comps:
        assert p["cmd"][p["cmd"].index("--keys") + 1] == str(keys.resolve())


def test_fly_on_a_tls_mission_without_its_keys_is_one_line_and_exit_2(tmp_path: Path) -> None:
    mission = _secure_mission(tmp_path)
    res = run_cli("sim-bridge", "fly", str(mission), "--out", str(tmp_path / "run"),
                  "--instance-base", "8", "--no-progress", timeout=60)  # fmt: skip
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "transport.keys_dir" in res.stderr and "companion keys" in res.stderr
    assert not (tmp_path / "run" / "pids.json").exists()


def test_tls_in_client_mode_is_refused(tmp_path: Path) -> None:
    """Through a router every sample would arrive under the router's identity."""
    extra = 'mode = "client"\nendpoints = ["tls/10.0.0.1:7447"]\n'
    mission = _secure_mission(tmp_path, extra=extra)
    text = mission.read_text().replace('mode = "peer"\n', "", 1)
    mission.write_text(text)
    r = run_cli("companion", "check", str(mission))
    assert r.returncode == 2 and "transport.mode" in r.stderr and "peer" in r.stderr, r.stderr
