"""The deployment kit (deploy/, docs/deploy.md) and the README set-up lines.

- the systemd unit template passes ``systemd-analyze verify`` and says what docs/deploy.md says;
- every Zenoh config in deploy/zenoh/ parses with the zenoh library, and the agent configs are
  the sessions the companion itself builds from the matching mission [transport];
- the serial path is flown: a 2-agent mission where agent 1's emulator serves MAVLink on one
  pseudo-terminal and its companion runs ``--mavlink serial:///dev/pts/N:921600`` on another,
  the two joined by a relay (as socat would); agent 2 flies over UDP.
- .ci/run runs the README's lines verbatim.

Ports: emulator instances 38-39, Zenoh 19280-19289.
"""

from __future__ import annotations

import json
import os
import re
import select
import shutil
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path

import pytest
import zenoh

from companion.config import load_mission
from companion.mesh import mesh_config_for
from tests.conftest import REPO_ROOT, run_cli

DEPLOY = REPO_ROOT / "deploy"
UNIT = DEPLOY / "companion@.service"
ZENOH_DIR = DEPLOY / "zenoh"


# ---------------------------------------------------------------- README and CI


def _readme_bash_blocks() -> list[str]:
    text = (REPO_ROOT / "README.md").read_text()
    return [b.strip() for b in re.findall(r"```bash\n(.*?)```", text, flags=re.S)]


def test_ci_runs_the_readme_lines_verbatim() -> None:
    main_line, test_line = _readme_bash_blocks()[:2]
    assert main_line.startswith("python3 -m venv --system-site-packages .venv && ")
    assert ".venv/bin/sim-bridge fly configs/paper_tetrahedron.toml" in main_line
    assert test_line.endswith(".venv/bin/python -m pytest")
    ci = (REPO_ROOT / ".ci" / "run").read_text()
    assert f"'{main_line}'" in ci, "the clean-clone step must run the README main line"
    assert any(line.strip() == test_line for line in ci.splitlines()), "README test command"
    assert "git clone" in ci


# ---------------------------------------------------------------- systemd unit


def _unit_settings() -> dict[str, str]:
    out: dict[str, str] = {}
    for line in UNIT.read_text().splitlines():
        if line and not line.startswith(("#", "[")) and "=" in line:
            k, _, v = line.partition("=")
            out[k.strip()] = v.strip()
    return out


