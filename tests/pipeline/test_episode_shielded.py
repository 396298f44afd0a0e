"""``swarmctl sim`` (``run_episode``) flies the training world: with ``training.shielded``, through the shields."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from swarmctl.mission import load_mission
from swarmctl.pipeline.episode import run_episode
from swarmctl.pipeline.policy import resolve_policy

ROOT = Path(__file__).resolve().parents[2]


def _variant(**training):
    m = load_mission(ROOT / "missions" / "triangle.yaml")
    return m.model_copy(update={"training": m.training.model_copy(update=training)})


def test_a_shielded_mission_with_a_shield_penalty_simulates_through_the_shields():
    # A shield penalty needs a world that reports its shields: the bare surrogate would refuse the mission.
    m = _variant(shielded=True)
    m = m.model_copy(update={"reward": m.reward.model_copy(update={"c_shield": 1.0})})
    rec = run_episode(m, resolve_policy("greedy", m), seed=0, starts="fixed", threshold_m=None)
    plain = _variant(shielded=False)  # (the shipped triangle trains shielded since 2026-12-25)
    ref = run_episode(plain, resolve_policy("greedy", plain), seed=0, starts="fixed", threshold_m=None)
    assert rec.success and ref.success
    # The paper triangle's greedy flight is shielded (eval counts ~11 interventions an episode): the paths differ.
    n = min(len(rec.pos_m), len(ref.pos_m))
    assert not np.allclose(rec.pos_m[:n], ref.pos_m[:n])
