"""Learning the shields' corrections (``training.bc_shield_weight``): the corrected samples are found where the
monitor really changed a command, their target is the command it sent, and the term works on both update paths."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from swarmctl_testing.buffers import both_paths_after, trained_on_random
from swarmctl_testing.missions import tiny_mission

from swarmctl.errors import MissionError
from swarmctl.learn.imitation import (
    POLICY_EXTRA,
    DemoParams,
    away_from_nearest,
    braked_p_actions_t,
    corrections,
    demo_targets,
    noise_free_demo,
    own_features,
    policy_corrections,
    policy_extra,
    shield_corrections,
)
from swarmctl.learn.maddpg import MADDPG, MADDPGConfig, learner_for_mission
from swarmctl.learn.trainer import Trainer
from swarmctl.learn.worlds import training_env
from swarmctl.sim.observations import obs_dim

# Three drones on a line, each pair 1.6 m apart: flown at each other the separation shield must act.
CLOSE = {"drones": [{"start_m": [0.0, -1.6]}, {"start_m": [0.0, 0.0]}, {"start_m": [0.0, 1.6]}]}
JOINT_SHIELD = DemoParams(max_speed_m_s=2.0, radius_m=3.0, own_stride=4, shield_weight=2.5, command_offset=12,
                          command_stride=2, slowed_only=False)


def _mission(**training: object):
    return tiny_mission(**CLOSE, observation_last_command=True,
                        training={"shielded": True, "bc_weight": 2.0, "bc_shield_weight": 5.0, **training})


def test_a_command_the_clamp_alone_shortened_is_no_correction_and_slowdowns_are_told_apart() -> None:
    p = dataclasses.replace(JOINT_SHIELD, clamp_ratio=0.8)
    actions = torch.tensor([[[1.0, 1.0], [0.3, 0.0], [0.3, 0.0], [0.0, -1.0], [0.5, 0.5], [0.4, 0.0]]])  # (A=1, B=6)
    # clamp only, untouched, slowed, clamp only, stopped, turned
    sent = torch.tensor([[[0.8 / 2**0.5, 0.8 / 2**0.5], [0.3, 0.0], [0.15, 0.0], [0.0, -0.8], [0.0, 0.0], [0.3, -0.2]]])
    next_obs = torch.zeros(1, 6, 14)
    next_obs[..., 12:14] = sent
    got, changed = shield_corrections(actions, next_obs, p)
    assert torch.equal(got, sent)
    assert changed.view(-1).tolist() == [False, False, True, False, True, True]
    _, slowed = shield_corrections(actions, next_obs, dataclasses.replace(p, slowed_only=True))
    assert slowed.view(-1).tolist() == [False, False, True, False, False, False]


@settings(max_examples=40, deadline=None)
@given(arrays(np.float64, (3, 6, 18), elements=st.floats(-3, 3, allow_subnormal=False)),
       arrays(np.float64, (3, 6, 2), elements=st.floats(-1, 1, allow_subnormal=False)),
       arrays(np.bool_, (3, 6)))
def test_targets_are_the_sent_commands_where_corrected_and_the_demonstrator_elsewhere(
        obs: np.ndarray, actions: np.ndarray, corrected: np.ndarray) -> None:
    o, nxt, act = torch.from_numpy(obs), torch.from_numpy(obs.copy()), torch.from_numpy(actions)
    clamped = actions / np.maximum(np.linalg.norm(actions, axis=-1, keepdims=True), 1.0)  # the clamp's own change
    for i in range(3):  # agent i's own sent command, at 12 + 2i of the joint layout: clamped, or half of that
        nxt[i, :, 12 + 2 * i:14 + 2 * i] = torch.from_numpy(clamped[i] * np.where(corrected[i], 0.5, 1.0)[:, None])
    moved = corrected & (np.abs(clamped).max(-1) > JOINT_SHIELD.changed_tol * 2)  # halving a ~0 command moves nothing
    target, w = demo_targets(o, JOINT_SHIELD, nxt, act)
    demo = braked_p_actions_t(own_features(o, 4), JOINT_SHIELD)
    near = (own_features(o, 4)[..., :2].norm(dim=-1) < 3.0).numpy()
    for i in range(3):
        for k in range(6):
            if moved[i, k]:
                torch.testing.assert_close(target[i, k], torch.from_numpy(0.5 * clamped[i, k]))
                assert float(w[i, k]) == 2.5
            elif not corrected[i, k]:
                torch.testing.assert_close(target[i, k], demo[i, k])
                assert float(w[i, k]) == float(near[i, k])
    plain_t, plain_w = demo_targets(o, dataclasses.replace(JOINT_SHIELD, shield_weight=0.0))
    assert torch.equal(plain_w, torch.from_numpy(near[..., None]).to(plain_w.dtype))  # off: the demonstration alone


@pytest.mark.parametrize("mode", ["joint", "local", "relative"])
def test_the_corrections_found_in_a_training_env_are_the_shields_own(mode: str) -> None:
    """Through a real shielded training env: read back from the next observation, the corrected drones are the
    ones the separation shield changed (ShieldedWorld.separation_now), whatever the layout."""
    m = _mission() if mode == "joint" else tiny_mission(**CLOSE, observation=mode, observation_last_command=True,
                                                          training={"shielded": True, "bc_shield_weight": 1.0})
    demo = learner_for_mission(m, obs_dim(mode, 3, True), obs_dim("joint", 3, True)).cfg.demo
    assert demo is not None and demo.shield and demo.slowed_only  # the default
    demo = dataclasses.replace(demo, slowed_only=False)
    env = training_env(m, 4, threshold_m=m.final_threshold_m, starts="jitter", seed=3)
    env.reset()
    rng = np.random.default_rng(0)
    checked = acted = slowdowns = 0
    for _ in range(12):
        actions = np.clip(np.array([[0.0, 1.0], [0.0, 0.0], [0.0, -1.0]]) + rng.uniform(-0.6, 0.6, (4, 3, 2)), -1, 1)
        next_obs, _, _, _, info = env.step(actions)
        nxt = info.get("final_obs", next_obs)
        sent, changed = shield_corrections(torch.from_numpy(actions).transpose(0, 1),
                                           torch.from_numpy(np.asarray(nxt)).transpose(0, 1), demo)
        truth = env.world.separation_now | env.world.geofence_now  # (E, A)
        ratio = demo.clamp_ratio
        clamped = actions * np.minimum(1.0, ratio / np.maximum(np.linalg.norm(actions, axis=-1, keepdims=True), 1e-12))
        change = np.abs(env.world.last_command_m_s / m.dynamics.max_speed_m_s - clamped).max(-1)
        clear = (change > 1e-3) | (change < 1e-6)  # away from the tolerance's edge
        np.testing.assert_array_equal(changed[..., 0].T.numpy()[clear], truth[clear])
        _, slowed = shield_corrections(torch.from_numpy(actions).transpose(0, 1),
                                       torch.from_numpy(np.asarray(nxt)).transpose(0, 1),
                                       dataclasses.replace(demo, slowed_only=True))
        slowed_np = slowed[..., 0].T.numpy()
        assert not (slowed_np & ~changed[..., 0].T.numpy()).any()  # a slow-down is a correction
        s = (env.world.last_command_m_s / m.dynamics.max_speed_m_s * clamped).sum(-1) / np.maximum(
            (clamped**2).sum(-1), 1e-12)
        np.testing.assert_allclose((s[..., None] * clamped)[slowed_np],
                                   (env.world.last_command_m_s / m.dynamics.max_speed_m_s)[slowed_np], atol=2e-4)
        slowdowns += int(slowed_np.sum())
        np.testing.assert_allclose(sent.transpose(0, 1).numpy(), env.world.last_command_m_s / m.dynamics.max_speed_m_s,
                                   atol=1e-12)
        checked += int(clear.sum())
        acted += int(truth.sum())
    assert acted > 0 and checked > 0 and slowdowns > 0, "the shields never acted: the test checks nothing"


def _cfg(weight: float, shield: float) -> MADDPGConfig:
    scale = weight if weight > 0 else shield
    demo = dataclasses.replace(JOINT_SHIELD, demo_weight=weight / scale if scale else 1.0,
                               shield_weight=shield / scale if scale else 0.0)
    return MADDPGConfig(num_agents=3, obs_dim=18, joint_obs_dim=18, bc_weight=weight, bc_shield_weight=shield,
                        demo=demo)


@pytest.mark.parametrize(("weight", "shield"), [(2.0, 3.0), (0.0, 3.0)])
def test_both_paths_make_the_same_update_with_the_corrections(weight: float, shield: float) -> None:
    fast, auto, results = both_paths_after(_cfg(weight, shield), 8)
    assert fast.fast_path and not auto.fast_path
    for (fc, fa), (ac, aa) in results:
        torch.testing.assert_close(fc, ac, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(fa, aa, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(fast.params, auto.params, rtol=1e-5, atol=1e-6)
    demo_only, _, _ = both_paths_after(_cfg(weight or 1.0, 0.0), 8)
    assert float((demo_only.actor_params - fast.actor_params).abs().max()) > 1e-4  # the corrections changed it


def test_the_term_pulls_the_actors_to_the_sent_commands() -> None:
    def gap(shield: float) -> float:
        cfg = _cfg(0.0, shield) if shield else _cfg(0.0, 1e-9)
        m, slot = trained_on_random(cfg, 150)
        target, w = demo_targets(slot.obs, cfg.demo, slot.next_obs, slot.actions.transpose(0, 1))  # type: ignore[arg-type]
        with torch.no_grad():
            mu = torch.tanh(m.actor_net(slot.obs))
        on = (w > 0).to(mu.dtype)
        return float(((mu - target).square().sum(-1, keepdim=True) * on).sum() / on.sum())

    plain, cloned = gap(0.0), gap(20.0)
    assert cloned < 0.5 * plain, (cloned, plain)


def test_mission_fields_reach_the_learner_and_bad_ones_are_refused() -> None:
    m = _mission()
    cfg = learner_for_mission(m, obs_dim("joint", 3, True), obs_dim("joint", 3, True)).cfg
    assert cfg.bc and cfg.bc_scale == 2.0 and cfg.bc_shield_weight == 5.0
    assert cfg.demo is not None
    assert (cfg.demo.demo_weight, cfg.demo.shield_weight, cfg.demo.command_offset, cfg.demo.command_stride) == \
        (1.0, 2.5, 12, 2)
    assert cfg.demo.clamp_ratio == pytest.approx(min(m.safety.max_speed_m_s, m.dynamics.max_speed_m_s)
                                                 / m.dynamics.max_speed_m_s)
    alone = learner_for_mission(_mission(bc_weight=0.0), 18, 18).cfg
    assert alone.bc_scale == 5.0 and alone.demo is not None and (alone.demo.demo_weight, alone.demo.shield_weight) == \
        (0.0, 1.0)
    assert learner_for_mission(tiny_mission(), 12, 12).cfg.demo.shield is False  # type: ignore[union-attr]
    with pytest.raises(MissionError, match="bc_shield_weight"):
        tiny_mission(observation_last_command=True, training={"bc_shield_weight": 1.0})  # not shielded
    with pytest.raises(MissionError, match="observation_last_command"):
        tiny_mission(training={"shielded": True, "bc_shield_weight": 1.0})
    with pytest.raises(ValueError, match="bc_shield_weight"):
        MADDPG(MADDPGConfig(num_agents=3, obs_dim=12, joint_obs_dim=12, bc_shield_weight=1.0,
                            demo=DemoParams(2.0)))


# ------------------------------------------------------------------------------ bc_shield_target: policy


def test_preview_is_what_step_sends_and_changes_nothing() -> None:
    """``ShieldedWorld.preview`` gives the commands ``step`` then sends, and leaves the world, the counts and the
    breaker's held steps as they were."""
    m = _mission()
    env = training_env(m, 6, threshold_m=m.final_threshold_m, starts="jitter", seed=5)
    env.reset()
    world = env.world
    vmax = m.dynamics.max_speed_m_s
    rng = np.random.default_rng(4)
    changed = checked = 0
    for _ in range(25):
        actions = np.clip(np.array([[0.0, 1.0], [0.0, 0.0], [0.0, -1.0]]) + rng.uniform(-0.7, 0.7, (6, 3, 2)), -1, 1)
        before = world.state_dict()
        sent = world.preview(actions * vmax)
        after = world.state_dict()
        for key in ("interventions", "held_steps", "last_cmd", "separation_now"):
            np.testing.assert_array_equal(after[key], before[key])
        pos = world.pos_m.copy()
        *_, info = env.step(actions)
        going = ~info["ended"]  # an env whose episode ended was reset: its last command is zero again
        np.testing.assert_array_equal(world.last_command_m_s[going], sent[going])
        changed += int((np.abs(sent - actions * vmax) > 1e-6).any(-1)[going].sum())
        checked += int(going.sum())
        assert not np.array_equal(pos, world.pos_m)  # the step moved the world; the preview had not
    assert changed > 0 and checked > 50, "the shields never acted: the test checks nothing"


