"""benchmarks/orca_filter_probe.py's filter: ORCA with the actor's command as the preferred velocity (docs/results.md,
"The generalist's commands through ORCA")."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from swarmctl.sim.orca import OrcaParams, orca_actions, preferred_velocities

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))

from orca_filter_probe import orca_filter  # noqa: E402

PARAMS = OrcaParams(max_speed_m_s=2.0, action_scale_m_s=3.0, radius_m=0.75, time_step_s=0.3)


def test_orcas_own_preferred_velocity_gives_the_orca_baseline():
    rng = np.random.default_rng(0)
    pos = rng.uniform(-4, 4, (5, 6, 2))
    vel = rng.uniform(-1, 1, (5, 6, 2))
    targets = -pos[0]
    raw = preferred_velocities(pos, targets, PARAMS) / PARAMS.action_scale_m_s
    np.testing.assert_allclose(orca_filter(raw, pos, vel, PARAMS), orca_actions(pos, vel, targets, PARAMS),
                               atol=1e-12)


def test_drones_far_apart_keep_their_command_under_the_speed_disc():
    pos = np.array([[[0.0, 0.0], [20.0, 0.0], [0.0, 20.0]]])
    vel = np.zeros_like(pos)
    raw = np.array([[[0.3, -0.2], [1.0, 1.0], [-0.5, 0.0]]])
    out = orca_filter(raw, pos, vel, PARAMS)
    np.testing.assert_allclose(out[0, [0, 2]], raw[0, [0, 2]], atol=1e-12)  # inside the 2 m/s disc: unchanged
    np.testing.assert_allclose(np.linalg.norm(out[0, 1]) * PARAMS.action_scale_m_s, 2.0, atol=1e-9)  # cut to it


def test_a_head_on_pair_is_turned_off_the_collision_course():
    pos = np.array([[[-2.0, 0.0], [2.0, 0.0]]])
    vel = np.array([[[1.5, 0.0], [-1.5, 0.0]]])
    raw = np.array([[[2.0 / 3, 0.0], [-2.0 / 3, 0.0]]])  # straight at each other at 2 m/s
    out = orca_filter(raw, pos, vel, PARAMS) * PARAMS.action_scale_m_s
    assert abs(out[0, 0, 1]) > 0.1 and abs(out[0, 1, 1]) > 0.1  # both sidestep
    closing = out[0, 0, 0] - out[0, 1, 0]
    assert closing < 4.0 - 0.5
