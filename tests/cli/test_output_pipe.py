"""Issue #15, problem 6: output that survives a pipe. Piped (not a terminal, no $COLUMNS) nothing wraps at rich's
80 columns, each stage's progress bar prints once, whole, just before its stage line, and the flight plot's panel
titles fit over their panels."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import yaml
from typer.testing import CliRunner

from swarmctl.cli.app import app

ROOT = Path(__file__).resolve().parents[2]
TINY = yaml.safe_load((ROOT / "tests" / "learn" / "tiny_mission.yaml").read_text())
PIPED = {"COLUMNS": None}  # CliRunner's stdout is no terminal; without $COLUMNS it reads as a pipe


def test_a_console_to_a_pipe_is_wide_and_one_to_columns_obeys_them(monkeypatch) -> None:
    from swarmctl.cli.render import PIPE_WIDTH, make_console

    monkeypatch.delenv("COLUMNS", raising=False)
    assert make_console().width == PIPE_WIDTH  # pytest's captured stdout is no terminal
    monkeypatch.setenv("COLUMNS", "100")
    assert make_console().width == 100


def test_piped_training_output_is_unwrapped_and_each_bar_comes_with_its_stage(tmp_path: Path) -> None:
    mission = tmp_path / "tiny.yaml"
    mission.write_text(yaml.safe_dump(dict(TINY, name="a-mission-name-long-enough-to-push-past-eighty-columns")))
    out = tmp_path / "run"
    r = CliRunner().invoke(app, ["train", str(mission), "--out", str(out), "--eval-episodes", "2"], env=PIPED)
    assert r.exit_code == 0, r.output
    lines = r.output.splitlines()
    (start,) = [k for k, line in enumerate(lines) if line.startswith("training a-mission-name")]
    assert lines[start].endswith(f"-> {out}"), lines[start]  # one line, however long
    assert len(lines[start]) > 80
    for k in (1, 2):
        (bar,) = [i for i, line in enumerate(lines) if line.startswith(f"stage {k}/2 d_done")]
        (done,) = [i for i, line in enumerate(lines) if line.startswith(f"stage {k} (d_done")]
        assert bar + 1 == done, lines  # the bar, then its stage line: not all bars after everything
        assert re.search(r"ep +6/6 .* \d+:\d\d:\d\d$", lines[bar]), lines[bar]  # whole: the elapsed time not cut
        assert lines[done].endswith(f"stage{k}.pt"), lines[done]
    assert not any(line.endswith("…") for line in lines)
    assert "seed 1000" in r.output  # the final evaluation's table names its seed


def _flight_record(tmp_path: Path):  # noqa: ANN202
    from swarmctl.telemetry.flightlog import FlightLog, read_flightlog

    p = tmp_path / "f.jsonl"
    with FlightLog(p) as log:
        log.header(mission="m", agent_names=["uav_0", "uav_1"], starts_m=np.zeros((2, 2)),
                   targets_m=np.ones((2, 2)), threshold_m=1.0, min_separation_m=1.0)
        for k in range(6):
            log.step(t_s=0.3 * k, step=k, pos_m=np.array([[k, 0.0], [0.0, k + 2.0]]), vel_m_s=np.zeros((2, 2)),
                     cmd_m_s=np.zeros((2, 2)), verdict={"action": "FLY" if k < 3 else "HOLD", "trips": []},
                     formation_error_m=float(k), min_separation_m=2.0 + k)
        log.summary({"outcome": "formed"})
    return read_flightlog(p)


def test_every_flight_plot_panel_title_fits_over_its_panel(tmp_path: Path) -> None:
    from swarmctl.plots import flightlog_figure

    fig = flightlog_figure(_flight_record(tmp_path))
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    for ax in fig.axes:
        title, panel = ax.title.get_window_extent(renderer), ax.get_window_extent(renderer)
        assert panel.x0 <= title.x0 and title.x1 <= panel.x1, ax.get_title()
        assert 0 <= title.x0 and title.x1 <= fig.bbox.x1, ax.get_title()
    legend = fig.axes[2].get_legend()
    assert legend is not None and "monitor held/landed" in [t.get_text() for t in legend.get_texts()]


POLICY_NPZ = ROOT / "tests" / "fly" / "data" / "triangle_policy.npz"
TRIANGLE = ROOT / "missions" / "triangle.yaml"


class _Layers:
    """What ``render_plan`` reads of a swarm."""

    def layer_altitudes_m(self) -> list[float]:
        return [10.0, 12.0, 14.0]


def test_a_policy_is_named_once_in_the_plan_and_the_sim_table(tmp_path: Path) -> None:
    """`fly`'s plan read "policy policy tests/fly/data/triangle_policy.npz", and so did `sim`'s table title."""
    from rich.console import Console

    from swarmctl.cli.fly_cmd import render_plan
    from swarmctl.fly.runtime import FlyOptions
    from swarmctl.mission import load_mission
    from swarmctl.pipeline.policy import resolve_policy

    m = load_mission(TRIANGLE).model_copy(update={"observation_last_command": False})  # the fixture's layout
    console = Console(record=True, width=300)
    render_plan(m, _Layers(), resolve_policy(POLICY_NPZ, m).label, FlyOptions(), console)  # type: ignore[arg-type]
    plan = console.export_text()
    assert f"plan: 3 drones flying policy {POLICY_NPZ}," in plan and "policy policy" not in plan
    paper = tmp_path / "triangle.yaml"  # the fixture policy's layout: the triangle without the last commands
    paper.write_text(Path(TRIANGLE).read_text().replace("observation_last_command: true",
                                                       "observation_last_command: false"))
    r = CliRunner().invoke(app, ["sim", str(paper), "--policy", str(POLICY_NPZ)], env=PIPED)
    assert r.exit_code == 0, r.output
    assert f"triangle: policy {POLICY_NPZ}, 3 drones" in r.output and "policy policy" not in r.output