def test_policy_targets_are_the_margin_times_what_the_shields_send_where_they_slowed_the_noise_free_action() -> None:
    p = dataclasses.replace(JOINT_SHIELD, shield_target="policy", shield_margin=0.9, slowed_only=True)
    asked = np.array([[[0.6, 0.0], [0.0, 0.5], [0.5, 0.5]], [[0.2, 0.2], [1.0, 0.0], [0.0, -0.4]]])  # (E=2, A=3)
    sent = asked.copy()
    sent[0, 1] *= 0.4  # slowed
    sent[1, 2] = [0.1, -0.1]  # turned: not a slow-down
    away = np.zeros_like(asked)
    extra = torch.from_numpy(policy_extra(asked, sent, away, p).astype(np.float32))  # float32, as the buffer has it
    assert extra.shape == (2, 3 * POLICY_EXTRA)
    taught, mask = policy_corrections(extra, p)
    torch.testing.assert_close(taught.transpose(0, 1), torch.from_numpy(0.9 * sent).float())
    assert mask[..., 0].t().tolist() == [[False, True, False], [False, False, False]]
    every = corrections(torch.from_numpy(asked).transpose(0, 1), torch.from_numpy(sent).transpose(0, 1),
                        dataclasses.replace(p, slowed_only=False))
    assert every[..., 0].t().tolist() == [[False, True, False], [False, False, True]]
    obs = torch.zeros(3, 2, 18)
    target, w = demo_targets(obs, p, extra=extra)
    torch.testing.assert_close(target[1, 0], torch.from_numpy(0.9 * sent[0, 1]).float())
    assert float(w[1, 0]) == 2.5 and float(w[0, 0]) == 1.0  # elsewhere: the braked P-controller within its radius
    torch.testing.assert_close(target[0, 0], braked_p_actions_t(own_features(obs, 4), p)[0, 0])
    with pytest.raises(ValueError, match="extra"):
        demo_targets(obs, p)


