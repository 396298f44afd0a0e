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
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from swarmctl.mission import Mission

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
    def from_mission(cls, mission: Mission) -> RewardParams:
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
        min_separation_m, crashed, success, any_out_of_bounds (E,); delta (E, A) complex. Every array but ``delta`` is fresh; all but ``total``
        may be non-contiguous views (the kernel works agent-major, see ``RewardKernel``).
    """

    total: np.ndarray
    """Sum of the six terms per agent (C-contiguous)."""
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
    any_out_of_bounds: np.ndarray
    """Some drone of the env is outside the arena."""
    delta: np.ndarray
    """``pos - target`` per drone as complex ``dx + i dy``, (E, A) (the observations reuse it). A view of
    the kernel's scratch: a ``RewardKernel``'s next call overwrites it (``compute_rewards``' is its own)."""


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


def ordered_sum(x: np.ndarray, axis: int) -> np.ndarray:
    """Sum along ``axis`` in an order that does not depend on the sizes of the other axes.

    numpy's ``add.reduce`` adds fewer than 8 elements sequentially, but from 8 on it sums pairwise when
    the reduced axis ends up innermost, which happens when the other axes are small (E = 1): a batched step
    would then round differently from each env alone. Longer axes are summed in chunks of 7: the axis is
    zero-padded to a multiple of 7 and split into (chunks, 7), each chunk summed in order, then the chunk sums
    in order (recursively, past 7 chunks), all in array code (no Python loop over the chunks). Up to 56 terms
    (A = 57 drones' APF sums) that is the same order as adding chunk by chunk.
    (``add.accumulate`` is sequential too, but 20x slower over a non-inner axis at E = 1024.)

    Shapes:
        x: any; returns x's shape without ``axis``.
    """
    n = x.shape[axis]
    if n < 8:
        return np.add.reduce(x, axis=axis)
    axis = axis % x.ndim
    chunks = -(-n // 7)
    if chunks * 7 != n:
        pad = [(0, 0)] * x.ndim
        pad[axis] = (0, chunks * 7 - n)
        x = np.pad(x, pad)  # adding +0.0 leaves every partial sum as it was
    parts = x.reshape(x.shape[:axis] + (chunks, 7) + x.shape[axis + 1:])
    return ordered_sum(np.add.reduce(parts, axis=axis + 1), axis)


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


def settle_reward(
    dist_m: np.ndarray,
    prev_dist_m: np.ndarray,
    vel_m_s: np.ndarray,
    threshold_m: float,
    *,
    c_settle: float,
    c_precision: float,
    c_arrival: float,
    actions: np.ndarray | None = None,
    c_command: float = 0.0,
) -> np.ndarray:
    """swarmctl's additions to the paper's reward inside the success radius (all 0, the paper, by default).

    For drone i with distance ``d_i`` to its target and speed ``|v_i|`` after the step, and ``a_i`` the step's
    normalized action: ``-(c_settle * |v_i| + c_precision * d_i + c_command * |a_i|^2)`` while ``d_i < d_done``
    (settle, precision, command), and ``-c_arrival * |v_i|`` on the step it enters (``d_i < d_done <= prev d_i``).

    Args:
        dist_m: each drone's distance to its target after the step, metres.
        prev_dist_m: the same before the step.
        vel_m_s: each drone's velocity after the step.
        threshold_m: the curriculum stage's success radius d_done, metres.
        c_settle, c_precision, c_arrival, c_command: the coefficients (``RewardSpec``).
        actions: the step's clipped normalized actions (needed when ``c_command`` is not 0).

    Shapes:
        dist_m, prev_dist_m: (E, A); vel_m_s, actions: (E, A, 2). Returns (E, A).
    """
    inside = dist_m < threshold_m
    speed = np.hypot(vel_m_s[..., 0], vel_m_s[..., 1])
    cost = c_settle * speed + c_precision * dist_m
    if c_command:
        if actions is None:
            raise ValueError("c_command needs the step's actions")
        cost = cost + c_command * (actions[..., 0] ** 2 + actions[..., 1] ** 2)
    out: np.ndarray = -cost * inside
    if c_arrival:
        out = out - c_arrival * speed * (inside & ~(prev_dist_m < threshold_m))
    return out


def shield_penalty(separation: np.ndarray, geofence: np.ndarray, c_shield: float) -> np.ndarray:
    """swarmctl's shield term (0, the paper, by default): ``-c_shield`` for each drone whose command the separation
    or the geofence shield changed in the step (``swarmctl.safety.shielded.ShieldedWorld.separation_now`` and
    ``geofence_now``), 0 for the others; one penalty per drone and step, whichever shields acted.

    Shapes:
        separation, geofence: (E, A) bool. Returns (E, A).
    """
    return -float(c_shield) * np.logical_or(separation, geofence)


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

    A one-off ``RewardKernel`` call (the env keeps a kernel and calls it every step).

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
    return RewardKernel(p, pos_m.shape[0], pos_m.shape[1])(pos_m, targets_m, prev_dist_m, prev_near, threshold_m)


class RewardKernel:
    """``compute_rewards`` for a fixed (E, A), with scratch buffers and views built once.

    Works agent-major: per-drone arrays are (A, E) and pairwise ones (A_j, A_i, E), complex for 2-vectors.
    Sums and minima over drones are then reductions over leading axes of contiguous arrays, which numpy does
    fast at any E, while a reduction over a short trailing axis (length A or 2) costs about 40 us at E = 1024;
    at E = 1 numpy's per-call overhead dominates, so the kernel uses ufuncs with ``out=`` on cached views.

    Shapes:
        as ``compute_rewards``; ``pos_m`` must be float64 (E, A, 2).
    """

    def __init__(self, p: RewardParams, num_envs: int, num_drones: int) -> None:
        self.p = p
        self.num_envs, self.num_drones = num_envs, num_drones
        e, a = num_envs, num_drones
        c = np.complex128
        self._pos = np.empty((a, e), dtype=c)
        self._pos_xy = self._pos.view(np.float64).reshape(a, e, 2)
        self._targets = np.empty((a, e), dtype=c)
        self._delta = np.empty((a, e), dtype=c)
        # |dx|, |dy| in one contiguous abs over the float view, then one add of its two strided halves
        self._delta_xy = self._delta.view(np.float64).reshape(a, e, 2)
        self._abs_xy = np.empty((a, e, 2))
        self._abs_x, self._abs_y = self._abs_xy[..., 0], self._abs_xy[..., 1]
        self._f1, self._f2 = np.empty((a, e)), np.empty((a, e))
        # Each unordered pair once: (P, E) with P = A(A-1)/2. ``_pairs_of[i]`` lists the A-1 pairs drone i is
        # in, so its APF sum is one gather and one reduction over a middle axis (fixed order at any E, unlike
        # a BLAS matmul, so a batched step stays bit-identical to each env alone).
        self._pair_ij = np.array(np.triu_indices(a, k=1), dtype=np.intp).reshape(2, -1)
        pair_i, pair_j = self._pair_ij
        n_pairs = pair_i.size
        self._pairs_of = np.array(
            [[q for q in range(n_pairs) if i in (pair_i[q], pair_j[q])] for i in range(a)],
            dtype=np.intp,
        ).reshape(a, a - 1)
        self._pi = np.empty((n_pairs, e), dtype=c)
        self._d = np.empty((n_pairs, e))
        self._g = np.empty((n_pairs, e))
        self._crash_pair = np.empty((n_pairs, e), dtype=bool)
        self._inf_e = np.full(e, np.inf)
        # Bound check on the (A, E, 2) float view: full-size limits keep every op contiguous and unbroadcast
        # (numpy's slow path costs 2-3x at E = 1); "either axis outside" is a uint16 view of the two bools.
        self._lo_xy = np.empty((a, e, 2))
        self._lo_xy[...] = p.bounds_min_m
        self._hi_xy = np.empty((a, e, 2))
        self._hi_xy[...] = p.bounds_max_m
        self._out_xy, self._out_hi = np.empty((a, e, 2), dtype=bool), np.empty((a, e, 2), dtype=bool)
        self._out_any = self._out_xy.view(np.uint16).reshape(a, e)
        self._zero_u16 = np.array(0, dtype=np.uint16)
        # intp, not uint8: numpy's fancy indexing casts any other index type first (5x slower at E = 1)
        self._code, self._code2 = np.empty((a, e), dtype=np.intp), np.empty((a, e), dtype=np.intp)
        # Constants as 0-d arrays: at E = 1 numpy converts Python scalars on every call. Plain copies are
        # ``dst[...] = src`` (about half the cost of ``np.copyto``, which goes through a Python dispatcher).
        f = np.float64
        self._neg_c1, self._neg_c2 = np.array(-f(p.c1)), np.array(-f(p.c2))
        self._s1, self._s2, self._zero = np.array(f(p.s1_m)), np.array(f(p.s2_m)), np.array(0.0)
        self._neg_r_crash = np.array(-f(p.r_crash))
        # index 2 * near_now + near_before: outside, left, entered, stayed
        self._near_table = np.array([0.0, p.near_leave, p.near_enter, p.near_stay])
        self._prog_h = np.array((p.progress_improving - p.progress_worsening) / 2)
        m = (p.progress_improving + p.progress_worsening) / 2
        self._prog_m = None if m == 0 else np.array(m)
        # Term-major (6, A, E) scratch: every term is a contiguous block; a copy is returned.
        self._terms = np.empty((len(TERM_NAMES), a, e))
        self._t = list(self._terms)
        self._t23 = self._terms[2:4]
        self._coef23 = np.empty((2, a, e))
        self._coef23[0], self._coef23[1] = f(p.r_done), -f(p.r_bound)
        self._pos_obj: np.ndarray | None = None
        self._threshold_m: float | None = None
        self._threshold: np.ndarray | None = None
        self._near_r = None if p.near_radius_m is None else np.array(np.float64(p.near_radius_m))
        self._targets_obj: np.ndarray | None = None
        self._pos_t: np.ndarray | None = None

    def _positions(self, pos_m: np.ndarray) -> np.ndarray:
        # A World hands back the same position array every step: build its complex (A, E) view once.
        if pos_m is self._pos_obj:
            assert self._pos_t is not None  # set together with _pos_obj, which is not None here
            return self._pos_t
        pos_t = as_complex(pos_m).T
        # Only a view of the caller's own memory may be reused; as_complex copies other layouts.
        if pos_m.flags.c_contiguous and pos_m.dtype == np.float64:
            self._pos_obj, self._pos_t = pos_m, pos_t
        return pos_t

    def __call__(
        self,
        pos_m: np.ndarray,
        targets_m: np.ndarray,
        prev_dist_m: np.ndarray,
        prev_near: np.ndarray,
        threshold_m: float,
    ) -> RewardResult:
        terms, t = self._terms, self._t
        pos = self._pos
        pos[...] = self._pos_t if pos_m is self._pos_obj else self._positions(pos_m)
        if targets_m is not self._targets_obj:
            tg = as_complex(targets_m)
            np.copyto(self._targets, tg[:, None] if tg.ndim == 1 else tg.T)
            # A read-only array cannot change under us: convert it once. Writable ones every call.
            self._targets_obj = None if targets_m.flags.writeable else targets_m
        # target: -c1 * L1 distance
        np.subtract(pos, self._targets, out=self._delta)
        np.abs(self._delta_xy, out=self._abs_xy)
        np.add(self._abs_x, self._abs_y, out=t[0])
        np.multiply(t[0], self._neg_c1, out=t[0])
        dist = np.abs(self._delta)

        # danger: the APF per pair, added to both drones of the pair
        if self._pair_ij.shape[1]:
            pi, d, g = self._pi, self._d, self._g
            # fancy indexing, not np.take(out=): take's Python wrapper costs more than the copies at E = 1
            ends = pos[self._pair_ij]  # (2, P, E): one gather for both ends of every pair
            np.subtract(ends[0], ends[1], out=pi)
            np.abs(pi, out=d)
            np.subtract(self._s1, d, out=g)
            np.maximum(g, self._zero, out=g)
            np.multiply(g, self._neg_c2, out=g)
            np.less_equal(d, self._s2, out=self._crash_pair)
            np.copyto(g, self._neg_r_crash, where=self._crash_pair)
            if self.num_drones < 9:  # A - 1 < 8 terms: add.reduce is sequential, as ordered_sum
                np.add.reduce(g[self._pairs_of], axis=1, out=t[1])
            else:
                np.copyto(t[1], ordered_sum(g[self._pairs_of], axis=1))
            min_sep = np.minimum.reduce(d, axis=0)
        else:
            t[1].fill(0.0)
            min_sep = self._inf_e.copy()

        # done: bonus inside the stage's success radius
        if threshold_m != self._threshold_m:
            self._threshold_m, self._threshold = threshold_m, np.array(np.float64(threshold_m))
        assert self._threshold is not None  # set above on the first call (threshold_m never equals None)
        # done and bound share one fresh bool block (inside, out of bounds), turned into both terms by one
        # copy and one multiply with full-size coefficients (contiguous, unbroadcast: numpy's fast path)
        flags = np.empty((2,) + dist.shape, dtype=bool)
        inside = np.less(dist, self._threshold, out=flags[0])

        # bound: penalty outside the arena
        out_xy = self._out_xy
        np.less(self._pos_xy, self._lo_xy, out=out_xy)
        np.greater(self._pos_xy, self._hi_xy, out=self._out_hi)
        np.logical_or(out_xy, self._out_hi, out=out_xy)
        oob = np.not_equal(self._out_any, self._zero_u16, out=flags[1])
        self._t23[...] = flags
        np.multiply(self._t23, self._coef23, out=self._t23)

        # near: enter / stay / leave, a table lookup on (near now, near before)
        near = inside if self._near_r is None else np.less(dist, self._near_r)
        code, code2 = self._code, self._code2
        code[...] = near
        np.add(code, code, out=code)
        code2[...] = prev_near.T
        np.add(code, code2, out=code)
        t[4][...] = self._near_table[code]

        # progress: improving / worsening distance to target
        # s = sign(prev - dist) in {1 closer, 0, -1 farther}: term = s * (h + m * s) (= s h + |s| m) gives
        # improving, 0, worsening with h = (improving - worsening) / 2, m = (improving + worsening) / 2.
        f1, f2 = self._f1, self._f2
        np.subtract(prev_dist_m.T, dist, out=f1)
        np.sign(f1, out=f1)
        if self._prog_m is not None:
            np.multiply(f1, self._prog_m, out=f2)
            np.add(f2, self._prog_h, out=f2)
            np.multiply(f1, f2, out=t[5])
        else:
            np.multiply(f1, self._prog_h, out=t[5])

        # positional, in field order (keywords cost ~0.4 us at E = 1)
        return RewardResult(
            np.ascontiguousarray(np.add.reduce(terms, axis=0).T),  # total (6 terms: a sequential sum; fresh)
            terms.copy().transpose(2, 1, 0),  # terms
            dist.T,  # dist_m
            near.T,  # near
            inside.T,  # inside
            oob.T,  # out_of_bounds
            min_sep,  # min_separation_m
            min_sep <= self._s2,  # crashed
            np.logical_and.reduce(inside, axis=0),  # success
            np.logical_or.reduce(oob, axis=0),  # any_out_of_bounds
            self._delta.T,  # delta
        )
