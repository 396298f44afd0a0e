"""``safety.avoidance: orca`` in flight: on a surrogate-copter fleet uav_0 and uav_1 swap places head-on under a policy
that flies every drone straight at its target and knows nothing of the others, with the deadlock breaker off.
Without avoidance that is a deadlock (tests/fly/test_fly_breaker.py, the same flight); with it the monitor's ORCA
stage turns both aside before the separation shield has to hold them, and the formation is reached (exit 0), never
closer than the shield allows. Flown in-process through ``fly``, the same monitor
(``swarmctl.safety.rules.evaluate``) as always."""

from __future__ import annotations

import numpy as np
import pytest

from swarmctl.mission import load_mission
from swarmctl.telemetry.flightlog import read_flightlog

from .test_fly_breaker import fly_swap, swap_mission


@pytest.mark.slow
async def test_a_head_on_swap_forms_with_orca_avoidance_and_no_breaker(tmp_path):
    path = swap_mission(tmp_path, "off", avoidance="orca")
    m = load_mission(path)
    assert (m.safety.avoidance, m.safety.deadlock_breaker) == ("orca", "off")
    result, log_path = await fly_swap(path, tmp_path)
    s = result.summary()
    assert result.outcome == "formed" and result.exit_code == 0, (s, result.error)
    assert result.formation_reached and s["deadlock"] is None
    assert result.landed
    rec = read_flightlog(log_path)
    sep01 = np.linalg.norm(rec.pos_m[:, 0] - rec.pos_m[:, 1], axis=-1)
    assert sep01.min() >= 0.95 * m.safety.min_separation_m, sep01.min()
    # They went round each other: uav_0 left the y axis on the way.
    assert np.abs(rec.pos_m[:, 0, 0]).max() > 0.3
