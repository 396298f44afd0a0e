"""``swarmctl sim``: outcome table, plot, and user errors (exit 2, no traceback)."""

from __future__ import annotations

from pathlib import Path

from typer.testing import CliRunner

from swarmctl.cli.app import app

ROOT = Path(__file__).resolve().parents[2]
TRIANGLE = str(ROOT / "missions" / "triangle.yaml")
runner = CliRunner()


def test_greedy_on_the_triangle_succeeds_and_plots(tmp_path):
    plot = tmp_path / "traj.png"
    result = runner.invoke(app, ["sim", TRIANGLE, "--policy", "greedy", "--plot", str(plot)])
    assert result.exit_code == 0, result.output
    assert "success" in result.output and "time to formation" in result.output
    assert "min separation" in result.output
    for i in range(3):
        assert f"uav_{i}" in result.output
    assert result.output.count("yes") == 3  # every drone within the radius
    assert plot.stat().st_size > 10_000
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_orca_swaps_the_hard_four_drone_mission():
    result = runner.invoke(app, ["sim", str(ROOT / "missions" / "hard" / "swap4.yaml"), "--policy", "orca"])
    assert result.exit_code == 0, result.output
    assert "hard-swap4: orca, 4 drones" in result.output and "success" in result.output


def test_zero_policy_hits_the_time_limit():
    result = runner.invoke(app, ["sim", TRIANGLE, "--policy", "zero", "--starts", "random", "--seed", "3"])
    assert result.exit_code == 0, result.output
    assert "time limit" in result.output and "not reached" in result.output


def test_threshold_and_starts_options():
    result = runner.invoke(app, ["sim", TRIANGLE, "--threshold-m", "3", "--starts", "jitter", "--seed", "1"])
    assert result.exit_code == 0, result.output
    assert "3 m" in result.output and "success" in result.output


def test_bad_mission_file_exits_2_without_traceback(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\ndrones: [{start_m: [0, 0]}]\nformation: {targets_m: [[0, 0]]}\nrewardz: 1\n")
    result = runner.invoke(app, ["sim", str(bad)])
    assert result.exit_code == 2
    assert "rewardz" in result.output and "Traceback" not in result.output


def test_missing_mission_file_exits_2(tmp_path):
    result = runner.invoke(app, ["sim", str(tmp_path / "nope.yaml")])
    assert result.exit_code == 2
    assert "no such mission file" in result.output


def test_bad_threshold_and_plot_folder_exit_2(tmp_path):
    result = runner.invoke(app, ["sim", TRIANGLE, "--threshold-m", "0"])
    assert result.exit_code == 2 and "--threshold-m must be > 0" in result.output
    result = runner.invoke(app, ["sim", TRIANGLE, "--plot", str(tmp_path / "no" / "such" / "t.png")])
    assert result.exit_code == 2 and "does not exist" in result.output


def test_unknown_policy_is_a_usage_error():
    result = runner.invoke(app, ["sim", TRIANGLE, "--policy", "maddpg"])
    assert result.exit_code == 2 and "policy maddpg does not exist" in result.output
    assert "run directory" in result.output and "Traceback" not in result.output
