"""``ordered_sum`` (the APF sum over a drone's pairs from A = 9 on) against the chunk-by-chunk loop it replaced."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from swarmctl.sim.rewards import ordered_sum


def ordered_sum_loop(x: np.ndarray, axis: int) -> np.ndarray:
    """The Python loop over chunks of 7 that ``ordered_sum`` was (commit c4d5571)."""
    n = x.shape[axis]
    if n < 8:
        return np.add.reduce(x, axis=axis)
    total = np.add.reduce(np.take(x, range(0, 7), axis=axis), axis=axis)
    for start in range(7, n, 7):
        total += np.add.reduce(np.take(x, range(start, min(start + 7, n)), axis=axis), axis=axis)
    return total


values = st.floats(-1e3, 1e3, allow_nan=False, width=64)


@settings(max_examples=200, deadline=None)
@given(a=st.integers(1, 4), n=st.integers(1, 56), e=st.sampled_from([1, 2, 5, 64]), data=st.data())
def test_the_array_sum_is_the_chunk_loop_bit_for_bit(a, n, e, data):
    x = data.draw(hnp.arrays(np.float64, (a, n, e), elements=values))
    np.testing.assert_array_equal(ordered_sum(x, axis=1), ordered_sum_loop(x, axis=1))


@settings(max_examples=50, deadline=None)
@given(n=st.integers(8, 200), data=st.data())
def test_a_batch_sums_each_env_as_it_sums_it_alone(n, data):
    """The point of the fixed order: any E rounds the same (also past 56 terms, where the chunk sums are
    themselves summed in chunks)."""
    x = data.draw(hnp.arrays(np.float64, (3, n, 9), elements=values))
    batched = ordered_sum(x, axis=1)
    for k in range(9):
        np.testing.assert_array_equal(batched[:, k], ordered_sum(x[:, :, k:k + 1], axis=1)[:, 0])
