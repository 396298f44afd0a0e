"""Formation shapes keep their spacing; optimal assignment minimises the total distance."""

from __future__ import annotations

import itertools
import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from swarmctl.mission.formations import assign_slots, grid_slots, line_slots, polygon_slots, shape_slots
from swarmctl.mission.models import FormationSpec


def pairwise(x: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    return d[np.triu_indices(len(x), 1)]


@given(n=st.integers(3, 12), r=st.floats(0.5, 20), rot=st.floats(-360, 360), cx=st.floats(-5, 5), cy=st.floats(-5, 5))
def test_polygon_slots_keep_side_and_radius(n: int, r: float, rot: float, cx: float, cy: float) -> None:
    spec = FormationSpec(shape="circle", circumradius_m=r, rotation_deg=rot, center_m=(cx, cy))
    s = shape_slots(spec, n)
    np.testing.assert_allclose(np.linalg.norm(s - [cx, cy], axis=1), r, rtol=1e-9)
    side = np.linalg.norm(s - np.roll(s, 1, axis=0), axis=1)
    np.testing.assert_allclose(side, 2 * r * math.sin(math.pi / n), rtol=1e-9)
    assert pairwise(s).min() >= side.min() - 1e-9


@given(n=st.integers(2, 12), side=st.floats(0.5, 20))
def test_side_and_circumradius_agree(n: int, side: float) -> None:
    s = shape_slots(FormationSpec(shape="circle", side_m=side), n)
    np.testing.assert_allclose(np.linalg.norm(s[0] - s[1]), side, rtol=1e-9)


@given(n=st.integers(2, 16), spacing=st.floats(0.5, 10), cols=st.one_of(st.none(), st.integers(1, 6)))
def test_line_and_grid_keep_spacing(n: int, spacing: float, cols: int | None) -> None:
    line = line_slots(n, spacing)
    np.testing.assert_allclose(line.mean(axis=0), [0, 0], atol=1e-9)  # centred on the shape's centre
    np.testing.assert_allclose(np.diff(line[:, 0]), spacing, rtol=1e-9)
    grid = grid_slots(n, spacing, cols)
    assert len(np.unique(grid.round(9), axis=0)) == n
    assert pairwise(grid).min() >= spacing * (1 - 1e-9)


def test_paper_triangle_vertex_due_south() -> None:
    s = polygon_slots(3, 5.0)
    np.testing.assert_allclose(s, [[0, -5], [4.330127, 2.5], [-4.330127, 2.5]], atol=1e-6)


@given(st.lists(st.tuples(st.floats(-10, 10), st.floats(-10, 10)), min_size=2, max_size=6, unique=True), st.randoms())
def test_optimal_assignment_is_minimal(starts: list, rnd) -> None:
    starts_m = np.asarray(starts)
    slots = starts_m.copy()
    rnd.shuffle(slots)
    slots = slots + 0.5
    out = assign_slots(starts_m, slots)
    assert sorted(map(tuple, out)) == sorted(map(tuple, slots))
    cost = np.linalg.norm(out - starts_m, axis=1).sum()
    best = min(
        np.linalg.norm(slots[list(p)] - starts_m, axis=1).sum() for p in itertools.permutations(range(len(slots)))
    )
    assert cost <= best + 1e-9
