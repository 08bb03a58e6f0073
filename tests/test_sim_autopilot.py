"""The emulator's mode machine (sim_bridge.autopilot) flying the real airframe, no sockets."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from sim_bridge import autopilot as ap
from sim_bridge.airframe import Airframe
from sim_bridge.autopilot import Autopilot, VehicleState
from sim_bridge.params import ParamTable

DT = 0.004
ACCEL_ONLY = 3135
VELOCITY = 2503
POSITION = 2552
NAN3 = (math.nan, math.nan, math.nan)
TAU = 2.0 / 15.0  # horizontal attitude-loop lag of the ideal linearization [s]


class Sim:
    """Autopilot + airframe on a simulated clock (what sim_bridge.vehicle does in real time)."""

    def __init__(self, flavour: str = "px4", home_alt: float = 488.0) -> None:
        self.params = ParamTable.for_autopilot(flavour, 1)
        self.ap = Autopilot(flavour, self.params, home_alt_amsl_m=home_alt)
        self.af = Airframe()
        self.t = 0.0
        self.ap.update(0.0, self.state())

    def state(self) -> VehicleState:
        x, y, z, vx, vy, vz = self.af.state[0:6]
        att = self.af.attitude_ned()
        return VehicleState(np.array([y, x, -z]), np.array([vy, vx, -vz]), att[2],
                            self.af.on_ground, att)

    @property
    def pos(self) -> np.ndarray:
        return self.state().pos_ned_m

    @property
    def vel(self) -> np.ndarray:
        return self.state().vel_ned_mps

    def run(self, seconds: float, setpoint=None, every: float = 0.02) -> None:
        """Advance ``seconds``; re-send ``setpoint`` (frame, mask, pos, vel, acc) each ``every``."""
        n = int(round(seconds / DT))
        k_every = max(1, int(round(every / DT)))
        for k in range(n):
            if setpoint is not None and k % k_every == 0:
                self.ap.set_position_target(self.t, *setpoint)
            out = self.ap.update(self.t, self.state())
            a = out.accel_ned_mps2
            self.af.step(DT, (a[1], a[0], -a[2]), 0.5 * math.pi - out.yaw_ned_rad, out.motors_on,
                         out.shaped)
            self.t += DT

    def texts(self) -> list[str]:
        return [e.text for e in self.ap.drain_events()[1]]

    def fly_to_hover(self, alt: float = 2.5) -> None:
        assert self.ap.arm(self.t).ok
        assert self.ap.takeoff(self.t, math.nan).ok
        self.run(8.0)
        assert self.ap.mode == "HOLD"
        assert abs(-self.pos[2] - alt) < 0.1


def accel(n: float, e: float, d: float, mask: int = ACCEL_ONLY, frame: int = 1):
    return (frame, mask, NAN3, NAN3, (n, e, d))


def test_px4_boot_fingerprint() -> None:
    s = Sim()
    assert (s.ap.mode, s.ap.armed) == ("HOLD", False)
    assert s.ap.base_mode() == 29 and s.ap.custom_mode() == 50593792
    assert s.ap.system_status() == ap.STATE_STANDBY
    assert s.ap.landed_state() == ap.LANDED_ON_GROUND


def test_offboard_refused_without_setpoint_stream_then_accepted() -> None:
    s = Sim()
    r = s.ap.set_mode(s.t, 1, 6)
    assert r.code == ap.TEMPORARILY_REJECTED and "Offboard" in r.text
    assert any("Offboard" in t for t in s.texts())
    assert s.ap.mode == "HOLD"
    assert s.ap.set_position_target(s.t, *accel(0, 0, 0)).ok
    assert s.ap.set_mode(s.t, 1, 6).ok
    assert s.ap.mode == "OFFBOARD" and s.ap.custom_mode() == 393216
    # a stale stream (older than COM_OF_LOSS_T = 1.0 s) is not a live stream
    s2 = Sim()
    s2.ap.set_position_target(0.0, *accel(0, 0, 0))
    assert s2.ap.set_mode(1.05, 1, 6).code == ap.TEMPORARILY_REJECTED


def test_offboard_loss_goes_to_hold_after_com_of_loss_t_and_holds_altitude() -> None:
    s = Sim()
    s.ap.params.set("COM_OBL_RC_ACT", 5)  # Hold (the default without RC is Return)
    s.fly_to_hover()
    s.run(0.2, accel(0, 0, 0))
    assert s.ap.set_mode(s.t, 1, 6).ok
    s.run(1.0, accel(0, 0, 0))
    last_sp = s.t - 0.02
    s.texts()
    while s.ap.mode == "OFFBOARD" and s.t < last_sp + 3.0:
        s.run(DT)
    assert s.ap.mode == "HOLD"
    assert 1.0 <= s.t - last_sp <= 1.0 + 3 * DT
    assert s.ap.counters.offboard_losses == 1
    assert any("offboard" in t.lower() for t in s.texts())
    s.run(3.0)
    assert abs(-s.pos[2] - 2.5) < 0.1 and np.linalg.norm(s.vel) < 0.05


def test_accel_setpoints_follow_the_double_integrator() -> None:
    s = Sim()
    s.fly_to_hover()
    s.run(0.1, accel(0, 0, 0))
    assert s.ap.set_mode(s.t, 1, 6).ok
    p0 = s.pos.copy()
    a = np.array([1.0, -0.5, -0.2])
    s.run(2.0, accel(*a))
    # ideal response: the double integrator, horizontally behind by the attitude-loop lag
    # TAU = 0.133 s (sim_bridge.linearization); z exact. Within 3 cm and 0.03 m/s.
    tau = np.array([TAU, TAU, 0.0])
    assert np.allclose(s.pos - p0, a * (2.0 - tau) ** 2 / 2, atol=0.03)
    assert np.allclose(s.vel, a * (2.0 - tau), atol=0.03)


def test_setpoint_rejections_and_keepalive() -> None:
    s = Sim()
    assert s.ap.set_position_target(0.0, *accel(1, 0, 0, mask=ACCEL_ONLY | 512)).code == ap.DENIED
    assert s.ap.set_position_target(0.0, *accel(1, 0, 0, frame=6)).code == ap.DENIED
    assert s.ap.set_position_target(0.0, 1, 0xFFF, NAN3, NAN3, NAN3).code == ap.DENIED
    assert s.ap.counters.setpoints_rejected == 3
    assert s.ap.set_mode(0.0, 1, 6).code == ap.TEMPORARILY_REJECTED  # none was a keep-alive
    # accel while disarmed: a keep-alive, but not applied
    assert s.ap.set_position_target(0.0, *accel(0, 0, -5)).ok
    assert not s.ap.setpoint.has_acc
    assert s.ap.set_mode(0.0, 1, 6).ok


def test_velocity_position_body_and_nan_axes() -> None:
    s = Sim()
    s.fly_to_hover()
    s.run(0.1, (1, VELOCITY, NAN3, (1.0, 0.0, 0.0), NAN3))
    assert s.ap.set_mode(s.t, 1, 6).ok
    s.run(4.0, (1, VELOCITY, NAN3, (1.0, 0.0, 0.0), NAN3))
    assert np.allclose(s.vel, [1.0, 0.0, 0.0], atol=0.05)
    target = (3.0, -2.0, -4.0)
    s.run(10.0, (1, POSITION, target, NAN3, NAN3))
    assert np.allclose(s.pos, target, atol=0.05)
    # NaN z with the z bit clear = ignored: z brakes and holds, x/y follow the velocity
    s.run(3.0, (1, VELOCITY, NAN3, (0.0, 0.5, math.nan), NAN3))
    assert abs(s.vel[1] - 0.5) < 0.05 and abs(s.vel[2]) < 0.05
    # BODY_NED velocity is rotated by yaw: yaw east (pi/2), body forward = east
    s.run(3.0, (1, POSITION, tuple(s.pos), NAN3, NAN3, math.pi / 2))
    assert abs(s.state().yaw_ned_rad - math.pi / 2) < 0.05
    s.run(3.0, (8, VELOCITY, NAN3, (1.0, 0.0, 0.0), NAN3))
    assert np.allclose(s.vel, [0.0, 1.0, 0.0], atol=0.05)


def test_takeoff_altitudes_land_and_auto_disarm_after_landing() -> None:
    s = Sim(home_alt=488.0)
    assert s.ap.takeoff(0.0, math.nan).code == ap.TEMPORARILY_REJECTED  # disarmed
    assert s.ap.arm(s.t).ok and s.ap.base_mode() == 29 + 128
    assert s.ap.takeoff(s.t, 492.0).ok  # PX4 param7 is AMSL: 4 m above home
    s.run(1.0)
    assert s.ap.landed_state() == ap.LANDED_TAKEOFF
    s.run(7.0)
    assert s.ap.mode == "HOLD" and abs(-s.pos[2] - 4.0) < 0.1
    assert s.ap.landed_state() == ap.LANDED_IN_AIR
    assert s.ap.disarm(s.t).code == ap.DENIED  # not landed
    assert s.ap.land(s.t).ok and s.ap.mode == "LAND"
    s.run(1.0)
    assert s.ap.landed_state() == ap.LANDED_LANDING
    assert 0.6 < s.vel[2] < 0.8  # MPC_LAND_SPEED 0.7 m/s
    while not s.af.on_ground and s.t < 20:
        s.run(DT)
    touchdown = s.t
    while s.ap.armed and s.t < touchdown + 5:
        s.run(DT)
    assert not s.ap.armed
    assert 2.0 <= s.t - touchdown <= 2.0 + 0.1  # COM_DISARM_LAND
    assert s.ap.mode == "HOLD"  # LAND prevents arming: left on disarm
    assert s.ap.counters.auto_disarms == 1


def test_auto_disarm_without_takeoff_uses_com_disarm_prflt() -> None:
    s = Sim()
    assert s.ap.arm(0.0).ok
    s.run(9.9)
    assert s.ap.armed
    s.run(0.2)
    assert not s.ap.armed and "no takeoff" in " ".join(s.texts())
    assert s.params.set("COM_DISARM_PRFLT", 3.0)
    t0 = s.t
    assert s.ap.arm(t0).ok
    s.run(2.9)
    assert s.ap.armed
    s.run(0.2)
    assert not s.ap.armed


def test_arming_refusals_say_why_and_kill_in_air() -> None:
    s = Sim()
    s.ap.set_position_target(0.0, *accel(0, 0, 0))
    assert s.ap.set_mode(0.0, 1, 6).ok  # OFFBOARD while disarmed
    r = s.ap.arm(2.0)  # stream stopped 2 s ago
    assert r.code == ap.TEMPORARILY_REJECTED and "Arming denied" in r.text
    assert any("Arming denied" in t for t in s.texts())
    s = Sim()
    s.fly_to_hover()
    assert s.ap.disarm(s.t, force=True).ok  # kill (param2 21196)
    s.run(0.3)
    assert s.vel[2] > 2.0  # falling, motors off


def test_unknown_px4_mode_rejected_and_custom_bit_required() -> None:
    s = Sim()
    assert s.ap.set_mode(0.0, 1, 3).code == ap.TEMPORARILY_REJECTED  # POSCTL needs RC
    assert s.ap.set_mode(0.0, 0, 4, 3).code == ap.UNSUPPORTED
    assert s.ap.mode == "HOLD"


def test_ardupilot_guided_takeoff_accel_and_guid_timeout() -> None:
    s = Sim("ardupilot")
    assert s.ap.mode == "STABILIZE" and s.ap.custom_mode() == 0 and s.ap.base_mode() == 81
    assert not s.ap.set_position_target(0.0, *accel(1, 0, 0)).ok  # not GUIDED
    assert s.ap.set_mode(s.t, 1, 4).ok and s.ap.base_mode() == 89
    assert s.ap.arm(s.t).ok
    s.run(1.0, accel(0, 0, -3))  # accel while landed: ignored
    assert s.af.on_ground
    assert s.ap.takeoff(s.t, 3.0).ok
    s.run(6.0)
    assert abs(-s.pos[2] - 3.0) < 0.1 and s.ap.mode == "GUIDED"
    p0 = s.pos.copy()
    s.run(2.0, accel(1.0, 0, 0))
    assert abs(s.pos[0] - p0[0] - (2.0 - TAU) ** 2 / 2) < 0.03
    assert abs(s.vel[0] - (2.0 - TAU)) < 0.03
    s.run(2.9)  # no setpoints: the last acceleration stays until GUID_TIMEOUT (3 s)
    assert s.vel[0] > 4.5
    s.run(6.0)
    assert s.ap.counters.guided_timeouts == 1
    assert np.linalg.norm(s.vel) < 0.05 and s.ap.mode == "GUIDED"
    assert s.ap.set_mode(s.t, 1, 9).ok
    s.run(10.0)
    assert not s.ap.armed and s.ap.mode == "LAND"  # LAND disarms on touchdown
    r = s.ap.arm(s.t)
    assert r.code == ap.FAILED and r.text == "Arm: Mode not armable"


def test_ardupilot_takeoff_needs_guided_and_armed() -> None:
    s = Sim("ardupilot")
    assert s.ap.takeoff(0.0, 2.0).code == ap.FAILED
    s.ap.set_mode(0.0, 1, 4)
    assert s.ap.takeoff(0.0, 2.0).code == ap.FAILED
    assert s.ap.set_mode(0.0, 1, 99).code == ap.FAILED


@pytest.mark.parametrize("value", [1, 2, 250, -7, 10040])
def test_int_params_bytewise_like_px4(value: int) -> None:
    t = ParamTable.for_autopilot("px4", 3)
    p = t.param("MAV_SYS_ID")
    assert t.wire_value(p) == struct.unpack("<f", struct.pack("<i", 3))[0]
    wire = struct.unpack("<f", struct.pack("<i", value))[0]
    assert t.decode_set(p, wire) == value  # byte-wise (MAVSDK)
    assert t.decode_set(p, float(value)) == value  # cast (pymavlink, MAVProxy)
    assert ParamTable.for_autopilot("ardupilot", 3).wire_value(
        ParamTable.for_autopilot("ardupilot", 3).param("SYSID_THISMAV")) == 3.0
