"""Issue #15, problem 1: a flight that ends because the separation shield held two drones still (a deadlock)
says so, names the drones and prints the eval command that shows it, instead of "raise --max-steps". Flown
in-process on a surrogate-copter fleet with a policy that steers uav_0 and uav_1 straight at each other."""

from __future__ import annotations

import numpy as np
import pytest

from swarmctl.fly.runtime import FlyOptions, LoadedPolicy, fly
from swarmctl.mission import load_mission
from swarmctl.safety.deadlock import DEADLOCK_S
from swarmctl.telemetry.flightlog import FlightLog, read_flightlog
from swarmctl.vehicles.swarm import endpoints, open_swarm


def _head_on(pos, vel):  # noqa: ARG001
    """uav_0 (starts at (0, 0)) flies south and uav_1 (at (0, -3)) north, at full speed, forever."""
    a = np.zeros((3, 2))
    a[0] = (0.0, -1.0)
    a[1] = (0.0, 1.0)
    return a


@pytest.mark.parametrize(("label", "classical"), [("greedy", False), ("head-on", True)])
async def test_a_deadlocked_flight_says_deadlock_and_prints_the_eval_command(fleet, mission_path, tmp_path, label,
                                                                             classical):
    """The hint's last advice comes from the policy, not its label: a trained (non-classical) policy is told to
    compare with greedy or train on, even if it is called greedy; a classical controller to move the starts."""
    m = load_mission(mission_path)
    steps = int(np.ceil(1.6 * DEADLOCK_S / m.control_period_s))  # long enough for a stall past DEADLOCK_S
    log_path = tmp_path / "deadlock.jsonl"
    check = "swarmctl eval fly-test.yaml --policy head_on.npz"
    async with open_swarm(m, endpoints(m, fleet.run_dir)) as swarm:
        result = await fly(swarm, LoadedPolicy(_head_on, label, classical=classical), FlyOptions(hold_s=0.0, max_steps=steps),
                           FlightLog(log_path), eval_command=check)
    assert result.outcome == "failed" and result.exit_code == 1 and result.landed
    err = result.error
    assert err is not None and err.hint is not None
    assert "a deadlock, not a slow policy" in str(err), str(err)
    assert "the separation shield held uav_0 and uav_1 for" in str(err), str(err)
    assert "raise --max-steps" not in err.hint and "will not help" in err.hint
    assert f"`{check}`" in err.hint
    move = "move the mission's starts or targets so that no pair has to pass head-on"
    if classical:
        assert move in err.hint and "--compare greedy" not in err.hint and "train" not in err.hint, err.hint
    else:
        assert f"`{check} --compare greedy`" in err.hint and "train the policy further" in err.hint, err.hint
        assert move not in err.hint
    summary = result.summary()
    assert summary["deadlock"] is not None and summary["deadlock"].startswith("the separation shield held uav_0 and uav_1")
    held_s = float(summary["deadlock"].split(" for ")[1].split(" s ")[0])
    assert DEADLOCK_S <= held_s <= steps * m.control_period_s
    rec = read_flightlog(log_path)
    assert any(e["kind"] == "deadlock" for e in rec.events)
    sep01 = np.linalg.norm(rec.pos_m[:, 0] - rec.pos_m[:, 1], axis=-1)
    # The shield held them apart all along: a freeze about min_separation_m, not a crash (on a loaded machine the
    # live loop lets them drift a few tens of micrometres inside it).
    assert sep01.min() >= 0.95 * m.safety.min_separation_m
