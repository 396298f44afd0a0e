"""Figures: trajectories (and, appended by their owners, training curves and flight logs).

matplotlib is imported inside each function (it is slow to import) and only its object-oriented API is used
(``Figure`` + the Agg canvas), so plotting never touches a GUI backend or global pyplot state.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_trajectories(
    path: str | Path,
    pos_m: np.ndarray,
    starts_m: np.ndarray,
    targets_m: np.ndarray,
    threshold_m: float,
    title: str = "",
    *,
    bounds_m: tuple[float, float, float, float] | None = None,
    agent_names: list[str] | None = None,
) -> Path:
    """Draw each drone's path from its start to its target, with the success radius around every target.

    Args:
        path: output image file (the format follows the suffix, e.g. ``.png``, ``.svg``).
        pos_m: positions over time in the mission frame (x east, y north), metres.
        starts_m: start positions (drawn as circles).
        targets_m: target positions (drawn as crosses, with a dashed circle of radius ``threshold_m``).
        threshold_m: the success radius, metres.
        title: figure title.
        bounds_m: optional arena ``(x_min, x_max, y_min, y_max)``, drawn as a grey rectangle.
        agent_names: legend labels; defaults to ``uav_0 .. uav_{A-1}``.

    Shapes:
        pos_m: (T, A, 2); starts_m, targets_m: (A, 2).

    Returns:
        The path written.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle, Rectangle

    pos_m = np.asarray(pos_m, dtype=np.float64)
    starts_m = np.asarray(starts_m, dtype=np.float64)
    targets_m = np.asarray(targets_m, dtype=np.float64)
    num_drones = starts_m.shape[0]
    names = agent_names or [f"uav_{i}" for i in range(num_drones)]

    fig = Figure(figsize=(6.4, 6.4), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    colors = [f"C{i % 10}" for i in range(num_drones)]
    if bounds_m is not None:
        x0, x1, y0, y1 = bounds_m
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, edgecolor="0.6", linestyle="-", lw=1))
    for i in range(num_drones):
        c = colors[i]
        ax.plot(pos_m[:, i, 0], pos_m[:, i, 1], "-", color=c, lw=1.6, label=names[i])
        ax.plot(pos_m[:, i, 0], pos_m[:, i, 1], ".", color=c, ms=3)
        ax.plot(*starts_m[i], "o", color=c, ms=8, mfc="white", mew=2)
        ax.plot(*targets_m[i], "x", color=c, ms=10, mew=2)
        ax.add_patch(Circle(tuple(targets_m[i]), threshold_m, fill=False, edgecolor=c, linestyle="--", lw=1))
        ax.plot(*pos_m[-1, i], "s", color=c, ms=5)
    ax.plot([], [], "o", color="k", mfc="white", mew=2, label="start")
    ax.plot([], [], "x", color="k", mew=2, label="target")
    ax.plot([], [], "s", color="k", label="final position")
    ax.plot([], [], "--", color="k", lw=1, label=f"success radius {threshold_m:g} m")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    if title:
        ax.set_title(title)
    out = Path(path)
    fig.savefig(out)
    return out
