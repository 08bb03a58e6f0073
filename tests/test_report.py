"""Report maths of `sim-bridge fly` on synthetic flight logs (fast, no processes)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from sitl.report import (
    Geometry,
    build_report,
    convergence,
    edge_lengths,
    formation_metrics,
    load_run,
    pair_margins,
    read_agent_log,
    resample_tracks,
    signed_volumes,
    write_report,
)

D = 2.0
# Regular tetrahedron, edge 2 m, right-handed order 1,2,3,4 (4 above the 1-2-3 plane): alpha > 0.
TETRA = np.array(
    [
        [0.0, 0.0, 0.0],
        [2.0, 0.0, 0.0],
        [1.0, math.sqrt(3.0), 0.0],
        [1.0, 1.0 / math.sqrt(3.0), 2.0 * math.sqrt(2.0 / 3.0)],
    ]
)
ALPHA = D**3 / (6.0 * math.sqrt(2.0))  # 0.9428 m^3


def tetra_geometry(diameter: float = 0.5) -> Geometry:
    edges = np.array([(i, j) for i in range(4) for j in range(i + 1, 4)])
    return Geometry(
        ids=(1, 2, 3, 4),
        edges=edges,
        distances_m=np.full(len(edges), D),
        volumes=np.array([[0, 1, 2, 3]]),
        volumes_m3=np.array([ALPHA]),
        collision_m=np.full((4, 4), diameter),
    )


def test_signed_volume_of_regular_tetrahedron_and_its_mirror() -> None:
    assert signed_volumes(TETRA, np.array([[0, 1, 2, 3]]))[0] == pytest.approx(ALPHA, rel=1e-12)
    mirrored = TETRA * np.array([1.0, 1.0, -1.0])
    assert signed_volumes(mirrored, np.array([[0, 1, 2, 3]]))[0] == pytest.approx(-ALPHA)
    # odd permutation flips the sign, batch dimension kept
    batch = np.stack([TETRA, TETRA + 5.0])
    v = signed_volumes(batch, np.array([[1, 0, 2, 3]]))
    assert v.shape == (2, 1) and np.allclose(v, -ALPHA)


def test_edge_lengths_and_pair_margins() -> None:
    g = tetra_geometry(diameter=0.5)
    assert np.allclose(edge_lengths(TETRA, g.edges), D)
    assert pair_margins(TETRA, g.collision_m) == pytest.approx(D - 0.5)
    q = TETRA.copy()
    q[3] = q[0] + [0.3, 0.0, 0.0]  # agent 4 at 0.3 m of agent 1: inside c = 0.5
    assert pair_margins(q, g.collision_m) == pytest.approx(-0.2)


def test_resample_uses_the_common_span_and_interpolates() -> None:
    a = (np.array([0.0, 1.0, 2.0]), np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]))
    b = (np.array([0.5, 3.0]), np.array([[0.0, 0, 0], [0, 5, 0]]))
    t, q = resample_tracks([a, b], 0.5)
    assert t[0] == pytest.approx(0.5) and t[-1] == pytest.approx(2.0)
    assert q.shape == (4, 2, 3)
    assert q[0, 0, 0] == pytest.approx(0.5)  # a interpolated at t = 0.5
    assert q[-1, 1, 1] == pytest.approx(3.0)  # b at t = 2.0: 5 * 1.5 / 2.5
    t, q = resample_tracks([a, (np.array([5.0, 6.0]), np.zeros((2, 3)))], 0.5)
    assert t.size == 0


def test_convergence_needs_the_condition_to_hold_through_the_end() -> None:
    t = np.arange(6.0)
    assert convergence(t, np.array([0, 1, 0, 1, 1, 1], bool)) == 3.0
    assert convergence(t, np.array([1, 1, 1, 1, 1, 0], bool)) is None
    assert convergence(t, np.ones(6, bool)) == 0.0


def converging_positions(t: np.ndarray, start: np.ndarray, target: np.ndarray, tau: float):
    """Exponential approach start -> target with time constant tau: (T, N, 3)."""
    w = np.exp(-t / tau)[:, None, None]
    return target[None] + w * (start - target)[None]


def test_formation_metrics_convergence_time_matches_the_tolerance_crossing() -> None:
    g = tetra_geometry()
    rng = np.random.default_rng(1)
    start = TETRA * 1.5 + rng.normal(0.0, 0.05, TETRA.shape)  # scaled up: same chirality
    t = np.arange(0.0, 20.0, 0.02)
    q = converging_positions(t, start, TETRA, tau=2.0)
    m = formation_metrics(t, q, g, 0.01, 0.02)
    assert m.converged and m.volume_signs_ok
    # Brute-force check of the first time from which every tolerance holds.
    lengths = edge_lengths(q, g.edges)
    vols = signed_volumes(q, g.volumes)[:, 0]
    ok = np.all(np.abs(lengths - D) <= 0.01 * D, axis=1) & (np.abs(vols - ALPHA) <= 0.02 * ALPHA)
    first = np.flatnonzero(ok)[0]
    assert np.all(ok[first:])
    assert m.convergence_time_s == pytest.approx(t[first])
    assert 3.0 < m.convergence_time_s < 15.0
    assert m.max_final_distance_error_m < 1e-3
    # A formation that settles mirrored is not converged and the signs are reported wrong.
    mirror = TETRA * np.array([1.0, 1.0, -1.0])
    qm = converging_positions(t, mirror * 1.2, mirror, tau=2.0)
    mm = formation_metrics(t, qm, g)
    assert not mm.converged and not mm.volume_signs_ok
    assert mm.max_final_volume_error_m3 == pytest.approx(2 * ALPHA, rel=1e-3)


def write_synthetic_run(
    run_dir: Path,
    target: np.ndarray,
    *,
    truncate_agent: int | None = None,
    drop_summary: bool = False,
    last_phase: str = "LANDED",
) -> None:
    """Four agents: TAKEOFF 2 s (10 Hz), FORMATION 20 s (50 Hz, converging), LAND 3 s."""
    t0 = 1_700_000_000.0
    start = TETRA * 1.6 + np.array([0.0, 0.0, 1.0])
    tf = np.arange(0.0, 20.0, 0.02)
    qf = converging_positions(tf, start, target + [0.0, 0.0, 1.0], tau=1.5)
    for a, agent in enumerate((1, 2, 3, 4)):
        lines = [
            {
                "t": t0,
                "type": "start",
                "agent": agent,
                "mission": "synthetic",
                "index": a,
                "rate_hz": 50.0,
                "mavlink": "udpin://127.0.0.1:1",
                "pid": 1,
            }
        ]
        lines.append(
            {
                "t": t0 - 0.1,
                "type": "state",
                "phase": "CONNECT",
                "pos": None,
                "vel": None,
                "u": None,
                "min_margin_m": None,
                "nbr_age_ms": {},
                "period_ms": 20.0,
                "compute_ms": 0.1,
            }
        )  # no position fix yet
        for k in range(20):  # climbing from the ground below the start
            p = start[a] * np.array([1.0, 1.0, k / 20.0])
            lines.append(
                {
                    "t": t0 + 0.1 * k,
                    "type": "state",
                    "phase": "TAKEOFF",
                    "pos": p.tolist(),
                    "vel": [0, 0, 0],
                    "u": None,
                    "min_margin_m": None,
                    "nbr_age_ms": {},
                    "period_ms": 100.0,
                    "compute_ms": 0.1,
                }
            )
        lines.append(
            {
                "t": t0 + 2.0,
                "type": "event",
                "event": "phase",
                "detail": "READY -> FORMATION",
                "phase": "FORMATION",
            }
        )
        for k, tk in enumerate(tf):
            phase = "FORMATION" if tk < 15.0 else "HOLD"
            lines.append(
                {
                    "t": t0 + 2.0 + tk,
                    "type": "state",
                    "phase": phase,
                    "pos": qf[k, a].tolist(),
                    "vel": [0, 0, 0],
                    "u": [0.1, 0.0, 0.0],
                    "min_margin_m": 1.0,
                    "nbr_age_ms": {str(o): 10.0 + (k % 10) for o in (1, 2, 3, 4) if o != agent},
                    "period_ms": 20.0,
                    "compute_ms": 0.2,
                }
            )
        for k in range(30):
            p = qf[-1, a] * np.array([1.0, 1.0, 1.0 - k / 30.0])
            lines.append(
                {
                    "t": t0 + 22.0 + 0.1 * k,
                    "type": "state",
                    "phase": "LAND",
                    "pos": p.tolist(),
                    "vel": [0, 0, 0],
                    "u": None,
                    "min_margin_m": None,
                    "nbr_age_ms": {},
                    "period_ms": 100.0,
                    "compute_ms": 0.1,
                }
            )
        lines.append(
            {
                "t": t0 + 25.0,
                "type": "state",
                "phase": last_phase,
                "pos": (qf[-1, a] * [1.0, 1.0, 0.0]).tolist(),
                "vel": [0, 0, 0],
                "u": None,
                "min_margin_m": None,
                "nbr_age_ms": {},
                "period_ms": 100.0,
                "compute_ms": 0.1,
            }
        )
        if not drop_summary:
            lines.append(
                {
                    "t": t0 + 25.1,
                    "type": "summary",
                    "ok": last_phase == "LANDED",
                    "reason": "mission completed" if last_phase == "LANDED" else "timeout",
                    "setpoints_sent": 1000,
                    "control_rate_hz": 49.9,
                    "neighbour_age_ms_p50": 14.0,
                    "neighbour_age_ms_p99": 19.0,
                    "events": {"phase": 1},
                }
            )
        text = "\n".join(json.dumps(x) for x in lines) + "\n"
        if agent == truncate_agent:
            text += '{"t": 1700000030.0, "type": "state", "pha'  # killed mid-line
        (run_dir / f"agent_{agent}.jsonl").write_text(text)


def test_report_of_a_good_synthetic_flight(tmp_path: Path) -> None:
    write_synthetic_run(tmp_path, TETRA, truncate_agent=3)
    g = tetra_geometry()
    run = load_run(tmp_path, g)
    assert run.window == pytest.approx((1_700_000_002.0, 1_700_000_021.98))
    rep = build_report(
        run, mission="synthetic", autopilot="px4", exit_codes={1: 0, 2: 0, 3: 0, 4: 0}
    )
    assert rep["success"], rep["reason"]
    assert rep["converged"] and rep["volume_signs_ok"] and rep["landed_disarmed"]
    assert 2.0 < rep["convergence_time_s"] < 15.0
    assert rep["max_final_distance_error_m"] < 0.01 * D
    assert rep["max_final_volume_error_m3"] < 0.02 * ALPHA
    # smallest margin over the flight: the landed final shape, pairs 2 m apart minus c = 0.5
    assert 0.0 < rep["min_margin_m"] <= D - 0.5 + 1e-6
    a3 = rep["per_agent"]["3"]
    assert a3["bad_log_lines"] == 1 and a3["control_rate_hz"] == 49.9
    assert "bad_log_lines" not in rep["per_agent"]["1"]  # pos null before a fix is not bad
    assert a3["events"] == {"phase": 1} and a3["last_phase"] == "LANDED"
    path = write_report(tmp_path, rep)
    assert json.loads(path.read_text())["agents"] == 4


def test_report_without_summaries_falls_back_to_the_state_lines(tmp_path: Path) -> None:
    write_synthetic_run(tmp_path, TETRA, drop_summary=True)
    rep = build_report(
        load_run(tmp_path, tetra_geometry()),
        mission="s",
        autopilot="px4",
        exit_codes={1: 0, 2: 0, 3: None, 4: 0},
    )
    a1 = rep["per_agent"]["1"]
    assert a1["control_rate_hz"] == pytest.approx(50.0, rel=0.01)
    assert a1["setpoints_sent"] == 1000
    assert a1["neighbour_age_ms_p50"] == pytest.approx(14.5)
    assert 18.0 <= a1["neighbour_age_ms_p99"] <= 19.0
    assert not rep["success"]
    assert rep["reason"].startswith("agent 3: companion was stopped")


def test_report_of_bad_flights(tmp_path: Path) -> None:
    mirror = TETRA * np.array([1.0, 1.0, -1.0])
    write_synthetic_run(tmp_path, mirror)
    rep = build_report(
        load_run(tmp_path, tetra_geometry()),
        mission="s",
        autopilot="px4",
        exit_codes={1: 0, 2: 0, 3: 0, 4: 0},
    )
    assert not rep["success"] and not rep["converged"] and not rep["volume_signs_ok"]
    assert "did not converge" in rep["reason"]

    # Robots of diameter 2.5 m on a 2 m tetrahedron: pairs overlap -> collision reported.
    rep = build_report(
        load_run(tmp_path, tetra_geometry(diameter=2.5)),
        mission="s",
        autopilot="px4",
        exit_codes={1: 0, 2: 0, 3: 0, 4: 0},
    )
    assert rep["collision"] and rep["min_margin_m"] < 0 and not rep["success"]

    # Missing logs: no data, never reached the formation, still a report.
    empty = tmp_path / "empty"
    empty.mkdir()
    rep = build_report(
        load_run(empty, tetra_geometry()),
        mission="s",
        autopilot="px4",
        exit_codes={1: 2, 2: None, 3: None, 4: None},
    )
    assert not rep["success"] and rep["min_margin_m"] is None and not rep["landed_disarmed"]
    assert rep["reason"].startswith("agent 1: companion exited 2")


def test_not_landed_is_a_failure(tmp_path: Path) -> None:
    write_synthetic_run(tmp_path, TETRA, last_phase="FAILSAFE")
    log = read_agent_log(tmp_path / "agent_2.jsonl", 2)
    assert log.last_phase() == "FAILSAFE"
    rep = build_report(load_run(tmp_path, tetra_geometry()), mission="s", autopilot="px4")
    assert rep["converged"] and not rep["landed_disarmed"] and not rep["success"]


def test_plots_are_written(tmp_path: Path) -> None:
    from sitl.report import plot_report

    write_synthetic_run(tmp_path, TETRA)
    paths = plot_report(load_run(tmp_path, tetra_geometry()), tmp_path, title="synthetic")
    names = sorted(p.name for p in paths)
    assert names == ["distance_errors.png", "margin.png", "trajectories.png", "volumes.png"]
    assert all(p.stat().st_size > 10_000 for p in paths)


def test_report_uses_the_mission_convergence_rule(tmp_path: Path) -> None:
    """A formation that stands 0.15 m off on one edge and carries GPS-class noise: not
    converged under the old 1 % rule, converged under the mission's default rule (0.3 m, 1 s
    filter); report.json names the tolerances and the rule; the companion's tracker on the
    same samples gives the same verdict."""
    from companion.convergence import ConvergenceRule, ConvergenceTracker

    g = tetra_geometry()
    rng = np.random.default_rng(9)
    t = np.arange(0.0, 20.0, 0.02)
    target = TETRA.copy()
    target[3] += [0.0, 0.0, 0.15]
    q = converging_positions(t, TETRA * 1.5, target, tau=1.5) + rng.normal(0, 0.1, (len(t), 4, 3))
    old = formation_metrics(t, q, g, 0.01, 0.02)
    assert not old.converged
    rule = ConvergenceRule()
    new = formation_metrics(t, q, g, 0.01, 0.02, rule)
    assert new.converged and 2.0 < new.convergence_time_s < 10.0
    tr = ConvergenceTracker(rule)
    lengths, vols = edge_lengths(q, g.edges), signed_volumes(q, g.volumes)
    from sitl.report import volume_gradients

    grads = volume_gradients(q, g.volumes)
    live = [tr.update(t[k], lengths[k] - D, g.distances_m, vols[k] - ALPHA, g.volumes_m3,
                      grads[k]) for k in range(len(t))]
    assert live[-1] and convergence(t, np.array(live)) == pytest.approx(new.convergence_time_s)

    write_synthetic_run(tmp_path, TETRA)
    run = load_run(tmp_path, g)
    rep = build_report(run, mission="m", autopilot="px4", exit_codes={1: 0, 2: 0, 3: 0, 4: 0},
                       rule=ConvergenceRule(distance_tol_m=0.25, volume_tol_m=0.2))
    assert rep["distance_tolerance"] == 0.01 and rep["volume_tolerance"] == 0.02
    assert rep["distance_tolerance_m"] == 0.25 and rep["volume_tolerance_m"] == 0.2
    assert rep["convergence_filter_s"] == 1.0 and rep["convergence_exit_factor"] == 2.0
    assert "max(distance_tolerance_m, distance_tolerance * d)" in rep["convergence_rule"]
    plain = build_report(run, mission="m", autopilot="px4", exit_codes={1: 0, 2: 0, 3: 0, 4: 0})
    assert plain["distance_tolerance_m"] == 0.0 and plain["convergence_filter_s"] == 0.0


def test_a_second_flight_into_the_same_directory_starts_from_clean_logs(tmp_path: Path) -> None:
    """The flight logs append (a restarted companion keeps its earlier lines), so
    `sim-bridge fly --out DIR` removes the previous flight's own files before it starts:
    otherwise the second report would be built from the first flight. Other files stay."""
    from sitl.launcher import clear_previous_run

    run_files = ["agent_1.jsonl", "agent_12.jsonl", "truth_3.jsonl", "companion_2.stdout",
                 "companion_2.stderr", "vehicle_4.log", "vehicles.log", "report.json",
                 "pids.json", "margin.png", "trajectories.png"]
    for name in run_files:
        (tmp_path / name).write_text("old flight\n")
    keep = ["mission.toml", "notes.txt", "agent_1.jsonl.bak", "my_plot.png"]
    for name in keep:
        (tmp_path / name).write_text("user\n")
    assert clear_previous_run(tmp_path) == len(run_files)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(keep)
    assert clear_previous_run(tmp_path) == 0
