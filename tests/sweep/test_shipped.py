"""Every shipped sweep file loads (each trial's mission validated), and the paper's sweeps train exactly the
missions `benchmarks/reproduce.py` trains (same fingerprint), so their results are comparable."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from swarmctl.sweep.spec import load_sweep

ROOT = Path(__file__).resolve().parents[2]
SWEEPS = sorted((ROOT / "sweeps").glob("*.yaml"))


def _reproduce():
    spec = importlib.util.spec_from_file_location("reproduce", ROOT / "benchmarks" / "reproduce.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("path", SWEEPS, ids=[p.stem for p in SWEEPS])
def test_shipped_sweep_loads(path):
    s = load_sweep(path)
    assert s.trials and s.name == path.stem


def test_the_paper_sweeps_train_the_missions_reproduce_py_trains():
    rep = _reproduce()
    base = rep._mission().training
    expected = {
        "paper_curriculum": {"curriculum": None, "direct": None},
        "paper_robustness": {
            **{f"gamma={g}": {"training": {"gamma": g}} for g in (0.8, 0.9, 0.95)},
            "lr x0.5": {"training": {"lr_actor": base.lr_actor / 2, "lr_critic": base.lr_critic / 2}},
            "lr x2": {"training": {"lr_actor": base.lr_actor * 2, "lr_critic": base.lr_critic * 2}},
        },
        "paper_generalization": {f"targets #{k + 1}": {"formation": {"targets_m": rep.random_targets(k),
                                                                     "assignment": "fixed"}} for k in range(4)},
    }
    for name, variants in expected.items():
        s = load_sweep(ROOT / "sweeps" / f"{name}.yaml")
        assert {t.params["variant"] for t in s.trials} == set(variants)
        assert sorted({t.seed for t in s.trials}) == [0, 1, 2]
        for t in s.trials:
            overrides = dict(variants[t.params["variant"]] or {})
            overrides["training"] = {**overrides.get("training", {}), "seed": t.seed}
            assert t.mission.fingerprint() == rep._mission(overrides).fingerprint(), (name, t.params)
            assert t.train_options["eval_seed"] == rep.EVAL_SEED
            assert t.train_options["eval_episodes"] == rep.EVAL_EPISODES
        direct = [t for t in s.trials if t.params["variant"] == "direct"]
        assert all(not t.train_options["curriculum"] and t.train_options["episodes"] == 1500 for t in direct)


def test_docs_sweeps_md_names_every_field_of_a_sweep_file():
    from swarmctl.sweep.spec import EvalSpec, SweepFile, TrainSpec

    doc = (ROOT / "docs" / "sweeps.md").read_text()
    missing = [f for f in SweepFile.model_fields if f"`{f}" not in doc]
    missing += [f"train.{f}" for f in TrainSpec.model_fields if f"`train.{f}`" not in doc]
    missing += [f"eval.{f}" for f in EvalSpec.model_fields if f"`eval.{f}`" not in doc]
    assert not missing, f"docs/sweeps.md does not describe: {missing}"
