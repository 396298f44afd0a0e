"""Replay buffer: layout, circular writes, one-index sampling, state round trip."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from swarmctl.learn.buffer import ReplayBuffer


def _fill(buf: ReplayBuffer, n: int, start: int = 0, per_actor: bool = False) -> None:
    a, j = buf.layout.num_agents, buf.layout.joint_obs_dim
    k = np.arange(start, start + n, dtype=np.float32)
    x = np.repeat(k[:, None], j, axis=1)  # row id in every column: easy to trace
    acts = np.repeat(k[:, None, None], a, 1).repeat(2, 2) / 1000.0
    rew = np.repeat(k[:, None], a, 1) + 0.5
    term = (k % 2).astype(bool)
    obs = np.repeat(x[:, None, : buf.layout.obs_dim], a, 1) if per_actor else None
    buf.add(x, acts, rew, term, x + 0.25, obs=obs, next_obs=None if obs is None else obs + 0.25)


def test_sample_fields_come_from_the_same_row() -> None:
    buf = ReplayBuffer(100, 3, 12, 12, shares_joint_obs=True)
    _fill(buf, 50)
    batch = buf.sample(64, torch.Generator().manual_seed(0))
    idx = batch.index.numpy()
    assert idx.min() >= 0 and idx.max() < 50
    rows = idx.astype(np.float32)
    np.testing.assert_array_equal(batch.x[:, 0].numpy(), rows)
    np.testing.assert_array_equal(batch.next_x[:, 5].numpy(), rows + 0.25)
    np.testing.assert_array_equal(batch.rewards[2, :, 0].numpy(), rows + 0.5)
    np.testing.assert_allclose(batch.actions[:, 1, 0].numpy(), rows / 1000.0)
    np.testing.assert_array_equal(batch.terminated[:, 0].numpy(), rows % 2)
    assert batch.critic_input.shape == (3, 64, 18)
    np.testing.assert_array_equal(batch.critic_input[1, :, :12].numpy(), batch.x.numpy())
    np.testing.assert_array_equal(batch.critic_input[2, :, 12:].numpy(), batch.actions.reshape(64, 6).numpy())
    # joint mode: every actor sees x itself
    assert batch.obs.shape == (3, 64, 12)
    np.testing.assert_array_equal(batch.obs[2].numpy(), batch.x.numpy())


def test_per_actor_observations_are_stored_when_not_joint() -> None:
    buf = ReplayBuffer(10, 2, 8, 4, shares_joint_obs=False)
    with pytest.raises(ValueError, match="obs and next_obs"):
        _fill(buf, 3)
    _fill(buf, 3, per_actor=True)
    batch = buf.sample(5, torch.Generator().manual_seed(1))
    assert batch.obs.shape == (2, 5, 4)
    np.testing.assert_array_equal(batch.next_obs[1, :, 0].numpy(), batch.index.numpy() + 0.25)


def test_extra_columns_are_stored_after_the_observations_and_sampled_with_their_row() -> None:
    buf = ReplayBuffer(10, 2, 8, 4, shares_joint_obs=False, extra_dim=5)
    assert buf.layout.extra == slice(buf.layout.next_obs.stop, buf.layout.next_obs.stop + 5)
    assert buf.layout.width == buf.layout.next_obs.stop + 5
    with pytest.raises(ValueError, match="extra"):
        _fill(buf, 3, per_actor=True)
    k = np.arange(3, dtype=np.float32)
    x = np.repeat(k[:, None], 8, axis=1)
    obs = np.repeat(x[:, None, :4], 2, 1)
    extra = k[:, None] * 10.0 + np.arange(5, dtype=np.float32)[None, :]
    buf.add(x, np.zeros((3, 2, 2)), np.zeros((3, 2)), np.zeros(3, dtype=bool), x, obs=obs, next_obs=obs, extra=extra)
    batch = buf.sample(6, torch.Generator().manual_seed(2))
    assert batch.extra.shape == (6, 5)
    np.testing.assert_array_equal(batch.extra.numpy(), extra[batch.index.numpy()])
    np.testing.assert_array_equal(batch.next_obs[1, :, 0].numpy(), batch.index.numpy())  # the row before is intact
    plain = ReplayBuffer(10, 2, 8, 4, shares_joint_obs=False)
    assert plain.layout.extra_dim == 0 and plain.new_batch(3).extra.shape == (3, 0)


def test_circular_overwrite_keeps_newest_rows() -> None:
    buf = ReplayBuffer(8, 3, 12, 12, shares_joint_obs=True)
    _fill(buf, 5)
    _fill(buf, 5, start=5)
    assert len(buf) == 8 and buf.pos == 2
    stored = sorted(buf.data[:, 0].tolist())
    assert stored == [2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]
    _fill(buf, 20, start=100)  # more rows than the capacity at once
    assert sorted(buf.data[:, 0].tolist()) == [float(v) for v in range(112, 120)]


def test_sampling_is_uniform_with_one_index_tensor() -> None:
    buf = ReplayBuffer(1000, 3, 12, 12, shares_joint_obs=True)
    _fill(buf, 10)
    gen = torch.Generator().manual_seed(0)
    slot = buf.new_batch(64)
    counts = np.zeros(10)
    for _ in range(300):
        buf.sample_into(slot, gen)
        counts += np.bincount(slot.index.numpy(), minlength=10)
    assert counts.sum() == 300 * 64
    assert counts.min() > 0.8 * counts.mean()  # never the unfilled rows, all filled rows alike


def test_empty_buffer_and_state_round_trip() -> None:
    buf = ReplayBuffer(16, 3, 12, 12, shares_joint_obs=True)
    with pytest.raises(ValueError, match="empty"):
        buf.sample(4, torch.Generator())
    _fill(buf, 20)
    other = ReplayBuffer(16, 3, 12, 12, shares_joint_obs=True)
    other.load_state_dict(buf.state_dict())
    assert torch.equal(other.data, buf.data) and other.pos == buf.pos and len(other) == len(buf)
    with pytest.raises(ValueError, match="does not fit"):
        ReplayBuffer(32, 3, 12, 12, shares_joint_obs=True).load_state_dict(buf.state_dict())
