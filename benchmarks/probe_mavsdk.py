"""The probe of REAL_SITL.md §1 flown over MAVLink by a real MAVSDK client (shared by
``tests/test_sim_probe.py`` and ``benchmarks/bench_probe.py``).

MAVSDK-Python (sync API), COMPANION_COMPUTER configuration, the same ``set_rate_*`` requests as
the companion (``companion/vehicle/mavsdk_link.py``); connect, healthy, arm, take off to 5 m,
hover in HOLD, then per profile: offboard with accel (0, 0, 0), ``set_acceleration_ned`` at
50 Hz, ``offboard.stop()`` (HOLD), hover again. Values are the latest LOCAL_POSITION_NED
(50 Hz stream) at the step times.
"""

from __future__ import annotations

import time

import numpy as np

from benchmarks.probe_figures import PROFILES, figures_from_segments
from sim_bridge.ports import api_target_port


class ProbeClient:
    """MAVSDK-Python (sync API), COMPANION_COMPUTER, the companion's stream requests."""

    def __init__(self, instance: int) -> None:
        from mavsdk import ComponentType, Configuration, Mavsdk
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.offboard import Offboard
        from mavsdk.plugins.telemetry import Telemetry

        self.m = Mavsdk(Configuration.create_with_component_type(
            ComponentType.COMPANION_COMPUTER))
        self.m.add_any_connection(f"udpin://127.0.0.1:{api_target_port(instance)}")
        self.system = self.m.first_autopilot(10.0)
        assert self.system is not None, "MAVSDK: no autopilot"
        self.tel = Telemetry(self.system)
        self.action = Action(self.system)
        self.offboard = Offboard(self.system)
        self.px4 = self.system.autopilot_type().name == "PX4"
        # as companion/vehicle/mavsdk_link.py: _request_streams
        t = self.tel
        for name, fn, hz in (
            ("position_velocity_ned", t.set_rate_position_velocity_ned, 50.0),
            ("position", t.set_rate_position, 5.0),
            ("attitude_euler", t.set_rate_attitude_euler, 5.0),
            ("attitude_quaternion", t.set_rate_attitude_quaternion, 1.0),
            ("in_air", t.set_rate_in_air, 5.0),
            ("landed_state", t.set_rate_landed_state, 5.0),
            ("health", t.set_rate_health, 5.0),
        ):
            if self.px4 and name in ("in_air", "landed_state", "health"):
                continue
            try:
                fn(hz)
            except Exception:  # noqa: BLE001 - a denied rate request is not fatal (as the companion)
                pass

    def wait(self, cond, timeout_s: float, what: str) -> None:
        t0 = time.monotonic()
        while not cond():
            assert time.monotonic() - t0 < timeout_s, f"timeout: {what}"
            time.sleep(0.02)

    def state(self) -> np.ndarray:
        """Latest LOCAL_POSITION_NED: (n, e, d, vn, ve, vd)."""
        pv = self.tel.position_velocity_ned()
        p, v = pv.position, pv.velocity
        return np.array([p.north_m, p.east_m, p.down_m, v.north_m_s, v.east_m_s, v.down_m_s])

    def healthy(self) -> bool:
        h = self.tel.health()
        return all((h.is_gyrometer_calibration_ok, h.is_accelerometer_calibration_ok,
                    h.is_magnetometer_calibration_ok, h.is_local_position_ok,
                    h.is_global_position_ok, h.is_home_position_ok, h.is_armable))

    def hover(self, timeout_s: float = 15.0) -> None:
        """Wait for HOLD and a still hover (every velocity component below 3 cm/s)."""
        self.wait(lambda: self.tel.flight_mode().name == "HOLD", 5.0, "HOLD")
        self.wait(lambda: float(np.abs(self.state()[3:]).max()) < 0.03, timeout_s, "hover")

    def probe(self) -> np.ndarray:
        """Connect, take off to 5 m, hover in HOLD, fly the three profiles: the eight figures."""
        from mavsdk.plugins.offboard import AccelerationNed

        self.wait(self.healthy, 30.0, "healthy")
        self.action.set_takeoff_altitude(5.0)
        self.action.arm()
        self.action.takeoff()
        self.wait(lambda: self.state()[2] < -4.8, 30.0, "take off to 5 m")
        if self.tel.flight_mode().name != "HOLD":
            self.action.hold()  # ArduCopter stays GUIDED after a take-off
        self.hover()
        segments = []
        for _, steps in PROFILES:
            self.offboard.set_acceleration_ned(AccelerationNed(0.0, 0.0, 0.0))
            self.offboard.start()
            t = time.monotonic()
            states = [self.state()]
            for (an, ae, ad), dur in steps:
                t_end = t + dur
                while (now := time.monotonic()) < t_end:
                    self.offboard.set_acceleration_ned(AccelerationNed(an, ae, ad))
                    time.sleep(min(0.02, max(0.0, t_end - now)))
                states.append(self.state())
                t = t_end
            self.offboard.stop()
            segments.append(states)
            self.hover()
        return figures_from_segments(segments)

    def close(self) -> None:
        self.m.destroy()
