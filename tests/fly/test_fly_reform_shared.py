"""``safety.on_drone_lost: reform`` with a shared deep-sets policy (``DeepSetsPolicy``, any drone count): ``fly``
accepts it, and after a surrogate copter is SIGKILLed mid-flight the other two re-form with that policy. The
swarm starts on a line and flies north, so the drones left never have to pass the lost one's fall zone."""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest
import yaml
from swarmctl_testing.shared_policy import straight_to_target_npz

from swarmctl.mission import load_mission
from swarmctl.telemetry.flightlog import read_flightlog

from .conftest import REPO, write_mission
from .test_fly_e2e import ENV, communicate, fly_argv, last_json, wait_for_log


@pytest.fixture
def mission_path(tmp_path: Path) -> Path:
    """Three drones on a line 3 m apart flying 5 m north, in the shared actor's layout, re-forming on a loss."""
    path = write_mission(tmp_path, "reform-shared", on_drone_lost="reform", fall_zone_m=1.5)
    raw = yaml.safe_load(path.read_text())
    raw["drones"] = [{"start_m": [x, 0.0]} for x in (-3.0, 0.0, 3.0)]
    raw["formation"] = {"targets_m": [[x, 5.0] for x in (-3.0, 0.0, 3.0)], "assignment": "fixed"}
    raw.update(observation="neighbours", observation_neighbours=2, observation_last_command=False)
    path.write_text(yaml.safe_dump(raw))
    load_mission(path)
    return path


def test_reform_flies_with_a_shared_deepsets_policy(fleet, mission_path, tmp_path):
    m = load_mission(mission_path)
    npz = straight_to_target_npz(m, tmp_path / "shared.npz")
    log = tmp_path / "flight.jsonl"
    proc = subprocess.Popen(fly_argv(mission_path, fleet.run_dir, log, "--policy", str(npz), "--hold-s", "2"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=ENV)
    try:
        wait_for_log(log, lambda o: o.get("type") == "step" and o.get("step", 0) >= 3, proc=proc)
        os.kill(fleet.state.instances[1].pid, signal.SIGKILL)
        out, err = communicate(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert "cannot fly the 2 left" not in err, err[-3000:]
    assert proc.returncode == 3, err[-3000:]  # 3: only because uav_1 cannot be confirmed down
    summary = last_json(out)
    assert summary["outcome"] == "formed" and summary["formation_reached"], summary
    assert summary["lost_drones"] == [1] and summary["landed_per_drone"] == [True, False, True]
    rec = read_flightlog(log)
    assert rec.header["policy"] == f"policy {npz}"
    reform = next(e for e in rec.events if e["kind"] == "reform")
    cx, cy, r = reform["fall_zone_m"]
    others = [0, 2]
    after = rec.t_s >= reform["t_s"]
    assert np.linalg.norm(rec.pos_m[after][:, others] - [cx, cy], axis=-1).min() >= r
    formed = next(e for e in rec.events if e["kind"] == "formed")
    assert formed["t_s"] > reform["t_s"]  # formed by the two left, with the shared policy
    change = next(e for e in rec.events if e["kind"] == "formation" and e["t_s"] >= reform["t_s"])
    targets = np.asarray(change["targets_m"])
    at = int(np.searchsorted(rec.t_s, formed["t_s"]))
    assert np.linalg.norm(rec.pos_m[at - 1][others] - targets[others], axis=-1).max() < m.final_threshold_m
