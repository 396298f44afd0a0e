"""The braked P-controller (swarmctl.sim.brake) against a per-drone loop of its formula, and its limits."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from swarmctl.sim.brake import BrakeParams, approach_brake, braked_p_actions

finite = st.floats(-20.0, 20.0, allow_nan=False, allow_infinity=False, allow_subnormal=False)


def _one(dx: float, dy: float, vx: float, vy: float, p: BrakeParams) -> tuple[float, float]:
    """The module docstring's two lines for one drone, written out in scalars."""
    tx, ty = -dx, -dy  # toward the target
    d = math.hypot(tx, ty)
    cx, cy = p.kp_per_s * tx, p.kp_per_s * ty
    speed = math.hypot(cx, cy)
    if speed > p.max_speed_m_s:
        cx, cy = cx * p.max_speed_m_s / speed, cy * p.max_speed_m_s / speed
    ux, uy = (tx / d, ty / d) if d > 1e-9 else (tx / 1e-9, ty / 1e-9)
    toward = cx * ux + cy * uy
    cap = math.sqrt(2.0 * p.accel_m_s2 * max(d - p.lag_s * max(vx * ux + vy * uy, 0.0), 0.0))
    cx, cy = cx + (min(toward, cap) - toward) * ux, cy + (min(toward, cap) - toward) * uy
    return (min(max(cx / p.max_speed_m_s, -1.0), 1.0), min(max(cy / p.max_speed_m_s, -1.0), 1.0))


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, (5, 3, 4), elements=finite),
       st.floats(0.5, 4.0), st.floats(0.2, 3.0), st.floats(0.5, 5.0), st.floats(0.0, 1.0))
def test_matches_a_per_drone_loop(features: np.ndarray, vmax: float, kp: float, accel: float, lag: float) -> None:
    p = BrakeParams(max_speed_m_s=vmax, kp_per_s=kp, accel_m_s2=accel, lag_s=lag)
    got = braked_p_actions(features, p)
    assert got.shape == (5, 3, 2)
    want = np.array([[_one(*f, p) for f in env] for env in features])
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
    assert np.all(np.abs(got) <= 1.0)


def test_limits() -> None:
    p = BrakeParams(max_speed_m_s=2.0, kp_per_s=1.0, accel_m_s2=2.0, lag_s=0.5)
    # on the target, at rest: nothing to do
    np.testing.assert_allclose(braked_p_actions(np.zeros(4), p), [0.0, 0.0], atol=1e-12)
    # far away at rest: full speed straight at the target (the cap sqrt(2 * 2 * 10) is above max speed)
    np.testing.assert_allclose(braked_p_actions(np.array([10.0, 0.0, 0.0, 0.0]), p), [-1.0, 0.0], atol=1e-12)
    # 1 m out at 2 m/s toward it: it could not stop any more (d - lag v = 0), so nothing more toward it
    np.testing.assert_allclose(braked_p_actions(np.array([1.0, 0.0, -2.0, 0.0]), p), [0.0, 0.0], atol=1e-12)
    # the brake caps only the part toward the target: a command sideways passes unchanged
    cmd = np.array([0.0, 1.5])
    np.testing.assert_allclose(approach_brake(cmd, np.zeros(2), np.array([-2.0, 0.0]), np.array([-1.0, 0.0]),
                                              2.0, 0.5), cmd, atol=1e-12)
