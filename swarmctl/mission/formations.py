"""Formation shapes and slot assignment.

Pure numpy, below the mission models: ``swarmctl.mission.models`` resolves every mission's targets here, so
this module never imports it and reads a formation through ``FormationShape`` instead. Shapes are generated
about the origin, rotated, then shifted to the centre; slot i of a regular polygon sits at angle
-90 deg + rotation + i * 360/n (so slot 0 of an unrotated triangle is due south, as the paper's (0, -5)).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal, Protocol

import numpy as np


class FormationShape(Protocol):
    """The fields of a formation that the slot functions read; ``swarmctl.mission.models.FormationSpec``
    (whose validator guarantees the combinations used below) is the one implementation."""

    @property
    def targets_m(self) -> Sequence[tuple[float, float]] | None:
        """Explicit slots [x, y], metres, or None for a generated shape."""

    @property
    def shape(self) -> str | None:
        """triangle, line, circle, grid or v, or None with explicit targets."""

    @property
    def circumradius_m(self) -> float | None:
        """triangle/circle: centre-to-slot distance, metres (or None with ``side_m``)."""

    @property
    def side_m(self) -> float | None:
        """triangle/circle: side length, metres (or None with ``circumradius_m``)."""

    @property
    def spacing_m(self) -> float | None:
        """line/grid/v: distance between neighbouring slots, metres."""

    @property
    def columns(self) -> int | None:
        """grid: number of columns, or None for ceil(sqrt(n))."""

    @property
    def center_m(self) -> tuple[float, float]:
        """Centre of the generated shape, metres."""

    @property
    def rotation_deg(self) -> float:
        """Counter-clockwise rotation about the centre, degrees."""

    @property
    def assignment(self) -> Literal["fixed", "optimal"]:
        """fixed (drone i gets slot i) or optimal (Hungarian)."""


def polygon_slots(n: int, circumradius_m: float) -> np.ndarray:
    """Vertices of a regular n-gon about the origin, slot 0 due south, counter-clockwise.

    Shapes:
        Returns (n, 2).
    """
    ang = -math.pi / 2 + 2 * math.pi * np.arange(n) / n
    return circumradius_m * np.stack([np.cos(ang), np.sin(ang)], axis=-1)


def line_slots(n: int, spacing_m: float) -> np.ndarray:
    """n slots on the x axis, centred on the origin.

    Shapes:
        Returns (n, 2).
    """
    x = (np.arange(n) - (n - 1) / 2) * spacing_m
    return np.stack([x, np.zeros(n)], axis=-1)


def grid_slots(n: int, spacing_m: float, columns: int | None) -> np.ndarray:
    """n slots on a row-major grid, centred on the origin.

    Shapes:
        Returns (n, 2).
    """
    cols = columns or math.ceil(math.sqrt(n))
    rows = math.ceil(n / cols)
    idx = np.arange(n)
    x = (idx % cols - (cols - 1) / 2) * spacing_m
    y = ((rows - 1) / 2 - idx // cols) * spacing_m
    return np.stack([x, y], axis=-1)


def v_slots(n: int, spacing_m: float) -> np.ndarray:
    """n slots on a V about the origin: slot 0 at the apex (due south of the rest), then one slot per arm in
    turn (odd slots on the west arm, even on the east), ``spacing_m`` apart along each arm, the arms 90 degrees
    apart (each 45 degrees off north). Centred on the slots' mean.

    Shapes:
        Returns (n, 2).
    """
    k = np.arange(n)
    rank = (k + 1) // 2  # 0 at the apex, then 1, 1, 2, 2, ... along the arms
    side = np.where(k % 2 == 1, -1.0, 1.0)
    step = spacing_m / math.sqrt(2.0)
    xy = np.stack([side * rank * step, rank * step], axis=-1)
    xy[0] = 0.0
    return xy - xy.mean(axis=0)


def shape_slots(spec: FormationShape, n: int) -> np.ndarray:
    """The formation's slots in the mission frame, before assignment.

    Shapes:
        Returns (n, 2) float64.
    """
    if spec.targets_m is not None:
        return np.asarray(spec.targets_m, dtype=np.float64).reshape(n, 2)
    if spec.shape in ("triangle", "circle"):
        r = spec.circumradius_m
        if r is None:
            assert spec.side_m is not None  # the validator: exactly one of circumradius_m and side_m
            # side = 2 R sin(pi / n) for a regular n-gon.
            r = spec.side_m / (2 * math.sin(math.pi / n)) if n > 1 else 0.0
        base = polygon_slots(n, r)
    elif spec.shape == "line":
        assert spec.spacing_m is not None  # the validator: line and grid need spacing_m
        base = line_slots(n, spec.spacing_m)
    elif spec.shape == "grid":
        assert spec.spacing_m is not None
        base = grid_slots(n, spec.spacing_m, spec.columns)
    elif spec.shape == "v":
        assert spec.spacing_m is not None
        base = v_slots(n, spec.spacing_m)
    else:  # pragma: no cover - the model validator rules this out
        raise ValueError(f"unknown shape {spec.shape!r}")
    th = math.radians(spec.rotation_deg)
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    return base @ rot.T + np.asarray(spec.center_m, dtype=np.float64)


def assign_slots(starts_m: np.ndarray, slots_m: np.ndarray) -> np.ndarray:
    """Minimum-total-distance assignment of slots to drones (Hungarian algorithm).

    Shapes:
        starts_m, slots_m: (A, 2). Returns the reordered slots, (A, 2): row i is drone i's target.
    """
    from scipy.optimize import linear_sum_assignment  # about 1 s to import; only optimal assignment needs it

    cost = np.linalg.norm(starts_m[:, None, :] - slots_m[None, :, :], axis=-1)
    rows, cols = linear_sum_assignment(cost)
    out = np.empty_like(slots_m)
    out[rows] = slots_m[cols]
    return out


def clear_slots(spec: FormationShape, n_full: int, pos_m: np.ndarray, keep_out_m: np.ndarray,
                radius_m: float) -> np.ndarray | None:
    """Targets for the ``len(pos_m)`` drones left of a formation of ``n_full``, none within ``radius_m`` of a
    ``keep_out_m`` point (a lost drone's fall zone), or None when the formation has no such room.

    In order: a generated shape for the drones left (the same shape, size and centre for n - 1), if none of its
    slots is in a fall zone; else (explicit ``targets_m``, or a shape that would cross a fall zone) the
    formation's own ``n_full`` slots outside every fall zone, of which the drones take the ones nearest in total
    (Hungarian on the rectangular cost). Assignment is always optimal here: the drones are mid-flight.

    Shapes:
        pos_m: (n, 2); keep_out_m: (Z, 2). Returns (n, 2) or None.
    """
    from scipy.optimize import linear_sum_assignment

    n = pos_m.shape[0]
    pos = np.nan_to_num(np.asarray(pos_m, dtype=np.float64))
    zones = np.asarray(keep_out_m, dtype=np.float64).reshape(-1, 2)

    def clear(slots: np.ndarray) -> np.ndarray:
        if not zones.size:
            return np.ones(slots.shape[0], dtype=bool)
        return np.asarray((np.linalg.norm(slots[:, None] - zones[None], axis=-1) > radius_m).all(axis=-1))

    if spec.targets_m is None and n >= 1:
        own = shape_slots(spec, n)
        if clear(own).all():
            return assign_slots(pos, own)
    full = shape_slots(spec, n_full)
    free = full[clear(full)]
    if free.shape[0] < n:
        return None
    cost = np.linalg.norm(pos[:, None, :] - free[None, :, :], axis=-1)
    rows, cols = linear_sum_assignment(cost)
    out = np.empty((n, 2))
    out[rows] = free[cols]
    return out


def resolve_targets(spec: FormationShape, starts_m: np.ndarray) -> np.ndarray:
    """Each drone's target: the shape's slots, assigned fixed or optimally.

    Shapes:
        starts_m: (A, 2). Returns (A, 2) float64.
    """
    n = starts_m.shape[0]
    slots = shape_slots(spec, n)
    if spec.assignment == "optimal":
        return assign_slots(starts_m, slots)
    return slots.copy()
