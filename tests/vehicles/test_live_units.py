"""Pure parts of the live world and the swarm: the sim-gap numbers and where endpoints come from."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from swarmctl.errors import MissionError
from swarmctl.mission import load_mission
from swarmctl.vehicles.live import sim_gap
from swarmctl.vehicles.swarm import endpoints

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


def test_endpoints_from_mission_urls_when_no_fleet(tmp_path):
    raw = yaml.safe_load((REPO / "missions" / "triangle.yaml").read_text())
    for i, d in enumerate(raw["drones"]):
        d["connect"] = f"udpin://0.0.0.0:{14541 + i}"
    p = tmp_path / "real.yaml"
    p.write_text(yaml.safe_dump(raw))
    eps = endpoints(load_mission(p), tmp_path / "no-fleet")
    assert [e.url for e in eps.drones] == ["udpin://0.0.0.0:14541", "udpin://0.0.0.0:14542", "udpin://0.0.0.0:14543"]
    assert eps.speedup == 1.0 and eps.source == "mission drones[i].connect"


def test_endpoints_without_fleet_or_urls_is_a_mission_error(tmp_path):
    with pytest.raises(MissionError, match=r"no running SITL fleet in .* and drones\[0\]\.connect is not set"):
        endpoints(load_mission(REPO / "missions" / "triangle.yaml"), tmp_path)