def test_unit_template_settings() -> None:
    s = _unit_settings()
    assert s["EnvironmentFile"] == "/etc/companion/agent-%i.env"
    assert "--agent %i" in s["ExecStart"]
    assert "${MISSION}" in s["ExecStart"] and "${MAVLINK_URL}" in s["ExecStart"]
    assert s["ExecStart"].split()[:2] == ["/opt/volume-formation/.venv/bin/companion", "run"]
    assert s["Restart"] == "no"  # never restarted in flight
    assert s["KillSignal"] == "SIGTERM" and s["KillMode"] == "mixed"
    assert int(s["TimeoutStopSec"]) >= 60  # room for the landing the companion commands
    assert s["StandardOutput"] == s["StandardError"] == "journal"
    env = (DEPLOY / "agent.env.example").read_text()
    keys = {ln.split("=", 1)[0] for ln in env.splitlines() if ln and not ln.startswith("#")}
    assert keys == {"MISSION", "MAVLINK_URL", "LOG_DIR"}
    assert "MAVLINK_URL=serial:///dev/ttyAMA0:921600" in env


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not here")
def test_unit_template_passes_systemd_analyze_verify(tmp_path: Path) -> None:
    """``systemd-analyze verify`` on the template, an instance and the router unit, with the
    install prefix /opt/volume-formation moved to a temporary folder that has the companion
    executable (verify checks that ExecStart exists), as an install to /opt would have it.
    No warning."""
    prefix = tmp_path / "opt" / "volume-formation"
    (prefix / ".venv" / "bin").mkdir(parents=True)
    exe = shutil.which("companion") or sys.executable
    (prefix / ".venv" / "bin" / "companion").symlink_to(exe)
    text = UNIT.read_text().replace("/opt/volume-formation", str(prefix))
    unit = tmp_path / "companion@.service"
    unit.write_text(text)
    router = (DEPLOY / "companion-router.service").read_text()
    (tmp_path / "companion-router.service").write_text(
        router.replace("/opt/volume-formation", str(prefix))
    )
    for name in ("companion@.service", "companion@3.service", "companion-router.service"):
        r = subprocess.run(
            ["systemd-analyze", "verify", f"./{name}"],
            cwd=tmp_path, capture_output=True, text=True, timeout=60,
        )
        if r.returncode != 0 and "Failed to" in r.stderr and "bus" in r.stderr.lower():
            pytest.skip(f"systemd-analyze cannot run in this container: {r.stderr.strip()}")
        assert r.returncode == 0 and r.stderr.strip() == "", (name, r.stderr)
    # and it does catch a broken unit (an unknown key is a warning on stderr)
    unit.write_text(text.replace("TimeoutStopSec=", "TimeoutStopSecs="))
    r = subprocess.run(["systemd-analyze", "verify", "./companion@.service"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=60)
    assert "Unknown key" in r.stderr


# ---------------------------------------------------------------- Zenoh configs


def _get(conf: zenoh.Config, key: str):
    return json.loads(conf.get_json(key))


def test_every_zenoh_config_parses() -> None:
    files = sorted(ZENOH_DIR.glob("*.json5"))
    assert {f.name for f in files} >= {
        "agent-peer-multicast.json5", "agent-client.json5", "router-gs1.json5",
        "router-gs2.json5",
    }
    for f in files:
        conf = zenoh.Config.from_file(str(f))
        assert _get(conf, "mode") in ("peer", "client", "router"), f


def _transport_mission(tmp_path: Path, transport: str) -> object:
    p = tmp_path / "m.toml"
    p.write_text(
        '[mission]\nname = "field"\n\n[transport]\n' + transport + "\n"
        "[[agents]]\nid = 1\nstart = [0.0, 0.0, 5.0]\n"
        "[[agents]]\nid = 2\nstart = [3.0, 0.0, 5.0]\n\n"
        '[formation.shape]\n"1" = [0.0, 0.0, 0.0]\n"2" = [3.0, 0.0, 0.0]\n'
    )
    return load_mission(p)


KEYS = (
    "mode", "listen/endpoints", "connect/endpoints", "scouting/multicast/enabled",
    "scouting/multicast/interface", "scouting/multicast/ttl", "scouting/multicast/autoconnect",
    "scouting/multicast/listen", "scouting/gossip/enabled", "transport/link/tx/lease",
)


@pytest.mark.parametrize(
    ("name", "transport"),
    [
        ("agent-peer-multicast.json5",
         'mode = "peer"\nbase_port = 7447\nmulticast_interface = "wlan0"\nlease_ms = 1000\n'),
        ("agent-client.json5",
         'mode = "client"\nendpoints = ["tcp/192.168.10.1:7447", "tcp/192.168.10.2:7447"]\n'
         "lease_ms = 1000\n"),
    ],
)
def test_agent_config_files_are_the_sessions_the_companion_builds(
    tmp_path: Path, name: str, transport: str
) -> None:
    """The file and the companion's own session (agent 1 of the mission [transport] the file's
    comment gives) agree on every routing setting."""
    mission = _transport_mission(tmp_path, transport)
    built = mesh_config_for(mission, 1).zenoh_config()
    conf = zenoh.Config.from_file(str(ZENOH_DIR / name))
    for key in KEYS:
        assert _get(conf, key) == _get(built, key), (name, key)
    assert transport.splitlines()[0] in (ZENOH_DIR / name).read_text()


def test_router_config_files_start_a_router(tmp_path: Path) -> None:
    """Each ground-station file runs under ``companion router -c`` (its field addresses swapped
    for loopback: the listen endpoint on this test's port, the peer router unreachable)."""
    for i, name in enumerate(("router-gs1.json5", "router-gs2.json5")):
        conf = zenoh.Config.from_file(str(ZENOH_DIR / name))
        assert _get(conf, "mode") == "router"
        assert _get(conf, "scouting/multicast/enabled") is False
        (peer,) = _get(conf, "connect/endpoints")
        assert peer.startswith("tcp/192.168.10.") and peer.endswith(":7447")
        r = run_cli(
            "companion", "router", "-c", str(ZENOH_DIR / name),
            "--listen", f"tcp/127.0.0.1:{19280 + i}", "--connect", f"tcp/127.0.0.1:{19282 + i}",
            "--duration", "0.3", timeout=60,
        )
        assert r.returncode == 0, r.stderr
        assert f"listening on tcp/127.0.0.1:{19280 + i}" in r.stdout
        assert "multicast scouting off" in r.stdout


# ---------------------------------------------------------------- the serial path, flown

SERIAL_MISSION = """
[mission]
name = "serial-pair"
origin = {{ lat = 47.397742, lon = 8.545594, alt = 488.0 }}
rate_hz = 50.0
duration_s = 20.0

[limits]
geofence_min_alt_m = 0.5

[phases]
hold_s = 2.0
start_settle_s = 0.0

[transport]
base_port = {zenoh_port}

[vehicle]
autopilot = "px4"
response = "ideal"

[[agents]]
id = 1
start = [0.0, 0.0, 4.0]
spawn = [0.0, 0.0, 0.0]

[[agents]]
id = 2
start = [4.0, 0.0, 4.0]
spawn = [4.0, 0.0, 0.0]

[formation]
shape = {{ "1" = [0.0, 0.0, 0.0], "2" = [3.0, 0.0, 0.0] }}
edges = "all"
"""


class PtyRelay:
    """Two pseudo-terminal pairs joined master to master by a thread, as ``socat`` would:
    whatever is written on one slave device comes out of the other. The slaves are raw and
    this object keeps them open (a pty master reads EIO while no one holds its slave)."""

    def __init__(self) -> None:
        self._fds: list[int] = []
        self.masters: list[int] = []
        self.paths: list[str] = []
        for _ in range(2):
            m, s = os.openpty()
            tty.setraw(s)
            self._fds += [m, s]
            self.masters.append(m)
            self.paths.append(os.ttyname(s))
        self.bytes = [0, 0]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        a, b = self.masters
        while not self._stop.is_set():
            ready, _, _ = select.select([a, b], [], [], 0.1)
            for fd in ready:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    continue
                other = b if fd == a else a
                self.bytes[0 if fd == a else 1] += len(data)
                try:
                    os.write(other, data)
                except OSError:
                    pass

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        for fd in self._fds:
            try:
                os.close(fd)
            except OSError:
                pass


@pytest.mark.slow
def test_serial_link_flown_through_a_pty_pair(spawn, tmp_path: Path) -> None:
    """Agent 1: ``sim-bridge vehicle --serial serial:///dev/pts/A:921600`` and ``companion run
    --mavlink serial:///dev/pts/B:921600``, the two ptys relayed; agent 2 over UDP. Both
    companions complete the mission (exit 0: took off, formation, hold, landed, disarmed), and
    agent 1's flight log shows it flew the formation."""
    from companion.flightlog import read_log
    from companion.vehicle.frames import enu_to_geodetic

    mission_path = tmp_path / "serial_pair.toml"
    mission_path.write_text(SERIAL_MISSION.format(zenoh_port=19285))
    mission = load_mission(mission_path)
    relay = PtyRelay()
    logs = tmp_path / "logs"
    logs.mkdir()
    try:
        for i, a in enumerate(mission.agents):
            lat, lon, alt = enu_to_geodetic(a.spawn, mission.mission.origin)
            extra = ["--serial", f"serial://{relay.paths[0]}:921600"] if i == 0 else []
            spawn("sim-bridge", "vehicle", "--instance", str(38 + i), "--autopilot", "px4",
                  "--home", f"{lat:.9f},{lon:.9f},{alt:.3f}", "--gcs-port", "0", *extra,
                  stdout=open(logs / f"vehicle_{a.id}.out", "w"),  # noqa: SIM115
                  stderr=subprocess.STDOUT)
        urls = {1: f"serial://{relay.paths[1]}:921600", 2: f"udpin://127.0.0.1:{14540 + 39}"}
        comps = {}
        for a in mission.agents:
            comps[a.id] = spawn(
                "companion", "run", str(mission_path), "--agent", str(a.id),
                "--mavlink", urls[a.id], "--log", str(logs),
                stdout=open(logs / f"companion_{a.id}.out", "w"),  # noqa: SIM115
                stderr=subprocess.STDOUT,
            )
        deadline = time.monotonic() + 150.0
        codes = {aid: p.wait(timeout=max(0.1, deadline - time.monotonic()))
                 for aid, p in comps.items()}
        outs = {aid: (logs / f"companion_{aid}.out").read_text()[-1500:] for aid in comps}
        assert codes == {1: 0, 2: 0}, outs
        assert min(relay.bytes) > 10_000, relay.bytes  # MAVLink really went both ways on serial
        rows = read_log(logs / "agent_1.jsonl")
        seen = {str(r.get("phase")).upper() for r in rows if r.get("type") == "state"}
        seen |= {str(r.get("phase")).upper() for r in rows if r.get("type") == "summary"}
        assert {"FORMATION", "HOLD"} <= seen, sorted(seen)
        # the formation phase really moved agent 1 (1 m of distance error at the start)
        formation = [r for r in rows if r.get("type") == "state" and r.get("phase") == "FORMATION"]
        assert len(formation) > 25, len(formation)  # > 0.5 s at 50 Hz
        (summary,) = [r for r in rows if r.get("type") == "summary"]
        assert summary["ok"] is True and summary["setpoints_sent"] > 100, summary
        vehicle_out = (logs / "vehicle_1.out").read_text()
        assert "serial" in vehicle_out, vehicle_out[-500:]
    finally:
        relay.close()


def test_companion_mavlink_url_forms() -> None:
    """The URLs of docs/deploy.md parse; malformed serial URLs name the accepted form."""
    from companion.vehicle.link import parse_mavlink_url

    assert parse_mavlink_url("serial:///dev/ttyAMA0:921600") == ("serial", "/dev/ttyAMA0", 921600)
    assert parse_mavlink_url("serial:///dev/ttyUSB0:57600") == ("serial", "/dev/ttyUSB0", 57600)
    assert parse_mavlink_url("udpin://127.0.0.1:14540") == ("udpin", "127.0.0.1", 14540)
    for bad in ("serial:/dev/x", "serial:///dev/ttyAMA0", "serial://ttyAMA0:921600",
                "serial:///dev/ttyAMA0:fast", "serial:///dev/ttyAMA0:10", "tcp://1.2.3.4:5760"):
        with pytest.raises(ValueError, match="serial:///dev/"):
            parse_mavlink_url(bad)
