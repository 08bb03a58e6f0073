"""FormationSpec construction and validation: each error, warning and note."""

from __future__ import annotations

import numpy as np
import pytest

from companion.formation import FormationSpec, Gains, SpecError, validate
from tests._formation_fixtures import BIPYRAMID, TETRA, bipyramid, tetra

IDS = [1, 2, 3, 4]
K4 = [((a, b), 2.0) for a, b in [(1, 2), (1, 3), (1, 4), (2, 3), (2, 4), (3, 4)]]
ALPHA = 8 / (6 * np.sqrt(2))


def test_from_shape_paper_tetrahedron():
    spec = tetra()
    assert spec.ids == (1, 2, 3, 4) and len(spec.edges) == 6
    np.testing.assert_allclose(spec.distances_m, 2.0, rtol=1e-6)
    assert spec.volumes.tolist() == [[0, 1, 2, 3]]
    assert spec.volumes_m3[0] == pytest.approx(ALPHA, rel=1e-6)
    assert spec.collision_distance_m[0, 1] == 0.5
    assert spec.index(3) == 2 and spec.neighbours(0).tolist() == [1, 2, 3]
    assert spec.tuples_of(2).tolist() == [0]
    rep = validate(spec, Gains())
    assert rep.ok and rep.rigid and rep.realisable and not rep.warnings
    assert rep.unique_shape_note is None


def test_from_shape_bipyramid_auto_tuples_and_repulsion_range():
    spec = bipyramid()
    assert spec.volumes.tolist() == [[0, 1, 2, 3], [0, 1, 2, 4]]
    np.testing.assert_allclose(spec.volumes_m3, [ALPHA, -ALPHA], rtol=1e-6)
    apexes = np.linalg.norm(BIPYRAMID[3] - BIPYRAMID[4])
    assert spec.repulsion_range_m[3, 4] == pytest.approx(apexes)
    assert spec.repulsion_range_m[0, 1] == 0.0
    rep = validate(spec, Gains())
    assert rep.ok and rep.rigid


def test_from_constraints_equals_from_shape():
    spec = FormationSpec.from_constraints(IDS, [0.5] * 4, K4, [((1, 2, 3, 4), 0.9428)])
    rep = validate(spec, Gains())
    assert rep.ok, rep.errors
    assert rep.realisable and rep.rigid
    x = rep.realisation_enu_m
    assert np.linalg.norm(x[1] - x[0]) == pytest.approx(2.0, rel=1e-3)


def err(spec, gains=None):
    rep = validate(spec, gains or Gains())
    assert not rep.ok
    return " | ".join(rep.errors)


def test_error_d_not_above_c():
    spec = FormationSpec.from_constraints([1, 2, 3], [0.5] * 3,
                                          [((1, 2), 0.4), ((1, 3), 2.0), ((2, 3), 2.0)])
    assert "edge (1, 2): desired distance 0.4 m <= collision distance c = 0.5 m" in err(spec)


def test_error_unknown_agent_id():
    with pytest.raises(SpecError, match=r"edge \(1, 7\): unknown agent id 7; known ids are "
                                        r"1, 2, 3, 4") as e:
        FormationSpec.from_constraints(IDS, [0.5] * 4, [*K4, ((1, 7), 2.0)])
    assert e.value.where == "edges" and e.value.item == 6
    with pytest.raises(SpecError, match=r"volume tuple \(1, 2, 3, 9\): unknown agent id 9"):
        FormationSpec.from_shape(IDS, [0.5] * 4, TETRA, volumes=[(1, 2, 3, 9)])


def test_structural_errors():
    with pytest.raises(SpecError, match="agent id 2 appears twice"):
        FormationSpec.from_shape([1, 2, 2, 4], [0.5] * 4, TETRA)
    with pytest.raises(SpecError, match="duplicate"):
        FormationSpec.from_constraints(IDS, [0.5] * 4, [*K4, ((2, 1), 2.0)])
    with pytest.raises(SpecError, match="an agent appears twice"):
        FormationSpec.from_constraints(IDS, [0.5] * 4, K4, [((1, 2, 2, 4), 1.0)])
    with pytest.raises(SpecError, match="one .x, y, z. per agent"):
        FormationSpec.from_shape(IDS, [0.5] * 4, TETRA[:3])


def test_error_not_connected():
    spec = FormationSpec.from_constraints(IDS, [0.5] * 4, [((1, 2), 2.0), ((3, 4), 2.0)])
    assert "distance graph not connected: groups 1,2 | 3,4 share no edge" in err(spec)


def test_error_triangle_inequality():
    spec = FormationSpec.from_constraints([1, 2, 3], [0.5] * 3,
                                          [((1, 2), 2.0), ((1, 3), 2.0), ((2, 3), 5.0)])
    assert "edge (2, 3): d = 5 m exceeds" in err(spec)


