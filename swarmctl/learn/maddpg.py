"""MADDPG (Lowe et al. 2017) with agent-batched networks and hand-written gradients: losses and updates, no I/O.

One ``MADDPG.update(batch)`` is, for all agents i at once:

1. TD target with the target networks: ``y_i = r_i + gamma * (1 - terminated) * Q'_i(x', mu'_1(o'_1), ..,
   mu'_N(o'_N))``. ``terminated`` is true termination only (crash, success, boundary if the arena ends
   episodes); a time-limit truncation is stored as 0 and bootstrapped through.
2. Critic step: minimise ``mean_B (Q_i(x, a_1..a_N) - y_i)^2`` over the stored joint action (Adam).
3. Actor step, through the *updated* critic: minimise ``-mean_B Q_i(x, a_1..mu_i(o_i)..a_N)
   + actor_preact_l2 * mean(z_i^2)``, with agent i's action ``mu_i = tanh(z_i)`` from its actor and the other
   agents' actions from the buffer (Adam). Only actor i's weights move. The small penalty on the pre-tanh output
   ``z`` (as in OpenAI's MADDPG code) keeps the tanh out of saturation, where its gradient vanishes.
4. Soft target updates: ``theta' <- (1 - tau) theta' + tau theta``.

Per agent this is exactly the update of a straightforward per-agent loop (``benchmarks/reference_maddpg.py``,
critic then actor per agent); the tests check both give the same losses and weights. The networks of all agents
are stacked (``swarmctl.learn.networks``), every parameter set is one flat buffer, and Adam is applied to the
flat buffer the way ``torch.optim.Adam`` does it (same formula, same order of operations).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from swarmctl.learn.buffer import Batch
from swarmctl.learn.networks import StackedMLP, actor_spec, critic_spec, transposed


@dataclass(frozen=True)
class MADDPGConfig:
    """Plain numbers for the learner (built from ``TrainingSpec`` and the observation layout)."""

    num_agents: int
    obs_dim: int
    joint_obs_dim: int
    actor_hidden: tuple[int, ...] = (64, 32, 16)
    critic_hidden: tuple[int, ...] = (64, 32, 32)
    lr_actor: float = 5e-4
    lr_critic: float = 1e-3
    gamma: float = 0.85
    tau: float = 0.005
    batch_size: int = 64
    act_dim: int = 2
    actor_preact_l2: float = 1e-3
    adam_betas: tuple[float, float] = (0.9, 0.999)
    adam_eps: float = 1e-8

    @classmethod
    def from_mission(cls, mission, obs_dim: int, joint_obs_dim: int) -> MADDPGConfig:  # noqa: ANN001
        """The mission's ``training`` section, for an observation layout of ``obs_dim`` per actor."""
        t = mission.training
        return cls(
            num_agents=mission.n_drones,
            obs_dim=obs_dim,
            joint_obs_dim=joint_obs_dim,
            actor_hidden=tuple(t.actor_hidden),
            critic_hidden=tuple(t.critic_hidden),
            lr_actor=t.lr_actor,
            lr_critic=t.lr_critic,
            gamma=t.gamma,
            tau=t.tau,
            batch_size=t.batch_size,
            actor_preact_l2=t.actor_preact_l2,
        )


def _fused_adam_available() -> bool:
    """Whether this torch has the CPU fused Adam kernel (torch >= 2.4) and it agrees with the plain formula."""
    fn = getattr(torch, "_fused_adam_", None)
    if fn is None:
        return False
    try:
        p = torch.ones(4)
        fn(
            [p],
            [torch.ones(4)],
            [torch.zeros(4)],
            [torch.zeros(4)],
            [],
            [torch.ones(())],
            lr=0.1,
            beta1=0.9,
            beta2=0.999,
            weight_decay=0.0,
            eps=1e-8,
            amsgrad=False,
            maximize=False,
        )
    except (RuntimeError, TypeError, NotImplementedError):
        return False
    return bool(torch.allclose(p, torch.full((4,), 0.9), atol=1e-6))


