"""The autopilot flavour classes (sim_bridge.flavours): registry, mode encoding, the rules each
flavour enforces on the shared mode machine, and what the endpoint core sends for each flavour
(in memory, no socket).
"""

from __future__ import annotations

import dataclasses
import math
import struct

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as apm

from flightmodel.response import AUTOPILOTS
from sim_bridge import autopilot as ap
from sim_bridge import flavours
from sim_bridge.autopilot import Autopilot, VehicleState
from sim_bridge.endpoint import Endpoint, Kinematics, LinkSpec
from sim_bridge.flavours import ArduPilotFlavour, Flavour, Px4Flavour, flavour_for, register
from sim_bridge.params import PARAM_TYPE_INT32, ParamTable

NAN3 = (math.nan, math.nan, math.nan)
VEL_MASK = 0b0000_1111_1100_0111  # velocity only, no yaw
INSTANCE = 10


def on_ground() -> VehicleState:
    return VehicleState(np.zeros(3), np.zeros(3), 0.0, True, (0.0, 0.0, 0.0))


def flying(vel_ned_mps=(0.0, 0.0, 0.0)) -> VehicleState:
    return VehicleState(np.array([0.0, 0.0, -5.0]), np.array(vel_ned_mps, dtype=float), 0.0,
                        False, (0.0, 0.0, 0.0))


def autopilot(name: str) -> Autopilot:
    a = Autopilot(name, ParamTable.for_autopilot(name, 1), home_alt_amsl_m=488.0)
    a.update(0.0, on_ground())
    return a


# ---------------------------------------------------------------------- registry
def test_registry_names_the_cli_flavours_and_refuses_an_unknown_one() -> None:
    assert flavours.flavour_names() == AUTOPILOTS == ("px4", "ardupilot")
    assert isinstance(flavour_for("px4"), Px4Flavour)
    assert isinstance(flavour_for("ardupilot"), ArduPilotFlavour)
    px4 = flavour_for("px4")
    assert flavour_for(px4) is px4
    msg = "unknown autopilot flavour 'inav'; use px4 or ardupilot"
    with pytest.raises(ValueError, match=msg):
        flavour_for("inav")
    with pytest.raises(ValueError, match=msg):
        Autopilot("inav", ParamTable.for_autopilot("px4", 1))
    with pytest.raises(ValueError, match=msg):
        ParamTable.for_autopilot("inav", 1)


def test_profiles_are_frozen() -> None:
    prof = flavour_for("px4").profile
    with pytest.raises(dataclasses.FrozenInstanceError):
        prof.boot_mode = "OFFBOARD"  # type: ignore[misc]
    with pytest.raises(TypeError):
        prof.api_rates_hz[0] = 100.0  # type: ignore[index]


# ---------------------------------------------------------------------- mode encoding
@pytest.mark.parametrize("name", ["px4", "ardupilot"])
def test_custom_mode_table_round_trips(name: str) -> None:
    fl = flavour_for(name)
    codes = [fl.custom_mode(m) for m in fl.profile.modes]
    assert len(set(codes)) == len(codes)
    for mode, code in zip(fl.profile.modes, codes, strict=True):
        assert fl.decode_mode(*fl.split_custom_mode(code)) == mode
    assert fl.profile.boot_mode in fl.profile.modes
    assert fl.profile.holding_modes <= set(fl.profile.modes)
    assert fl.decode_mode(99, 99) is None


def test_known_custom_mode_values() -> None:
    px4, apf = flavour_for("px4"), flavour_for("ardupilot")
    assert px4.custom_mode("OFFBOARD") == 6 << 16
    assert px4.custom_mode("HOLD") == 4 << 16 | 3 << 24
    assert px4.decode_mode(6, 7) == "OFFBOARD"  # any sub mode of main 6
    assert apf.custom_mode("GUIDED") == 4 and apf.custom_mode("LAND") == 9
    assert px4.base_mode("HOLD", armed=True) == 29 | 128
    assert apf.base_mode("GUIDED", armed=False) == 89 and apf.base_mode("LOITER", True) == 209


