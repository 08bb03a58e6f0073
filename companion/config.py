"""Mission files: TOML (``tomllib``) validated with pydantic v2.

``load_mission(path)`` returns a :class:`Mission` whose attributes mirror the TOML sections
(``m.mission.name``, ``m.controller.k_a``, ``m.agents[i].start`` ...). Every problem becomes a
:class:`companion.errors.UserError` with one line ``<file>: <field.path>: <problem>; <fix>``.
The format, every field, its unit, default and range are documented in ``docs/missions.md``.

Frames and units: positions are ENU metres (x east, y north, z up) from the mission origin,
velocities m/s, accelerations m/s^2, times s (``*_ms``: milliseconds), volumes m^3.

Default rule for agent start/spawn points (documented in docs/missions.md):

* ``start`` missing, ``spawn`` given: ``start = spawn + (0, 0, DEFAULT_START_ALT_M)``.
* both missing, ``formation.shape`` given: the target shape point of the agent, lifted so that
  the lowest shape point is at ``z = DEFAULT_START_ALT_M`` (the formation then starts in its
  target shape and only has to hold it).
* both missing, explicit formation (no shape): a square grid in agent order, spacing
  ``DEFAULT_GRID_SPACING_M``, at ``z = DEFAULT_START_ALT_M``.
* ``spawn`` missing: the start projected to the ground, ``(start.x, start.y, 0)``.

Spawn points closer than ``MIN_SPAWN_SEPARATION_M`` horizontally produce a warning
(:attr:`Mission.warnings`); closer than the pair's collision distance c_ij is an error.
"""

from __future__ import annotations

import difflib
import math
import re
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    field_validator,
    model_validator,
)

from companion.errors import UserError
from flightmodel.response import ResponseName

DEFAULT_ORIGIN = {"lat": 47.397742, "lon": 8.545594, "alt": 488.0}  # PX4 SITL home
DEFAULT_START_ALT_M = 3.0
DEFAULT_GRID_SPACING_M = 2.5
MIN_SPAWN_SEPARATION_M = 2.0
MIN_SAFE_START_ALT_M = 2.0

#: Bound on every coordinate of a mission file (start, spawn, shape, anchor_point), metres from
#: the origin: larger numbers are refused at load (their squares overflow the distance and volume
#: arithmetic; docs/missions.md "Number ranges").
MAX_COORD_M = 1.0e6
#: Bound on |volume_m3| of an explicit volume tuple (a tetrahedron on coordinates within
#: MAX_COORD_M is below 1.2e18 m^3).
MAX_VOLUME_M3 = 1.0e18
#: Mission files larger than this are refused before parsing (a 1000-agent mission is ~0.2 MB).
MAX_FILE_BYTES = 4_000_000
#: Arrays/inline tables nested deeper than this are refused before parsing (a mission needs 2).
MAX_TOML_NESTING = 16

Coord = Annotated[float, Field(ge=-MAX_COORD_M, le=MAX_COORD_M)]

_NAME_RE = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
_PREFIX_RE = r"^[A-Za-z0-9][A-Za-z0-9_.-]*(/[A-Za-z0-9][A-Za-z0-9_.-]*)*$"


class MissionFieldError(Exception):
    """A cross-field problem found after parsing: ``path`` names the field (dotted)."""

    def __init__(self, path: str, problem: str, fix: str) -> None:
        super().__init__(f"{path}: {problem}; {fix}")
        self.path = path
        self.problem = problem
        self.fix = fix


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


def _vec3(default: Sequence[float] | None = None, **kw: Any) -> Any:
    if default is None:
        return Field(None, min_length=3, max_length=3, **kw)
    return Field(default_factory=lambda: list(default), min_length=3, max_length=3, **kw)


# ---------------------------------------------------------------- sections


class Origin(_Section):
    """Geodetic origin of the mission's ENU frame (WGS-84)."""

    lat: float = Field(DEFAULT_ORIGIN["lat"], ge=-90.0, le=90.0, description="deg")
    lon: float = Field(DEFAULT_ORIGIN["lon"], ge=-180.0, le=180.0, description="deg")
    alt: float = Field(DEFAULT_ORIGIN["alt"], ge=-500.0, le=9000.0, description="m AMSL")


class MissionSection(_Section):
    name: str = Field(pattern=_NAME_RE)
    origin: Origin = Field(default_factory=Origin)
    rate_hz: float = Field(50.0, ge=10.0, le=500.0, description="control loop rate, Hz")
    duration_s: float = Field(60.0, gt=0.0, le=3600.0, description="formation phase, s")


class ControllerSection(_Section):
    k_a: float = Field(1.0, gt=0.0, le=100.0, description="edge potential gain")
    k_r: float = Field(1.0, gt=0.0, le=100.0, description="non-neighbour repulsion gain")
    k_v: float = Field(2.0, ge=0.0, le=1000.0, description="volume gain (0 = distances only)")
    k_d: float = Field(2.0, gt=0.0, le=100.0, description="velocity damping, 1/s")
    volume_potential: Literal["quadratic", "pseudo_huber"] = "quadratic"
    huber_delta_m3: float = Field(1.0, gt=0.0, le=1000.0)
    repulsion_range_m: float = Field(0.0, ge=0.0, le=1000.0)
    barrier_epsilon_m: float = Field(0.01, ge=0.0, le=1.0)
    # the flown command (companion/control/command.py); law = "paper" is the exact E12
    law: Literal["flight", "paper"] = "flight"
    normalise: bool = True
    schedule: bool = True
    min_damping: float = Field(0.3, gt=0.0, lt=1.0, description="damping ratio the schedule keeps")
    volume_lead_s: float = Field(0.6, ge=0.0, le=5.0)
    velocity_filter_s: float = Field(1.0, gt=0.0, le=10.0)
    position_blend_s: float = Field(0.5, gt=0.0, le=30.0)
    bias_filter_s: float = Field(3.0, gt=0.0, le=60.0)
    bias_limit_mps2: float = Field(1.0, ge=0.0, le=10.0)
    anchor: Literal["centroid", "none"] = "centroid"
    k_anchor: float = Field(0.2, ge=0.0, le=10.0, description="anchor stiffness, 1/s^2")
    anchor_point: list[Coord] | None = _vec3()


