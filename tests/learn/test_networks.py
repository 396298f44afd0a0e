"""The hand-written stacked-MLP forward/backward against autograd; ``StackedMLPNet`` and flat binding."""

from __future__ import annotations

import pytest
import torch

from swarmctl.learn.networks import (
    AgentNetwork,
    StackedMLP,
    StackedMLPNet,
    actor_spec,
    bind_to_flat_,
    critic_spec,
    num_parameters,
    transposed,
)


def _autograd_reference(spec: StackedMLP, flat: torch.Tensor, x: torch.Tensor, g_out: torch.Tensor):
    flat = flat.clone().requires_grad_(True)
    xin = x.clone().requires_grad_(True)
    h = xin
    layers = spec.views(flat)
    for li, (w, b) in enumerate(layers):
        h = torch.baddbmm(b, h, w)
        if li < len(layers) - 1:
            h = torch.relu(h)
    if spec.tanh_output:
        h = torch.tanh(h)
    (h * g_out).sum().backward()
    return h.detach(), flat.grad, xin.grad


@pytest.mark.parametrize(
    "spec", [actor_spec(3, 12, [64, 32, 16]), critic_spec(3, 12, [64, 32, 32]), actor_spec(2, 6, [8])]
)
@pytest.mark.parametrize("use_workspace", [False, True])
def test_backward_matches_autograd(spec: StackedMLP, use_workspace: bool) -> None:
    gen = torch.Generator().manual_seed(3)
    flat = spec.init_(spec.new_flat(), gen)
    a, b = spec.num_agents, 17
    x = torch.randn(a, b, spec.sizes[0], generator=gen)
    g_out = torch.randn(a, b, spec.sizes[-1], generator=gen)
    y_ref, grad_ref, xgrad_ref = _autograd_reference(spec, flat, x, g_out)

    layers = spec.views(flat)
    ws = spec.workspace(b) if use_workspace else None
    y, acts = spec.forward(layers, x, ws)
    torch.testing.assert_close(y, y_ref, atol=1e-6, rtol=1e-5)
    grad = spec.new_flat()
    g_pre = g_out * (1 - y * y) if spec.tanh_output else g_out
    # Ask for the gradient w.r.t. input columns 1..2 only, as the actor step does for the own action.
    w0t = layers[0][0][:, 1:3, :].transpose(1, 2)
    acts_t = ws.acts_t if ws is not None else None
    xg = spec.backward(transposed(layers), acts, g_pre, spec.views(grad), input_weight_t=w0t, acts_t=acts_t)
    torch.testing.assert_close(grad, grad_ref, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(xg, xgrad_ref[:, :, 1:3], atol=1e-5, rtol=1e-4)


def test_views_share_memory_and_reject_wrong_size() -> None:
    spec = critic_spec(3, 12, [64, 32, 32])
    flat = spec.new_flat()
    (w0, b0), *_ = spec.views(flat)
    assert w0.shape == (3, 18, 64) and b0.shape == (3, 1, 64)
    w0[1, 2, 3] = 7.0
    assert float(flat[1 * 18 * 64 + 2 * 64 + 3]) == 7.0
    assert spec.num_params == 3 * (18 * 64 + 64 + 64 * 32 + 32 + 32 * 32 + 32 + 32 + 1)
    with pytest.raises(ValueError, match="expected"):
        spec.views(torch.zeros(5))


def test_init_matches_linear_bounds() -> None:
    spec = actor_spec(3, 12, [64, 32, 16])
    flat = spec.init_(spec.new_flat(), torch.Generator().manual_seed(0))
    for w, b in spec.views(flat):
        bound = 1.0 / w.shape[1] ** 0.5
        assert float(w.abs().max()) <= bound and float(b.abs().max()) <= bound
        assert float(w.std()) > bound / 3  # actually random, not zeros


@pytest.mark.parametrize("spec", [actor_spec(3, 12, [64, 32, 16]), critic_spec(2, 8, [8])])
def test_stacked_mlp_net_is_the_spec_in_its_flat_layout(spec: StackedMLP) -> None:
    net = StackedMLPNet(spec, torch.Generator().manual_seed(4))
    assert isinstance(net, AgentNetwork)
    flat = spec.init_(spec.new_flat(), torch.Generator().manual_seed(4))
    # parameters() in order are exactly the spec's flat buffer: checkpoints and export rely on it.
    assert num_parameters(net) == spec.num_params
    torch.testing.assert_close(torch.cat([p.detach().reshape(-1) for p in net.parameters()]), flat, rtol=0, atol=0)
    x = torch.randn(spec.num_agents, 5, spec.sizes[0], generator=torch.Generator().manual_seed(5))
    ws = spec.workspace(5)
    spec.forward(spec.views(flat), x, ws)
    # The module's output is the last layer before any tanh (the learner applies an actor's tanh).
    torch.testing.assert_close(net(x), ws.outs[-1], rtol=0, atol=0)


def test_bind_to_flat_makes_parameters_views_that_autograd_still_fills() -> None:
    net = StackedMLPNet(actor_spec(2, 6, [8]), torch.Generator().manual_seed(0))
    before = [p.detach().clone() for p in net.parameters()]
    flat = torch.zeros(num_parameters(net))
    bind_to_flat_(net, flat)
    for p, q in zip(net.parameters(), before, strict=True):
        torch.testing.assert_close(p.detach(), q, rtol=0, atol=0)
    flat.add_(1.0)  # an in-place write to the buffer is a write to the parameters
    torch.testing.assert_close(next(net.parameters()).detach(), before[0] + 1.0)
    net(torch.randn(2, 3, 6)).sum().backward()
    assert all(p.is_leaf and p.grad is not None for p in net.parameters())
    with pytest.raises(ValueError, match="expected"):
        bind_to_flat_(net, torch.zeros(3))