@pytest.mark.parametrize("name", ["px4", "ardupilot"])
def test_set_mode_through_the_machine_reports_the_custom_mode(name: str) -> None:
    a = autopilot(name)
    assert a.mode == a.flav.profile.boot_mode
    assert a.arm(0.1).ok
    a.update(0.2, flying())
    for mode in ("LAND", "RTL"):
        main, sub = a.flav.split_custom_mode(a.flav.custom_mode(mode))
        assert a.set_mode(0.3, 1, main, sub).ok, mode
        assert a.mode == mode
        assert a.flav.decode_mode(*a.flav.split_custom_mode(a.custom_mode())) == mode


# ---------------------------------------------------------------------- PX4 rules
def test_px4_offboard_needs_a_setpoint_stream_and_falls_back_to_hold() -> None:
    a = autopilot("px4")
    a.params.set("COM_OBL_RC_ACT", 5)  # Hold (the default without RC is Return)
    res = a.set_mode(0.1, 1, 6, 0)
    assert res.code == ap.TEMPORARILY_REJECTED
    assert "Offboard" in res.text and a.mode == "HOLD"
    assert a.set_position_target(0.2, ap.FRAME_LOCAL_NED, VEL_MASK, NAN3, (1.0, 0.0, 0.0),
                                 NAN3).ok
    assert a.set_mode(0.3, 1, 6, 0).ok and a.mode == "OFFBOARD"
    assert a.arm(0.4).ok
    a.update(0.5, flying())
    assert a.mode == "OFFBOARD"
    loss_t = a.params.get("COM_OF_LOSS_T")
    a.drain_events()
    a.update(0.2 + loss_t + 0.05, flying())  # no setpoint for longer than COM_OF_LOSS_T
    assert a.mode == "HOLD" and a.counters.offboard_losses == 1
    _, texts = a.drain_events()
    assert any("offboard control signal lost" in t.text for t in texts)


def test_px4_takeoff_is_amsl_and_needs_arming() -> None:
    a = autopilot("px4")
    assert a.takeoff(0.1, math.nan).code == ap.TEMPORARILY_REJECTED
    assert a.arm(0.2).ok
    assert a.takeoff(0.3, 488.0 + 0.1).code == ap.DENIED  # 0.1 m above home: too low
    assert a.takeoff(0.4, 488.0 + 4.0).ok and a.mode == "TAKEOFF"
    np.testing.assert_allclose(a._takeoff_target, [0.0, 0.0, -4.0])


# ---------------------------------------------------------------------- ArduPilot rules
def test_ardupilot_setpoints_only_in_guided_and_only_whole_targets() -> None:
    a = autopilot("ardupilot")
    vel = (ap.FRAME_LOCAL_NED, VEL_MASK, NAN3, (1.0, 0.0, 0.0), NAN3)
    res = a.set_position_target(0.1, *vel)
    assert not res.ok and res.text == "not in GUIDED"
    assert a.takeoff(0.1, 3.0).code == ap.FAILED  # user take-off needs GUIDED
    assert a.set_mode(0.2, 1, 4).ok and a.mode == "GUIDED"
    assert a.set_position_target(0.3, *vel).ok
    x_only = (ap.FRAME_LOCAL_NED, 0b0000_1111_1111_1110, (1.0, math.nan, math.nan), NAN3, NAN3)
    res = a.set_position_target(0.4, *x_only)
    assert not res.ok and res.text == "setpoint combination not supported"
    assert a.counters.setpoints_rejected == 2


def test_ardupilot_guid_timeout_zeroes_a_velocity_target_but_stays_guided() -> None:
    a = autopilot("ardupilot")
    assert a.set_mode(0.1, 1, 4).ok and a.arm(0.2).ok
    a.update(0.3, flying((1.0, 0.0, 0.0)))
    assert a.set_position_target(0.4, ap.FRAME_LOCAL_NED, VEL_MASK, NAN3, (1.0, 0.0, 0.0),
                                 NAN3).ok
    assert a.update(0.5, flying((1.0, 0.0, 0.0))).accel_ned_mps2[0] == pytest.approx(0.0)
    t_out = 0.4 + a.params.get("GUID_TIMEOUT") + 0.1
    out = a.update(t_out, flying((1.0, 0.0, 0.0)))
    assert a.mode == "GUIDED" and a.counters.guided_timeouts == 1
    assert out.accel_ned_mps2[0] < -0.5  # brakes the 1 m/s it still flies


