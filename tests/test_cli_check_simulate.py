"""`companion check` and `companion simulate` through the real CLI (subprocesses)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.conftest import REPO_ROOT, run_cli

CONFIGS = sorted((REPO_ROOT / "configs").glob("*.toml"))
PAPER = "configs/paper_tetrahedron.toml"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def one_error_line(proc) -> str:
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    return lines[0]


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_check_accepts_every_shipped_config(path: Path) -> None:
    proc = run_cli("companion", "check", str(path.relative_to(REPO_ROOT)))
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "valid" in out and "rigid in 3-D: yes" in out and "realisable in 3-D: yes" in out
    assert "d_ij m" in out and "c_ij m" in out and "alpha*" in out


def test_check_summary_of_the_paper_mission() -> None:
    proc = run_cli("companion", "check", PAPER)
    assert proc.returncode == 0
    assert "+0.9428" in proc.stdout  # alpha* of the right-handed target
    assert "2.0000" in proc.stdout and "0.500" in proc.stdout  # d_ij and c_ij
    assert "non-neighbour pairs: none" in proc.stdout


def test_check_syntax_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[mission]\nname = "x"\n[[agents]\nid = 1\n')
    line = one_error_line(run_cli("companion", "check", str(bad)))
    assert line.startswith(f"companion: error: {bad}: line 3, column ")
    assert "invalid TOML" in line


def test_check_unknown_field(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text((REPO_ROOT / PAPER).read_text().replace("k_d = 2.0", "k_dd = 2.0"))
    line = one_error_line(run_cli("companion", "check", str(bad)))
    assert line.startswith(f"companion: error: {bad}: controller.k_dd: unknown field; did you "
                           "mean `k_d`?")


def test_check_formation_error_and_missing_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    text = (REPO_ROOT / PAPER).read_text()
    bad.write_text(text.replace('edges = "all"', "edges = [[1, 2], [2, 3], [3, 4], [1, 4]]"))
    line = one_error_line(run_cli("companion", "check", str(bad)))
    assert line.startswith(f"companion: error: {bad}: formation: constraints not rigid in 3-D")
    line = one_error_line(run_cli("companion", "check", str(tmp_path / "missing.toml")))
    assert "missing.toml: file not found" in line


def test_simulate_bad_option(tmp_path: Path) -> None:
    line = one_error_line(run_cli("companion", "simulate", PAPER, "--runs", "0",
                                  "--out", str(tmp_path)))
    assert "--runs: 0 is not a run count" in line


def _report(out: Path) -> dict:
    report = json.loads((out / "report.json").read_text())
    for key in ("runs", "converged", "wrong_orientation", "collisions",
                "median_convergence_time_s", "max_final_distance_error_m",
                "max_final_volume_error_m3", "min_margin_m"):
        assert key in report
    return report


def test_simulate_paper_mission_one_run_with_plots(tmp_path: Path) -> None:
    out = tmp_path / "one"
    proc = run_cli("companion", "simulate", PAPER, "--duration", "20", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    r = _report(out)
    assert r["runs"] == 1 and r["converged"] == 1
    assert r["wrong_orientation"] == 0 and r["collisions"] == 0
    # M+ start with c = 0.5: about 10.5 s and a wide margin (RECONSTRUCTION 5.4, DI column)
    assert 8.0 < r["median_convergence_time_s"] < 14.0
    assert r["min_margin_m"] > 0.5
    assert r["max_final_distance_error_m"] < 0.01 * 2.0
    assert r["max_final_volume_error_m3"] < 0.02 * 0.9428
    for name in ("trajectories.png", "distance_errors.png", "volumes.png", "margin.png"):
        data = (out / name).read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 5000, name
    assert "converged" in proc.stdout


def test_simulate_small_random_batch(tmp_path: Path) -> None:
    out = tmp_path / "batch"
    proc = run_cli("companion", "simulate", PAPER, "--runs", "6", "--seed", "3",
                   "--duration", "45", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    r = _report(out)
    assert r["runs"] == 6 and r["converged"] == 6
    assert r["wrong_orientation"] == 0 and r["collisions"] == 0 and r["min_margin_m"] > 0
    assert not (out / "trajectories.png").exists()  # plots only for one run
    # exact-law re-check: nothing near contact here, so nothing re-checked, same counts
    assert r["collisions_fixed_step"] == 0 and r["rechecked_runs"] == len(r["recheck"]) == 0
    assert r["min_margin_exact_m"] == r["min_margin_m"]
    assert "collisions, exact law" in proc.stdout


def test_simulate_mirror_start_flips_to_the_right_orientation(tmp_path: Path) -> None:
    out = tmp_path / "mirror"
    proc = run_cli("companion", "simulate", PAPER, "--mirror", "--duration", "40",
                   "--out", str(out), "--no-plots")
    assert proc.returncode == 0, proc.stderr
    r = _report(out)
    assert r["mirror"] is True and r["converged"] == 1
    assert r["wrong_orientation"] == 0 and r["collisions"] == 0 and r["min_margin_m"] > 0
    assert r["median_convergence_time_s"] > 5.0  # it had to flip, not start converged
    assert r["collisions_fixed_step"] == 0 and r["rechecked_runs"] == 0


def test_simulate_rechecks_a_fixed_step_touch_with_the_exact_law(tmp_path: Path) -> None:
    """Start of run 66 of `--runs 1000 --seed 1` as the configured starts: the fixed-step
    batch (barrier capped at c + 0.01 m) touches, the exact-law re-check does not."""
    import re

    from companion.formation import random_starts
    from tests._formation_fixtures import M_PLUS, tetra

    q0 = random_starts(tetra(0.5), 100, seed=1, center_m=M_PLUS.mean(axis=0))[66]
    text = (REPO_ROOT / PAPER).read_text(encoding="utf-8")
    starts = iter(q0)
    text = re.sub(r"(?m)^start = \[.*\]$",
                  lambda _m: "start = [" + ", ".join(repr(float(v)) for v in next(starts)) + "]",
                  text)
    mission = tmp_path / "touch.toml"
    mission.write_text(text, encoding="utf-8")
    out = tmp_path / "exact"
    proc = run_cli("companion", "simulate", str(mission), "--duration", "40", "--no-plots",
                   "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    r = _report(out)
    assert r["collisions_fixed_step"] == 1 and r["min_margin_m"] <= 0.0
    assert r["collisions"] == 0 and r["rechecked_runs"] == 1
    assert r["recheck"][0]["status"] == "clear" and r["recheck"][0]["converged"]
    assert r["min_margin_exact_m"] > 0.0 and r["min_margin_exact_m"] >= r["min_e14_bound_m"]
    out2 = tmp_path / "fast"
    proc = run_cli("companion", "simulate", str(mission), "--duration", "40", "--no-plots",
                   "--no-recheck", "--out", str(out2))
    assert proc.returncode == 0, proc.stderr
    r2 = _report(out2)
    assert r2["collisions"] == r2["collisions_fixed_step"] == 1 and r2["recheck"] is None


PAPER_LAW = ("barrier_epsilon_m = 0.01", 'barrier_epsilon_m = 0.01\nlaw = "paper"')


def _variant(tmp_path: Path, *subs: tuple[str, str]) -> str:
    text = (REPO_ROOT / PAPER).read_text()
    for old, new in subs:
        assert old in text, old
        text = text.replace(old, new)  # every occurrence
    path = tmp_path / "m.toml"
    path.write_text(text)
    return str(path)


def test_check_prints_the_flown_loop_damping() -> None:
    proc = run_cli("companion", "check", PAPER)
    assert proc.returncode == 0, proc.stderr
    out = " ".join(proc.stdout.split())  # rich wraps long lines
    assert "flight stability ([vehicle] response 'ideal' on px4, law flight)" in out
    assert "worst mode damping ratio 0." in out


def test_check_refuses_gains_unstable_on_the_mission_response(tmp_path: Path) -> None:
    """The paper's law with a stiff volume gain on the PX4 SIH response: the linearised
    flown loop has a growing mode; one line, exit 2, with stable gains suggested."""
    path = _variant(tmp_path, PAPER_LAW,
                    ("k_v = 2.0", "k_v = 20.0"), ('response = "ideal"', 'response = "px4_sih"'))
    line = one_error_line(run_cli("companion", "check", path))
    assert "controller: the flown loop is unstable" in line
    assert "'px4_sih'" in line and 'law = "flight"' in line and "scale k_a, k_r, k_v by" in line


def test_check_warns_when_the_damping_is_thin(tmp_path: Path) -> None:
    path = _variant(tmp_path, PAPER_LAW,
                    ('response = "ideal"', 'response = "px4_sih"'))
    proc = run_cli("companion", "check", path)
    assert proc.returncode == 0, proc.stderr
    out = " ".join(proc.stdout.split())  # rich wraps long lines
    assert "thinly damped" in out and "1 warning(s)" in out


def test_check_warns_when_the_estimate_is_too_coarse_for_the_formation(tmp_path: Path) -> None:
    """d = 2 m with 1.2 m diameters leaves 0.8 m of clearance: below 3 sigma of two PX4 EKF2
    estimates (about 1 m) on the realistic response, fine on the ideal (exact) one; with 1.5 m
    diameters (0.5 m) the safety filter's 2-sigma clearance (0.66 m) cannot even be reached."""
    subs = [("diameter_m = 0.5", "diameter_m = 1.2")]
    ideal = run_cli("companion", "check", _variant(tmp_path, *subs))
    assert ideal.returncode == 0 and "pairs can touch in truth" not in ideal.stdout
    path = _variant(tmp_path, *subs, ('response = "ideal"', 'response = "realistic"'))
    proc = run_cli("companion", "check", path)
    out = " ".join(proc.stdout.split())
    assert proc.returncode == 0, proc.stderr
    assert "estimate px4_ekf2: relative position error ~0.33 m" in out
    assert "smallest clearance in the target 0.80 m" in out and "pairs can touch in truth" in out
    assert "cannot converge" not in out
    path = _variant(tmp_path, ("diameter_m = 0.5", "diameter_m = 1.5"),
                    ('response = "ideal"', 'response = "realistic"'))
    out = " ".join(run_cli("companion", "check", path).stdout.split())
    assert "smallest clearance in the target 0.50 m" in out
    assert "below the 0.66 m the safety filter keeps" in out and "cannot converge" in out
