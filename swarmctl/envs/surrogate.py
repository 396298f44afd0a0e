"""The vectorized surrogate world: every drone of every env follows ``swarmctl.sim.dynamics``."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from swarmctl.sim.dynamics import DynamicsParams, GuidedStepper, make_stepper

if TYPE_CHECKING:
    from swarmctl.mission.models import RandomizationSpec


class SurrogateWorld:
    """E independent swarms of A point-mass copters with ArduCopter's GUIDED velocity loop (``swarmctl.sim.dynamics``).

    Stepping all envs is one batch of array ops (no loop over envs, drones or pairs). Implements ``World``.

    Shapes:
        pos_m, vel_m_s: (E, A, 2); reset(mask (E,), starts_m (E, A, 2)); step(cmd_m_s (E, A, 2)).
    """

    def __init__(self, params: DynamicsParams, num_envs: int, num_drones: int, *,
                 randomize: RandomizationSpec | None = None, rng: np.random.Generator | None = None) -> None:
        if num_envs < 1 or num_drones < 1:
            raise ValueError(f"need num_envs >= 1 and num_drones >= 1, got {num_envs}, {num_drones}")
        self.params = params
        self._num_envs = num_envs
        self._num_drones = num_drones
        self._pos = np.zeros((num_envs, num_drones, 2), dtype=np.float64)
        self._vel = np.zeros((num_envs, num_drones, 2), dtype=np.float64)
        ranges = None
        if randomize is not None:
            ranges = {n: getattr(randomize, n) for n in ("max_accel_m_s2", "time_constant_s", "delay_s")}
            ranges = {n: r for n, r in ranges.items() if r is not None} or None
        self._ranges = ranges
        self._rng = rng if rng is not None else np.random.default_rng(0)
        if ranges is None:
            self._stepper = make_stepper(params, (num_envs, num_drones))
        else:  # per-env constants, redrawn at every reset of an env
            max_delay_s = ranges.get("delay_s", (0.0, params.delay_s))[1]
            self._stepper = GuidedStepper(params, (num_envs, num_drones), lag=params.model == "lag",
                                          max_delay_s=max_delay_s)
            self._env_params = {n: np.full(num_envs, getattr(params, n))
                                for n in ("max_accel_m_s2", "time_constant_s", "delay_s")}

    @property
    def num_envs(self) -> int:
        return self._num_envs

    @property
    def num_drones(self) -> int:
        return self._num_drones

    @property
    def pos_m(self) -> np.ndarray:
        return self._pos

    @property
    def vel_m_s(self) -> np.ndarray:
        return self._vel

    def reset(self, mask: np.ndarray, starts_m: np.ndarray) -> None:
        """Place the masked envs' drones at ``starts_m`` at rest (and, with randomization, draw their dynamics
        anew); the other envs are untouched."""
        if mask.all():
            self._pos[...] = starts_m
            self._vel.fill(0.0)
        else:
            self._pos[mask] = starts_m[mask]
            self._vel[mask] = 0.0
        self._stepper.reset(mask)
        if self._ranges is not None:
            idx = np.flatnonzero(mask)
            for name, (lo, hi) in self._ranges.items():
                self._env_params[name][idx] = self._rng.uniform(lo, hi, idx.size)
            assert isinstance(self._stepper, GuidedStepper)
            self._stepper.set_env_params(**self._env_params)

    @property
    def env_params(self) -> dict[str, np.ndarray] | None:
        """Each env's randomized constants, (E,) each (None without randomization)."""
        return None if self._ranges is None else {n: v.copy() for n, v in self._env_params.items()}

    def step(self, cmd_m_s: np.ndarray) -> None:
        """Track the commanded velocities (clipped to max speed) for one control period, in place."""
        self._stepper.step(self._pos, self._vel, cmd_m_s)

    def state_dict(self) -> dict[str, Any]:
        """Everything the next steps depend on (copies): positions, velocities, the dynamics model's state (delay
        line, acceleration), each env's randomized constants and the RNG that draws them. Implements
        ``ResumableWorld``."""
        state: dict[str, Any] = {
            "pos_m": self._pos.copy(),
            "vel_m_s": self._vel.copy(),
            "rng": self._rng.bit_generator.state,
            "stepper": self._stepper.state_dict(),
        }
        if self._ranges is not None:
            state["env_params"] = {n: v.copy() for n, v in self._env_params.items()}
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore ``state_dict()`` in place; ValueError if it is for another shape or randomization."""
        pos, vel = np.asarray(state["pos_m"]), np.asarray(state["vel_m_s"])
        if pos.shape != self._pos.shape or vel.shape != self._vel.shape:
            raise ValueError(f"world state of shape {pos.shape} does not fit this world's {self._pos.shape}")
        if ("env_params" in state) != (self._ranges is not None):
            raise ValueError("world state and this world differ in dynamics randomization")
        self._pos[...] = pos  # in place: the reward kernel and the stepper cache views of these arrays
        self._vel[...] = vel
        self._rng.bit_generator.state = state["rng"]
        if self._ranges is not None:
            for name, values in self._env_params.items():
                values[...] = np.asarray(state["env_params"][name])
            assert isinstance(self._stepper, GuidedStepper)  # randomized worlds always have one (__init__)
            self._stepper.set_env_params(**self._env_params)
        self._stepper.load_state_dict(state["stepper"])
