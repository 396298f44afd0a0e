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

``load_checkpoint`` checks the file whole (``check_checkpoint``) before anything uses it: the recorded layout
is self-consistent (``obs_dim`` is what ``observation_mode`` gives for ``num_drones``; the actor chain runs from
``obs_dim`` to 2 actions, the critic chain from the joint observation and every drone's actions to 1 value),
and every tensor of ``learner`` (online and target networks, Adam moments) is a floating tensor of the shape
those chains give, holding only finite values. The refusal names the file and the key (``learner.actor_params``).
A file holding pickled Python objects (a legacy or foreign ``.pt``) gets swarmctl's own message: swarmctl never
unpickles objects, and never suggests loading such a file with ``weights_only=False``.
"""

from __future__ import annotations

import math
import os
import pickle
import re
import warnings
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
    from swarmctl.sim.observations import joint_obs_dim, obs_dim

    a = mission.n_drones
    last = mission.observation_last_command
    mode, k = mission.observation, mission.observation_neighbours
    lay: dict[str, Any] = {
        "observation_mode": mode,
        "observation_last_command": last,
        "num_drones": a,
        "obs_dim": obs_dim(mode, a, last, k),
        "joint_obs_dim": joint_obs_dim(a, last, mode, k),
        "act_dim": 2,
    }
    if mode == "neighbours":
        lay["observation_neighbours"] = k
    if mission.training.network != "mlp":
        lay["network"] = mission.training.network
    return lay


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
    phi_sizes: dict[str, tuple[int, ...]] | None = None,
) -> dict[str, Any]:
    """Assemble the checkpoint dict (see the module docstring).

    For a ``deepsets`` network ``actor_sizes``/``critic_sizes`` are the heads' (rho's) widths and ``phi_sizes``
    gives the slot encoders' as ``{"actor": ..., "critic": ...}`` (recorded as ``actor_phi_sizes`` and
    ``critic_phi_sizes``).
    """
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
    if phi_sizes is not None:
        ckpt["actor_phi_sizes"] = list(phi_sizes["actor"])
        ckpt["critic_phi_sizes"] = list(phi_sizes["critic"])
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
        with warnings.catch_warnings():
            # torch 2.x warns about the pickle protocol of a foreign file before refusing it: the refusal is ours
            warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        raise _pickled_objects_error(path, err) from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, ValueError, OSError) as err:
        if "weights only load failed" in str(err).lower():
            raise _pickled_objects_error(path, err) from None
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
    check_checkpoint(ckpt, path)
    return ckpt


def _pickled_objects_error(path: Path, err: BaseException) -> CheckpointError:
    """swarmctl's message for a file torch's weights-only reader refused. torch's own text tells the user to
    load it with ``weights_only=False``, which would run any code in the file, so none of it is quoted except
    the name of a pickled object's class."""
    found = re.search(r"GLOBAL ([\w.]+)", str(err))
    if found is None:
        return CheckpointError(
            f"checkpoint {path} is corrupt, truncated or not a swarmctl checkpoint (it is not a file of plain "
            "values and tensors)",
            hint="pass a .pt file written by `swarmctl train` (runs/NAME/final.pt), or the run directory",
        )
    return CheckpointError(
        f"checkpoint {path} holds pickled Python objects ({found.group(1)}), not a swarmctl checkpoint's plain "
        "values and tensors; swarmctl never unpickles objects, because unpickling a file can run any code in it",
        hint="use a checkpoint written by this swarmctl (`swarmctl train`, runs/NAME/final.pt), or retrain",
    )


_BAD_WEIGHTS_HINT = "the checkpoint is corrupt or was edited; use another one (an earlier stageN.pt) or retrain"


def _positive_int(ckpt: dict[str, Any], key: str, path: Path) -> int:
    v = ckpt[key]
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise CheckpointError(f"checkpoint {path}: '{key}' is {v!r}, not a positive integer", hint=_BAD_WEIGHTS_HINT)
    return v


def _chain(ckpt: dict[str, Any], key: str, first: int, last: int, path: Path) -> tuple[int, ...]:
    """The recorded layer widths ``ckpt[key]``, checked to run from ``first`` inputs to ``last`` outputs."""
    sizes = ckpt.get(key)
    if (not isinstance(sizes, list | tuple) or len(sizes) < 2
            or any(isinstance(x, bool) or not isinstance(x, int) or x < 1 for x in sizes)):
        raise CheckpointError(f"checkpoint {path}: '{key}' is {sizes!r}, not a list of layer widths",
                              hint=_BAD_WEIGHTS_HINT)
    if sizes[0] != first or sizes[-1] != last:
        raise CheckpointError(
            f"checkpoint {path}: '{key}' is {list(sizes)}, but its layout needs {first} inputs and {last} outputs",
            hint=_BAD_WEIGHTS_HINT)
    return tuple(sizes)