def test_a_policy_target_training_stores_what_the_shields_would_send_for_the_noise_free_actions() -> None:
    """Trained with no exploration noise, the action taken is the noise-free one, so what the shields would have
    sent is what they did send (the next observation's last command): the stored corrections are the ones found
    between the stored actions and those commands, and the taught commands the margin times them. The run also
    makes real updates with them."""
    m = tiny_mission(**CLOSE, observation_last_command=True,
                     training={"shielded": True, "bc_weight": 2.0, "bc_shield_weight": 5.0, "learning_starts": 64,
                               "bc_shield_target": "policy", "bc_shield_margin": 0.9, "buffer_size": 4096})
    tr = Trainer(m, sigma=0.0, learning_starts=64, curriculum=False)  # one stage: the buffer is never cleared
    assert tr.buffer.layout.extra_dim == 3 * POLICY_EXTRA
    assert tr.learner.actor is not None
    weight, bias = tr.learner.actor.views(tr.learner.actor_params)[-1]  # until the first update: fly at each other
    weight.zero_()
    bias.copy_(torch.tensor([[[0.0, 1.5]], [[0.0, 0.0]], [[0.0, -1.5]]]))
    steps = {"n": 0}

    def stop() -> bool:
        steps["n"] += 1
        return steps["n"] >= 40

    tr.run(should_stop=stop)
    assert tr.updates > 0 and len(tr.buffer) == tr.env_steps  # every step kept, before and after the updates
    n = len(tr.buffer)
    rows = tr.buffer.data[:n]
    lay = tr.buffer.layout
    taught, corrected = policy_corrections(rows[:, lay.extra], tr.cfg.demo)  # type: ignore[arg-type]
    actions = rows[:, lay.actions].view(n, 3, 2).transpose(0, 1).double()  # the noise-free actions (sigma 0)
    sent = rows[:, lay.next_x][:, 12:18].view(n, 3, 2).transpose(0, 1).double()  # joint: every last command
    clear = ((sent - actions).abs().max(-1).values - tr.cfg.demo.changed_tol).abs() > 1e-5  # type: ignore[union-attr]
    np.testing.assert_array_equal(corrected[..., 0][clear].numpy(),
                                  corrections(actions, sent, tr.cfg.demo)[..., 0][clear].numpy())  # type: ignore[arg-type]
    on = corrected[..., 0]
    np.testing.assert_allclose(taught[on].numpy(), 0.9 * sent[on].numpy(), atol=1e-5)  # what the shields sent
    assert bool(corrected.any()), "the shields never slowed the policy: the test checks nothing"


