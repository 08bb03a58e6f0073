"""`companion doctor` against the real emulator over UDP and real Zenoh on loopback.

Ports of this file only: emulator instances 10-11 (bind 14590-14591, send 14550-14551; their GCS
port is off, since 14550 is every emulator's default GCS port) and Zenoh 19400-19449, multicast
scouting off. The emulators of other people's runs send their GCS streams to 14550, so the doctor
of agent 1 (instance 10, system id 11) is told its system id with ``--sysid``.
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import pytest
import zenoh

from companion.config import load_mission
from companion.mesh.doctor import DoctorInfo, declare_doctor_queryable, query_peer
from companion.mesh.mesh import mesh_config_for
from companion.mesh.security import generate_fleet_keys
from companion.preflight import mission_sha256
from tests.conftest import run_cli, stop_process
from tests.test_mesh_secure import _raw_session

FAILSAFE = ["--param", "COM_OBL_RC_ACT=4", "--param", "COM_OF_LOSS_T=1.0"]


def _mission(folder: Path, n: int, base_port: int, *, name: str = "doctor-test",
             extra: str = "", file: str = "mission.toml") -> Path:
    """An n-agent line mission: agent i's MAVLink on 127.0.0.1:(14549 + i) (instance 9 + i)."""
    agents = "".join(
        f"[[agents]]\nid = {i}\nspawn = [{3.0 * (i - 1)}, 0.0, 0.0]\n"
        f"start = [{3.0 * (i - 1)}, 0.0, 3.0]\nmavlink = \"udpin://127.0.0.1:{14549 + i}\"\n\n"
        for i in range(1, n + 1)
    )
    shape = ", ".join(f'"{i}" = [{3.0 * (i - 1)}, 0.0, 0.0]' for i in range(1, n + 1))
    path = folder / file
    path.write_text(
        f'[mission]\nname = "{name}"\n\n[phases]\nbarrier_timeout_s = 60.0\n{extra}\n'
        f'[transport]\nbase_port = {base_port}\n\n{agents}'
        f"[formation]\nshape = {{ {shape} }}\n"
    )
    return path


def _vehicle(spawn, folder: Path, instance: int, *params: str,
             timing: str = "fast") -> subprocess.Popen:
    """Start emulator ``instance`` and wait (bounded) until it says it is bound."""
    log = folder / f"vehicle{instance}.out"
    with log.open("w") as f:
        proc = spawn("sim-bridge", "vehicle", "--instance", str(instance), "--gcs-port", "0",
                     "--timing", timing, *params, stdout=f)
    assert _wait_for(log, "ready", 120.0), f"emulator {instance} did not start"
    return proc


def _doctor(mission: Path, agent: int, *extra: str, timeout: float = 150.0):
    # generous bounds: the machine these tests run on is shared and often loaded (a Python
    # start alone has taken 40 s there)
    return run_cli("companion", "doctor", str(mission), "--agent", str(agent), "--linger", "0",
                   "--timeout", "10", "--peer-timeout", "10", *extra, timeout=timeout)


