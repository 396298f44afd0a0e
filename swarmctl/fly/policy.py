"""The torch-free policy: the trained actors as plain numpy arrays (what runs on a Raspberry Pi).

``swarmctl export`` writes a ``.npz`` with, for every actor layer l, ``w{l}`` ``(A, in, out)`` and ``b{l}``
``(A, out)`` float32 arrays, and ``metadata``: a JSON string (format, observation layout, action scale, network
sizes, mission name and fingerprint, curriculum stage). Loading never unpickles (``allow_pickle=False``).
``NumpyPolicy.act`` computes ``tanh(... relu(o @ W0 + b0) ...)`` per agent, matching the torch actors within
1e-5 (tested). This module imports numpy only.

A policy is checked whole when it is built or loaded (``check_policy_arrays``), so a bad file is refused before
anything connects or arms, never in the control loop: the recorded layout is self-consistent (``obs_dim`` is
what ``observation_mode`` gives for ``num_drones``; ``actor_sizes``, where recorded, is the layer chain), every
array has the shape of the layer chain (``w0`` takes ``obs_dim`` inputs, each layer takes what the previous one
gives, the last gives 2 actions, every array has one row per drone), a floating dtype, and only finite values.
A file with arrays the format does not name is refused too. Every refusal is a ``CheckpointError`` naming the
file and the key.

A shared actor (``network: deepsets`` in the metadata, ``swarmctl.learn.deepsets``) is stored as one set of
weights for every drone instead, ``phi_w{l}``/``phi_b{l}`` and ``rho_w{l}``/``rho_b{l}``, and loads as a
``DeepSetsPolicy``: it reads the ``neighbours`` observation and flies any drone count, so ``check_mission``
checks its layout only.
"""

from __future__ import annotations

import json
import math
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, TypeGuard

import numpy as np

from swarmctl.errors import CheckpointError

if TYPE_CHECKING:
    from swarmctl.mission import Mission

POLICY_FORMAT = "swarmctl-numpy-policy"
POLICY_VERSION = 1
ACT_DIM = 2
"""Actions per drone: a horizontal velocity (east, north), normalized to [-1, 1]."""
NETWORKS = ("mlp", "deepsets")
"""``mlp``: one MLP per drone, tied to the drone count; ``deepsets``: one shared actor for any drone count."""
REEXPORT_HINT = "re-export it from its checkpoint: swarmctl export --checkpoint runs/NAME/final.pt --out policy.npz"


def _is_int(v: object) -> TypeGuard[int | np.integer]:
    return isinstance(v, int | np.integer) and not isinstance(v, bool | np.bool_)


