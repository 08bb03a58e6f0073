"""Mission files: loading, defaults, and one clear error line for every bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.config import (
    DEFAULT_START_ALT_M,
    Mission,
    load_mission,
    parse_mission,
)
from companion.errors import UserError

REPO = Path(__file__).resolve().parent.parent
CONFIGS = sorted((REPO / "configs").glob("*.toml"))

MINIMAL = """
[mission]
name = "mini"

[[agents]]
id = 1
[[agents]]
id = 2
[[agents]]
id = 3
[[agents]]
id = 4

[formation]
shape = { "1" = [0.0, 0.0, 0.0], "2" = [2.0, 0.0, 0.0], "3" = [1.0, 1.7320508, 0.0], "4" = [1.0, 0.5773503, 1.6329932] }
"""  # noqa: E501


def err(text: str, name: str = "m.toml") -> str:
    with pytest.raises(UserError) as exc:
        parse_mission(text, name)
    msg = str(exc.value)
    assert "\n" not in msg
    assert exc.value.exit_code == 2
    return msg


def with_agent_line(line: str, agent: int = 4) -> str:
    return MINIMAL.replace(f"id = {agent}\n", f"id = {agent}\n{line}\n", 1)


def before(section_text: str) -> str:
    return section_text + "\n" + MINIMAL


# ------------------------------------------------------------------ good files


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_shipped_configs_load_and_build_a_valid_spec(path: Path) -> None:
    m = load_mission(path)
    spec = m.formation_spec()
    assert spec.n == len(m.agents) and spec.ids == m.ids
    assert all(len(a.start) == 3 and len(a.spawn) == 3 for a in m.agents)
    assert all(a.start[2] >= 2.0 for a in m.agents)  # starts >= 2 m above ground
    assert m.warnings == []  # spawns >= 2 m apart, starts high enough
    assert len(spec.volumes) >= 1


def test_required_configs_are_shipped() -> None:
    names = {p.name for p in CONFIGS}
    assert {"paper_tetrahedron.toml", "bipyramid5.toml", "octahedron6.toml"} <= names
    big = [load_mission(p) for p in CONFIGS if len(load_mission(p).agents) >= 10]
    assert big, "a mission with 10+ agents"
    spec = big[0].formation_spec()
    assert not spec.is_edge[~np.eye(spec.n, dtype=bool)].all()  # some non-neighbours


def test_paper_mission_is_the_paper_scenario() -> None:
    m = load_mission(REPO / "configs" / "paper_tetrahedron.toml")
    spec = m.formation_spec()
    g = m.gains()
    assert (g.k_a, g.k_r, g.k_v, g.k_d) == (1.0, 1.0, 2.0, 2.0)
    assert np.allclose(spec.distances_m, 2.0, atol=1e-6)
    assert np.allclose(spec.diameters_m, 0.5)
    assert spec.volumes.tolist() == [[0, 1, 2, 3]]
    assert spec.volumes_m3[0] == pytest.approx(8 / (6 * np.sqrt(2)), abs=1e-6)
    sp = m.spawns_enu_m()
    for i in range(4):
        for j in range(i + 1, 4):
            assert np.hypot(*(sp[i, :2] - sp[j, :2])) >= 2.0
    assert np.all(sp[:, 2] == 0.0)


def test_minimal_mission_defaults_and_layout() -> None:
    m = parse_mission(MINIMAL, "mini.toml")
    assert isinstance(m, Mission) and m.path == Path("mini.toml")
    assert m.mission.origin.lat == pytest.approx(47.397742)
    assert m.mission.rate_hz == 50.0 and m.mission.duration_s == 60.0
    assert m.controller.k_v == 2.0 and m.controller.volume_potential == "quadratic"
    assert m.limits.max_accel_mps2 == 4.0 and m.limits.geofence_max_alt_m == 40.0
    assert m.phases.converged_distance_tol == 0.01 and m.phases.hold_s == 5.0
    assert m.phases.converged_volume_tol == 0.02
    assert m.phases.converged_distance_tol_m == 0.3 and m.phases.converged_volume_tol_m == 0.3
    assert m.phases.converged_filter_s == 1.0
    assert m.motion.velocity_mps == [0.0, 0.0, 0.0]
    assert m.transport.base_port == 7447 and m.transport.mode == "peer"
    assert m.vehicle.autopilot == "px4" and m.vehicle.response == "ideal"
    assert m.agents[0].diameter_m == 0.5 and m.agents[0].mavlink == ""
    assert m.agent_index(3) == 2
    assert m.mavlink_url(2) == "udpin://0.0.0.0:14542"
    # start default: the shape lifted so its lowest point is at DEFAULT_START_ALT_M
    assert m.agents[0].start == [0.0, 0.0, DEFAULT_START_ALT_M]
    assert m.agents[3].start[2] == pytest.approx(DEFAULT_START_ALT_M + 1.6329932)
    # spawn default: below the start
    assert m.agents[3].spawn == [m.agents[3].start[0], m.agents[3].start[1], 0.0]
    # the apex is above the base: its spawn is < 2 m from the others -> clear warnings
    assert any("agents[3].spawn" in w and "2 m apart" in w for w in m.warnings)
    g = m.gains()
    assert g.k_a == 1.0 and g.barrier_epsilon_m == 0.01


def test_start_from_spawn_and_explicit_formation_grid() -> None:
    m = parse_mission(with_agent_line("spawn = [5.0, 5.0, 0.0]"))
    assert m.agents[3].start == [5.0, 5.0, DEFAULT_START_ALT_M]
    explicit = """
