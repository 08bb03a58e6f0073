"""PNG plots of one simulated run in the paper's style (matplotlib, Agg backend, no display).

Input: a :class:`companion.formation.batch.Trajectory` (ENU m, s) and its FormationSpec.
Files: ``trajectories.png`` (3-D paths, start/end markers, the final formation drawn),
``distance_errors.png`` (r_ij - d_ij per edge), ``volumes.png`` (alpha_s with alpha*_s
dashed), ``margin.png`` (smallest r_ij - c_ij over time).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _colors(n: int) -> list:
    cmap = plt.get_cmap("tab10" if n <= 10 else "tab20")
    return [cmap(i % cmap.N) for i in range(n)]


def plot_run(traj, spec, out_dir: str | Path, title: str = "") -> list[Path]:
    """Write the four PNGs of ``traj`` into ``out_dir``; return their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = np.asarray(traj.t_s)
    q = np.asarray(traj.q_m)  # (T, N, 3)
    n = q.shape[1]
    col = _colors(n)
    paths: list[Path] = []

    # 3-D trajectories with the final formation
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    for i in range(n):
        ax.plot(q[:, i, 0], q[:, i, 1], q[:, i, 2], color=col[i], lw=1.2,
                label=f"R{spec.ids[i]}")
        ax.scatter(*q[0, i], color=col[i], marker="o", s=25)
        ax.scatter(*q[-1, i], color=col[i], marker="^", s=40)
    fq = q[-1]
    for i, j in spec.edges:
        ax.plot(*zip(fq[i], fq[j], strict=True), color="k", lw=1.0)
    for i in range(n):
        for j in range(i + 1, n):
            if not spec.is_edge[i, j]:
                ax.plot(*zip(fq[i], fq[j], strict=True), color="0.6", lw=0.6, ls=":")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_zlabel("z up (m)")
    lo, hi = q.reshape(-1, 3).min(0), q.reshape(-1, 3).max(0)
    mid, half = (lo + hi) / 2, max((hi - lo).max() / 2, 0.5)
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_title((title + "\n" if title else "") + "trajectories (o start, ^ end; final formation)")
    if n <= 12:
        ax.legend(loc="upper left", fontsize=7)
    paths.append(_save(fig, out / "trajectories.png"))

    # distance errors
    fig, ax = plt.subplots(figsize=(7, 4))
    err = np.asarray(traj.distances_m) - np.asarray(spec.distances_m)[None, :]
    for e in range(err.shape[1]):
        ax.plot(t, err[:, e], lw=1.0, label=f"r{spec.edge_label(e)} - d")
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("r_ij - d_ij (m)")
    ax.set_title((title + ": " if title else "") + "distance errors")
    ax.grid(alpha=0.3)
    if err.shape[1] <= 12:
        ax.legend(fontsize=7, ncol=2)
    paths.append(_save(fig, out / "distance_errors.png"))

    # volumes
    fig, ax = plt.subplots(figsize=(7, 4))
    vol = np.asarray(traj.volumes_m3)
    vc = _colors(max(1, vol.shape[1]))
    for s in range(vol.shape[1]):
        ax.plot(t, vol[:, s], color=vc[s], lw=1.2, label=f"alpha{spec.tuple_label(s)}")
        ax.axhline(float(spec.volumes_m3[s]), color=vc[s], lw=0.8, ls="--")
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("signed volume (m^3)")
    ax.set_title((title + ": " if title else "") + "volumes (dashed: alpha*)")
    ax.grid(alpha=0.3)
    if vol.shape[1]:
        ax.legend(fontsize=7)
    paths.append(_save(fig, out / "volumes.png"))

    # smallest margin
    fig, ax = plt.subplots(figsize=(7, 3))
    ax.plot(t, np.asarray(traj.min_margin_m), color="C3", lw=1.2)
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("min r_ij - c_ij (m)")
    ax.set_title((title + ": " if title else "") + "smallest pair margin")
    ax.grid(alpha=0.3)
    paths.append(_save(fig, out / "margin.png"))
    return paths


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