class FlatAdam:
    """``torch.optim.Adam`` (no weight decay, no amsgrad) over one flat parameter tensor.

    Uses torch's fused CPU Adam kernel (one op) where available, else the same formula in 7 ops. Both follow
    ``torch.optim.Adam``'s single-tensor maths; the tests compare them with it.
    """

    fused_default: bool | None = None

    def __init__(
        self,
        params: torch.Tensor,
        lr: float,
        betas: tuple[float, float],
        eps: float,
        fused: bool | None = None,
    ) -> None:
        self.params = params
        self.lr = lr
        self.beta1, self.beta2 = betas
        self.eps = eps
        self.exp_avg = torch.zeros_like(params)
        self.exp_avg_sq = torch.zeros_like(params)
        self.step_t = torch.zeros((), dtype=torch.float32)
        if fused is None:
            if FlatAdam.fused_default is None:
                FlatAdam.fused_default = _fused_adam_available()
            fused = FlatAdam.fused_default
        self.fused = fused
        self._lists = ([params], None, [self.exp_avg], [self.exp_avg_sq], [], [self.step_t])

    @property
    def step_count(self) -> int:
        return int(self.step_t)

    def step(self, grad: torch.Tensor) -> None:
        """One Adam step with gradient ``grad`` (same shape as the parameters)."""
        self.step_t.add_(1.0)
        if self.fused:
            p, _, m, v, mx, st = self._lists
            torch._fused_adam_(
                p,
                [grad],
                m,
                v,
                mx,
                st,
                lr=self.lr,
                beta1=self.beta1,
                beta2=self.beta2,
                weight_decay=0.0,
                eps=self.eps,
                amsgrad=False,
                maximize=False,
            )
            return
        n = int(self.step_t)
        bc1 = 1.0 - self.beta1**n
        bc2_sqrt = math.sqrt(1.0 - self.beta2**n)
        self.exp_avg.lerp_(grad, 1.0 - self.beta1)
        self.exp_avg_sq.mul_(self.beta2).addcmul_(grad, grad, value=1.0 - self.beta2)
        denom = torch.sqrt(self.exp_avg_sq).div_(bc2_sqrt).add_(self.eps)
        self.params.addcdiv_(self.exp_avg, denom, value=-self.lr / bc1)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {
            "exp_avg": self.exp_avg.clone(),
            "exp_avg_sq": self.exp_avg_sq.clone(),
            "step": self.step_t.clone(),
        }

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.exp_avg.copy_(state["exp_avg"])
        self.exp_avg_sq.copy_(state["exp_avg_sq"])
        self.step_t.copy_(state["step"])


