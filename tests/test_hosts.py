"""Multi-host SITL (`sim-bridge fly --hosts K`, :mod:`sitl.hosts`): hosts as network namespaces.

Each flight builds 3 hosts as Linux network namespaces ``fxn<pid>h<k>`` joined by a bridge in a
namespace of its own, runs one real `companion router` per host (connected to each other), and
the agents' real emulators and companions inside their host's namespace (companions in Zenoh
client mode under their host's router). Needs root and iproute2's ``ip`` (skipped otherwise).
Emulator instances 12-15 (their ports are private to the namespaces; Zenoh 7447 likewise).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from companion.config import load_mission
from companion.mesh.mesh import mesh_config_for
from sitl.hosts import (
    HostNet,
    host_mission_text,
    list_namespaces,
    remove_stale_namespaces,
    split_agents,
)
from tests.conftest import REPO_ROOT, run_cli

PAPER = REPO_ROOT / "configs" / "paper_tetrahedron.toml"
needs_root = pytest.mark.skipif(
    os.geteuid() != 0 or shutil.which("ip") is None,
    reason="network namespaces need root and iproute2's ip",
)


def test_agents_split_in_contiguous_blocks() -> None:
    assert split_agents([1, 2, 3, 4], 3) == {1: 1, 2: 1, 3: 2, 4: 3}
    hosts = split_agents(list(range(1, 11)), 3)
    assert [list(hosts.values()).count(h) for h in (1, 2, 3)] == [4, 3, 3]


def test_host_mission_is_the_mission_in_client_mode(tmp_path: Path) -> None:
    mission = load_mission(PAPER)
    p = tmp_path / "host.toml"
    p.write_text(host_mission_text(PAPER.read_text(), mission, ["tcp/10.77.0.2:7447"]))
    host = load_mission(p)
    same = host.model_dump(exclude={"transport", "path"})
    assert same == mission.model_dump(exclude={"transport", "path"})
    cfg = mesh_config_for(host, 3)
    assert (cfg.mode, cfg.connect, cfg.listen) == ("client", ["tcp/10.77.0.2:7447"], [])
    assert cfg.stale_after_ms == mission.transport.stale_after_ms


def test_secure_mesh_with_hosts_is_refused(tmp_path: Path) -> None:
    res = run_cli("sim-bridge", "fly", str(PAPER), "--hosts", "3", "--secure",
                  "--out", str(tmp_path / "run"), timeout=60)  # fmt: skip
    assert res.returncode == 2
    assert "secure mesh (TLS) is refused with routers" in res.stderr
    assert "Traceback" not in res.stderr
    res = run_cli("sim-bridge", "fly", str(PAPER), "--kill-router-at", "2", "1", timeout=60)
    assert res.returncode == 2 and "needs --hosts" in res.stderr
    res = run_cli("sim-bridge", "fly", str(PAPER), "--hosts", "5", timeout=60)
    assert res.returncode == 2 and "--hosts 5: use 2..4" in res.stderr


@needs_root
def test_namespaces_built_joined_and_removed() -> None:
    net = HostNet(3, tag=f"fxn{os.getpid()}t")
    try:
        net.create()
        assert {net.ns(h) for h in (1, 2, 3)} <= set(list_namespaces())
        # host 1 reaches host 3 over the bridge, and nothing else: only lo and its veth
        probe = ("import socket; s = socket.create_connection(('10.77.0.3', 7447), 2)")
        server = subprocess.Popen(
            ["ip", "netns", "exec", net.ns(3), "python3", "-c",
             "import socket; s = socket.create_server(('10.77.0.3', 7447)); "
             "s.settimeout(10); s.accept()"])  # fmt: skip
        try:
            res = subprocess.run(["ip", "netns", "exec", net.ns(1), "python3", "-c",
                                  f"import time\nfor _ in range(50):\n try:\n  {probe}; break\n"
                                  " except OSError: time.sleep(0.1)\nelse: raise SystemExit(1)"],
                                 timeout=20)  # fmt: skip
            assert res.returncode == 0
        finally:
            server.kill()
            server.wait(timeout=5)
        links = subprocess.run(["ip", "-n", net.ns(1), "-o", "link"], capture_output=True,
                               text=True, timeout=10).stdout  # fmt: skip
        assert len(links.strip().splitlines()) == 2
    finally:
        assert net.remove()
    assert not [n for n in list_namespaces() if n.startswith(net.tag)]


@needs_root
def test_leftovers_of_a_killed_run_are_removed() -> None:
    dead = 4194000  # above the default pid_max: no such process
    assert not Path(f"/proc/{dead}").exists()
    name = f"fxn{dead}h1"
    subprocess.run(["ip", "netns", "add", name], check=True, timeout=10)
    removed = remove_stale_namespaces(echo=lambda _s: None)
    assert name in removed and name not in list_namespaces()


def _fly(tmp_path: Path, *extra: str) -> tuple[subprocess.CompletedProcess[str], dict, Path]:
    out = tmp_path / "run"
    res = run_cli("sim-bridge", "fly", str(PAPER), "--hosts", "3", "--instance-base", "12",
                  "--out", str(out), "--no-progress", "--no-plots", *extra,
                  timeout=400)  # fmt: skip
    report = json.loads((out / "report.json").read_text())
    return res, report, out


def _assert_nothing_left(out: Path, report: dict) -> None:
    pids = json.loads((out / "pids.json").read_text())
    tag = f"fxn{pids['launcher_pid']}"
    assert report["namespaces_removed"] is True
    assert not [n for n in list_namespaces() if n.startswith(tag)]
    every = [p["pid"] for p in pids["processes"]] + [r["pid"] for r in report["routers"].values()]
    assert len(every) == 4 + 4 + 3
    assert not [p for p in every if Path(f"/proc/{p}").exists()]


@needs_root
@pytest.mark.slow
def test_paper_mission_flies_across_three_hosts(tmp_path: Path) -> None:
    res, report, out = _fly(tmp_path)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    assert report["success"] is True and report["collision"] is False
    assert report["hosts"] == {"1": 1, "2": 1, "3": 2, "4": 3}
    # every agent's companion ran in its host's namespace, on its host's mission (client mode)
    pids = json.loads((out / "pids.json").read_text())
    for p in pids["processes"]:
        host = report["hosts"][str(p["agent"])]
        assert p["cmd"][:4] == ["ip", "netns", "exec", report["host_namespaces"][str(host)]]
        if p["role"] == "companion":
            assert p["cmd"][p["cmd"].index("run") + 1].endswith(f"mission_host{host}.toml")
    # both kinds of neighbour were heard in formation, fresher than the stale threshold
    assert report["neighbour_age_samples_within_host"] > 0
    assert report["neighbour_age_samples_across_routers"] > 0
    assert 0 < report["neighbour_age_ms_within_host_p50"] < 250
    assert 0 < report["neighbour_age_ms_across_routers_p50"] < 250
    assert all(r["exit_code"] == 0 and not r["killed"] for r in report["routers"].values())
    assert "neighbour age within a host" in res.stdout
    _assert_nothing_left(out, report)


@needs_root
@pytest.mark.slow
def test_router_killed_mid_flight_everyone_lands_without_collision(tmp_path: Path) -> None:
    res, report, out = _fly(tmp_path, "--kill-router-at", "2", "1")
    kill = report["router_kill"]
    why = (f"{res.stdout[-1500:]}\nload {os.getloadavg()}; last phases "
           f"{ {a: v['last_phase'] for a, v in report['per_agent'].items()} }")
    assert kill["killed"] is True, why
    assert report["routers"]["1"]["exit_code"] == -9
    lost = kill["lost_detected"]
    # the agents of host 1 lost every other agent (their only router is gone)...
    assert lost["1"] == [2, 3, 4] and lost["2"] == [1, 3, 4]
    # ...the others lost the agents of host 1, and still heard each other across routers 2-3
    assert 1 in lost["3"] and 2 in lost["3"] and 4 not in lost["3"]
    assert 1 in lost["4"] and 2 in lost["4"] and 3 not in lost["4"]
    assert report["collision"] is False and report["min_margin_m"] > 0, why
    assert report["margin_source"] == "truth"
    assert report["landed_disarmed"] is True, why
    assert all(a["last_phase"] == "LANDED" for a in report["per_agent"].values()), why
    assert res.returncode == 1 and report["success"] is False  # the mission was not completed
    _assert_nothing_left(out, report)


def test_one_swarm_process_per_host(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import sitl.launcher as launcher

    mission = load_mission(REPO_ROOT / "configs" / "pyramid10.toml")
    host_of = split_agents([int(a.id) for a in mission.agents], 3)
    opts = launcher.FlyOptions(mission_path=PAPER, instance_base=12, vehicles_in_one_process=True,
                               netns={a: f"fxnX{h}" for a, h in host_of.items()})  # fmt: skip
    run = launcher.Launcher(mission, opts, tmp_path)
    started: list[tuple[str, list[str], str]] = []
    monkeypatch.setattr(run, "_start", lambda role, agent, cmd, out, err: started.append(
        (role, cmd, out)) or type("C", (), {"pid": 0})())
    monkeypatch.setattr(launcher, "boost_priority", lambda pid, nice: None)
    run.start_vehicles()
    assert [(role, out) for role, _, out in started] == [
        ("swarm", "vehicles_1.log"), ("swarm", "vehicles_2.log"), ("swarm", "vehicles_3.log")]
    for (_, cmd, _), ns, base, agents in zip(
            started, ("fxnX1", "fxnX2", "fxnX3"), (12, 16, 19), ([1, 2, 3, 4], [5, 6, 7],
                                                                [8, 9, 10]), strict=True):
        assert cmd[:4] == ["ip", "netns", "exec", ns]
        assert cmd[cmd.index("--instance-base") + 1] == str(base)
        assert cmd[cmd.index("--count") + 1] == str(len(agents))
        truth = cmd[cmd.index("--truth-log") + 1].split(";")
        assert [Path(t).name for t in truth] == [f"truth_{a}.jsonl" for a in agents]
        assert len(cmd[cmd.index("--homes") + 1].split(";")) == len(agents)


def test_one_host_keeps_one_swarm_process(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import sitl.launcher as launcher

    mission = load_mission(REPO_ROOT / "configs" / "pyramid10.toml")
    opts = launcher.FlyOptions(mission_path=PAPER, instance_base=3, vehicles_in_one_process=True)
    run = launcher.Launcher(mission, opts, tmp_path)
    started: list[tuple[list[str], str]] = []
    monkeypatch.setattr(run, "_start", lambda role, agent, cmd, out, err: started.append(
        (cmd, out)) or type("C", (), {"pid": 0})())
    monkeypatch.setattr(launcher, "boost_priority", lambda pid, nice: None)
    run.start_vehicles()
    assert len(started) == 1
    cmd, out = started[0]
    assert out == "vehicles.log" and cmd[1:3] == ["-m", "sim_bridge"]
    assert cmd[cmd.index("--instance-base") + 1] == "3" and cmd[cmd.index("--count") + 1] == "10"