[mission]
name = "pair"
[[agents]]
id = 7
[[agents]]
id = 9
[formation]
volumes = []
[[formation.edges]]
agents = [7, 9]
distance_m = 2.0
"""
    m = parse_mission(explicit)
    assert m.agents[0].start == [0.0, 0.0, DEFAULT_START_ALT_M]
    assert m.agents[1].start == [2.5, 0.0, DEFAULT_START_ALT_M]
    assert m.edge_list() == [(7, 9)]
    spec = m.formation_spec()
    assert spec.distances_m.tolist() == [2.0] and spec.target_enu_m is None


def test_agent_index_unknown_id_is_a_user_error() -> None:
    m = parse_mission(MINIMAL, "mini.toml")
    with pytest.raises(UserError, match=r"^mini.toml: agents: no agent with id 9; use one of"):
        m.agent_index(9)


# ------------------------------------------------------------------ bad files


def test_file_not_found(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="nope.toml: file not found; check"):
        load_mission(tmp_path / "nope.toml")


def test_toml_syntax_error_has_line_and_column(tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text('[mission]\nname = "x"\nrate_hz = = 5\n')
    with pytest.raises(UserError) as exc:
        load_mission(p)
    assert str(exc.value).startswith(f"{p}: line 3, column 11: invalid TOML: ")
    assert "; fix the syntax there" in str(exc.value)


@pytest.mark.parametrize(
    "text, expected",
    [
        # missing fields / sections
        ("[mission]\n", "m.toml: mission.name: required field is missing; add `name = ...`"),
        (MINIMAL.replace("[formation]", "[formationx]"), "m.toml: formationx: unknown field"),
        (MINIMAL.split("[formation]")[0], "m.toml: formation: required section is missing; "
         "add a [formation] section"),
        ('[mission]\nname="a"\n[formation]\n', "m.toml: agents: required field is missing; "
         "add [[agents]] tables"),
        # unknown fields (with a suggestion)
        (before("[controller]\nk_vv = 1.0"), "m.toml: controller.k_vv: unknown field; did you "
         "mean `k_v`?"),
        (with_agent_line("diameter = 0.5"), "m.toml: agents[3].diameter: unknown field; did you "
         "mean `diameter_m`?"),
        # wrong types
        (MINIMAL.replace('name = "mini"', "name = 5"), "m.toml: mission.name: expected a "
         "string, got integer 5; write a string"),
        (before('[controller]\nk_a = "one"'), "m.toml: controller.k_a: expected a number, got "
         "string 'one'"),
        (before("[transport]\nbase_port = 7447.5"), "m.toml: transport.base_port: expected an "
         "integer, got float 7447.5"),
        (before("[controller]\nk_a = true"), "m.toml: controller.k_a: expected a number, got "
         "boolean true"),
        (with_agent_line("start = [1.0, 2.0]"), "m.toml: agents[3].start: has 2 items; give "
         "exactly 3 numbers"),
        # out of range
        (before("[mission]\nrate_hz = 5.0\n"), None),  # duplicate table: TOML error below
        (MINIMAL.replace('name = "mini"', 'name = "mini"\nrate_hz = 5.0'),
         "m.toml: mission.rate_hz: 5.0 is out of range; use 10 <= rate_hz <= 500"),
        (before("[controller]\nk_a = 0.0"), "m.toml: controller.k_a: 0.0 is out of range; use "
         "0 < k_a <= 100"),
        (before("[limits]\nmax_accel_mps2 = -1"), "m.toml: limits.max_accel_mps2: -1 is out of "
         "range"),
        (before("[phases]\nconverged_distance_tol_m = -0.1"),
         "m.toml: phases.converged_distance_tol_m: -0.1 is out of range; use "
         "0 <= converged_distance_tol_m <= 100"),
        (before("[phases]\nconverged_filter_s = 100"),
         "m.toml: phases.converged_filter_s: 100 is out of range"),
        (MINIMAL.replace('name = "mini"', 'name = "mini"\nduration_s = inf'),
         "m.toml: mission.duration_s: inf is not a finite number"),
        (before('[controller]\nvolume_potential = "huber"'), "m.toml: controller."
         "volume_potential: 'huber' is not allowed; use 'quadratic' or 'pseudo_huber'"),
        (before('[vehicle]\nautopilot = "betaflight"'), "m.toml: vehicle.autopilot: "
         "'betaflight' is not allowed; use 'px4' or 'ardupilot'"),
        (before('[vehicle]\nresponse = "sporty"'), "m.toml: vehicle.response: 'sporty' is not "
         "allowed; use 'ideal', 'realistic', 'px4_sih' or 'arducopter'"),
        (MINIMAL.replace('name = "mini"', 'name = "a/b"'), "m.toml: mission.name: 'a/b' is not "
         "a valid name"),
        (before("[limits]\ngeofence_min_alt_m = 50.0"), "m.toml: limits.geofence_max_alt_m: 40 m "
         "is not above geofence_min_alt_m 50 m"),
        (before("[transport]\nstale_after_ms = 500\nlost_after_ms = 100"),
         "m.toml: transport.lost_after_ms: 100 ms is below stale_after_ms 500 ms"),
        (before('[transport]\nendpoints = ["localhost:7447"]'), "m.toml: transport.endpoints[0]:"
         " 'localhost:7447' is not a Zenoh locator"),
        (before('[transport]\nmode = "client"'), "m.toml: transport.endpoints: client mode "
         "needs at least one router endpoint"),
        (before("[motion]\nvelocity_mps = [5.0, 0.0, 0.0]"), "m.toml: motion.velocity_mps: speed "
         "5 m/s exceeds limits.max_speed_mps 3"),
        (with_agent_line('mavlink = "14540"'), "m.toml: agents[3].mavlink: '14540' is not a "
         "MAVLink URL"),
        # agents
        (MINIMAL.replace("id = 4", "id = 3"), "m.toml: agents[3].id: duplicate id 3 (also "
         "agents[2]); give every agent a unique positive id"),
        (MINIMAL.replace("id = 4", "id = 0"), "m.toml: agents[3].id: 0 is out of range"),
        (with_agent_line("start = [1.0, 1.0, 0.0]"), "m.toml: agents[3].start: z = 0 m is not "
         "above the ground (ENU z up); give a start altitude z >= 2 m"),
        (with_agent_line("start = [1.0, 1.0, 45.0]"), "m.toml: agents[3].start: z = 45 m is "
         "outside the geofence altitudes [0.5, 40] m"),
        (with_agent_line("start = [200.0, 1.0, 5.0]"), "m.toml: agents[3].start: 200.0 m from "
         "the origin is outside the geofence radius 100 m"),
        (with_agent_line("start = [1.0, 1.0, 5.0]\nspawn = [1.0, 1.0, 6.0]"),
         "m.toml: agents[3].spawn: z = 6 m is not below the start"),
        (with_agent_line("start = [0.2, 0.0, 3.0]"), "m.toml: agents[3].start: 0.200 m from "
         "agents[0].start, within the collision distance c = 0.5 m"),
        (with_agent_line("spawn = [0.1, 0.1, 0.0]\nstart = [5.0, 5.0, 5.0]"),
         "m.toml: agents[3].spawn: 0.141 m horizontally from agents[0].spawn, the vehicles "
         "overlap on the ground"),
        # formation references
        (MINIMAL.replace('"4" = [', '"9" = ['), 'm.toml: formation.shape."9": agent id 9 does '
         "not exist; use one of the [[agents]] ids 1, 2, 3, 4"),
        (MINIMAL.replace(', "4" = [1.0, 0.5773503, 1.6329932]', ""), "m.toml: formation.shape: "
         'no target point for agent id 4; add "4" = [x, y, z]'),
        (MINIMAL.replace('"4" = [1.0, 0.5773503, 1.6329932]', '"4" = [1.0, 0.5]'),
         'm.toml: formation.shape."4": has 2 coordinates; give exactly 3 numbers'),
        (MINIMAL + "edges = [[1, 2], [2, 7]]", "m.toml: formation.edges[1]: agent id 7 does not "
         "exist; use one of the [[agents]] ids 1, 2, 3, 4"),
        (MINIMAL + "edges = [[1, 2], [2, 1]]", "m.toml: formation.edges[1]: duplicate edge 1-2"),
        (MINIMAL + "edges = [[3, 3]]", "m.toml: formation.edges[0]: joins agent 3 to itself"),
        (MINIMAL + "edges = [[1, 2, 3]]", "m.toml: formation.edges[0]: expected an [id, id] "
         "pair of agent ids, got [1, 2, 3]"),
        (MINIMAL + 'edges = "some"', "m.toml: formation.edges: 'some' is not allowed"),
        (MINIMAL + "volumes = [[1, 2, 3, 8]]", "m.toml: formation.volumes[0]: agent id 8 does "
         "not exist"),
        (MINIMAL + "volumes = [[1, 2, 3, 3]]", "m.toml: formation.volumes[0]: repeats an agent "
         "id in [1, 2, 3, 3]"),
        (MINIMAL + "volumes = [[1, 2, 3, 4], [2, 1, 3, 4]]", "m.toml: formation.volumes[1]: "
         "duplicate volume tuple [2, 1, 3, 4]"),
        # explicit formation without a shape
        ('[mission]\nname="a"\n[[agents]]\nid=1\n[[agents]]\nid=2\n[formation]\n',
         'm.toml: formation.edges: "all" needs formation.shape'),
        ('[mission]\nname="a"\n[[agents]]\nid=1\n[[agents]]\nid=2\n[formation]\nvolumes=[]\n'
         "[[formation.edges]]\nagents=[1,2]\n",
         "m.toml: formation.edges[0].distance_m: required field is missing"),
        ('[mission]\nname="a"\n[[agents]]\nid=1\n[[agents]]\nid=2\n[formation]\nvolumes=[]\n'
         "[[formation.edges]]\nagents=[1,2]\ndistance_m=2.0\nlength=3\n",
         "m.toml: formation.edges[0].length: unknown field; remove it (known fields: agents, "
         "distance_m)"),
    ],
)
def test_bad_mission_gives_one_line(text: str, expected: str | None) -> None:
    msg = err(text)
    if expected is None:
        assert msg.startswith("m.toml: line ") and "invalid TOML" in msg
    else:
        assert msg.startswith(expected), msg
    assert msg.count(": ") >= 2 and "; " in msg  # <file>: <field>: <problem>; <fix>


@pytest.mark.parametrize(
    "text, expected",
    [
        (MINIMAL.replace("id = 1\n", "id = 1\ndiameter_m = 4.0\nstart = [-5.0, -5.0, 5.0]\n"),
         "m.toml: formation: edge (1, 2): desired distance 2 m <= collision distance c = 2.25 m"),
        (MINIMAL.replace("1.6329932]", "0.0]") + "volumes = [[1, 2, 3, 4]]",
         "m.toml: formation: volume tuple (1, 2, 3, 4): alpha* = 0 m^3 is (nearly) zero"),
        (MINIMAL + "edges = [[1, 2], [2, 3], [3, 4], [1, 4]]",
         "m.toml: formation: constraints not rigid in 3-D"),
        (MINIMAL + "edges = [[1, 2], [3, 4]]\nvolumes = []",
         "m.toml: formation: distance graph not connected"),
    ],
)
def test_formation_errors_from_validate(text: str, expected: str) -> None:
    m = parse_mission(text, "m.toml")  # the file itself is fine
    with pytest.raises(UserError) as exc:
        m.formation_spec()
    msg = str(exc.value)
    assert msg.startswith(expected) and "\n" not in msg and "; " in msg, msg


def test_formation_warning_for_coplanar_shape() -> None:
    m = parse_mission(MINIMAL.replace("1.6329932]", "0.0]"), "m.toml")
    m.formation_spec()
    assert any("rigid" in w for w in m.validation_report().warnings)


def test_explicit_formation_unknown_id_in_volume_table() -> None:
    text = (
        '[mission]\nname="a"\n[[agents]]\nid=1\n[[agents]]\nid=2\n[formation]\n'
        "[[formation.edges]]\nagents=[1,2]\ndistance_m=2.0\n"
        "[[formation.volumes]]\nagents=[1,2,3,4]\nvolume_m3=0.9\n"
    )
    assert err(text).startswith("m.toml: formation.volumes[0]: agent id 3 does not exist")
