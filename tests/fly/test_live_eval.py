"""The live World on a surrogate fleet: FormationEnv over it (the same observation/reward code as on the
surrogate), and ``swarmctl eval --backend sitl`` with its sim-gap report."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from swarmctl.cli.app import app
from swarmctl.envs.formation import FormationEnv
from swarmctl.mission import load_mission
from swarmctl.vehicles.live import LiveWorld
from swarmctl.vehicles.swarm import endpoints


@pytest.mark.slow  # ~10 s; the eval test below runs the same LiveWorld in the default run
def test_formation_env_runs_on_the_live_world(fleet, mission_path):
    m = load_mission(mission_path)
    world = LiveWorld(m, endpoints(m, fleet.run_dir))
    try:
        env = FormationEnv(m, world=world, starts="fixed")
        obs, info = env.reset()
        assert obs.shape == (1, 3, env.obs_dim)
        np.testing.assert_allclose(info["pos_m"][0], m.starts_m, atol=0.4)
        east = np.zeros((1, 3, 2))
        east[..., 0] = 0.5  # 1 m/s east for 4 control periods
        t0 = world.clock.now_s()
        for _ in range(4):
            obs, rew, term, trunc, info = env.step(east)
        elapsed_s = world.clock.now_s() - t0
        assert rew.shape == (1, 3) and not term[0] and not trunc[0]
        moved = info["pos_m"][0, :, 0] - m.starts_m[:, 0]
        assert np.all(moved > 0.5), moved  # they really flew east
        assert 4 * m.control_period_s - 1e-6 <= elapsed_s < 4 * m.control_period_s + 2.0  # vehicle time
    finally:
        landed = world.close()
    assert landed == [True, True, True]
    assert world.close() == []  # idempotent


def test_eval_backend_sitl_prints_table_and_sim_gap(fleet, tmp_path):
    raw = yaml.safe_load(open(fleet.mission_path))
    raw["training"] = {"max_steps_per_episode": 30}
    mp = tmp_path / "short.yaml"
    mp.write_text(yaml.safe_dump(raw))
    out_json = tmp_path / "eval.json"
    res = CliRunner().invoke(app, ["eval", str(mp), "--policy", "greedy", "--backend", "sitl", "--run-dir",
                                   str(fleet.run_dir), "--episodes", "1", "--starts", "fixed", "--json", str(out_json)])
    assert res.exit_code == 0, res.output
    assert "evaluation on the live swarm" in res.output
    assert "sim gap" in res.output and "uav_2 RMS" in res.output
    data = json.loads(out_json.read_text())
    assert data["episodes"] == 1 and data["landed"] == [True, True, True]
    g = data["sim_gap"]
    assert g["success_rate_surrogate"] == 1.0 and g["success_rate_live"] == 1.0
    # The surrogate copter runs the surrogate's own dynamics, so the gap comes from the live loop: telemetry
    # age, command latency and late steps (seen: 0.9 m mean at speedup 8 on a loaded machine). Not zero.
    assert 0.0 < g["traj_rms_diff_m_mean"] < 3.0
