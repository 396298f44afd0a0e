"""Settling by demonstration (``training.bc_weight``): the torch demonstrator against the numpy one, the loss term
on both update paths, and that it really pulls the actors toward the demonstrator."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from swarmctl_testing.buffers import both_paths_after, trained_on_random
from swarmctl_testing.buffers import filled_buffer as _filled

from swarmctl.learn.imitation import DemoParams, braked_p_actions_t, demo_targets, own_features
from swarmctl.learn.maddpg import MADDPG, MADDPGConfig
from swarmctl.sim.brake import BrakeParams, braked_p_actions


def fl(lo: float, hi: float) -> st.SearchStrategy[float]:
    # no subnormals: this directory's tests flush them (conftest.py), and hypothesis then refuses to draw them
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False, allow_subnormal=False)


finite = fl(-20.0, 20.0)


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, (3, 7, 4), elements=finite), fl(0.5, 4.0), fl(0.2, 3.0), fl(0.5, 5.0), fl(0.0, 1.0))
def test_torch_demonstrator_matches_numpy(features: np.ndarray, vmax: float, kp: float, accel: float,
                                          lag: float) -> None:
    want = braked_p_actions(features, BrakeParams(vmax, kp, accel, lag))
    got = braked_p_actions_t(torch.from_numpy(features), DemoParams(vmax, kp, accel, lag))
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-7, atol=1e-7)


def test_own_features_and_radius() -> None:
    a, b = 3, 5
    joint = torch.arange(a * 4 + 2 * a, dtype=torch.float64).repeat(b, 1).unsqueeze(0).expand(a, b, -1)
    own = own_features(joint, 4)  # the joint layout: agent i's own features at 4i
    for i in range(a):
        assert torch.equal(own[i], joint[i, :, 4 * i:4 * i + 4])
    local = torch.randn(a, b, 9, dtype=torch.float64)
    assert torch.equal(own_features(local, 0), local[..., :4])  # per-drone layouts: first
    obs = torch.zeros(1, 3, 4, dtype=torch.float64)
    obs[0, :, 0] = torch.tensor([0.5, 1.99, 2.01])
    _, w = demo_targets(obs, DemoParams(2.0, radius_m=2.0))
    assert w.view(-1).tolist() == [1.0, 1.0, 0.0]
    _, w = demo_targets(obs, DemoParams(2.0))
    assert w.view(-1).tolist() == [1.0, 1.0, 1.0]  # no radius: every sample


def _bc_cfg(weight: float, **kw: object) -> MADDPGConfig:
    return MADDPGConfig(num_agents=3, obs_dim=12, joint_obs_dim=12, bc_weight=weight,
                        demo=DemoParams(max_speed_m_s=2.0, radius_m=3.0, own_stride=4), **kw)  # type: ignore[arg-type]


def test_both_paths_make_the_same_update_with_the_term() -> None:
    fast, auto, results = both_paths_after(_bc_cfg(2.0), 8)
    assert fast.fast_path and not auto.fast_path
    for (fc, fa), (ac, aa) in results:
        torch.testing.assert_close(fc, ac, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(fa, aa, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(fast.actor_grad, torch.cat([p.grad.reshape(-1) for p in auto.actor_net.parameters()]),
                               rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(fast.params, auto.params, rtol=1e-5, atol=1e-6)
    plain, _, _ = both_paths_after(_bc_cfg(0.0), 8)  # the same minibatches without the term: other weights
    assert float((plain.actor_params - fast.actor_params).abs().max()) > 1e-4


def test_the_term_is_the_formula() -> None:
    m = MADDPG(_bc_cfg(1.5, fast_path=False), seed=2)
    buf = _filled(m.cfg, seed=1)
    slot = buf.gather_into(buf.new_batch(64), torch.arange(64))
    with torch.no_grad():
        mu = torch.tanh(m.actor_net(slot.obs))
        q = torch.randn(3, 64, 1, generator=torch.Generator().manual_seed(0), dtype=mu.dtype)
        got = m._bc_loss(mu, q, slot)
    for i in range(3):
        own = slot.obs[i, :, 4 * i:4 * i + 4].double().numpy()
        e = braked_p_actions(own, BrakeParams(2.0))
        w = (np.linalg.norm(own[:, :2], axis=-1) < 3.0)[:, None]
        want = 1.5 * float(q[i].abs().mean()) * float((((mu[i].double().numpy() - e) ** 2).sum(-1, keepdims=True)
                                                       * w).mean())
        assert float(got[i]) == pytest.approx(want, rel=1e-5)


def test_the_term_pulls_the_actors_to_the_demonstrator() -> None:
    """The same updates with a strong term leave the actors much nearer the demonstrator's actions."""
    def gap(weight: float) -> float:
        cfg = _bc_cfg(weight)
        m, slot = trained_on_random(cfg, 150)
        target, w = demo_targets(slot.obs, cfg.demo)  # type: ignore[arg-type]
        with torch.no_grad():
            mu = torch.tanh(m.actor_net(slot.obs))
        return float(((mu - target).square().sum(-1, keepdim=True) * w).sum() / w.sum())

    plain, cloned = gap(0.0), gap(20.0)
    assert cloned < 0.25 * plain, (cloned, plain)


def test_a_term_without_a_demonstrator_is_refused() -> None:
    with pytest.raises(ValueError, match="demonstrator"):
        MADDPG(MADDPGConfig(num_agents=3, obs_dim=12, joint_obs_dim=12, bc_weight=1.0))


def test_mission_fields_reach_the_learner(tiny) -> None:
    from swarmctl_testing.missions import tiny_mission

    from swarmctl.errors import MissionError
    from swarmctl.learn.maddpg import learner_for_mission

    cfg = learner_for_mission(tiny, 12, 12).cfg
    assert (cfg.bc_weight, cfg.bc) == (0.0, False)  # the paper: off
    m = tiny_mission(training={"bc_weight": 2.0, "bc_radius_m": 1.5, "bc_kp_per_s": 1.2, "bc_brake_accel_m_s2": 2.5,
                               "bc_brake_lag_s": 0.6})
    cfg = learner_for_mission(m, 4 * m.n_drones, 4 * m.n_drones).cfg
    assert cfg.bc and cfg.demo == DemoParams(max_speed_m_s=float(m.dynamics.max_speed_m_s), kp_per_s=1.2,
                                             accel_m_s2=2.5, lag_s=0.6, radius_m=1.5,
                                             own_stride=4 if m.observation == "joint" else 0)
    assert learner_for_mission(tiny_mission(training={"bc_weight": 1.0}), 12, 12).cfg.demo.radius_m == math.inf
    for bad in ({"bc_weight": -1.0}, {"bc_radius_m": 0.0}, {"bc_brake_accel_m_s2": 0.0}, {"bc_brake_lag_s": -0.1}):
        with pytest.raises(MissionError, match="bc_"):
            tiny_mission(training=bad)