# ---------------------------------------------------------------------- parameters
@pytest.mark.parametrize("name", ["px4", "ardupilot"])
def test_flavour_reads_only_parameters_of_its_own_table(name: str) -> None:
    fl = flavour_for(name)
    table = fl.param_table(7)
    assert table.names() == ParamTable.for_autopilot(name, 7).names()
    lim = fl.loop_limits(table)
    assert all(v > 0 for v in lim)
    for real in (False, True):
        for height in (0.5, 3.0, 8.0, 30.0):
            assert fl.land_speed(table, height, real) > 0
    alt, cruise = fl.rtl_profile(table)
    assert alt > 0 and cruise > 0 and fl.land_detector_trigger_s(table) > 0
    sysid = next(p for p in (table.param(n) for n in table.names()) if p.value == 7)
    wire = table.wire_value(sysid)
    assert sysid.ptype == PARAM_TYPE_INT32
    if fl.profile.param_bytewise_ints:
        assert wire == struct.unpack("<f", struct.pack("<i", 7))[0]
    else:
        assert wire == 7.0


# ---------------------------------------------------------------------- a third flavour
def test_a_minimal_third_flavour_registers_and_flies_the_machine(monkeypatch) -> None:
    monkeypatch.setattr(flavours, "_REGISTRY", dict(flavours._REGISTRY))

    class SihVariant(Px4Flavour):
        name = "px4_variant"
        profile = dataclasses.replace(Px4Flavour.profile, name="px4_variant",
                                      armed_text="Variant armed")

    assert register(SihVariant) is SihVariant
    assert "px4_variant" in flavours.flavour_names()
    a = Autopilot("px4_variant", ParamTable.for_autopilot("px4_variant", 1))
    a.update(0.0, on_ground())
    assert a.flavour == "px4_variant" and a.arm(0.1).ok
    assert any(t.text == "Variant armed" for t in a.drain_events()[1])

    class Clash(Px4Flavour):
        name = "px4"

    with pytest.raises(ValueError, match="already registered"):
        register(Clash)
    with pytest.raises(TypeError):
        type("Incomplete", (Flavour,), {})()  # abstract methods missing


# ---------------------------------------------------------------------- on the wire
@pytest.mark.parametrize(("name", "mav_autopilot", "set_mode_ack"),
                         [("px4", apm.MAV_AUTOPILOT_PX4, apm.MAV_CMD_DO_SET_MODE),
                          ("ardupilot", apm.MAV_AUTOPILOT_ARDUPILOTMEGA, 11)])
def test_endpoint_speaks_the_flavour_profile(name: str, mav_autopilot: int,
                                             set_mode_ack: int) -> None:
    """The endpoint core (in memory) sends the flavour's HEARTBEAT and acks SET_MODE as it."""
    fl = flavour_for(name)
    a = autopilot(name)
    gcs_peer = ("127.0.0.1", 14540 + INSTANCE)
    ep = Endpoint(INSTANCE, a, a.params, (47.397742, 8.545594, 488.0),
                  links=[LinkSpec("api", gcs_peer)])
    kin = Kinematics((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0),
                     (0.0, 0.0, 0.0))
    rx = apm.MAVLink(None)
    ep.service(1.0, lambda: kin)
    hb = _first(ep, rx, "HEARTBEAT")
    assert hb.autopilot == mav_autopilot == fl.profile.mav_autopilot
    assert hb.custom_mode == fl.custom_mode(fl.profile.boot_mode)
    tx_buf = bytearray()

    class Sink:
        def write(self, b: bytes) -> None:
            tx_buf.extend(b)

    gcs = apm.MAVLink(Sink(), srcSystem=255, srcComponent=190)
    gcs.set_mode_send(INSTANCE + 1, 1, fl.custom_mode("LAND"))  # SET_MODE, disarmed
    land_ok_disarmed = name == "ardupilot"  # ArduCopter switches, PX4 refuses
    ep.receive("api", bytes(tx_buf), gcs_peer, 1.1)
    ack = _first(ep, rx, "COMMAND_ACK")
    assert ack.command == set_mode_ack  # ArduPilot acks SET_MODE as command 11
    assert (ack.result == ap.ACCEPTED) == land_ok_disarmed
    assert (a.mode == "LAND") == land_ok_disarmed


def _first(ep: Endpoint, rx, mtype: str):
    for out in ep.outgoing():
        for msg in rx.parse_buffer(out.data) or []:
            if msg.get_type() == mtype:
                return msg
    raise AssertionError(f"no {mtype} sent")
