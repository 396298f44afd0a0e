"""MADDPG (Lowe et al. 2017) with agent-batched networks and hand-written gradients: losses and updates, no I/O.

One ``MADDPG.update(batch)`` is, for all agents i at once:

1. TD target with the target networks: ``y_i = r_i + gamma * (1 - terminated) * Q'_i(x', mu'_1(o'_1), ..,
   mu'_N(o'_N))``. ``terminated`` is true termination only (crash, success, boundary if the arena ends
   episodes); a time-limit truncation is stored as 0 and bootstrapped through. With ``target_noise_std`` > 0
   (TD3's target policy smoothing) each ``mu'_j(o'_j)`` is replaced by
   ``clip(mu'_j(o'_j) + clip(N(0, std^2), -c, c), -1, 1)``, the noise drawn from the learner's own generator
   (part of ``state_dict``, so a resumed run draws the same).
2. Critic step: minimise ``mean_B (Q_i(x, a_1..a_N) - y_i)^2`` over the stored joint action (Adam).
3. Actor step, through the *updated* critic: minimise ``-mean_B Q_i(x, a_1..mu_i(o_i)..a_N)
   + actor_preact_l2 * mean(z_i^2)``, with agent i's action ``mu_i = tanh(z_i)`` from its actor and the other
   agents' actions from the buffer (Adam). Only actor i's weights move. The small penalty on the pre-tanh output
   ``z`` (as in OpenAI's MADDPG code) keeps the tanh out of saturation, where its gradient vanishes.
   With ``caps_temporal`` / ``caps_spatial`` > 0 (CAPS, Mysore et al. 2021) the actor loss also gains
   ``caps_temporal * mean_B |mu_i(o_i) - mu_i(o'_i)| + caps_spatial * mean_B |mu_i(o_i) - mu_i(o_i + eps)|``,
   ``eps ~ N(0, caps_sigma^2)``; those terms run on the autograd path only. With ``bc_weight`` > 0 (settling by
   demonstration, ``swarmctl.learn.imitation``) it gains ``bc_weight * mean_B |Q_i| * mean_B w (mu_i - e_i)^2``,
   ``e_i`` the braked P-controller's action and ``w`` 1 within ``bc_radius_m`` of the drone's target (both paths).
4. Soft target updates: ``theta' <- (1 - tau) theta' + tau theta``.

Per agent this is exactly the update of a straightforward per-agent loop (``benchmarks/reference_maddpg.py``,
critic then actor per agent); the tests check both give the same losses and weights. The networks of all agents
are batched over agents (``swarmctl.learn.networks.AgentNetwork``) and every parameter set lives in one flat
buffer, so the soft update is one op and a checkpoint holds flat tensors.

Two implementations of the same update:

- autograd (any ``AgentNetwork``): ``loss.backward()`` and ``torch.optim.Adam``.
- hand-written (``StackedMLPNet`` actors and critics only, the default): the stacked MLPs' backward written out
  and Adam applied to the flat buffer the way ``torch.optim.Adam`` does it (same formula, same order of
  operations). Several times faster for the paper's tiny networks; the tests pin it to the autograd path.

``MADDPGConfig.fast_path`` chooses: None (default) takes the hand-written path whenever both networks are
``StackedMLPNet``, False always takes autograd, True insists on the hand-written path.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from swarmctl.learn.buffer import Batch
from swarmctl.learn.imitation import DemoParams, demo_targets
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
from swarmctl.safety.rules import SafetyParams
from swarmctl.sim.observations import FEATURES_PER_DRONE, own_command_column

if TYPE_CHECKING:
    from swarmctl.mission import Mission

TARGET_NOISE_SEED_OFFSET = 0x5EED
"""The target policy smoothing generator is seeded with the learner's seed plus this."""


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
    fast_path: bool | None = None
    """None: hand-written gradients when both networks are ``StackedMLPNet``; False: autograd; True: insist."""
    target_noise_std: float = 0.0
    """Target policy smoothing's noise standard deviation, normalized action units (0: off, the paper)."""
    target_noise_clip: float = 0.5
    """Its bound per action component."""
    caps_temporal: float = 0.0
    """CAPS's temporal smoothness weight (0: off): ``+ caps_temporal * mean_B |mu_i(o_i) - mu_i(o'_i)|``."""
    caps_spatial: float = 0.0
    """CAPS's spatial smoothness weight (0: off): ``+ caps_spatial * mean_B |mu_i(o_i) - mu_i(o_i + eps)|``."""
    caps_sigma: float = 0.1
    """The spatial term's noise ``eps ~ N(0, caps_sigma^2)``, observation units."""
    bc_weight: float = 0.0
    """Settling by demonstration's weight (0: off): ``+ bc_weight * mean_B |Q_i| * mean_B w (mu_i - e_i)^2``."""
    bc_shield_weight: float = 0.0
    """The shields' corrections' weight (0: off): the same term on the samples a shield corrected, toward the
    command it sent (``swarmctl.learn.imitation``; ``demo.shield_weight`` is this over ``bc_scale``)."""
    demo: DemoParams | None = None
    """The demonstrator and its radius (needed when ``bc_weight`` or ``bc_shield_weight`` > 0)."""

    @property
    def bc(self) -> bool:
        """Whether the demonstration term is on."""
        return self.bc_scale > 0.0

    @property
    def bc_scale(self) -> float:
        """The demonstration term's weight outside the per-sample ones: ``bc_weight``, or ``bc_shield_weight``
        where only the shields' corrections are demonstrated."""
        return self.bc_weight if self.bc_weight > 0.0 else self.bc_shield_weight

    @property
    def caps(self) -> bool:
        """Whether either CAPS term is on (the update then takes the autograd path)."""
        return self.caps_temporal > 0.0 or self.caps_spatial > 0.0

    @classmethod
    def from_mission(cls, mission: Mission, obs_dim: int, joint_obs_dim: int,
                     shield_preview: bool = True) -> MADDPGConfig:
        """The mission's ``training`` section, for an observation layout of ``obs_dim`` per actor.

        ``shield_preview`` False (a live world, which cannot say what it would have sent) turns the shields'
        noise-free corrections (``bc_shield_target`` ``policy`` or ``closing``) off; the rest stays."""
        t = mission.training
        shield_weight = t.bc_shield_weight if (shield_preview or t.bc_shield_target == "sent") else 0.0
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
            target_noise_std=t.target_noise_std,
            target_noise_clip=t.target_noise_clip,
            caps_temporal=t.caps_temporal,
            caps_spatial=t.caps_spatial,
            caps_sigma=t.caps_sigma,
            bc_weight=t.bc_weight,
            bc_shield_weight=shield_weight,
            demo=with_shield_demo(mission, shield_weight, DemoParams(
                max_speed_m_s=float(mission.dynamics.max_speed_m_s),
                kp_per_s=float(t.bc_kp_per_s),
                accel_m_s2=float(t.bc_brake_accel_m_s2),
                lag_s=float(t.bc_brake_lag_s),
                radius_m=math.inf if t.bc_radius_m is None else float(t.bc_radius_m),
                own_stride=FEATURES_PER_DRONE if mission.observation == "joint" else 0,
            )),
        )


