"""The batched airframe step (numpy over vehicles) against the per-vehicle Airframe.step:
bit-identical states, thrusts, torques and saturation flags, in process."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bridge.airframe import Airframe
from sim_bridge.airframe_batch import step_airframes


def _fleet(n: int) -> list[Airframe]:
    rng = np.random.default_rng(7)
    out = []
    for _ in range(n):
        af = Airframe(response="ideal")
        af.reset(tuple(rng.uniform([-20, -20, 3], [20, 20, 15])), float(rng.uniform(-3, 3)))
        out.append(af)
    return out


def _commands(t: float, n: int, rng: np.random.Generator) -> list[tuple]:
    """Formation-like manoeuvres, with some commands hard enough to saturate tilt/thrust."""
    cmds = []
    for k in range(n):
        w = 0.3 + 0.1 * k
        gain = 12.0 if k % 5 == 0 else 1.5  # every fifth vehicle saturates
        cmds.append((gain * math.sin(w * t), gain * math.cos(1.3 * w * t),
                     0.8 * math.sin(0.7 * w * t) + rng.normal(0, 0.05),
                     math.pi * math.sin(0.2 * t + k), True, k % 2 == 0))
    return cmds


@pytest.mark.parametrize("dt", [0.01, 0.004])
def test_batch_matches_the_per_vehicle_step_bit_for_bit(dt: float) -> None:
    n = 24
    solo, batch = _fleet(n), _fleet(n)
    rng_a, rng_b = np.random.default_rng(3), np.random.default_rng(3)
    batched_total = 0
    for i in range(int(3.0 / dt)):
        t = i * dt
        for af, c in zip(solo, _commands(t, n, rng_a), strict=True):
            af.step(dt, c[0:3], c[3], c[4], c[5])
        batched_total += step_airframes(batch, _commands(t, n, rng_b), dt)
    assert batched_total > 0.9 * n * int(3.0 / dt)  # the batch path really ran
    assert any(af.saturation_flags for af in solo)  # and saturation was exercised
    for a, b in zip(solo, batch, strict=True):
        assert a.state == b.state
        assert (a.thrust_n, a.torque_flu_nm, a.saturation_flags) == (
            b.thrust_n, b.torque_flu_nm, b.saturation_flags)
        assert a._yaw_ref == b._yaw_ref and a.time_s == b.time_s


def test_vehicles_outside_the_batch_step_on_their_own() -> None:
    """On the ground, near it, disarmed, a non-ideal response or a NaN command: the per-vehicle
    path (same result as Airframe.step, including take-off from the ground)."""
    def make() -> list[Airframe]:
        g = Airframe(response="ideal")  # on the ground, taking off
        low = Airframe(response="ideal")
        low.reset((0.0, 0.0, 0.02))  # falling onto the ground
        real = Airframe(response="px4_sih", bias_key=3)
        real.reset((1.0, 2.0, 5.0))
        nan = Airframe(response="ideal")
        nan.reset((0.0, 0.0, 5.0))
        off = Airframe(response="ideal")
        off.reset((0.0, 0.0, 5.0))
        ok = _fleet(3)
        return [g, low, real, nan, off, *ok]
    cmds = [(0.0, 0.0, 2.0, 0.0, True, False), (0.0, 0.0, -3.0, 0.0, True, True),
            (0.5, 0.0, 0.0, 0.3, True, True), (math.nan, 0.0, 0.0, 0.0, True, True),
            (0.0, 0.0, 0.0, 0.0, False, True), *[(0.3, -0.2, 0.1, 1.0, True, True)] * 3]
    solo, batch = make(), make()
    for _ in range(200):
        for af, c in zip(solo, cmds, strict=True):
            af.step(0.01, c[0:3], c[3], c[4], c[5])
        assert step_airframes(batch, cmds, 0.01) in (3, 4)  # the 3, then the one that took off
    for a, b in zip(solo, batch, strict=True):
        assert a.state == b.state and a.on_ground == b.on_ground
        assert a.nonfinite_commands == b.nonfinite_commands
    assert not solo[0].on_ground and solo[1].on_ground  # took off; touched down


def test_swarm_of_emulated_vehicles_batched_flies_as_one_by_one() -> None:
    """EmulatedVehicle.control + the batch (what RealTimeLoop runs for a swarm) against
    EmulatedVehicle.tick for each: arm, take off, hold; identical trajectories (in memory)."""
    from sim_bridge.vehicle import EmulatedVehicle

    def make() -> list[EmulatedVehicle]:
        vs = [EmulatedVehicle(40 + k, gcs_port=0, udp=False) for k in range(4)]
        for v in vs:
            v.autopilot.update(0.0, v.state_ned())
            assert v.autopilot.arm(0.0).ok and v.autopilot.takeoff(0.0, math.nan).ok
        return vs

    solo, batch = make(), make()
    dt, batched = 0.01, 0
    for i in range(600):
        t = i * dt
        for v in solo:
            v.tick(t, dt)
        batched += step_airframes([v.airframe for v in batch], [v.control(t) for v in batch], dt)
    assert batched > 0 and all(not v.airframe.on_ground for v in solo)
    for a, b in zip(solo, batch, strict=True):
        assert a.airframe.state == b.airframe.state
        assert a.autopilot.mode_name() == b.autopilot.mode_name()
