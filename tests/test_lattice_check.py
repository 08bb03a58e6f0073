"""The `companion check` warning on a volume tuple with no face of edges (issue 12: the
8-agent lattice of benchmarks/bench_sitl_scale.py settles in a folded equilibrium)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from conftest import REPO_ROOT

from companion.config import load_mission
from companion.formation import validate

sys.path.insert(0, str(REPO_ROOT / "benchmarks"))
from bench_sitl_scale import mission_toml  # noqa: E402

RULE = "has no face whose 3 pairs are edges"
CONFIGS = sorted((REPO_ROOT / "configs").glob("*.toml"))


def test_rule_fires_on_the_benchmark_8_lattice(tmp_path: Path) -> None:
    path = tmp_path / "lattice8.toml"
    path.write_text(mission_toml(8, 50.0, 15.0))
    m = load_mission(path)
    rep = validate(m.formation_spec(), m.gains())
    hits = [w for w in rep.warnings if RULE in w]
    assert len(hits) == 1 and "(4, 6, 7, 8)" in hits[0], rep.warnings
    assert rep.ok  # a warning, not an error: `companion check` still exits 0


def test_rule_gone_with_explicit_face_tuples(tmp_path: Path) -> None:
    path = tmp_path / "lattice8.toml"
    text = mission_toml(8, 50.0, 15.0).replace(
        'volumes = "auto"', "volumes = [[1, 2, 3, 4], [1, 2, 5, 8], [3, 5, 6, 7]]"
    )
    path.write_text(text)
    m = load_mission(path)
    assert not [w for w in validate(m.formation_spec(), m.gains()).warnings if RULE in w]


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_rule_silent_on_shipped_configs(path: Path) -> None:
    m = load_mission(path)
    assert not [w for w in validate(m.formation_spec(), m.gains()).warnings if RULE in w]