def with_shield_demo(mission: Mission, shield_weight: float, demo: DemoParams) -> DemoParams:
    """``demo`` with the shields' corrections as ``training.bc_shield_*`` set them, at ``shield_weight`` (the
    mission's ``bc_shield_weight``, or 0 where they are off; ``demo`` unchanged then)."""
    t = mission.training
    if shield_weight <= 0:
        return demo
    scale = t.bc_weight if t.bc_weight > 0 else shield_weight
    offset, stride = own_command_column(mission.observation, mission.n_drones, mission.observation_neighbours)
    return dataclasses.replace(
        demo, demo_weight=float(t.bc_weight / scale), shield_weight=float(shield_weight / scale),
        command_offset=offset, command_stride=stride, slowed_only=bool(t.bc_shield_slowdowns_only),
        shield_target=str(t.bc_shield_target), shield_margin=float(t.bc_shield_margin),
        clamp_ratio=SafetyParams.from_mission(mission).max_speed_m_s / float(mission.dynamics.max_speed_m_s))


def mission_networks(mission: Mission, cfg: MADDPGConfig, seed: int) -> tuple[AgentNetwork, AgentNetwork] | None:
    """The networks ``training.network`` asks for: None for ``mlp`` (``MADDPG``'s default stacked MLPs), else
    the shared deep-sets actor and pooled critic (``swarmctl.learn.deepsets``), initialised from ``seed``."""
    t = mission.training
    if t.network == "mlp":
        return None
    from swarmctl.learn.deepsets import SharedDeepSetsActor, SharedPooledCritic

    gen = torch.Generator().manual_seed(seed)
    k, last = mission.observation_neighbours, mission.observation_last_command
    actor = SharedDeepSetsActor(k, last, t.phi_hidden, cfg.actor_hidden, gen)
    critic = SharedPooledCritic(k, last, t.phi_hidden, cfg.critic_hidden, gen)
    return actor, critic


