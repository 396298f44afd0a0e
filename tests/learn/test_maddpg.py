"""The MADDPG update (both paths) against the per-agent-loop reference and each other, TD targets, Adam, noise."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
import torch
from swarmctl_testing.buffers import both_paths_after, filled_buffer, trained_on_random
from swarmctl_testing.reference import reference_module

from swarmctl.learn.buffer import ReplayBuffer
from swarmctl.learn.maddpg import (
    MADDPG,
    ExplorationNoise,
    FlatAdam,
    MADDPGConfig,
    NoiseSchedule,
    _fused_adam_available,
    noisy_actions,
)

_reference_module = reference_module


_filled = filled_buffer


def _max_diff(xs, ys) -> float:
    return max(
        max(float((a - b).abs().max()) for a, b in zip(p, q, strict=True))
        for p, q in zip(xs, ys, strict=True)
    )


@pytest.mark.parametrize("path", ["hand-written", "hand-written-fused", "autograd"])
@pytest.mark.parametrize(
    "cfg",
    [
        MADDPGConfig(num_agents=3, obs_dim=12, joint_obs_dim=12),  # the paper: joint observations
        MADDPGConfig(
            num_agents=2, obs_dim=6, joint_obs_dim=8, actor_hidden=(16,), critic_hidden=(16, 8), batch_size=32
        ),
    ],
    ids=["paper-joint", "relative-2-agents"],
)
def test_update_matches_per_agent_reference(cfg: MADDPGConfig, path: str) -> None:
    fused = path == "hand-written-fused"
    if fused and not _fused_adam_available():
        pytest.skip("this torch has no CPU fused Adam")
    ref_mod = _reference_module()
    fast = MADDPG(dataclasses.replace(cfg, fast_path=path != "autograd"), seed=7, fused_adam=fused)
    assert fast.fast_path == (path != "autograd")
    ref = ref_mod.ReferenceMADDPG(fast)
    buf = _filled(cfg)
    gen = torch.Generator().manual_seed(1)
    slot = buf.new_batch(cfg.batch_size)
    for _ in range(15):
        buf.sample_into(slot, gen)
        closs, aloss = fast.update(slot)
        rc, ra = ref.update(slot)
        assert float(closs) == pytest.approx(np.mean(rc), rel=1e-4, abs=1e-6)
        assert float(aloss) == pytest.approx(np.mean(ra), rel=1e-4, abs=1e-6)
    pairs = [
        (fast.actor.views(fast.actor_params), ref.stacked("actors")),
        (fast.critic.views(fast.critic_params), ref.stacked("critics")),
        (fast.actor.views(fast.actor_target), ref.stacked("target_actors")),
        (fast.critic.views(fast.critic_target), ref.stacked("target_critics")),
    ]
    for mine, theirs in pairs:
        assert _max_diff(mine, theirs) < 2e-5
    # The weights really moved (the comparison is not of two untouched copies).
    init = MADDPG(cfg, seed=7)
    assert float((init.actor_params - fast.actor_params).abs().max()) > 1e-3
    assert float((init.critic_params - fast.critic_params).abs().max()) > 1e-3


def _flat_grads(net) -> torch.Tensor:
    return torch.cat([p.grad.reshape(-1) for p in net.parameters()])


@pytest.mark.parametrize(
    "cfg",
    [
        MADDPGConfig(num_agents=2, obs_dim=8, joint_obs_dim=8, actor_hidden=(8,), critic_hidden=(8,)),
        MADDPGConfig(num_agents=3, obs_dim=12, joint_obs_dim=12),  # the paper: [64, 32, 16] / [64, 32, 32]
        MADDPGConfig(
            num_agents=4, obs_dim=16, joint_obs_dim=16, actor_hidden=(32, 32, 32), critic_hidden=(32, 32, 32)
        ),
        MADDPGConfig(
            num_agents=3, obs_dim=5, joint_obs_dim=9, actor_hidden=(64, 32, 16), critic_hidden=(8,), batch_size=16
        ),
    ],
    ids=["2-agents-[8]", "3-agents-paper", "4-agents-[32,32,32]", "3-agents-relative-obs"],
)
def test_hand_written_path_matches_autograd_path(cfg: MADDPGConfig) -> None:
    """The pin that lets the hand-written path exist: same losses, gradients, weights, targets, Adam states."""
    fast = MADDPG(cfg, seed=5)  # fused Adam where available, as the trainer runs it
    auto = MADDPG(dataclasses.replace(cfg, fast_path=False), seed=5)
    assert fast.fast_path and not auto.fast_path
    torch.testing.assert_close(fast.params, auto.params, rtol=0, atol=0)
    buf = _filled(cfg, seed=3)
    gen = torch.Generator().manual_seed(4)
    slot = buf.new_batch(cfg.batch_size)
    for step in range(1, 11):
        buf.sample_into(slot, gen)
        (fc, fa), (ac, aa) = fast.update(slot), auto.update(slot)
        torch.testing.assert_close(fc, ac, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(fa, aa, rtol=1e-5, atol=1e-6)
        if step in (1, 10):
            # The last step's gradients: the autograd path leaves them in the parameters' .grad.
            torch.testing.assert_close(fast.critic_grad, _flat_grads(auto.critic_net), rtol=1e-4, atol=1e-6)
            torch.testing.assert_close(fast.actor_grad, _flat_grads(auto.actor_net), rtol=1e-4, atol=1e-6)
            torch.testing.assert_close(fast.params, auto.params, rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(fast.targets, auto.targets, rtol=1e-5, atol=1e-6)
            fs, as_ = fast.state_dict(), auto.state_dict()
            for opt in ("actor_opt", "critic_opt"):
                assert float(fs[opt]["step"]) == float(as_[opt]["step"]) == step
                torch.testing.assert_close(fs[opt]["exp_avg"], as_[opt]["exp_avg"], rtol=1e-4, atol=1e-8)
                torch.testing.assert_close(fs[opt]["exp_avg_sq"], as_[opt]["exp_avg_sq"], rtol=1e-4, atol=1e-10)
    obs = np.random.default_rng(0).normal(size=(5, cfg.num_agents, cfg.obs_dim))
    np.testing.assert_allclose(fast.act(obs), auto.act(obs), rtol=1e-5, atol=1e-6)
    assert float((MADDPG(cfg, seed=5).params - fast.params).abs().max()) > 1e-3  # the weights really moved


def test_checkpoints_move_between_paths() -> None:
    """Both paths write the same state_dict format, so either continues the other's training."""
    cfg = MADDPGConfig(num_agents=3, obs_dim=12, joint_obs_dim=12)
    fast = MADDPG(cfg, seed=1)
    buf = _filled(cfg)
    slot = buf.new_batch(64)
    gen = torch.Generator().manual_seed(2)
    for _ in range(3):
        fast.update(buf.sample_into(slot, gen))
    auto = MADDPG(dataclasses.replace(cfg, fast_path=False), seed=9)
    auto.load_state_dict(fast.state_dict())
    assert {k: tuple(v.shape) for k, v in auto.state_dict().items() if isinstance(v, torch.Tensor)} == {
        k: tuple(v.shape) for k, v in fast.state_dict().items() if isinstance(v, torch.Tensor)
    }
    back = MADDPG(cfg, seed=3)
    back.load_state_dict(auto.state_dict())
    for m in (fast, auto, back):
        m.update(buf.gather_into(slot, torch.arange(64)))
    torch.testing.assert_close(auto.params, fast.params, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(back.params, fast.params, rtol=1e-5, atol=1e-6)


def test_td_target_bootstraps_through_truncation_not_termination() -> None:
    cfg = MADDPGConfig(num_agents=3, obs_dim=12, joint_obs_dim=12, gamma=0.85)
    m = MADDPG(cfg, seed=0)
    buf = ReplayBuffer(4, 3, 12, 12, shares_joint_obs=True)
    rng = np.random.default_rng(0)
    x2 = rng.normal(size=(2, 12))
    # Row 0: terminated (crash/success). Row 1: same next state, not terminated (a time-limit truncation).
    buf.add(np.zeros((2, 12)), np.zeros((2, 3, 2)), np.full((2, 3), 1.5), np.array([True, False]), x2)
    batch = buf.new_batch(64)
    buf.gather_into(batch, torch.tensor([0, 1] * 32))
    y = m.target_values(batch)  # (A, B, 1)
    np.testing.assert_allclose(y[:, 0, 0].numpy(), 1.5)  # y = r exactly
    # y = r + gamma * Q'(x', mu'(x')), computed independently with the target nets:
    x2t = torch.as_tensor(x2[1:2], dtype=torch.float32)
    a2, _ = m.actor.forward(m.actor.views(m.actor_target), x2t.unsqueeze(0).expand(3, 1, 12))
    cin = torch.cat([x2t, a2.transpose(0, 1).reshape(1, 6)], dim=1).unsqueeze(0).expand(3, 1, 18)
    q2, _ = m.critic.forward(m.critic.views(m.critic_target), cin)
    np.testing.assert_allclose(y[:, 1, 0].numpy(), 1.5 + 0.85 * q2[:, 0, 0].numpy(), rtol=1e-5, atol=1e-6)
    assert np.all(np.abs(q2.numpy()) > 1e-4)  # the two cases really differ


@pytest.mark.parametrize("fused", [False, True])
def test_flat_adam_matches_torch_adam(fused: bool) -> None:
    if fused and not _fused_adam_available():
        pytest.skip("this torch has no CPU fused Adam")
    gen = torch.Generator().manual_seed(0)
    p = torch.randn(100, generator=gen)
    ref = torch.nn.Parameter(p.clone())
    opt = torch.optim.Adam([ref], lr=3e-3)
    mine = FlatAdam(p, 3e-3, (0.9, 0.999), 1e-8, fused=fused)
    for _ in range(50):
        g = torch.randn(100, generator=gen)
        ref.grad = g.clone()
        opt.step()
        mine.step(g)
    torch.testing.assert_close(p, ref.detach(), atol=1e-6, rtol=1e-5)
    assert mine.step_count == 50


def _trained_and_restored(cfg: MADDPGConfig, updates: int) -> tuple[MADDPG, MADDPG, ReplayBuffer, Any, torch.Tensor]:
    """A learner after ``updates`` updates, a differently seeded one restored from its state_dict, the buffer, a
    batch slot and the indices of the next batch: both have just made the same update on it."""
    a = MADDPG(cfg, seed=1)
    buf = _filled(cfg)
    slot = buf.new_batch(64)
    for _ in range(updates):
        a.update(buf.sample_into(slot, torch.Generator().manual_seed(2)))
    b = MADDPG(cfg, seed=99)
    b.load_state_dict(a.state_dict())
    idx = torch.arange(64) % len(buf)
    for m in (a, b):
        m.update(buf.gather_into(slot, idx))
    return a, b, buf, slot, idx


def test_state_dict_round_trip_continues_identically() -> None:
    a, b, _buf, _slot, _idx = _trained_and_restored(MADDPGConfig(num_agents=3, obs_dim=12, joint_obs_dim=12), 5)
    assert torch.equal(a.params, b.params) and torch.equal(a.targets, b.targets)
    with pytest.raises(ValueError, match="actor_params has shape"):
        MADDPG(MADDPGConfig(num_agents=2, obs_dim=8, joint_obs_dim=8)).load_state_dict(a.state_dict())


def test_act_is_deterministic_and_bounded() -> None:
    m = MADDPG(MADDPGConfig(num_agents=3, obs_dim=12, joint_obs_dim=12), seed=0)
    obs = np.random.default_rng(0).normal(size=(5, 3, 12)) * 10
    out = m.act(obs)
    assert out.shape == (5, 3, 2) and np.all(np.abs(out) <= 1.0)
    np.testing.assert_array_equal(out, m.act(obs))
    # agent i's action depends on actor i only: changing actor 2's weights leaves agents 0, 1 alone
    m.actor.views(m.actor_params)[-1][1][2] += 1.0
    out2 = m.act(obs)
    np.testing.assert_array_equal(out[:, :2], out2[:, :2])
    assert not np.allclose(out[:, 2], out2[:, 2])


def test_noise_schedule_and_kinds() -> None:
    s = NoiseSchedule(0.3, 0.05, 100)
    assert (
        s.sigma(0) == pytest.approx(0.3)
        and s.sigma(50) == pytest.approx(0.175)
        and s.sigma(500) == pytest.approx(0.05)
    )
    g = ExplorationNoise("gaussian", (400, 3, 2), 0.15, np.random.default_rng(0))
    assert np.std(g.sample(0.2)) == pytest.approx(0.2, rel=0.05)
    ou = ExplorationNoise("ou", (400, 3, 2), 0.15, np.random.default_rng(0))
    for _ in range(30):  # reach the stationary regime: lag-1 correlation 1 - theta = 0.85
        n1 = ou.sample(0.2)
    n2 = ou.sample(0.2)
    assert np.corrcoef(n1.ravel(), n2.ravel())[0, 1] > 0.7  # correlated in time
    ou.reset(np.arange(400) < 200)
    assert np.all(ou.state[:200] == 0) and np.any(ou.state[200:] != 0)
    with pytest.raises(ValueError, match="unknown noise"):
        ExplorationNoise("pink", (1, 1, 2), 0.1, np.random.default_rng(0))
    a = noisy_actions(np.full((2, 3, 2), 0.9), np.full((2, 3, 2), 0.5))
    assert np.all(a == 1.0)


# ------------------------------------------------------------------------------- target policy smoothing (TD3)

def _smoothing_cfg(**kw: float) -> MADDPGConfig:
    return MADDPGConfig(num_agents=3, obs_dim=12, joint_obs_dim=12, **kw)  # type: ignore[arg-type]


def test_target_smoothing_off_draws_nothing_and_changes_nothing() -> None:
    """std 0 (the paper): the TD targets are exactly the unsmoothed ones and the generator is untouched."""
    m = MADDPG(_smoothing_cfg(), seed=0)
    buf = _filled(m.cfg)
    slot = buf.new_batch(64)
    buf.gather_into(slot, torch.arange(64))
    before = m._target_noise_gen.get_state().clone()
    y0 = m.target_values(slot).clone()
    assert torch.equal(m._target_noise_gen.get_state(), before)
    y1 = m.target_values(slot)
    assert torch.equal(y0, y1)


@pytest.mark.parametrize("std,clip", [(0.2, 0.5), (0.5, 0.1), (3.0, 2.0)])
def test_target_smoothing_noise_is_clipped_and_actions_stay_in_the_box(std: float, clip: float) -> None:
    """The smoothed next actions differ from the target actors' by at most ``clip`` per component, stay in
    [-1, 1], and really are perturbed."""
    plain = MADDPG(_smoothing_cfg(), seed=3)
    noisy = MADDPG(_smoothing_cfg(target_noise_std=std, target_noise_clip=clip), seed=3)
    torch.testing.assert_close(noisy.params, plain.params, rtol=0, atol=0)  # same networks with or without it
    torch.testing.assert_close(noisy.targets, plain.targets, rtol=0, atol=0)
    buf = _filled(plain.cfg, seed=1)
    slot = buf.new_batch(64)
    buf.gather_into(slot, torch.arange(64))
    plain.target_values(slot)
    a0 = slot.next_actions_slot.clone()
    y = noisy.target_values(slot)
    a1 = slot.next_actions_slot.clone()
    diff = (a1 - a0).abs()
    assert float(diff.max()) <= clip + 1e-6
    assert float(diff.mean()) > 0.01
    assert float(a1.abs().max()) <= 1.0
    if std > clip:  # most draws hit the clip: the bound itself is reached
        assert float(diff.max()) > 0.9 * min(clip, 1.0)
    assert y.shape == (3, 64, 1)


def test_target_smoothing_changes_the_td_target() -> None:
    """The smoothed target is Q' at the noisy actions: recompute it from the slot's actions and the target nets."""
    m = MADDPG(_smoothing_cfg(target_noise_std=0.3), seed=2)
    buf = _filled(m.cfg, seed=2, term_rate=0.0)
    slot = buf.new_batch(64)
    buf.gather_into(slot, torch.arange(64))
    y = m.target_values(slot)
    assert m.critic is not None
    q, _ = m.critic.forward(m.critic.views(m.critic_target), slot.next_critic_input)
    torch.testing.assert_close(y, slot.rewards + m.cfg.gamma * q, rtol=1e-5, atol=1e-6)
    plain = MADDPG(_smoothing_cfg(), seed=2)
    assert float((plain.target_values(slot) - y).abs().max()) > 1e-4


def test_target_smoothing_is_the_same_on_both_paths() -> None:
    """The hand-written and autograd paths draw the same noise and make the same update."""
    fast, auto, results = both_paths_after(_smoothing_cfg(target_noise_std=0.2), 5)
    for (fc, _fa), (ac, _aa) in results:
        torch.testing.assert_close(fc, ac, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(fast.params, auto.params, rtol=1e-5, atol=1e-6)


def test_target_smoothing_resumes_identically() -> None:
    """The noise generator's state is in state_dict: a restored learner draws the same noise next."""
    cfg = _smoothing_cfg(target_noise_std=0.2)
    a, b, buf, slot, idx = _trained_and_restored(cfg, 3)
    assert torch.equal(a.params, b.params) and torch.equal(a.targets, b.targets)
    c = MADDPG(cfg, seed=99)  # the same weights without the generator state: a different draw
    state = a.state_dict()
    b.load_state_dict(state)
    c.load_state_dict({k: v for k, v in state.items() if k != "target_noise_rng"})
    for m in (b, c):
        m.update(buf.gather_into(slot, idx))
    assert not torch.equal(b.params, c.params)


def test_mission_fields_reach_the_learner(tiny) -> None:
    """``training.target_noise_std`` / ``target_noise_clip`` set the learner's smoothing; out of range is refused."""
    from swarmctl_testing.missions import tiny_mission

    from swarmctl.errors import MissionError
    from swarmctl.learn.maddpg import learner_for_mission

    assert learner_for_mission(tiny, 12, 12).cfg.target_noise_std == 0.0  # the paper: off
    m = tiny_mission(training={"target_noise_std": 0.2, "target_noise_clip": 0.4})
    cfg = learner_for_mission(m, 4 * m.n_drones, 4 * m.n_drones).cfg
    assert (cfg.target_noise_std, cfg.target_noise_clip) == (0.2, 0.4)
    with pytest.raises(MissionError, match="target_noise_std"):
        tiny_mission(training={"target_noise_std": -0.1})


# ------------------------------------------------------------------------------------- CAPS smoothness terms

def _caps_reference(m: MADDPG, obs: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
    """sum_i mean_b |tanh(actor_i(obs_ib)) - tanh(actor_i(other_ib))|, one agent and one row at a time."""
    total = torch.zeros(())
    with torch.no_grad():
        for i in range(m.cfg.num_agents):
            per_row = []
            for b in range(obs.shape[1]):
                x = torch.stack([obs[:, b], other[:, b]], dim=1)  # (A, 2, D): the row and its partner
                y = torch.tanh(m.actor_net(x))[i]
                per_row.append(torch.sqrt(((y[0] - y[1]) ** 2).sum() + 1e-8))
            total = total + torch.stack(per_row).mean()
    return total


def test_caps_takes_the_autograd_path_and_fast_path_true_is_refused() -> None:
    assert MADDPG(_smoothing_cfg()).fast_path
    assert not MADDPG(_smoothing_cfg(caps_temporal=1.0)).fast_path
    assert not MADDPG(_smoothing_cfg(caps_spatial=1.0)).fast_path
    with pytest.raises(ValueError, match="CAPS"):
        MADDPG(dataclasses.replace(_smoothing_cfg(caps_temporal=1.0), fast_path=True))


def test_caps_temporal_term_matches_a_per_agent_loop() -> None:
    m = MADDPG(_smoothing_cfg(caps_temporal=2.5), seed=4)
    buf = _filled(m.cfg, seed=5)
    slot = buf.new_batch(64)
    buf.gather_into(slot, torch.arange(64))
    with torch.no_grad():
        got = m._caps_loss(torch.tanh(m.actor_net(slot.obs)), slot)
    torch.testing.assert_close(got, 2.5 * _caps_reference(m, slot.obs, slot.next_obs), rtol=1e-5, atol=1e-6)


def test_caps_spatial_term_is_the_distance_to_noisy_observations() -> None:
    """The spatial term is the loop's distance to the observations plus the draw the generator makes."""
    m = MADDPG(_smoothing_cfg(caps_spatial=1.5, caps_sigma=0.3), seed=6)
    buf = _filled(m.cfg, seed=6)
    slot = buf.new_batch(64)
    buf.gather_into(slot, torch.arange(64))
    gen = torch.Generator()
    gen.set_state(m._target_noise_gen.get_state())
    noisy = slot.obs + 0.3 * torch.randn(slot.obs.shape, generator=gen, dtype=slot.obs.dtype)
    with torch.no_grad():
        got = m._caps_loss(torch.tanh(m.actor_net(slot.obs)), slot)
    torch.testing.assert_close(got, 1.5 * _caps_reference(m, slot.obs, noisy), rtol=1e-5, atol=1e-6)


def test_caps_temporal_term_makes_consecutive_actions_closer() -> None:
    """The same updates with a strong temporal term leave the actors' actions at o and o' closer together."""
    def mean_gap(cfg: MADDPGConfig) -> float:
        m, slot = trained_on_random(cfg, 60)
        with torch.no_grad():
            return float(_caps_reference(m, slot.obs, slot.next_obs)) / cfg.num_agents

    plain = mean_gap(_smoothing_cfg(fast_path=False))
    smooth = mean_gap(_smoothing_cfg(caps_temporal=50.0))
    assert smooth < 0.5 * plain, (smooth, plain)


def test_caps_spatial_noise_resumes_identically() -> None:
    cfg = _smoothing_cfg(caps_spatial=1.0, caps_temporal=1.0)
    a, b, _buf, _slot, _idx = _trained_and_restored(cfg, 3)
    assert torch.equal(a.params, b.params) and torch.equal(a.targets, b.targets)


def test_caps_mission_fields_reach_the_learner(tiny) -> None:
    from swarmctl_testing.missions import tiny_mission

    from swarmctl.errors import MissionError
    from swarmctl.learn.maddpg import learner_for_mission

    cfg = learner_for_mission(tiny, 12, 12).cfg
    assert (cfg.caps_temporal, cfg.caps_spatial, cfg.caps) == (0.0, 0.0, False)  # the paper: off
    m = tiny_mission(training={"caps_temporal": 5.0, "caps_spatial": 2.0, "caps_sigma": 0.2})
    cfg = learner_for_mission(m, 4 * m.n_drones, 4 * m.n_drones).cfg
    assert (cfg.caps_temporal, cfg.caps_spatial, cfg.caps_sigma, cfg.caps) == (5.0, 2.0, 0.2, True)
    for bad in ({"caps_temporal": -1.0}, {"caps_sigma": 0.0}):
        with pytest.raises(MissionError, match="caps_"):
            tiny_mission(training=bad)
