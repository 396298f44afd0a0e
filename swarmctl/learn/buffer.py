"""The replay buffer: one preallocated float32 tensor, rows are joint transitions, sampled with one index tensor.

A row holds, in this order (``RowLayout`` gives the column slices)::

    x (J) | a_1..a_N (A*2) | r_1..r_N (A) | 1 - terminated (1) | x' (J) | scratch (A*2) |
    o_1..o_N (A*D) | o'_1..o'_N (A*D) | extra (X)

``x`` is the joint observation (the critic's input), ``a`` the joint action taken, ``r`` the per-agent rewards.
The termination flag is stored as its complement, the bootstrap mask, so the TD target is one fused op.
``x`` and ``a`` are adjacent, so the critic's input ``[x, a]`` is one slice of a sampled row; the ``scratch``
columns after ``x'`` are where the learner writes the target actors' actions ``a'`` so that ``[x', a']`` is one
slice too (they are zero in storage). In the paper's ``joint`` observation mode every actor sees ``x`` itself,
so the actor observations are not stored twice (D = 0 columns) and the batch's actor inputs are views of ``x``.
``extra`` holds whatever else a learner's loss needs per transition (X = 0 columns unless asked for:
``training.bc_shield_target`` ``policy`` and ``closing`` store the command to teach and its mask, worked out from
what the shields would have sent for the actors' noise-free actions, ``swarmctl.learn.imitation.policy_extra``).

Sampling writes into a ``Batch`` slot allocated once (``Batch.empty``): two ops per minibatch (``randint`` and
``index_select`` with ``out=``), and every field is a view made once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class RowLayout:
    """Column slices of one buffer row (see the module docstring)."""

    num_agents: int
    joint_obs_dim: int
    obs_dim: int
    act_dim: int
    shares_joint_obs: bool
    extra_dim: int = 0

    @property
    def x(self) -> slice:
        return slice(0, self.joint_obs_dim)

    @property
    def critic_input(self) -> slice:
        """``[x, a_1..a_N]``: the critic's input for the stored actions."""
        return slice(0, self.joint_obs_dim + self.num_agents * self.act_dim)

    @property
    def actions(self) -> slice:
        s = self.joint_obs_dim
        return slice(s, s + self.num_agents * self.act_dim)

    @property
    def rewards(self) -> slice:
        s = self.actions.stop
        return slice(s, s + self.num_agents)

    @property
    def not_terminated(self) -> slice:
        s = self.rewards.stop
        return slice(s, s + 1)

    @property
    def next_x(self) -> slice:
        s = self.not_terminated.stop
        return slice(s, s + self.joint_obs_dim)

    @property
    def next_critic_input(self) -> slice:
        """``[x', scratch]``: the target critics' input once the scratch holds ``a'``."""
        s = self.next_x.start
        return slice(s, s + self.joint_obs_dim + self.num_agents * self.act_dim)

    @property
    def scratch(self) -> slice:
        s = self.next_x.stop
        return slice(s, s + self.num_agents * self.act_dim)

    @property
    def obs(self) -> slice:
        s = self.scratch.stop
        return slice(s, s + (0 if self.shares_joint_obs else self.num_agents * self.obs_dim))

    @property
    def next_obs(self) -> slice:
        s = self.obs.stop
        return slice(s, s + (0 if self.shares_joint_obs else self.num_agents * self.obs_dim))

    @property
    def extra(self) -> slice:
        s = self.next_obs.stop
        return slice(s, s + self.extra_dim)

    @property
    def width(self) -> int:
        return self.extra.stop


class Batch:
    """A minibatch slot: one ``(B, width)`` tensor of gathered rows and views of its fields, made once.

    Attributes (all views of ``rows``):
        critic_input: ``[x, a]`` expanded over the A critics, (A, B, J + 2A); ``critic_input_t`` its transpose.
        x: (B, J). actions: (B, A, 2). rewards: (A, B, 1). not_terminated: (B, 1) = 1 - terminated.
        next_x: (B, J). next_critic_input: ``[x', a']`` expanded, (A, B, J + 2A).
        next_actions_slot: (A, B, 2), where the learner writes the target actors' actions ``a'``.
        obs, next_obs: actor inputs (A, B, D) (expanded views of ``x``/``x'`` in joint mode).
        extra: (B, X), the layout's extra columns.
    """

    def __init__(self, layout: RowLayout, batch_size: int) -> None:
        self.layout = layout
        self.batch_size = batch_size
        self.rows = torch.zeros(batch_size, layout.width, dtype=torch.float32)
        self.index = torch.zeros(batch_size, dtype=torch.int64)
        a, b, j, k = layout.num_agents, batch_size, layout.joint_obs_dim, layout.act_dim
        r = self.rows
        self.x = r[:, layout.x]
        self.next_x = r[:, layout.next_x]
        self.critic_input = r[:, layout.critic_input].unsqueeze(0).expand(a, b, j + a * k)
        self.critic_input_t = self.critic_input.transpose(1, 2)
        self.next_critic_input = r[:, layout.next_critic_input].unsqueeze(0).expand(a, b, j + a * k)
        self.actions = r[:, layout.actions].view(b, a, k)
        self.rewards = r[:, layout.rewards].t().unsqueeze(2)
        self.not_terminated = r[:, layout.not_terminated]
        self.next_actions_slot = r[:, layout.scratch].view(b, a, k).transpose(0, 1)
        if layout.shares_joint_obs:
            self.obs = self.x.unsqueeze(0).expand(a, b, j)
            self.next_obs = self.next_x.unsqueeze(0).expand(a, b, j)
        else:
            d = layout.obs_dim
            self.obs = r[:, layout.obs].view(b, a, d).transpose(0, 1)
            self.next_obs = r[:, layout.next_obs].view(b, a, d).transpose(0, 1)
        self.obs_t = self.obs.transpose(1, 2)
        self.extra = r[:, layout.extra]

    @property
    def terminated(self) -> torch.Tensor:
        """``(B, 1)`` termination flags (1.0 = terminated), computed from the stored mask."""
        return 1.0 - self.not_terminated