def learner_for_mission(mission: Mission, obs_dim: int, joint_obs_dim: int, seed: int = 0,
                        shield_preview: bool = True) -> MADDPG:
    """The learner a mission trains: its ``training`` numbers and the networks ``training.network`` names
    (``shield_preview``: ``MADDPGConfig.from_mission``)."""
    cfg = MADDPGConfig.from_mission(mission, obs_dim, joint_obs_dim, shield_preview)
    nets = mission_networks(mission, cfg, seed)
    if nets is None:
        return MADDPG(cfg, seed=seed)
    return MADDPG(cfg, seed=seed, actor=nets[0], critic=nets[1])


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
        self._lists: tuple[list[torch.Tensor], None, list[torch.Tensor], list[torch.Tensor], list[torch.Tensor],
                           list[torch.Tensor]] = ([params], None, [self.exp_avg], [self.exp_avg_sq], [], [self.step_t])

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


class ModuleAdam:
    """``torch.optim.Adam`` over a network's parameters, its moments kept in two flat buffers.

    The moments are views of ``exp_avg``/``exp_avg_sq`` in ``parameters()`` order, so ``state_dict`` has
    ``FlatAdam``'s format and a checkpoint does not depend on which update path wrote it. Every parameter gets
    a zeroed gradient up front and ``zero_grad`` keeps it, so Adam steps every parameter every time (as
    ``FlatAdam`` does) even if a loss does not reach it.
    """

    def __init__(self, net: AgentNetwork, lr: float, betas: tuple[float, float], eps: float) -> None:
        params = list(net.parameters())
        n = num_parameters(net)
        self.exp_avg = torch.zeros(n, dtype=torch.float32)
        self.exp_avg_sq = torch.zeros(n, dtype=torch.float32)
        self.opt = torch.optim.Adam(params, lr=lr, betas=betas, eps=eps)
        self._steps: list[torch.Tensor] = []
        offset = 0
        for p in params:
            k = p.numel()
            p.grad = torch.zeros_like(p)
            step = torch.zeros((), dtype=torch.float32)
            # Seeding the state is what torch.optim.Adam's lazy init would do, with views instead of new tensors.
            self.opt.state[p] = {
                "step": step,
                "exp_avg": self.exp_avg[offset : offset + k].view_as(p),
                "exp_avg_sq": self.exp_avg_sq[offset : offset + k].view_as(p),
            }
            self._steps.append(step)
            offset += k

    def zero_grad(self) -> None:
        self.opt.zero_grad(set_to_none=False)

    def step(self) -> None:
        """One Adam step with the parameters' ``.grad``."""
        self.opt.step()

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {
            "exp_avg": self.exp_avg.clone(),
            "exp_avg_sq": self.exp_avg_sq.clone(),
            "step": self._steps[0].clone(),
        }

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.exp_avg.copy_(state["exp_avg"])
        self.exp_avg_sq.copy_(state["exp_avg_sq"])
        for step in self._steps:
            step.copy_(state["step"])


