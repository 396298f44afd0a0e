"""The evaluation core: the sim-gap numbers, and one rollout loop and one metric code on every world."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from swarmctl.mission import load_mission
from swarmctl.pipeline.evaluate import sim_gap

REPO = Path(__file__).resolve().parents[2]


def test_sim_gap_rms_success_and_time_to_formation():
    m = load_mission(REPO / "missions" / "triangle.yaml")
    t = 11
    starts = np.asarray(m.starts_m)
    targets = np.asarray(m.targets_m)
    frac = np.linspace(0.0, 1.0, t)[:, None, None]
    sur = (starts + frac * (targets - starts))[None]  # straight to the targets: formed at the last step
    live = sur.copy()
    live[0, :, 1, 0] += 0.5  # uav_1 flies 0.5 m east of the surrogate path all along
    g = sim_gap(m, sur, live)
    np.testing.assert_allclose(g.traj_rms_m, [[0.0, 0.5, 0.0]])
    assert g.success_surrogate.tolist() == [True] and g.success_live.tolist() == [True]
    first = int(np.argmax((np.linalg.norm(sur[0] - targets, axis=-1) < m.final_threshold_m).all(axis=-1)))
    assert g.ttf_surrogate_s[0] == pytest.approx(first * m.control_period_s)
    s = g.summary()
    assert s["traj_rms_diff_m_per_drone"] == pytest.approx([0.0, 0.5, 0.0])
    assert s["success_rate_live"] == 1.0
