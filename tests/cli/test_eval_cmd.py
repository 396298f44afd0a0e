"""``swarmctl eval`` and ``swarmctl export``: a bad policy file is refused at load (exit 2, the file and the key
named, no traceback), and export never writes one."""

from __future__ import annotations

from pathlib import Path

import torch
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