class MADDPG:
    """Actors, centralized critics, their targets and Adam states for A agents, parameters in flat buffers.

    The online actors and critics share one flat buffer (``params``), and so do their targets (``targets``),
    so the soft update is one ``lerp_``. ``actor_params``/``critic_params`` (and the target ones) are views,
    and the networks' parameters are views of them (``bind_to_flat_``).

    Attributes:
        actor_net, critic_net, actor_target_net, critic_target_net: the networks (``AgentNetwork``).
        actor, critic: their stacked shapes (``StackedMLP``) when they are ``StackedMLPNet``, else None.
        fast_path: whether ``update`` uses the hand-written gradients (see the module docstring).
        actor_params, critic_params, actor_target, critic_target: flat parameter views.
    """

    def __init__(
        self,
        cfg: MADDPGConfig,
        seed: int = 0,
        fused_adam: bool | None = None,
        actor: AgentNetwork | None = None,
        critic: AgentNetwork | None = None,
    ) -> None:
        """Build the learner.

        Args:
            cfg: the numbers; ``actor_hidden``/``critic_hidden`` only shape the default networks.
            seed: initialises the default networks (given networks keep their own weights).
            fused_adam: the hand-written path's ``FlatAdam`` kernel choice (None: fused where available).
            actor, critic: networks meeting ``AgentNetwork``; default ``StackedMLPNet`` of ``actor_spec`` /
                ``critic_spec``, initialised from ``seed`` (actors first, from one generator).
        """
        if cfg.bc and cfg.demo is None:
            raise ValueError("bc_weight or bc_shield_weight > 0 needs a demonstrator: MADDPGConfig.demo (from_mission "
                             "sets it)")
        if cfg.bc_shield_weight > 0 and (cfg.demo is None or not cfg.demo.shield or (
                cfg.demo.shield_target == "sent" and cfg.demo.command_offset < 0)):
            raise ValueError("bc_shield_weight > 0 needs MADDPGConfig.demo with shield_weight and the observation's "
                             "command columns (from_mission sets them)")
        self.cfg = cfg
        a = cfg.num_agents
        gen = torch.Generator().manual_seed(seed)
        # Target policy smoothing's noise: a generator of its own, so the networks' initialisation is the same
        # with or without it, and its state travels in state_dict.
        self._target_noise_gen = torch.Generator().manual_seed(seed + TARGET_NOISE_SEED_OFFSET)
        if actor is None:
            actor = StackedMLPNet(actor_spec(a, cfg.obs_dim, cfg.actor_hidden, cfg.act_dim), gen)
        if critic is None:
            critic = StackedMLPNet(critic_spec(a, cfg.joint_obs_dim, cfg.critic_hidden, cfg.act_dim), gen)
        self._check_shapes(actor, critic)
        self.actor_net, self.critic_net = actor, critic
        self.actor: StackedMLP | None = actor.spec if isinstance(actor, StackedMLPNet) else None
        self.critic: StackedMLP | None = critic.spec if isinstance(critic, StackedMLPNet) else None
        self.fast_path = self._choose_fast_path()

        na, nc = num_parameters(actor), num_parameters(critic)
        self.params = torch.zeros(na + nc, dtype=torch.float32)
        self.targets = torch.zeros(na + nc, dtype=torch.float32)
        self.actor_params, self.critic_params = self.params[:na], self.params[na:]
        self.actor_target, self.critic_target = self.targets[:na], self.targets[na:]
        bind_to_flat_(actor, self.actor_params)
        bind_to_flat_(critic, self.critic_params)
        self.actor_target_net = copy.deepcopy(actor)
        self.critic_target_net = copy.deepcopy(critic)
        bind_to_flat_(self.actor_target_net, self.actor_target)
        bind_to_flat_(self.critic_target_net, self.critic_target)
        for net in (self.actor_target_net, self.critic_target_net):
            for p in net.parameters():  # what nn.Module.requires_grad_(False) does, through the protocol
                p.requires_grad_(False)

        betas, eps = cfg.adam_betas, cfg.adam_eps
        self.actor_opt: FlatAdam | ModuleAdam
        self.critic_opt: FlatAdam | ModuleAdam
        if self.fast_path:
            self.actor_grad = torch.zeros(na, dtype=torch.float32)
            self.critic_grad = torch.zeros(nc, dtype=torch.float32)
            self.actor_opt = FlatAdam(self.actor_params, cfg.lr_actor, betas, eps, fused_adam)
            self.critic_opt = FlatAdam(self.critic_params, cfg.lr_critic, betas, eps, fused_adam)
            self._bind_views()
        else:
            self.actor_opt = ModuleAdam(actor, cfg.lr_actor, betas, eps)
            self.critic_opt = ModuleAdam(critic, cfg.lr_critic, betas, eps)
            self._bind_autograd()

    def _check_shapes(self, actor: AgentNetwork, critic: AgentNetwork) -> None:
        """Run both networks once on zeros so a network that breaks the protocol fails here, not mid-training."""
        a, k = self.cfg.num_agents, self.cfg.act_dim
        critic_in = self.cfg.joint_obs_dim + a * k
        with torch.no_grad():
            for name, net, d_in, d_out in (
                ("actor", actor, self.cfg.obs_dim, k),
                ("critic", critic, critic_in, 1),
            ):
                got = tuple(net(torch.zeros(a, 2, d_in)).shape)
                if got != (a, 2, d_out):
                    raise ValueError(f"{name} maps (A, B, {d_in}) = {(a, 2, d_in)} to {got}, expected {(a, 2, d_out)}")

    def _choose_fast_path(self) -> bool:
        # The hand-written passes apply tanh to the actors' output only: the specs must say so.
        mlp = (
            self.actor is not None
            and self.critic is not None
            and self.actor.tanh_output
            and not self.critic.tanh_output
        )
        if self.cfg.caps:  # CAPS's terms have no hand-written gradient: autograd
            if self.cfg.fast_path:
                raise ValueError("fast_path=True has no CAPS terms (caps_temporal, caps_spatial): use fast_path None")
            return False
        if self.cfg.fast_path and not mlp:
            raise ValueError(
                "fast_path=True needs StackedMLPNet actors (tanh_output) and critics (linear output); "
                f"got {type(self.actor_net).__name__} and {type(self.critic_net).__name__}"
            )
        return mlp if self.cfg.fast_path is None else self.cfg.fast_path

    def _bind_views(self) -> None:
        """Precompute every view and workspace once: parameters are updated in place, so views stay valid."""
        a, j, k, b = self.cfg.num_agents, self.cfg.joint_obs_dim, self.cfg.act_dim, self.cfg.batch_size
        actor, critic = self.actor, self.critic
        assert actor is not None and critic is not None  # the fast path has both (_choose_fast_path)
        self._actor_l = actor.views(self.actor_params)
        self._critic_l = critic.views(self.critic_params)
        self._actor_t = actor.views(self.actor_target)
        self._critic_t = critic.views(self.critic_target)
        self._actor_g = actor.views(self.actor_grad)
        self._critic_g = critic.views(self.critic_grad)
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
        self._ws_actor_target = actor.workspace(b)
        self._ws_actor = actor.workspace(b)
        self._ws_critic_target = critic.workspace(b)
        self._ws_critic = critic.workspace(b)
        self._ws_critic_pi = critic.workspace(b)
        # The actor step's critic input: [x, a_1..a_N] per critic i, with a_i overwritten by mu_i(o_i).
        self._pi_input = torch.zeros(a, b, j + a * k, dtype=torch.float32)
        own_slot = torch.diagonal(self._pi_input[:, :, j:].view(a, b, a, k), dim1=0, dim2=2)  # (B, k, A)
        self._pi_own_actions = own_slot.permute(2, 0, 1)  # (A, B, k) view into _pi_input

    def _bind_autograd(self) -> None:
        """The autograd actor step's constant masks, and the parameter lists ``backward`` is restricted to."""
        self._masks: dict[tuple[int, int], tuple[torch.Tensor, torch.Tensor]] = {}
        self._own_action_place, self._keep_others = self._own_action_masks(self.cfg.num_agents,
                                                                           self.cfg.joint_obs_dim)
        self._actor_param_list = list(self.actor_net.parameters())

    def _own_action_masks(self, a: int, j: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``(place (A, k, J + A k), keep (A, 1, J + A k))`` for A agents and a critic vector of J values.

        Critic i's input with agent i's own action swapped for mu_i, as ``keep * [x, a] + mu_i @ place_i``:
        out of place, so autograd sees mu_i's columns and nothing of the buffer's a_i. Made once per (A, J), so
        networks that fit any A (``swarmctl.learn.deepsets``) can learn from batches of any drone count.
        """
        got = self._masks.get((a, j))
        if got is None:
            k = self.cfg.act_dim
            place = torch.zeros(a, k, j + a * k, dtype=torch.float32)
            for i in range(a):
                place[i, :, j + i * k : j + (i + 1) * k] = torch.eye(k)
            got = (place, 1.0 - place.sum(dim=1, keepdim=True))
            self._masks[(a, j)] = got
        return got

    # ---------------------------------------------------------------- acting
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions of the online actors (no noise).

        Shapes:
            obs: (E, A, obs_dim). Returns (E, A, 2) float32 in [-1, 1].
        """
        x = torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32)).transpose(0, 1)
        if self.fast_path:
            assert self.actor is not None  # the fast path has StackedMLP actors (_choose_fast_path)
            y, _ = self.actor.forward(self._actor_l, x)
        else:
            with torch.no_grad():
                y = torch.tanh(self.actor_net(x))
        return y.transpose(0, 1).numpy()

    # ---------------------------------------------------------------- learning
    def target_values(self, batch: Batch) -> torch.Tensor:
        """TD targets ``y_i = r_i + gamma * (1 - terminated) * Q'_i(x', mu'(o'))``.

        Writes the target actions into ``batch.next_actions_slot``.

        Shapes:
            Returns (A, B, 1).
        """
        if self.fast_path:
            assert self.actor is not None and self.critic is not None  # the fast path has both
            next_a, _ = self.actor.forward(self._actor_t, batch.next_obs, self._ws_actor_target)  # (A, B, 2)
            batch.next_actions_slot.copy_(next_a)
            self._smooth_target_actions(batch.next_actions_slot)
            next_q, _ = self.critic.forward(self._critic_t, batch.next_critic_input, self._ws_critic_target)
        else:
            with torch.no_grad():
                batch.next_actions_slot.copy_(torch.tanh(self.actor_target_net(batch.next_obs)))
                self._smooth_target_actions(batch.next_actions_slot)
                next_q = self.critic_target_net(batch.next_critic_input)
        # not_terminated = 1 - terminated: zero bootstrap through termination only, full through truncation.
        return torch.addcmul(batch.rewards, next_q, batch.not_terminated, value=self.cfg.gamma)

    def _smooth_target_actions(self, next_actions: torch.Tensor) -> None:
        """TD3's target policy smoothing, in place: add clipped Gaussian noise, then clip to the action box.

        Nothing happens (and nothing is drawn) with ``target_noise_std`` 0.

        Shapes:
            next_actions: (A, B, act_dim), a view into the batch's critic input.
        """
        std = self.cfg.target_noise_std
        if std <= 0.0:
            return
        noise = torch.randn(next_actions.shape, generator=self._target_noise_gen, dtype=next_actions.dtype)
        c = self.cfg.target_noise_clip
        next_actions.add_(noise.mul_(std).clamp_(-c, c)).clamp_(-1.0, 1.0)

    def update(self, batch: Batch, with_losses: bool = True) -> tuple[torch.Tensor, torch.Tensor] | None:
        """One full MADDPG update of every agent (critics, then actors through the updated critics, then targets).

        Args:
            batch: a sampled minibatch of ``cfg.batch_size`` rows (``ReplayBuffer.sample_into``).
            with_losses: also return the losses (two extra reductions each on the hand-written path); the
                trainer asks now and then.

        Returns:
            (critic_loss, actor_loss): scalars, each the mean over agents of the per-agent loss; or None.
        """
        b = batch.batch_size
        if b != self.cfg.batch_size:
            raise ValueError(
                f"batch of {b} transitions, the learner was built for batch_size={self.cfg.batch_size}"
            )
        if batch.layout.num_agents != self.cfg.num_agents and self.fast_path:
            raise ValueError(f"batch of {batch.layout.num_agents} drones, the stacked networks are for "
                             f"{self.cfg.num_agents}")
        y = self.target_values(batch)
        if self.fast_path:
            losses = self._update_fast(batch, y, with_losses)
        else:
            losses = self._update_autograd(batch, y)
        # Soft target updates, actors and critics in one op.
        self.targets.lerp_(self.params, self.cfg.tau)
        return losses if with_losses else None

    def _update_fast(
        self, batch: Batch, y: torch.Tensor, with_losses: bool
    ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The critic and actor steps with the hand-written stacked-MLP gradients and ``FlatAdam``."""
        b = batch.batch_size
        actor, critic, actor_opt, critic_opt = self.actor, self.critic, self.actor_opt, self.critic_opt
        # the fast path has StackedMLP networks and FlatAdam optimisers (_choose_fast_path, __init__)
        assert actor is not None and critic is not None
        assert isinstance(actor_opt, FlatAdam) and isinstance(critic_opt, FlatAdam)
        # Critic step.
        q, cacts = critic.forward(self._critic_l, batch.critic_input, self._ws_critic)
        diff = q.sub_(y)
        critic_loss = diff.square().mean() if with_losses else None
        acts_t = [batch.critic_input_t, *self._ws_critic.acts_t[1:]]
        critic.backward(self._critic_wt, cacts, diff.mul_(2.0 / b), self._critic_g, acts_t=acts_t)
        critic_opt.step(self.critic_grad)

        # Actor step through the updated critics: agent i's own action from its actor, the others' from the buffer.
        mu, aacts = actor.forward(self._actor_l, batch.obs, self._ws_actor)  # (A, B, 2)
        self._pi_input.copy_(batch.critic_input)
        self._pi_own_actions.copy_(mu)
        qa, qacts = critic.forward(self._critic_l, self._pi_input, self._ws_critic_pi)
        actor_loss = qa.mean().neg() if with_losses else None
        bc_grad = None
        if self.cfg.bc:
            target, w = self._demo_targets(batch)
            scale = qa.abs().mean(dim=(1, 2), keepdim=True)  # (A, 1, 1), a constant of the loss
            diff = mu - target
            if actor_loss is not None:  # the per-agent terms' mean over agents, as the Q part
                actor_loss = actor_loss + (self.cfg.bc_scale * scale.view(-1)
                                           * (diff.square().sum(-1, keepdim=True) * w).mean(dim=(1, 2))).mean()
            # d/d(mu) of bc_scale * scale_i * mean_B w |mu - e|^2, per agent
            bc_grad = diff.mul_(w).mul_(scale * (2.0 * self.cfg.bc_scale / b))
        if actor_loss is not None and self.cfg.actor_preact_l2:  # (not None: with_losses)
            actor_loss = actor_loss + self.cfg.actor_preact_l2 * self._ws_actor.outs[-1].square().mean()
        grad_a = critic.backward(self._critic_wt, qacts, self._grad_q_actor, None, self._own_action_w_t)
        assert grad_a is not None  # backward returns the input gradient when given input_weight_t
        if bc_grad is not None:
            grad_a = grad_a + bc_grad
        grad_pre = torch.addcmul(grad_a, grad_a, mu.square(), value=-1.0)  # tanh' = 1 - mu^2
        if self._preact_coef:
            grad_pre.add_(self._ws_actor.outs[-1], alpha=self._preact_coef)
        acts_t = [batch.obs_t, *self._ws_actor.acts_t[1:]]
        actor.backward(self._actor_wt, aacts, grad_pre, self._actor_g, acts_t=acts_t)
        actor_opt.step(self.actor_grad)
        if critic_loss is not None and actor_loss is not None:  # (not None: with_losses)
            return critic_loss, actor_loss
        return None

    def _update_autograd(self, batch: Batch, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The critic and actor steps with autograd and ``torch.optim.Adam``, for any ``AgentNetwork``.

        Each backward is of the *sum* of the per-agent losses (each agent's networks see only their own loss),
        and the losses returned are their mean, as on the hand-written path.
        """
        a = batch.layout.num_agents
        place, keep = self._own_action_masks(a, batch.layout.joint_obs_dim)
        actor_opt, critic_opt = self.actor_opt, self.critic_opt
        assert isinstance(actor_opt, ModuleAdam) and isinstance(critic_opt, ModuleAdam)  # autograd path: __init__
        # Critic step.
        q = self.critic_net(batch.critic_input)
        critic_loss = (q - y).square().mean(dim=(1, 2)).sum()
        critic_opt.zero_grad()
        critic_loss.backward()
        critic_opt.step()

        # Actor step through the updated critics: agent i's own action from its actor, the others' from the buffer.
        z = self.actor_net(batch.obs)  # (A, B, 2), before the tanh
        mu = torch.tanh(z)
        pi_input = torch.baddbmm(batch.critic_input * keep, mu, place)
        q_pi = self.critic_net(pi_input)  # (A, B, 1)
        actor_loss = q_pi.mean(dim=(1, 2)).sum().neg()
        if self.cfg.bc:
            actor_loss = actor_loss + self._bc_loss(mu, q_pi, batch).sum()
        if self.cfg.actor_preact_l2:
            actor_loss = actor_loss + self.cfg.actor_preact_l2 * z.square().mean(dim=(1, 2)).sum()
        if self.cfg.caps:
            actor_loss = actor_loss + self._caps_loss(mu, batch)
        actor_opt.zero_grad()
        # Only the actors' gradients: the critics were stepped already and must not see this loss.
        actor_loss.backward(inputs=self._actor_param_list)
        actor_opt.step()
        return critic_loss.detach() / a, actor_loss.detach() / a

    def _bc_loss(self, mu: torch.Tensor, q_pi: torch.Tensor, batch: Batch) -> torch.Tensor:
        """Settling by demonstration: each agent's ``bc_weight * mean_B |Q_i| * mean_B w (mu_i - e_i)^2``.

        Shapes:
            mu: (A, B, 2) the actors' actions; q_pi: (A, B, 1) the critics at them. Returns (A,).
        """
        target, w = self._demo_targets(batch)
        scale = q_pi.detach().abs().mean(dim=(1, 2))
        gap = ((mu - target).square().sum(-1, keepdim=True) * w).mean(dim=(1, 2))
        return self.cfg.bc_scale * scale * gap

    def _demo_targets(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """``demo_targets`` on a minibatch: the demonstrators' actions (A, B, 2) and relative weights (A, B, 1)."""
        demo = self.cfg.demo
        assert demo is not None  # bc on: from_mission always sets it; a hand-made config must (__init__)
        if not demo.shield:
            return demo_targets(batch.obs, demo)
        if demo.noise_free:
            return demo_targets(batch.obs, demo, extra=batch.extra)
        return demo_targets(batch.obs, demo, batch.next_obs, batch.actions.transpose(0, 1))

    def _caps_loss(self, mu: torch.Tensor, batch: Batch) -> torch.Tensor:
        """CAPS (Mysore et al. 2021): the summed per-agent temporal and spatial smoothness terms of the actor loss.

        The distances are Euclidean (CAPS's own choice: a squared distance would let small flips through), with
        a tiny floor inside the root so its gradient is finite where two actions agree. The spatial noise comes
        from the target-noise generator (saved in ``state_dict``).

        Shapes:
            mu: (A, B, 2) the actors' actions at ``batch.obs``. Returns a scalar.
        """
        def gap(obs: torch.Tensor) -> torch.Tensor:  # sum over agents of mean_B |mu_i(o_i) - mu_i(obs_i)|
            return (mu - torch.tanh(self.actor_net(obs))).square().sum(-1).add(1e-8).sqrt().mean(dim=1).sum()

        loss = mu.new_zeros(())
        if self.cfg.caps_temporal > 0.0:
            loss = loss + self.cfg.caps_temporal * gap(batch.next_obs)
        if self.cfg.caps_spatial > 0.0:
            eps = torch.randn(batch.obs.shape, generator=self._target_noise_gen, dtype=batch.obs.dtype)
            loss = loss + self.cfg.caps_spatial * gap(batch.obs + eps.mul_(self.cfg.caps_sigma))
        return loss

    # ---------------------------------------------------------------- state
    def state_dict(self) -> dict[str, object]:
        """Every tensor needed to continue training bit-for-bit (plain tensors: weights-only loadable).

        The same keys and flat layouts on either update path.
        """
        return {
            "actor_params": self.actor_params.clone(),
            "critic_params": self.critic_params.clone(),
            "actor_target": self.actor_target.clone(),
            "critic_target": self.critic_target.clone(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "target_noise_rng": self._target_noise_gen.get_state(),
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
        rng = state.get("target_noise_rng")  # absent in checkpoints from before target policy smoothing
        if isinstance(rng, torch.Tensor):
            self._target_noise_gen.set_state(rng)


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
