"""The task sampler: draws formation tasks (drone count, shape, size, rotation, starts, assignment) from a
mission's ``task:`` family (``TaskSpec``). Pure numpy, below the learner: the generalist's trainer asks it for a
task every round (``swarmctl.learn.generalist``), and ``task_mission`` makes a drawn task a ``Mission``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from swarmctl.mission.formations import assign_slots, grid_slots, line_slots, polygon_slots

if TYPE_CHECKING:
    from swarmctl.mission.models import Mission, TaskSpec

_MAX_ROUNDS = 500


@dataclass(frozen=True)
class Task:
    """One drawn task.

    Shapes:
        starts_m, targets_m: (N, 2); ``targets_m[i]`` is drone i's slot after assignment.
    """

    num_drones: int
    shape: str
    spacing_m: float
    rotation_deg: float
    start_layout: str
    starts_m: np.ndarray
    targets_m: np.ndarray
    assignment: str = "optimal"


def v_slots(n: int, spacing_m: float, half_angle_deg: float) -> np.ndarray:
    """A V: slot 0 at the apex, then alternately on the right and left arms, ``spacing_m`` apart along each
    arm, opening north, centred on the slots' mean.

    Shapes:
        Returns (n, 2).
    """
    k = (np.arange(n) + 1) // 2  # 0, 1, 1, 2, 2, ...
    side = np.where(np.arange(n) % 2 == 1, 1.0, -1.0)
    th = math.radians(half_angle_deg)
    pts = np.stack([side * k * spacing_m * math.sin(th), k * spacing_m * math.cos(th)], axis=-1)
    return pts - pts.mean(axis=0)


def random_points(n: int, spacing_m: float, box_m: float, rng: np.random.Generator) -> np.ndarray:
    """n points uniform in a ``box_m`` square about the origin, pairwise at least ``spacing_m`` apart (rejection:
    each point is redrawn until it keeps the spacing).

    Raises:
        ValueError: no such layout was found (the box is too small for n points at that spacing).

    Shapes:
        Returns (n, 2).
    """
    pts = np.empty((0, 2))
    for _ in range(_MAX_ROUNDS * n):
        if len(pts) == n:
            return pts
        p = rng.uniform(-box_m / 2, box_m / 2, 2)
        if len(pts) == 0 or np.min(np.linalg.norm(pts - p, axis=1)) >= spacing_m:
            pts = np.vstack([pts, p])
    if len(pts) == n:
        return pts
    raise ValueError(f"could not place {n} points {spacing_m:g} m apart in a {box_m:g} m square")


def _rotate(pts: np.ndarray, deg: float) -> np.ndarray:
    th = math.radians(deg)
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    out: np.ndarray = pts @ rot.T
    return out


def shape_points(shape: str, n: int, spacing_m: float, spec: TaskSpec, rng: np.random.Generator) -> np.ndarray:
    """The slots of one shape about the origin, unrotated (neighbouring slots ``spacing_m`` apart).

    Shapes:
        Returns (n, 2).
    """
    if shape == "circle":
        return polygon_slots(n, spacing_m / (2 * math.sin(math.pi / n)))
    if shape == "line":
        return line_slots(n, spacing_m)
    if shape == "grid":
        return grid_slots(n, spacing_m, None)
    if shape == "v":
        return v_slots(n, spacing_m, float(spec.v_angle_deg))
    if shape == "random":
        # a disc-sized square that holds n points at this spacing comfortably (about 3 spacings^2 per point)
        return random_points(n, spacing_m, spacing_m * math.sqrt(3.0 * n), rng)
    raise ValueError(f"unknown task shape {shape!r}")


def start_points(layout: str, n: int, spec: TaskSpec, rng: np.random.Generator) -> np.ndarray:
    """Start positions about the origin for one start layout (``TaskSpec.starts``); drones in random order.

    Shapes:
        Returns (n, 2).
    """
    d = float(spec.start_spacing_m)
    if layout == "random":
        pts = random_points(n, d, float(spec.start_box_m), rng)
    elif layout == "rows":
        cols = math.ceil(n / 2)
        idx = np.arange(n)
        pts = np.stack([(idx // cols - 0.5) * d * 1.2, (idx % cols - (cols - 1) / 2) * d], axis=-1)
    elif layout == "line":
        pts = line_slots(n, d)[:, ::-1].copy()
    else:
        raise ValueError(f"unknown start layout {layout!r}")
    if layout != "random":
        pts = _rotate(pts, float(rng.uniform(0.0, 360.0)))
    return pts[rng.permutation(n)]


def swap_starts(slots_m: np.ndarray) -> np.ndarray:
    """The ``swap`` start layout: each slot mirrored through the slots' centre (drone i starts opposite slot i).

    Shapes:
        slots_m: (n, 2). Returns (n, 2).
    """
    out: np.ndarray = 2.0 * slots_m.mean(axis=0) - slots_m
    return out


class TaskSampler:
    """Draws tasks from a ``TaskSpec`` (see the module docstring), from its own seeded generator.

    Args:
        spec: the family.
        center_m: where tasks are centred (the arena's centre).
        rng: the generator (the trainer's, so runs stay reproducible).
    """

    def __init__(self, spec: TaskSpec, center_m: tuple[float, float], rng: np.random.Generator) -> None:
        self.spec = spec
        self.center_m = np.asarray(center_m, dtype=np.float64)
        self.rng = rng

    def draw(self) -> Task:
        """One task: every choice uniform over what the spec lists (ranges: uniform in [low, high])."""
        s, rng = self.spec, self.rng
        n = int(s.drones[int(rng.integers(len(s.drones)))])
        shape = str(s.shapes[int(rng.integers(len(s.shapes)))])
        spacing = float(rng.uniform(s.spacing_m[0], s.spacing_m[1]))
        rotation = float(rng.uniform(s.rotation_deg[0], s.rotation_deg[1]))
        layout = str(s.starts[int(rng.integers(len(s.starts)))])
        slots = _rotate(shape_points(shape, n, spacing, s, rng), rotation) + self.center_m
        if layout == "swap":  # each drone opposite its own slot, through the slots' centre; the slots stay fixed
            starts, optimal = swap_starts(slots), False
        else:
            starts = start_points(layout, n, s, rng) + self.center_m
            optimal = s.assignment == "optimal" and not (s.fixed_fraction > 0 and rng.random() < s.fixed_fraction)
        targets = assign_slots(starts, slots) if optimal else slots
        return Task(n, shape, spacing, rotation, layout, starts, targets, "optimal" if optimal else "fixed")


def task_mission(mission: Mission, task: Task) -> Mission:
    """``mission`` with ``task``'s drones, starts and (assigned) targets as explicit points, no ``task:`` block.

    Raises:
        pydantic.ValidationError: the task does not fit the mission (a point outside the arena, slots within
            the collision distance).
    """
    from swarmctl.mission.models import DroneSpec, FormationSpec

    drones = [DroneSpec(start_m=(float(x), float(y))) for x, y in task.starts_m]
    formation = FormationSpec(targets_m=[(float(x), float(y)) for x, y in task.targets_m])
    data = {**mission.model_dump(), "drones": [d.model_dump() for d in drones],
            "formation": formation.model_dump(), "task": None}
    return type(mission).model_validate(data)
