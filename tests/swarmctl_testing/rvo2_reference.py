"""A plain per-agent port of RVO2's ``Agent::computeNewVelocity`` (agents only, no obstacles) and its
``linearProgram1/2/3``: Python floats and loops, line for line as in RVO2's Agent.cpp (double precision
instead of float). ``tests/sim/test_orca.py`` checks ``swarmctl.sim.orca`` against it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

EPSILON = 1e-5

Vec = tuple[float, float]


@dataclass
class Line:
    point: Vec
    direction: Vec


def det(a: Vec, b: Vec) -> float:
    return a[0] * b[1] - a[1] * b[0]


def dot(a: Vec, b: Vec) -> float:
    return a[0] * b[0] + a[1] * b[1]


def sub(a: Vec, b: Vec) -> Vec:
    return (a[0] - b[0], a[1] - b[1])


def add(a: Vec, b: Vec) -> Vec:
    return (a[0] + b[0], a[1] + b[1])


def mul(s: float, a: Vec) -> Vec:
    return (s * a[0], s * a[1])


def abs_sq(a: Vec) -> float:
    return a[0] * a[0] + a[1] * a[1]


def linear_program1(lines: list[Line], line_no: int, radius: float, opt: Vec, direction_opt: bool
                    ) -> Vec | None:
    """The point on line ``line_no``, or None where RVO2 returns false."""
    ln = lines[line_no]
    dot_product = dot(ln.point, ln.direction)
    discriminant = dot_product * dot_product + radius * radius - abs_sq(ln.point)
    if discriminant < 0.0:
        return None
    sqrt_disc = math.sqrt(discriminant)
    t_left = -dot_product - sqrt_disc
    t_right = -dot_product + sqrt_disc
    for i in range(line_no):
        denominator = det(ln.direction, lines[i].direction)
        numerator = det(lines[i].direction, sub(ln.point, lines[i].point))
        if abs(denominator) <= EPSILON:
            if numerator < 0.0:
                return None
            continue
        t = numerator / denominator
        if denominator >= 0.0:
            t_right = min(t_right, t)
        else:
            t_left = max(t_left, t)
        if t_left > t_right:
            return None
    if direction_opt:
        if dot(opt, ln.direction) > 0.0:
            return add(ln.point, mul(t_right, ln.direction))
        return add(ln.point, mul(t_left, ln.direction))
    t = dot(ln.direction, sub(opt, ln.point))
    if t < t_left:
        return add(ln.point, mul(t_left, ln.direction))
    if t > t_right:
        return add(ln.point, mul(t_right, ln.direction))
    return add(ln.point, mul(t, ln.direction))


def linear_program2(lines: list[Line], radius: float, opt: Vec, direction_opt: bool) -> tuple[int, Vec]:
    """(the first line that failed, or len(lines); the result)."""
    if direction_opt:
        result = mul(radius, opt)
    elif abs_sq(opt) > radius * radius:
        n = math.sqrt(abs_sq(opt))
        result = (opt[0] / n * radius, opt[1] / n * radius)
    else:
        result = opt
    for i in range(len(lines)):
        if det(lines[i].direction, sub(lines[i].point, result)) > 0.0:
            new = linear_program1(lines, i, radius, opt, direction_opt)
            if new is None:
                return i, result
            result = new
    return len(lines), result


def linear_program3(lines: list[Line], begin: int, radius: float, result: Vec) -> Vec:
    distance = 0.0
    for i in range(begin, len(lines)):
        if det(lines[i].direction, sub(lines[i].point, result)) > distance:
            proj: list[Line] = []
            for j in range(i):
                determinant = det(lines[i].direction, lines[j].direction)
                if abs(determinant) <= EPSILON:
                    if dot(lines[i].direction, lines[j].direction) > 0.0:
                        continue
                    point = mul(0.5, add(lines[i].point, lines[j].point))
                else:
                    s = det(lines[j].direction, sub(lines[i].point, lines[j].point)) / determinant
                    point = add(lines[i].point, mul(s, lines[i].direction))
                d = sub(lines[j].direction, lines[i].direction)
                n = math.sqrt(abs_sq(d))
                proj.append(Line(point, (d[0] / n, d[1] / n)))
            opt = (-lines[i].direction[1], lines[i].direction[0])
            fail, new = linear_program2(proj, radius, opt, True)
            if fail >= len(proj):
                result = new
            distance = det(lines[i].direction, sub(lines[i].point, result))
    return result


def orca_lines(i: int, pos: list[Vec], vel: list[Vec], radius: float, tau: float, dt: float,
               neighbor_dist: float) -> list[Line]:
    """Agent i's ORCA lines, neighbours nearest first (RVO2's insertAgentNeighbor keeps them sorted)."""
    neighbors = sorted((abs_sq(sub(pos[j], pos[i])), j) for j in range(len(pos))
                       if j != i and abs_sq(sub(pos[j], pos[i])) < neighbor_dist * neighbor_dist)
    lines = []
    inv_tau = 1.0 / tau
    for _, j in neighbors:
        rel_pos = sub(pos[j], pos[i])
        rel_vel = sub(vel[i], vel[j])
        dist_sq = abs_sq(rel_pos)
        comb = radius + radius
        comb_sq = comb * comb
        if dist_sq > comb_sq:
            w = sub(rel_vel, mul(inv_tau, rel_pos))
            w_len_sq = abs_sq(w)
            dot1 = dot(w, rel_pos)
            if dot1 < 0.0 and dot1 * dot1 > comb_sq * w_len_sq:
                w_len = math.sqrt(w_len_sq)
                unit_w = (w[0] / w_len, w[1] / w_len)
                direction = (unit_w[1], -unit_w[0])
                u = mul(comb * inv_tau - w_len, unit_w)
            else:
                leg = math.sqrt(dist_sq - comb_sq)
                if det(rel_pos, w) > 0.0:
                    direction = ((rel_pos[0] * leg - rel_pos[1] * comb) / dist_sq,
                                 (rel_pos[0] * comb + rel_pos[1] * leg) / dist_sq)
                else:
                    direction = (-((rel_pos[0] * leg + rel_pos[1] * comb) / dist_sq),
                                 -((-rel_pos[0] * comb + rel_pos[1] * leg) / dist_sq))
                dot2 = dot(rel_vel, direction)
                u = sub(mul(dot2, direction), rel_vel)
        else:
            inv_dt = 1.0 / dt
            w = sub(rel_vel, mul(inv_dt, rel_pos))
            w_len = math.sqrt(abs_sq(w))
            unit_w = (w[0] / w_len, w[1] / w_len)
            direction = (unit_w[1], -unit_w[0])
            u = mul(comb * inv_dt - w_len, unit_w)
        lines.append(Line(add(vel[i], mul(0.5, u)), direction))
    return lines


def new_velocity(i: int, pos: list[Vec], vel: list[Vec], pref: Vec, radius: float, tau: float, dt: float,
                 max_speed: float, neighbor_dist: float = math.inf) -> tuple[Vec, bool]:
    """Agent i's new velocity, and whether the 2-D LP was feasible."""
    lines = orca_lines(i, pos, vel, radius, tau, dt, neighbor_dist)
    fail, result = linear_program2(lines, max_speed, pref, False)
    if fail < len(lines):
        return linear_program3(lines, fail, max_speed, result), False
    return result, True
