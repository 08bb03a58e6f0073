"""Emulator ports beyond 40 instances (`sim_bridge.ports`): instances 0-39 keep PX4 SITL's
14580+i / 14540+i, instances 40-254 bind 16500+i and send to 15500+i.

Ports: the wire test uses instances 40-63 only (a 24-vehicle swarm); the rest is in process.
"""

from __future__ import annotations

import errno
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink import mavutil

from sim_bridge.ports import MAX_INSTANCE, api_bind_port, api_ports, api_target_port, gcs_bind_port
from tests.conftest import REPO_ROOT, cli_env
from tests.test_sim_mavlink import pm_ack, sigterm, wait_ready

MAV = mavutil.mavlink


def test_instances_0_to_39_keep_px4_sitl_ports() -> None:
    for i in range(40):
        assert api_ports(i) == (14580 + i, 14540 + i)
        assert gcs_bind_port(i) == 18570 + i


def test_instances_from_40_use_the_second_range() -> None:
    assert api_ports(40) == (16540, 15540)
    assert api_ports(63) == (16563, 15563)
    assert api_ports(MAX_INSTANCE) == (16754, 15754)


def test_every_port_of_every_instance_is_distinct() -> None:
    ports = [p for i in range(MAX_INSTANCE + 1)
             for p in (api_bind_port(i), api_target_port(i), gcs_bind_port(i))]
    assert len(set(ports)) == len(ports) == 3 * (MAX_INSTANCE + 1)
    assert 14550 not in ports[3 * 40:]  # the default GCS target is nobody's port beyond 39


@pytest.mark.parametrize("bad", [-1, MAX_INSTANCE + 1])
def test_instance_out_of_range_raises(bad: int) -> None:
    with pytest.raises(ValueError, match="out of range"):
        api_ports(bad)


def _bind_fails(port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", port))
    except OSError as exc:
        return exc.errno == errno.EADDRINUSE
    finally:
        s.close()
    return False


def test_a_swarm_at_instances_40_to_63_serves_each_vehicle_on_its_own_ports(spawn) -> None:
    """24 vehicles in one swarm: every API port 16540..16563 is bound by the swarm, and a
    pymavlink client listening where instance 63 sends (15563) gets sysid 64's heartbeat and
    an ACK to its command; instance 40 likewise answers as sysid 41."""
    proc = spawn("sim-bridge", "swarm", "--count", "24", "--instance-base", "40",
                 "--gcs-port", "0")
    line = wait_ready(proc, timeout_s=30.0)
    assert "127.0.0.1:16540..16563 -> 127.0.0.1:15540..15563" in line
    assert all(_bind_fails(16500 + i) for i in range(40, 64))
    for inst in (63, 40):
        m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{api_target_port(inst)}",
                                       source_system=255, source_component=190)
        try:
            hb = m.wait_heartbeat(timeout=5)
            assert hb is not None and m.target_system == inst + 1
            ack = pm_ack(m, MAV.MAV_CMD_REQUEST_MESSAGE, MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            assert ack == MAV.MAV_RESULT_ACCEPTED
        finally:
            m.close()
    rc, out = sigterm(proc)
    assert rc == 0 and "swarm: 24 vehicles stopped" in out


def test_vehicle_instance_beyond_254_is_refused() -> None:
    """The --instance bound is the sysid's (0..254): one line, exit 2."""
    r = subprocess.run([sys.executable, "-m", "sim_bridge", "vehicle", "--instance", "255",
                        "--gcs-port", "0"], cwd=REPO_ROOT, env=cli_env(), capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 2 and "--instance" in r.stderr and "Traceback" not in r.stderr


def test_fly_gives_each_companion_its_vehicles_port(monkeypatch, tmp_path: Path) -> None:
    """`sim-bridge fly --instance-base 38`: agents on instances 38, 39 get udpin 14578, 14579
    (PX4 SITL), those on 40, 41 get 15540, 15541 (the second range); no process started."""
    from companion.config import load_mission
    from sitl import launcher

    mission = load_mission(REPO_ROOT / "configs/paper_tetrahedron.toml")
    opts = launcher.FlyOptions(mission_path=Path("m.toml"), instance_base=38)
    launcher.check_options(mission, opts)  # 38..41 crosses 40: allowed now
    started: list[list[str]] = []
    monkeypatch.setattr(launcher.Launcher, "_start",
                        lambda self, role, agent, cmd, out, err: started.append(cmd))
    monkeypatch.setattr(launcher, "COMPANION_STAGGER_S", 0.0)
    launcher.Launcher(mission, opts, tmp_path).start_companions()
    urls = [c[c.index("--mavlink") + 1] for c in started]
    assert urls == [f"udpin://127.0.0.1:{p}" for p in (14578, 14579, 15540, 15541)]
    from cliutil import UserError

    with pytest.raises(UserError, match="--instance-base"):
        launcher.check_options(mission, launcher.FlyOptions(mission_path=Path("m.toml"),
                                                            instance_base=252))
