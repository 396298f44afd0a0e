"""Plain-loop references for the vectorized shields: the per-pair code ``swarmctl.safety.rules`` ran before the
separation shield became array code (commit c4d5571), kept verbatim so the array version is checked against it
(tests/safety/test_vectorized.py). Slow by design: a Python loop over every pair, a bisection per pair."""

from __future__ import annotations

import numpy as np

from swarmctl.safety.rules import SafetyParams, Trip, clamp_speed, geofence_shield


def segment_min_distance(r0: np.ndarray, w: np.ndarray, horizon_s: float) -> np.ndarray:
    ww = np.einsum("...i,...i->...", w, w)
    t = np.where(ww > 1e-18, -np.einsum("...i,...i->...", r0, w) / np.maximum(ww, 1e-18), 0.0)
    t = np.clip(t, 0.0, horizon_s)
    closest = r0 + w * t[..., None]
    return np.sqrt(np.einsum("...i,...i->...", closest, closest))


def _brake_m(closing_m_s: float, p: SafetyParams) -> float:
    return closing_m_s * (p.command_latency_s + p.time_constant_s) + closing_m_s**2 / (2.0 * p.max_accel_m_s2)


def _pair_required_m(pos_m: np.ndarray, vel_m_s: np.ndarray, i: int, j: int, p: SafetyParams,
                     last_cmd_m_s: np.ndarray | None = None) -> float:
    r = pos_m[i] - pos_m[j]
    d = float(np.hypot(*r))
    n = r / d if d > 1e-9 else np.zeros(2)
    cand_i = [vel_m_s[i]] if last_cmd_m_s is None else [vel_m_s[i], last_cmd_m_s[i]]
    cand_j = [vel_m_s[j]] if last_cmd_m_s is None else [vel_m_s[j], last_cmd_m_s[j]]
    closing_m_s = max(0.0, max(-float(np.dot(u, n)) for u in cand_i) + max(float(np.dot(u, n)) for u in cand_j))
    return p.min_separation_m + _brake_m(closing_m_s, p)


def _pair_violates(r0: np.ndarray, w: np.ndarray, required_m: float, horizon_s: float, p: SafetyParams) -> bool:
    dot = float(r0[0] * w[0] + r0[1] * w[1])
    if not dot < 0.0:
        return False
    d_now = float(np.hypot(*r0))
    closing_cmd = -dot / max(d_now, 1e-12)
    req = max(required_m, p.min_separation_m + _brake_m(closing_cmd, p))
    if d_now < req:
        return True
    return float(segment_min_distance(r0, w, horizon_s)) < req


def _pair_scale(r0: np.ndarray, w: np.ndarray, required_m: float, horizon_s: float, p: SafetyParams) -> float:
    if not _pair_violates(r0, w, required_m, horizon_s, p):
        return 1.0
    lo, hi = 0.0, 1.0
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if _pair_violates(r0, w * mid, required_m, horizon_s, p):
            hi = mid
        else:
            lo = mid
    return lo