def test_away_from_nearest_points_from_each_drones_nearest_neighbour() -> None:
    pos = np.array([[[0.0, 0.0], [0.0, 1.0], [3.0, 1.0]], [[5.0, 5.0], [5.0, 5.0], [0.0, 0.0]]])
    away = away_from_nearest(pos)
    np.testing.assert_allclose(away[0], [[0.0, -1.0], [0.0, 1.0], [1.0, 0.0]])
    assert np.isfinite(away).all()  # two drones on one spot: no direction, no NaN
    np.testing.assert_array_equal(away_from_nearest(np.zeros((2, 1, 2))), np.zeros((2, 1, 2)))


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, (1, 4, 2), elements=st.floats(-1, 1, allow_subnormal=False)),
       arrays(np.float64, (1, 4), elements=st.floats(0.05, 0.95, allow_subnormal=False)),
       arrays(np.float64, (1, 4), elements=st.floats(0, 2 * np.pi, allow_subnormal=False)),
       st.floats(0.5, 1.0, allow_subnormal=False))
def test_a_closing_target_cuts_only_the_approach_and_keeps_the_part_across(
        asked: np.ndarray, factor: np.ndarray, angle: np.ndarray, margin: float) -> None:
    p = dataclasses.replace(JOINT_SHIELD, shield_target="closing", shield_margin=margin, slowed_only=True)
    away = np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    asked = asked / np.maximum(np.linalg.norm(asked, axis=-1, keepdims=True), 1.0)  # within the clamp
    sent = asked * factor[..., None]
    taught, mask = noise_free_demo(torch.from_numpy(asked), torch.from_numpy(sent), torch.from_numpy(away), p)
    t = taught[0].numpy()  # (A, 2)
    a, u = asked[0], away[0]
    n = np.stack([-u[:, 1], u[:, 0]], axis=-1)
    np.testing.assert_allclose((t * n).sum(-1), (a * n).sum(-1), atol=1e-9)  # across: kept
    along = (a * u).sum(-1)
    want = np.where(along < 0, margin * factor[0] * along, along)  # an approach cut by factor x margin, else kept
    np.testing.assert_allclose((t * u).sum(-1), want, atol=1e-9)
    moving = np.abs(a).max(-1) > 1e-3
    assert mask[0, :, 0].numpy()[moving].all()  # every moving drone was slowed
    stored, stored_mask = policy_corrections(torch.from_numpy(policy_extra(asked, sent, away, p)), p)
    torch.testing.assert_close(stored[:, 0], taught[0])  # the buffer's columns hold the same, agent-major
    assert torch.equal(stored_mask[:, 0], mask[0])


