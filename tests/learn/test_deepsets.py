"""The shared deep-sets actor and pooled critic: equivariance, sizes independent of N, and learning."""

from __future__ import annotations

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmctl.learn.buffer import ReplayBuffer
from swarmctl.learn.deepsets import SharedDeepSetsActor, SharedPooledCritic
from swarmctl.learn.maddpg import MADDPG, MADDPGConfig
from swarmctl.learn.networks import num_parameters
from swarmctl.sim.observations import joint_obs_dim, obs_dim, observe, with_last_command


def _state(seed: int, e: int, a: int):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-8, 8, (e, a, 2))
    vel = rng.uniform(-1, 1, (e, a, 2))
    targets = rng.uniform(-8, 8, (a, 2))
    cmd = rng.uniform(-1, 1, (e, a, 2))
    return pos, vel, targets, cmd


def _obs(pos, vel, targets, cmd, k, last):
    obs, joint = observe(pos, vel, targets, "neighbours", neighbours=k)
    if last:
        obs, joint = with_last_command(obs, joint, cmd, "neighbours")
    return obs, joint


def _actor(k, last, seed=0):
    return SharedDeepSetsActor(k, last, [16, 16], [32, 16], torch.Generator().manual_seed(seed))


def _critic(k, last, seed=1):
    return SharedPooledCritic(k, last, [16, 16], [32, 16], torch.Generator().manual_seed(seed))


@given(st.integers(1, 12), st.integers(1, 7), st.booleans(), st.integers(0, 2**31 - 1))
@settings(max_examples=30, deadline=None)
def test_the_actor_is_permutation_equivariant_over_drones(a, k, last, seed):
    """Relabelling the drones (their states, targets and commands) permutes the actions the same way."""
    pos, vel, targets, cmd = _state(seed, 2, a)
    perm = np.random.default_rng(seed + 1).permutation(a)
    actor = _actor(k, last)
    obs, _ = _obs(pos, vel, targets, cmd, k, last)
    obs_p, _ = _obs(pos[:, perm], vel[:, perm], targets[perm], cmd[:, perm], k, last)
    with torch.no_grad():
        z = actor(torch.from_numpy(obs).float().transpose(0, 1)).transpose(0, 1)
        z_p = actor(torch.from_numpy(obs_p).float().transpose(0, 1)).transpose(0, 1)
    torch.testing.assert_close(z_p, z[:, perm], rtol=0, atol=1e-5)


@given(st.integers(2, 9), st.booleans(), st.integers(0, 2**31 - 1))
@settings(max_examples=30, deadline=None)
def test_the_actor_is_invariant_to_the_order_of_its_neighbour_slots(k, last, seed):
    """Shuffling the slots of one observation (not just the nearest-first order) leaves the action as it was."""
    a = k + 1 - seed % 3  # full, and with empty slots
    pos, vel, targets, cmd = _state(seed, 1, max(a, 1))
    obs, _ = _obs(pos, vel, targets, cmd, k, last)
    actor = _actor(k, last)
    cols = actor.cols
    perm = torch.from_numpy(np.random.default_rng(seed).permutation(k))
    x = torch.from_numpy(obs).float()[0]  # (A, D)
    x_p = x.clone()
    slot_cols = torch.cat([cols.slot_cols.view(k, -1), cols.valid_cols[:, None]], dim=1)  # (K, S + 1)
    x_p[:, slot_cols.reshape(-1)] = x[:, slot_cols[perm].reshape(-1)]
    with torch.no_grad():
        torch.testing.assert_close(actor(x_p[:, None]), actor(x[:, None]), rtol=0, atol=1e-5)


def test_an_empty_slot_is_ignored_whatever_it_holds():
    """The valid flag masks a slot out: garbage in an empty slot changes nothing (the flag would fail it)."""
    actor = _actor(3, False)
    pos, vel, targets, cmd = _state(3, 1, 2)  # one neighbour, two empty slots
    obs, _ = _obs(pos, vel, targets, cmd, 3, False)
    x = torch.from_numpy(obs).float()
    junk = x.clone()
    junk[..., 4 + 5 : 4 + 5 + 4] = 7.0  # slot 1's features; its valid flag stays 0
    with torch.no_grad():
        torch.testing.assert_close(actor(junk.transpose(0, 1)), actor(x.transpose(0, 1)), rtol=0, atol=0)
        flagged = junk.clone()
        flagged[..., 4 + 5 + 4] = 1.0
        assert not torch.allclose(actor(flagged.transpose(0, 1)), actor(x.transpose(0, 1)))


