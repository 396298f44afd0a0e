"""Checkpoints: weights plus the facts needed to use them safely, loaded weights-only.

A checkpoint is a ``torch.save`` of a dict of plain values and tensors (never pickled objects), read back with
``torch.load(weights_only=True)`` so a file from elsewhere cannot run code. It holds:

- ``format``/``version``; the mission's ``name`` and ``fingerprint``;
- the observation layout (``observation_mode``, ``num_drones``, ``obs_dim``, ``joint_obs_dim``), the network
  sizes, the action scale (``max_speed_m_s``: action 1 = this many m/s) and the control period;
- the curriculum stage it was taken at (``stage_index``, ``threshold_m``, ``num_stages``, ``finished``);
- ``learner``: actors, critics, targets, Adam states (``MADDPG.state_dict``);
- optionally ``trainer``: counters, stage windows, RNG states and the replay buffer, for ``--resume``;
- optionally ``provenance``: where the weights came from (``backend``: surrogate or sitl; ``init``: the
  checkpoint a run started from; ``swarm``: the live swarm it was fine-tuned on). Plain strings.

A file that is not a checkpoint, is truncated or corrupt, or does not fit the mission (another drone count or
observation layout) raises ``CheckpointError`` (exit code 2) naming the file and the mismatch.
"""

from __future__ import annotations

import os
import pickle
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

from swarmctl.errors import CheckpointError

if TYPE_CHECKING:
    from swarmctl.mission import Mission

FORMAT = "swarmctl-checkpoint"
VERSION = 1


def layout_of(mission: Mission) -> dict[str, Any]:
    """The observation/action layout a policy for ``mission`` must have."""
    from swarmctl.sim.observations import obs_dim

    a = mission.n_drones
    return {
        "observation_mode": mission.observation,
        "num_drones": a,
        "obs_dim": obs_dim(mission.observation, a),
        "joint_obs_dim": 4 * a,
        "act_dim": 2,
    }


def build_checkpoint(
    mission: Mission,
    learner_state: dict,
    actor_sizes: tuple[int, ...],
    critic_sizes: tuple[int, ...],
    *,
    stage_index: int,
    threshold_m: float,
    num_stages: int,
    finished: bool,
    trainer_state: dict | None = None,
    provenance: dict[str, str] | None = None,
) -> dict[str, Any]:
    """Assemble the checkpoint dict (see the module docstring)."""
    ckpt: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "mission_name": mission.name,
        "mission_fingerprint": mission.fingerprint(),
        **layout_of(mission),
        "actor_sizes": list(actor_sizes),
        "critic_sizes": list(critic_sizes),
        "max_speed_m_s": float(mission.dynamics.max_speed_m_s),
        "control_period_s": float(mission.control_period_s),
        "stage_index": int(stage_index),
        "threshold_m": float(threshold_m),
        "num_stages": int(num_stages),
        "finished": bool(finished),
        "learner": learner_state,
    }
    if trainer_state is not None:
        ckpt["trainer"] = trainer_state
    if provenance:
        ckpt["provenance"] = {str(k): str(v) for k, v in provenance.items()}
    return ckpt


def save_checkpoint(path: str | Path, ckpt: dict[str, Any]) -> Path:
    """Write atomically (temp file + rename), so an interrupted save never leaves a half file behind."""
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(ckpt, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint weights-only; ``CheckpointError`` if it is missing, corrupt or not a checkpoint."""
    import torch

    path = Path(path)
    hint = "pass a .pt file written by `swarmctl train` (runs/NAME/final.pt), or the run directory"
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist", hint=hint)
    if path.is_dir():
        raise CheckpointError(f"checkpoint {path} is a directory", hint=hint)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, pickle.UnpicklingError, EOFError, zipfile.BadZipFile, ValueError, OSError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(
            f"checkpoint {path} is corrupt, truncated or not a swarmctl checkpoint ({first[:200]})", hint=hint
        ) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a swarmctl checkpoint (no '{FORMAT}' header)", hint=hint)
    if ckpt.get("version") != VERSION:
        raise CheckpointError(
            f"checkpoint {path} has format version {ckpt.get('version')}, this swarmctl reads {VERSION}",
            hint="retrain with this swarmctl version",
        )
    for key in ("learner", "observation_mode", "num_drones", "obs_dim", "actor_sizes", "max_speed_m_s"):
        if key not in ckpt:
            raise CheckpointError(f"checkpoint {path} lacks '{key}' (corrupt or hand-edited)", hint=hint)
    return ckpt


def check_compatible(ckpt: dict[str, Any], mission: Mission, path: str | Path = "checkpoint") -> list[str]:
    """Raise ``CheckpointError`` if the checkpoint cannot drive ``mission``; return notes on softer differences.

    Hard mismatches: drone count, observation mode or size. Notes: another mission fingerprint (targets,
    rewards, ... changed) or action scale.
    """
    want = layout_of(mission)
    if ckpt["num_drones"] != want["num_drones"]:
        raise CheckpointError(
            f"checkpoint {path} was trained for {ckpt['num_drones']} drones, mission {mission.name!r} has "
            f"{want['num_drones']}",
            hint="use a checkpoint trained on this mission, or train one: swarmctl train MISSION",
        )
    if ckpt["observation_mode"] != want["observation_mode"] or ckpt["obs_dim"] != want["obs_dim"]:
        raise CheckpointError(
            f"checkpoint {path} expects '{ckpt['observation_mode']}' observations of size {ckpt['obs_dim']}, "
            f"mission {mission.name!r} gives '{want['observation_mode']}' of size {want['obs_dim']}",
            hint="set the mission's `observation:` to the checkpoint's, or retrain",
        )
    notes = []
    if ckpt.get("mission_fingerprint") != mission.fingerprint():
        notes.append(
            f"checkpoint trained on mission {ckpt.get('mission_name')!r} (fingerprint {ckpt.get('mission_fingerprint')}), "
            f"this is {mission.name!r} ({mission.fingerprint()})"
        )
    if abs(float(ckpt["max_speed_m_s"]) - float(mission.dynamics.max_speed_m_s)) > 1e-9:
        notes.append(
            f"checkpoint's action scale is {ckpt['max_speed_m_s']} m/s, the mission's {mission.dynamics.max_speed_m_s} m/s"
        )
    return notes


def resolve_checkpoint_path(path: str | Path) -> Path:
    """A ``.pt`` file as given, or for a run directory its ``final.pt`` (else its latest ``last.pt``)."""
    p = Path(path)
    if p.is_dir():
        for name in ("final.pt", "last.pt"):
            if (p / name).is_file():
                return p / name
        raise CheckpointError(
            f"run directory {p} has no final.pt or last.pt",
            hint="pass a checkpoint file, or a directory written by `swarmctl train --out DIR`",
        )
    return p
