"""The per-tuple volume Jacobian equals differencing the whole law (the numbers ``companion
check`` computed before it), on shipped missions and a large lattice, K and D alike."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from companion.config import load_mission
from companion.control import stability
from companion.control.setup import flight_setup
from companion.formation.law import volume_term_jacobian
from tests.test_mission_limits import lattice_mission

REPO = Path(__file__).resolve().parent.parent


def _whole_law(spec, gains, h: float, wrt: str) -> np.ndarray:
    """The previous computation: the law without pair terms, differenced on every coordinate."""
    vol_only = replace(spec, edges=np.zeros((0, 2), int), distances_m=np.zeros(0),
                       repulsion_range_m=np.zeros((spec.n, spec.n)))
    return stability._jacobian(vol_only, replace(gains, k_a=0.0, k_r=0.0), h, wrt)


def _spec_and_gains(path: Path):
    mission = load_mission(path)
    return mission.formation_spec(), flight_setup(mission).gains


@pytest.mark.parametrize("name", ["paper_tetrahedron", "cube8", "octahedron6", "pyramid10"])
@pytest.mark.parametrize("lead_s,potential", [(0.0, "quadratic"), (0.3, "pseudo_huber")])
def test_per_tuple_jacobian_equals_differencing_the_whole_law(name, lead_s, potential) -> None:
    spec, gains = _spec_and_gains(REPO / "configs" / f"{name}.toml")
    assert len(spec.volumes), name
    gains = replace(gains, volume_lead_s=lead_s, volume_potential=potential, huber_delta_m3=0.7)
    tgt = np.asarray(spec.target_enu_m, float)
    for wrt in ("q", "p"):
        old = _whole_law(spec, gains, 1e-6, wrt)
        new = volume_term_jacobian(spec, gains, tgt, wrt, 1e-6)
        scale = max(float(np.abs(old).max()), 1e-12)
        if wrt == "p" and lead_s == 0.0:
            assert not np.any(new) and not np.any(old)
        np.testing.assert_allclose(new, old, rtol=0, atol=1e-7 * scale)


def test_off_target_positions_and_a_lattice_on_the_modal_path(tmp_path) -> None:
    """A 40-agent lattice with "auto" volumes (above MODAL_MIN_COORDS: the path where K is
    assembled from per-pair and per-tuple Jacobians), at the target and off it (volume errors
    != 0)."""
    path = tmp_path / "m.toml"
    path.write_text(lattice_mission(40, '"auto"'))
    spec, gains = _spec_and_gains(path)
    assert 3 * spec.n > stability.MODAL_MIN_COORDS and len(spec.volumes)
    gains = replace(gains, volume_lead_s=0.2)
    tgt = np.asarray(spec.target_enu_m, float)
    q = tgt + np.random.default_rng(3).normal(0.0, 0.3, tgt.shape)
    for at in (tgt, q):
        sp = replace(spec, target_enu_m=at)
        for wrt in ("q", "p"):
            old = _whole_law(sp, gains, 1e-6, wrt)
            new = volume_term_jacobian(sp, gains, at, wrt, 1e-6)
            np.testing.assert_allclose(new, old, rtol=0, atol=1e-7 * float(np.abs(old).max()))


def test_wrt_is_checked() -> None:
    spec, gains = _spec_and_gains(REPO / "configs" / "paper_tetrahedron.toml")
    with pytest.raises(ValueError, match="wrt"):
        volume_term_jacobian(spec, gains, np.zeros((spec.n, 3)), "x")
