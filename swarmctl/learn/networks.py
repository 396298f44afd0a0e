"""Agent-batched MLPs with hand-written forward and backward passes.

MADDPG's networks are tiny (the paper: actors [12, 64, 32, 16, 2], critics [18, 64, 32, 32, 1]) and there is one
per agent, so a naive implementation spends its time dispatching hundreds of small ops per update. Here the A
agents' networks of one kind are *stacked*: layer l's weights are one tensor ``(A, in, out)`` and every layer is a
single ``torch.baddbmm`` over all agents at once. The parameters of one network kind live in one flat float32
buffer; the layer tensors are views into it, so Adam and the soft target update are one or two ops on a flat
tensor (see ``swarmctl.learn.maddpg``).

The backward pass is written out by hand (ReLU hidden layers, optional tanh output): for tiny MLPs this costs
fewer ops than autograd and needs no graph bookkeeping. Forward passes can write their activations into a
preallocated ``Workspace`` whose transposed views are made once, which saves allocations and view ops in the
hot loop. ``tests/learn`` checks the maths against autograd and against a per-agent ``nn.Linear`` reference.

Layout conventions (batch-first over agents): activations are ``(A, B, features)``; weights ``(A, in, out)``
(so ``y = x @ W + b``, the transpose of ``nn.Linear.weight``); biases ``(A, 1, out)``.

The hand-written passes fit this one architecture only. The learner takes any network meeting the
``AgentNetwork`` protocol and trains it with autograd; ``StackedMLPNet`` is the plain MLP as such a network
(the learner's default), and only for it does the learner switch to the hand-written passes.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch
from torch import nn

Layer = tuple[torch.Tensor, torch.Tensor]
"""One layer's (weight ``(A, in, out)``, bias ``(A, 1, out)``), views into a flat buffer."""