def _check_tensor(t: object, key: str, shape: tuple[int, ...] | None, path: Path) -> None:
    import torch

    if not isinstance(t, torch.Tensor) or not t.is_floating_point():
        what = f"dtype {t.dtype}" if isinstance(t, torch.Tensor) else type(t).__name__
        raise CheckpointError(f"checkpoint {path}: '{key}' is {what}, not a floating-point tensor",
                              hint=_BAD_WEIGHTS_HINT)
    if shape is not None and tuple(t.shape) != shape:
        raise CheckpointError(f"checkpoint {path}: '{key}' has shape {tuple(t.shape)}, the recorded networks "
                              f"need {shape}", hint=_BAD_WEIGHTS_HINT)
    bad = ~torch.isfinite(t)
    if bool(bad.any()):
        raise CheckpointError(
            f"checkpoint {path}: '{key}' holds {int(bad.sum())} non-finite value(s) of {t.numel()}; a policy "
            "from it would fly NaN or infinite commands",
            hint="the training diverged or the file was damaged; use an earlier checkpoint (stageN.pt) or retrain")


def check_checkpoint(ckpt: dict[str, Any], path: str | Path = "checkpoint") -> None:
    """``CheckpointError`` unless the checkpoint is whole: a self-consistent layout, and every learner tensor
    finite, floating and of the shape its recorded networks give (see the module docstring).

    Args:
        ckpt: the loaded dict (``load_checkpoint`` calls this).
        path: the file, for the message.
    """
    import torch

    from swarmctl.learn.networks import actor_spec, critic_spec
    from swarmctl.sim.observations import OBSERVATION_MODES, joint_obs_dim, obs_dim

    path = Path(path)
    mode = ckpt["observation_mode"]
    if mode not in OBSERVATION_MODES:
        raise CheckpointError(f"checkpoint {path}: 'observation_mode' is {mode!r}, not one of "
                              f"{', '.join(OBSERVATION_MODES)}", hint=_BAD_WEIGHTS_HINT)
    a = _positive_int(ckpt, "num_drones", path)
    d = _positive_int(ckpt, "obs_dim", path)
    last = ckpt.get("observation_last_command", False)  # absent before the field existed: the paper's layout
    if not isinstance(last, bool):
        raise CheckpointError(f"checkpoint {path}: 'observation_last_command' is {last!r}, not true or false",
                              hint=_BAD_WEIGHTS_HINT)
    with_cmd = " with the last commands" if last else ""
    k = _positive_int(ckpt, "observation_neighbours", path) if mode == "neighbours" else 0
    if d != obs_dim(mode, a, last, k):
        raise CheckpointError(f"checkpoint {path}: 'obs_dim' is {d}, but '{mode}' observations{with_cmd} of {a} "
                              f"drones have size {obs_dim(mode, a, last, k)}", hint=_BAD_WEIGHTS_HINT)
    want_joint = joint_obs_dim(a, last, mode, k)
    joint = ckpt.get("joint_obs_dim", want_joint)
    if joint != want_joint:
        raise CheckpointError(f"checkpoint {path}: 'joint_obs_dim' is {joint!r}, {a} drones give "
                              f"{want_joint}", hint=_BAD_WEIGHTS_HINT)
    network = ckpt.get("network", "mlp")
    if network not in ("mlp", "deepsets") or (network == "deepsets" and mode != "neighbours"):
        raise CheckpointError(f"checkpoint {path}: 'network' is {network!r} with '{mode}' observations; swarmctl "
                              "knows 'mlp', and 'deepsets' on 'neighbours' observations", hint=_BAD_WEIGHTS_HINT)
    act = ckpt.get("act_dim", 2)
    if act != 2:
        raise CheckpointError(f"checkpoint {path}: 'act_dim' is {act!r}, swarmctl flies 2 actions per drone",
                              hint=_BAD_WEIGHTS_HINT)
    speed = ckpt["max_speed_m_s"]
    if isinstance(speed, bool) or not isinstance(speed, int | float) or not math.isfinite(speed) or speed <= 0:
        raise CheckpointError(f"checkpoint {path}: 'max_speed_m_s' is {speed!r}, not a positive finite number",
                              hint=_BAD_WEIGHTS_HINT)
    learner = ckpt["learner"]
    if not isinstance(learner, dict):
        raise CheckpointError(f"checkpoint {path}: 'learner' is a {type(learner).__name__}, not the learner's "
                              "state", hint=_BAD_WEIGHTS_HINT)
    if network == "deepsets":
        shapes = _deepsets_shapes(ckpt, k, last, path)
    else:
        actor = _chain(ckpt, "actor_sizes", d, 2, path)
        n_actor = actor_spec(a, d, actor[1:-1], 2).num_params
        shapes = {"actor_params": n_actor, "actor_target": n_actor}
    if "critic_sizes" in ckpt and network == "mlp":
        critic = _chain(ckpt, "critic_sizes", joint + 2 * a, 1, path)
        n_critic = critic_spec(a, joint, critic[1:-1], 2).num_params
        shapes |= {"critic_params": n_critic, "critic_target": n_critic}
    for name, n in shapes.items():
        if name not in learner:
            raise CheckpointError(f"checkpoint {path} lacks 'learner.{name}'", hint=_BAD_WEIGHTS_HINT)
        _check_tensor(learner[name], f"learner.{name}", None if n is None else (n,), path)
    # Everything else the learner saved (Adam moments and steps): moments the size of the parameters they belong
    # to, and every floating tensor finite. Other values (integer tensors, plain numbers) are left to the learner.
    for name, value in learner.items():
        if name in shapes:
            continue
        n = shapes.get(name.replace("_opt", "_params"))
        subs = value.items() if isinstance(value, dict) else [("", value)]
        for sub, t in subs:
            key = f"learner.{name}.{sub}" if sub else f"learner.{name}"
            if sub in ("exp_avg", "exp_avg_sq"):
                _check_tensor(t, key, None if n is None else (n,), path)
            elif isinstance(t, torch.Tensor) and t.is_floating_point():
                _check_tensor(t, key, None, path)