@given(st.integers(1, 12), st.integers(1, 12), st.integers(1, 8), st.booleans())
@settings(max_examples=20, deadline=None)
def test_sizes_do_not_depend_on_the_drone_count(a, b, k, last):
    """The actor's input, and both networks' parameter counts, are the same for any N; both run on any N."""
    assert obs_dim("neighbours", a, last, k) == obs_dim("neighbours", b, last, k)
    actor, critic = _actor(k, last), _critic(k, last)
    n_actor, n_critic = num_parameters(actor), num_parameters(critic)
    for n in (a, b):
        pos, vel, targets, cmd = _state(n, 1, n)
        obs, joint = _obs(pos, vel, targets, cmd, k, last)
        x = torch.from_numpy(obs).float().transpose(0, 1)
        assert actor(x).shape == (n, 1, 2)
        acts = torch.from_numpy(cmd).float().reshape(1, -1)
        crit_in = torch.cat([torch.from_numpy(joint).float(), acts], dim=1).expand(n, 1, -1)
        assert crit_in.shape[-1] == joint_obs_dim(n, last, "neighbours", k) + 2 * n
        assert critic(crit_in).shape == (n, 1, 1)
    assert num_parameters(_actor(k, last)) == n_actor and num_parameters(_critic(k, last)) == n_critic


@given(st.integers(2, 8), st.integers(1, 5), st.integers(0, 2**31 - 1))
@settings(max_examples=20, deadline=None)
def test_the_critic_is_permutation_equivariant_and_reads_its_neighbours_actions(a, k, seed):
    pos, vel, targets, cmd = _state(seed, 1, a)
    critic = _critic(k, True)

    def q(pos, vel, targets, cmd, acts):
        _, joint = _obs(pos, vel, targets, cmd, k, True)
        x = torch.cat([torch.from_numpy(joint), torch.from_numpy(acts).reshape(1, -1)], 1).float()
        with torch.no_grad():
            return critic(x.expand(a, 1, -1))[:, 0, 0]

    acts = np.random.default_rng(seed).uniform(-1, 1, (1, a, 2))
    perm = np.random.default_rng(seed + 1).permutation(a)
    base = q(pos, vel, targets, cmd, acts)
    torch.testing.assert_close(q(pos[:, perm], vel[:, perm], targets[perm], cmd[:, perm], acts[:, perm]),
                               base[perm], rtol=0, atol=1e-5)
    # the nearest neighbour's stored action moves critic i's value: the lookup reaches it
    from swarmctl.sim.observations import neighbour_index

    nearest = int(neighbour_index(pos, k)[0, 0, 0])
    moved = acts.copy()
    moved[0, nearest] = -moved[0, nearest] + 0.5
    assert not torch.isclose(q(pos, vel, targets, cmd, moved)[0], base[0])


def _learner(a: int, k: int = 3, batch: int = 16) -> MADDPG:
    d, j = obs_dim("neighbours", a, False, k), joint_obs_dim(a, False, "neighbours", k)
    cfg = MADDPGConfig(num_agents=a, obs_dim=d, joint_obs_dim=j, batch_size=batch)
    return MADDPG(cfg, actor=_actor(k, False), critic=_critic(k, False))


def _fill(buf: ReplayBuffer, a: int, k: int, seed: int) -> None:
    pos, vel, targets, _ = _state(seed, 32, a)
    obs, joint = _obs(pos, vel, targets, None, k, False)
    obs2, joint2 = _obs(pos + vel * 0.3, vel, targets, None, k, False)
    rng = np.random.default_rng(seed)
    buf.add(joint, rng.uniform(-1, 1, (32, a, 2)), rng.normal(size=(32, a)), np.zeros(32), joint2, obs, obs2)


def test_one_learner_updates_from_batches_of_any_drone_count():
    """The shared networks learn from a 3-drone and a 7-drone buffer alike; the parameter count stays put."""
    learner = _learner(3)
    n = learner.params.numel()
    before = learner.params.clone()
    gen = torch.Generator().manual_seed(0)
    for a in (3, 7, 2):
        d, j = obs_dim("neighbours", a, False, 3), joint_obs_dim(a, False, "neighbours", 3)
        buf = ReplayBuffer(256, a, j, d, shares_joint_obs=False)
        _fill(buf, a, 3, a)
        losses = learner.update(buf.sample_into(buf.new_batch(16), gen))
        assert losses is not None and all(torch.isfinite(v) for v in losses)
    assert learner.params.numel() == n
    assert not torch.equal(learner.params, before)
    assert not learner.fast_path


def test_the_critic_loss_falls_on_a_fixed_batch():
    """A smoke test of the shared critic's gradient: repeated updates fit a fixed batch's targets."""
    learner = _learner(4, batch=32)
    d, j = obs_dim("neighbours", 4, False, 3), joint_obs_dim(4, False, "neighbours", 3)
    buf = ReplayBuffer(32, 4, j, d, shares_joint_obs=False)
    _fill(buf, 4, 3, 5)
    batch = buf.gather_into(buf.new_batch(32), torch.arange(32))
    first = learner.update(batch)
    for _ in range(150):
        last = learner.update(batch)
    assert first is not None and last is not None
    assert float(last[0]) < 0.5 * float(first[0])
