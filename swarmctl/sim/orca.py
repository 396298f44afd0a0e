"""The second classical baseline: ORCA, optimal reciprocal collision avoidance.

Written from J. van den Berg, S. J. Guy, M. Lin and D. Manocha, "Reciprocal n-Body Collision Avoidance"
(ISRR 2011), and following the reference implementation RVO2 (``Agent::computeNewVelocity`` and its
``linearProgram1/2/3``) step for step; ``tests/swarmctl_testing/rvo2_reference.py`` is a plain per-agent port
of RVO2 that this module must equal (``tests/sim/test_orca.py``).

For drone i and each neighbour j (every other drone closer than ``neighbor_dist_m``, nearest first), with the
relative position ``p = p_j - p_i``, the relative velocity ``v = v_i - v_j``, the combined radius ``R = 2 r``
and the time horizon ``tau``:

- the velocity obstacle ``VO^tau`` is the cone from the origin around the disc of radius R at p, cut off by
  the disc of radius ``R / tau`` at ``p / tau``;
- ``u`` is the smallest change of v that takes it to the boundary of ``VO^tau`` (onto the cut-off circle, or
  onto the nearer leg of the cone), and ``n`` the boundary's outward normal there;
- drone i takes half the responsibility: its ORCA half-plane is ``{v' : (v' - (v_i + u / 2)) . n >= 0}``;
- drones that already overlap (``|p| <= R``) use the cut-off circle at one control period (the time step)
  instead of tau: the velocity that resolves the overlap within one step.

The new velocity is the point of the intersection of all half-planes and the max-speed disc closest to the
preferred velocity (a 2-D linear program, solved incrementally in RVO2's order: nearest neighbour first). When no velocity
satisfies every half-plane, the 3-D linear program picks the velocity that minimises the largest violation
(RVO2's ``linearProgram3``).

Every function here is vectorized over all E·A agents. The incremental LP iterates over the neighbour index
(the constraint loop; at most A - 1 of them, and in ``linearProgram3`` the projected constraints too), but
each iteration is one set of array operations over every agent of every env that still needs it.

The preferred velocity is greedy's attraction: ``sat(-kp * (p_i - t_i))``, toward the target, capped at the
max speed and slowing linearly inside ``max_speed / kp`` metres of it, turned ``swirl_deg`` clockwise (every
drone keeps to its right, so a crowd circulates; in the sweep docs/surrogate.md describes it raised the
success rate of the jittered antipodal swaps). That turn, and building the half-planes at positions predicted ``lookahead_s`` ahead, are swarmctl's
additions for a velocity loop that lags; ``swirl_deg=0, lookahead_s=0`` is the paper's ORCA.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from swarmctl.mission import Mission

EPSILON = 1e-5
"""RVO2's RVO_EPSILON: two constraint lines this close to parallel (determinant) are treated as parallel."""


@dataclass(frozen=True, slots=True)
class OrcaParams:
    """Parameters of the ORCA baseline (plain numbers; see the module docstring)."""

    max_speed_m_s: float
    """Radius of the velocity disc the LP chooses from: the speed the drone actually flies at most, m/s."""
    action_scale_m_s: float
    """Speed at action magnitude 1 (the mission's ``dynamics.max_speed_m_s``): actions are velocity / this."""
    radius_m: float
    """r, each drone's radius: a pair keeps ``2 r`` apart (see ``from_mission``), metres."""
    time_step_s: float
    """The control period: the horizon of the collision case (drones already closer than 2 r), seconds."""
    time_horizon_s: float = 1.0
    """tau: velocities are kept collision-free for this long against every neighbour, seconds."""
    neighbor_dist_m: float = math.inf
    """Only drones closer than this are neighbours (RVO2's neighborDist; default: every drone), metres."""
    lookahead_s: float = 0.5
    """The half-planes are built from positions predicted this far ahead at the current velocity, seconds (the
    velocity loop lags and the command is delayed, which ORCA's model, velocities that change at once, omits)."""
    kp_per_s: float = 1.0
    """Preferred velocity: ``kp * distance`` toward the target, capped at max speed (greedy's attraction), 1/s."""
    swirl_deg: float = 20.0
    """The preferred velocity is turned this far clockwise, degrees: every drone keeps a little to its right, so
    a crowd circulates instead of meeting face to face and stalling (ORCA's symmetric deadlock)."""

    @classmethod
    def from_mission(cls, mission: Mission, **overrides: float) -> OrcaParams:
        """ORCA for a mission.

        The radius is ``r = RADIUS_FACTOR * safety.min_separation_m / 2`` with ``RADIUS_FACTOR = 1.5``
        (override ``radius_m`` to change it): ORCA keeps ``2 r = 1.5 * min_separation_m`` between centres under
        its own model (velocities change at once), and the 50 % margin absorbs the velocity loop's lag and
        the command delay, which ORCA does not model. The LP's speed disc is ``min(dynamics.max_speed_m_s,
        safety.max_speed_m_s)``, where the flight's clamp would cut a command anyway.
        """
        values: dict[str, float] = {
            "max_speed_m_s": min(float(mission.dynamics.max_speed_m_s), float(mission.safety.max_speed_m_s)),
            "action_scale_m_s": float(mission.dynamics.max_speed_m_s),
            "radius_m": RADIUS_FACTOR * float(mission.safety.min_separation_m) / 2.0,
            "time_step_s": float(mission.control_period_s),
        }
        values.update(overrides)
        return cls(**values)


