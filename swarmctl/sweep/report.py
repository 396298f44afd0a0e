"""A sweep's results for a person: mean ± std over seeds per parameter combination, and metric-vs-parameter
PNGs (``swarmctl sweep-report SWEEP_DIR``).

Reads ``SWEEP_DIR/results.jsonl`` (the last ``ok`` line of each trial of ``trials.json``, the sweep file as last
run; failed lines are counted, not averaged)
and ``SWEEP_DIR/sweep.yaml`` for the metrics to show. Prints nothing: the CLI renders ``SweepReport``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swarmctl.errors import MissionError
from swarmctl.sweep.run import RESULTS, TRIALS, read_results
from swarmctl.sweep.spec import is_metric

DEFAULT_METRICS = ("success_rate", "time_to_formation_s", "final_rms_error_m")


@dataclass(frozen=True)
class Stat:
    """Mean and sample std (ddof 1; 0 for one value) of a metric over a group's seeds; n counts the values."""

    mean: float | None
    std: float | None
    n: int

    def text(self, digits: int = 3) -> str:
        if self.mean is None:
            return "-"
        return f"{self.mean:.{digits}g} ± {self.std or 0.0:.{digits}g}"


def stat(values: list[float | None]) -> Stat:
    xs = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    if not xs:
        return Stat(None, None, 0)
    mean = sum(xs) / len(xs)
    std = math.sqrt(sum((x - mean) ** 2 for x in xs) / (len(xs) - 1)) if len(xs) > 1 else 0.0
    return Stat(mean, std, len(xs))


@dataclass
class Group:
    """The trials that share every parameter but the seed."""

    params: dict[str, Any]
    seeds: list[int] = field(default_factory=list)
    stats: dict[str, Stat] = field(default_factory=dict)
    wall_s: Stat = Stat(None, None, 0)


@dataclass
class SweepReport:
    """Groups in first-seen order, the metrics shown, the parameter names, and the trial counts."""

    sweep_dir: Path
    metrics: tuple[str, ...]
    params: tuple[str, ...]
    groups: list[Group]
    trials_ok: int
    trials_failed: int
    nodes: int


def _metrics_of(sweep_dir: Path) -> tuple[str, ...]:
    path = sweep_dir / "sweep.yaml"
    if path.exists():
        from swarmctl.mission.load import parse_mission_yaml

        data = parse_mission_yaml(path.read_text(), str(path))
        if isinstance(data, dict) and isinstance(data.get("metrics"), list):
            return tuple(m for m in data["metrics"] if isinstance(m, str) and is_metric(m)) or DEFAULT_METRICS
    return DEFAULT_METRICS


def build_report(sweep_dir: Path, metrics: tuple[str, ...] | None = None) -> SweepReport:
    """Group ``sweep_dir``'s results by their parameters (all but the seed) and average over the seeds.

    Raises:
        MissionError: no results.jsonl there, or no finished trial in it.
    """
    path = sweep_dir / RESULTS
    if not path.exists():
        raise MissionError(f"{sweep_dir}: no {RESULTS} (is it a sweep directory?)",
                           hint="run `swarmctl sweep SWEEP.yaml` first; it writes runs/NAME/results.jsonl")
    records = read_results(path)
    current = sweep_dir / TRIALS
    if current.exists():  # only the trials of the sweep file as last run (an edited file gives new ids)
        ids = {t["trial"] for t in json.loads(current.read_text())}
        records = [r for r in records if r["trial"] in ids]
    ok: dict[str, dict[str, Any]] = {}
    failed = set()
    for r in records:
        if r.get("status") == "ok":
            ok[r["trial"]] = r
        else:
            failed.add(r["trial"])
    failed -= set(ok)
    if not ok:
        raise MissionError(f"{path}: no finished trial yet ({len(failed)} failed)",
                           hint="see the errors in results.jsonl, fix them, and rerun the sweep")
    shown = metrics or _metrics_of(sweep_dir)
    groups: dict[str, Group] = {}
    members: dict[str, list[dict[str, Any]]] = {}
    names: list[str] = []
    for r in ok.values():
        key = json.dumps(r["params"], sort_keys=True, default=str)
        if key not in groups:
            groups[key] = Group(dict(r["params"]))
            members[key] = []
            names.extend(k for k in r["params"] if k not in names)
        groups[key].seeds.append(int(r["seed"]))
        members[key].append(r)
    for key, g in groups.items():
        rs = members[key]
        g.seeds.sort()
        g.stats = {m: stat([r["metrics"].get(m) for r in rs]) for m in shown}
        g.wall_s = stat([r.get("wall_s") for r in rs])
    nodes = {json.dumps(r.get("node"), sort_keys=True) for r in ok.values()}
    return SweepReport(sweep_dir, tuple(shown), tuple(names), list(groups.values()), len(ok), len(failed), len(nodes))


def value_label(value: Any) -> str:
    """A parameter value as a short label (a list such as a target set: its JSON, cut to 30 characters)."""
    if isinstance(value, float):
        return f"{value:g}"
    text = json.dumps(value) if isinstance(value, list | dict) else str(value)
    return text if len(text) <= 30 else text[:27] + "..."


def plot_report(report: SweepReport, out_dir: Path) -> list[Path]:
    """One PNG per (metric, parameter): the metric's mean ± std over seeds against the parameter's values, one
    line per combination of the other parameters (groups without the parameter, such as a variant that does not set
it, are left out of its plots). Non-numeric values (target sets) sit at 0, 1, 2... with their
    labels. Returns the files written (none for a sweep without parameters)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for param in report.params:
        values: list[Any] = []
        for g in report.groups:
            if param not in g.params:
                continue  # a variant that does not set it
            v = g.params[param]
            if v not in values:
                values.append(v)
        numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in values)
        order = sorted(values) if numeric else values
        xpos = {json.dumps(v, default=str): (float(v) if numeric else float(i)) for i, v in enumerate(order)}
        for metric in report.metrics:
            lines: dict[str, list[tuple[float, Stat]]] = {}
            for g in report.groups:
                if param not in g.params:
                    continue
                others = ", ".join(f"{k}={value_label(v)}" for k, v in g.params.items() if k != param)
                s = g.stats.get(metric)
                if s is None or s.mean is None:
                    continue
                lines.setdefault(others, []).append((xpos[json.dumps(g.params.get(param), default=str)], s))
            if not lines:
                continue
            fig, ax = plt.subplots(figsize=(6, 4))
            for label, pts in lines.items():
                pts.sort(key=lambda p: p[0])
                ax.errorbar([p[0] for p in pts], [p[1].mean or 0.0 for p in pts], yerr=[p[1].std or 0.0 for p in pts],
                            marker="o", capsize=3, label=label or None)
            if not numeric:
                ax.set_xticks([xpos[json.dumps(v, default=str)] for v in order])
                ax.set_xticklabels([value_label(v) for v in order], rotation=20, fontsize=7)
            ax.set_xlabel(param)
            ax.set_ylabel(f"{metric} (mean ± std over seeds)")
            ax.set_title(f"{report.sweep_dir.name}: {metric} vs {param}")
            if any(lines):
                ax.legend(fontsize=7)
            ax.grid(alpha=0.3)
            fig.tight_layout()
            path = out_dir / f"{metric}_vs_{param.replace('.', '_')}.png"
            fig.savefig(path, dpi=100)
            plt.close(fig)
            written.append(path)
    return written
