"""The evaluation core: the sim-gap numbers, and one rollout loop and one metric code on every world."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from swarmctl.mission import load_mission
from swarmctl.pipeline.evaluate import sim_gap

REPO = Path(__file__).resolve().parents[2]


def test_sim_gap_rms_success_and_time_to_formation():
    m = load_mission(REPO / "missions" / "triangle.yaml")
    t = 11
    starts = np.asarray(m.starts_m)
    targets = np.asarray(m.targets_m)
    frac = np.linspace(0.0, 1.0, t)[:, None, None]
    sur = (starts + frac * (targets - starts))[None]  # straight to the targets: formed at the last step
    live = sur.copy()
    live[0, :, 1, 0] += 0.5  # uav_1 flies 0.5 m east of the surrogate path all along
    g = sim_gap(m, sur, live)
    np.testing.assert_allclose(g.traj_rms_m, [[0.0, 0.5, 0.0]])
    assert g.success_surrogate.tolist() == [True] and g.success_live.tolist() == [True]
    first = int(np.argmax((np.linalg.norm(sur[0] - targets, axis=-1) < m.final_threshold_m).all(axis=-1)))
    assert g.ttf_surrogate_s[0] == pytest.approx(first * m.control_period_s)
    s = g.summary()
    assert s["traj_rms_diff_m_per_drone"] == pytest.approx([0.0, 0.5, 0.0])
    assert s["success_rate_live"] == 1.0
    assert s["traj_rms_diff_m_stderr"] is None  # one episode: no spread to judge
    two = sim_gap(m, np.concatenate([sur, sur]), np.concatenate([live, sur])).summary()
    # per-episode means over drones 0.5/3 and 0: their standard deviation is 0.5/3 / sqrt(2), over sqrt(2) episodes
    assert two["traj_rms_diff_m_stderr"] == pytest.approx(0.5 / 3 / 2)


def test_random_starts_get_their_own_assignment_and_jitter_keeps_the_missions():
    """``eval --starts random`` on a mission with ``assignment: optimal``: each episode's first formation is
    assigned (Hungarian) from that episode's own drawn starts, the policy flies toward those targets and the
    metrics score against them; ``jitter`` keeps the mission's assignment. ``sim`` does the same."""
    from swarmctl.learn.evaluate import eval_starts
    from swarmctl.mission.formations import resolve_targets
    from swarmctl.pipeline.episode import run_episode
    from swarmctl.pipeline.evaluate import EvalOptions, evaluate_surrogate
    from swarmctl.pipeline.policy import resolve_policy

    m = load_mission(REPO / "missions" / "line4_optimal.yaml")
    assert m.phases[0].assignment == "optimal"
    pol = resolve_policy("greedy", m)
    opts = EvalOptions(episodes=12, starts="random", seed=5, steps=60)
    ev = evaluate_surrogate(m, pol, opts)
    starts = eval_starts(m, "random", 12, 5)
    np.testing.assert_array_equal(ev.rollouts.starts_m, starts)
    own = np.stack([resolve_targets(m.phases[0], s) for s in starts])
    ph = ev.rollouts.phases
    assert ph is not None
    np.testing.assert_allclose(ph.targets_m, np.broadcast_to(own[:, None], ph.targets_m.shape))
    # not vacuous: most drawn starts get another assignment than the mission's own starts did
    differs = ~np.isclose(own, np.asarray(m.targets_m)[None]).all(axis=(1, 2))
    assert differs.sum() >= 6, differs
    # scored toward those targets: the final error is the distance to them
    final = np.sqrt((np.linalg.norm(ev.rollouts.pos_m[:, -1] - own, axis=-1) ** 2).mean(axis=-1))
    np.testing.assert_allclose(ev.report.metrics.final_rms_error_m, final)
    assert ev.report.metrics.success.mean() >= 0.5  # greedy flies toward its nearest slots and forms
    jit = evaluate_surrogate(m, pol, EvalOptions(episodes=4, starts="jitter", seed=5, steps=10))
    assert jit.rollouts.phases is None  # the mission's targets_m
    ep = run_episode(m, pol, seed=3, starts="random", threshold_m=None)
    np.testing.assert_allclose(ep.phase_targets_m[0], resolve_targets(m.phases[0], ep.pos_m[0]))