RADIUS_FACTOR = 1.5
"""``OrcaParams.from_mission``: r = RADIUS_FACTOR * safety.min_separation_m / 2."""


def turn_clockwise(v: np.ndarray, deg: float) -> np.ndarray:
    """Each 2-vector turned ``deg`` degrees clockwise (the swirl: ORCA's preferred velocities, and
    ``safety.avoidance``'s keep-right rule).

    Shapes:
        v: (..., 2). Returns the same shape.
    """
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], axis=-1)


def _cap_speed(v: np.ndarray, max_speed_m_s: float) -> np.ndarray:
    """Each velocity scaled down to at most ``max_speed_m_s``."""
    speed = np.linalg.norm(v, axis=-1, keepdims=True)
    out: np.ndarray = v * (max_speed_m_s / np.maximum(speed, max_speed_m_s))
    return out


def preferred_velocities(pos_m: np.ndarray, targets_m: np.ndarray, params: OrcaParams) -> np.ndarray:
    """Toward each drone's target at ``kp * distance``, capped at max speed.

    Shapes:
        pos_m: (E, A, 2); targets_m: (A, 2) or (E, A, 2). Returns (E, A, 2), m/s.
    """
    v = -params.kp_per_s * (np.asarray(pos_m, dtype=np.float64) - targets_m)
    if params.swirl_deg:
        v = turn_clockwise(v, params.swirl_deg)
    return _cap_speed(v, params.max_speed_m_s)


