"""One policy spec for every command: ``greedy``, ``orca``, ``zero``, a ``.npz``, a ``.pt`` checkpoint, or a run
directory.

``resolve_policy(spec, mission)`` is the only place a policy is loaded. ``sim``, ``eval``, ``fly``,
``train --init`` and ``export`` all call it, so a spec means the same thing everywhere:

| spec | what flies | needs torch |
|---|---|---|
| ``greedy`` | the classical baseline (``swarmctl.sim.greedy``) | no |
| ``orca`` | the second classical baseline, reciprocal velocity obstacles (``swarmctl.sim.orca``) | no |
| ``zero`` | zero velocity: every drone hovers | no |
| ``FILE.npz`` | a torch-free ``NumpyPolicy`` (``swarmctl export``) | no |
| ``FILE.pt`` | a checkpoint's online actors | yes |
| ``RUN_DIR`` | its ``final.pt`` (else ``last.pt``); its ``policy.npz`` when that is the same policy | only without it |

Loading never writes a file. A policy file is checked whole when it is loaded (``NumpyPolicy`` and
``swarmctl.learn.checkpoint.check_checkpoint``: every array's shape along the layer chain, dtypes, finite
weights, the recorded observation layout), then against the mission (drone count, observation layout), and
finally its actions at the mission's starts must be finite. All of it happens before anything connects or
flies; a refusal is a ``CheckpointError`` (exit 2) that names the file and the array or key.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from swarmctl.errors import CheckpointError, MissionError
from swarmctl.fly.policy import DeepSetsPolicy, NumpyPolicy
from swarmctl.learn.evaluate import Controller

if TYPE_CHECKING:
    from swarmctl.fly.runtime import LoadedPolicy
    from swarmctl.mission import Mission

PolicyKind = Literal["greedy", "orca", "zero", "npz", "checkpoint"]
BUILTIN = ("greedy", "orca", "zero")
"""The built-in policies: no file, no torch."""
SPEC_HELP = "greedy, orca, zero, a policy .npz, a .pt checkpoint, or a run directory"


# What an exported policy records about its checkpoint (``NumpyPolicy.metadata``).
METADATA_KEYS = (
    "mission_name",
    "mission_fingerprint",
    "observation_mode",
    "observation_last_command",
    "observation_neighbours",
    "network",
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


@dataclass
class ResolvedPolicy:
    """A policy spec, resolved against a mission.

    Attributes:
        kind: ``greedy``, ``orca``, ``zero``, ``npz`` or ``checkpoint``.
        label: what logs and tables call it (``greedy``, ``orca``, ``checkpoint runs/x/final.pt``, ...).
        controller: batched actions from observations and state (see ``Controller``).
        numpy_policy: the torch-free actors (``npz`` and ``checkpoint``), else None.
        checkpoint_path: the ``.pt`` behind a ``checkpoint`` spec, else None.
        notes: compatibility notes worth showing (e.g. a checkpoint from an earlier curriculum stage).
        any_count: it flies any number of drones, so ``fly`` can re-form without a lost one
            (``safety.on_drone_lost: reform``): the built-in controllers (array math over any A) and a policy file
            whose actors say so (``NumpyPolicy.flies_any_count``: the shared deep-sets actor); a joint MLP does not.
        classical: a classical built-in controller (greedy, orca), not a trained or hovering one; ``fly``'s
            deadlock hint asks it (a deadlock a classical controller flies into is the mission's geometry).

    Shapes:
        act(pos_m (E, A, 2), vel_m_s (E, A, 2)) -> (E, A, 2) in [-1, 1].
    """

    kind: PolicyKind
    label: str
    controller: Controller
    mission: Mission
    numpy_policy: NumpyPolicy | None = None
    checkpoint_path: Path | None = None
    notes: list[str] = field(default_factory=list)
    any_count: bool = False
    classical: bool = False

    def act(self, pos_m: np.ndarray, vel_m_s: np.ndarray, last_cmd: np.ndarray | None = None,
            targets_m: np.ndarray | None = None) -> np.ndarray:
        """Actions from state (the observation is built toward ``targets_m``, default the mission's first
        formation, in the mission's layout) and, for a mission with ``observation_last_command``, the last commands
        sent (normalized as actions; None: none sent yet).

        Shapes:
            pos_m, vel_m_s, last_cmd: (E, A, 2); targets_m: (A, 2) or (E, A, 2). Returns (E, A, 2).
        """
        from swarmctl.sim.observations import observe_mission

        tg = np.broadcast_to(np.asarray(self.mission.targets_m if targets_m is None else targets_m,
                                        dtype=np.float64), pos_m.shape)
        obs, _ = observe_mission(self.mission, pos_m, vel_m_s, last_cmd, tg)
        return np.asarray(self.controller(obs, pos_m, vel_m_s, tg), dtype=np.float64)

    def for_flight(self) -> LoadedPolicy:
        """This policy for one swarm's control loop (``fly``, ``agent``): actions for (A, 2) states, the current
        targets, and the last commands sent where the mission observes them. ``any_count`` says whether it may
        re-form without a lost drone (``safety.on_drone_lost: reform``)."""
        from swarmctl.fly.runtime import LoadedPolicy

        def act(pos: np.ndarray, vel: np.ndarray, last_cmd: np.ndarray | None = None, *,
                targets_m: np.ndarray | None = None) -> np.ndarray:
            return self.act(pos[None], vel[None], None if last_cmd is None else last_cmd[None],
                            None if targets_m is None else np.asarray(targets_m)[None])[0]

        return LoadedPolicy(act, self.label,
                            self.numpy_policy.observation_mode if self.numpy_policy is not None else None,
                            last_command=self.mission.observation_last_command, takes_targets=True,
                            any_count=self.any_count, classical=self.classical)

    def learner_state(self) -> dict[str, Any]:
        """The checkpoint's full learner state (actors, critics, optimizers) for ``train --init``.

        Raises:
            MissionError: the spec is not a checkpoint (greedy, orca, zero or a ``.npz`` hold no critics).
            CheckpointError: the networks do not fit the mission.
        """
        if self.checkpoint_path is None:
            raise MissionError(
                f"--init needs a checkpoint (a .pt file or a run directory), not {self.label}",
                hint="a .npz or a built-in policy holds no critics to fine-tune; pass runs/NAME",
            )
        from swarmctl.learn.checkpoint import layout_of, load_checkpoint
        from swarmctl.learn.maddpg import learner_for_mission

        path = self.checkpoint_path
        ckpt = load_checkpoint(path)
        lay = layout_of(self.mission)
        try:
            learner_for_mission(self.mission, lay["obs_dim"], lay["joint_obs_dim"]).load_state_dict(ckpt["learner"])
        except (ValueError, KeyError, TypeError, RuntimeError) as err:
            raise CheckpointError(
                f"cannot start from {path}: its networks (actor {ckpt.get('actor_sizes')}, critic "
                f"{ckpt.get('critic_sizes')}) do not fit mission {self.mission.name!r} ({err})",
                hint="set the mission's training.actor_hidden / critic_hidden to the checkpoint's, or drop --init",
            ) from None
        learner: dict[str, Any] = ckpt["learner"]
        return learner


def greedy_controller(mission: Mission) -> Controller:
    """The classical baseline (P-control + APF repulsion, ``swarmctl.sim.greedy``) as a ``Controller``."""
    from swarmctl.sim.greedy import GreedyParams, greedy_actions

    params = GreedyParams.from_mission(mission)

    def act(obs: np.ndarray, pos_m: np.ndarray, vel_m_s: np.ndarray, targets_m: np.ndarray) -> np.ndarray:
        return greedy_actions(pos_m, vel_m_s, targets_m, params)

    return act


def orca_controller(mission: Mission) -> Controller:
    """The ORCA baseline (reciprocal velocity obstacles, ``swarmctl.sim.orca``) as a ``Controller``."""
    from swarmctl.sim.orca import OrcaParams, orca_actions

    params = OrcaParams.from_mission(mission)

    def act(obs: np.ndarray, pos_m: np.ndarray, vel_m_s: np.ndarray, targets_m: np.ndarray) -> np.ndarray:
        return orca_actions(pos_m, vel_m_s, targets_m, params)

    return act


def zero_controller(obs: np.ndarray, pos_m: np.ndarray, vel_m_s: np.ndarray, targets_m: np.ndarray) -> np.ndarray:
    """Zero velocity for every drone: the swarm hovers where it is."""
    return np.zeros_like(pos_m)


def policy_controller(policy: Any) -> Controller:
    """Anything with ``act(obs) -> actions`` (``NumpyPolicy``, ``MADDPG``) as a ``Controller``."""

    def act(obs: np.ndarray, pos_m: np.ndarray, vel_m_s: np.ndarray, targets_m: np.ndarray) -> np.ndarray:
        return np.asarray(policy.act(obs))

    return act


def file_sha256(path: Path) -> str:
    """SHA-256 of a file's bytes (a checkpoint's identity, recorded by its export)."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def policy_from_checkpoint(ckpt: dict[str, Any], source: str = "checkpoint",
                           source_sha256: str | None = None) -> NumpyPolicy:
    """The online actors of a loaded checkpoint as a ``NumpyPolicy``.

    Args:
        ckpt: a checkpoint loaded with ``swarmctl.learn.checkpoint.load_checkpoint`` (torch).
        source: the file it came from, for error messages.
        source_sha256: that file's SHA-256, recorded in the policy's metadata as ``checkpoint_sha256`` so a
            run directory's ``policy.npz`` is known to be its ``final.pt``'s export.
    """
    from swarmctl.learn.networks import actor_spec

    if ckpt.get("network") == "deepsets":
        return _deepsets_policy(ckpt, source, source_sha256)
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
    if source_sha256 is not None:
        meta["checkpoint_sha256"] = source_sha256
    return NumpyPolicy(layers, meta, source)


