"""The paper's shaped reward, per agent, vectorized over envs and drones; plus the episode events.

Computed from world state only (positions and each drone's previous distance/near flag), so the surrogate,
SITL and real worlds share it. The six terms, for drone i (docs/surrogate.md has the table with defaults):

- ``target``:   ``-c1 * (|dx_i| + |dy_i|)``  (L1 distance to the target).
- ``danger``:   ``sum_{j != i} r_danger^{ij}`` with the paper's APF (Eq. 1):
  ``-c2 * (s1 - d_ij)`` for ``s2 < d_ij < s1``, ``-R_crash`` for ``d_ij <= s2``, 0 beyond s1.
  (The paper writes ``c2 * (s1 - d_ij)``; with the magnitude ``c2 >= 0`` the repulsion is a penalty.)
- ``done``:     ``+R_done`` if ``||(dx_i, dy_i)|| < d_done`` (the curriculum stage's threshold).
- ``bound``:    ``-R_bound`` if the drone is outside the arena.
- ``near``:     ``near_enter`` on the step the drone enters the near zone (radius ``near_radius_m``, default
  d_done), ``near_stay`` per step it stays in, ``near_leave`` on the step it leaves, 0 outside.
- ``progress``: ``progress_improving`` if ``||delta_i||`` shrank this step, ``progress_worsening`` if it grew,
  0 if unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

TERM_NAMES: tuple[str, ...] = ("target", "danger", "done", "bound", "near", "progress")
"""Order of the last axis of ``RewardResult.terms``."""


@dataclass(frozen=True, slots=True)
class RewardParams:
    """Plain numbers for the hot path (built from ``RewardSpec`` and the arena).

    ``near_radius_m`` None means "the stage's d_done". Bounds are the arena's ``(x_min, y_min)`` and
    ``(x_max, y_max)``, metres.
    """

    c1: float
    c2: float
    s1_m: float
    s2_m: float
    r_crash: float
    r_done: float
    r_bound: float
    near_radius_m: float | None
    near_enter: float
    near_stay: float
    near_leave: float
    progress_improving: float
    progress_worsening: float
    bounds_min_m: tuple[float, float]
    bounds_max_m: tuple[float, float]

    @classmethod
    def from_mission(cls, mission) -> RewardParams:  # noqa: ANN001 - keeps pydantic out of sim/
        r, a = mission.reward, mission.arena
        return cls(
            c1=r.c1,
            c2=r.c2,
            s1_m=r.s1_m,
            s2_m=r.s2_m,
            r_crash=r.r_crash,
            r_done=r.r_done,
            r_bound=r.r_bound,
            near_radius_m=r.near_radius_m,
            near_enter=r.near_enter,
            near_stay=r.near_stay,
            near_leave=r.near_leave,
            progress_improving=r.progress_improving,
            progress_worsening=r.progress_worsening,
            bounds_min_m=(a.x_min_m, a.y_min_m),
            bounds_max_m=(a.x_max_m, a.y_max_m),
        )


@dataclass(slots=True)
class RewardResult:
    """Rewards and the per-step events they are built from.

    Shapes:
        total (E, A); terms (E, A, 6) in ``TERM_NAMES`` order; dist_m, near, inside, out_of_bounds (E, A);
        min_separation_m, crashed, success (E,).
    """

    total: np.ndarray
    """Sum of the six terms per agent."""
    terms: np.ndarray
    """Per-term breakdown, last axis in ``TERM_NAMES`` order."""
    dist_m: np.ndarray
    """Euclidean distance of each drone to its target, metres (the next step's ``prev_dist_m``)."""
    near: np.ndarray
    """Whether each drone is inside the near zone (the next step's ``prev_near``)."""
    inside: np.ndarray
    """Whether each drone is within d_done of its target."""
    out_of_bounds: np.ndarray
    """Whether each drone is outside the arena."""
    min_separation_m: np.ndarray
    """Smallest pairwise distance in each env, metres (inf with one drone)."""
    crashed: np.ndarray
    """Some pair is at or within s2."""
    success: np.ndarray
    """Every drone is within d_done at once."""


@lru_cache(maxsize=64)
def _diag_inf(num_drones: int) -> np.ndarray:
    d = np.zeros((num_drones, num_drones))
    d[np.diag_indices(num_drones)] = np.inf
    d.setflags(write=False)
    return d


def as_complex(xy: np.ndarray) -> np.ndarray:
    """View a float64 (..., 2) array as complex128 (...) without copying when possible."""
    xy = np.ascontiguousarray(xy, dtype=np.float64)
    return xy.view(np.complex128)[..., 0]


def pairwise_distances(pos_m: np.ndarray) -> np.ndarray:
    """Distance between every pair of drones in each env, with +inf on the diagonal (self).

    Shapes:
        pos_m: (E, A, 2). Returns (E, A, A).
    """
    pc = as_complex(pos_m)
    d = np.abs(pc[:, :, None] - pc[:, None, :])
    d += _diag_inf(pos_m.shape[1])
    return d


def distances_to_targets(pos_m: np.ndarray, targets_m: np.ndarray) -> np.ndarray:
    """Euclidean distance of each drone to its target, metres.

    Shapes:
        pos_m: (E, A, 2); targets_m: (A, 2) or (E, A, 2). Returns (E, A).
    """
    return np.abs(as_complex(pos_m - targets_m))


def near_radius(p: RewardParams, threshold_m: float) -> float:
    """The near zone's radius: ``p.near_radius_m``, or the stage's d_done when it is None."""
    return threshold_m if p.near_radius_m is None else p.near_radius_m


def compute_rewards(
    pos_m: np.ndarray,
    targets_m: np.ndarray,
    prev_dist_m: np.ndarray,
    prev_near: np.ndarray,
    threshold_m: float,
    p: RewardParams,
) -> RewardResult:
    """The paper's reward for every agent of every env after one step, and the step's events.

    Args:
        pos_m: positions after the step, metres.
        targets_m: each drone's target, metres.
        prev_dist_m: each drone's distance to its target before the step (for the progress term).
        prev_near: whether each drone was in the near zone before the step (for the near term).
        threshold_m: the curriculum stage's success radius d_done, metres.
        p: the coefficients.

    Shapes:
        pos_m: (E, A, 2); targets_m: (A, 2) or (E, A, 2); prev_dist_m, prev_near: (E, A).
        Returns a ``RewardResult`` (see its shapes).
    """
    num_envs, num_drones = pos_m.shape[0], pos_m.shape[1]
    terms = np.empty((num_envs, num_drones, len(TERM_NAMES)), dtype=np.float64)

    delta = pos_m - targets_m
    # target: -c1 * L1 distance
    np.multiply(np.abs(delta).sum(axis=-1), -p.c1, out=terms[..., 0])
    dist = np.abs(delta.view(np.complex128)[..., 0])

    # danger: the APF, summed over the other drones (diagonal is +inf, so it contributes 0)
    d = pairwise_distances(pos_m)
    g = np.subtract(p.s1_m, d)
    np.maximum(g, 0.0, out=g)
    g *= -p.c2
    crash_pair = d <= p.s2_m
    np.copyto(g, -p.r_crash, where=crash_pair)
    np.sum(g, axis=-1, out=terms[..., 1])
    min_sep = d.min(axis=(1, 2)) if num_drones > 1 else np.full(num_envs, np.inf)

    # done: bonus inside the stage's success radius
    inside = dist < threshold_m
    np.multiply(inside, p.r_done, out=terms[..., 2])

    # bound: penalty outside the arena
    oob = ((pos_m < p.bounds_min_m) | (pos_m > p.bounds_max_m)).any(axis=-1)
    np.multiply(oob, -p.r_bound, out=terms[..., 3])

    # near: enter / stay / leave, a table lookup on (near now, near before)
    near = inside if p.near_radius_m is None else dist < p.near_radius_m
    code = near * 2
    code += prev_near
    np.take(_near_table(p.near_enter, p.near_stay, p.near_leave), code, out=terms[..., 4])

    # progress: improving / worsening distance to target
    np.multiply(dist < prev_dist_m, p.progress_improving, out=terms[..., 5])
    terms[..., 5] += (dist > prev_dist_m) * p.progress_worsening

    return RewardResult(
        total=terms.sum(axis=-1),
        terms=terms,
        dist_m=dist,
        near=near,
        inside=inside,
        out_of_bounds=oob,
        min_separation_m=min_sep,
        crashed=min_sep <= p.s2_m,
        success=inside.all(axis=-1),
    )


@lru_cache(maxsize=64)
def _near_table(enter: float, stay: float, leave: float) -> np.ndarray:
    # index = 2 * near_now + near_before: 0 outside, 1 left, 2 entered, 3 stayed
    t = np.array([0.0, leave, enter, stay])
    t.setflags(write=False)
    return t