def separation_shield_loop(
    pos_m: np.ndarray, vel_m_s: np.ndarray, cmd_m_s: np.ndarray, p: SafetyParams,
    horizon_s: float | None = None, last_cmd_m_s: np.ndarray | None = None,
) -> tuple[np.ndarray, tuple[Trip, ...]]:
    """``swarmctl.safety.rules.separation_shield`` as a loop over pairs (one env, (A, 2) arrays)."""
    a = pos_m.shape[0]
    cmd = np.array(cmd_m_s, dtype=np.float64, copy=True)
    horizon_s = p.control_period_s if horizon_s is None else max(horizon_s, p.control_period_s)
    required = {
        (i, j): _pair_required_m(pos_m, vel_m_s, i, j, p, last_cmd_m_s) for i in range(a) for j in range(i + 1, a)
    }
    trips: list[Trip] = []
    slowed: dict[tuple[int, int], float] = {}
    for _ in range(3):
        scale = np.ones(a)
        for (i, j), req in required.items():
            s = _pair_scale(pos_m[i] - pos_m[j], cmd[i] - cmd[j], req, horizon_s, p)
            if s < 1.0:
                scale[i] = min(scale[i], s)
                scale[j] = min(scale[j], s)
                slowed[(i, j)] = min(slowed.get((i, j), 1.0), s)
        if np.all(scale >= 1.0):
            break
        cmd *= scale[:, None]
    stopped: set[tuple[int, int]] = set()
    changed = True
    while changed:
        changed = False
        for (i, j), req in required.items():
            if _pair_violates(pos_m[i] - pos_m[j], cmd[i] - cmd[j], req, horizon_s, p):
                cmd[i] = 0.0
                cmd[j] = 0.0
                stopped.add((i, j))
                changed = True
    for (i, j), s in sorted(slowed.items()):
        d = float(np.hypot(*(pos_m[i] - pos_m[j])))
        what = "stopped" if (i, j) in stopped or s <= 1e-6 else f"slowed to {s:.2f}x"
        trips.append(Trip("separation", f"uav_{i}-uav_{j} {d:.2f} m apart, predicted inside {required[(i, j)]:.2f} m "
                          f"within {horizon_s:.2f} s: {what}", (i, j)))
    for i, j in sorted(stopped - set(slowed)):
        trips.append(Trip("separation", f"uav_{i}-uav_{j} stopped (final check)", (i, j)))
    return cmd, tuple(trips)


def final_check_loop(pos_m: np.ndarray, cmd_m_s: np.ndarray, required_m: dict[tuple[int, int], float],
                     horizon_s: float, p: SafetyParams) -> tuple[np.ndarray, set[tuple[int, int]]]:
    """The separation shield's final check alone, as the loop ran it: (A, 2) commands, the required distance
    per pair. Returns the commands after it and the stopped pairs."""
    cmd = np.array(cmd_m_s, dtype=np.float64, copy=True)
    stopped: set[tuple[int, int]] = set()
    changed = True
    while changed:
        changed = False
        for (i, j), req in required_m.items():
            if _pair_violates(pos_m[i] - pos_m[j], cmd[i] - cmd[j], req, horizon_s, p):
                cmd[i] = 0.0
                cmd[j] = 0.0
                stopped.add((i, j))
                changed = True
    return cmd, stopped


