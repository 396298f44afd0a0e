"""``swarmctl eval`` and ``swarmctl export``: a bad policy file is refused at load (exit 2, the file and the key
named, no traceback), and export never writes one; the eval's GO/NO-GO verdict and its exit status, the safety
monitor in the loop, and ``--compare`` (issue #15, problem 1)."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from swarmctl_testing.head_on import straight_line_npz, write_diamond_swap
from swarmctl_testing.policy_files import all_nan_checkpoint, all_nan_npz, wrong_inner_shape_npz
from typer.testing import CliRunner

from swarmctl.cli.app import app
from swarmctl.mission import load_mission

REPO = Path(__file__).resolve().parents[2]
TRIANGLE = REPO / "missions" / "triangle.yaml"
runner = CliRunner()


def _eval(spec: Path, tmp_path: Path):
    return runner.invoke(app, ["eval", str(TRIANGLE), "--policy", str(spec), "--episodes", "1",
                               "--plot", str(tmp_path / "eval.png")])


def test_eval_refuses_a_wrong_inner_shape_npz_exit_2_naming_the_key(tmp_path):
    res = _eval(wrong_inner_shape_npz(tmp_path / "inner.npz"), tmp_path)
    assert res.exit_code == 2, res.output
    assert "inner.npz: 'w1' has shape (3, 48, 32), so it takes 48 inputs, but 'w0' gives 64" in res.output
    assert "Traceback" not in res.output and not (tmp_path / "eval.png").exists()


def test_eval_refuses_all_nan_policies_exit_2_instead_of_printing_nan(tmp_path):
    nan_pt = all_nan_checkpoint(load_mission(TRIANGLE), tmp_path / "nan.pt")
    res = _eval(nan_pt, tmp_path)
    assert res.exit_code == 2, res.output
    assert "nan.pt: 'learner.actor_params' holds" in res.output
    res = _eval(all_nan_npz(tmp_path / "nan.npz"), tmp_path)
    assert res.exit_code == 2, res.output
    assert "nan.npz: 'w0' holds" in res.output
    assert not (tmp_path / "eval.png").exists()


def test_export_refuses_an_all_nan_checkpoint_and_writes_nothing(tmp_path):
    nan_pt = all_nan_checkpoint(load_mission(TRIANGLE), tmp_path / "nan.pt")
    out = tmp_path / "policy.npz"
    res = runner.invoke(app, ["export", "--checkpoint", str(nan_pt), "--out", str(out)])
    assert res.exit_code == 2, res.output
    assert "nan.pt: 'learner.actor_params' holds" in res.output and "Traceback" not in res.output
    assert not out.exists()


def test_a_legacy_pickle_checkpoint_gets_no_weights_only_hint(tmp_path):
    legacy = tmp_path / "legacy.pt"
    torch.save(torch.nn.Linear(12, 2), legacy, _use_new_zipfile_serialization=False)
    for argv in (["eval", str(TRIANGLE), "--checkpoint", str(legacy), "--episodes", "1"],
                 ["export", "--checkpoint", str(legacy), "--out", str(tmp_path / "p.npz")]):
        res = runner.invoke(app, argv)
        assert res.exit_code == 2, res.output
        assert "legacy.pt holds pickled Python objects" in res.output, res.output
        assert "weights_only" not in res.output and "Traceback" not in res.output


def _flat(output: str) -> str:
    """The output with rich's line wraps and the table's cell borders undone (words separated by one space)."""
    return " ".join(output.replace("│", " ").split())


def test_problem_1_a_deadlocking_policy_is_no_go_exit_1_with_the_reason(tmp_path):
    """Issue #15, problem 1: a policy that flies straight at its target deadlocks head-on under the flight's
    shield. Before the verdict, eval printed the table and exited 0; now the table says the safety monitor flew
    in the loop and ends NO-GO with the deadlock named, exit 1, and eval.json carries the same."""
    mission = write_diamond_swap(tmp_path)
    npz = straight_line_npz(tmp_path / "straight.npz")
    js = tmp_path / "eval.json"
    res = runner.invoke(app, ["eval", str(mission), "--policy", str(npz), "--episodes", "6", "--json", str(js),
                              "--plot", str(tmp_path / "eval.png")])
    out = _flat(res.output)
    assert res.exit_code == 1, res.output
    assert "safety monitor in the loop on (clamp + shields, as fly)" in out, out
    assert "verdict: NO-GO" in out and "Traceback" not in out
    assert "deadlocks: in 6 of 6 episodes the separation shield held uav_0 and uav_1 for" in out, out
    assert "a deadlock, not a slow policy" in out
    assert f"swarmctl eval {mission} --policy {npz} --compare greedy" in out  # the command to run next
    d = json.loads(js.read_text())
    assert d["verdict"] == "NO-GO" and d["safety_monitor"] is True and d["deadlocks"] == 6
    assert any(r.startswith("deadlocks:") for r in d["verdict_reasons"]), d["verdict_reasons"]
    assert d["min_separation_m"] >= 1.0 - 1e-6  # the shield kept them apart: a freeze, not a crash
    assert (tmp_path / "eval.png").is_file()


def test_without_the_safety_monitor_the_same_policy_succeeds_with_collisions_and_is_no_go(tmp_path):
    """--no-safety scores the raw policy: every episode reaches the formation by flying the pair through each
    other, the '99.5 % success with collisions' of problem 1. Success alone is no GO."""
    mission = write_diamond_swap(tmp_path)
    npz = straight_line_npz(tmp_path / "straight.npz")
    js = tmp_path / "eval.json"
    res = runner.invoke(app, ["eval", str(mission), "--policy", str(npz), "--episodes", "6", "--no-safety",
                              "--json", str(js), "--plot", str(tmp_path / "eval.png")])
    out = _flat(res.output)
    assert res.exit_code == 1, res.output
    d = json.loads(js.read_text())
    assert d["success_rate"] == 1.0 and d["collisions"] > 0 and d["verdict"] == "NO-GO"
    assert d["safety_monitor"] is False and d["deadlocks"] is None
    assert "safety monitor in the loop off (raw policy; fly flies with it)" in out, out
    assert f"collisions: {d['collisions']} of 6 episodes had a pair within reward.s2_m = 0.5 m" in out, out
    assert f"swarmctl eval {mission} --policy {npz} --safety" in out


def test_a_sound_policy_is_go_exit_0(tmp_path):
    js = tmp_path / "eval.json"
    res = runner.invoke(app, ["eval", str(TRIANGLE), "--policy", "greedy", "--episodes", "5", "--json", str(js),
                              "--plot", str(tmp_path / "eval.png")])
    assert res.exit_code == 0, res.output
    out = _flat(res.output)
    assert "verdict: GO" in out and "NO-GO" not in out
    d = json.loads(js.read_text())
    assert d["verdict"] == "GO" and d["verdict_reasons"] == [] and d["success_bar"] == 0.9
    assert d["collisions"] == 0 and d["near_misses"] == 0 and d["deadlocks"] == 0


def test_success_below_the_missions_bar_is_no_go(tmp_path):
    js = tmp_path / "eval.json"
    res = runner.invoke(app, ["eval", str(TRIANGLE), "--policy", "zero", "--episodes", "2", "--json", str(js),
                              "--plot", str(tmp_path / "eval.png")])
    assert res.exit_code == 1, res.output
    reason = ("success: 0 of 2 episodes reached the formation (0.0 %), below the mission's bar of 90 % "
              "(curriculum.stages[-1].promote_success_rate)")
    assert reason in _flat(res.output), res.output
    assert json.loads(js.read_text())["verdict_reasons"] == [reason]


def test_compare_greedy_prints_both_from_the_same_starts(tmp_path):
    mission = write_diamond_swap(tmp_path)
    npz = straight_line_npz(tmp_path / "straight.npz")
    js = tmp_path / "eval.json"
    res = runner.invoke(app, ["eval", str(mission), "--policy", str(npz), "--compare", "greedy", "--episodes", "4",
                              "--starts", "jitter", "--seed", "0", "--json", str(js), "--plot",
                              str(tmp_path / "eval.png")])
    assert res.exit_code == 1, res.output  # the first policy's verdict
    out = _flat(res.output)
    assert "4 episodes from the same jitter starts (seed 0)" in out, out
    assert f"policy {npz}" in out and "greedy" in out
    assert "verdict for greedy:" in out and f"verdict for policy {npz}: NO-GO" in out
    d = json.loads(js.read_text())
    other = d["compare"]
    assert other["policy"] == "greedy" and other["seed"] == d["seed"] and other["starts"] == d["starts"]
    assert other["verdict"] in ("GO", "NO-GO") and other["episodes"] == 4
    # Same starts: the two columns differ only by the policy (greedy steers around the head-on pair).
    assert other["deadlocks"] < d["deadlocks"] == 4


def test_no_safety_and_compare_are_refused_on_a_live_swarm(tmp_path):
    for extra in (["--no-safety"], ["--compare", "greedy"]):
        res = runner.invoke(app, ["eval", str(TRIANGLE), "--policy", "greedy", "--backend", "sitl",
                                  "--run-dir", str(tmp_path / "none"), *extra])
        assert res.exit_code == 2, res.output
        assert "surrogate only" in _flat(res.output) and "Traceback" not in res.output


def test_eval_compares_orca_with_greedy_from_the_same_starts(tmp_path):
    out = tmp_path / "m.json"
    swap4 = Path(__file__).resolve().parents[2] / "missions" / "hard" / "swap4.yaml"
    result = runner.invoke(app, ["eval", str(swap4), "--policy", "orca",
                                 "--compare", "greedy", "--episodes", "3", "--no-safety", "--json", str(out),
                                 "--plot", str(tmp_path / "p.png")], env={"COLUMNS": "200"})
    assert result.exit_code in (0, 1), result.output  # 1: a NO-GO verdict for orca
    assert "orca" in result.output and "greedy" in result.output and "verdict for greedy" in result.output
    d = json.loads(out.read_text())
    assert d["policy"] == "orca" and d["compare"]["policy"] == "greedy" and d["compare"]["seed"] == d["seed"]
