"""The generalist's networks: one actor and one critic shared by every drone, pooled over neighbour slots.

Both read the ``neighbours`` observation (``swarmctl.sim.observations``): a drone's own ``[dx, dy, vx, vy]``
(+ its last command) and K neighbour slots, each ``[rel x, rel y, rel vx, rel vy]`` (+ that neighbour's last
command) with a valid flag. They are deep sets (Zaheer et al. 2017):

- ``SharedDeepSetsActor``: ``phi`` (an MLP, ReLU after every layer) encodes every slot, the encodings are pooled
  by a masked mean and a masked max over the valid slots, and ``rho`` (an MLP) maps ``[own, mean, max]`` to the
  action before the tanh. The same weights act for every drone, so the actors are permutation-equivariant over
  drones and invariant to the order of the slots, and the input size does not depend on the drone count N.
- ``SharedPooledCritic``: centralised, as MADDPG's critic, but its size does not grow with N. Critic i sees drone
  i's observation, its action, and for each of its K neighbour slots that neighbour's stored action (looked up
  through the neighbour indices the critic vector ends with, ``neighbour_joint``): ``phi_c`` encodes
  ``[slot, action of the slot's drone]``, the encodings are pooled as in the actor, and ``rho_c`` maps
  ``[own, own action, mean, max]`` to Q.

Both meet ``swarmctl.learn.networks.AgentNetwork`` for any A: ``(A, B, D) -> (A, B, 2)`` and
``(A, B, A(D + K) + 2A) -> (A, B, 1)``. Their parameters are shared between agents; the learner's summed
per-agent loss is then the parameter-sharing objective, whose gradient is the sum of every agent's gradient.

An empty slot (valid 0) contributes nothing: its encoding is masked out of the mean and the max, and a drone with
no valid slot (N = 1) pools zeros.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from swarmctl.sim.observations import joint_obs_dim, neighbour_columns, obs_dim

ACT_DIM = 2


def mlp(sizes: Sequence[int], relu_last: bool) -> nn.Sequential:
    """``nn.Linear`` layers of widths ``sizes`` (input first), ReLU between them (and after the last with
    ``relu_last``)."""
    layers: list[nn.Module] = []
    for li, (i, o) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Linear(i, o))
        if li < len(sizes) - 2 or relu_last:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def masked_pool(h: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``[mean, max]`` of the slot encodings over the valid slots (zeros where no slot is valid).

    Shapes:
        h: (..., K, H); valid: (..., K) in {0, 1}. Returns (..., 2H).
    """
    v = valid.unsqueeze(-1)
    count = v.sum(dim=-2)
    mean = (h * v).sum(dim=-2) / count.clamp(min=1.0)
    # encodings are >= 0 (ReLU), so zeroing the empty slots leaves the max over the valid ones (0 if none)
    peak = (h * v).amax(dim=-2)
    return torch.cat([mean, peak], dim=-1)


