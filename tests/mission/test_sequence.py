"""Formation sequences (``swarmctl.mission.sequence``): the mission fields, the V shape, and the sequencer's rule
(a phase advances only after its formation was reached and held, and the next targets are the minimum-total-
distance permutation of the next shape's slots)."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmctl.errors import MissionError
from swarmctl.mission import load_mission, mission_from_dict
from swarmctl.mission.formations import shape_slots, v_slots
from swarmctl.mission.sequence import FormationSequence

ROOT = Path(__file__).resolve().parents[2]
DRONES = [{"start_m": [0.0, 0.0]}, {"start_m": [0.0, -3.0]}, {"start_m": [0.0, 3.0]}]
TRIANGLE = {"shape": "triangle", "circumradius_m": 4.0}


def _mission(**fields):
    return mission_from_dict({"name": "s", "drones": DRONES, **fields}, source="s.yaml")


# -- the mission fields --------------------------------------------------------------------------------------
def test_the_shipped_sequence_mission_is_triangle_line_v():
    m = load_mission(ROOT / "missions" / "sequence3.yaml")
    assert m.is_sequence and [p.shape for p in m.phases] == ["triangle", "line", "v"]
    assert m.formation is None and m.phase_fields == ("formations[0]", "formations[1]", "formations[2]")


def test_a_single_formation_is_a_sequence_of_one_and_keeps_its_fingerprint():
    m = _mission(formation={"targets_m": [[0, -5], [-4.33, 2.5], [4.33, 2.5]]})
    assert not m.is_sequence and m.phases == (m.formation,) and m.phase_hold_s == (0.0,)
    assert "formations" not in m.model_dump(mode="json") or m.formations is None
    # the same mission written with an explicit `formations: null` has the same fingerprint
    again = _mission(formation={"targets_m": [[0, -5], [-4.33, 2.5], [4.33, 2.5]]}, formations=None)
    assert again.fingerprint() == m.fingerprint()


@pytest.mark.parametrize("fields", [{}, {"formation": TRIANGLE, "formations": [TRIANGLE]}])
def test_exactly_one_of_formation_and_formations(fields):
    with pytest.raises(MissionError, match="exactly one of formation .* or formations"):
        _mission(**fields)


def test_a_bad_phase_is_named_by_its_index():
    with pytest.raises(MissionError, match=r"formations\[1\] target \d .* is outside the arena"):
        _mission(formations=[TRIANGLE, {"shape": "line", "spacing_m": 15.0}])
    with pytest.raises(MissionError, match=r"formations\[1\]\.hold_s: Input should be greater than or equal to 0"):
        _mission(formations=[TRIANGLE, {"shape": "line", "spacing_m": 3.0, "hold_s": -1}])
    with pytest.raises(MissionError, match=r"formations\[0\]: .*shape 'v' needs spacing_m"):
        _mission(formations=[{"shape": "v"}])  # a v needs spacing_m


def test_a_phase_assigns_optimally_unless_it_says_fixed():
    m = _mission(formations=[TRIANGLE, {"shape": "line", "spacing_m": 3.0}, {**TRIANGLE, "assignment": "fixed"}])
    assert [p.assignment for p in m.phases] == ["optimal", "optimal", "fixed"]


# -- the V shape ---------------------------------------------------------------------------------------------
@given(st.integers(2, 12), st.floats(0.5, 20.0))
def test_v_slots_sit_spacing_apart_along_two_arms_90_degrees_apart(n, spacing):
    s = v_slots(n, spacing)
    assert s.shape == (n, 2)
    np.testing.assert_allclose(s.mean(axis=0), 0.0, atol=1e-9)
    apex = s[0]
    assert np.all(s[1:, 1] > apex[1])  # the apex is due south of every other slot
    for arm in (s[1::2], s[2::2]):  # west arm (odd slots) and east arm (even slots), outward
        chain = np.vstack([apex, arm])
        np.testing.assert_allclose(np.linalg.norm(np.diff(chain, axis=0), axis=-1), spacing, rtol=1e-9)
        d = arm - apex
        np.testing.assert_allclose(np.abs(d[:, 0]), d[:, 1], rtol=1e-9)  # 45 degrees off north


def test_a_v_formation_is_rotated_and_centred_like_the_other_shapes():
    m = _mission(formation={"shape": "v", "spacing_m": 4.0, "center_m": [1.0, 2.0], "rotation_deg": 180})
    slots = shape_slots(m.phases[0], 3)
    np.testing.assert_allclose(slots.mean(axis=0), [1.0, 2.0], atol=1e-9)
    assert slots[0, 1] > slots[1:, 1].max()  # rotated half a turn: the apex is north


# -- the sequencer -------------------------------------------------------------------------------------------
class _Phase:
    """A FormationShape with explicit slots."""

    def __init__(self, slots, assignment="optimal"):
        self.targets_m = [tuple(map(float, p)) for p in slots]
        self.assignment = assignment
        self.shape = self.circumradius_m = self.side_m = self.spacing_m = self.columns = None
        self.center_m = (0.0, 0.0)
        self.rotation_deg = 0.0


slots_st = st.lists(st.tuples(st.floats(-20, 20), st.floats(-20, 20)), min_size=4, max_size=4)


@settings(max_examples=60, deadline=None)
@given(
    holds=st.lists(st.sampled_from([0.0, 0.3, 0.9, 2.0]), min_size=1, max_size=4),
    need=st.integers(1, 4),
    inside=st.lists(st.booleans(), min_size=1, max_size=80),
)
def test_a_phase_advances_only_after_its_formation_was_reached_and_held(holds, need, inside):
    """Drive one swarm with a random inside/outside pattern: every advance comes after ``need`` inside steps in a
    row (the reach) followed by the phase's hold; the phase never skips one, never passes the last, and the last
    phase, once reached, is complete."""
    period = 0.3
    a = 3
    phases = [_Phase(np.array([[0, 0], [5, 0], [10, 0]]) + 30.0 * k) for k in range(len(holds))]
    seq = FormationSequence(phases, holds, np.asarray(phases[0].targets_m), threshold_m=1.0, hold_steps=need)
    streak, reached_at = 0, None
    for t, is_inside in enumerate(inside):
        now = t * period
        phase = int(seq.phase[0])
        pos = seq.targets_m.copy() if is_inside else seq.targets_m + 5.0
        change = seq.update(pos, now)
        streak = streak + 1 if (is_inside and reached_at is None) else 0
        if reached_at is None and streak >= need:
            reached_at = now
        assert bool(change.reached[0]) == (reached_at == now)
        if change.advanced[0]:
            assert reached_at is not None and now - reached_at >= holds[phase] - 1e-9
            assert int(seq.phase[0]) == phase + 1 and phase + 1 <= len(holds) - 1
            np.testing.assert_allclose(np.sort(seq.targets_m[0], axis=0),
                                       np.sort(np.asarray(phases[phase + 1].targets_m), axis=0))
            streak, reached_at = 0, None
        else:
            assert int(seq.phase[0]) == phase
            if reached_at is not None and phase < len(holds) - 1:
                assert now - reached_at < holds[phase] - 1e-9  # held long enough would have advanced
        assert bool(seq.complete[0]) == (reached_at is not None and int(seq.phase[0]) == len(holds) - 1)
        assert seq.targets_m.shape == (1, a, 2)


@settings(max_examples=60, deadline=None)
@given(pos=slots_st, slots=slots_st)
def test_the_next_targets_are_the_permutation_of_the_slots_nearest_in_total(pos, slots):
    pos_m, slots_m = np.asarray(pos), np.asarray(slots)
    seq = FormationSequence([_Phase(pos_m), _Phase(slots_m)], [0.0, 0.0], pos_m, threshold_m=1.0, hold_steps=1)
    change = seq.update(pos_m[None], 0.0)  # at its first targets: reached, no hold, next
    assert change.reached[0] and change.advanced[0] and seq.phase[0] == 1
    got = seq.targets_m[0]
    # a permutation of the slots
    np.testing.assert_allclose(np.sort(got.view("f8,f8"), axis=0).view("f8"),
                               np.sort(slots_m.view("f8,f8"), axis=0).view("f8"))
    best = min(np.linalg.norm(pos_m - slots_m[list(p)], axis=-1).sum() for p in itertools.permutations(range(4)))
    assert np.linalg.norm(pos_m - got, axis=-1).sum() <= best + 1e-9


def test_fixed_assignment_keeps_slot_i_for_drone_i():
    first = np.array([[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]])
    nxt = np.array([[10.0, 0.0], [5.0, 0.0], [0.0, 0.0]])  # reversed: the optimal assignment would keep them put
    seq = FormationSequence([_Phase(first), _Phase(nxt, "fixed")], [0.0, 0.0], first, threshold_m=1.0, hold_steps=1)
    seq.update(first[None], 0.0)
    np.testing.assert_array_equal(seq.targets_m[0], nxt)
    opt = FormationSequence([_Phase(first), _Phase(nxt)], [0.0, 0.0], first, threshold_m=1.0, hold_steps=1)
    opt.update(first[None], 0.0)
    np.testing.assert_array_equal(opt.targets_m[0], first)


def test_envs_advance_independently_and_counts_gate_the_streak():
    first = np.array([[0.0, 0.0], [5.0, 0.0]])
    second = first + 20.0
    seq = FormationSequence([_Phase(first), _Phase(second)], [0.6, 0.0], first, threshold_m=1.0, hold_steps=2,
                            num_envs=3)
    at = np.broadcast_to(first, (3, 2, 2)).copy()
    at[2] += 9.0  # env 2 is away
    counts = np.array([True, False, True])  # env 1's steps do not count (e.g. the monitor held it)
    for t in range(6):
        seq.update(at, 0.3 * t, counts)
    assert seq.phase.tolist() == [1, 0, 0]
    seq.reset()
    assert seq.phase.tolist() == [0, 0, 0] and not seq.reached.any()
    np.testing.assert_array_equal(seq.targets_m, np.broadcast_to(first, (3, 2, 2)))