class MADDPG:
    """Actors, centralized critics, their targets and Adam states for A agents, as flat float32 buffers.

    The online actors and critics share one flat buffer (``params``), and so do their targets (``targets``),
    so the soft update is one ``lerp_``. ``actor_params``/``critic_params`` (and the target ones) are views.

    Attributes:
        actor, critic: the stacked network shapes.
        actor_params, critic_params, actor_target, critic_target: flat parameter views.
    """

    def __init__(self, cfg: MADDPGConfig, seed: int = 0, fused_adam: bool | None = None) -> None:
        self.cfg = cfg
        a = cfg.num_agents
        self.actor: StackedMLP = actor_spec(a, cfg.obs_dim, cfg.actor_hidden, cfg.act_dim)
        self.critic: StackedMLP = critic_spec(a, cfg.joint_obs_dim, cfg.critic_hidden, cfg.act_dim)
        na, nc = self.actor.num_params, self.critic.num_params
        self.params = torch.zeros(na + nc, dtype=torch.float32)
        self.targets = torch.zeros(na + nc, dtype=torch.float32)
        self.actor_params, self.critic_params = self.params[:na], self.params[na:]
        self.actor_target, self.critic_target = self.targets[:na], self.targets[na:]
        gen = torch.Generator().manual_seed(seed)
        self.actor.init_(self.actor_params, gen)
        self.critic.init_(self.critic_params, gen)
        self.targets.copy_(self.params)
        self.actor_grad = self.actor.new_flat()
        self.critic_grad = self.critic.new_flat()
        self.actor_opt = FlatAdam(self.actor_params, cfg.lr_actor, cfg.adam_betas, cfg.adam_eps, fused_adam)
        self.critic_opt = FlatAdam(
            self.critic_params, cfg.lr_critic, cfg.adam_betas, cfg.adam_eps, fused_adam
        )
        self._bind_views()

    def _bind_views(self) -> None:
        """Precompute every view and workspace once: parameters are updated in place, so views stay valid."""
        a, j, k, b = self.cfg.num_agents, self.cfg.joint_obs_dim, self.cfg.act_dim, self.cfg.batch_size
        self._actor_l = self.actor.views(self.actor_params)
        self._critic_l = self.critic.views(self.critic_params)
        self._actor_t = self.actor.views(self.actor_target)
        self._critic_t = self.critic.views(self.critic_target)
        self._actor_g = self.actor.views(self.actor_grad)
        self._critic_g = self.critic.views(self.critic_grad)
        self._actor_wt = transposed(self._actor_l)
        self._critic_wt = transposed(self._critic_l)
        # Critic i's first-layer rows for agent i's own action, transposed: (A, hidden_0, act_dim). A view.
        w0 = self._critic_l[0][0]
        own = torch.diagonal(w0[:, j:, :].view(a, a, k, w0.shape[2]), dim1=0, dim2=1)  # (k, h0, A)
        self._own_action_w_t = own.permute(2, 1, 0)
        self._grad_q_actor = torch.full((a, b, 1), -1.0 / b)
        # d/d(pre) of actor_preact_l2 * mean_{B, k}(pre^2), per agent
        self._preact_coef = 2.0 * self.cfg.actor_preact_l2 / (b * k)
        # Workspaces: one per forward pass whose activations are used later in the same update.
        self._ws_actor_target = self.actor.workspace(b)
        self._ws_actor = self.actor.workspace(b)
        self._ws_critic_target = self.critic.workspace(b)
        self._ws_critic = self.critic.workspace(b)
        self._ws_critic_pi = self.critic.workspace(b)
        # The actor step's critic input: [x, a_1..a_N] per critic i, with a_i overwritten by mu_i(o_i).
        self._pi_input = torch.zeros(a, b, j + a * k, dtype=torch.float32)
        own_slot = torch.diagonal(self._pi_input[:, :, j:].view(a, b, a, k), dim1=0, dim2=2)  # (B, k, A)
        self._pi_own_actions = own_slot.permute(2, 0, 1)  # (A, B, k) view into _pi_input

    # ---------------------------------------------------------------- acting
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions of the online actors (no noise).

        Shapes:
            obs: (E, A, obs_dim). Returns (E, A, 2) float32 in [-1, 1].
        """
        x = torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32)).transpose(0, 1)
        y, _ = self.actor.forward(self._actor_l, x)
        return y.transpose(0, 1).numpy()

    # ---------------------------------------------------------------- learning
    def target_values(self, batch: Batch) -> torch.Tensor:
        """TD targets ``y_i = r_i + gamma * (1 - terminated) * Q'_i(x', mu'(o'))``.

        Writes the target actions into ``batch.next_actions_slot``.

        Shapes:
            Returns (A, B, 1).
        """
        next_a, _ = self.actor.forward(self._actor_t, batch.next_obs, self._ws_actor_target)  # (A, B, 2)
        batch.next_actions_slot.copy_(next_a)
        next_q, _ = self.critic.forward(self._critic_t, batch.next_critic_input, self._ws_critic_target)
        # not_terminated = 1 - terminated: zero bootstrap through termination only, full through truncation.
        return torch.addcmul(batch.rewards, next_q, batch.not_terminated, value=self.cfg.gamma)

    def update(self, batch: Batch, with_losses: bool = True) -> tuple[torch.Tensor, torch.Tensor] | None:
        """One full MADDPG update of every agent (critics, then actors through the updated critics, then targets).

        Args:
            batch: a sampled minibatch of ``cfg.batch_size`` rows (``ReplayBuffer.sample_into``).
            with_losses: also return the losses (two extra reductions each); the trainer asks now and then.

        Returns:
            (critic_loss, actor_loss): scalars, each the mean over agents of the per-agent loss; or None.
        """
        b = batch.batch_size
        if b != self.cfg.batch_size:
            raise ValueError(
                f"batch of {b} transitions, the learner was built for batch_size={self.cfg.batch_size}"
            )
        y = self.target_values(batch)

        # Critic step.
        q, cacts = self.critic.forward(self._critic_l, batch.critic_input, self._ws_critic)
        diff = q.sub_(y)
        critic_loss = diff.square().mean() if with_losses else None
        acts_t = [batch.critic_input_t, *self._ws_critic.acts_t[1:]]
        self.critic.backward(self._critic_wt, cacts, diff.mul_(2.0 / b), self._critic_g, acts_t=acts_t)
        self.critic_opt.step(self.critic_grad)

        # Actor step through the updated critics: agent i's own action from its actor, the others' from the buffer.
        mu, aacts = self.actor.forward(self._actor_l, batch.obs, self._ws_actor)  # (A, B, 2)
        self._pi_input.copy_(batch.critic_input)
        self._pi_own_actions.copy_(mu)
        qa, qacts = self.critic.forward(self._critic_l, self._pi_input, self._ws_critic_pi)
        actor_loss = qa.mean().neg() if with_losses else None
        if with_losses and self.cfg.actor_preact_l2:
            actor_loss = actor_loss + self.cfg.actor_preact_l2 * self._ws_actor.outs[-1].square().mean()
        grad_a = self.critic.backward(self._critic_wt, qacts, self._grad_q_actor, None, self._own_action_w_t)
        grad_pre = torch.addcmul(grad_a, grad_a, mu.square(), value=-1.0)  # tanh' = 1 - mu^2
        if self._preact_coef:
            grad_pre.add_(self._ws_actor.outs[-1], alpha=self._preact_coef)
        acts_t = [batch.obs_t, *self._ws_actor.acts_t[1:]]
        self.actor.backward(self._actor_wt, aacts, grad_pre, self._actor_g, acts_t=acts_t)
        self.actor_opt.step(self.actor_grad)

        # Soft target updates, actors and critics in one op.
        self.targets.lerp_(self.params, self.cfg.tau)
        if with_losses:
            return critic_loss, actor_loss
        return None

    # ---------------------------------------------------------------- state
    def state_dict(self) -> dict[str, object]:
        """Every tensor needed to continue training bit-for-bit (plain tensors: weights-only loadable)."""
        return {
            "actor_params": self.actor_params.clone(),
            "critic_params": self.critic_params.clone(),
            "actor_target": self.actor_target.clone(),
            "critic_target": self.critic_target.clone(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore ``state_dict()``; shapes must match (raises ValueError otherwise)."""
        for name in ("actor_params", "critic_params", "actor_target", "critic_target"):
            dst: torch.Tensor = getattr(self, name)
            src = state[name]
            if not isinstance(src, torch.Tensor) or src.shape != dst.shape:
                got = tuple(src.shape) if isinstance(src, torch.Tensor) else type(src).__name__
                raise ValueError(f"{name} has shape {got}, this learner needs {tuple(dst.shape)}")
            dst.copy_(src)
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])

    def actor_layers_numpy(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The online actors as numpy arrays: per layer (W (A, in, out), b (A, out)) float32 copies."""
        return [(w.numpy().copy(), b[:, 0, :].numpy().copy()) for w, b in self._actor_l]


class NoiseSchedule:
    """Exploration sigma per episode of a stage: linear from ``sigma_start`` to ``sigma_end`` over
    ``decay_episodes``, then constant."""

    def __init__(self, sigma_start: float, sigma_end: float, decay_episodes: int) -> None:
        self.sigma_start = sigma_start
        self.sigma_end = sigma_end
        self.decay_episodes = max(1, decay_episodes)

    def sigma(self, episode_in_stage: int) -> float:
        frac = min(1.0, max(0, episode_in_stage) / self.decay_episodes)
        return self.sigma_start + frac * (self.sigma_end - self.sigma_start)


class ExplorationNoise:
    """Gaussian (independent per step) or Ornstein-Uhlenbeck noise on the actions, per env and drone.

    OU: ``n <- n - theta * n + sigma * N(0, 1)`` each step, reset to 0 when an env's episode ends.

    Shapes:
        sample(...) returns (E, A, act_dim); reset(mask) takes (E,) bool.
    """

    def __init__(
        self, kind: str, shape: tuple[int, int, int], theta: float, rng: np.random.Generator
    ) -> None:
        if kind not in ("gaussian", "ou"):
            raise ValueError(f"unknown noise kind {kind!r}")
        self.kind = kind
        self.theta = theta
        self.rng = rng
        self.state = np.zeros(shape, dtype=np.float32)

    def sample(self, sigma: float) -> np.ndarray:
        w = self.rng.standard_normal(self.state.shape).astype(np.float32)
        if self.kind == "gaussian":
            return sigma * w
        self.state += -self.theta * self.state + sigma * w
        return self.state.copy()

    def reset(self, mask: np.ndarray) -> None:
        self.state[np.asarray(mask, dtype=bool)] = 0.0


def noisy_actions(actions: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """Add exploration noise and clip to the action box [-1, 1].

    Shapes:
        actions, noise: (E, A, 2). Returns (E, A, 2).
    """
    return np.clip(actions + noise, -1.0, 1.0)
