"""``swarmctl export``: a checkpoint's actors -> a torch-free ``NumpyPolicy`` ``.npz``."""

from __future__ import annotations

from pathlib import Path

from swarmctl.errors import CheckpointError
from swarmctl.fly.policy import NumpyPolicy
from swarmctl.learn.checkpoint import load_checkpoint, resolve_checkpoint_path
from swarmctl.learn.networks import actor_spec

METADATA_KEYS = (
    "mission_name",
    "mission_fingerprint",
    "observation_mode",
    "num_drones",
    "obs_dim",
    "joint_obs_dim",
    "act_dim",
    "actor_sizes",
    "max_speed_m_s",
    "control_period_s",
    "stage_index",
    "threshold_m",
    "num_stages",
    "finished",
)


def policy_from_checkpoint(ckpt: dict, source: str = "checkpoint") -> NumpyPolicy:
    """The online actors of a loaded checkpoint as a ``NumpyPolicy``."""
    sizes = tuple(int(s) for s in ckpt["actor_sizes"])
    spec = actor_spec(int(ckpt["num_drones"]), sizes[0], sizes[1:-1], sizes[-1])
    flat = ckpt["learner"].get("actor_params") if isinstance(ckpt["learner"], dict) else None
    if flat is None or tuple(flat.shape) != (spec.num_params,):
        got = None if flat is None else tuple(flat.shape)
        raise CheckpointError(
            f"{source}: actor weights of shape {got} do not match actor sizes {list(sizes)}",
            hint="the checkpoint is corrupt or was edited; retrain or use another one",
        )
    layers = [(w.numpy().copy(), b[:, 0, :].numpy().copy()) for w, b in spec.views(flat.float())]
    meta = {k: ckpt[k] for k in METADATA_KEYS if k in ckpt}
    return NumpyPolicy(layers, meta)


def export_policy(checkpoint: str | Path, out: str | Path) -> Path:
    """Read ``checkpoint`` (a ``.pt`` or a run directory) and write its actors to ``out`` (``.npz``)."""
    path = resolve_checkpoint_path(checkpoint)
    ckpt = load_checkpoint(path)
    return policy_from_checkpoint(ckpt, str(path)).save(out)
