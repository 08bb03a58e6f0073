"""Flight report of a `sim-bridge fly` run: metrics from the companions' flight logs, and plots.

Layers (kept apart so the maths is testable on synthetic logs):

- **Pure maths** (numpy arrays in, numbers out): :func:`edge_lengths`, :func:`signed_volumes`,
  :func:`pair_margins`, :func:`resample_tracks`, :func:`convergence`, :func:`formation_metrics`.
  Positions are mission-frame ENU metres, times are seconds (UNIX time as logged).
- **Log reading**: :func:`read_agent_log` parses one ``agent_<id>.jsonl`` (format in the
  contract: ``start``, ``state``, ``event`` and ``summary`` lines); a truncated last line (killed
  process) is skipped. :func:`read_truth_log` parses an emulator's ground-truth log
  ``truth_<id>.jsonl`` (:mod:`sim_bridge.truth`) into the mission's ENU frame.
- **Truth and estimate**: the companions' logs carry what each autopilot *estimated*; with an
  estimate-error model on (``--estimate``) that is not where the vehicles were. When every
  agent has a truth log, the collision flag and ``min_margin_m`` (physical safety) come from the
  truth (``margin_source = "truth"``), the estimate-based margin stays in
  ``min_margin_estimate_m``, and ``truth`` holds the final formation errors from the truth and
  each vehicle's estimate errors. The truth margin covers the whole time every emulator ran
  (their logs start before the companions' and end after them, so the last descents of a
  landing count). Convergence is judged on the estimate (what the companions fly on). Without
  truth logs, ``margin_source = "estimate"`` and ``truth`` is null.
- **Assembly**: :func:`build_report` turns the logs of a run directory plus the mission's
  geometry into the ``report.json`` dictionary; :func:`write_report` writes it.
- **Plots** (matplotlib, Agg backend): :func:`plot_report`.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cliutil.jsonio import write_json_atomic

#: Phases (names as logged) that belong to the formation part of the mission.
FORMATION_PHASES = frozenset({"FORMATION", "HOLD"})
LANDED_PHASE = "LANDED"


# --------------------------------------------------------------------------------------------
# Geometry of the desired formation
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Geometry:
    """What the report needs of a formation: agent ids, edges, volume tuples, c_ij.

    ``edges`` (E, 2) and ``volumes`` (L, 4) hold agent INDICES (ordered tuples for volumes);
    ``distances_m`` (E,) the desired d_ij; ``volumes_m3`` (L,) the desired signed alpha*;
    ``collision_m`` (N, N) c_ij = (rho_i + rho_j) / 2.
    """

    ids: tuple[int, ...]
    edges: np.ndarray
    distances_m: np.ndarray
    volumes: np.ndarray
    volumes_m3: np.ndarray
    collision_m: np.ndarray

    @classmethod
    def from_spec(cls, spec: Any) -> Geometry:
        """Build from a ``companion.formation.FormationSpec``."""
        diam = np.asarray(spec.diameters_m, dtype=float)
        return cls(
            ids=tuple(int(i) for i in spec.ids),
            edges=np.asarray(spec.edges, dtype=int).reshape(-1, 2),
            distances_m=np.asarray(spec.distances_m, dtype=float).reshape(-1),
            volumes=np.asarray(spec.volumes, dtype=int).reshape(-1, 4),
            volumes_m3=np.asarray(spec.volumes_m3, dtype=float).reshape(-1),
            collision_m=(diam[:, None] + diam[None, :]) / 2.0,
        )


# --------------------------------------------------------------------------------------------
# Pure maths
# --------------------------------------------------------------------------------------------


def edge_lengths(q: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Lengths r_ij (m) of ``edges`` (E, 2 indices) for positions ``q`` (..., N, 3) -> (..., E)."""
    q = np.asarray(q, dtype=float)
    edges = np.asarray(edges, dtype=int).reshape(-1, 2)
    return np.linalg.norm(q[..., edges[:, 1], :] - q[..., edges[:, 0], :], axis=-1)


def signed_volumes(q: np.ndarray, tuples: np.ndarray) -> np.ndarray:
    """Signed volumes alpha_ijkm = det[r_ij, r_ik, r_im] / 6 (m^3) of ordered ``tuples`` (L, 4)
    for positions ``q`` (..., N, 3) in a right-handed frame (ENU) -> (..., L)."""
    from companion.formation.volume import signed_volume  # the one definition of eq. 3

    q = np.asarray(q, dtype=float)
    t = np.asarray(tuples, dtype=int).reshape(-1, 4)
    return signed_volume(
        q[..., t[:, 0], :], q[..., t[:, 1], :], q[..., t[:, 2], :], q[..., t[:, 3], :]
    )