def test_error_not_realisable_in_3d():
    """Five agents all 2 m apart form a 4-simplex: not realisable in 3-D."""
    ids = [1, 2, 3, 4, 5]
    edges = [((a, b), 2.0) for a in ids for b in ids if a < b]
    msg = err(FormationSpec.from_constraints(ids, [0.5] * 5, edges))
    assert "distances not realisable in 3-D: the best least-squares shape misses edge" in msg


def test_error_not_rigid_with_hint():
    spec = FormationSpec.from_constraints(IDS, [0.5] * 4, K4[:5])  # no (3, 4)
    assert ("constraints not rigid in 3-D: rigidity matrix rank 5 < 3N-6 = 6" in err(spec)
            and "e.g. (3, 4)" in err(spec))


def test_error_volume_contradicts_six_distances():
    spec = FormationSpec.from_constraints(IDS, [0.5] * 4, K4, [((1, 2, 3, 4), 1.5)])
    assert ("volume tuple (1, 2, 3, 4): |alpha*| = 1.5 m^3 but its six distances give a "
            "volume of 0.942809 m^3") in err(spec)


def test_error_degenerate_tuple():
    spec = FormationSpec.from_constraints(IDS, [0.5] * 4, K4, [((1, 2, 3, 4), 0.0)])
    assert "volume tuple (1, 2, 3, 4): alpha* = 0 m^3 is (nearly) zero" in err(spec)
    flat = TETRA.copy()
    flat[3, 2] = 0.0
    spec = FormationSpec.from_shape(IDS, [0.5] * 4, flat, volumes=[(1, 2, 3, 4)])
    assert "degenerate coplanar tuple" in err(spec)
    # "auto" skips coplanar tuples instead
    assert FormationSpec.from_shape(IDS, [0.5] * 4, flat).volumes.shape == (0, 4)


def test_error_bad_gains():
    msg = err(tetra(), Gains(k_a=0.0, volume_potential="cubic", barrier_epsilon_m=0.0))
    assert "gain k_a = 0 must be > 0" in msg
    assert "volume_potential 'cubic' unknown" in msg
    assert "barrier_epsilon_m = 0 must be > 0" in msg


def test_error_repulsion_range_inside_collision_distance():
    spec = FormationSpec.from_shape([1, 2, 3, 4, 5], [0.5] * 5, BIPYRAMID,
                                    edges=[(1, 2), (1, 3), (2, 3), (4, 1), (4, 2), (4, 3),
                                           (5, 1), (5, 2), (5, 3)], repulsion_range_m=0.3)
    assert "pair (4, 5): repulsion range R = 0.3 m <= collision distance c = 0.5 m" in err(spec)


def test_warning_spurious_minimum_threshold():
    """7.2: 0.329 known at d/c = 4 (rho = 0.5), 1.286 at d/c = 2 (rho = 1)."""
    rep = validate(tetra(0.5), Gains(k_v=0.2))
    assert rep.ok and any("below the spurious-minimum threshold 0.329" in w for w in rep.warnings)
    assert not validate(tetra(0.5), Gains(k_v=0.4)).warnings
    rep = validate(tetra(1.0), Gains(k_v=1.0))
    assert any("threshold 1.29" in w for w in rep.warnings)
    assert not any("spurious" in w for w in validate(tetra(1.0), Gains(k_v=2.0)).warnings)
    # interpolated between the known ratios, and stated unknown outside them
    rep = validate(tetra(2 / 3), Gains(k_v=0.2))  # d/c = 3
    assert any("interpolated" in w for w in rep.warnings)
    rep = validate(tetra(0.2), Gains(k_v=0.01))  # d/c = 10
    assert any("unknown for d/c = 10" in n for n in rep.notes)
    rep = validate(tetra(1.0), Gains(k_v=3.0, volume_potential="pseudo_huber"))
    assert any("threshold 4.54" in w for w in rep.warnings)
    rep = validate(bipyramid(), Gains(k_v=0.1))
    assert any("only known for a regular 4-agent tetrahedron" in n for n in rep.notes)


def test_warning_d_over_c_below_sqrt3():
    rep = validate(tetra(1.2), Gains(k_v=5.0))
    assert rep.ok
    assert any("d/c = 1.67 < sqrt(3)" in w and "(1, 2)" in w for w in rep.warnings)


def test_notes_when_more_than_one_shape():
    """5.2/7.4: a tuple with a missing edge, and no tuple at all."""
    spec = FormationSpec.from_constraints(IDS, [0.5] * 4, K4[:4] + K4[5:],
                                          [((1, 2, 3, 4), ALPHA)])  # K4 minus (2, 4)
    rep = validate(spec, Gains())
    assert rep.ok, rep.errors
    assert "lacks edge(s) (2, 4)" in rep.unique_shape_note
    assert any("distance graph alone is not rigid" in n for n in rep.notes)
    rep = validate(FormationSpec.from_shape(IDS, [0.5] * 4, TETRA, volumes=[]), Gains())
    assert rep.ok and "mirror image meets every distance" in rep.unique_shape_note