def check_policy_metadata(meta: object, source: str) -> None:
    """``CheckpointError`` unless ``meta`` records a usable, self-consistent observation/action layout.

    Args:
        meta: the policy's metadata (the ``.npz``'s ``metadata`` JSON, or what a checkpoint records).
        source: the file it came from, for the message.
    """
    from swarmctl.sim.observations import OBSERVATION_MODES, joint_obs_dim, obs_dim

    if not isinstance(meta, dict):
        raise CheckpointError(f"policy {source}: metadata is a {type(meta).__name__}, not a JSON object",
                              hint=REEXPORT_HINT)
    for key in ("observation_mode", "num_drones", "obs_dim", "max_speed_m_s"):
        if key not in meta:
            raise CheckpointError(f"policy {source}: metadata lacks '{key}'", hint=REEXPORT_HINT)
    mode, a, d = meta["observation_mode"], meta["num_drones"], meta["obs_dim"]
    if mode not in OBSERVATION_MODES:
        raise CheckpointError(f"policy {source}: metadata 'observation_mode' is {mode!r}, not one of "
                              f"{', '.join(OBSERVATION_MODES)}", hint=REEXPORT_HINT)
    for key, v in (("num_drones", a), ("obs_dim", d)):
        if not _is_int(v) or int(v) < 1:
            raise CheckpointError(f"policy {source}: metadata '{key}' is {v!r}, not a positive integer",
                                  hint=REEXPORT_HINT)
    last = meta.get("observation_last_command", False)  # absent in policies exported before the field existed
    if not isinstance(last, bool):
        raise CheckpointError(f"policy {source}: metadata 'observation_last_command' is {last!r}, not true or "
                              "false", hint=REEXPORT_HINT)
    k = meta.get("observation_neighbours", 0)
    if mode == "neighbours" and (not _is_int(k) or not 1 <= int(k) <= 32):
        raise CheckpointError(f"policy {source}: metadata 'observation_neighbours' is {k!r}, not a neighbour "
                              "count from 1 to 32", hint=REEXPORT_HINT)
    k = int(k) if mode == "neighbours" else 0
    want = obs_dim(mode, int(a), last, k)
    if int(d) != want:
        with_cmd = " with the last commands" if last else ""
        raise CheckpointError(
            f"policy {source}: metadata says '{mode}' observations{with_cmd} of size {d} for {a} drones, but that "
            f"layout has size {want}", hint=REEXPORT_HINT)
    speed = meta["max_speed_m_s"]
    if isinstance(speed, bool) or not isinstance(speed, int | float) or not math.isfinite(speed) or speed <= 0:
        raise CheckpointError(f"policy {source}: metadata 'max_speed_m_s' is {speed!r}, not a positive finite "
                              "number", hint=REEXPORT_HINT)
    if "act_dim" in meta and meta["act_dim"] != ACT_DIM:
        raise CheckpointError(f"policy {source}: metadata 'act_dim' is {meta['act_dim']!r}, swarmctl flies "
                              f"{ACT_DIM} actions per drone", hint=REEXPORT_HINT)
    joint = joint_obs_dim(int(a), last, mode, k)
    if "joint_obs_dim" in meta and meta["joint_obs_dim"] != joint:
        raise CheckpointError(f"policy {source}: metadata 'joint_obs_dim' is {meta['joint_obs_dim']!r}, "
                              f"{a} drones give {joint}", hint=REEXPORT_HINT)
    network = meta.get("network", "mlp")
    if network not in NETWORKS:
        raise CheckpointError(f"policy {source}: metadata 'network' is {network!r}, not one of "
                              f"{', '.join(NETWORKS)}", hint=REEXPORT_HINT)
    if network == "deepsets" and mode != "neighbours":
        raise CheckpointError(f"policy {source}: a 'deepsets' network reads 'neighbours' observations, the "
                              f"metadata says {mode!r}", hint=REEXPORT_HINT)


def check_policy_arrays(layers: list[tuple[np.ndarray, np.ndarray]], meta: dict[str, Any], source: str) -> None:
    """``CheckpointError`` unless the layers are the whole, finite actor chain the metadata records.

    ``w{l}`` must be ``(A, in_l, out_l)`` and ``b{l}`` ``(A, out_l)``, with ``in_0 = obs_dim``,
    ``in_l = out_{l-1}`` and a last ``out`` of 2; floating dtypes; finite values; and ``actor_sizes``, where
    the metadata records it, equal to ``[in_0, out_0, ..., out_last]``.

    Args:
        layers: ``(w, b)`` per layer, input layer first (``b`` as stored: ``(A, out)``).
        meta: the checked metadata (``check_policy_metadata``).
        source: the file they came from, for the message.
    """
    a, d = int(meta["num_drones"]), int(meta["obs_dim"])
    if not layers:
        raise CheckpointError(f"policy {source} has no layers", hint=REEXPORT_HINT)
    sizes = [d]
    for i, (w, b) in enumerate(layers):
        for key, arr, ndim in ((f"w{i}", w, 3), (f"b{i}", b, 2)):
            if not isinstance(arr, np.ndarray) or arr.dtype.kind != "f":
                what = type(arr).__name__ if not isinstance(arr, np.ndarray) else f"dtype {arr.dtype}"
                raise CheckpointError(f"policy {source}: '{key}' has {what}, not floating-point weights "
                                      "(float32)", hint=REEXPORT_HINT)
            if arr.ndim != ndim or arr.shape[0] != a:
                want = f"({a}, in, out)" if ndim == 3 else f"({a}, out)"
                raise CheckpointError(f"policy {source}: '{key}' has shape {arr.shape}, expected {want}: one "
                                      f"row per drone of {a}", hint=REEXPORT_HINT)
        if w.shape[1] != sizes[-1]:
            feeds = "the observation" if i == 0 else f"'w{i - 1}'"
            raise CheckpointError(
                f"policy {source}: 'w{i}' has shape {w.shape}, so it takes {w.shape[1]} inputs, but {feeds} "
                f"gives {sizes[-1]}", hint=REEXPORT_HINT)
        if b.shape[1] != w.shape[2]:
            raise CheckpointError(f"policy {source}: 'b{i}' has shape {b.shape}, but 'w{i}' {w.shape} gives "
                                  f"{w.shape[2]} outputs", hint=REEXPORT_HINT)
        sizes.append(int(w.shape[2]))
    if sizes[-1] != ACT_DIM:
        last = len(layers) - 1
        raise CheckpointError(f"policy {source}: the last layer 'w{last}' {layers[last][0].shape} gives "
                              f"{sizes[-1]} outputs, not {ACT_DIM} actions", hint=REEXPORT_HINT)
    recorded = meta.get("actor_sizes")
    if recorded is not None and (not isinstance(recorded, list | tuple)
                                 or [int(s) if _is_int(s) else s for s in recorded] != sizes):
        raise CheckpointError(f"policy {source}: metadata 'actor_sizes' is {recorded!r}, the arrays are {sizes}",
                              hint=REEXPORT_HINT)
    for i, (w, b) in enumerate(layers):
        for key, arr in ((f"w{i}", w), (f"b{i}", b)):
            bad = ~np.isfinite(arr)
            if bad.any():
                first = tuple(int(x) for x in np.argwhere(bad)[0])
                raise CheckpointError(
                    f"policy {source}: '{key}' holds {int(bad.sum())} non-finite value(s) of {arr.size} "
                    f"(first at {first}: {arr[first]}); such a policy would fly NaN or infinite commands",
                    hint="the training diverged or the file was damaged; use an earlier checkpoint, or retrain")


