"""Report maths with the emulators' ground-truth logs (synthetic logs, no processes)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pymap3d
import pytest

from sitl.report import (
    build_report,
    home_enu_to_mission,
    load_run,
    read_agent_log,
    read_truth_log,
    truth_log_name,
)
from tests.test_report import TETRA, D, tetra_geometry, write_synthetic_run

ORIGIN = (47.397742, 8.545594, 488.0)
SPAWNS = {1: (-30.0, 0.0, 0.0), 2: (30.0, 5.0, 0.0), 3: (0.0, 40.0, 0.0), 4: (0.0, -40.0, 1.0)}
OLD_FIELDS = {
    "mission", "agents", "agent_ids", "autopilot", "success", "reason", "converged",
    "convergence_time_s", "max_final_distance_error_m", "max_final_volume_error_m3",
    "volume_signs_ok", "min_margin_m", "collision", "landed_disarmed", "formation_duration_s",
    "distance_tolerance", "volume_tolerance", "flight_duration_s", "per_agent",
}


def home_of(agent: int) -> tuple[float, float, float]:
    lat, lon, alt = pymap3d.enu2geodetic(*SPAWNS[agent], *ORIGIN)
    return (float(lat), float(lon), float(alt))


def mission_to_home(p: np.ndarray, home: tuple[float, float, float]) -> np.ndarray:
    lat, lon, alt = pymap3d.enu2geodetic(p[:, 0], p[:, 1], p[:, 2], *ORIGIN)
    return np.stack(pymap3d.geodetic2enu(lat, lon, alt, *home), axis=-1)


def write_truth(run_dir: Path, agent: int, t: np.ndarray, true_pos: np.ndarray,
                est_pos: np.ndarray, true_vel: np.ndarray | None = None,
                est_vel: np.ndarray | None = None) -> None:
    """A truth log like sim_bridge.truth writes: positions ENU from the vehicle's home."""
    home = home_of(agent)
    tp, ep = mission_to_home(true_pos, home), mission_to_home(est_pos, home)
    tv = np.zeros_like(tp) if true_vel is None else true_vel
    ev = np.zeros_like(tp) if est_vel is None else est_vel
    lines = [{"type": "truth_start", "instance": agent - 1, "sysid": agent, "home": list(home),
              "estimate": "px4_ekf2", "frame": "ENU m from home", "rate_hz": 20.0}]
    for k in range(len(t)):
        lines.append({"type": "truth", "t": float(t[k]), "sim_t": float(t[k] - t[0]),
                      "pos": tp[k].tolist(), "vel": tv[k].tolist(), "est_pos": ep[k].tolist(),
                      "est_vel": ev[k].tolist()})
    text = "\n".join(json.dumps(x) for x in lines) + "\n"
    (run_dir / truth_log_name(agent)).write_text(text + '{"type": "truth", "t": 17')  # cut


def estimate_tracks(run_dir: Path) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """The companions' (estimated) tracks of the synthetic run, at 25 Hz."""
    out = {}
    for agent in (1, 2, 3, 4):
        log = read_agent_log(run_dir / f"agent_{agent}.jsonl", agent)
        out[agent] = (log.t[::2], log.pos[::2])
    return out


def test_home_frame_to_mission_frame_is_exact() -> None:
    p = np.array([[1.0, 2.0, 3.0], [-5.0, 0.5, 10.0]])
    for agent in SPAWNS:
        back = home_enu_to_mission(mission_to_home(p, home_of(agent)), home_of(agent), ORIGIN)
        np.testing.assert_allclose(back, p, atol=1e-6)
    # home 40 m north: a point at the home is 40 m north of the origin
    at_home = home_enu_to_mission(np.zeros((1, 3)), home_of(3), ORIGIN)
    np.testing.assert_allclose(at_home[0], SPAWNS[3], atol=1e-6)


