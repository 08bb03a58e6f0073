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


def test_settle_clock_runs_on_position_and_ends_on_a_slow_step() -> None:
    """GOTO_START's settle rule (one definition for the phase machine and the simulator)."""
    from companion.phases import START_EXIT_FACTOR, settle_step, start_flags

    near, at, inside = start_flags(
        np.array([[0.0, 0.0, 5.1], [0.0, 0.0, 5.1], [0.5, 0.0, 5.0], [1.0, 0.0, 5.0]]),
        np.array([[0.0, 0.0, 0.1], [0.9, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),
        np.array([0.0, 0.0, 5.0]), 0.3)
    assert START_EXIT_FACTOR == 2.0
    assert near.tolist() == [True, True, False, False]
    assert at.tolist() == [True, False, False, False]
    assert inside.tolist() == [True, True, True, False]
    since = np.full(3, np.nan)
    yes, no = np.array([True] * 3), np.array([False] * 3)
    # 0: near and slow; 1: near but fast at t = 2 s; 2: wanders out to the exit radius at
    # t = 1 s (the clock runs on) and is back and slow at t = 2 s
    steps = ((0.0, yes, yes, yes), (1.0, np.array([True, True, False]),
                                    np.array([True, False, False]), yes),
             (2.0, yes, np.array([True, False, True]), yes))
    for t, nr, a, ins in steps:
        since, settled = settle_step(since, t, nr, a, 2.0, ins)
    assert since.tolist() == [0.0, 0.0, 0.0] and settled.tolist() == [True, False, True]
    # beyond the exit radius the clock restarts; inside it alone it does not start
    since, settled = settle_step(since, 3.0, np.array([False, True, False]),
                                 np.array([False, True, False]), 2.0, no)
    assert np.isnan(since[0]) and np.isnan(since[2]) and settled.tolist() == [False, True, False]
    since, _ = settle_step(since, 4.0, no, no, 2.0, yes)
    assert np.isnan(since[0])


def _paper_setup(response: str):
    from companion.commands.simulate_flight import takeoff_points
    from companion.config import load_mission
    from companion.control.setup import flight_setup
    from flightmodel.estimate import estimate_params
    from flightmodel.response import response_params

    m = load_mission(PAPER)
    q0 = np.array([a.start for a in m.agents], float)[None].repeat(2, axis=0)
    fs = flight_setup(m, response, "px4")
    return (m, m.formation_spec(), fs, q0, takeoff_points(m, q0),
            response_params(response, "px4"), estimate_params("auto", "px4", response))


def test_flight_model_flies_to_the_start_and_waits_for_the_barrier() -> None:
    """From the take-off points the formation begins only once every agent has been at its
    start point for start_settle_s; a start not reached in time fails the run."""
    from companion.control.flightsim import FlightSimConfig, simulate_flight

    m, spec, fs, q0, tk, resp, est = _paper_setup("ideal")
    assert np.allclose(tk[..., :2], np.array(m.spawns_enu_m())[None, :, :2])
    cfg = FlightSimConfig(duration_s=12.0, start_settle_s=2.0, start_tolerance_m=0.3)
    r = simulate_flight(spec, fs.gains, fs.params, q0, fs.anchor_m, resp, est, cfg,
                        takeoff_m=tk)
    # the farthest agent flies >= 1 m at <= 3 m/s, then settles 2 s
    far = float(np.linalg.norm(q0[0] - tk[0], axis=-1).max())
    assert far > 1.0 and (r.formation_start_s >= 2.0 + far / 3.0).all()
    assert not r.start_failed.any() and r.converged.all()
    # at the formation start the true positions are at the starts (within the tolerance)
    assert np.linalg.norm(r.q_true_m[0, 0] - q0[0], axis=-1).max() <= 0.3 + 1e-6
    short = FlightSimConfig(duration_s=12.0, start_timeout_s=1.0)
    f = simulate_flight(spec, fs.gains, fs.params, q0, fs.anchor_m, resp, est, short,
                        takeoff_m=tk)
    assert f.start_failed.all() and not f.converged.any()
    assert np.allclose(f.formation_start_s, 1.0)


def test_transit_clearance_is_wider_and_keeps_the_starts_reachable() -> None:
    """GOTO_START / READY keep 3 sigma of two estimates' relative error (the formation keeps
    2 sigma), never less than the formation's clearance, never more than the starts allow."""
    from companion.config import load_mission
    from companion.control.setup import (
        START_MARGIN_SIGMAS,
        flight_setup,
        relative_position_sigma_m,
        start_safety_margin_m,
    )

    m = load_mission(PAPER)
    fs = flight_setup(m, "realistic", "px4")
    sigma = relative_position_sigma_m(m, "realistic", "px4")
    assert fs.start_safety.margin_m == pytest.approx(START_MARGIN_SIGMAS * sigma)
    assert fs.start_safety.margin_m > fs.safety.margin_m
    assert fs.start_safety.reaction_s == fs.safety.reaction_s
    # an ideal estimate: the formation's clearance, unchanged
    ideal = flight_setup(m, "ideal", "px4")
    assert ideal.start_safety.margin_m == ideal.safety.margin_m
    # starts 1 m apart (0.5 m drones: 0.5 m of room): capped at room - 0.2 m, floored at margin
    close = m.model_copy(update={"agents": [a.model_copy(update={"start": [float(k), 0.0, 5.0]})
                                            for k, a in enumerate(m.agents)]})
    assert start_safety_margin_m(close, 0.1, "realistic", "px4") == pytest.approx(0.3)
    assert start_safety_margin_m(close, 0.66, "realistic", "px4") == pytest.approx(0.66)


def test_transit_clearance_keeps_crossing_agents_apart_in_the_flight_model() -> None:
    """pyramid10 on the realistic PX4 response from its take-off points: the transit to the
    starts (8-10 agents crossing on EKF2-grade estimates) keeps every true pair margin > 0
    (with the formation's 2-sigma clearance one of 20 runs touched: -0.14 m)."""
    from companion.commands.simulate_flight import takeoff_points
    from companion.config import load_mission
    from companion.control.flightsim import FlightSimConfig, simulate_flight
    from companion.control.setup import flight_setup
    from companion.convergence import ConvergenceRule
    from flightmodel.estimate import estimate_params
    from flightmodel.response import response_params

    m = load_mission(Path(__file__).resolve().parents[1] / "configs" / "pyramid10.toml")
    fs = flight_setup(m, "realistic", "px4")
    ph = m.phases
    cfg = FlightSimConfig(rate_hz=float(m.mission.rate_hz), duration_s=2.0,
                          max_speed_mps=float(m.limits.max_speed_mps),
                          start_tolerance_m=float(ph.start_tolerance_m),
                          start_settle_s=float(ph.start_settle_s),
                          start_timeout_s=float(ph.takeoff_timeout_s))
    q0 = np.array([a.start for a in m.agents], float)[None].repeat(20, axis=0)
    r = simulate_flight(m.formation_spec(), fs.gains, fs.params, q0, fs.anchor_m,
                        response_params("realistic", "px4"),
                        estimate_params("auto", "px4", "realistic"), cfg,
                        rule=ConvergenceRule.from_phases(ph),
                        z_min_m=float(m.limits.geofence_min_alt_m),
                        z_max_m=float(m.limits.geofence_max_alt_m), safety=fs.safety,
                        start_safety=fs.start_safety, takeoff_m=takeoff_points(m, q0))
    assert not r.start_failed.any()
    assert (r.min_margin_start_true_m > 0.0).all()