class NumpyPolicy:
    """A batch of per-agent MLP actors in numpy.

    Attributes:
        observation_mode: ``joint``, ``local`` or ``relative`` (the actors' input layout).
        num_drones: A. obs_dim: per-actor input size. max_speed_m_s: action 1 = this many m/s.
        metadata: everything the export recorded.

    Shapes:
        act(obs (E, A, obs_dim)) -> (E, A, 2) in [-1, 1].
    """

    flies_any_count: ClassVar[bool] = False
    """Whether the actors fly any number of drones (so ``safety.on_drone_lost: reform`` can fly the N - 1 left):
    a joint MLP has one actor per drone it was trained for, so it flies exactly ``num_drones``."""

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray]], metadata: dict[str, Any],
                 source: str = "policy") -> None:
        """Check the layers whole (``check_policy_arrays``) and keep them.

        Args:
            layers: ``(w (A, in, out), b (A, out))`` per layer, input layer first.
            metadata: the layout and provenance (see the module docstring).
            source: the file they came from, for error messages.

        Raises:
            CheckpointError: the layers or the metadata are not a whole, finite actor chain.
        """
        check_policy_metadata(metadata, source)
        check_policy_arrays(layers, metadata, source)
        self.layers = [
            (np.ascontiguousarray(w, np.float32), np.ascontiguousarray(b, np.float32)[:, None, :])
            for w, b in layers
        ]
        self.metadata = dict(metadata)
        self.observation_mode: str = metadata["observation_mode"]
        self.num_drones: int = int(metadata["num_drones"])
        self.obs_dim: int = int(metadata["obs_dim"])
        self.last_command: bool = bool(metadata.get("observation_last_command", False))
        self.max_speed_m_s: float = float(metadata["max_speed_m_s"])

    @classmethod
    def load(cls, path: str | Path) -> NumpyPolicy:
        """Read a ``.npz`` written by ``swarmctl export``; ``CheckpointError`` if missing, corrupt or foreign."""
        path = Path(path)
        hint = "export one with: swarmctl export --checkpoint runs/NAME/final.pt --out policy.npz"
        if not path.is_file():
            raise CheckpointError(f"policy file {path} does not exist", hint=hint)
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["metadata"]))
                if not isinstance(meta, dict):
                    raise ValueError("metadata is not a JSON object")
                if meta.get("format") != POLICY_FORMAT or meta.get("version") != POLICY_VERSION:
                    raise CheckpointError(
                        f"{path} is not a swarmctl numpy policy of version {POLICY_VERSION} "
                        f"(format {meta.get('format')!r}, version {meta.get('version')!r})",
                        hint=hint,
                    )
                if meta.get("network") == "deepsets":
                    return DeepSetsPolicy._from_npz(z, meta, str(path))
                n = meta.get("num_layers")
                if not _is_int(n) or int(n) < 1:
                    raise CheckpointError(f"policy {path}: metadata 'num_layers' is {n!r}, not a positive integer",
                                          hint=REEXPORT_HINT)
                names = {"metadata", *(f"{k}{i}" for i in range(int(n)) for k in "wb")}
                missing = sorted(names - set(z.files))
                extra = sorted(set(z.files) - names)
                if missing or extra:
                    raise CheckpointError(
                        f"policy {path} records {n} layers but "
                        + ("lacks " + ", ".join(f"'{k}'" for k in missing) if missing else "")
                        + (" and " if missing and extra else "")
                        + ("has arrays it does not name: " + ", ".join(f"'{k}'" for k in extra) if extra else ""),
                        hint=REEXPORT_HINT,
                    )
                layers = [(z[f"w{i}"], z[f"b{i}"]) for i in range(int(n))]
        except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError, json.JSONDecodeError) as err:
            raise CheckpointError(
                f"policy file {path} is corrupt or not a swarmctl policy ({type(err).__name__}: {str(err)[:120]})",
                hint=hint,
            ) from None
        return cls(layers, meta, str(path))

    def save(self, path: str | Path) -> Path:
        """Write the ``.npz`` (see the module docstring)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {
            **self.metadata,
            "format": POLICY_FORMAT,
            "version": POLICY_VERSION,
            "num_layers": len(self.layers),
        }
        arrays: dict[str, np.ndarray] = {"metadata": np.array(json.dumps(meta, sort_keys=True))}
        for i, (w, b) in enumerate(self.layers):
            arrays[f"w{i}"] = w
            arrays[f"b{i}"] = b[:, 0, :]
        with open(path, "wb") as f:
            # numpy's stub types `**kwds` as ArrayLike but checks a `**dict` against `allow_pickle: bool` too
            np.savez(f, **arrays)  # type: ignore[arg-type]
        return path

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions for every drone.

        Finite weights can still overflow float32 on large inputs: the actions are then NaN or inf, silently;
        callers that fly them check (``swarmctl.fly.runtime`` treats them as a policy fault).

        Shapes:
            obs: (E, A, obs_dim) (or (A, obs_dim) for one swarm). Returns the same leading shape with 2 actions.
        """
        x = np.asarray(obs, dtype=np.float32)
        single = x.ndim == 2
        if single:
            x = x[None]
        if x.shape[1:] != (self.num_drones, self.obs_dim):
            raise ValueError(
                f"obs shape {x.shape} does not fit ({self.num_drones}, {self.obs_dim}) per swarm"
            )
        h = np.swapaxes(x, 0, 1)  # (A, E, D)
        last = len(self.layers) - 1
        # Weights that overflow float32 give inf/NaN actions; the caller checks them (the flight runtime lands on
        # them as a policy fault), so numpy's warnings would only be noise on the operator's terminal.
        with np.errstate(over="ignore", invalid="ignore"):
            for i, (w, b) in enumerate(self.layers):
                h = np.matmul(h, w) + b
                if i < last:
                    np.maximum(h, 0.0, out=h)
            np.tanh(h, out=h)
        out = np.swapaxes(h, 0, 1)
        return out[0] if single else out

    def check_mission(self, mission: Mission) -> None:
        """``CheckpointError`` (exit 2) if this policy cannot fly ``mission`` (drone count, observation layout)."""
        if mission.n_drones != self.num_drones:
            raise CheckpointError(
                f"policy was trained for {self.num_drones} drones, mission {mission.name!r} has {mission.n_drones}",
                hint="use a policy exported from a checkpoint trained on this mission",
            )
        self._check_layout(mission)

    def _check_layout(self, mission: Mission) -> None:
        """``CheckpointError`` unless ``mission`` gives this policy's observation layout (mode, commands, size)."""
        from swarmctl.sim.observations import obs_dim

        want = obs_dim(mission.observation, mission.n_drones, mission.observation_last_command,
                       mission.observation_neighbours)
        if (mission.observation != self.observation_mode or mission.observation_last_command != self.last_command
                or want != self.obs_dim):
            def layout(mode: str, last: bool) -> str:
                return f"'{mode}'" + (" with the last commands" if last else "")

            raise CheckpointError(
                f"policy expects {layout(self.observation_mode, self.last_command)} observations of size "
                f"{self.obs_dim}, mission {mission.name!r} gives "
                f"{layout(mission.observation, mission.observation_last_command)} of size {want}",
                hint="set the mission's `observation:` and `observation_last_command:` to the policy's, or retrain",
            )