class _Columns(nn.Module):
    """The neighbour layout's column indices as (non-trained, non-saved) buffers."""

    def __init__(self, neighbours: int, last_command: bool) -> None:
        super().__init__()
        own, slots = neighbour_columns(neighbours, last_command)
        self.neighbours = neighbours
        self.last_command = last_command
        self.obs_dim = obs_dim("neighbours", 1, last_command, neighbours)
        self.own_dim = int(own.shape[0])
        self.slot_dim = int(slots.shape[1]) - 1  # without the valid flag
        # plain tensor attributes (CPU only, never trained or saved), typed for mypy
        self.own_cols: torch.Tensor = torch.as_tensor(own, dtype=torch.int64)
        self.slot_cols: torch.Tensor = torch.as_tensor(slots[:, :-1].reshape(-1), dtype=torch.int64)
        self.valid_cols: torch.Tensor = torch.as_tensor(slots[:, -1], dtype=torch.int64)

    def split(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Own features, slot features and valid flags of observations.

        Shapes:
            x: (..., D). Returns (..., own_dim), (..., K, slot_dim), (..., K).
        """
        own = x.index_select(-1, self.own_cols)
        slots = x.index_select(-1, self.slot_cols).unflatten(-1, (self.neighbours, self.slot_dim))
        valid = x.index_select(-1, self.valid_cols)
        return own, slots, valid


class SharedDeepSetsActor(nn.Module):
    """One deep-sets actor for every drone: ``rho([own, pool(phi(slot))])``, the action before the tanh.

    Attributes:
        phi_sizes: the slot encoder's widths, ``[slot_dim, *phi_hidden]``.
        rho_sizes: the head's widths, ``[own_dim + 2 phi_hidden[-1], *hidden, 2]``.
    """

    def __init__(self, neighbours: int, last_command: bool, phi_hidden: Sequence[int], hidden: Sequence[int],
                 generator: torch.Generator | None = None) -> None:
        """Build the layers (``nn.Linear``'s init, drawn from ``generator`` when given)."""
        super().__init__()
        self.cols = _Columns(neighbours, last_command)
        self.phi_sizes = (self.cols.slot_dim, *phi_hidden)
        self.rho_sizes = (self.cols.own_dim + 2 * phi_hidden[-1], *hidden, ACT_DIM)
        self.phi = mlp(self.phi_sizes, relu_last=True)
        self.rho = mlp(self.rho_sizes, relu_last=False)
        if generator is not None:
            _init_(self, generator)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Every drone's pre-tanh action from its own observation.

        Shapes:
            x: (A, B, D) (any A). Returns (A, B, 2).
        """
        own, slots, valid = self.cols.split(x)
        pooled = masked_pool(self.phi(slots), valid)
        out: torch.Tensor = self.rho(torch.cat([own, pooled], dim=-1))
        return out


class SharedPooledCritic(nn.Module):
    """One centralised critic for every drone, pooled over its K neighbour slots (see the module docstring).

    Attributes:
        phi_sizes: ``[slot_dim + 2, *phi_hidden]``; rho_sizes: ``[own_dim + 2 + 2 phi_hidden[-1], *hidden, 1]``.
    """

    def __init__(self, neighbours: int, last_command: bool, phi_hidden: Sequence[int], hidden: Sequence[int],
                 generator: torch.Generator | None = None) -> None:
        super().__init__()
        self.cols = _Columns(neighbours, last_command)
        self.phi_sizes = (self.cols.slot_dim + ACT_DIM, *phi_hidden)
        self.rho_sizes = (self.cols.own_dim + ACT_DIM + 2 * phi_hidden[-1], *hidden, 1)
        self.phi = mlp(self.phi_sizes, relu_last=True)
        self.rho = mlp(self.rho_sizes, relu_last=False)
        if generator is not None:
            _init_(self, generator)

    def num_agents_of(self, width: int) -> int:
        """A from the width of a critic input ``A (D + K) + 2A``."""
        per = self.cols.obs_dim + self.cols.neighbours + ACT_DIM
        if width % per:
            raise ValueError(f"critic input of width {width} is no whole number of drones of {per} values")
        return width // per

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Q of every drone: critic i reads row i's own observation and actions from the shared input.

        Shapes:
            x: (A, B, A (D + K) + 2A) (``[critic vector, a_1..a_A]``; may be an expanded view). Returns (A, B, 1).
        """
        a, b = x.shape[0], x.shape[1]
        if self.num_agents_of(x.shape[2]) != a:
            raise ValueError(f"critic input {tuple(x.shape)} is not for {a} drones")
        d, k = self.cols.obs_dim, self.cols.neighbours
        j = joint_obs_dim(a, self.cols.last_command, "neighbours", k)
        agent = torch.arange(a, device=x.device)
        obs_all = x[..., : a * d].unflatten(-1, (a, d))  # (A, B, A, D)
        own_obs = obs_all[agent, :, agent]  # (A, B, D): critic i's own drone i
        idx = x[..., a * d : j].unflatten(-1, (a, k))[agent, :, agent]  # (A, B, K), float, -1 = empty
        acts = x[..., j:].unflatten(-1, (a, ACT_DIM))  # (A, B, A, 2)
        own_act = acts[agent, :, agent]  # (A, B, 2)
        nbr = idx.round().long().clamp(min=0)  # (A, B, K)
        nbr_act = torch.gather(acts, 2, nbr.unsqueeze(-1).expand(a, b, k, ACT_DIM))  # (A, B, K, 2)
        own, slots, valid = self.cols.split(own_obs)
        nbr_act = nbr_act * valid.unsqueeze(-1)
        pooled = masked_pool(self.phi(torch.cat([slots, nbr_act], dim=-1)), valid)
        q: torch.Tensor = self.rho(torch.cat([own, own_act, pooled], dim=-1))
        return q


def _init_(net: nn.Module, generator: torch.Generator) -> None:
    """``nn.Linear``'s default init (U(-1/sqrt(in), 1/sqrt(in)) for weights and biases), from ``generator``."""
    for layer in net.modules():
        if isinstance(layer, nn.Linear):
            bound = 1.0 / layer.in_features**0.5
            with torch.no_grad():
                layer.weight.uniform_(-bound, bound, generator=generator)
                layer.bias.uniform_(-bound, bound, generator=generator)


def linear_layers(seq: nn.Sequential) -> list[nn.Linear]:
    """The ``nn.Linear`` layers of an ``mlp``, input first."""
    return [m for m in seq if isinstance(m, nn.Linear)]
