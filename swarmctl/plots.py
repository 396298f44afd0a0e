"""Figures: trajectories (and, appended by their owners, training curves and flight logs).

matplotlib is imported inside each function (it is slow to import) and only its object-oriented API is used
(``Figure`` + the Agg canvas), so plotting never touches a GUI backend or global pyplot state.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure


class FlightRecordLike(Protocol):
    """What ``plot_flightlog`` reads of a ``swarmctl.telemetry.flightlog.FlightRecord`` (this leaf module may not
    import telemetry)."""

    @property
    def header(self) -> dict[str, Any]: ...
    @property
    def t_s(self) -> np.ndarray: ...
    @property
    def pos_m(self) -> np.ndarray: ...
    @property
    def formation_error_m(self) -> np.ndarray: ...
    @property
    def min_separation_m(self) -> np.ndarray: ...
    @property
    def actions(self) -> list[str]: ...
    @property
    def summary(self) -> dict[str, Any] | None: ...
    @property
    def targets_m(self) -> np.ndarray: ...
    @property
    def starts_m(self) -> np.ndarray: ...
    @property
    def formation(self) -> np.ndarray: ...
    @property
    def formation_targets_m(self) -> list[np.ndarray]: ...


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
    earlier_targets_m: list[np.ndarray] | None = None,
) -> Path:
    """Draw each drone's path from its start to its target, with the success radius around every target.

    With ``earlier_targets_m`` (a formation sequence's formations before the last, (A, 2) each) their targets are
    drawn too, one marker per formation (``PHASE_MARKERS``), in each drone's colour.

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

    fig = Figure(figsize=(6.4, 6.4), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    _draw_trajectories(ax, pos_m, starts_m, targets_m, threshold_m, bounds_m, agent_names)
    _draw_phase_targets(ax, earlier_targets_m or [])
    ax.legend(loc="best", fontsize=8)
    if title:
        ax.set_title(title)
    out = Path(path)
    fig.savefig(out)
    return out


PHASE_MARKERS = ("+", "1", "*", "P", "D", "v", "^", "<", ">", "h")
"""Markers of a formation sequence's targets, formation 0 first (the last formation's are crosses)."""
PHASE_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:olive", "tab:cyan")
"""Background bands of a formation sequence's phases over time, formation 0 first."""


def _draw_phase_targets(ax: Axes, targets_m: list[np.ndarray], first: int = 0) -> None:
    """Each earlier formation's targets (``first``, ``first`` + 1, ...), one marker per formation, with a legend
    entry each.

    Shapes:
        targets_m[k]: (A, 2).
    """
    for k, tg in enumerate(targets_m):
        tg = np.asarray(tg, dtype=np.float64)
        marker = PHASE_MARKERS[(first + k) % len(PHASE_MARKERS)]
        for i in range(tg.shape[0]):
            ax.plot(*tg[i], marker, color=f"C{i % 10}", ms=9, mew=1.5)
        ax.plot([], [], marker, color="k", ms=9, mew=1.5, label=f"formation {first + k} targets")


def _draw_trajectories(
    ax: Axes,
    pos_m: np.ndarray,
    starts_m: np.ndarray,
    targets_m: np.ndarray,
    threshold_m: float,
    bounds_m: tuple[float, float, float, float] | None,
    agent_names: list[str] | None,
) -> None:
    """One episode's paths, starts, targets, success radii and final positions on ``ax`` (legend entries too)."""
    from matplotlib.patches import Circle, Rectangle

    pos_m = np.asarray(pos_m, dtype=np.float64)
    starts_m = np.asarray(starts_m, dtype=np.float64)
    targets_m = np.asarray(targets_m, dtype=np.float64)
    num_drones = starts_m.shape[0]
    names = agent_names or [f"uav_{i}" for i in range(num_drones)]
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


def plot_episode_panels(
    path: str | Path,
    pos_m: list[np.ndarray],
    starts_m: list[np.ndarray],
    captions: list[str],
    targets_m: np.ndarray | list[np.ndarray],
    threshold_m: float,
    title: str = "",
    *,
    bounds_m: tuple[float, float, float, float] | None = None,
    agent_names: list[str] | None = None,
) -> Path:
    """Several episodes side by side (up to two per row), each as ``plot_trajectories`` draws one, captioned.

    Args:
        path: output image file.
        pos_m: each episode's positions over time; starts_m: each episode's starts; captions: each panel's title.
        targets_m: the targets, or each episode's (a formation sequence's last formation, assigned in flight).
        threshold_m, bounds_m, agent_names: as ``plot_trajectories``.
        title: the figure's title.

    Shapes:
        pos_m[k]: (T, A, 2); starts_m[k], targets_m: (A, 2).

    Returns:
        The path written.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    n = max(1, len(pos_m))
    cols = 1 if n == 1 else 2
    rows = (n + cols - 1) // cols
    fig = Figure(figsize=(5.2 * cols, 5.2 * rows + 0.6), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    axes = [fig.add_subplot(rows, cols, k + 1) for k in range(len(pos_m))]
    per_panel = targets_m if isinstance(targets_m, list) else [targets_m] * len(pos_m)
    for ax, pos, starts, caption, tg in zip(axes, pos_m, starts_m, captions, per_panel, strict=True):
        _draw_trajectories(ax, pos, starts, tg, threshold_m, bounds_m, agent_names)
        ax.set_title(caption, fontsize=10)
    if axes:
        handles, labels = axes[0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="outside lower center", ncol=min(6, len(labels)), fontsize=8)
    if title:
        fig.suptitle(title, fontsize=11)
    out = Path(path)
    fig.savefig(out)
    return out


def plot_flightlog(path: str | Path, record: FlightRecordLike, title: str = "") -> Path:
    """Draw a flight log (``swarmctl.telemetry.flightlog.read_flightlog``): the trajectories in the mission
    frame, the formation error (RMS distance to the targets) over time, and the minimum pairwise separation
    over time against the safety minimum; steps where the safety monitor held or shielded are shaded. A formation
    sequence gets a coloured band per formation on both time panels, and each formation's targets (one marker
    each, ``PHASE_MARKERS``; the last formation's are crosses) on the trajectories.

    Shapes:
        record.pos_m: (T, A, 2); record.t_s, record.formation_error_m, record.min_separation_m: (T,).

    Returns:
        The path written.
    """
    out = Path(path)
    flightlog_figure(record, title).savefig(out)
    return out


def flightlog_figure(record: FlightRecordLike, title: str = "") -> Figure:
    """``plot_flightlog``'s figure, drawn but not saved. Each panel's title fits over its panel."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle, Patch, Rectangle

    h = record.header
    pos = np.asarray(record.pos_m, dtype=np.float64)
    starts = record.starts_m
    targets = record.targets_m
    num_drones = targets.shape[0] if targets.size else (pos.shape[1] if pos.ndim == 3 else 0)
    names = h.get("agent_names") or [f"uav_{i}" for i in range(num_drones)]
    threshold_m = float(h.get("threshold_m", 0.0) or 0.0)
    min_sep_m = h.get("min_separation_m")
    t = np.asarray(record.t_s, dtype=np.float64)

    fig = Figure(figsize=(13.0, 5.2), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 3, 1)
    fence = h.get("geofence")
    if fence:
        (x0, y0), (x1, y1) = fence
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, edgecolor="0.6", lw=1, label="geofence"))
    for i in range(num_drones):
        c = f"C{i % 10}"
        if pos.shape[0]:
            ax.plot(pos[:, i, 0], pos[:, i, 1], "-", color=c, lw=1.6, label=names[i])
            ax.plot(*pos[-1, i], "s", color=c, ms=5)
        if starts.size:
            ax.plot(*starts[i], "o", color=c, ms=8, mfc="white", mew=2)
        if targets.size:
            ax.plot(*targets[i], "x", color=c, ms=10, mew=2)
            if threshold_m > 0:
                ax.add_patch(Circle(tuple(targets[i]), threshold_m, fill=False, edgecolor=c, linestyle="--", lw=1))
    phase_targets = record.formation_targets_m
    _draw_phase_targets(ax, phase_targets[:-1])
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_title("trajectories (o start, x target, square end)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=7)

    formation = np.asarray(record.formation, dtype=np.int64)
    sequence = len(phase_targets) > 1 and formation.size == t.size and t.size > 0

    def shade(axis: Axes) -> None:
        if sequence:  # one band per formation: where each starts and ends
            edges = np.flatnonzero(np.diff(formation)) + 1
            for lo, hi in zip(np.r_[0, edges], np.r_[edges, t.size], strict=True):
                k = int(formation[lo])
                axis.axvspan(t[lo], t[min(hi, t.size - 1)], color=PHASE_COLORS[k % len(PHASE_COLORS)], alpha=0.10,
                             lw=0, label=f"formation {k}")
        for k, action in enumerate(record.actions):
            if action != "FLY" and k + 1 < len(t):
                axis.axvspan(t[k], t[k + 1], color="tab:red", alpha=0.15, lw=0)

    ax2 = fig.add_subplot(1, 3, 2)
    ax2.plot(t, record.formation_error_m, "-", color="C0", label="RMS distance to targets")
    if threshold_m > 0:
        ax2.axhline(threshold_m, color="k", linestyle="--", lw=1, label=f"success radius {threshold_m:g} m")
    shade(ax2)
    ax2.set_xlabel("vehicle time (s)")
    ax2.set_ylabel("formation error (m)")
    ax2.set_title("formation error")
    ax2.grid(True, alpha=0.3)
    ax2.legend(loc="best", fontsize=7)

    ax3 = fig.add_subplot(1, 3, 3)
    ax3.plot(t, record.min_separation_m, "-", color="C1", label="min pairwise separation")
    if min_sep_m:
        ax3.axhline(float(min_sep_m), color="tab:red", linestyle="--", lw=1, label=f"safety minimum {min_sep_m:g} m")
    shade(ax3)
    ax3.set_xlabel("vehicle time (s)")
    ax3.set_ylabel("separation (m)")
    ax3.set_title("minimum separation")  # what the red shading means is in the legend: the title has to fit
    ax3.grid(True, alpha=0.3)
    handles, _ = ax3.get_legend_handles_labels()
    if any(a != "FLY" for a in record.actions):
        handles.append(Patch(color="tab:red", alpha=0.15, label="monitor held/landed"))
    ax3.legend(handles=handles, loc="best", fontsize=7)
    summary = record.summary or {}
    fig.suptitle(title or f"{h.get('mission', '?')}: {h.get('policy', '?')} -> {summary.get('outcome', 'no summary')}")
    fig.tight_layout()
    return fig


def plot_training_curves(
    path: str | Path,
    episodes: np.ndarray,
    rewards: np.ndarray,
    success_rate: np.ndarray,
    threshold_m: float,
    title: str = "",
    *,
    warmup: np.ndarray | None = None,
    promote_success_rate: float | None = None,
    smooth: int = 20,
) -> Path:
    """One curriculum stage's training curve, like the paper's figures: episode reward and success rate.

    Args:
        path: output image file.
        episodes: episode numbers (x axis).
        rewards: episode return (averaged over the agents) per episode.
        success_rate: the stage's windowed success rate after each episode, in [0, 1].
        threshold_m: the stage's success radius (for the title/legend).
        title: figure title.
        warmup: per-episode flags of the warm-up episodes (no updates), shaded grey.
        promote_success_rate: the promotion criterion, drawn as a dashed line.
        smooth: moving-average window for the reward curve.

    Shapes:
        episodes, rewards, success_rate, warmup: (N,).

    Returns:
        The path written.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    ep = np.asarray(episodes, dtype=np.float64)
    rew = np.asarray(rewards, dtype=np.float64)
    sr = np.asarray(success_rate, dtype=np.float64)
    fig = Figure(figsize=(7.0, 5.2), dpi=100)
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    ax1.plot(ep, rew, ".", color="C0", ms=3, alpha=0.5, label="episode reward")
    if rew.size >= 2:
        k = max(1, min(smooth, rew.size))
        ma = np.convolve(rew, np.ones(k) / k, mode="valid")
        ax1.plot(ep[k - 1 :], ma, "-", color="C0", lw=1.8, label=f"mean of {k}")
    ax2.plot(ep, 100.0 * sr, "-", color="C2", lw=1.8, label="success rate (window)")
    if promote_success_rate is not None:
        ax2.axhline(100.0 * promote_success_rate, color="k", ls="--", lw=1, label="promotion")
    if warmup is not None and np.any(warmup):
        w = np.asarray(warmup, dtype=bool)
        for ax in (ax1, ax2):
            ax.axvspan(ep[w].min() - 0.5, ep[w].max() + 0.5, color="0.85", label="warm-up (no updates)")
    ax1.set_ylabel("episode reward")
    ax2.set_ylabel("success (%)")
    ax2.set_ylim(-3, 103)
    ax2.set_xlabel("episode")
    for ax in (ax1, ax2):
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    fig.suptitle(title or f"training at d_done = {threshold_m:g} m")
    out = Path(path)
    fig.savefig(out)
    return out
