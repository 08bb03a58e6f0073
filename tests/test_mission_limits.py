"""Bad mission files (issue 11): one line naming file, field and fix, exit 2, no traceback;
bounded work for large formations (volumes = "auto", the loop's modal stability)."""

from __future__ import annotations

import itertools
import subprocess
import sys

import numpy as np
import pytest

from companion.config import MAX_COORD_M, load_mission, parse_mission
from companion.errors import UserError
from tests.conftest import REPO_ROOT

PAPER = REPO_ROOT / "configs" / "paper_tetrahedron.toml"
TEXT = PAPER.read_text(encoding="utf-8")


def refused(text: str) -> str:
    with pytest.raises(UserError) as exc:
        parse_mission(text, "m.toml")
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith("m.toml: ")
    return msg


def test_arrays_nested_500_deep_name_the_line_and_field():
    deep = "[" * 500 + "]" * 500
    msg = refused(TEXT.replace("duration_s = 60.0", f"duration_s = {deep}"))
    assert "`duration_s` nests arrays" in msg and "line " in msg


@pytest.mark.parametrize("value", ["1e308", "-1e308", "2e6"])
@pytest.mark.parametrize("where", ["start = [0.0, 0.0, 5.0]", "spawn = [-1.0, -1.0, 0.0]"])
def test_coordinates_beyond_the_bound_are_refused(where, value):
    field = where.split(" ")[0]
    msg = refused(TEXT.replace(where, f"{field} = [{value}, 0.0, 5.0]", 1))
    assert f"agents[0].{field}[0]" in msg and f"within +-{MAX_COORD_M:g}" in msg


@pytest.mark.parametrize("value", ["inf", "-inf", "nan"])
def test_non_finite_shape_coordinates_are_refused(value):
    text = TEXT.replace('"1" = [', f'"1" = [{value}, ', 1)
    text = text.replace(f'"1" = [{value}, 0.0, ', f'"1" = [{value}, ', 1)
    msg = refused(text)
    assert 'formation.shape."1"' in msg and "finite" in msg


def test_a_huge_shape_coordinate_is_refused_before_the_formation_is_built():
    msg = refused(TEXT.replace('"1" = [', '"1" = [1e308, ', 1).replace(
        '"1" = [1e308, 0.0, ', '"1" = [1e308, ', 1))
    assert 'formation.shape."1"[0]' in msg


def test_the_cli_prints_one_line_and_exits_2_for_a_deep_file(tmp_path):
    path = tmp_path / "deep.toml"
    path.write_text(TEXT.replace('"paper-tetrahedron"', "[" * 500 + "]" * 500, 1))
    r = subprocess.run([sys.executable, "-m", "companion", "check", str(path)],
                       capture_output=True, text=True, timeout=60, cwd=REPO_ROOT)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert str(path) in r.stderr


def lattice_mission(n: int, volumes: str | None) -> str:
    rng = np.random.default_rng(n)
    side = int(np.ceil(n ** (1 / 3)))
    g = int(np.ceil(np.sqrt(n)))
    lines = ['[mission]', 'name = "lattice"', '[limits]', 'geofence_radius_m = 1000.0',
             'geofence_max_alt_m = 200.0']
    for i in range(n):
        lines += ['[[agents]]', f'id = {i + 1}',
                  f'spawn = [{2.5 * (i % g)}, {2.5 * (i // g)}, 0.0]']
    pts = []
    for i in range(n):
        p = 3.0 * np.array([i % side, (i // side) % side, i // (side * side)])
        p += rng.uniform(-0.3, 0.3, 3)
        pts.append(f'"{i + 1}" = [{p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}]')
    lines += ['[formation]', 'shape = { ' + ', '.join(pts) + ' }']
    if volumes is not None:
        lines.append(f"volumes = {volumes}")
    return "\n".join(lines) + "\n"


def test_auto_volumes_cover_every_agent_with_a_bounded_number_of_tuples(tmp_path):
    from companion.formation.spec import AUTO_NEAREST

    n = 60  # C(60, 4) = 487 635 subsets would be enumerated before
    path = tmp_path / "m.toml"
    path.write_text(lattice_mission(n, None))
    spec = load_mission(path)._build_spec()
    tuples = np.asarray(spec.volumes)
    assert set(tuples.ravel().tolist()) == set(range(n))  # every agent in a tuple
    assert len(tuples) <= n
    # each tuple lies among one agent's nearest neighbours: a local, well-shaped tetrahedron
    x = np.asarray(spec.target_enu_m)
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    near = np.argsort(d, axis=1)[:, 1:AUTO_NEAREST + 1]
    for t in tuples:
        assert any(set(t) - {a} <= set(near[a].tolist()) for a in t), t
    assert np.all(np.abs(spec.volumes_m3) > 0.01 * 3.0**3 / (6 * np.sqrt(2)))


def test_auto_volumes_of_small_formations_are_unchanged():
    """Up to 12 agents every 4-subset is still a candidate (the shipped missions keep theirs)."""
    from companion.formation.spec import _auto_candidates

    x = np.random.default_rng(1).normal(size=(12, 3))
    assert len(_auto_candidates(x)) == len(list(itertools.combinations(range(12), 4)))


@pytest.mark.parametrize("name", ["cube8", "prism6", "octahedron6", "pyramid10"])
def test_the_modal_loop_stability_matches_the_full_state_matrix(name):
    from companion.control import stability as S
    from companion.control.setup import flight_setup

    m = load_mission(REPO_ROOT / "configs" / f"{name}.toml")
    fs = flight_setup(m)
    spec = m.formation_spec()
    K = S.stiffness_matrix(spec, fs.gains)
    D = S.damping_matrix(spec, fs.gains)

    def worst(e):
        e = e[np.abs(e) > S.RIGID_TOL]
        return len(e), float(np.min(-e.real / np.abs(e)))

    for kappa in (1.0, 0.5):
        n_full, z_full = worst(np.linalg.eigvals(S.loop_matrix(kappa * K, fs.loop)))
        n_mod, z_mod = worst(S.modal_eigenvalues(K, fs.loop, kappa))
        assert n_mod == n_full and z_mod == pytest.approx(z_full, abs=1e-6)  # exact: D = 0
        _, z_full = worst(np.linalg.eigvals(S.loop_matrix(kappa * K, fs.loop, kappa * D)))
        _, z_mod = worst(S.modal_eigenvalues(K, fs.loop, kappa, D))
        assert z_mod == pytest.approx(z_full, abs=0.03)  # the volume lead's coupling left out


def test_the_batch_simulator_refuses_non_finite_starts():
    from companion.formation.batch import simulate

    spec = load_mission(PAPER).formation_spec()
    q0 = np.array(spec.target_enu_m, float)
    q0[1, 0] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        simulate(spec, load_mission(PAPER).gains(), q0, duration_s=1.0)