def _deepsets_policy(ckpt: dict[str, Any], source: str, source_sha256: str | None) -> NumpyPolicy:
    """A ``deepsets`` checkpoint's shared actor as a torch-free ``DeepSetsPolicy``."""
    import torch

    from swarmctl.learn.checkpoint import deepsets_networks
    from swarmctl.learn.deepsets import linear_layers

    actor, _ = deepsets_networks(ckpt)
    # the flat buffer is ``parameters()`` in order (swarmctl.learn.networks.bind_to_flat_)
    torch.nn.utils.vector_to_parameters(ckpt["learner"]["actor_params"].float(), actor.parameters())

    def arrays(seq: torch.nn.Sequential) -> list[tuple[np.ndarray, np.ndarray]]:
        return [(lin.weight.detach().numpy().T.copy(), lin.bias.detach().numpy().copy()) for lin in linear_layers(seq)]

    meta = {k: ckpt[k] for k in (*METADATA_KEYS, "network", "observation_neighbours", "actor_phi_sizes")
            if k in ckpt}
    if source_sha256 is not None:
        meta["checkpoint_sha256"] = source_sha256
    return DeepSetsPolicy(arrays(actor.phi), arrays(actor.rho), meta, source)


def _checkpoint_policy(path: Path, mission: Mission | None) -> tuple[NumpyPolicy, list[str]]:
    from swarmctl.learn.checkpoint import check_compatible, load_checkpoint

    ckpt = load_checkpoint(path)
    notes = check_compatible(ckpt, mission, path) if mission is not None else []
    return policy_from_checkpoint(ckpt, str(path), file_sha256(path)), notes