def orca_lines(
    pos_m: np.ndarray, vel_m_s: np.ndarray, params: OrcaParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every drone's ORCA half-planes, one per neighbour, nearest neighbour first.

    A half-plane is a line (a point and a unit direction); the permitted velocities lie on its left
    (``det(direction, point - v) <= 0``). Inactive slots (a drone beyond ``neighbor_dist_m``) constrain nothing.

    Shapes:
        pos_m, vel_m_s: (E, A, 2). Returns point (E, A, K, 2), direction (E, A, K, 2) and active (E, A, K),
        with K = A - 1.
    """
    pos = np.asarray(pos_m, dtype=np.float64)
    vel = np.asarray(vel_m_s, dtype=np.float64)
    e, a, _ = pos.shape
    k = a - 1
    if k == 0:
        return np.zeros((e, a, 0, 2)), np.zeros((e, a, 0, 2)), np.zeros((e, a, 0), dtype=bool)
    diff = pos[:, None, :, :] - pos[:, :, None, :]  # [e, i, j] = p_j - p_i
    dist_sq = diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1]
    ranked = dist_sq.copy()
    ranked[:, np.arange(a), np.arange(a)] = np.inf
    order = np.argsort(ranked, axis=-1, kind="stable")[..., :k]  # (E, A, K): nearest first
    ei = np.arange(e)[:, None, None]
    ai = np.arange(a)[None, :, None]
    rpx = diff[ei, ai, order, 0]
    rpy = diff[ei, ai, order, 1]
    d2 = dist_sq[ei, ai, order]
    active = d2 < params.neighbor_dist_m * params.neighbor_dist_m
    vix, viy = vel[:, :, None, 0], vel[:, :, None, 1]
    rvx = vix - vel[ei, order, 0]
    rvy = viy - vel[ei, order, 1]
    big_r = 2.0 * params.radius_m
    big_r_sq = big_r * big_r
    inv_tau = 1.0 / params.time_horizon_s
    inv_dt = 1.0 / params.time_step_s
    with np.errstate(invalid="ignore", divide="ignore"):
        # no collision: the truncated cone
        wx = rvx - inv_tau * rpx
        wy = rvy - inv_tau * rpy
        w_len_sq = wx * wx + wy * wy
        dot1 = wx * rpx + wy * rpy
        cutoff = (dot1 < 0.0) & (dot1 * dot1 > big_r_sq * w_len_sq)
        w_len = np.sqrt(w_len_sq)
        uwx, uwy = wx / w_len, wy / w_len
        c_dx, c_dy = uwy, -uwx
        c_ux = (big_r * inv_tau - w_len) * uwx
        c_uy = (big_r * inv_tau - w_len) * uwy
        leg = np.sqrt(d2 - big_r_sq)
        left = (rpx * wy - rpy * wx) > 0.0
        l_dx = (rpx * leg - rpy * big_r) / d2
        l_dy = (rpx * big_r + rpy * leg) / d2
        r_dx = -((rpx * leg + rpy * big_r) / d2)
        r_dy = -((-rpx * big_r + rpy * leg) / d2)
        g_dx = np.where(left, l_dx, r_dx)
        g_dy = np.where(left, l_dy, r_dy)
        dot2 = rvx * g_dx + rvy * g_dy
        g_ux = dot2 * g_dx - rvx
        g_uy = dot2 * g_dy - rvy
        # collision: the cut-off circle at one time step
        wcx = rvx - inv_dt * rpx
        wcy = rvy - inv_dt * rpy
        wc_len = np.sqrt(wcx * wcx + wcy * wcy)
        ucx, ucy = wcx / wc_len, wcy / wc_len
        k_dx, k_dy = ucy, -ucx
        k_ux = (big_r * inv_dt - wc_len) * ucx
        k_uy = (big_r * inv_dt - wc_len) * ucy
    apart = d2 > big_r_sq
    dx = np.where(apart, np.where(cutoff, c_dx, g_dx), k_dx)
    dy = np.where(apart, np.where(cutoff, c_dy, g_dy), k_dy)
    ux = np.where(apart, np.where(cutoff, c_ux, g_ux), k_ux)
    uy = np.where(apart, np.where(cutoff, c_uy, g_uy), k_uy)
    px = vix + 0.5 * ux
    py = viy + 0.5 * uy
    # exactly coincident drones (w = 0) have no defined line: drop it rather than poison the LP with NaN
    finite = np.isfinite(dx) & np.isfinite(dy) & np.isfinite(px) & np.isfinite(py)
    active &= finite
    point = np.stack([np.where(finite, px, 0.0), np.where(finite, py, 0.0)], axis=-1)
    direction = np.stack([np.where(finite, dx, 1.0), np.where(finite, dy, 0.0)], axis=-1)
    return point, direction, active


def _det(ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray) -> np.ndarray:
    return ax * by - ay * bx


def _lp1(px: np.ndarray, py: np.ndarray, dx: np.ndarray, dy: np.ndarray, act: np.ndarray, n: int,
         radius: float, ox: np.ndarray, oy: np.ndarray, direction_opt: bool
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RVO2's linearProgram1: the best point on line n within the disc and lines 0..n-1.

    Shapes:
        px, py, dx, dy, act: (R, K); ox, oy: (R,). Returns ok (R,) and the point's x, y (R,) (valid where ok).
    """
    pnx, pny, dnx, dny = px[:, n], py[:, n], dx[:, n], dy[:, n]
    dot = pnx * dnx + pny * dny
    disc = dot * dot + radius * radius - (pnx * pnx + pny * pny)
    ok = disc >= 0.0  # the disc misses the line
    s = np.sqrt(np.maximum(disc, 0.0))
    t_left = -dot - s
    t_right = -dot + s
    for i in range(n):
        den = _det(dnx, dny, dx[:, i], dy[:, i])
        num = _det(dx[:, i], dy[:, i], pnx - px[:, i], pny - py[:, i])
        parallel = np.abs(den) <= EPSILON
        ok &= ~(act[:, i] & parallel & (num < 0.0))  # parallel and line n lies outside line i
        bound = act[:, i] & ~parallel
        t = num / np.where(parallel, 1.0, den)
        t_right = np.where(bound & (den >= 0.0), np.minimum(t_right, t), t_right)
        t_left = np.where(bound & (den < 0.0), np.maximum(t_left, t), t_left)
    ok &= t_left <= t_right  # both only tighten, so checking once at the end is checking after each line
    if direction_opt:
        t = np.where(ox * dnx + oy * dny > 0.0, t_right, t_left)
    else:
        t = dnx * (ox - pnx) + dny * (oy - pny)
        t = np.where(t < t_left, t_left, np.where(t > t_right, t_right, t))
    return ok, pnx + t * dnx, pny + t * dny


def _lp2(px: np.ndarray, py: np.ndarray, dx: np.ndarray, dy: np.ndarray, act: np.ndarray, radius: float,
         ox: np.ndarray, oy: np.ndarray, direction_opt: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RVO2's linearProgram2: the point of the disc and every half-plane closest to (ox, oy), or (with
    ``direction_opt``) furthest along the unit direction (ox, oy).

    Shapes:
        px, py, dx, dy, act: (R, K); ox, oy: (R,). Returns x, y (R,) and fail (R,): the first line that could
        not be satisfied (x, y: the best point before it), or K when all were.
    """
    rows, k = px.shape
    if direction_opt:
        rx, ry = ox * radius, oy * radius
    else:
        sq = ox * ox + oy * oy
        outside = sq > radius * radius
        norm = np.sqrt(np.where(outside, sq, 1.0))
        rx = np.where(outside, ox / norm * radius, ox)
        ry = np.where(outside, oy / norm * radius, oy)
    fail = np.full(rows, k, dtype=np.int64)
    for i in range(k):
        viol = (fail == k) & act[:, i] & (_det(dx[:, i], dy[:, i], px[:, i] - rx, py[:, i] - ry) > 0.0)
        if not viol.any():
            continue
        idx = np.flatnonzero(viol)
        ok, nx, ny = _lp1(px[idx], py[idx], dx[idx], dy[idx], act[idx], i, radius, ox[idx], oy[idx], direction_opt)
        rx[idx[ok]] = nx[ok]
        ry[idx[ok]] = ny[ok]
        fail[idx[~ok]] = i
    return rx, ry, fail


def _lp3(px: np.ndarray, py: np.ndarray, dx: np.ndarray, dy: np.ndarray, act: np.ndarray, begin: np.ndarray,
         radius: float, rx: np.ndarray, ry: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RVO2's linearProgram3 (no obstacle lines): from line ``begin`` on, the velocity that minimises the
    largest violation of any half-plane (a 3-D LP solved as 2-D LPs on projected lines).

    Shapes:
        px, py, dx, dy, act: (R, K); begin, rx, ry: (R,). Returns x, y (R,).
    """
    rx, ry = rx.copy(), ry.copy()
    distance = np.zeros(px.shape[0])
    for i in range(px.shape[1]):
        cand = (begin <= i) & act[:, i] & (_det(dx[:, i], dy[:, i], px[:, i] - rx, py[:, i] - ry) > distance)
        if not cand.any():
            continue
        idx = np.flatnonzero(cand)
        pix, piy, dix, diy = px[idx, i], py[idx, i], dx[idx, i], dy[idx, i]
        qpx = np.zeros((idx.size, i))
        qpy = np.zeros((idx.size, i))
        qdx = np.ones((idx.size, i))
        qdy = np.zeros((idx.size, i))
        qact = np.zeros((idx.size, i), dtype=bool)
        with np.errstate(invalid="ignore", divide="ignore"):
            for j in range(i):
                pjx, pjy, djx, djy = px[idx, j], py[idx, j], dx[idx, j], dy[idx, j]
                determinant = _det(dix, diy, djx, djy)
                parallel = np.abs(determinant) <= EPSILON
                same = parallel & (dix * djx + diy * djy > 0.0)  # same direction: line j adds nothing
                s = _det(djx, djy, pix - pjx, piy - pjy) / np.where(parallel, 1.0, determinant)
                qpx[:, j] = np.where(parallel, 0.5 * (pix + pjx), pix + s * dix)
                qpy[:, j] = np.where(parallel, 0.5 * (piy + pjy), piy + s * diy)
                ddx, ddy = djx - dix, djy - diy
                norm = np.sqrt(ddx * ddx + ddy * ddy)
                qdx[:, j] = np.where(same, 1.0, ddx / norm)
                qdy[:, j] = np.where(same, 0.0, ddy / norm)
                qact[:, j] = act[idx, j] & ~same
        nx, ny, fail = _lp2(qpx, qpy, qdx, qdy, qact, radius, -diy, dix, True)
        # a failure here "should in principle not happen" (RVO2): keep the previous result then
        keep = fail < i
        rx[idx] = np.where(keep, rx[idx], nx)
        ry[idx] = np.where(keep, ry[idx], ny)
        distance[idx] = _det(dix, diy, pix - rx[idx], piy - ry[idx])
    return rx, ry


def solve_velocities(
    point: np.ndarray, direction: np.ndarray, active: np.ndarray, pref_m_s: np.ndarray, max_speed_m_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """The ORCA velocity of every agent: the 2-D LP over the speed disc, then the 3-D LP where it is infeasible.

    Shapes:
        point, direction: (..., K, 2); active: (..., K); pref_m_s: (..., 2). Returns the velocities (..., 2)
        and feasible (...,): whether the 2-D LP satisfied every active half-plane.
    """
    lead = pref_m_s.shape[:-1]
    rows, k = math.prod(lead), point.shape[-2]
    px = point[..., 0].reshape(rows, k)
    py = point[..., 1].reshape(rows, k)
    dx = direction[..., 0].reshape(rows, k)
    dy = direction[..., 1].reshape(rows, k)
    act = active.reshape(rows, k)
    ox = np.asarray(pref_m_s[..., 0], dtype=np.float64).reshape(-1).copy()
    oy = np.asarray(pref_m_s[..., 1], dtype=np.float64).reshape(-1).copy()
    rx, ry, fail = _lp2(px, py, dx, dy, act, max_speed_m_s, ox, oy, False)
    bad = fail < k
    if bad.any():
        idx = np.flatnonzero(bad)
        fx, fy = _lp3(px[idx], py[idx], dx[idx], dy[idx], act[idx], fail[idx], max_speed_m_s, rx[idx], ry[idx])
        rx[idx], ry[idx] = fx, fy
    out = np.stack([rx, ry], axis=-1).reshape(*lead, 2)
    return out, ~bad.reshape(lead)


def orca_filter(
    pref_m_s: np.ndarray, pos_m: np.ndarray, vel_m_s: np.ndarray, params: OrcaParams
) -> np.ndarray:
    """The velocity ORCA picks closest to each drone's preferred velocity (capped at max speed first), m/s.

    With greedy's attraction as the preference (``preferred_velocities``) this is the ORCA baseline
    (``orca_velocities``); with a policy's command it is ``safety.avoidance: orca``.

    Shapes:
        pref_m_s, pos_m, vel_m_s: (E, A, 2). Returns (E, A, 2), each of norm <= max_speed_m_s.
    """
    pos = np.asarray(pos_m, dtype=np.float64)
    vel = np.asarray(vel_m_s, dtype=np.float64)
    pref = _cap_speed(np.asarray(pref_m_s, dtype=np.float64), params.max_speed_m_s)
    point, direction, active = orca_lines(pos + params.lookahead_s * vel if params.lookahead_s else pos, vel, params)
    v, _ = solve_velocities(point, direction, active, pref, params.max_speed_m_s)
    return v


def orca_velocities(
    pos_m: np.ndarray, vel_m_s: np.ndarray, targets_m: np.ndarray, params: OrcaParams
) -> np.ndarray:
    """ORCA's velocity for every drone of every env, m/s.

    Shapes:
        pos_m, vel_m_s: (E, A, 2); targets_m: (A, 2) or (E, A, 2). Returns (E, A, 2), each of norm
        <= max_speed_m_s.
    """
    return orca_filter(preferred_velocities(pos_m, targets_m, params), pos_m, vel_m_s, params)


def orca_actions(
    pos_m: np.ndarray, vel_m_s: np.ndarray, targets_m: np.ndarray, params: OrcaParams
) -> np.ndarray:
    """Normalized ORCA actions (velocity / ``action_scale_m_s``) for every drone of every env.

    Shapes:
        pos_m, vel_m_s: (E, A, 2); targets_m: (A, 2) or (E, A, 2). Returns (E, A, 2) in [-1, 1].
    """
    out = orca_velocities(pos_m, vel_m_s, targets_m, params) / params.action_scale_m_s
    np.clip(out, -1.0, 1.0, out=out)
    return out
