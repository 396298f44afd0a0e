"""A straightforward per-agent-loop MADDPG update: the reference the fast learner is checked against.

This is how MADDPG is usually written in torch (one ``nn.Sequential`` actor and critic per agent, one
``torch.optim.Adam`` each, autograd, a Python loop over agents). It computes the same maths as
``swarmctl.learn.maddpg.MADDPG.update``: TD targets from the target networks, then per agent a critic step and an
actor step through that agent's updated critic (own action from its actor, the others' from the buffer), then
soft target updates. ``tests/learn/test_maddpg.py`` and ``benchmarks/maddpg_update.py`` use it, and
``tests/learn/test_network_protocol.py`` drives it with other per-agent networks (``from_networks``).
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from swarmctl.learn.buffer import Batch
from swarmctl.learn.maddpg import MADDPG, MADDPGConfig


def _mlp(sizes: tuple[int, ...]) -> nn.Sequential:
    """Linear layers with ReLU between them; an actor's tanh is applied by ``ReferenceMADDPG``."""
    layers: list[nn.Module] = []
    for li, (i, o) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Linear(i, o))
        if li < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def _load_from_stacked(net: nn.Sequential, stacked_layers, agent: int) -> None:
    linears = [m for m in net if isinstance(m, nn.Linear)]
    with torch.no_grad():
        for lin, (w, b) in zip(linears, stacked_layers, strict=True):
            lin.weight.copy_(w[agent].t())
            lin.bias.copy_(b[agent, 0])


class ReferenceMADDPG:
    """Per-agent actors/critics/targets/optimisers, initialised from a ``MADDPG``'s current weights.

    Actors map one agent's observation ``(B, obs_dim)`` to its pre-tanh action ``(B, act_dim)``; critics map
    ``[x, a_1..a_N]`` ``(B, J + A * act_dim)`` to ``(B, 1)``.
    """

    def __init__(self, fast: MADDPG) -> None:
        actors = [_mlp(fast.actor.sizes) for _ in range(fast.cfg.num_agents)]
        critics = [_mlp(fast.critic.sizes) for _ in range(fast.cfg.num_agents)]
        for i in range(fast.cfg.num_agents):
            _load_from_stacked(actors[i], fast.actor.views(fast.actor_params), i)
            _load_from_stacked(critics[i], fast.critic.views(fast.critic_params), i)
        self._setup(fast.cfg, actors, critics)
        for i in range(fast.cfg.num_agents):
            _load_from_stacked(self.target_actors[i], fast.actor.views(fast.actor_target), i)
            _load_from_stacked(self.target_critics[i], fast.critic.views(fast.critic_target), i)

    @classmethod
    def from_networks(
        cls, cfg: MADDPGConfig, actors: list[nn.Module], critics: list[nn.Module]
    ) -> ReferenceMADDPG:
        """A reference over copies of any per-agent networks; the targets start as copies of them."""
        ref = cls.__new__(cls)
        ref._setup(cfg, [copy.deepcopy(m) for m in actors], [copy.deepcopy(m) for m in critics])
        return ref

    def _setup(self, cfg: MADDPGConfig, actors: list[nn.Module], critics: list[nn.Module]) -> None:
        self.cfg = cfg
        self.actors, self.critics = actors, critics
        self.target_actors = [copy.deepcopy(m) for m in self.actors]
        self.target_critics = [copy.deepcopy(m) for m in self.critics]
        self.actor_opts = [torch.optim.Adam(m.parameters(), lr=cfg.lr_actor) for m in self.actors]
        self.critic_opts = [torch.optim.Adam(m.parameters(), lr=cfg.lr_critic) for m in self.critics]

    def update(self, batch: Batch) -> tuple[list[float], list[float]]:
        """One update of every agent, agent by agent. Returns per-agent (critic losses, actor losses)."""
        n = self.cfg.num_agents
        b = batch.batch_size
        x, next_x = batch.x, batch.next_x
        actions = batch.actions  # (B, A, 2)
        with torch.no_grad():
            next_actions = torch.cat(
                [torch.tanh(self.target_actors[j](batch.next_obs[j])) for j in range(n)], dim=1
            )
            next_in = torch.cat([next_x, next_actions], dim=1)
        critic_losses, actor_losses = [], []
        for i in range(n):
            with torch.no_grad():
                y = batch.rewards[i] + self.cfg.gamma * (1.0 - batch.terminated) * self.target_critics[i](
                    next_in
                )
            q = self.critics[i](torch.cat([x, actions.reshape(b, -1)], dim=1))
            critic_loss = ((q - y) ** 2).mean()
            self.critic_opts[i].zero_grad()
            critic_loss.backward()
            self.critic_opts[i].step()
            critic_losses.append(float(critic_loss.detach()))

            acts = [actions[:, j] for j in range(n)]
            pre = self.actors[i](batch.obs[i])
            acts[i] = torch.tanh(pre)
            actor_loss = -self.critics[i](torch.cat([x, *acts], dim=1)).mean()
            actor_loss = actor_loss + self.cfg.actor_preact_l2 * pre.square().mean()
            self.actor_opts[i].zero_grad()
            actor_loss.backward()
            self.actor_opts[i].step()
            actor_losses.append(float(actor_loss.detach()))
        with torch.no_grad():
            for src, dst in ((self.actors, self.target_actors), (self.critics, self.target_critics)):
                for m, t in zip(src, dst, strict=True):
                    for p, tp in zip(m.parameters(), t.parameters(), strict=True):
                        tp.mul_(1.0 - self.cfg.tau).add_(p, alpha=self.cfg.tau)
        return critic_losses, actor_losses

    def stacked(self, which: str) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The weights of ``actors``/``critics``/``target_actors``/``target_critics`` in the stacked layout."""
        nets = getattr(self, which)
        out = []
        linears = [[m for m in net if isinstance(m, nn.Linear)] for net in nets]
        for li in range(len(linears[0])):
            w = torch.stack([lins[li].weight.detach().t() for lins in linears])
            b = torch.stack([lins[li].bias.detach()[None] for lins in linears])
            out.append((w, b))
        return out