def _check_chain(layers: list[tuple[np.ndarray, np.ndarray]], first: int, last: int, name: str,
                 source: str) -> list[int]:
    """``CheckpointError`` unless ``layers`` (``w (in, out)``, ``b (out,)``) run from ``first`` to ``last``
    values with floating, finite weights; returns the widths."""
    if not layers:
        raise CheckpointError(f"policy {source} has no '{name}' layers", hint=REEXPORT_HINT)
    sizes = [first]
    for i, (w, b) in enumerate(layers):
        for key, arr, ndim in ((f"{name}_w{i}", w, 2), (f"{name}_b{i}", b, 1)):
            if not isinstance(arr, np.ndarray) or arr.dtype.kind != "f" or arr.ndim != ndim:
                what = (type(arr).__name__ if not isinstance(arr, np.ndarray)
                        else f"dtype {arr.dtype} and shape {arr.shape}")
                want = "(in, out)" if ndim == 2 else "(out,)"
                raise CheckpointError(f"policy {source}: '{key}' has {what}, expected floating weights of shape "
                                      f"{want} (one set shared by every drone)", hint=REEXPORT_HINT)
            if not np.isfinite(arr).all():
                raise CheckpointError(f"policy {source}: '{key}' holds non-finite values; such a policy would fly "
                                      "NaN or infinite commands",
                                      hint="the training diverged or the file was damaged; retrain")
        if w.shape[0] != sizes[-1] or b.shape[0] != w.shape[1]:
            raise CheckpointError(f"policy {source}: '{name}_w{i}' {w.shape} / '{name}_b{i}' {b.shape} do not "
                                  f"continue the chain from {sizes[-1]} values", hint=REEXPORT_HINT)
        sizes.append(int(w.shape[1]))
    if last and sizes[-1] != last:
        raise CheckpointError(f"policy {source}: the '{name}' layers give {sizes[-1]} outputs, not {last}",
                              hint=REEXPORT_HINT)
    return sizes


