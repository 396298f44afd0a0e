"""Formation sequences in ``sim`` (``run_episode``) and ``eval`` (the one rollout loop and its metrics): the whole
sequence is flown, and success is the last formation's."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from swarmctl.mission import load_mission
from swarmctl.pipeline.episode import run_episode
from swarmctl.pipeline.evaluate import EvalOptions, evaluate_surrogate
from swarmctl.pipeline.policy import ResolvedPolicy, greedy_controller, resolve_policy

ROOT = Path(__file__).resolve().parents[2]
SEQ = load_mission(ROOT / "missions" / "sequence3.yaml")


def test_sim_flies_the_whole_sequence_and_holds_each_formation():
    rec = run_episode(SEQ, resolve_policy("greedy", SEQ), seed=3, starts="jitter", threshold_m=None)
    assert rec.success and rec.outcome == "success"
    assert len(rec.phase_changes_s) == 2 and len(rec.phase_targets_m) == 3
    assert rec.phase is not None and np.all(np.diff(rec.phase) >= 0) and rec.phase[-1] == 2
    period = rec.control_period_s
    for k, t_change in enumerate(rec.phase_changes_s):
        # the formation was reached, then held for its hold_s, before the change
        steps = np.flatnonzero(rec.phase == k)
        d = np.linalg.norm(rec.pos_m[steps] - rec.phase_targets_m[k], axis=-1).max(axis=-1)
        first_in = steps[np.argmax(d < rec.threshold_m)]
        assert (d < rec.threshold_m).any()
        assert t_change - first_in * period >= SEQ.phase_hold_s[k] + SEQ.training.success_hold_s - period - 1e-6
    np.testing.assert_allclose(rec.final_dist_m, np.linalg.norm(rec.pos_m[-1] - rec.phase_targets_m[-1], axis=-1))


def test_eval_scores_the_last_formation_of_the_sequence():
    opts = EvalOptions(episodes=4, starts="jitter", seed=5)
    ev = evaluate_surrogate(SEQ, resolve_policy("greedy", SEQ), opts)
    rep = ev.report.summary()
    assert rep["success_rate"] == 1.0 and rep["collisions"] == 0
    ph = ev.rollouts.phases
    assert ph is not None and (ph.phase[:, -1] == 2).all() and (np.diff(ph.phase, axis=1) >= 0).all()
    # the time to formation is the last formation's: after both changes
    assert rep["time_to_formation_s"] > 2 * SEQ.phase_hold_s[0]


def test_a_policy_that_stops_after_the_first_formation_is_no_success():
    """Greedy toward the first formation's targets only (it ignores the new ones): every episode reaches the
    first formation and none the sequence's last."""
    greedy = greedy_controller(SEQ)
    first = np.asarray(SEQ.targets_m)

    def first_only(obs, pos, vel, targets):  # noqa: ARG001
        return greedy(obs, pos, vel, np.broadcast_to(first, pos.shape))

    ev = evaluate_surrogate(SEQ, ResolvedPolicy("zero", "first-only", first_only, SEQ),
                            EvalOptions(episodes=3, starts="jitter", seed=5))
    assert ev.report.summary()["success_rate"] == 0.0
    assert ev.rollouts.phases is not None and (ev.rollouts.phases.phase[:, -1] == 1).all()
