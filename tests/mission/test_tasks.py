"""The task sampler draws what the mission's ``task:`` block says, with the documented geometry."""

from __future__ import annotations

import itertools
import math
from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmctl.mission.models import TaskSpec
from swarmctl.mission.tasks import TaskSampler, task_mission

SPEC = TaskSpec(drones=[3, 5, 8], shapes=["circle", "line", "grid", "v", "random"], spacing_m=(2.0, 4.0),
                rotation_deg=(-30.0, 60.0), starts=["random", "rows", "line"], start_box_m=20.0,
                start_spacing_m=2.5)


def _draws(spec: TaskSpec, n: int, seed: int = 0):
    s = TaskSampler(spec, (1.0, -2.0), np.random.default_rng(seed))
    return [s.draw() for _ in range(n)]


def _uniform_ok(counts: Counter, choices: list, n: int) -> None:
    """Every choice drawn, each within 5 standard deviations of n / len(choices), and nothing else."""
    assert set(counts) == set(choices)
    p = 1 / len(choices)
    for c in choices:
        assert abs(counts[c] - n * p) <= 5 * math.sqrt(n * p * (1 - p)), (c, counts)


def test_choices_are_uniform_over_what_the_spec_lists():
    n = 1500
    tasks = _draws(SPEC, n)
    _uniform_ok(Counter(t.num_drones for t in tasks), SPEC.drones, n)
    _uniform_ok(Counter(t.shape for t in tasks), SPEC.shapes, n)
    _uniform_ok(Counter(t.start_layout for t in tasks), SPEC.starts, n)


def test_ranges_are_uniform_between_their_ends():
    n = 1500
    tasks = _draws(SPEC, n, seed=1)
    for values, (lo, hi) in (([t.spacing_m for t in tasks], SPEC.spacing_m),
                             ([t.rotation_deg for t in tasks], SPEC.rotation_deg)):
        v = np.array(values)
        assert v.min() >= lo and v.max() <= hi
        # uniform: mean (lo+hi)/2 and every quarter of the range about a quarter of the draws
        assert abs(v.mean() - (lo + hi) / 2) < 0.05 * (hi - lo)
        quarters = np.histogram(v, bins=4, range=(lo, hi))[0]
        assert (abs(quarters - n / 4) < 5 * math.sqrt(n * 3 / 16)).all(), quarters


def test_a_single_choice_is_always_drawn():
    spec = TaskSpec(drones=[6], shapes=["v"], spacing_m=(3.0, 3.0), rotation_deg=(0.0, 0.0), starts=["rows"])
    for t in _draws(spec, 20):
        assert (t.num_drones, t.shape, t.spacing_m, t.rotation_deg, t.start_layout) == (6, "v", 3.0, 0.0, "rows")
        assert t.starts_m.shape == t.targets_m.shape == (6, 2)


def _nearest(pts: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    d[np.diag_indices(len(pts))] = np.inf
    return d.min(axis=1)


@given(st.integers(0, 2**31 - 1))
@settings(max_examples=40, deadline=None)
def test_geometry_follows_the_spacing_and_the_assignment_is_optimal(seed):
    t = _draws(SPEC, 1, seed)[0]
    near = _nearest(t.targets_m)
    if t.shape in ("circle", "line", "grid", "v"):  # every slot's nearest neighbour is one spacing away
        np.testing.assert_allclose(near, t.spacing_m, rtol=1e-9) if t.shape != "v" else \
            np.testing.assert_allclose(near.min(), t.spacing_m * min(1.0, 2 * math.sin(math.radians(35))), rtol=1e-9)
    else:
        assert near.min() >= t.spacing_m - 1e-12
    assert _nearest(t.starts_m).min() >= SPEC.start_spacing_m - 1e-9
    if t.start_layout == "random":
        assert (np.abs(t.starts_m - (1.0, -2.0)) <= SPEC.start_box_m / 2).all()
    assert t.assignment == "optimal"
    if t.num_drones <= 5:  # Hungarian: no permutation of the slots has a smaller total distance
        total = np.linalg.norm(t.starts_m - t.targets_m, axis=1).sum()
        best = min(np.linalg.norm(t.starts_m - t.targets_m[list(p)], axis=1).sum()
                   for p in itertools.permutations(range(t.num_drones)))
        assert total <= best + 1e-9


def test_a_fixed_fraction_of_tasks_keeps_the_shape_order():
    spec = SPEC.model_copy(update={"fixed_fraction": 0.3})
    n = 1000
    tasks = _draws(spec, n, seed=4)
    fixed = [t for t in tasks if t.assignment == "fixed"]
    assert abs(len(fixed) - 0.3 * n) <= 5 * math.sqrt(n * 0.3 * 0.7)
    assert all(t.assignment == "optimal" for t in _draws(SPEC, 200, seed=5))


@given(st.integers(0, 2**31 - 1))
@settings(max_examples=40, deadline=None)
def test_swap_starts_mirror_the_slots_and_keep_their_assignment(seed):
    spec = SPEC.model_copy(update={"starts": ["swap"]})
    t = _draws(spec, 1, seed)[0]
    assert t.start_layout == "swap" and t.assignment == "fixed"  # even though the spec says optimal
    centre = t.targets_m.mean(axis=0)
    # drone i starts at slot i mirrored through the slots' centre: its straight path runs through that centre
    np.testing.assert_allclose(t.starts_m + t.targets_m, np.broadcast_to(2 * centre, t.starts_m.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(t.starts_m - centre, axis=1),
                               np.linalg.norm(t.targets_m - centre, axis=1), atol=1e-9)
    if t.shape == "circle":  # the antipodal swap of missions/hard/: the same slots, every drone to the opposite one
        np.testing.assert_allclose(np.sort(_nearest(t.starts_m)), np.sort(_nearest(t.targets_m)), atol=1e-9)


def test_swap_is_drawn_as_often_as_the_other_layouts_and_leaves_their_draws_alone():
    spec = SPEC.model_copy(update={"starts": ["random", "rows", "line", "swap"]})
    n = 1500
    tasks = _draws(spec, n, seed=6)
    _uniform_ok(Counter(t.start_layout for t in tasks), spec.starts, n)
    assert all(t.assignment == ("fixed" if t.start_layout == "swap" else "optimal") for t in tasks)


def test_a_drawn_task_is_a_mission_with_those_drones_and_targets():
    from pathlib import Path

    from swarmctl.mission import load_mission

    m = load_mission(Path(__file__).resolve().parents[2] / "missions" / "generalist.yaml")
    spec = m.task
    assert spec is not None
    t = TaskSampler(spec, (0.0, 0.0), np.random.default_rng(3)).draw()
    tm = task_mission(m, t)
    assert tm.task is None and tm.n_drones == t.num_drones
    np.testing.assert_array_equal(tm.starts_m, t.starts_m)
    np.testing.assert_array_equal(tm.targets_m, t.targets_m)


def test_bad_ranges_are_refused():
    with pytest.raises(ValueError, match="spacing_m is"):
        TaskSpec(drones=[3], spacing_m=(4.0, 2.0))
    with pytest.raises(ValueError, match="drones"):
        TaskSpec(drones=[1])