def test_the_policy_target_needs_a_shielded_training_only() -> None:
    m = tiny_mission(training={"shielded": True, "bc_shield_weight": 1.0, "bc_shield_target": "policy"})
    demo = learner_for_mission(m, 12, 12).cfg.demo
    assert demo is not None and demo.shield_target == "policy" and demo.extra_dim_per_drone == POLICY_EXTRA
    with pytest.raises(MissionError, match="bc_shield_target: policy needs training.shielded"):
        tiny_mission(training={"bc_shield_weight": 1.0, "bc_shield_target": "policy"})
    closing = tiny_mission(training={"shielded": True, "bc_shield_weight": 1.0, "bc_shield_target": "closing"})
    assert learner_for_mission(closing, 12, 12).cfg.demo.extra_dim_per_drone == POLICY_EXTRA  # type: ignore[union-attr]
    with pytest.raises(MissionError, match="bc_shield_target: closing needs training.shielded"):
        tiny_mission(training={"bc_shield_weight": 1.0, "bc_shield_target": "closing"})
    with pytest.raises(MissionError, match="bc_shield_margin"):
        tiny_mission(training={"shielded": True, "bc_shield_weight": 1.0, "bc_shield_margin": 0.0})


def test_on_a_world_that_cannot_preview_the_noise_free_corrections_are_off_and_the_rest_stays() -> None:
    """A live world (here a bare surrogate world standing in for one) cannot say what it would have sent: the
    trainer then turns the policy / closing term off, keeps the braked P-controller's, and trains."""
    from swarmctl.envs.formation import surrogate_world

    m = _mission(bc_shield_target="closing", bc_shield_margin=0.9)
    tr = Trainer(m, world=surrogate_world(m, 4, 0), learning_starts=64)
    assert tr.buffer.layout.extra_dim == 0
    assert tr.cfg.bc_shield_weight == 0.0 and tr.cfg.bc_weight == 2.0
    assert tr.cfg.demo is not None and not tr.cfg.demo.shield
    steps = {"n": 0}

    def stop() -> bool:
        steps["n"] += 1
        return steps["n"] >= 30

    tr.run(should_stop=stop)
    assert tr.updates > 0
    shielded = Trainer(m, learning_starts=64)  # the same mission on its own shielded surrogate: the term is on
    assert shielded.cfg.bc_shield_weight == 5.0 and shielded.buffer.layout.extra_dim == 3 * POLICY_EXTRA