def pair_margins(q: np.ndarray, collision_m: np.ndarray) -> np.ndarray:
    """Smallest r_ij - c_ij (m) over all pairs i < j at each sample: ``q`` (..., N, 3),
    ``collision_m`` (N, N) -> (...). ``inf`` when there are fewer than two agents."""
    q = np.asarray(q, dtype=float)
    n = q.shape[-2]
    if n < 2:
        return np.full(q.shape[:-2], np.inf)
    i, j = np.triu_indices(n, k=1)
    r = np.linalg.norm(q[..., j, :] - q[..., i, :], axis=-1)
    return np.min(r - np.asarray(collision_m, dtype=float)[i, j], axis=-1)


def resample_tracks(
    tracks: Sequence[tuple[np.ndarray, np.ndarray]], dt_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Resample per-agent tracks onto one time base by linear interpolation.

    ``tracks[i] = (t (K_i,) s increasing, pos (K_i, 3) m)``. The common base runs every ``dt_s``
    over the span where every agent has data (latest first sample to earliest last sample).
    Returns ``(t (T,), q (T, N, 3))``; ``T = 0`` when the spans do not overlap or a track is empty.
    """
    if not tracks or any(len(t) == 0 for t, _ in tracks):
        return np.zeros(0), np.zeros((0, len(tracks), 3))
    t0 = max(float(t[0]) for t, _ in tracks)
    t1 = min(float(t[-1]) for t, _ in tracks)
    if t1 < t0:
        return np.zeros(0), np.zeros((0, len(tracks), 3))
    n = int(math.floor((t1 - t0) / dt_s + 1e-9)) + 1
    grid = t0 + dt_s * np.arange(n)
    q = np.empty((n, len(tracks), 3))
    for a, (t, pos) in enumerate(tracks):
        for k in range(3):
            q[:, a, k] = np.interp(grid, t, pos[:, k])
    return grid, q


def within_tolerance(
    lengths_m: np.ndarray,
    volumes_m3: np.ndarray,
    geometry: Geometry,
    distance_tol: float,
    volume_tol: float,
    distance_tol_m: float = 0.0,
    volume_tol_m: float = 0.0,
    gradients_m2: np.ndarray | None = None,
) -> np.ndarray:
    """Per sample (no filter): every edge within max(``distance_tol_m``, ``distance_tol *
    d_ij``) of d_ij and every volume within max(``volume_tol_m * g``, ``volume_tol *
    |alpha*|``) of alpha* with alpha*'s sign (the rule of :mod:`companion.convergence`; ``g``
    (T, L) m^2 from :func:`volume_gradients`, needed when ``volume_tol_m`` > 0).
    (T, E), (T, L) -> (T,) bool."""
    from companion.convergence import ConvergenceRule, within

    rule = ConvergenceRule(distance_tol, volume_tol, distance_tol_m, volume_tol_m, 0.0, 1.0)
    vols = np.asarray(volumes_m3, float)
    g = np.zeros(vols.shape) if gradients_m2 is None else gradients_m2
    return within(rule, np.asarray(lengths_m, float) - geometry.distances_m, geometry.distances_m,
                  vols - geometry.volumes_m3, geometry.volumes_m3, g)


def volume_gradients(q: np.ndarray, tuples: np.ndarray) -> np.ndarray:
    """g = max_k |d alpha / d q_k| (m^2) of ordered ``tuples`` (L, 4) for positions ``q``
    (..., N, 3) ENU m -> (..., L) (see :func:`companion.convergence.volume_gradient_m2`)."""
    from companion.convergence import volume_gradient_m2

    t = np.asarray(tuples, dtype=int).reshape(-1, 4)
    return volume_gradient_m2(np.asarray(q, dtype=float)[..., t, :])


def convergence(t_s: np.ndarray, ok: np.ndarray) -> float | None:
    """Time (s, relative to ``t_s[0]``) from which ``ok`` holds at every later sample through
    the last one; ``None`` if it does not hold at the last sample (or there are no samples)."""
    ok = np.asarray(ok, dtype=bool)
    if ok.size == 0 or not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    first = 0 if bad.size == 0 else int(bad[-1]) + 1
    return float(t_s[first] - t_s[0])


@dataclass
class FormationMetrics:
    """Formation-window results (all SI; ``None`` where there was no data)."""

    converged: bool = False
    convergence_time_s: float | None = None
    max_final_distance_error_m: float | None = None
    max_final_volume_error_m3: float | None = None
    volume_signs_ok: bool = False
    formation_duration_s: float | None = None


def formation_metrics(
    t_s: np.ndarray,
    q: np.ndarray,
    geometry: Geometry,
    distance_tol: float = 0.01,
    volume_tol: float = 0.02,
    rule: Any = None,
) -> FormationMetrics:
    """Convergence and final errors over a formation window: ``t_s`` (T,), ``q`` (T, N, 3) ENU m.

    Converged: from some sample on, through the window's end, the CONVERGED state of ``rule``
    (a :class:`companion.convergence.ConvergenceRule`: tolerances, filtered errors,
    hysteresis; the companion's own definition) holds. Without ``rule``: every edge within
    ``distance_tol`` (fraction of d_ij) and every volume within ``volume_tol`` (fraction of
    |alpha*|) with the right sign at each sample. Final errors are taken at the last sample.
    """
    from companion.convergence import ConvergenceRule, converged_series

    m = FormationMetrics()
    if len(t_s) == 0:
        return m
    if rule is None:
        rule = ConvergenceRule.relative(distance_tol, volume_tol)
    lengths = edge_lengths(q, geometry.edges)
    vols = signed_volumes(q, geometry.volumes)
    ok = converged_series(
        rule, t_s, lengths - geometry.distances_m, geometry.distances_m,
        vols - geometry.volumes_m3, geometry.volumes_m3, volume_gradients(q, geometry.volumes),
    )
    tc = convergence(t_s, ok)
    m.converged = tc is not None
    m.convergence_time_s = tc
    m.formation_duration_s = float(t_s[-1] - t_s[0])
    m.max_final_distance_error_m = (
        float(np.max(np.abs(lengths[-1] - geometry.distances_m))) if lengths.shape[-1] else 0.0
    )
    if geometry.volumes_m3.size:
        m.max_final_volume_error_m3 = float(np.max(np.abs(vols[-1] - geometry.volumes_m3)))
        m.volume_signs_ok = bool(np.all(np.sign(vols[-1]) == np.sign(geometry.volumes_m3)))
    else:
        m.max_final_volume_error_m3 = 0.0
        m.volume_signs_ok = True
    return m


def percentile(values: Iterable[float], p: float) -> float | None:
    """``p``-th percentile of ``values`` (None if empty)."""
    a = np.asarray(list(values), dtype=float)
    a = a[np.isfinite(a)]
    return float(np.percentile(a, p)) if a.size else None


# --------------------------------------------------------------------------------------------
# Flight logs
# --------------------------------------------------------------------------------------------


@dataclass
class AgentLog:
    """One companion's flight log (``agent_<id>.jsonl``), parsed."""

    agent: int
    start: dict[str, Any] | None = None
    t: np.ndarray = field(default_factory=lambda: np.zeros(0))  # state times, s
    pos: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # ENU m
    phases: list[str] = field(default_factory=list)  # phase name per state line
    states: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    summary: dict[str, Any] | None = None
    bad_lines: int = 0
    no_position_lines: int = 0  # state lines before the first position fix (pos null)
    last_state_phase: tuple[float, str] | None = None  # (t, phase) of the last state line

    def last_phase(self) -> str | None:
        """The agent's latest phase (state lines, phase events, summary)."""
        best_t, best = -math.inf, None
        if self.last_state_phase is not None:
            best_t, best = self.last_state_phase
        for ev in self.events:
            if ev.get("t", -math.inf) >= best_t and ev.get("event") == "phase":
                name = _phase_from_detail(ev.get("detail", ""))
                if name:
                    best_t, best = ev["t"], name
        if self.summary and self.summary.get("phase"):
            best = str(self.summary["phase"]).upper()
        return best

    def formation_span(self) -> tuple[float, float] | None:
        """(first, last) state time (s) in a formation phase (FORMATION/HOLD) for its first
        contiguous formation stretch, or None."""
        idx = [k for k, p in enumerate(self.phases) if p in FORMATION_PHASES]
        if not idx:
            return None
        first = idx[0]
        last = first
        while last + 1 < len(self.phases) and self.phases[last + 1] in FORMATION_PHASES:
            last += 1
        return float(self.t[first]), float(self.t[last])


def _phase_from_detail(detail: str) -> str | None:
    """Phase name from a phase event's detail such as 'TAKEOFF -> FORMATION' or 'FORMATION'."""
    from companion.status import Phase

    names = set(Phase.__members__)
    for token in reversed(str(detail or "").replace("->", " ").replace(",", " ").split()):
        if token.upper().strip(".:;()") in names:
            return token.upper().strip(".:;()")
    return None


def json_records(text: str) -> tuple[list[dict], int]:
    """The JSON-object lines of a JSON-lines text, and how many non-blank lines were not one
    (malformed, truncated by a killed process, or not an object)."""
    records: list[dict] = []
    bad = 0
    for line in text.splitlines():
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            bad += 1
            continue
        if isinstance(rec, dict):
            records.append(rec)
        else:
            bad += 1
    return records, bad


def read_agent_log(path: Path, agent: int) -> AgentLog:
    """Parse one JSON-lines flight log; malformed or truncated lines are counted and skipped."""
    log = AgentLog(agent=agent)
    ts: list[float] = []
    ps: list[list[float]] = []
    try:
        text = Path(path).read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        return log
    records, log.bad_lines = json_records(text)
    for rec in records:
        kind = rec.get("type")
        if kind == "state":
            pos = rec.get("pos")
            t = rec.get("t")
            if isinstance(t, int | float) and rec.get("phase"):
                phase = str(rec["phase"]).upper()
                if log.last_state_phase is None or t >= log.last_state_phase[0]:
                    log.last_state_phase = (float(t), phase)
            if pos is None and isinstance(t, int | float):
                log.no_position_lines += 1
                continue
            if (
                not isinstance(pos, list)
                or len(pos) != 3
                or not isinstance(t, int | float)
                or any(not isinstance(v, int | float) for v in pos)
            ):
                log.bad_lines += 1
                continue
            ts.append(float(t))
            ps.append([float(v) for v in pos])
            log.phases.append(str(rec.get("phase", "")).upper())
            log.states.append(rec)
        elif kind == "event":
            log.events.append(rec)
        elif kind == "summary":
            log.summary = rec
        elif kind == "start":
            log.start = rec
    if ts:
        order = np.argsort(np.asarray(ts), kind="stable")
        log.t = np.asarray(ts)[order]
        log.pos = np.asarray(ps)[order]
        log.phases = [log.phases[k] for k in order]
        log.states = [log.states[k] for k in order]
    return log


def agent_figures(log: AgentLog) -> dict[str, Any]:
    """Per-agent figures: from the summary line when there is one, else from the state lines."""
    s = log.summary or {}
    form = [st for st, p in zip(log.states, log.phases, strict=True) if p in FORMATION_PHASES]
    ages = [
        float(v)
        for st in form
        for v in (st.get("nbr_age_ms") or {}).values()
        if isinstance(v, int | float)
    ]
    rate = None
    if len(form) >= 2:
        span = float(form[-1]["t"]) - float(form[0]["t"])
        rate = (len(form) - 1) / span if span > 0 else None
    counts = Counter(str(ev.get("event", "?")) for ev in log.events)
    out: dict[str, Any] = {
        "control_rate_hz": _num(s.get("control_rate_hz"), rate),
        "setpoints_sent": _num(
            s.get("setpoints_sent"), sum(1 for st in log.states if st.get("u") is not None)
        ),
        "neighbour_age_ms_p50": _num(s.get("neighbour_age_ms_p50"), percentile(ages, 50)),
        "neighbour_age_ms_p99": _num(s.get("neighbour_age_ms_p99"), percentile(ages, 99)),
        "events": dict(sorted(counts.items())),
        "last_phase": log.last_phase(),
        "summary_ok": s.get("ok") if log.summary else None,
        "failure_reason": (s.get("reason") if log.summary and not s.get("ok") else None),
        "state_lines": len(log.states),
    }
    for key in ("loop_compute_ms_p50", "loop_compute_ms_p99", "period_jitter_ms_p99"):
        if key in s:
            out[key] = s[key]
    if log.bad_lines:
        out["bad_log_lines"] = log.bad_lines
    return out


def _num(preferred: Any, fallback: Any) -> Any:
    return preferred if isinstance(preferred, int | float) else fallback


def truth_log_name(agent: int) -> str:
    """File name of agent ``agent``'s ground-truth log in a run directory."""
    return f"truth_{agent}.jsonl"


@dataclass
class TruthTrack:
    """One emulated vehicle's ground truth (``truth_<id>.jsonl``) in the mission's ENU frame."""

    agent: int
    home: tuple[float, float, float] | None = None  # lat deg, lon deg, alt m AMSL
    t: np.ndarray = field(default_factory=lambda: np.zeros(0))  # UNIX time, s
    pos: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # true, ENU m
    vel: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # true, ENU m/s
    est_pos: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # estimate, ENU m
    est_vel: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # estimate, ENU m/s
    estimate: str | None = None  # the vehicle's estimate model name
    bad_lines: int = 0


def home_enu_to_mission(p_home_enu: np.ndarray, home: Sequence[float],
                        origin: Sequence[float]) -> np.ndarray:
    """ENU m about ``home`` (K, 3) -> ENU m about the mission ``origin`` (lat, lon, alt)."""
    import pymap3d

    p = np.asarray(p_home_enu, dtype=float).reshape(-1, 3)
    lat, lon, alt = pymap3d.enu2geodetic(p[:, 0], p[:, 1], p[:, 2], *home)
    e, n, u = pymap3d.geodetic2enu(lat, lon, alt, *origin)
    return np.stack([np.asarray(e), np.asarray(n), np.asarray(u)], axis=-1).reshape(-1, 3)


def _origin_tuple(origin: Any) -> tuple[float, float, float]:
    if hasattr(origin, "lat"):
        return (float(origin.lat), float(origin.lon), float(origin.alt))
    lat, lon, alt = origin
    return (float(lat), float(lon), float(alt))


def read_truth_log(path: Path, agent: int, origin: Any) -> TruthTrack | None:
    """Parse a truth log (None if the file does not exist) and convert its positions from the
    vehicle's home (header line) to the mission ENU about ``origin`` (an object with lat, lon,
    alt, or a 3-tuple). Malformed lines are counted and skipped."""
    try:
        text = Path(path).read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        return None
    tr = TruthTrack(agent=agent)
    rows: list[list[float]] = []
    records, tr.bad_lines = json_records(text)
    for rec in records:
        if rec.get("type") == "truth_start":
            home = rec.get("home")
            if isinstance(home, list) and len(home) == 3:
                tr.home = (float(home[0]), float(home[1]), float(home[2]))
            tr.estimate = rec.get("estimate")
        elif rec.get("type") == "truth":
            try:
                row = [float(rec["t"])]
                for key in ("pos", "vel", "est_pos", "est_vel"):
                    v = rec[key]
                    if len(v) != 3:
                        raise ValueError(key)
                    row += [float(x) for x in v]
            except (KeyError, TypeError, ValueError):
                tr.bad_lines += 1
                continue
            rows.append(row)
    if not rows or tr.home is None:
        return tr
    a = np.asarray(rows)
    a = a[np.argsort(a[:, 0], kind="stable")]
    o = _origin_tuple(origin)
    tr.t = a[:, 0]
    tr.pos = home_enu_to_mission(a[:, 1:4], tr.home, o)
    tr.vel = a[:, 4:7]
    tr.est_pos = home_enu_to_mission(a[:, 7:10], tr.home, o)
    tr.est_vel = a[:, 10:13]
    return tr


def estimate_errors(tr: TruthTrack) -> dict[str, Any]:
    """A vehicle's estimate errors from its truth log: RMS and mean of est - truth per ENU axis
    (position m, velocity m/s)."""
    if not len(tr.t):
        return {"samples": 0}
    dp = tr.est_pos - tr.pos
    dv = tr.est_vel - tr.vel

    def r(x: np.ndarray) -> list[float]:
        return [round(float(v), 4) for v in x]

    return {
        "samples": int(len(tr.t)),
        "estimate": tr.estimate,
        "pos_err_rms_m": r(np.sqrt(np.mean(dp * dp, axis=0))),
        "pos_err_mean_m": r(np.mean(dp, axis=0)),
        "vel_err_rms_mps": r(np.sqrt(np.mean(dv * dv, axis=0))),
    }


# --------------------------------------------------------------------------------------------
# Assembly
# --------------------------------------------------------------------------------------------


@dataclass
class RunData:
    """Everything the report and plots are made from (logs plus resampled arrays)."""

    geometry: Geometry
    logs: list[AgentLog]
    t: np.ndarray  # (T,) common time base over the whole flight, s
    q: np.ndarray  # (T, N, 3) ENU m
    window: tuple[float, float] | None  # formation phase (start, end), s
    truth: list[TruthTrack | None] = field(default_factory=list)  # per agent (None: no log)
    truth_t: np.ndarray | None = None  # (Tt,) common time base of the truth, s (all agents)
    truth_q: np.ndarray | None = None  # (Tt, N, 3) true positions, mission ENU m

    @property
    def has_truth(self) -> bool:
        """True when every agent has a truth log and they overlap in time."""
        return self.truth_t is not None and len(self.truth_t) > 0


def formation_window(logs: Sequence[AgentLog]) -> tuple[float, float] | None:
    """The formation phase of the run: from the first agent entering it to the first agent
    leaving it (s). None if some agent never reached it."""
    spans = [log.formation_span() for log in logs]
    if not spans or any(s is None for s in spans):
        return None
    start = min(s[0] for s in spans)  # type: ignore[index]
    end = min(s[1] for s in spans)  # type: ignore[index]
    return (start, end) if end > start else None


def load_run(run_dir: Path, geometry: Geometry, dt_s: float = 0.02,
             origin: Any = None) -> RunData:
    """Read every ``agent_<id>.jsonl`` of ``run_dir`` (ids from ``geometry``) and resample;
    with the mission ``origin`` (lat, lon, alt) also every ``truth_<id>.jsonl``."""
    logs = [read_agent_log(Path(run_dir) / f"agent_{i}.jsonl", i) for i in geometry.ids]
    t, q = resample_tracks([(log.t, log.pos) for log in logs], dt_s)
    run = RunData(geometry, logs, t, q, formation_window(logs))
    if origin is not None:
        run.truth = [read_truth_log(Path(run_dir) / truth_log_name(i), i, origin)
                     for i in geometry.ids]
        if run.truth and all(tr is not None and len(tr.t) for tr in run.truth):
            run.truth_t, run.truth_q = resample_tracks(
                [(tr.t, tr.pos) for tr in run.truth if tr is not None], dt_s)
    return run


def truth_figures(run: RunData, distance_tol: float, volume_tol: float) -> dict[str, Any] | None:
    """The report's ``truth`` sub-dictionary (None without truth logs for every agent)."""
    if not run.has_truth:
        return None
    g = run.geometry
    tt, tq = run.truth_t, run.truth_q
    assert tt is not None and tq is not None
    margins = pair_margins(tq, g.collision_m)
    out: dict[str, Any] = {
        "min_margin_m": float(np.min(margins)),
        "collision": bool(np.min(margins) <= 0.0),
        "max_final_distance_error_m": None,
        "max_final_volume_error_m3": None,
        "volume_signs_ok": None,
        "estimate_errors": {
            str(tr.agent): estimate_errors(tr) for tr in run.truth if tr is not None
        },
    }
    if run.window is not None:
        sel = (tt >= run.window[0]) & (tt <= run.window[1])
        if sel.any():
            fm = formation_metrics(tt[sel], tq[sel], g, distance_tol, volume_tol)
            out["max_final_distance_error_m"] = fm.max_final_distance_error_m
            out["max_final_volume_error_m3"] = fm.max_final_volume_error_m3
            out["volume_signs_ok"] = fm.volume_signs_ok
    return out


def build_report(
    run: RunData,
    *,
    mission: str,
    autopilot: str,
    distance_tol: float = 0.01,
    volume_tol: float = 0.02,
    exit_codes: dict[int, int | None] | None = None,
    failure_reason: str | None = None,
    extra: dict[str, Any] | None = None,
    rule: Any = None,
) -> dict[str, Any]:
    """The ``report.json`` dictionary of a run.

    ``rule``: the mission's :class:`companion.convergence.ConvergenceRule` (None: relative
    ``distance_tol`` / ``volume_tol`` only, unfiltered); its fields go into the report.

    ``exit_codes`` maps agent id -> companion exit status (None: killed / unknown);
    ``failure_reason`` is the launcher's own reason (timeout, interrupted, a process failed).
    ``success`` is true only if every companion exited 0, the formation converged, the final
    volume signs are right, no pair came within c_ij, and every agent landed and disarmed.
    """
    g = run.geometry
    fm = FormationMetrics()
    if run.window is not None and len(run.t):
        sel = (run.t >= run.window[0]) & (run.t <= run.window[1])
        fm = formation_metrics(run.t[sel], run.q[sel], g, distance_tol, volume_tol, rule)
    margins = pair_margins(run.q, g.collision_m) if len(run.t) else np.zeros(0)
    min_margin_est = float(np.min(margins)) if margins.size else None
    truth = truth_figures(run, distance_tol, volume_tol)
    source = "truth" if truth is not None else "estimate"
    min_margin = truth["min_margin_m"] if truth is not None else min_margin_est
    agents = {str(log.agent): agent_figures(log) for log in run.logs}
    landed = bool(run.logs) and all(log.last_phase() == LANDED_PHASE for log in run.logs)
    codes = exit_codes or {}
    for log in run.logs:
        agents[str(log.agent)]["exit_code"] = codes.get(log.agent)
    collision = min_margin is not None and min_margin <= 0.0

    reason = failure_reason
    if reason is None:
        reason = _first_failure(run, codes, fm, collision, landed, min_margin, source)
    success = reason is None
    report: dict[str, Any] = {
        "mission": mission,
        "agents": len(g.ids),
        "agent_ids": list(g.ids),
        "autopilot": autopilot,
        "success": success,
        "reason": reason or "mission completed",
        "converged": fm.converged,
        "convergence_time_s": fm.convergence_time_s,
        "max_final_distance_error_m": fm.max_final_distance_error_m,
        "max_final_volume_error_m3": fm.max_final_volume_error_m3,
        "volume_signs_ok": fm.volume_signs_ok,
        "min_margin_m": min_margin,
        "collision": collision,
        "margin_source": source,
        "min_margin_estimate_m": min_margin_est,
        "landed_disarmed": landed,
        "formation_duration_s": fm.formation_duration_s,
        "distance_tolerance": distance_tol,
        "volume_tolerance": volume_tol,
        **_rule_fields(rule, distance_tol, volume_tol),
        "flight_duration_s": float(run.t[-1] - run.t[0]) if len(run.t) else None,
        "per_agent": agents,
        "truth": truth,
    }
    if extra:
        report.update(extra)
    return report


def _rule_fields(rule: Any, distance_tol: float, volume_tol: float) -> dict[str, Any]:
    """report.json fields naming the convergence criterion (see companion.convergence)."""
    from companion.convergence import ConvergenceRule

    used = rule if rule is not None else ConvergenceRule.relative(distance_tol, volume_tol)
    out = used.report_fields()
    out.pop("distance_tolerance")
    out.pop("volume_tolerance")
    return out


def _first_failure(
    run: RunData,
    codes: dict[int, int | None],
    fm: FormationMetrics,
    collision: bool,
    landed: bool,
    min_margin: float | None,
    margin_source: str = "estimate",
) -> str | None:
    """The first reason (one line) why the run is not a success, or None."""
    for log in run.logs:
        why = (log.summary or {}).get("reason") or "no summary line in its log"
        if codes:
            code = codes.get(log.agent)
            if code != 0:
                status = "was stopped" if code is None else f"exited {code}"
                return f"agent {log.agent}: companion {status}: {why}"
        elif not (log.summary or {}).get("ok"):
            return f"agent {log.agent}: companion did not complete: {why}"
    if run.window is None:
        never = [log.agent for log in run.logs if log.formation_span() is None]
        return f"agents {never} never reached the formation phase"
    if collision:
        return f"collision: smallest pair margin {min_margin:.3f} m <= 0 ({margin_source})"
    if not fm.converged:
        return (
            "formation did not converge: final max distance error "
            f"{fm.max_final_distance_error_m:.3f} m, volume error "
            f"{fm.max_final_volume_error_m3:.3f} m^3"
        )
    if not fm.volume_signs_ok:
        return "final volume signs wrong (mirrored formation)"
    if not landed:
        bad = [(log.agent, log.last_phase()) for log in run.logs if log.last_phase() != "LANDED"]
        return f"not landed and disarmed: {bad}"
    return None


def write_report(run_dir: Path, report: dict[str, Any]) -> Path:
    """Write ``report.json`` into ``run_dir``: strict JSON (NaN/inf as null), atomically
    (:func:`cliutil.jsonio.write_json_atomic`: temp file, fsync, os.replace)."""
    return write_json_atomic(Path(run_dir) / "report.json", _clean(report))


def _clean(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.generic):
        return _clean(obj.item())
    return obj


# --------------------------------------------------------------------------------------------
# Plots
# --------------------------------------------------------------------------------------------


def plot_report(run: RunData, out_dir: Path, title: str = "") -> list[Path]:
    """Draw the paper-style figures into ``out_dir``; returns the PNG paths written.

    trajectories.png (3-D paths, final formation's edges), distance_errors.png (r_ij - d_ij),
    volumes.png (alpha_s against alpha*_s), margin.png (min over pairs of r_ij - c_ij).
    Time axes are seconds from the start of the formation phase (or of the logs)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    g = run.geometry
    written: list[Path] = []
    if len(run.t) == 0:
        return written
    t0 = run.window[0] if run.window else run.t[0]
    tt = run.t - t0
    end = len(run.t) - 1
    if run.window is not None:
        end = int(np.searchsorted(run.t, run.window[1], side="right")) - 1
    q_final = run.q[max(end, 0)]

    def shade(ax: Any) -> None:
        if run.window is not None:
            ax.axvspan(0.0, run.window[1] - t0, color="0.92", zorder=0, label="formation phase")

    # 3-D trajectories with the final formation.
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    for log in run.logs:
        if len(log.t):
            ax.plot(log.pos[:, 0], log.pos[:, 1], log.pos[:, 2], lw=1, label=f"agent {log.agent}")
            ax.scatter(*log.pos[0], marker="o", s=15)
    for i, j in g.edges:
        seg = q_final[[i, j]]
        ax.plot(seg[:, 0], seg[:, 1], seg[:, 2], "k-", lw=1.5)
    ax.scatter(q_final[:, 0], q_final[:, 1], q_final[:, 2], c="k", s=30, marker="^")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_zlabel("z up (m)")
    ax.set_title(f"{title} trajectories; final formation in black".strip())
    ax.legend(fontsize="small")
    written.append(_save(fig, out_dir / "trajectories.png", plt))

    lengths = edge_lengths(run.q, g.edges)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    shade(ax)
    for e, (i, j) in enumerate(g.edges):
        ax.plot(tt, lengths[:, e] - g.distances_m[e], lw=1, label=f"{g.ids[i]}-{g.ids[j]}")
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_xlabel("time from formation start (s)")
    ax.set_ylabel("r_ij - d_ij (m)")
    ax.set_title(f"{title} distance errors".strip())
    if len(g.edges) <= 12:
        ax.legend(fontsize="small", ncol=3)
    written.append(_save(fig, out_dir / "distance_errors.png", plt))

    if g.volumes_m3.size:
        vols = signed_volumes(run.q, g.volumes)
        fig, ax = plt.subplots(figsize=(8, 4.5))
        shade(ax)
        for s, tup in enumerate(g.volumes):
            (line,) = ax.plot(tt, vols[:, s], lw=1, label="".join(f"{g.ids[k]}," for k in tup))
            ax.axhline(g.volumes_m3[s], color=line.get_color(), ls="--", lw=0.8)
        ax.set_xlabel("time from formation start (s)")
        ax.set_ylabel("signed volume alpha (m^3); dashed: alpha*")
        ax.set_title(f"{title} signed volumes".strip())
        if len(g.volumes) <= 12:
            ax.legend(fontsize="small")
        written.append(_save(fig, out_dir / "volumes.png", plt))

    margins = pair_margins(run.q, g.collision_m)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    shade(ax)
    if run.has_truth:
        assert run.truth_t is not None and run.truth_q is not None
        ax.plot(run.truth_t - t0, pair_margins(run.truth_q, g.collision_m), lw=1,
                label="truth (emulator)")
    ax.plot(tt, margins, lw=1, label="estimate (companions' logs)" if run.has_truth else None)
    ax.axhline(0.0, color="r", lw=0.8, label="contact (r_ij = c_ij)")
    ax.set_xlabel("time from formation start (s)")
    ax.set_ylabel("min over pairs of r_ij - c_ij (m)")
    ax.set_title(f"{title} smallest pair margin".strip())
    ax.legend(fontsize="small")
    written.append(_save(fig, out_dir / "margin.png", plt))
    return written


def _save(fig: Any, path: Path, plt: Any) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
