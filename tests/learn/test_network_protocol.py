"""The learner's general (autograd) path with networks that are not the stacked MLP.

Each network here is A per-agent ``nn.Module``s behind one agent-batched forward, so the per-agent-loop
reference (``benchmarks/reference_maddpg.py``) can train copies of the very same per-agent modules: the two
must agree, which checks the general path for architectures the hand-written gradients know nothing about.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch
from swarmctl_testing.reference import reference_module
from torch import nn

from swarmctl.learn.buffer import ReplayBuffer
from swarmctl.learn.maddpg import MADDPG, MADDPGConfig
from swarmctl.learn.networks import AgentNetwork

_reference_module = reference_module


class ResidualLayerNorm(nn.Module):
    """One agent's network: Linear -> LayerNorm -> a residual ReLU block -> Linear (not an MLP)."""

    def __init__(self, d_in: int, d_out: int, width: int = 16) -> None:
        super().__init__()
        self.inp = nn.Linear(d_in, width)
        self.norm = nn.LayerNorm(width)
        self.block = nn.Linear(width, width)
        self.out = nn.Linear(width, d_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.norm(self.inp(x))
        return self.out(h + torch.relu(self.block(h)))


class PerAgent(nn.Module):
    """A per-agent modules as one ``AgentNetwork``: agent i's rows through module i.

    Shapes:
        forward: (A, B, d_in) -> (A, B, d_out).
    """

    def __init__(self, nets: list[nn.Module]) -> None:
        super().__init__()
        self.nets = nn.ModuleList(nets)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.stack([net(x[i]) for i, net in enumerate(self.nets)])


CFG = MADDPGConfig(num_agents=3, obs_dim=5, joint_obs_dim=9, batch_size=32, lr_actor=3e-3, lr_critic=3e-3)


def _nets(cfg: MADDPGConfig, seed: int) -> tuple[list[nn.Module], list[nn.Module]]:
    torch.manual_seed(seed)
    a, k = cfg.num_agents, cfg.act_dim
    actors = [ResidualLayerNorm(cfg.obs_dim, k) for _ in range(a)]
    critics = [ResidualLayerNorm(cfg.joint_obs_dim + a * k, 1) for _ in range(a)]
    return actors, critics


def _filled(cfg: MADDPGConfig, n: int = 300) -> ReplayBuffer:
    rng = np.random.default_rng(0)
    a, j, d = cfg.num_agents, cfg.joint_obs_dim, cfg.obs_dim
    buf = ReplayBuffer(n, a, j, d, shares_joint_obs=False)
    buf.add(
        rng.normal(size=(n, j)),
        rng.uniform(-1, 1, (n, a, 2)),
        rng.normal(size=(n, a)),
        rng.random(n) < 0.2,
        rng.normal(size=(n, j)),
        rng.normal(size=(n, a, d)),
        rng.normal(size=(n, a, d)),
    )
    return buf


def _learner(seed: int = 0) -> tuple[MADDPG, list[nn.Module], list[nn.Module]]:
    actors, critics = _nets(CFG, seed)
    m = MADDPG(CFG, actor=PerAgent(copy.deepcopy(actors)), critic=PerAgent(copy.deepcopy(critics)))
    return m, actors, critics


def test_other_networks_take_the_autograd_path_and_match_the_per_agent_reference() -> None:
    m, actors, critics = _learner()
    assert isinstance(m.actor_net, AgentNetwork) and not m.fast_path
    assert m.actor is None and m.critic is None  # no stacked-MLP shapes to speak of
    ref = _reference_module().ReferenceMADDPG.from_networks(CFG, actors, critics)
    buf = _filled(CFG)
    gen = torch.Generator().manual_seed(1)
    slot = buf.new_batch(CFG.batch_size)
    for _ in range(8):
        buf.sample_into(slot, gen)
        closs, aloss = m.update(slot)
        rc, ra = ref.update(slot)
        assert float(closs) == pytest.approx(np.mean(rc), rel=1e-4, abs=1e-6)
        assert float(aloss) == pytest.approx(np.mean(ra), rel=1e-4, abs=1e-6)
    for mine, theirs in (
        (m.actor_net.nets, ref.actors),
        (m.critic_net.nets, ref.critics),
        (m.actor_target_net.nets, ref.target_actors),
        (m.critic_target_net.nets, ref.target_critics),
    ):
        for p, q in zip(
            (p for net in mine for p in net.parameters()),
            (q for net in theirs for q in net.parameters()),
            strict=True,
        ):
            torch.testing.assert_close(p.detach(), q.detach(), rtol=1e-4, atol=2e-5)
    # The weights really moved, LayerNorm's affine parameters included.
    moved = m.actor_net.nets[0].norm.weight.detach() - actors[0].norm.weight.detach()
    assert float(moved.abs().max()) > 1e-3


def test_other_networks_act_checkpoint_and_refuse_the_fast_path() -> None:
    m, _, _ = _learner()
    buf = _filled(CFG)
    slot = buf.new_batch(CFG.batch_size)
    gen = torch.Generator().manual_seed(2)
    for _ in range(3):
        m.update(buf.sample_into(slot, gen), with_losses=False)
    obs = np.random.default_rng(0).normal(size=(4, 3, 5)) * 10
    out = m.act(obs)
    assert out.shape == (4, 3, 2) and np.all(np.abs(out) <= 1.0)
    # The same state_dict keys and flat tensors as the MLP learner's, and a bit-for-bit resume.
    other, _, _ = _learner(seed=7)
    other.load_state_dict(m.state_dict())
    np.testing.assert_array_equal(other.act(obs), out)
    idx = torch.arange(CFG.batch_size)
    for learner in (m, other):
        learner.update(buf.gather_into(slot, idx))
    assert torch.equal(m.params, other.params) and torch.equal(m.targets, other.targets)
    actors, critics = _nets(CFG, 0)
    with pytest.raises(ValueError, match="fast_path=True needs StackedMLPNet"):
        MADDPG(dataclasses.replace(CFG, fast_path=True), actor=PerAgent(actors), critic=PerAgent(critics))


def test_networks_breaking_the_shape_contract_fail_at_construction() -> None:
    actors, critics = _nets(CFG, 0)
    wrong = PerAgent([ResidualLayerNorm(CFG.obs_dim, 3) for _ in range(3)])  # 3 action dims, not 2
    with pytest.raises(ValueError, match="actor maps"):
        MADDPG(CFG, actor=wrong, critic=PerAgent(critics))