def shield_envs_loop(
    pos_m: np.ndarray, vel_m_s: np.ndarray, cmd_m_s: np.ndarray, last_cmd_m_s: np.ndarray, p: SafetyParams,
    horizon_s: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What ``ShieldedWorld.step`` did per env before it became array code: the geofence shield, then the loop
    separation shield, env by env.

    Shapes:
        pos_m, vel_m_s, cmd_m_s (already clamped), last_cmd_m_s: (E, A, 2). Returns the commands (E, A, 2), which
        envs were shielded (E,) bool, and the drones whose command each shield changed (separation, geofence),
        (E, A) bool each.
    """
    e, a = pos_m.shape[:2]
    out = np.array(cmd_m_s, dtype=np.float64, copy=True)
    hit = np.zeros(e, dtype=bool)
    sep_now = np.zeros((e, a), dtype=bool)
    fence_now = np.zeros((e, a), dtype=bool)
    for k in range(e):
        c0, gt = geofence_shield(pos_m[k], out[k], p, horizon_s, vel_m_s[k])
        c, st = separation_shield_loop(pos_m[k], vel_m_s[k], c0, p, horizon_s, last_cmd_m_s[k])
        if gt or st:
            hit[k] = True
            named_g = np.zeros(a, dtype=bool)
            named_s = np.zeros(a, dtype=bool)
            for t in gt:
                named_g[list(t.drone_ids)] = True
            for t in st:
                named_s[list(t.drone_ids)] = True
            fence_now[k] = named_g & (np.abs(c0 - out[k]) > 1e-9).any(axis=-1)
            sep_now[k] = named_s & (np.abs(c - c0) > 1e-9).any(axis=-1)
        out[k] = clamp_speed(c, p.max_speed_m_s)
    return out, hit, sep_now, fence_now


def breaker_loop(pos_m: np.ndarray, vel_m_s: np.ndarray, cmd_m_s: np.ndarray, held_steps: np.ndarray,
                 p: SafetyParams, horizon_s: float, last_cmd_m_s: np.ndarray | None = None,
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The deadlock breaker (``swarmctl.safety.rules.deadlock_breaker_batch``) written as loops over envs, drones,
    neighbours and candidate turns, from the rule in its docstring and docs/safety.md.

    Shapes:
        pos_m, vel_m_s, cmd_m_s, last_cmd_m_s: (E, A, 2); held_steps: (E, A). Returns the commands (E, A, 2), which
        drones it acted on (E, A), which of them wait (E, A), and their blockers (E, A) (-1: none).
    """
    from swarmctl.safety.rules import BREAKER_CLEAR_M, BREAKER_LEAN_M_S, breaker_stall_steps

    e, a = pos_m.shape[:2]
    out = np.array(cmd_m_s, dtype=np.float64, copy=True)
    acted = np.zeros((e, a), dtype=bool)
    waits = np.zeros((e, a), dtype=bool)
    blocker = np.full((e, a), -1)
    if p.deadlock_breaker == "off":
        return out, acted, waits, blocker
    h = max(horizon_s, p.control_period_s)
    for k in range(e):
        pos, c = pos_m[k], cmd_m_s[k]
        last = None if last_cmd_m_s is None else last_cmd_m_s[k]
        turn: dict[int, np.ndarray] = {}
        stuck: dict[int, int] = {}  # stalled and blocked, with no clear turn: drone -> blocker
        near: dict[int, set[int]] = {}
        for i in range(a):
            if held_steps[k, i] < breaker_stall_steps(p):
                continue
            req, best, best_d = {}, -1, np.inf
            for j in range(a):
                if j == i:
                    continue
                lo, hi = min(i, j), max(i, j)
                req[j] = _pair_required_m(pos, vel_m_s[k], lo, hi, p, last)
                to_j = pos[j] - pos[i]
                d = float(np.hypot(*to_j))
                cut = d > 1e-9 and _pair_violates(pos[lo] - pos[hi], c[lo] - c[hi], req[j], h, p)
                if cut and to_j[0] * c[i][0] + to_j[1] * c[i][1] > 0.0 and d < best_d:
                    best, best_d = j, d
            if best < 0:
                continue
            near[i] = {j for j in req if np.hypot(*(pos[j] - pos[i])) < req[j] + BREAKER_CLEAR_M}
            u = (pos[best] - pos[i]) / best_d
            right = np.array([u[1], -u[0]])
            lean = (c[i][0] * right[0] + c[i][1] * right[1]) - (c[best][0] * right[0] + c[best][1] * right[1])
            way = -1.0 if lean < -BREAKER_LEAN_M_S else 1.0
            speed = float(np.hypot(*c[i]))
            unit = c[i] / speed if speed > 1e-9 else u
            base = unit * min(max(speed, p.breaker_speed_m_s), p.max_speed_m_s)
            blocker[k, i] = best
            stuck[i] = best
            for deg in range(15, 121, 15):
                t = np.deg2rad(deg) * way
                cand = np.array([base[0] * np.cos(t) + base[1] * np.sin(t), -base[0] * np.sin(t) + base[1] * np.cos(t)])
                heads_into_near = False
                for j in near[i]:
                    to_j = pos[j] - pos[i]
                    if to_j[0] * cand[0] + to_j[1] * cand[1] >= 0.0:
                        heads_into_near = True
                if not heads_into_near:
                    turn[i] = cand
                    del stuck[i]
                    break
        for i, cand in turn.items():
            out[k, i] = cand
            acted[k, i] = True
        for i in stuck:
            to = [pos[j] - pos[i] for j in near[i] if j in turn]
            if any(v[0] * c[i][0] + v[1] * c[i][1] > 0.0 for v in to):
                out[k, i] = 0.0
                acted[k, i] = waits[k, i] = True
            else:
                blocker[k, i] = -1
    return out, acted, waits, blocker
