"""The torch-free policy: the trained actors as plain numpy arrays (what runs on a Raspberry Pi).

``swarmctl export`` writes a ``.npz`` with, for every actor layer l, ``w{l}`` ``(A, in, out)`` and ``b{l}``
``(A, out)`` float32 arrays, and ``metadata``: a JSON string (format, observation layout, action scale, network
sizes, mission name and fingerprint, curriculum stage). Loading never unpickles (``allow_pickle=False``).
``NumpyPolicy.act`` computes ``tanh(... relu(o @ W0 + b0) ...)`` per agent, matching the torch actors within
1e-5 (tested). This module imports numpy only.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from swarmctl.errors import CheckpointError

if TYPE_CHECKING:
    from swarmctl.mission import Mission

POLICY_FORMAT = "swarmctl-numpy-policy"
POLICY_VERSION = 1


class NumpyPolicy:
    """A batch of per-agent MLP actors in numpy.

    Attributes:
        observation_mode: ``joint``, ``local`` or ``relative`` (the actors' input layout).
        num_drones: A. obs_dim: per-actor input size. max_speed_m_s: action 1 = this many m/s.
        metadata: everything the export recorded.

    Shapes:
        act(obs (E, A, obs_dim)) -> (E, A, 2) in [-1, 1].
    """

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray]], metadata: dict[str, Any]) -> None:
        self.layers = [
            (np.ascontiguousarray(w, np.float32), np.ascontiguousarray(b, np.float32)[:, None, :])
            for w, b in layers
        ]
        self.metadata = dict(metadata)
        self.observation_mode: str = metadata["observation_mode"]
        self.num_drones: int = int(metadata["num_drones"])
        self.obs_dim: int = int(metadata["obs_dim"])
        self.max_speed_m_s: float = float(metadata["max_speed_m_s"])
        w0 = self.layers[0][0]
        if w0.shape[0] != self.num_drones or w0.shape[1] != self.obs_dim:
            raise CheckpointError(
                f"policy weights {w0.shape} do not fit {self.num_drones} drones x {self.obs_dim} inputs",
                hint="re-export the policy with swarmctl export",
            )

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
                n = int(meta["num_layers"])
                layers = [(z[f"w{i}"], z[f"b{i}"]) for i in range(n)]
        except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError, json.JSONDecodeError) as err:
            raise CheckpointError(
                f"policy file {path} is corrupt or not a swarmctl policy ({type(err).__name__}: {str(err)[:120]})",
                hint=hint,
            ) from None
        if meta.get("format") != POLICY_FORMAT or meta.get("version") != POLICY_VERSION:
            raise CheckpointError(
                f"{path} is not a swarmctl numpy policy of version {POLICY_VERSION} "
                f"(format {meta.get('format')!r}, version {meta.get('version')!r})",
                hint=hint,
            )
        return cls(layers, meta)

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
        for i, (w, b) in enumerate(self.layers):
            h = np.matmul(h, w) + b
            if i < last:
                np.maximum(h, 0.0, out=h)
        np.tanh(h, out=h)
        out = np.swapaxes(h, 0, 1)
        return out[0] if single else out

    def check_mission(self, mission: Mission) -> None:
        """``CheckpointError`` (exit 2) if this policy cannot fly ``mission`` (drone count, observation layout)."""
        from swarmctl.sim.observations import obs_dim

        if mission.n_drones != self.num_drones:
            raise CheckpointError(
                f"policy was trained for {self.num_drones} drones, mission {mission.name!r} has {mission.n_drones}",
                hint="use a policy exported from a checkpoint trained on this mission",
            )
        want = obs_dim(mission.observation, mission.n_drones)
        if mission.observation != self.observation_mode or want != self.obs_dim:
            raise CheckpointError(
                f"policy expects '{self.observation_mode}' observations of size {self.obs_dim}, mission "
                f"{mission.name!r} gives '{mission.observation}' of size {want}",
                hint="set the mission's `observation:` to the policy's, or retrain",
            )
