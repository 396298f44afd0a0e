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


def test_the_rollout_tells_each_period_the_targets_flown_toward():
    """``rollout(on_targets=...)`` gets, each control period before the world steps, the sequence's current
    targets: what a live evaluation publishes as the formation error (``CurrentTargets``)."""
    from swarmctl.envs.surrogate import SurrogateWorld
    from swarmctl.learn.evaluate import PhaseTrace, eval_starts, rollout
    from swarmctl.sim.dynamics import DynamicsParams

    steps = 80
    starts = eval_starts(SEQ, "jitter", 1, 7)
    world = SurrogateWorld(DynamicsParams.as_flown(SEQ), 1, SEQ.n_drones)
    seen: list[np.ndarray] = []
    trace = PhaseTrace.empty(1, steps, SEQ.n_drones)
    rollout(SEQ, world, greedy_controller(SEQ), starts, steps, trace=trace, on_targets=lambda t: seen.append(t.copy()))
    assert len(seen) == steps
    # the trace records after each step the targets that step flew toward
    np.testing.assert_array_equal(np.stack(seen)[:, 0], trace.targets_m[0, 1:])
    assert len({tuple(np.round(s[0].ravel(), 6)) for s in seen}) >= 2  # the formation changed within the flight


def test_a_live_step_publishes_the_formation_error_toward_the_current_targets():
    from types import SimpleNamespace

    from swarmctl.pipeline.evaluate import CurrentTargets, live_step_publisher

    class Sink:
        def __init__(self) -> None:
            self.swarm: list[dict] = []

        def drone_state(self, drone_id: int, state: dict) -> None:
            pass

        def swarm_status(self, status: dict) -> None:
            self.swarm.append(status)

    sink = Sink()
    first = np.asarray(SEQ.targets_m, dtype=np.float64)
    current = CurrentTargets(first.copy())
    on_step = live_step_publisher(SEQ, sink, current)  # type: ignore[arg-type]
    assert on_step is not None
    link = SimpleNamespace(snapshot=lambda: SimpleNamespace(flight_mode="GUIDED", armed=True, connected=True,
                                                            battery_percent=90.0))
    snap = SimpleNamespace(pos_m=first.copy(), vel_m_s=np.zeros_like(first), stamp_s=np.zeros(SEQ.n_drones))
    step = SimpleNamespace(links=[link] * SEQ.n_drones, snap=snap, alt_m=np.full(SEQ.n_drones, 5.0),
                           verdict=SimpleNamespace(to_json=lambda: "none"), now_s=0.0, episode_t_s=0.0, episode=0)
    on_step(step)  # type: ignore[arg-type]
    assert sink.swarm[-1]["formation_error_m"] == 0.0  # at the first formation
    current.update((first + np.array([3.0, 4.0]))[None])  # the next formation: every target 5 m away
    on_step(step)  # type: ignore[arg-type]
    assert sink.swarm[-1]["formation_error_m"] == 5.0
