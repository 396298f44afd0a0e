"""The success rule is one rule: training (``FormationEnv``'s ``info["success"]``) and eval / fly / sim
(``FormationSequence.update``'s ``reached``) count the same streak, with the same counter
(``swarmctl.mission.streak.SuccessStreak``), and agree step for step on random trajectories."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmctl.envs import FormationEnv
from swarmctl.mission import mission_from_dict
from swarmctl.mission.sequence import FormationSequence
from swarmctl.mission.streak import SuccessStreak


def _mission(hold_steps: int, threshold_m: float):
    return mission_from_dict({
        "name": "streak",
        "drones": [{"start_m": [0.0, 0.0]}, {"start_m": [0.0, -3.0]}, {"start_m": [0.0, 3.0]}],
        "formation": {"targets_m": [[0.0, -2.0], [-1.5, 1.0], [1.5, 1.0]]},
        "curriculum": {"stages": [{"threshold_m": threshold_m}]},
        "training": {"success_hold_s": 0.3 * hold_steps - 0.05, "max_steps_per_episode": 40, "starts": "jitter"},
    })


@settings(max_examples=60, deadline=None)
@given(hold_steps=st.integers(1, 6), threshold_m=st.floats(0.3, 2.5), num_envs=st.integers(1, 4),
       seed=st.integers(0, 2**31 - 1), gain=st.floats(0.0, 1.5), noise=st.floats(0.0, 1.0))
def test_the_env_and_the_sequence_reach_the_formation_at_the_same_steps(hold_steps, threshold_m, num_envs, seed,
                                                                        gain, noise):
    """Drones steered toward their targets with random noise (so they come in, leave and come back): every step,
    the env's success is exactly the sequence's reached, over episodes that end by success, crash or time."""
    _compare(hold_steps, threshold_m, num_envs, seed, gain, noise)


def test_the_comparison_sees_successes_after_a_streak():
    """The comparison above is not vacuous: steered in with a little noise, episodes do succeed, after the streak
    (never before ``hold_steps`` steps inside)."""
    assert _compare(3, 1.0, 4, 0, 0.8, 0.1) >= 4
    assert _compare(1, 1.0, 2, 1, 0.8, 0.1) >= 2


def _compare(hold_steps: int, threshold_m: float, num_envs: int, seed: int, gain: float, noise: float) -> int:
    """Step the env and a sequence side by side; assert they agree every step; return the successes seen."""
    m = _mission(hold_steps, threshold_m)
    assert m.formation_hold_steps == hold_steps
    env = FormationEnv(m, num_envs=num_envs, seed=seed)
    seq = FormationSequence.for_mission(m, num_envs, env.threshold_m)
    rng = np.random.default_rng(seed)
    _, info = env.reset(seed=seed)
    pos, successes = info["pos_m"], 0
    for step in range(120):
        act = -gain * (pos - env.targets_m) + rng.normal(0.0, noise, pos.shape)
        _, _, _, _, info = env.step(act)
        reached = seq.update(info["pos_m"], 0.3 * step).reached
        np.testing.assert_array_equal(info["success"], reached, err_msg=f"step {step}")
        successes += int(reached.sum())
        seq.reset(info["ended"])  # the env auto-resets the envs whose episode ended
        pos = env.world.pos_m
    return successes


@settings(max_examples=200, deadline=None)
@given(hold_steps=st.integers(1, 5), inside=st.lists(st.lists(st.booleans(), min_size=3, max_size=3), max_size=40),
       resets=st.lists(st.booleans(), min_size=40, max_size=40))
def test_the_streak_is_the_run_of_steps_inside(hold_steps, inside, resets):
    """``SuccessStreak``: reached exactly when the last ``hold_steps`` updates (since the last reset) were inside."""
    s = SuccessStreak(3, hold_steps)
    history: list[list[bool]] = [[], [], []]
    for t, row in enumerate(inside):
        if resets[t]:
            s.reset(np.array([True, False, True]))
            history[0], history[2] = [], []
        got = s.update(np.array(row))
        for e in range(3):
            history[e].append(row[e])
            run = next((i for i, x in enumerate(reversed(history[e])) if not x), len(history[e]))
            assert s.count[e] == run
            assert got[e] == (run >= hold_steps)
