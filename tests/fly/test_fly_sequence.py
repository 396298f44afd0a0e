"""A formation sequence (missions/sequence3.yaml: triangle -> line -> V) flown end to end by ``swarmctl fly`` on a
surrogate-copter fleet (real processes, MAVLink on 127.0.0.1), with the flight log, ``swarmctl plot`` and the
MQTT-facing swarm status checked; and the onboard agent's refusal of a sequence."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from swarmctl.mission import load_mission
from swarmctl.mission.formations import shape_slots
from swarmctl.telemetry.flightlog import read_flightlog

REPO = Path(__file__).resolve().parents[2]


def sequence_mission(tmp_path: Path) -> Path:
    """missions/sequence3.yaml with the flight tests' safety timeouts (tests/fly/conftest.py's)."""
    raw = yaml.safe_load((REPO / "missions" / "sequence3.yaml").read_text())
    raw["name"] = "fly-sequence"
    raw["safety"] = {"telemetry_timeout_s": 4.0, "hold_grace_s": 3.0}
    path = tmp_path / "fly-sequence.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


@pytest.fixture
def mission_path(tmp_path: Path) -> Path:  # the fleet fixture (tests/fly/conftest.py) starts one for this mission
    return sequence_mission(tmp_path)


def test_fly_flies_the_whole_sequence_and_logs_every_change(fleet, mission_path, tmp_path):
    m = load_mission(mission_path)
    log = tmp_path / "flight.jsonl"
    proc = subprocess.run(
        [sys.executable, "-m", "swarmctl", "fly", str(mission_path), "--run-dir", str(fleet.run_dir), "--yes",
         "--log", str(log), "--policy", "greedy", "--hold-s", "2", "--max-steps", "300"],
        capture_output=True, text=True, timeout=180, cwd=REPO)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    rec = read_flightlog(log)
    assert rec.summary is not None and rec.summary["outcome"] == "formed" and rec.summary["landed"]
    assert rec.header["formations"] == 3
    # every formation flown in order, each change logged with its time and the targets it gave
    changes = [e for e in rec.events if e["kind"] == "formation"]
    assert [e["formation"] for e in changes] == [1, 2]
    assert [e["formation"] for e in rec.events if e["kind"] == "formation reached"] == [0, 1]
    assert np.all(np.diff(rec.formation) >= 0) and set(rec.formation.tolist()) == {0, 1, 2}
    for e, k in zip(changes, (1, 2), strict=True):
        # each change's targets are that shape's slots, assigned to the drones (a permutation)
        got = np.asarray(e["targets_m"])
        want = shape_slots(m.phases[k], m.n_drones)
        np.testing.assert_allclose(got[np.lexsort(got.T)], want[np.lexsort(want.T)], atol=1e-9)
        # the first step of the new formation comes after the change, the last of the old one before it
        first = int(np.argmax(rec.formation == k))
        assert rec.t_s[first - 1] <= e["t_s"] <= rec.t_s[first] + 1e-6
    # the last formation was reached: every drone inside the threshold of the last targets when the hold began
    formed = next(e for e in rec.events if e["kind"] == "formed")
    assert formed["formation"] == 2
    at = int(np.searchsorted(rec.t_s, formed["t_s"]))
    last = np.asarray(changes[-1]["targets_m"])
    assert np.linalg.norm(rec.pos_m[at - 1] - last, axis=-1).max() < m.final_threshold_m
    # the shield and the monitor flew the whole sequence: no pair ever below the minimum separation
    assert np.nanmin(rec.min_separation_m) >= m.safety.min_separation_m
    # swarmctl plot draws the phases
    png = tmp_path / "flight.png"
    plot = subprocess.run([sys.executable, "-m", "swarmctl", "plot", str(log), "--out", str(png)],
                          capture_output=True, text=True, timeout=120, cwd=REPO)
    assert plot.returncode == 0, plot.stderr[-2000:]
    assert png.stat().st_size > 10_000


def test_the_onboard_agent_refuses_a_sequence_before_connecting(tmp_path):
    path = sequence_mission(tmp_path)
    proc = subprocess.run(
        [sys.executable, "-m", "swarmctl", "agent", str(path), "--drone-id", "0", "--connect", "udpin://127.0.0.1:9"],
        capture_output=True, text=True, timeout=60, cwd=REPO)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "lists 3 formations" in proc.stderr and "fly the sequence from the ground" in proc.stderr
    assert "Traceback" not in proc.stderr


def _reform_mission(tmp_path: Path) -> Path:
    raw = yaml.safe_load((REPO / "missions" / "triangle.yaml").read_text())
    raw["observation_last_command"] = False  # the layout of tests/fly/data/triangle_policy.npz
    raw["safety"] = {"on_drone_lost": "reform"}
    path = tmp_path / "reform.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def test_fly_refuses_reform_with_a_fixed_size_policy_before_connecting(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "swarmctl", "fly", str(_reform_mission(tmp_path)), "--yes", "--run-dir",
         str(tmp_path / "nowhere"), "--policy", str(Path(__file__).parent / "data" / "triangle_policy.npz")],
        capture_output=True, text=True, timeout=60, cwd=REPO)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "is built for exactly 3 drones and cannot fly the 2 left" in proc.stderr
    assert "greedy, orca, or a shared one" in proc.stderr and "Traceback" not in proc.stderr
    assert "swarm:" not in proc.stdout  # it never looked for the swarm


def test_the_onboard_agent_refuses_reform(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "swarmctl", "agent", str(_reform_mission(tmp_path)), "--drone-id", "0", "--connect",
         "udpin://127.0.0.1:9"], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert proc.returncode == 2 and "the onboard agent cannot re-form" in proc.stderr, proc.stderr


class _StatusSink:
    """A telemetry sink that keeps every swarm status (``swarmctl.telemetry.sink.TelemetrySink``)."""

    def __init__(self) -> None:
        self.swarm: list[dict] = []

    def drone_state(self, drone_id: int, state: dict) -> None:
        return None

    def swarm_status(self, status: dict) -> None:
        self.swarm.append(dict(status))

    def training_progress(self, progress: dict) -> None:
        return None

    def close(self) -> None:
        return None


@pytest.mark.slow  # ~25 s: a whole sequence flight in-process
async def test_the_swarm_status_carries_the_formation_index(fleet, mission_path, tmp_path):
    from swarmctl.fly.runtime import FlyOptions, fly
    from swarmctl.pipeline.policy import resolve_policy
    from swarmctl.telemetry.flightlog import FlightLog
    from swarmctl.vehicles.swarm import endpoints, open_swarm

    m = load_mission(mission_path)
    sink = _StatusSink()
    async with open_swarm(m, endpoints(m, fleet.run_dir)) as swarm:
        result = await fly(swarm, resolve_policy("greedy", m).for_flight(), FlyOptions(hold_s=1.0, max_steps=300),
                           FlightLog(tmp_path / "flight.jsonl"), sink=sink)
    assert result.outcome == "formed", result.summary()
    seen = [s["formation"] for s in sink.swarm]
    assert all(isinstance(k, int) for k in seen) and seen == sorted(seen) and {0, 1, 2} <= set(seen)


@pytest.mark.slow  # ~30 s: a whole sequence episode on the live fleet, then on the surrogate
def test_eval_backend_sitl_flies_the_sequence_and_scores_its_last_formation(fleet, mission_path, tmp_path):
    import json

    from typer.testing import CliRunner

    from swarmctl.cli.app import app

    out_json = tmp_path / "eval.json"
    res = CliRunner().invoke(app, ["eval", str(mission_path), "--policy", "greedy", "--backend", "sitl", "--run-dir",
                                   str(fleet.run_dir), "--episodes", "1", "--starts", "fixed", "--json", str(out_json)])
    assert res.exit_code == 0, res.output
    data = json.loads(out_json.read_text())
    assert data["success_rate"] == 1.0 and data["landed"] == [True, True, True]
    g = data["sim_gap"]
    assert g["success_rate_surrogate"] == 1.0 and g["success_rate_live"] == 1.0
    # success is the last formation's: it takes both changes and holds (3 s each) to get there
    assert data["time_to_formation_s"] > 6.0
