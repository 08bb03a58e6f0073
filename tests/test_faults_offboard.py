"""An offboard-lost vehicle in the emulator does what PX4 / ArduCopter do (issue 11.4).

PX4 (``Failsafe::checkModeFallback``): after COM_OF_LOSS_T without a setpoint, COM_OBL_RC_ACT
(3 Return, 4 Land, 5 Hold, 6/7 motors off); 0-2 need manual control, which the emulator never
has, so NAV_RCL_ACT decides (default 2: Return). ArduCopter: GUID_TIMEOUT only stops the vehicle
(still GUIDED); the GCS failsafe FS_GCS_ENABLE (default off) watches the HEARTBEAT of
SYSID_MYGCS. Plus the ``--param`` option that sets them at boot and the parameters
``sim-bridge fly`` passes. Autopilot-level (no sockets), except the one CLI check.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bridge import autopilot as ap
from sim_bridge.autopilot import Autopilot, VehicleState
from sim_bridge.params import ParamTable
from sitl.launcher import DEPLOYMENT_FAILSAFE_PARAMS
from tests.conftest import run_cli

NAN3 = (math.nan, math.nan, math.nan)
VEL_MASK = 0b0000_1111_1100_0111  # velocity only, no yaw


def on_ground() -> VehicleState:
    return VehicleState(np.zeros(3), np.zeros(3), 0.0, True, (0.0, 0.0, 0.0))


def flying() -> VehicleState:
    return VehicleState(np.array([0.0, 0.0, -5.0]), np.zeros(3), 0.0, False, (0.0, 0.0, 0.0))


def autopilot(name: str, **params: float) -> Autopilot:
    table = ParamTable.for_autopilot(name, 1)
    for k, v in params.items():
        assert table.set(k, v), k
    a = Autopilot(name, table, home_alt_amsl_m=488.0)
    a.update(0.0, on_ground())
    return a


def px4_offboard_lost(**params: float) -> Autopilot:
    """A PX4 flying in OFFBOARD whose setpoint stream stopped at t = 0.2 s, updated past
    COM_OF_LOSS_T."""
    a = autopilot("px4", **params)
    assert a.set_position_target(0.2, ap.FRAME_LOCAL_NED, VEL_MASK, NAN3, (0.0, 0.0, 0.0),
                                 NAN3).ok
    assert a.set_mode(0.3, 1, 6, 0).ok and a.arm(0.4).ok
    a.update(0.5, flying())
    assert a.mode == "OFFBOARD"
    a.update(0.2 + a.params.get("COM_OF_LOSS_T") + 0.05, flying())
    assert a.counters.offboard_losses == 1
    return a


@pytest.mark.parametrize(
    "params, mode, armed",
    [
        ({}, "RTL", True),  # PX4's default without RC: Position -> NAV_RCL_ACT 2, Return
        ({"COM_OBL_RC_ACT": 4}, "LAND", True),  # what `sim-bridge fly` sets
        ({"COM_OBL_RC_ACT": 5}, "HOLD", True),
        ({"COM_OBL_RC_ACT": 3}, "RTL", True),
        ({"COM_OBL_RC_ACT": 7}, "HOLD", False),  # Disarm: motors off
        ({"NAV_RCL_ACT": 3}, "LAND", True),  # Position needs RC: the RC-loss action, Land
        ({"NAV_RCL_ACT": 1}, "HOLD", True),
        ({"NAV_RCL_ACT": 0}, "RTL", True),  # no action, but Position cannot run: Return
    ],
)
def test_px4_offboard_loss_follows_com_obl_rc_act_and_nav_rcl_act(params, mode, armed):
    a = px4_offboard_lost(**params)
    assert (a.mode, a.armed) == (mode, armed)
    _, texts = a.drain_events()
    assert any("offboard control signal lost" in t.text for t in texts)


def test_px4_offboard_loss_land_then_lands_and_disarms():
    a = px4_offboard_lost(COM_OBL_RC_ACT=4)
    a.update(2.0, flying())
    assert a.mode == "LAND" and a.landed_state() == ap.LANDED_LANDING
    t = 2.0
    while a.armed and t < 60.0:  # touch down and stay: the land detector, then auto-disarm
        t += 0.1
        a.update(t, on_ground())
    assert not a.armed and a.counters.auto_disarms == 1


def ardupilot_guided(**params: float) -> Autopilot:
    a = autopilot("ardupilot", **params)
    assert a.set_mode(0.1, 1, 4).ok and a.arm(0.2).ok
    a.update(0.3, flying())
    assert a.set_position_target(0.4, ap.FRAME_LOCAL_NED, VEL_MASK, NAN3, (1.0, 0.0, 0.0),
                                 NAN3).ok
    return a


def test_ardupilot_default_only_stops_on_a_lost_companion():
    a = ardupilot_guided()
    a.peer_heartbeat(255, 0.4)
    for t in np.arange(0.5, 20.0, 0.5):  # no setpoint, no heartbeat for 20 s
        a.update(float(t), flying())
    assert a.mode == "GUIDED" and a.armed and a.counters.guided_timeouts == 1
    assert a.counters.gcs_failsafes == 0  # FS_GCS_ENABLE = 0 by default


def test_ardupilot_gcs_failsafe_lands_after_fs_gcs_timeout_of_sysid_mygcs():
    a = ardupilot_guided(FS_GCS_ENABLE=5, SYSID_MYGCS=1)
    timeout = a.params.get("FS_GCS_TIMEOUT")
    for t in np.arange(0.5, timeout + 3.0, 0.1):  # another system's heartbeat does not count
        a.peer_heartbeat(7, float(t))
        a.update(float(t), flying())
    assert a.mode == "GUIDED" and a.counters.gcs_failsafes == 0  # SYSID_MYGCS never seen
    t0 = timeout + 3.0
    a.peer_heartbeat(1, t0)
    a.update(t0 + timeout - 0.1, flying())
    assert a.mode == "GUIDED"
    a.update(t0 + timeout + 0.1, flying())
    assert a.mode == "LAND" and a.counters.gcs_failsafes == 1
    _, texts = a.drain_events()
    assert any("GCS Failsafe" in x.text for x in texts)
    a.update(t0 + timeout + 0.5, flying())
    assert a.counters.gcs_failsafes == 1  # latched: once


@pytest.mark.parametrize("action, mode", [(1, "RTL"), (3, "RTL"), (4, "LAND"), (7, "LAND")])
def test_ardupilot_gcs_failsafe_actions(action, mode):
    a = ardupilot_guided(FS_GCS_ENABLE=action, SYSID_MYGCS=1)
    a.peer_heartbeat(1, 0.4)
    a.update(0.4 + a.params.get("FS_GCS_TIMEOUT") + 0.1, flying())
    assert a.mode == mode


def test_ardupilot_gcs_failsafe_on_the_ground_disarms():
    a = autopilot("ardupilot", FS_GCS_ENABLE=5, SYSID_MYGCS=1)
    assert a.set_mode(0.1, 1, 4).ok and a.arm(0.2).ok
    a.peer_heartbeat(1, 0.3)
    a.update(0.3 + a.params.get("FS_GCS_TIMEOUT") + 0.1, on_ground())
    assert not a.armed


def test_fly_sets_land_on_companion_loss_and_the_emulator_accepts_it():
    for name, items in DEPLOYMENT_FAILSAFE_PARAMS.items():
        table = ParamTable.for_autopilot(name, 1)
        for item in items:
            k, v = item.split("=")
            assert table.set(k, float(v)), item
    assert "COM_OBL_RC_ACT=4" in DEPLOYMENT_FAILSAFE_PARAMS["px4"]
    assert "FS_GCS_ENABLE=5" in DEPLOYMENT_FAILSAFE_PARAMS["ardupilot"]


@pytest.mark.parametrize(
    "item, words",
    [("NOPE=1", "no px4 parameter 'NOPE'"), ("COM_OBL_RC_ACT=x", "not a number"),
     ("COM_OBL_RC_ACT=9", "outside 0..7"), ("COM_OBL_RC_ACT", "NAME=VALUE")],
)
def test_bad_param_option_is_one_line_and_exit_2(item, words):
    r = run_cli("sim-bridge", "vehicle", "--instance", "30", "--param", item, timeout=30)
    assert r.returncode == 2, r.stderr
    lines = [x for x in r.stderr.strip().splitlines() if x]
    assert len(lines) == 1 and words in lines[0] and "Traceback" not in r.stderr