def deepsets_networks(ckpt: dict[str, Any]) -> tuple[Any, Any]:
    """The (actor, critic) ``swarmctl.learn.deepsets`` modules a ``deepsets`` checkpoint's sizes describe (zero
    weights; load ``learner`` into them)."""
    from swarmctl.learn.deepsets import SharedDeepSetsActor, SharedPooledCritic

    k, last = int(ckpt["observation_neighbours"]), bool(ckpt.get("observation_last_command", False))
    actor = SharedDeepSetsActor(k, last, ckpt["actor_phi_sizes"][1:], ckpt["actor_sizes"][1:-1])
    critic = SharedPooledCritic(k, last, ckpt["critic_phi_sizes"][1:], ckpt["critic_sizes"][1:-1])
    return actor, critic


def _deepsets_shapes(ckpt: dict[str, Any], k: int, last: bool, path: Path) -> dict[str, int | None]:
    """The learner tensors' lengths a ``deepsets`` checkpoint's recorded widths give (``CheckpointError`` if the
    widths do not chain)."""
    from swarmctl.learn.deepsets import ACT_DIM
    from swarmctl.learn.networks import num_parameters
    from swarmctl.sim.observations import neighbour_columns

    own, slots = neighbour_columns(k, last)
    own_dim, slot_dim = int(own.shape[0]), int(slots.shape[1]) - 1
    for key in ("actor_phi_sizes", "critic_phi_sizes", "critic_sizes"):
        if key not in ckpt:
            raise CheckpointError(f"checkpoint {path} lacks '{key}' (a deepsets network records it)",
                                  hint=_BAD_WEIGHTS_HINT)
    aphi = _chain(ckpt, "actor_phi_sizes", slot_dim, ckpt["actor_phi_sizes"][-1], path)
    cphi = _chain(ckpt, "critic_phi_sizes", slot_dim + ACT_DIM, ckpt["critic_phi_sizes"][-1], path)
    _chain(ckpt, "actor_sizes", own_dim + 2 * aphi[-1], ACT_DIM, path)
    _chain(ckpt, "critic_sizes", own_dim + ACT_DIM + 2 * cphi[-1], 1, path)
    actor, critic = deepsets_networks(ckpt)
    na, nc = num_parameters(actor), num_parameters(critic)
    return {"actor_params": na, "actor_target": na, "critic_params": nc, "critic_target": nc}


def check_compatible(ckpt: dict[str, Any], mission: Mission, path: str | Path = "checkpoint") -> list[str]:
    """Raise ``CheckpointError`` if the checkpoint cannot drive ``mission``; return notes on softer differences.

    Hard mismatches: drone count, observation mode or size. Notes: another mission fingerprint (targets,
    rewards, ... changed) or action scale.
    """
    want = layout_of(mission)
    shared = ckpt.get("network", "mlp") == "deepsets"  # one shared actor: it flies any drone count
    if ckpt["num_drones"] != want["num_drones"] and not shared:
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