def test_truth_decides_the_collision_and_is_reported_beside_the_estimate(
    tmp_path: Path,
) -> None:
    write_synthetic_run(tmp_path, TETRA)
    tracks = estimate_tracks(tmp_path)
    t_end_form = 1_700_000_000.0 + 22.0
    for agent, (t, est) in tracks.items():
        true = est.copy()
        if agent in (1, 2):
            # in truth, 1 and 2 drifted towards each other during the formation (0.8 m each:
            # 0.4 m apart, c = 0.5 m) although their estimates kept the 2 m edge
            towards = (TETRA[1] - TETRA[0]) / D * (1.0 if agent == 1 else -1.0)
            late = (t > t_end_form - 5.0) & (t <= t_end_form)
            true[late] += 0.8 * towards
        write_truth(tmp_path, agent, t, true, est)
    g = tetra_geometry()
    run = load_run(tmp_path, g, origin=ORIGIN)
    assert run.has_truth and all(tr.bad_lines == 1 for tr in run.truth)  # the cut last line
    rep = build_report(run, mission="s", autopilot="px4", exit_codes={1: 0, 2: 0, 3: 0, 4: 0})
    assert OLD_FIELDS <= set(rep)
    assert rep["margin_source"] == "truth"
    assert rep["collision"] and rep["min_margin_m"] == pytest.approx(0.4 - 0.5, abs=0.02)
    assert rep["min_margin_estimate_m"] > 0.0 and rep["truth"]["collision"]
    assert not rep["success"] and rep["reason"].startswith("collision") and "(truth)" in rep[
        "reason"]
    # the estimate saw a converged formation; the truth's final edge 1-2 is 1.6 m short
    assert rep["converged"] and rep["max_final_distance_error_m"] < 0.02
    assert rep["truth"]["max_final_distance_error_m"] == pytest.approx(1.6, abs=0.02)
    # the same logs without the mission origin: no truth, estimate figures
    rep2 = build_report(load_run(tmp_path, g), mission="s", autopilot="px4",
                        exit_codes={1: 0, 2: 0, 3: 0, 4: 0})
    assert rep2["margin_source"] == "estimate" and rep2["truth"] is None
    assert rep2["success"] and rep2["min_margin_m"] == rep2["min_margin_estimate_m"]


def test_estimate_errors_from_the_truth_logs(tmp_path: Path) -> None:
    write_synthetic_run(tmp_path, TETRA)
    rng = np.random.default_rng(1)
    offset = np.array([0.1, -0.2, 0.3])
    for agent, (t, est) in estimate_tracks(tmp_path).items():
        noise = rng.normal(0.0, 0.05, size=est.shape)
        vel_err = rng.normal(0.0, 0.2, size=est.shape)
        write_truth(tmp_path, agent, t, est - offset - noise, est,
                    true_vel=np.zeros_like(est), est_vel=vel_err)
    rep = build_report(load_run(tmp_path, tetra_geometry(), origin=ORIGIN), mission="s",
                       autopilot="px4", exit_codes={1: 0, 2: 0, 3: 0, 4: 0})
    assert rep["margin_source"] == "truth" and rep["success"], rep["reason"]
    # truth = estimate shifted: same shape, so the truth's final errors are small as well
    assert rep["truth"]["max_final_distance_error_m"] < 0.2
    for agent in ("1", "2", "3", "4"):
        e = rep["truth"]["estimate_errors"][agent]
        np.testing.assert_allclose(e["pos_err_mean_m"], offset, atol=0.01)
        np.testing.assert_allclose(e["pos_err_rms_m"], np.hypot(offset, 0.05), atol=0.01)
        np.testing.assert_allclose(e["vel_err_rms_mps"], 0.2, atol=0.02)
        assert e["estimate"] == "px4_ekf2" and e["samples"] > 400


def test_truth_for_only_some_agents_falls_back_to_the_estimate(tmp_path: Path) -> None:
    write_synthetic_run(tmp_path, TETRA)
    for agent, (t, est) in estimate_tracks(tmp_path).items():
        if agent != 4:
            write_truth(tmp_path, agent, t, est, est)
    run = load_run(tmp_path, tetra_geometry(), origin=ORIGIN)
    assert not run.has_truth and run.truth[3] is None
    assert read_truth_log(tmp_path / "truth_9.jsonl", 9, ORIGIN) is None
    rep = build_report(run, mission="s", autopilot="px4", exit_codes={1: 0, 2: 0, 3: 0, 4: 0})
    assert rep["margin_source"] == "estimate" and rep["truth"] is None and rep["success"]