def _run_dir_npz(run_dir: Path, checkpoint: Path) -> NumpyPolicy | None:
    """The run directory's ``policy.npz`` when its metadata says it is ``checkpoint``'s export (no torch then)."""
    npz = run_dir / "policy.npz"
    if not npz.is_file():
        return None
    pol = NumpyPolicy.load(npz)
    return pol if pol.metadata.get("checkpoint_sha256") == file_sha256(checkpoint) else None


def _npz_notes(pol: NumpyPolicy, mission: Mission | None, what: str) -> list[str]:
    """The notes ``check_compatible`` gives a checkpoint, for an exported policy's recorded metadata: another
    mission fingerprint, another action scale."""
    if mission is None:
        return []
    meta = pol.metadata
    notes = []
    recorded = meta.get("mission_fingerprint")
    if recorded is None:
        notes.append(f"{what} records no mission fingerprint (not written by `swarmctl export`): its layout fits "
                     f"mission {mission.name!r}, what it was trained on is unknown")
    elif recorded != mission.fingerprint():
        notes.append(f"{what} trained on mission {meta.get('mission_name')!r} (fingerprint "
                     f"{recorded}), this is {mission.name!r} ({mission.fingerprint()})")
    if abs(float(pol.max_speed_m_s) - float(mission.dynamics.max_speed_m_s)) > 1e-9:
        notes.append(f"{what}'s action scale is {pol.max_speed_m_s:g} m/s, the mission's "
                     f"{mission.dynamics.max_speed_m_s:g} m/s")
    return notes