def _wait_for(path: Path, text: str, timeout_s: float) -> bool:
    """True once ``path`` exists and contains ``text`` (bounded)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.is_file() and text in path.read_text(errors="replace"):
            return True
        time.sleep(0.1)
    return False


def _lines(out: str) -> dict[str, str]:
    """check name -> its line (``STATUS name: detail``)."""
    res = {}
    for line in out.splitlines():
        head, sep, _ = line.partition(": ")
        if sep and head[:4] in ("PASS", "WARN", "FAIL"):
            res[head[5:]] = line
    return res


# ---- bad input ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "args, words",
    [(["--agent", "9"], "no agent with id 9"),
     (["--agent", "1", "--timeout", "-1"], "--timeout"),
     (["--agent", "1", "--mavlink", "tcp://x"], "--mavlink"),
     (["--agent", "1", "--sysid", "300"], "--sysid")],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path: Path, args, words) -> None:
    m = _mission(tmp_path, 2, 19440)
    r = run_cli("companion", "doctor", str(m), *args, timeout=150)  # a loaded machine
    assert r.returncode == 2, r.stdout + r.stderr
    assert words in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "Traceback" not in r.stderr


# ---- Zenoh: the queryable on a secure mesh ---------------------------------------------------


def test_secure_mesh_lets_agents_answer_doctors_and_no_one_answer_for_another(
    tmp_path: Path,
) -> None:
    base = 19410  # agents 1..3 listen on 19410..19412
    path = _mission(tmp_path, 3, base, extra="", file="secure.toml")
    path.write_text(path.read_text().replace("[transport]\n", '[transport]\nsecurity = "tls"\n'))
    mission = load_mission(path)
    generate_fleet_keys(tmp_path / "keys", [1, 2, 3])
    h = mission_sha256(mission)
    c1, c2 = mesh_config_for(mission, 1), mesh_config_for(mission, 2)
    s1 = zenoh.open(c1.zenoh_config())
    s2 = zenoh.open(c2.zenoh_config())
    # agent 3's genuine certificate, no access control of its own: it answers for 2 and 3
    s3 = _raw_session(tmp_path / "keys", "agent-3", [], [f"tls/127.0.0.1:{base + 2}"])
    qs = []
    try:
        qs.append(declare_doctor_queryable(s2, c2.base_key, DoctorInfo(2, "doctor-test", h,
                                                                       "doctor")))
        fake = DoctorInfo(2, "doctor-test", "f" * 64, "run")
        qs.append(declare_doctor_queryable(s3, c1.base_key, fake))
        qs.append(declare_doctor_queryable(s3, c1.base_key, DoctorInfo(3, "doctor-test", h,
                                                                       "doctor")))
        r3 = query_peer(s1, c1.base_key, 3, 1, 8.0, samples=2)
        r2 = query_peer(s1, c1.base_key, 2, 1, 8.0, samples=5)
        assert r3 and all(r["agent"] == 3 for r in r3), r3  # the link to agent 3 works
        assert len(r2) == 5, r2
        # every answer for agent 2 is agent 2's own: agent 3's fake one is dropped
        assert {r["mission_sha256"] for r in r2} == {h}, r2
        assert all(r["rtt_ms"] >= 0 for r in r2)
    finally:
        for q in qs:
            q.undeclare()
        for s in (s3, s2, s1):
            s.close()


# ---- against the emulator ------------------------------------------------------------------


@pytest.mark.slow
def test_doctor_passes_with_the_peer_companion_running(tmp_path: Path, spawn) -> None:
    """Both vehicles with the deployment parameters; agent 2's `companion run` answers."""
    m = _mission(tmp_path, 2, 19400)
    _vehicle(spawn, tmp_path, 10, *FAILSAFE)
    _vehicle(spawn, tmp_path, 11, *FAILSAFE)
    peer = spawn("companion", "run", str(m), "--agent", "2", "--log", str(tmp_path))
    try:
        # its mesh (and the doctor queryable) is open once it logs its MAVLink connection
        assert _wait_for(tmp_path / "agent_2.jsonl", "connected to", 120.0), "no companion"
        r = _doctor(m, 1, "--sysid", "11")
    finally:
        stop_process(peer, grace_s=10.0)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out
    lines = _lines(r.stdout)
    assert "FAIL" not in r.stdout, out
    for name in ("link", "autopilot", "firmware", "param COM_OF_LOSS_T", "param COM_OBL_RC_ACT",
                 "gps", "ekf origin", "home", "start", "mission"):
        assert lines[name].startswith("PASS"), (name, out)
    assert "px4 1.15.0" in lines["firmware"]
    # the peer: reached, the same mission; a WARN only for a round trip or clock offset above
    # 50 ms (a loaded machine)
    assert "peer 2" in lines and "run, round trip" in lines["peer 2"], out
    assert lines["peer 2"].startswith("PASS") or "above 50 ms" in lines["peer 2"], out
    assert "ready to arm" in r.stdout.splitlines()[-1]


