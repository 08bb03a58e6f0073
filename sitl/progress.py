"""Live progress of a `sim-bridge fly` run, from the companions' growing flight logs.

:class:`Progress` keeps the latest phase and position of every agent (one :class:`LogFollower`
per ``agent_<id>.jsonl``) and derives the formation's worst distance error and smallest pair
margin from them; :meth:`Progress.render` draws the live table (rich).
"""

from __future__ import annotations

import contextlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sitl import report as rpt


class LogFollower:
    """Follows one growing JSON-lines file; yields complete new records."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._offset = 0
        self._partial = b""

    def read(self) -> list[dict[str, Any]]:
        try:
            with open(self.path, "rb") as f:
                f.seek(self._offset)
                data = f.read()
        except FileNotFoundError:
            return []
        self._offset += len(data)
        data = self._partial + data
        *lines, self._partial = data.split(b"\n")
        out = []
        for line in lines:
            with contextlib.suppress(ValueError):
                rec = json.loads(line)
                if isinstance(rec, dict):
                    out.append(rec)
        return out


@dataclass
class AgentView:
    phase: str = "STARTING"
    pos: np.ndarray | None = None
    last_event: str = ""
    t: float = 0.0


class Progress:
    """Latest phase and position per agent from the flight logs; formation errors from them."""

    def __init__(self, run_dir: Path, geometry: rpt.Geometry) -> None:
        self.geometry = geometry
        self.followers = {i: LogFollower(run_dir / f"agent_{i}.jsonl") for i in geometry.ids}
        self.views = {i: AgentView() for i in geometry.ids}
        self.min_margin_seen: float | None = None
        self._reported: dict[int, str] = {}

    def phase_changes(self) -> list[tuple[int, str]]:
        """(agent, new phase) for every agent whose phase changed since the last call."""
        out = []
        for i, v in self.views.items():
            if v.phase != "STARTING" and self._reported.get(i) != v.phase:
                self._reported[i] = v.phase
                out.append((i, v.phase))
        return out

    def update(self) -> None:
        for i, fol in self.followers.items():
            v = self.views[i]
            for rec in fol.read():
                kind = rec.get("type")
                if kind == "state":
                    v.phase = str(rec.get("phase", v.phase)).upper()
                    pos = rec.get("pos")
                    if isinstance(pos, list) and len(pos) == 3:
                        v.pos = np.asarray(pos, dtype=float)
                    v.t = float(rec.get("t", v.t))
                elif kind == "event":
                    v.last_event = f"{rec.get('event', '')}: {rec.get('detail', '')}"[:60]
                    name = rpt._phase_from_detail(str(rec.get("detail", "")))
                    if rec.get("event") == "phase" and name:
                        v.phase = name
                elif kind == "summary":
                    v.last_event = f"summary: {'ok' if rec.get('ok') else rec.get('reason')}"[:60]
        m = self.current_margin()
        if m is not None:
            self.min_margin_seen = (
                m if self.min_margin_seen is None else min(m, self.min_margin_seen)
            )

    def _q(self) -> np.ndarray | None:
        if any(v.pos is None for v in self.views.values()):
            return None
        return np.stack([self.views[i].pos for i in self.geometry.ids])  # type: ignore[misc]

    def worst_distance_error(self) -> float | None:
        """max |r_ij - d_ij| (m) over the edges, from the latest positions."""
        q = self._q()
        if q is None or not len(self.geometry.edges):
            return None
        return float(
            np.max(np.abs(rpt.edge_lengths(q, self.geometry.edges) - self.geometry.distances_m))
        )

    def current_margin(self) -> float | None:
        """min r_ij - c_ij (m) over all pairs, from the latest positions."""
        q = self._q()
        return None if q is None else float(rpt.pair_margins(q, self.geometry.collision_m))

    def render(self, elapsed_s: float, title: str) -> Any:
        from rich.table import Table

        werr = self.worst_distance_error()
        marg = self.current_margin()
        caption = (
            f"elapsed {elapsed_s:6.1f} s | worst distance error "
            f"{'-' if werr is None else f'{werr:.3f} m'} | smallest pair margin "
            f"{'-' if marg is None else f'{marg:.2f} m'} (min so far "
            f"{'-' if self.min_margin_seen is None else f'{self.min_margin_seen:.2f} m'})"
        )
        table = Table(title=title, caption=caption, expand=False)
        table.add_column("agent", justify="right")
        table.add_column("phase")
        table.add_column("position ENU (m)")
        table.add_column("last event")
        for i, v in self.views.items():
            pos = "-" if v.pos is None else " ".join(f"{x:6.2f}" for x in v.pos)
            table.add_row(str(i), v.phase, pos, v.last_event)
        return table