class DeepSetsPolicy(NumpyPolicy):
    """The shared deep-sets actor (``swarmctl.learn.deepsets``) in numpy: one set of weights for every drone.

    The ``.npz`` holds ``phi_w{l}`` ``(in, out)``, ``phi_b{l}`` ``(out,)`` (the slot encoder, ReLU after every
    layer) and ``rho_w{l}``, ``rho_b{l}`` (the head, ReLU between layers, tanh out), with metadata
    ``network: deepsets``, ``num_phi_layers``, ``num_rho_layers`` and the ``neighbours`` layout
    (``observation_neighbours``). ``num_drones`` records what it was trained on; it flies any drone count.

    Shapes:
        act(obs (E, A, obs_dim)) -> (E, A, 2) in [-1, 1], any A.
    """

    flies_any_count: ClassVar[bool] = True
    """One shared actor over a fixed number of neighbour slots: any drone count flies (``reform`` included)."""

    def __init__(self, phi: list[tuple[np.ndarray, np.ndarray]], rho: list[tuple[np.ndarray, np.ndarray]],
                 metadata: dict[str, Any], source: str = "policy") -> None:
        """Check the layers whole and keep them (``CheckpointError`` if they or the metadata do not fit)."""
        from swarmctl.sim.observations import neighbour_columns

        check_policy_metadata(metadata, source)
        if metadata.get("network") != "deepsets":
            raise CheckpointError(f"policy {source}: metadata 'network' is {metadata.get('network')!r}, a shared "
                                  "actor's is 'deepsets'", hint=REEXPORT_HINT)
        k = int(metadata["observation_neighbours"])
        last = bool(metadata.get("observation_last_command", False))
        own, slots = neighbour_columns(k, last)
        phi_sizes = _check_chain(phi, int(slots.shape[1]) - 1, 0, "phi", source)
        _check_chain(rho, int(own.shape[0]) + 2 * phi_sizes[-1], ACT_DIM, "rho", source)
        self.layers = []
        self.phi = [(np.ascontiguousarray(w, np.float32), np.ascontiguousarray(b, np.float32)) for w, b in phi]
        self.rho = [(np.ascontiguousarray(w, np.float32), np.ascontiguousarray(b, np.float32)) for w, b in rho]
        self._own, self._slots, self._valid = own, slots[:, :-1], slots[:, -1]
        self.metadata = dict(metadata)
        self.observation_mode = metadata["observation_mode"]
        self.num_drones = int(metadata["num_drones"])
        self.obs_dim = int(metadata["obs_dim"])
        self.last_command = last
        self.neighbours = k
        self.max_speed_m_s = float(metadata["max_speed_m_s"])

    @classmethod
    def _from_npz(cls, z: Any, meta: dict[str, Any], source: str) -> DeepSetsPolicy:
        counts = []
        for key in ("num_phi_layers", "num_rho_layers"):
            n = meta.get(key)
            if not _is_int(n) or int(n) < 1:
                raise CheckpointError(f"policy {source}: metadata '{key}' is {n!r}, not a positive integer",
                                      hint=REEXPORT_HINT)
            counts.append(int(n))
        names = {"metadata", *(f"{part}_{k}{i}" for part, n in zip(("phi", "rho"), counts, strict=True)
                               for i in range(n) for k in "wb")}
        missing, extra = sorted(names - set(z.files)), sorted(set(z.files) - names)
        if missing or extra:
            raise CheckpointError(f"policy {source}: " + ("lacks " + ", ".join(missing) if missing else "")
                                  + ("; " if missing and extra else "")
                                  + ("has arrays it does not name: " + ", ".join(extra) if extra else ""),
                                  hint=REEXPORT_HINT)
        phi = [(z[f"phi_w{i}"], z[f"phi_b{i}"]) for i in range(counts[0])]
        rho = [(z[f"rho_w{i}"], z[f"rho_b{i}"]) for i in range(counts[1])]
        return cls(phi, rho, meta, source)

    def save(self, path: str | Path) -> Path:
        """Write the ``.npz`` (see the class docstring)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {**self.metadata, "format": POLICY_FORMAT, "version": POLICY_VERSION, "network": "deepsets",
                "num_phi_layers": len(self.phi), "num_rho_layers": len(self.rho)}
        meta.pop("num_layers", None)
        arrays: dict[str, np.ndarray] = {"metadata": np.array(json.dumps(meta, sort_keys=True))}
        for part, layers in (("phi", self.phi), ("rho", self.rho)):
            for i, (w, b) in enumerate(layers):
                arrays[f"{part}_w{i}"] = w
                arrays[f"{part}_b{i}"] = b
        with open(path, "wb") as f:
            np.savez(f, **arrays)  # type: ignore[arg-type]
        return path

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions for every drone, any number of them (see ``NumpyPolicy.act``).

        Shapes:
            obs: (E, A, obs_dim) or (A, obs_dim). Returns the same leading shape with 2 actions.
        """
        x = np.asarray(obs, dtype=np.float32)
        if x.ndim not in (2, 3) or x.shape[-1] != self.obs_dim:
            raise ValueError(f"obs shape {x.shape} does not fit (E, A, {self.obs_dim}) or (A, {self.obs_dim})")
        k = self.neighbours
        with np.errstate(over="ignore", invalid="ignore"):
            h = x[..., self._slots.reshape(-1)].reshape(*x.shape[:-1], k, self._slots.shape[1])
            for w, b in self.phi:
                h = np.maximum(h @ w + b, 0.0)
            valid = x[..., self._valid][..., None]  # (..., K, 1)
            h = h * valid
            mean = h.sum(axis=-2) / np.maximum(valid.sum(axis=-2), 1.0)
            g = np.concatenate([x[..., self._own], mean, h.max(axis=-2)], axis=-1)
            last = len(self.rho) - 1
            for i, (w, b) in enumerate(self.rho):
                g = g @ w + b
                if i < last:
                    np.maximum(g, 0.0, out=g)
            return np.tanh(g)

    def check_mission(self, mission: Mission) -> None:
        """``CheckpointError`` (exit 2) unless ``mission`` gives this policy's observation layout; any drone
        count flies."""
        self._check_layout(mission)