@pytest.mark.slow
def test_doctor_fails_on_a_wrong_parameter_another_mission_version_and_a_missing_peer(
    tmp_path: Path, spawn
) -> None:
    """Agent 1's vehicle boots with PX4's default COM_OBL_RC_ACT = 0; agent 2 runs a doctor on
    another version of the mission file (another hold time; no vehicle of its own); agent 3
    runs nothing."""
    m = _mission(tmp_path, 3, 19420)
    other = _mission(tmp_path, 3, 19420, extra="hold_s = 9.0\n", file="other.toml")
    _vehicle(spawn, tmp_path, 10, "--param", "COM_OF_LOSS_T=1.0")
    out2 = tmp_path / "peer2.out"
    with out2.open("w") as f:
        peer = spawn("companion", "doctor", str(other), "--agent", "2", "--timeout", "0.5",
                     "--linger", "120", stdout=f)
    try:
        # its queryable is up before its first line (the session opens before the probe)
        assert _wait_for(out2, "link:", 120.0), "no peer doctor"
        r = _doctor(m, 1, "--sysid", "11")
    finally:
        stop_process(peer)
    out = r.stdout + r.stderr
    assert r.returncode == 1, out
    lines = _lines(r.stdout)
    assert lines["link"].startswith("PASS"), out
    assert lines["param COM_OF_LOSS_T"].startswith("PASS"), out
    bad = lines["param COM_OBL_RC_ACT"]
    assert bad.startswith("FAIL") and "= 0" in bad and "set COM_OBL_RC_ACT = 4" in bad, out
    assert lines["peer 2"].startswith("FAIL") and "another version" in lines["peer 2"], out
    assert lines["peer 3"].startswith("FAIL") and "no answer" in lines["peer 3"], out
    assert "NOT ready to arm" in r.stdout.splitlines()[-1]


@pytest.mark.slow
def test_doctor_on_an_ardupilot_still_aligning(tmp_path: Path, spawn) -> None:
    """ArduCopter with the deployment failsafe, in its real start-up timing: its EKF3 sets the
    origin ~41 s after boot, so right after boot there is no EKF origin and no home yet
    (FAIL, exit 1); GUID_TIMEOUT at its default 3 s is only a warning."""
    m = _mission(tmp_path, 2, 19446)
    m.write_text(m.read_text().replace("[transport]\n",
                                       '[vehicle]\nautopilot = "ardupilot"\n\n[transport]\n'))
    # the doctor first (it waits up to 90 s for the HEARTBEAT, then 5 s for the answers), then
    # the vehicle: the doctor hears it from its boot, before the origin is set
    doc_out = tmp_path / "doctor.out"
    with doc_out.open("w") as f:
        doc = spawn("companion", "doctor", str(m), "--agent", "1", "--sysid", "11",
                    "--heartbeat-timeout", "90", "--timeout", "5", "--peer-timeout", "1",
                    "--linger", "0", stdout=f)
    _vehicle(spawn, tmp_path, 10, "--autopilot", "ardupilot", "--param", "FS_GCS_ENABLE=5",
             "--param", "SYSID_MYGCS=1", timing="real")
    rc = doc.wait(timeout=180)
    stdout = doc_out.read_text()
    out = stdout + doc.stderr.read()
    assert rc == 1, out
    lines = _lines(stdout)
    assert lines["autopilot"].startswith("PASS") and "ardupilot" in lines["autopilot"], out
    assert "ardupilot 4.5.0" in lines["firmware"] and lines["firmware"].startswith("PASS"), out
    for name in ("FS_GCS_ENABLE", "FS_GCS_TIMEOUT", "SYSID_MYGCS"):
        assert lines[f"param {name}"].startswith("PASS"), (name, out)
    guid = lines["param GUID_TIMEOUT"]
    assert guid.startswith("WARN") and "set GUID_TIMEOUT = 1" in guid, out
    assert lines["ekf origin"].startswith("FAIL"), out
    assert lines["home"].startswith("FAIL") and "no HOME_POSITION" in lines["home"], out