class LimitsSection(_Section):
    max_accel_mps2: float = Field(4.0, gt=0.0, le=30.0)
    max_speed_mps: float = Field(3.0, gt=0.0, le=50.0)
    collision_margin_m: float = Field(0.05, ge=0.0, le=5.0)
    geofence_radius_m: float = Field(100.0, gt=0.0, le=100000.0)
    geofence_min_alt_m: float = Field(0.5, ge=0.0, le=1000.0)
    geofence_max_alt_m: float = Field(40.0, gt=0.0, le=10000.0)

    @model_validator(mode="after")
    def _alt_order(self) -> LimitsSection:
        if self.geofence_max_alt_m <= self.geofence_min_alt_m:
            raise MissionFieldError(
                "limits.geofence_max_alt_m",
                f"{self.geofence_max_alt_m:g} m is not above geofence_min_alt_m "
                f"{self.geofence_min_alt_m:g} m",
                "make geofence_max_alt_m > geofence_min_alt_m",
            )
        return self


class PhasesSection(_Section):
    takeoff_alt_m: float = Field(0.0, ge=0.0, le=10000.0)
    start_tolerance_m: float = Field(0.3, gt=0.0, le=10.0)
    start_settle_s: float = Field(2.0, ge=0.0, le=60.0)
    connect_timeout_s: float = Field(30.0, gt=0.0, le=3600.0)
    # 60 s: a real ArduCopter started with its companion needs ~41 s for its EKF3 position
    healthy_timeout_s: float = Field(60.0, gt=0.0, le=3600.0)
    takeoff_timeout_s: float = Field(30.0, gt=0.0, le=3600.0)
    barrier_timeout_s: float = Field(60.0, gt=0.0, le=3600.0)
    hold_s: float = Field(5.0, ge=0.0, le=3600.0)
    converged_distance_tol: float = Field(0.01, gt=0.0, le=0.5)
    converged_volume_tol: float = Field(0.02, gt=0.0, le=0.5)
    converged_distance_tol_m: float = Field(0.3, ge=0.0, le=100.0)
    converged_volume_tol_m: float = Field(0.3, ge=0.0, le=100.0)
    converged_filter_s: float = Field(1.0, ge=0.0, le=60.0)
    land_timeout_s: float = Field(60.0, gt=0.0, le=3600.0)
    land_mode: Literal["formation", "direct"] = "formation"
    land_descent_speed_mps: float = Field(0.7, gt=0.0, le=2.0)
    land_handover_alt_m: float = Field(1.0, ge=0.3, le=20.0)
    land_descent_timeout_s: float = Field(60.0, gt=0.0, le=3600.0)
    # SIGTERM/SIGHUP/SIGINT to `companion run` with the vehicle airborne: autopilot Hold or Land
    on_signal: Literal["hold", "land"] = "hold"


class MotionSection(_Section):
    velocity_mps: list[Coord] = _vec3([0.0, 0.0, 0.0])