class ReplayBuffer:
    """A circular buffer of joint transitions, preallocated as one ``(capacity, width)`` float32 tensor."""

    def __init__(
        self,
        capacity: int,
        num_agents: int,
        joint_obs_dim: int,
        obs_dim: int,
        shares_joint_obs: bool,
        act_dim: int = 2,
        extra_dim: int = 0,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        if shares_joint_obs and obs_dim != joint_obs_dim:
            raise ValueError(
                f"shares_joint_obs needs obs_dim == joint_obs_dim, got {obs_dim} != {joint_obs_dim}"
            )
        self.layout = RowLayout(num_agents, joint_obs_dim, obs_dim, act_dim, shares_joint_obs, extra_dim)
        self.capacity = capacity
        self.data = torch.zeros(capacity, self.layout.width, dtype=torch.float32)
        self._np = (
            self.data.numpy()
        )  # shares memory: rows are written from numpy without a torch op per field
        self.size = 0
        self.pos = 0

    def __len__(self) -> int:
        return self.size

    def add(
        self,
        joint_obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        terminated: np.ndarray,
        next_joint_obs: np.ndarray,
        obs: np.ndarray | None = None,
        next_obs: np.ndarray | None = None,
        extra: np.ndarray | None = None,
    ) -> None:
        """Append E transitions (oldest rows are overwritten once full).

        ``terminated`` is the true-termination flag only: a time-limit truncation is stored as not terminated,
        so the learner bootstraps through it. ``next_joint_obs`` of an episode that ended must be that episode's
        last observation (``info["final_joint_obs"]``), not the auto-reset one. ``obs``/``next_obs`` are needed
        unless the layout shares the joint obs; ``extra`` when the layout has extra columns.

        Shapes:
            joint_obs, next_joint_obs: (E, J); actions: (E, A, 2); rewards: (E, A); terminated: (E,);
            obs, next_obs: (E, A, D); extra: (E, X).
        """
        lay = self.layout
        e = joint_obs.shape[0]
        rows = np.zeros((e, lay.width), dtype=np.float32)
        rows[:, lay.x] = joint_obs
        rows[:, lay.actions] = actions.reshape(e, -1)
        rows[:, lay.rewards] = rewards
        rows[:, lay.not_terminated] = 1.0 - np.asarray(terminated, dtype=np.float32).reshape(e, 1)
        rows[:, lay.next_x] = next_joint_obs
        if not lay.shares_joint_obs:
            if obs is None or next_obs is None:
                raise ValueError("this buffer stores per-actor observations: pass obs and next_obs")
            rows[:, lay.obs] = obs.reshape(e, -1)
            rows[:, lay.next_obs] = next_obs.reshape(e, -1)
        if lay.extra_dim:
            if extra is None:
                raise ValueError(f"this buffer stores {lay.extra_dim} extra columns per transition: pass extra")
            rows[:, lay.extra] = extra.reshape(e, lay.extra_dim)
        if e > self.capacity:  # only the newest `capacity` rows survive anyway
            rows = rows[-self.capacity :]
            e = self.capacity
        idx = (self.pos + np.arange(e)) % self.capacity
        self._np[idx] = rows
        self.pos = int((self.pos + e) % self.capacity)
        self.size = min(self.size + e, self.capacity)

    def new_batch(self, batch_size: int) -> Batch:
        """A minibatch slot for ``sample_into``."""
        return Batch(self.layout, batch_size)

    def sample_into(self, batch: Batch, generator: torch.Generator) -> Batch:
        """Fill ``batch`` with uniformly drawn rows (with replacement): one index tensor, one gather."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        torch.randint(0, self.size, (batch.batch_size,), generator=generator, out=batch.index)
        torch.index_select(self.data, 0, batch.index, out=batch.rows)
        return batch

    def gather_into(self, batch: Batch, index: torch.Tensor) -> Batch:
        """Fill ``batch`` with the rows ``index`` (B,) (for tests and replays)."""
        batch.index.copy_(index)
        torch.index_select(self.data, 0, batch.index, out=batch.rows)
        return batch

    def sample(self, batch_size: int, generator: torch.Generator) -> Batch:
        """A new minibatch of ``batch_size`` uniformly drawn transitions."""
        return self.sample_into(self.new_batch(batch_size), generator)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The filled rows and the write position (for checkpoints and ``--resume``)."""
        return {
            "data": self.data[: self.size].clone(),
            "pos": torch.tensor(self.pos, dtype=torch.int64),
            "capacity": torch.tensor(self.capacity, dtype=torch.int64),
        }

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore ``state_dict()``'s contents; the capacity and row width must match (ValueError otherwise)."""
        data = state["data"]
        if int(state["capacity"]) != self.capacity or data.ndim != 2 or data.shape[1] != self.layout.width:
            raise ValueError(
                f"buffer state of capacity {int(state['capacity'])} and width {tuple(data.shape)[1:]} does not fit "
                f"this buffer (capacity {self.capacity}, width {self.layout.width})"
            )
        n = data.shape[0]
        self.data.zero_()
        self.data[:n] = data
        self.size = n
        self.pos = int(state["pos"])
