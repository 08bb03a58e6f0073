"""Landing the formation: the companion's controlled descent before the autopilot's LAND (pure
numpy; ENU m, m/s, m/s^2).

Why: the autopilot's LAND sends each vehicle straight down from wherever it is. From a
distorted formation two vehicles whose horizontal footprints overlap then come down on top of
each other (real PX4 / ArduCopter: pairs at 0.44-0.47 m, one PX4 pair at -0.08 m;
``REAL_SITL.md`` section 3). So each companion keeps offboard control for a descent that
lands the formation, not the agents one by one:

- **footprints**: agent j overlaps agent i if their horizontal distance is below
  c_ij + ``margin_m``; positions are the last known ones of every other agent (fresh, stale or
  lost: a vehicle that has landed and whose companion has gone stays where it was);
- **spread**: overlapping agents move apart horizontally, each at
  ``spread_gain * (c_ij + margin_m + spread_extra_m - rho)`` along the horizontal line from j to
  i (summed over j, capped at ``spread_speed_mps``); coincident footprints split along x, the
  lower id towards -x (both agents derive the same choice);
- **lowest first**: agent i may not go below z_j + c_ij + ``margin_m`` for any overlapping j
  below it (order by (z, id)); so the lower one descends first and the upper one follows at a
  safe vertical distance until the footprints are apart;
- **descent speed**: vertical speed at most ``descent_speed_mps`` (autopilot-like: PX4's
  MPC_LAND_SPEED is 0.7 m/s, ArduCopter's LAND_SPEED 0.5 m/s) towards the handover altitude
  ``ground_z + handover_alt_m``; higher than ``high_alt_m`` above the ground and with no
  footprint overlapping its own, up to ``high_descent_speed_mps`` (both autopilots descend at
  1.5 m/s above 10 m: PX4 MPC_Z_V_AUTO_DN above MPC_LAND_ALT1, ArduCopter WPNAV_SPEED_DN
  above LAND_ALT_LOW);
- **handover**: once at the handover altitude (within ``handover_tol_m``) with no overlapping
  agent below, the agent is ready for the autopilot's LAND (straight down from a clear spot).

The velocity wanted is turned into an acceleration by a speed loop (``speed_gain``), and the
agent loop adds the formation's repulsion first and the safety filter last, as for every
other command. The phase machine bounds the descent in time and falls back to plain LAND on a
timeout or a fault (:mod:`companion.phases`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_SPLIT_AXIS = np.array([1.0, 0.0])  # coincident footprints split along x


@dataclass(frozen=True)
class LandingParams:
    """Constants of the controlled descent (module docstring). Speeds m/s, distances m,
    gains 1/s."""

    descent_speed_mps: float = 0.7
    handover_alt_m: float = 1.0
    margin_m: float = 0.3
    spread_extra_m: float = 0.2
    spread_speed_mps: float = 0.5
    spread_gain: float = 1.0
    vertical_gain: float = 1.0
    speed_gain: float = 2.5
    handover_tol_m: float = 0.15
    high_alt_m: float = 10.0
    high_descent_speed_mps: float = 1.5

    @classmethod
    def from_phases(cls, phases) -> LandingParams:
        """From a mission's ``[phases]`` section (the ``land_*`` fields)."""
        d = cls()
        return cls(
            descent_speed_mps=float(getattr(phases, "land_descent_speed_mps",
                                            d.descent_speed_mps)),
            handover_alt_m=float(getattr(phases, "land_handover_alt_m", d.handover_alt_m)),
        )


DEFAULT_LANDING = LandingParams()


def _clip(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if not math.isfinite(n):
        return np.zeros_like(v)
    return v * (limit / n) if n > limit else v


def descent_velocity(
    i: int,
    agent_ids: tuple[int, ...] | list[int],
    pos_enu_m: np.ndarray,
    rel_pos_m: np.ndarray,
    collision_distance_m: np.ndarray,
    ground_z_m: float,
    params: LandingParams = DEFAULT_LANDING,
) -> tuple[np.ndarray, bool]:
    """The velocity (ENU m/s) agent index ``i`` wants in the controlled descent, and whether it
    is ready to hand over to the autopilot's LAND.

    ``agent_ids`` (N,): ids by index (for the tie-breaks); ``pos_enu_m`` (3,): own position;
    ``rel_pos_m`` (N, 3): row j = q_j - q_i (ENU m), NaN = never known (row i ignored);
    ``collision_distance_m`` (N,): c_ij; ``ground_z_m``: the agent's ground altitude (m).
    """
    pos = np.asarray(pos_enu_m, float)
    rel = np.array(rel_pos_m, float)
    c = np.asarray(collision_distance_m, float)
    ids = [int(a) for a in agent_ids]
    z = float(pos[2])
    z_floor = float(ground_z_m) + params.handover_alt_m
    spread = np.zeros(2)
    blocked = False
    overlap = False
    for j in range(len(rel)):
        if j == i or not np.all(np.isfinite(rel[j])) or not math.isfinite(float(c[j])):
            continue
        dxy = rel[j, :2]
        rho = float(math.hypot(dxy[0], dxy[1]))
        clear = float(c[j]) + params.margin_m
        if rho < clear + params.spread_extra_m:
            if rho > 1e-6:
                away = -dxy / rho
            else:
                away = _SPLIT_AXIS * (-1.0 if ids[i] < ids[j] else 1.0)
            spread += params.spread_gain * (clear + params.spread_extra_m - rho) * away
        if rho < clear:
            overlap = True
            below = (rel[j, 2], ids[j]) < (0.0, ids[i])
            if below:
                blocked = True
                z_floor = max(z_floor, z + float(rel[j, 2]) + clear)
    down = params.descent_speed_mps
    if not overlap and z - float(ground_z_m) > params.high_alt_m:
        down = max(down, params.high_descent_speed_mps)
    vz = float(np.clip(params.vertical_gain * (z_floor - z), -down, params.descent_speed_mps))
    v = np.array([*_clip(spread, params.spread_speed_mps), vz])
    ready = (not blocked) and z <= float(ground_z_m) + params.handover_alt_m \
        + params.handover_tol_m
    return v, bool(ready)


def descent_accel(
    v_des_mps: np.ndarray,
    vel_enu_mps: np.ndarray,
    max_accel_mps2: float,
    params: LandingParams = DEFAULT_LANDING,
) -> np.ndarray:
    """Speed loop of the descent: clip(speed_gain * (v_des - v), max_accel) (ENU m/s^2)."""
    err = np.asarray(v_des_mps, float) - np.nan_to_num(np.asarray(vel_enu_mps, float))
    return _clip(params.speed_gain * err, float(max_accel_mps2))
