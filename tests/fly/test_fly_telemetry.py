"""What ``fly`` publishes for a monitor (issue #15, problem 5): the phase (takeoff, transit, control, hold, land,
landed) and the step counter in every swarm status, one flight id, and a last drone state per drone that says
what the vehicle says after landing (disarmed), not 'armed' from the moment it touched down.

The runtime flies greedy in-process on a surrogate fleet into a recording sink (a fake of the MQTT sink)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from swarmctl.fly.runtime import FlyOptions, LoadedPolicy, fly
from swarmctl.mission import load_mission
from swarmctl.sim.greedy import GreedyParams, greedy_actions
from swarmctl.telemetry.flightlog import FlightLog, read_flightlog
from swarmctl.vehicles.swarm import endpoints, open_swarm


class RecordingSink:
    """A ``TelemetrySink`` that keeps every call, in order."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, Any]] = []

    def drone_state(self, drone_id: int, state: dict[str, Any]) -> None:
        self.calls.append(("drone", (drone_id, dict(state))))

    def swarm_status(self, status: dict[str, Any]) -> None:
        self.calls.append(("swarm", dict(status)))

    def training_progress(self, progress: dict[str, Any]) -> None:
        self.calls.append(("training", dict(progress)))

    def close(self) -> None:
        return None


@pytest.mark.slow  # ~11 s: a whole surrogate flight; tests/telemetry/test_monitor_view.py covers the monitor side by default
async def test_fly_publishes_phase_step_flight_id_and_the_disarmed_state_after_landing(fleet, mission_path, tmp_path):
    m = load_mission(mission_path)
    gp = GreedyParams.from_mission(m)
    targets = np.asarray(m.targets_m)

    def greedy(pos, vel):
        return greedy_actions(pos[None], vel[None], targets[None], gp)[0] / m.dynamics.max_speed_m_s

    sink = RecordingSink()
    log_path = tmp_path / "flight.jsonl"
    async with open_swarm(m, endpoints(m, fleet.run_dir)) as swarm:
        result = await fly(swarm, LoadedPolicy(greedy, "greedy"), FlyOptions(hold_s=2.0, max_steps=200),
                           FlightLog(log_path), sink=sink)
    assert result.outcome == "formed" and result.landed, result.summary()

    swarms = [body for kind, body in sink.calls if kind == "swarm"]
    phases = [s["phase"] for s in swarms]
    order = [p for i, p in enumerate(phases) if i == 0 or phases[i - 1] != p]  # runs collapsed
    assert order[0] == "takeoff" and order[-1] == "landed", order
    for p in ("transit", "control", "hold", "land"):
        assert p in order, order
    assert [p for p in ("takeoff", "transit", "control", "hold", "land", "landed") if p in order] == order, order
    # one flight id, the one in the flight log's header
    ids = {s["flight_id"] for s in swarms}
    assert ids == {read_flightlog(log_path).header["flight_id"]}
    # the step counter: absent before the policy, then counting up, never back
    steps = [s["step"] for s in swarms]
    assert all(s is None for s, p in zip(steps, phases, strict=True) if p in ("takeoff", "transit"))
    counted = [s for s in steps if s is not None]
    assert counted and counted == sorted(counted) and counted[-1] == result.steps
    # no verdict outside the control loop: a monitor never shows a verdict the safety monitor did not give
    assert all(s["verdict"] is None for s in swarms if s["phase"] in ("takeoff", "transit", "land", "landed"))

    # The last state of every drone came after the swarm was down, and says it is disarmed.
    last: dict[int, dict[str, Any]] = {}
    for kind, body in sink.calls:
        if kind == "drone":
            last[body[0]] = body[1]
    assert sorted(last) == list(range(m.n_drones))
    assert all(s["armed"] is False for s in last.values()), {i: s["armed"] for i, s in last.items()}
