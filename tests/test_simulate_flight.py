"""`companion simulate --model flight` through the real CLI, and its worker split."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import run_cli

PAPER = "configs/paper_tetrahedron.toml"
# fields that describe how the figures were obtained, not the figures
_HOW = ("wall_time_s", "load_average", "workers", "chunk")


def one_error_line(proc) -> str:
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    return lines[0]


def _flight(out: Path, *args: str, timeout: float = 600.0) -> dict:
    proc = run_cli("companion", "simulate", PAPER, "--model", "flight", "--out", str(out),
                   *args, timeout=timeout)
    assert proc.returncode == 0, proc.stderr
    return json.loads((out / "report.json").read_text())


def test_bad_model_response_autopilot_are_one_line_errors(tmp_path: Path) -> None:
    line = one_error_line(run_cli("companion", "simulate", PAPER, "--model", "exact",
                                  "--out", str(tmp_path)))
    assert "--model: unknown 'exact'" in line and "flight" in line
    line = one_error_line(run_cli("companion", "simulate", PAPER, "--model", "flight",
                                  "--response", "wobbly", "--out", str(tmp_path)))
    assert "--response: unknown 'wobbly'" in line and "realistic" in line
    line = one_error_line(run_cli("companion", "simulate", PAPER, "--model", "flight",
                                  "--autopilot", "betaflight", "--out", str(tmp_path)))
    assert "--autopilot: unknown 'betaflight'" in line and "ardupilot" in line
    line = one_error_line(run_cli("companion", "simulate", PAPER, "--response", "realistic",
                                  "--out", str(tmp_path)))
    assert "--response: only with --model flight" in line
    line = one_error_line(run_cli("companion", "simulate", PAPER, "--model", "flight",
                                  "--saturate", "--out", str(tmp_path)))
    assert "--saturate: only with --model paper" in line


def test_flight_model_ideal_short_run_converges_with_margin(tmp_path: Path) -> None:
    r = _flight(tmp_path / "ideal", "--response", "ideal", "--duration", "20", "--no-plots")
    assert r["model"] == "flight" and r["response"] == "ideal" and r["autopilot"] == "px4"
    assert r["estimate"] == "none" and r["runs"] == 1
    assert r["converged"] == 1 and r["collisions"] == 0 and r["wrong_orientation"] == 0
    assert r["min_margin_m"] > 0.2 and r["min_margin_p1_m"] > 0.2
    assert r["median_convergence_time_s"] is not None and r["median_convergence_time_s"] < 20
    assert r["max_final_distance_error_m"] < 0.05
    assert r["worst_damping"] is not None and r["worst_damping"] > 0
    assert r["convergence_rule"] and r["distance_tolerance_m"] > 0


def test_two_workers_give_the_one_process_result(tmp_path: Path) -> None:
    args = ("--response", "realistic", "--runs", "4", "--seed", "5", "--duration", "4")
    one = _flight(tmp_path / "one", *args, "--workers", "1", "--chunk", "4")
    two = _flight(tmp_path / "two", *args, "--workers", "2", "--chunk", "2")
    assert one["workers"] == 1 and two["workers"] == 2 and two["chunk"] == 2
    assert one["estimate"] == "px4_ekf2"
    for key in set(one) | set(two):
        if key not in _HOW and key != "start":
            assert one.get(key) == two.get(key), key


def test_chunks_reproduce_one_batch_in_process() -> None:
    """simulate_flight(first_run=a) on runs a..b equals runs a..b of one batch, exactly."""
    from companion.commands.simulate_flight import FlightJob, merge, run_job
    from companion.config import load_mission

    m = load_mission(PAPER)
    rng = np.random.default_rng(2)
    q0 = np.array([a.start for a in m.agents], float) + rng.normal(0.0, 0.3, (5, 4, 3))
    job = FlightJob(PAPER, "realistic", "ardupilot", "auto", 3.0, 7, 0, q0, 0)
    whole = run_job(job)
    parts = merge([run_job(FlightJob(PAPER, "realistic", "ardupilot", "auto", 3.0, 7, a,
                                     q0[a:b], 0)) for a, b in ((0, 2), (2, 5))])
    for name in ("min_margin_true_m", "dist_err_true_m", "dist_err_est_m", "converged_series",
                 "final_dist_err_est_m"):
        assert np.array_equal(getattr(whole, name), getattr(parts, name)), name
    # the runs differ from each other (their own noise), so equality is not trivial
    assert not np.array_equal(whole.dist_err_est_m[0], whole.dist_err_est_m[1])


def test_paper_model_is_the_default_and_unchanged(tmp_path: Path) -> None:
    """Default --model paper: the report's figures are batch.simulate's on the same starts."""
    from companion.commands.simulate import initial_positions
    from companion.config import load_mission
    from companion.formation import batch

    args = ("--runs", "3", "--seed", "4", "--duration", "15", "--no-recheck")
    p1 = run_cli("companion", "simulate", PAPER, *args, "--out", str(tmp_path / "a"))
    p2 = run_cli("companion", "simulate", PAPER, *args, "--model", "paper",
                 "--out", str(tmp_path / "b"))
    assert p1.returncode == 0 and p2.returncode == 0, (p1.stderr, p2.stderr)
    a = json.loads((tmp_path / "a" / "report.json").read_text())
    b = json.loads((tmp_path / "b" / "report.json").read_text())
    assert "model" not in a and {k for k in a} == {k for k in b}
    for k in a:
        if k != "wall_time_s":
            assert a[k] == b[k], k
    m = load_mission(PAPER)
    spec = m.formation_spec()
    q0, _ = initial_positions(m, spec, 3, 4, False)
    ref = batch.simulate(spec, m.gains(), q0, duration_s=15.0, dt_s=0.01,
                         distance_tol=m.phases.converged_distance_tol,
                         volume_tol=m.phases.converged_volume_tol).summary()
    for k in ("runs", "converged", "collisions", "median_convergence_time_s", "min_margin_m",
              "max_final_distance_error_m"):
        assert a[k] == ref[k], k


@pytest.mark.slow
@pytest.mark.parametrize("response", ["ideal", "realistic"])
def test_flight_model_paper_mission_full_run(tmp_path: Path, response: str) -> None:
    r = _flight(tmp_path / response, "--response", response)
    assert r["response"] == response and r["duration_s"] == 60.0
    assert r["converged"] == 1 and r["collisions"] == 0 and r["wrong_orientation"] == 0
    assert r["min_margin_m"] > 0.2
    assert r["median_convergence_time_s"] < 30.0
    assert r["min_altitude_m"] > 0.5
    for name in ("trajectories.png", "distance_errors.png", "volumes.png", "margin.png"):
        assert (tmp_path / response / name).stat().st_size > 5000, name


@pytest.mark.slow
def test_flight_model_ardupilot_realistic_batch(tmp_path: Path) -> None:
    r = _flight(tmp_path / "ap", "--response", "realistic", "--autopilot", "ardupilot",
                "--runs", "20", "--seed", "1", "--duration", "40")
    assert r["runs"] == 20 and r["estimate"] == "ardupilot_ekf3"
    assert r["converged"] >= 18 and r["wrong_orientation"] == 0
    assert r["min_margin_p50_m"] > 0.2


def test_configured_starts_draw_noise_per_run(tmp_path: Path) -> None:
    """``--starts configured --runs N``: every run from the mission's starts, each with its
    own estimate errors (the spread one `sim-bridge fly` is one draw of)."""
    r = _flight(tmp_path / "cfg", "--response", "realistic", "--runs", "6", "--starts",
                "configured", "--duration", "30", "--no-plots")
    assert r["runs"] == 6 and r["start"].startswith("configured starts (x 6 runs)")
    # one noise draw per run: the per-run figures are spread, not six copies
    assert r["p10_convergence_time_s"] is not None
    assert r["min_margin_p50_m"] != r["min_margin_m"]
    ideal = _flight(tmp_path / "ideal", "--response", "ideal", "--runs", "2", "--starts",
                    "configured", "--duration", "20", "--no-plots")
    assert ideal["runs"] == 2 and ideal["start"].startswith("configured starts")
    assert ideal["min_margin_p1_m"] == pytest.approx(ideal["min_margin_m"])  # no noise
    line = one_error_line(run_cli("companion", "simulate", PAPER, "--starts", "grid",
                                  "--out", str(tmp_path)))
    assert "--starts" in line and "configured" in line
