"""The hand-written stacked-MLP forward/backward against autograd."""

from __future__ import annotations

import pytest
import torch

from swarmctl.learn.networks import StackedMLP, actor_spec, critic_spec, transposed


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