@dataclass(frozen=True)
class StackedMLP:
    """The shape of A stacked MLPs: ``sizes = [in, hidden..., out]``, ReLU between layers.

    Attributes:
        num_agents: A, the number of stacked networks.
        sizes: layer widths, input first.
        tanh_output: apply tanh to the output (actors); False gives a linear output (critics).
    """

    num_agents: int
    sizes: tuple[int, ...]
    tanh_output: bool

    @property
    def num_layers(self) -> int:
        """Number of linear layers."""
        return len(self.sizes) - 1

    @property
    def params_per_agent(self) -> int:
        """Weights plus biases of one agent's network."""
        return sum(i * o + o for i, o in zip(self.sizes[:-1], self.sizes[1:], strict=True))

    @property
    def num_params(self) -> int:
        """Length of the flat parameter buffer for all A networks."""
        return self.num_agents * self.params_per_agent

    def new_flat(self) -> torch.Tensor:
        """A zeroed float32 flat buffer of ``num_params`` elements."""
        return torch.zeros(self.num_params, dtype=torch.float32)

    def views(self, flat: torch.Tensor) -> list[Layer]:
        """Split a flat buffer into per-layer (W, b) views (no copies; writes go through to ``flat``).

        Layer l occupies one contiguous chunk: all agents' weights ``(A, in, out)`` then all biases ``(A, 1, out)``.

        Shapes:
            flat: (num_params,). Returns [(W (A, in, out), b (A, 1, out)), ...] per layer.
        """
        if flat.shape != (self.num_params,):
            raise ValueError(f"flat buffer has shape {tuple(flat.shape)}, expected ({self.num_params},)")
        a = self.num_agents
        out: list[Layer] = []
        offset = 0
        for i, o in zip(self.sizes[:-1], self.sizes[1:], strict=True):
            w = flat[offset : offset + a * i * o].view(a, i, o)
            offset += a * i * o
            b = flat[offset : offset + a * o].view(a, 1, o)
            offset += a * o
            out.append((w, b))
        return out

    def init_(self, flat: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """Fill ``flat`` in place with ``nn.Linear``'s default init: W, b ~ U(-1/sqrt(in), 1/sqrt(in)).

        Returns ``flat``.
        """
        for w, b in self.views(flat):
            bound = 1.0 / math.sqrt(w.shape[1])
            w.uniform_(-bound, bound, generator=generator)
            b.uniform_(-bound, bound, generator=generator)
        return flat

    def workspace(self, batch_size: int) -> Workspace:
        """Preallocated activations for one forward pass over ``batch_size`` samples."""
        return Workspace(self, batch_size)

    def forward(
        self, layers: list[Layer], x: torch.Tensor, ws: Workspace | None = None
    ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Run all A networks on their inputs.

        Args:
            layers: ``views(flat)`` of the parameters to use.
            x: the input of every network.
            ws: if given, every layer's output is written into it (no allocation); the returned tensors are
                then views of ``ws`` and are overwritten by the next forward pass into the same workspace.
                With a tanh output, ``ws.outs[-1]`` keeps the pre-activation and ``ws.y`` the output.

        Returns:
            The output, and the saved activations ``[x, h_1, ..., h_{L-1}]`` (each layer's input) that
            ``backward`` needs.

        Shapes:
            x: (A, B, sizes[0]) (an expanded, stride-0 view is fine). Returns (A, B, sizes[-1]) and a list of
            (A, B, sizes[l]).
        """
        h = x
        last = len(layers) - 1
        if ws is None:
            acts = [x]
            for li, (w, b) in enumerate(layers):
                h = torch.baddbmm(b, h, w)
                if li < last:
                    h = torch.relu_(h)
                    acts.append(h)
        else:
            for li, (w, b) in enumerate(layers):
                h = torch.baddbmm(b, h, w, out=ws.outs[li])
                if li < last:
                    torch.relu_(h)
            acts = [x, *ws.outs[:-1]]
        if self.tanh_output:
            # Not in place: the pre-activation stays available (``ws.outs[-1]``) for the actor regulariser.
            h = torch.tanh(h) if ws is None else torch.tanh(h, out=ws.y)
        return h, acts

    def backward(
        self,
        weights_t: list[torch.Tensor],
        acts: list[torch.Tensor],
        grad_pre_out: torch.Tensor,
        grads: list[Layer] | None,
        input_weight_t: torch.Tensor | None = None,
        acts_t: Sequence[torch.Tensor | None] | None = None,
    ) -> torch.Tensor | None:
        """Backpropagate a gradient given at the output layer's pre-activation.

        Args:
            weights_t: every layer's weight transposed, ``W.transpose(1, 2)`` (``transposed(layers)``).
            acts: the activations ``forward`` returned.
            grad_pre_out: dLoss/d(pre-activation of the last layer) (for tanh outputs the caller applies
                the tanh derivative ``1 - y^2`` first; for linear outputs it is dLoss/dy).
            grads: where to write dLoss/dW and dLoss/db (views of a flat gradient buffer, overwritten), or None
                to skip parameter gradients (used when only the input gradient is wanted).
            input_weight_t: if given, also return ``g_1 @ input_weight_t``, the gradient with respect to the
                input columns selected by it (a transposed slice of layer 0's weight, ``(A, out_0, k)``).
            acts_t: ``acts`` already transposed (``Workspace.acts_t``), to save the view ops; optional.

        Returns:
            The selected input gradient ``(A, B, k)``, or None.

        Shapes:
            grad_pre_out: (A, B, sizes[-1]).
        """
        g = grad_pre_out
        for li in range(len(weights_t) - 1, -1, -1):
            if grads is not None:
                gw, gb = grads[li]
                at = acts_t[li] if acts_t is not None else None
                if at is None:
                    at = acts[li].transpose(1, 2)
                torch.bmm(at, g, out=gw)
                torch.sum(g, dim=1, keepdim=True, out=gb)
            if li > 0:
                g = torch.ops.aten.threshold_backward(torch.bmm(g, weights_t[li]), acts[li], 0.0)
        if input_weight_t is not None:
            return torch.bmm(g, input_weight_t)
        return None


def transposed(layers: list[Layer]) -> list[torch.Tensor]:
    """Every layer's ``W.transpose(1, 2)`` (views, so they follow in-place parameter updates)."""
    return [w.transpose(1, 2) for w, _ in layers]


class Workspace:
    """Preallocated per-layer outputs of one stacked forward pass, and their transposed views.

    Attributes:
        outs: layer l's output ``(A, B, sizes[l+1])`` (after ReLU for hidden layers; the last one before tanh).
        y: the tanh output ``(A, B, sizes[-1])`` (tanh-output networks only).
        acts_t: transposed views of the hidden activations, aligned with ``forward``'s ``acts``
            (``acts_t[0]`` is None: the input belongs to the caller).
    """

    def __init__(self, spec: StackedMLP, batch_size: int) -> None:
        a = spec.num_agents
        self.outs = [torch.empty(a, batch_size, o, dtype=torch.float32) for o in spec.sizes[1:]]
        self.y = torch.empty(a, batch_size, spec.sizes[-1], dtype=torch.float32)
        self.acts_t: list[torch.Tensor | None] = [None, *(h.transpose(1, 2) for h in self.outs[:-1])]


def actor_spec(
    num_agents: int, obs_dim: int, hidden: list[int] | tuple[int, ...], act_dim: int = 2
) -> StackedMLP:
    """The stacked actors: ``[obs_dim, *hidden, act_dim]`` with a tanh output (actions in [-1, 1])."""
    return StackedMLP(num_agents, (obs_dim, *hidden, act_dim), tanh_output=True)


def critic_spec(
    num_agents: int, joint_obs_dim: int, hidden: list[int] | tuple[int, ...], act_dim: int = 2
) -> StackedMLP:
    """The stacked centralized critics: ``[joint_obs_dim + A * act_dim, *hidden, 1]``, linear output."""
    return StackedMLP(num_agents, (joint_obs_dim + num_agents * act_dim, *hidden, 1), tanh_output=False)


@runtime_checkable
class AgentNetwork(Protocol):
    """What the learner needs of a network: A agents' networks of one kind, batched over agents.

    In practice an ``nn.Module`` (the learner deep-copies it for the target network). Its ``parameters()``
    are all it trains, soft-updates and checkpoints (module buffers such as BatchNorm statistics are not), and
    agent i's output must depend on agent i's input rows only. The learner minimises the sum of the per-agent
    losses. With no parameter shared between agents (``StackedMLPNet``) that is each agent's own loss for its
    own weights; with weights shared by every agent (``swarmctl.learn.deepsets``) its gradient is the sum of the
    agents' gradients, which is the right gradient for the shared weights (each agent's actor loss still
    reaches the actor only through that agent's own action: the others' come from the buffer).
    A network whose shapes do not depend on A may be given batches of any drone count (the autograd path).

    - Actor: ``obs (A, B, obs_dim) -> z (A, B, act_dim)``, the action *before* the tanh. The learner applies
      the tanh (actions in [-1, 1]) itself, because its regulariser penalises ``z``.
    - Critic: ``[x, a_1..a_N] (A, B, joint_obs_dim + A * act_dim) -> Q (A, B, 1)``.

    Inputs may be expanded (stride-0) views; a network must not write to them.
    """

    def __call__(self, x: torch.Tensor) -> torch.Tensor: ...

    def parameters(self, recurse: bool = True) -> Iterator[nn.Parameter]: ...


class StackedMLPNet(nn.Module):
    """``StackedMLP`` as an ``AgentNetwork``: the learner's default network and the one with a fast path.

    The parameters are registered layer by layer, weight then bias, in ``StackedMLP.views``' layout, so the
    flat buffer of ``parameters()`` in order is exactly ``spec``'s flat buffer (checkpoints depend on it).
    ``forward`` returns the last linear layer's output; the tanh of an actor (``spec.tanh_output``) is left to
    the learner, as the protocol asks.

    Attributes:
        spec: the stacked shapes.
    """

    def __init__(self, spec: StackedMLP, generator: torch.Generator | None = None) -> None:
        """Build the layers, initialised with ``spec.init_`` from ``generator`` (zeros without one)."""
        super().__init__()
        self.spec = spec
        flat = spec.new_flat()
        if generator is not None:
            spec.init_(flat, generator)
        for li, (w, b) in enumerate(spec.views(flat)):
            self.register_parameter(f"weight_{li}", nn.Parameter(w.clone()))
            self.register_parameter(f"bias_{li}", nn.Parameter(b.clone()))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Every agent's network on its inputs, ReLU between layers, no output activation.

        Shapes:
            x: (A, B, sizes[0]). Returns (A, B, sizes[-1]).
        """
        h = x
        last = self.spec.num_layers - 1
        for li in range(self.spec.num_layers):
            h = torch.baddbmm(getattr(self, f"bias_{li}"), h, getattr(self, f"weight_{li}"))
            if li < last:
                h = torch.relu(h)
        return h


def num_parameters(net: AgentNetwork) -> int:
    """Total number of elements of ``net.parameters()``."""
    return sum(p.numel() for p in net.parameters())


def bind_to_flat_(net: AgentNetwork, flat: torch.Tensor) -> None:
    """Copy ``net``'s parameters into ``flat``, in ``parameters()`` order, and make them views of it.

    Afterwards in-place writes to ``flat`` (Adam, the soft target update, loading a checkpoint) are the
    network's parameters, and the parameters stay leaves that autograd fills ``.grad`` of.

    Shapes:
        flat: (num_parameters(net),).
    """
    if flat.shape != (num_parameters(net),):
        raise ValueError(f"flat buffer has shape {tuple(flat.shape)}, expected ({num_parameters(net)},)")
    offset = 0
    for p in net.parameters():
        view = flat[offset : offset + p.numel()].view_as(p)
        view.copy_(p.detach())
        p.data = view
        offset += p.numel()