class TransportSection(_Section):
    prefix: str = Field("formation", pattern=_PREFIX_RE)
    mode: Literal["peer", "client"] = "peer"
    base_port: int = Field(7447, ge=1024, le=65535)
    endpoints: list[str] = Field(default_factory=list)
    multicast_interface: str = ""
    lease_ms: int = Field(1000, ge=100, le=60000)
    stale_after_ms: int = Field(250, ge=10, le=60000)
    lost_after_ms: int = Field(1000, ge=10, le=600000)
    # operator commands: accepted within this of the receiver's clock, once per nonce
    command_window_ms: int = Field(5000, ge=100, le=600000)
    # far agents (not neighbours, tuple partners or within reach: companion/mesh/selection.py)
    # are received at this rate on agent/<id>/state/slow; 0 = every agent at the full rate
    far_rate_hz: float = Field(5.0, ge=0.0, le=100.0)
    # authenticated mesh (docs/missions.md): "tls" = Zenoh over mutual TLS with the fleet's
    # certificates in keys_dir (relative to the mission file) + access control by identity
    security: Literal["none", "tls"] = "none"
    keys_dir: str = Field("keys", min_length=1)
    operators: list[str] = Field(default_factory=lambda: ["operator"], min_length=1)

    @field_validator("operators")
    @classmethod
    def _operator_names(cls, v: list[str]) -> list[str]:
        # the certificate common name and file stem of an operator (companion.mesh.security)
        for i, name in enumerate(v):
            if (not re.match(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$", name)
                    or name.startswith("agent-") or name == "ca"):
                raise MissionFieldError(
                    f"transport.operators[{i}]",
                    f"{name!r} is not an operator identity name",
                    "use 1-64 letters, digits, '_', '.', '-' (not 'ca', not 'agent-*')",
                )
        if len(set(v)) != len(v):
            raise MissionFieldError(
                "transport.operators", f"{v} repeats a name", "list every operator once"
            )
        return v

    @field_validator("endpoints")
    @classmethod
    def _locators(cls, v: list[str]) -> list[str]:
        for i, ep in enumerate(v):
            if not re.match(r"^[a-z-]+/\S+$", ep):
                raise MissionFieldError(
                    f"transport.endpoints[{i}]",
                    f"{ep!r} is not a Zenoh locator",
                    'write it as "tcp/HOST:PORT" (or udp/, tls/, quic/)',
                )
        return v

    @model_validator(mode="after")
    def _ages(self) -> TransportSection:
        if self.lost_after_ms < self.stale_after_ms:
            raise MissionFieldError(
                "transport.lost_after_ms",
                f"{self.lost_after_ms} ms is below stale_after_ms {self.stale_after_ms} ms",
                "make lost_after_ms >= stale_after_ms",
            )
        if self.mode == "client" and not self.endpoints:
            raise MissionFieldError(
                "transport.endpoints",
                "client mode needs at least one router endpoint",
                'add endpoints = ["tcp/ROUTER:7447"] or use mode = "peer"',
            )
        if self.security == "tls":
            if self.mode == "client":
                # a router relays every agent's messages under its own identity: the receivers'
                # access control (by certificate common name) needs direct peer links
                raise MissionFieldError(
                    "transport.mode",
                    'client mode (through a router) is not supported with security = "tls"',
                    'use mode = "peer" (direct links) or security = "none"',
                )
            for i, ep in enumerate(self.endpoints):
                if not ep.startswith("tls/"):
                    raise MissionFieldError(
                        f"transport.endpoints[{i}]",
                        f"{ep!r} is not a TLS locator but security is \"tls\"",
                        'write it as "tls/HOST:PORT" or set security = "none"',
                    )
        return self


class VehicleSection(_Section):
    autopilot: Literal["px4", "ardupilot"] = "px4"
    response: ResponseName = "ideal"
    estimate: Literal["auto", "none", "px4_ekf2", "ardupilot_ekf3"] = "auto"
    seed: int = Field(0, ge=0, le=999999, description="estimate-error seed")
    # emulator start-up/switch timing: "real" like the real autopilot, "fast" healthy at once,
    # "auto" = fast for the ideal response, real for any other (sim-bridge fly --timing)
    timing: Literal["auto", "real", "fast"] = "auto"


class AgentConfig(_Section):
    """One agent. ``start`` and ``spawn`` are always 3-float ENU lists after loading."""

    id: int = Field(ge=1, le=1_000_000)
    diameter_m: float = Field(0.5, gt=0.0, le=10.0)
    start: list[Coord] | None = _vec3()
    spawn: list[Coord] | None = _vec3()
    mavlink: str = ""

    @field_validator("mavlink")
    @classmethod
    def _url(cls, v: str) -> str:
        if v and not re.match(r"^[a-z][a-z0-9+.-]*:", v):
            raise ValueError("mavlink_url")
        return v


class EdgeTable(_Section):
    agents: list[int] = Field(min_length=2, max_length=2)
    distance_m: float = Field(gt=0.0, le=100000.0)


class VolumeTable(_Section):
    agents: list[int] = Field(min_length=4, max_length=4)
    volume_m3: float = Field(ge=-MAX_VOLUME_M3, le=MAX_VOLUME_M3)


class FormationSection(_Section):
    """Target formation: a shape (edges/volumes derived) or explicit constraint tables.

    ``edges``: ``"all"``, a list of ``[id, id]`` pairs (with ``shape``) or a list of
    ``{agents = [id, id], distance_m = d}`` tables (without ``shape``).
    ``volumes``: ``"auto"``, a list of ``[id, id, id, id]`` ordered tuples (with ``shape``) or
    a list of ``{agents = [...], volume_m3 = alpha}`` tables (without ``shape``).
    """

    shape: dict[str, list[Coord]] | None = None
    edges: Any = "all"
    volumes: Any = "auto"

    @field_validator("shape")
    @classmethod
    def _shape_points(cls, v: dict[str, list[float]] | None) -> dict[str, list[float]] | None:
        if v is None:
            return v
        for key, point in v.items():
            if not re.fullmatch(r"[1-9][0-9]*", key):
                raise MissionFieldError(
                    f'formation.shape."{key}"',
                    "shape keys must be agent ids",
                    'write the key as the agent id in quotes, e.g. "1" = [0.0, 0.0, 0.0]',
                )
            if len(point) != 3:
                raise MissionFieldError(
                    f'formation.shape."{key}"',
                    f"has {len(point)} coordinates",
                    "give exactly 3 numbers [x, y, z] (ENU metres)",
                )
        return v


# ---------------------------------------------------------------- the mission


class Mission(_Section):
    """A validated mission (see docs/missions.md). Built by :func:`load_mission`."""

    mission: MissionSection
    controller: ControllerSection = Field(default_factory=ControllerSection)
    limits: LimitsSection = Field(default_factory=LimitsSection)
    phases: PhasesSection = Field(default_factory=PhasesSection)
    motion: MotionSection = Field(default_factory=MotionSection)
    transport: TransportSection = Field(default_factory=TransportSection)
    vehicle: VehicleSection = Field(default_factory=VehicleSection)
    agents: list[AgentConfig] = Field(min_length=2, max_length=1000)
    formation: FormationSection

    _path: Path = PrivateAttr(default_factory=lambda: Path("<mission>"))
    _warnings: list[str] = PrivateAttr(default_factory=list)
    _edge_pairs: list[tuple[int, int]] | None = PrivateAttr(default=None)
    _edge_distances: list[float] | None = PrivateAttr(default=None)
    _volume_tuples: list[tuple[int, int, int, int]] | None = PrivateAttr(default=None)
    _volume_values: list[float] | None = PrivateAttr(default=None)
    _spec: Any = PrivateAttr(default=None)
    _report: Any = PrivateAttr(default=None)

    # ------------------------------------------------------------ public helpers

    @property
    def path(self) -> Path:
        """Path of the mission file (``<mission>`` if built from a dict or string)."""
        return self._path

    @property
    def warnings(self) -> list[str]:
        """Warnings found while loading (spawn separation, low starts, ...), one line each."""
        return list(self._warnings)

    @property
    def ids(self) -> tuple[int, ...]:
        """Agent ids in index order."""
        return tuple(a.id for a in self.agents)

    def agent_index(self, agent_id: int) -> int:
        """0-based index of ``agent_id`` in the agent list; UserError if it does not exist."""
        for i, a in enumerate(self.agents):
            if a.id == agent_id:
                return i
        raise UserError(
            f"{self._path}: agents: no agent with id {agent_id}; "
            f"use one of {', '.join(str(i) for i in self.ids)}"
        )

    def agent(self, agent_id: int) -> AgentConfig:
        """The agent with id ``agent_id`` (UserError if it does not exist)."""
        return self.agents[self.agent_index(agent_id)]

    def mavlink_url(self, index: int) -> str:
        """MAVLink URL of agent ``index``: its ``mavlink`` field or udpin://0.0.0.0:(14540+i)."""
        url = self.agents[index].mavlink
        return url or f"udpin://0.0.0.0:{14540 + index}"

    def starts_enu_m(self):  # -> np.ndarray
        """(N, 3) start points, ENU metres, in agent index order."""
        import numpy as np

        return np.array([a.start for a in self.agents], dtype=float)

    def spawns_enu_m(self):  # -> np.ndarray
        """(N, 3) spawn points, ENU metres, in agent index order."""
        import numpy as np

        return np.array([a.spawn for a in self.agents], dtype=float)

    def shape_enu_m(self):  # -> np.ndarray | None
        """(N, 3) target shape points in agent index order, or None (explicit formation)."""
        import numpy as np

        if self.formation.shape is None:
            return None
        return np.array([self.formation.shape[str(i)] for i in self.ids], dtype=float)

    def gains(self):  # -> companion.formation.spec.Gains
        """The controller gains as a :class:`companion.formation.spec.Gains`."""
        from companion.formation.spec import Gains

        c = self.controller
        return Gains(
            k_a=c.k_a,
            k_r=c.k_r,
            k_v=c.k_v,
            k_d=c.k_d,
            volume_potential=c.volume_potential,
            huber_delta_m3=c.huber_delta_m3,
            barrier_epsilon_m=c.barrier_epsilon_m,
        )

    def formation_spec(self):  # -> companion.formation.spec.FormationSpec
        """Build and validate the :class:`FormationSpec`; UserError on a formation error.

        Cached: the spec is built once. ``validation_report()`` gives the report (warnings,
        rigidity, realisability).
        """
        if self._spec is None:
            from companion.formation.validation import validate

            spec = self._build_spec()
            report = validate(spec, self.gains())
            errors = list(getattr(report, "errors", []))
            if errors:
                raise UserError(
                    f"{self._path}: formation: {_one_line(errors[0])}"
                    + ("" if ";" in errors[0] else "; fix the [formation] section")
                    + (f" (and {len(errors) - 1} more)" if len(errors) > 1 else "")
                )
            self._spec = spec
            self._report = report
        return self._spec

    def validation_report(self):  # -> companion.formation.spec.ValidationReport
        """The formation ValidationReport (builds the spec if needed)."""
        self.formation_spec()
        return self._report

    def edge_list(self) -> list[tuple[int, int]] | None:
        """Explicit edge pairs (ids) as given, or None for ``edges = "all"``."""
        return None if self._edge_pairs is None else list(self._edge_pairs)

    def volume_list(self) -> list[tuple[int, int, int, int]] | None:
        """Explicit volume tuples (ids, ordered) as given, or None for ``volumes = "auto"``."""
        return None if self._volume_tuples is None else list(self._volume_tuples)

    # ------------------------------------------------------------ internals

    def _build_spec(self):
        from companion.formation import spec as fspec

        ids = self.ids
        diameters = [a.diameter_m for a in self.agents]
        rr = self.controller.repulsion_range_m or None
        try:
            if self.formation.shape is not None:
                return fspec.FormationSpec.from_shape(
                    ids,
                    diameters,
                    self.shape_enu_m(),
                    edges="all" if self._edge_pairs is None else list(self._edge_pairs),
                    volumes="auto" if self._volume_tuples is None else list(self._volume_tuples),
                    repulsion_range_m=rr,
                )
            edges = list(zip(self._edge_pairs or [], self._edge_distances or [], strict=True))
            vols = list(zip(self._volume_tuples or [], self._volume_values or [], strict=True))
            return fspec.FormationSpec.from_constraints(
                ids, diameters, edges, vols, repulsion_range_m=rr
            )
        except UserError:
            raise
        except (ValueError, TypeError, KeyError, IndexError) as exc:
            where = getattr(exc, "where", "")
            item = getattr(exc, "item", None)
            field = {
                "edges": "formation.edges",
                "volumes": "formation.volumes",
                "shape": "formation.shape",
                "repulsion_range": "controller.repulsion_range_m",
                "diameters": "agents",
                "ids": "agents",
            }.get(where, "formation")
            if item is not None and field.startswith("formation.") and field != "formation.shape":
                field += f"[{item}]"
            elif item is not None and field == "agents":
                field += f"[{item}]." + ("diameter_m" if where == "diameters" else "id")
            msg = _one_line(str(exc))
            if ";" not in msg:
                msg += "; fix the mission file"
            raise UserError(f"{self._path}: {field}: {msg}") from None

    @model_validator(mode="after")
    def _cross_checks(self) -> Mission:
        self._warnings = []
        self._check_ids()
        self._parse_formation()
        self._resolve_points()
        self._check_points()
        self._check_misc()
        return self

    def _check_ids(self) -> None:
        seen: dict[int, int] = {}
        for i, a in enumerate(self.agents):
            if a.id in seen:
                raise MissionFieldError(
                    f"agents[{i}].id",
                    f"duplicate id {a.id} (also agents[{seen[a.id]}])",
                    "give every agent a unique positive id",
                )
            seen[a.id] = i

    def _ref(self, path: str, ids: Sequence[int]) -> None:
        known = set(self.ids)
        for v in ids:
            if v not in known:
                raise MissionFieldError(
                    path,
                    f"agent id {v} does not exist",
                    f"use one of the [[agents]] ids {', '.join(str(i) for i in self.ids)}",
                )

    def _parse_formation(self) -> None:
        f = self.formation
        ids = self.ids
        if f.shape is not None:
            for key in f.shape:
                self._ref(f'formation.shape."{key}"', [int(key)])
            missing = [i for i in ids if str(i) not in f.shape]
            if missing:
                raise MissionFieldError(
                    "formation.shape",
                    f"no target point for agent id {missing[0]}",
                    f'add "{missing[0]}" = [x, y, z] to formation.shape',
                )
        shape = f.shape is not None

        # ---- edges
        e = f.edges
        if isinstance(e, str):
            if e != "all":
                raise MissionFieldError(
                    "formation.edges", f"{e!r} is not allowed", 'use "all" or a list of pairs'
                )
            if not shape:
                raise MissionFieldError(
                    "formation.edges",
                    '"all" needs formation.shape to take the distances from',
                    "add formation.shape or give [[formation.edges]] tables with "
                    "agents = [i, j] and distance_m",
                )
            self._edge_pairs = None
        elif isinstance(e, list):
            if not e:
                raise MissionFieldError(
                    "formation.edges", "is empty", 'give at least one edge or use "all"'
                )
            pairs: list[tuple[int, int]] = []
            dists: list[float] = []
            for k, item in enumerate(e):
                path = f"formation.edges[{k}]"
                if shape:
                    pair = _int_list(item, 2, path, "an [id, id] pair")
                else:
                    table = _table(
                        item, EdgeTable, path, "a table {agents = [i, j], distance_m = d}"
                    )
                    pair = table.agents
                    dists.append(table.distance_m)
                self._ref(path, pair)
                if pair[0] == pair[1]:
                    raise MissionFieldError(
                        path, f"joins agent {pair[0]} to itself", "use two different agent ids"
                    )
                a, b = sorted(pair)
                if (a, b) in pairs:
                    raise MissionFieldError(
                        path, f"duplicate edge {a}-{b}", "list every edge once"
                    )
                pairs.append((a, b))
            self._edge_pairs = pairs
            self._edge_distances = None if shape else dists
        else:
            raise MissionFieldError(
                "formation.edges",
                f"expected \"all\" or an array, got {_toml_type(e)}",
                'use edges = "all" or a list of pairs',
            )

        # ---- volumes
        v = f.volumes
        if isinstance(v, str):
            if v != "auto":
                raise MissionFieldError(
                    "formation.volumes", f"{v!r} is not allowed", 'use "auto" or a list of tuples'
                )
            if not shape:
                raise MissionFieldError(
                    "formation.volumes",
                    '"auto" needs formation.shape to take the volumes from',
                    "add [[formation.volumes]] tables with agents = [i, j, k, m] and volume_m3 "
                    "(or volumes = [] for none)",
                )
            self._volume_tuples = None
        elif isinstance(v, list):
            tuples: list[tuple[int, int, int, int]] = []
            vals: list[float] = []
            sets: list[frozenset[int]] = []
            for k, item in enumerate(v):
                path = f"formation.volumes[{k}]"
                if shape:
                    tup = _int_list(item, 4, path, "an ordered [id, id, id, id] tuple")
                else:
                    table = _table(
                        item, VolumeTable, path, "a table {agents = [i, j, k, m], volume_m3 = a}"
                    )
                    tup = table.agents
                    vals.append(table.volume_m3)
                self._ref(path, tup)
                if len(set(tup)) != 4:
                    raise MissionFieldError(
                        path, f"repeats an agent id in {list(tup)}", "use four different agent ids"
                    )
                s = frozenset(tup)
                if s in sets:
                    raise MissionFieldError(
                        path,
                        f"duplicate volume tuple {list(tup)} (same four agents as "
                        f"formation.volumes[{sets.index(s)}])",
                        "list every tuple of four agents once",
                    )
                sets.append(s)
                tuples.append((tup[0], tup[1], tup[2], tup[3]))
            self._volume_tuples = tuples
            self._volume_values = None if shape else vals
        else:
            raise MissionFieldError(
                "formation.volumes",
                f"expected \"auto\" or an array, got {_toml_type(v)}",
                'use volumes = "auto" or a list of tuples',
            )

    def _resolve_points(self) -> None:
        n = len(self.agents)
        shape = self.formation.shape
        lift = 0.0
        if shape is not None:
            lift = DEFAULT_START_ALT_M - min(p[2] for p in shape.values())
        cols = max(1, math.ceil(math.sqrt(n)))
        for i, a in enumerate(self.agents):
            if a.start is None:
                if a.spawn is not None:
                    a.start = [a.spawn[0], a.spawn[1], a.spawn[2] + DEFAULT_START_ALT_M]
                elif shape is not None:
                    p = shape[str(a.id)]
                    a.start = [float(p[0]), float(p[1]), float(p[2]) + lift]
                else:
                    a.start = [
                        DEFAULT_GRID_SPACING_M * (i % cols),
                        DEFAULT_GRID_SPACING_M * (i // cols),
                        DEFAULT_START_ALT_M,
                    ]
            if a.spawn is None:
                a.spawn = [a.start[0], a.start[1], 0.0]
            a.start = [float(x) for x in a.start]
            a.spawn = [float(x) for x in a.spawn]

    def _check_points(self) -> None:
        lim = self.limits
        ag = self.agents
        for i, a in enumerate(ag):
            sx, sy, sz = a.start
            if sz <= 0.0:
                raise MissionFieldError(
                    f"agents[{i}].start",
                    f"z = {sz:g} m is not above the ground (ENU z up)",
                    f"give a start altitude z >= {MIN_SAFE_START_ALT_M:g} m",
                )
            if sz < lim.geofence_min_alt_m or sz > lim.geofence_max_alt_m:
                raise MissionFieldError(
                    f"agents[{i}].start",
                    f"z = {sz:g} m is outside the geofence altitudes "
                    f"[{lim.geofence_min_alt_m:g}, {lim.geofence_max_alt_m:g}] m",
                    "move the start or widen limits.geofence_min_alt_m/geofence_max_alt_m",
                )
            for name, p in (("start", a.start), ("spawn", a.spawn)):
                if math.hypot(p[0], p[1]) > lim.geofence_radius_m:
                    raise MissionFieldError(
                        f"agents[{i}].{name}",
                        f"{math.hypot(p[0], p[1]):.1f} m from the origin is outside the geofence "
                        f"radius {lim.geofence_radius_m:g} m",
                        "move it closer to the origin or raise limits.geofence_radius_m",
                    )
            if a.spawn[2] >= sz:
                raise MissionFieldError(
                    f"agents[{i}].spawn",
                    f"z = {a.spawn[2]:g} m is not below the start (z = {sz:g} m)",
                    "put the spawn on the ground below the start",
                )
            if sz < MIN_SAFE_START_ALT_M:
                self._warnings.append(
                    f"agents[{i}].start: z = {sz:g} m is below the safe start altitude "
                    f"{MIN_SAFE_START_ALT_M:g} m"
                )
            if self.phases.takeoff_alt_m > 0 and self.phases.takeoff_alt_m > lim.geofence_max_alt_m:
                raise MissionFieldError(
                    "phases.takeoff_alt_m",
                    f"{self.phases.takeoff_alt_m:g} m is above limits.geofence_max_alt_m",
                    "lower takeoff_alt_m or raise geofence_max_alt_m",
                )
        for i in range(len(ag)):
            for j in range(i + 1, len(ag)):
                c = 0.5 * (ag[i].diameter_m + ag[j].diameter_m)
                r = math.dist(ag[i].start, ag[j].start)
                if r <= c + lim.collision_margin_m:
                    raise MissionFieldError(
                        f"agents[{j}].start",
                        f"{r:.3f} m from agents[{i}].start, within the collision distance "
                        f"c = {c:g} m (+ margin {lim.collision_margin_m:g} m)",
                        "move the start points apart",
                    )
                h = math.hypot(ag[i].spawn[0] - ag[j].spawn[0], ag[i].spawn[1] - ag[j].spawn[1])
                if h <= c:
                    raise MissionFieldError(
                        f"agents[{j}].spawn",
                        f"{h:.3f} m horizontally from agents[{i}].spawn, the vehicles overlap on "
                        f"the ground (c = {c:g} m)",
                        f"place spawn points at least {MIN_SPAWN_SEPARATION_M:g} m apart",
                    )
                if h < MIN_SPAWN_SEPARATION_M:
                    self._warnings.append(
                        f"agents[{j}].spawn: only {h:.2f} m horizontally from agents[{i}].spawn "
                        f"(ids {ag[j].id}, {ag[i].id}); keep spawns >= "
                        f"{MIN_SPAWN_SEPARATION_M:g} m apart (set spawn explicitly)"
                    )

    def _check_misc(self) -> None:
        v = self.motion.velocity_mps
        speed = math.sqrt(sum(x * x for x in v))
        if speed > self.limits.max_speed_mps:
            raise MissionFieldError(
                "motion.velocity_mps",
                f"speed {speed:g} m/s exceeds limits.max_speed_mps {self.limits.max_speed_mps:g}",
                "lower the reference velocity",
            )
        n = len(self.agents)
        if self.transport.base_port + n - 1 > 65535:
            raise MissionFieldError(
                "transport.base_port",
                f"{self.transport.base_port} + {n - 1} agents exceeds port 65535",
                "use a lower base_port",
            )


# ---------------------------------------------------------------- loading


def load_mission(path: str | Path) -> Mission:
    """Read, parse and validate the mission file at ``path``.

    Raises :class:`UserError` (one line: ``<file>: <field.path>: <problem>; <fix>``) for an
    unreadable file, a TOML syntax error, a schema error or an inconsistent mission.
    The formation itself (rigidity, realisability, d_ij > c_ij) is checked by
    ``formation_spec()``, which ``companion check`` and ``companion simulate`` call.
    """
    p = Path(path)
    try:
        if p.is_file() and p.stat().st_size > MAX_FILE_BYTES:
            raise UserError(
                f"{p}: the file is {p.stat().st_size} bytes, above the {MAX_FILE_BYTES} byte "
                "limit of a mission file; give a mission .toml file"
            )
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(f"{p}: file not found; check the mission file path") from None
    except IsADirectoryError:
        raise UserError(f"{p}: is a directory; give a mission .toml file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{p}: cannot read the file ({exc}); check the path") from None
    return parse_mission(text, p)


def parse_mission(text: str, source: str | Path = "<mission>") -> Mission:
    """Parse mission TOML ``text``; ``source`` names it in error messages.

    Arrays or inline tables nested deeper than :data:`MAX_TOML_NESTING` are refused before
    parsing (the TOML parser recurses per level), as is text above :data:`MAX_FILE_BYTES`.
    """
    if len(text) > MAX_FILE_BYTES:
        raise UserError(
            f"{source}: the text is {len(text)} characters, above the {MAX_FILE_BYTES} limit "
            "of a mission file; give a mission .toml file"
        )
    _check_nesting(text, source)
    try:
        data = tomllib.loads(text)
    except RecursionError:
        raise UserError(
            f"{source}: arrays or inline tables are nested too deep to parse; a mission needs "
            f"at most 2 levels (e.g. edges = [[1, 2]]), nest at most {MAX_TOML_NESTING}"
        ) from None
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        m = re.search(r"\(at line (\d+), column (\d+)\)", msg)
        where = f"line {m.group(1)}, column {m.group(2)}" if m else "end of file"
        problem = re.sub(r"\s*\(at line \d+, column \d+\)", "", msg)
        problem = re.sub(r"\s*\(at end of document\)", "", problem)
        raise UserError(
            f"{source}: {where}: invalid TOML: {problem}; fix the syntax there"
        ) from None
    return mission_from_dict(data, source)


_OPENERS = re.compile(r"(?:[\[{][ \t\r\n]*){" + str(MAX_TOML_NESTING + 1) + ",}")


def _check_nesting(text: str, source: str | Path) -> None:
    """UserError naming the line of a run of more than MAX_TOML_NESTING opening brackets."""
    m = _OPENERS.search(text)
    if m is None:
        return
    line_no = text.count("\n", 0, m.start()) + 1
    line = text[text.rfind("\n", 0, m.start()) + 1 : m.start()]
    key = line.split("=", 1)[0].strip() if "=" in line else ""
    field = f"`{key[:40]}`" if key else "a value"
    raise UserError(
        f"{source}: line {line_no}: {field} nests arrays or inline tables more than "
        f"{MAX_TOML_NESTING} deep; a mission needs at most 2 levels (e.g. edges = [[1, 2]])"
    )


def _deep_path(data: Any, limit: int = MAX_TOML_NESTING) -> str | None:
    """The dotted path of the first value nested deeper than ``limit`` (iterative), or None."""
    stack: list[tuple[Any, tuple[Any, ...]]] = [(data, ())]
    while stack:
        value, loc = stack.pop()
        if len(loc) > limit:
            return _path_str(loc)
        if isinstance(value, dict):
            stack.extend((v, (*loc, k)) for k, v in value.items())
        elif isinstance(value, list):
            stack.extend((v, (*loc, i)) for i, v in enumerate(value))
    return None


def mission_from_dict(data: dict[str, Any], source: str | Path = "<mission>") -> Mission:
    """Validate a mission given as a dict (the parsed TOML); ``source`` names it in errors."""
    if not isinstance(data, dict):
        raise UserError(f"{source}: a mission is a TOML document (a table); see docs/missions.md")
    deep = _deep_path(data)
    if deep is not None:
        raise UserError(
            f"{source}: {deep}: nested more than {MAX_TOML_NESTING} levels deep; "
            "a mission needs at most 2 levels (e.g. edges = [[1, 2]])"
        )
    try:
        m = Mission.model_validate(data)
    except ValidationError as exc:
        raise UserError(f"{source}: {_format_pydantic(exc)}") from None
    except MissionFieldError as exc:
        raise UserError(f"{source}: {exc}") from None
    m._path = Path(source) if not isinstance(source, Path) else source
    return m


# ---------------------------------------------------------------- error formatting


def _one_line(s: str) -> str:
    return " ".join(s.split())


def _toml_type(v: Any) -> str:
    if isinstance(v, bool):
        return f"boolean {str(v).lower()}"
    if isinstance(v, int):
        return f"integer {v}"
    if isinstance(v, float):
        return f"float {v:g}"
    if isinstance(v, str):
        return f"string {v!r}"
    if isinstance(v, list):
        return "an array"
    if isinstance(v, dict):
        return "a table"
    return type(v).__name__


_KIND = {
    "float_type": "a number",
    "int_type": "an integer",
    "string_type": "a string",
    "bool_type": "true or false",
    "list_type": "an array",
    "dict_type": "a table",
    "model_type": "a table",
    "model_attributes_type": "a table",
}


def _path_str(loc: Sequence[Any]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif isinstance(part, str) and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", part):
            out += ("." if out else "") + part
        else:
            out += ("." if out else "") + f'"{part}"'
    return out or "(top level)"


def _model_at(
    loc: Sequence[Any], root: type[BaseModel] | None = None
) -> type[BaseModel] | None:
    """The pydantic model class that holds the field at ``loc`` (for listing known fields)."""
    model: Any = root or Mission
    for part in loc:
        if isinstance(part, int):
            continue
        field = model.model_fields.get(part) if model else None
        if field is None:
            return None
        ann = field.annotation
        nxt = None
        for cand in (ann, *getattr(ann, "__args__", ())):
            if isinstance(cand, type) and issubclass(cand, BaseModel):
                nxt = cand
                break
            for sub in getattr(cand, "__args__", ()):
                if isinstance(sub, type) and issubclass(sub, BaseModel):
                    nxt = sub
        model = nxt
        if model is None:
            return None
    return model


def _format_pydantic(exc: ValidationError, root: type[BaseModel] | None = None) -> str:
    """One line ``<field.path>: <problem>; <fix>`` from the first pydantic error."""
    # Specific problems (unknown field, wrong type, range) before missing ones: a typo then
    # reads "unknown field ...; did you mean ..." rather than "missing".
    errors = sorted(exc.errors(), key=lambda e: e["type"] == "missing")
    er = errors[0]
    loc = er["loc"]
    path = _path_str(loc)
    typ = er["type"]
    ctx = er.get("ctx") or {}
    inp = er.get("input")
    more = f" (and {len(errors) - 1} more problems)" if len(errors) > 1 else ""
    if typ == "missing":
        if len(loc) == 1 and loc[0] == "agents":
            line = "required field is missing; add [[agents]] tables with id = 1, 2, ..."
        elif len(loc) == 1 and loc[0] in ("mission", "formation"):
            line = f"required section is missing; add a [{loc[0]}] section (see docs/missions.md)"
        else:
            line = f"required field is missing; add `{loc[-1]} = ...` (see docs/missions.md)"
    elif typ == "extra_forbidden":
        model = _model_at(loc[:-1], root)
        known = sorted(model.model_fields) if model else []
        hint = difflib.get_close_matches(str(loc[-1]), known, n=1)
        fix = f"did you mean `{hint[0]}`?" if hint else "remove it"
        if known:
            fix += f" (known fields: {', '.join(known)})"
        line = f"unknown field; {fix}"
    elif typ in _KIND:
        line = f"expected {_KIND[typ]}, got {_toml_type(inp)}; write {_KIND[typ]}"
    elif typ == "finite_number":
        line = f"{inp} is not a finite number; write a finite number"
    elif typ in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        op = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<",
              "less_than_equal": "<="}[typ]
        bound = next(iter(ctx.values()))
        line = f"{inp} is out of range; use a value {op} {bound:g}"
        if loc and isinstance(loc[-1], int) and abs(bound) == MAX_COORD_M:
            line = (f"{inp:g} m is out of range; coordinates are metres within "
                    f"+-{MAX_COORD_M:g} of the origin")
        model = _model_at(loc[:-1], root)
        if model is not None and isinstance(loc[-1], str) and loc[-1] in model.model_fields:
            rng = _range_text(model.model_fields[loc[-1]], str(loc[-1]))
            if rng:
                line = f"{inp} is out of range; use {rng}"
    elif typ == "literal_error":
        line = f"{inp!r} is not allowed; use {ctx.get('expected')}"
    elif typ in ("too_short", "too_long"):
        n = ctx.get("min_length") if typ == "too_short" else ctx.get("max_length")
        actual = ctx.get("actual_length")
        if path.endswith(("start", "spawn", "velocity_mps")):
            line = f"has {actual} items; give exactly 3 numbers [x, y, z] (ENU)"
        elif path == "agents":
            line = f"has {actual} agents; a formation needs 2 to 1000 [[agents]]"
        else:
            line = f"has {actual} items; give {'at least' if typ == 'too_short' else 'at most'} {n}"
    elif typ == "string_pattern_mismatch":
        if path.endswith("prefix"):
            line = f"{inp!r} is not a valid Zenoh key prefix; use letters, digits, _ . - and /"
        else:
            line = (f"{inp!r} is not a valid name; use 1-64 letters, digits, _ . - "
                    "(it is part of Zenoh keys)")
    elif typ == "value_error" and "mavlink_url" in er.get("msg", ""):
        line = (f"{inp!r} is not a MAVLink URL; use e.g. \"udpin://0.0.0.0:14540\" "
                "or \"\" for the default")
    else:
        line = f"{_one_line(er.get('msg', typ))}; see docs/missions.md"
    return f"{path}: {line}{more}"


def _range_text(field: Any, name: str) -> str:
    """``0 < k_a <= 100`` from a field's ge/gt/le/lt constraints ("" if none)."""
    lo = hi = ""
    for m in field.metadata:
        if getattr(m, "ge", None) is not None:
            lo = f"{m.ge:g} <= "
        if getattr(m, "gt", None) is not None:
            lo = f"{m.gt:g} < "
        if getattr(m, "le", None) is not None:
            hi = f" <= {m.le:g}"
        if getattr(m, "lt", None) is not None:
            hi = f" < {m.lt:g}"
    return f"{lo}{name}{hi}" if (lo or hi) else ""


def _int_list(item: Any, n: int, path: str, what: str) -> list[int]:
    if (
        not isinstance(item, list)
        or len(item) != n
        or not all(isinstance(x, int) and not isinstance(x, bool) for x in item)
    ):
        got = _toml_type(item)
        if isinstance(item, list):
            got = f"{item!r}"
        raise MissionFieldError(path, f"expected {what} of agent ids, got {got}", f"write {what}")
    return list(item)


def _table(item: Any, model: type[BaseModel], path: str, what: str) -> Any:
    if not isinstance(item, dict):
        raise MissionFieldError(
            path,
            f"expected {what}, got {_toml_type(item) if not isinstance(item, list) else item}",
            "without formation.shape every edge/volume needs its value "
            "([[formation.edges]] agents = [i, j] distance_m = d)",
        )
    try:
        return model.model_validate(item)
    except ValidationError as exc:
        sub = _format_pydantic(exc, model)
        return _raise_sub(path, sub)


def _raise_sub(path: str, sub: str) -> Any:
    field, _, rest = sub.partition(": ")
    problem, _, fix = rest.partition("; ")
    raise MissionFieldError(f"{path}.{field}", problem, fix or "see docs/missions.md")