def _load(path: Path, mission: Mission | None) -> tuple[PolicyKind, str, NumpyPolicy, Path | None, list[str]]:
    """A path spec -> (kind, label, actors, checkpoint path, notes)."""
    if path.is_dir():
        from swarmctl.learn.checkpoint import resolve_checkpoint_path

        checkpoint = resolve_checkpoint_path(path)
        pol = _run_dir_npz(path, checkpoint)
        if pol is None:
            pol, notes = _checkpoint_policy(checkpoint, mission)
        else:
            notes = _npz_notes(pol, mission, "checkpoint")
        return "checkpoint", f"checkpoint {checkpoint}", pol, checkpoint, notes
    if path.suffix == ".npz":
        pol = NumpyPolicy.load(path)
        return "npz", f"policy {path}", pol, None, _npz_notes(pol, mission, "policy")
    pol, notes = _checkpoint_policy(path, mission)
    return "checkpoint", f"checkpoint {path}", pol, path, notes


def _existing_path(spec: str | Path) -> Path:
    text = str(spec)
    path = Path(text)
    if not path.exists():
        hint = f"a policy is {SPEC_HELP}"
        if text == "maddpg":
            hint = "pass the trained policy itself: a run directory (runs/NAME), a .pt or a .npz file"
        raise MissionError(f"policy {text} does not exist: it is no file, no run directory and no built-in policy",
                           hint=hint)
    return path


def resolve_policy(spec: str | Path, mission: Mission) -> ResolvedPolicy:
    """Resolve a policy spec (see the module docstring) against ``mission``.

    Raises:
        MissionError: an unknown built-in name, or a path that does not exist.
        CheckpointError: the file is corrupt, foreign, or does not fit the mission.
    """
    text = str(spec)
    if text == "greedy":
        return ResolvedPolicy("greedy", "greedy", greedy_controller(mission), mission, any_count=True,
                              classical=True)
    if text == "orca":
        return ResolvedPolicy("orca", "orca", orca_controller(mission), mission, any_count=True, classical=True)
    if text == "zero":
        return ResolvedPolicy("zero", "zero", zero_controller, mission, any_count=True)
    kind, label, pol, checkpoint, notes = _load(_existing_path(spec), mission)
    pol.check_mission(mission)
    resolved = ResolvedPolicy(kind, label, policy_controller(pol), mission, pol, checkpoint, notes,
                              any_count=pol.flies_any_count)
    check_actions_at_starts(resolved)
    return resolved


def check_actions_at_starts(policy: ResolvedPolicy) -> None:
    """``CheckpointError`` unless the policy gives finite actions of shape (A, 2) at the mission's starts, at rest.

    Finite weights can still overflow (weights near float32's limit); this catches that before anything flies.
    """
    m = policy.mission
    pos = np.asarray(m.starts_m, dtype=np.float64)[None]
    actions = np.asarray(policy.act(pos, np.zeros_like(pos)))
    if actions.shape != pos.shape or not np.isfinite(actions).all():
        raise CheckpointError(
            f"{policy.label} gives {'non-finite ' if actions.shape == pos.shape else ''}actions of shape "
            f"{actions.shape} at mission {m.name!r}'s starts (expected finite, {pos.shape[1:]})",
            hint="its weights overflow float32: the training diverged or the file was edited; use another one",
        )


def export_policy(spec: str | Path, out: str | Path, mission: Mission | None = None) -> tuple[Path, NumpyPolicy]:
    """Write the torch-free actors of a policy spec (``.pt``, run directory or ``.npz``) to ``out`` (``.npz``).

    With a ``mission``, the policy is checked against it first.

    Raises:
        MissionError: a built-in policy (greedy, orca, zero) has no actors to export; a missing path.
        CheckpointError: a corrupt checkpoint, or one that does not fit ``mission``.
    """
    if str(spec) in BUILTIN:
        raise MissionError(f"--policy {spec} is built in: it has no trained actors to export",
                           hint="pass a run directory (runs/NAME) or a .pt checkpoint")
    _, _, pol, _, _ = _load(_existing_path(spec), mission)
    if mission is not None:
        pol.check_mission(mission)
    return pol.save(out), pol
