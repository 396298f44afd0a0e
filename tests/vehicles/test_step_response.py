"""Step-test plans, the step log, and ``run_step_test`` against a fake swarm that moves with step_dynamics."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from swarmctl.errors import FlightAborted, MissionError
from swarmctl.mission import load_mission
from swarmctl.safety.rules import SwarmSnapshot
from swarmctl.sim.dynamics import DynamicsParams, make_stepper
from swarmctl.sim.identify import StepRecord, fit_dynamics, params_vector
from swarmctl.vehicles.link import VehicleClock
from swarmctl.vehicles.step_response import (
    StepPlan,
    clock_map,
    default_plan,
    delay_percentiles_s,
    plan_for_mission,
    read_step_log,
    run_step_test,
    write_step_log,
)

TRIANGLE = Path(__file__).resolve().parents[2] / "missions" / "triangle.yaml"


class _Link:
    def __init__(self, i: int) -> None:
        self.url = f"fake://uav_{i}"


class FakeSwarm:
    """The part of ``vehicles.swarm.Swarm`` a step test uses, over a step_dynamics world in vehicle time.

    Telemetry is sampled at 10 Hz of vehicle time (stamped at the sample instant); ``lose_link_at_s`` makes
    uav_1 disconnect that long after the steps start."""

    def __init__(self, mission, true: DynamicsParams, speedup: float, lose_link_at_s: float | None = None) -> None:
        self.mission = mission
        self.clock = VehicleClock(speedup)
        self.num_drones = mission.n_drones
        self.links = [_Link(i) for i in range(self.num_drones)]
        self.h_s = true.control_period_s / true.substeps
        self._stepper = make_stepper(DynamicsParams(true.max_speed_m_s, true.max_accel_m_s2, true.time_constant_s,
                                                    1, self.h_s, true.model, true.delay_s), (self.num_drones,))
        self.pos = np.zeros((self.num_drones, 2))
        self.vel = np.zeros((self.num_drones, 2))
        self.cmd = np.zeros((self.num_drones, 2))
        self.t_s = self.clock.now_s()
        self.sample = (self.t_s, self.pos.copy(), self.vel.copy())
        self.next_sample_s = self.t_s
        self.events: list[str] = []
        self.lose_link_at_s = lose_link_at_s
        self.first_cmd_s: float | None = None

    def _advance(self) -> None:
        now = self.clock.now_s()
        while self.t_s + self.h_s <= now:
            self._stepper.step(self.pos, self.vel, self.cmd)
            self.t_s += self.h_s
            if self.t_s >= self.next_sample_s:
                self.sample = (self.t_s, self.pos.copy(), self.vel.copy())
                self.next_sample_s += 0.1

    def state(self):
        self._advance()
        t, pos, vel = self.sample
        connected = np.ones(self.num_drones, dtype=bool)
        if self.lose_link_at_s is not None and self.first_cmd_s is not None:
            if self.clock.now_s() - self.first_cmd_s > self.lose_link_at_s:
                connected[1] = False
        return SwarmSnapshot(pos.copy(), vel.copy(), np.full(self.num_drones, t), connected), np.full(3, 5.0)

    async def send_velocities(self, cmd_m_s: np.ndarray) -> None:
        self._advance()
        if self.first_cmd_s is None:
            self.first_cmd_s = self.clock.now_s()
        self.cmd = np.array(cmd_m_s, dtype=np.float64)

    async def takeoff(self) -> None:
        self.events.append("takeoff")

    async def fly_to(self, starts_m: np.ndarray) -> None:
        self._advance()
        self.pos[:] = starts_m
        self.vel[:] = 0.0
        self.sample = (self.t_s, self.pos.copy(), self.vel.copy())
        self.events.append("fly_to")

    async def hold_all(self) -> None:
        self.cmd[:] = 0.0
        self.events.append("hold")

    async def land_all(self) -> list[str]:
        self.events.append("land")
        return []

    async def wait_landed(self, timeout_s: float) -> np.ndarray:
        self.events.append("landed")
        return np.ones(self.num_drones, dtype=bool)


def test_default_plan_returns_to_the_start_and_reaches_speed_times_step() -> None:
    plan = default_plan(2.5, 2.0, 0.3)
    d = plan.displacement_m()
    assert len(plan.steps_m_s) == 12 and plan.periods_per_step == 7
    assert np.abs(np.diff(plan.steps_m_s, axis=0)).max() == 5.0  # the reversals
    np.testing.assert_allclose(d[-1], 0.0, atol=1e-12)
    assert np.abs(d).max() == pytest.approx(2.5 * 7 * 0.3)
    assert np.abs(plan.steps_m_s).max() == 2.5 and set(np.abs(plan.steps_m_s).ravel()) == {0.0, 1.25, 2.5}


def test_plan_signs_keep_the_triangle_inside_its_geofence() -> None:
    m = load_mission(TRIANGLE)  # starts (0,0), (0,-3), (0,3); fence +-10 m
    plan = plan_for_mission(m, 2.5, 2.0)
    g = m.geofence
    for path in m.starts_m[:, None, :] + plan.displacement_m()[None]:
        assert (path[:, 0] > g.x_min_m + 1).all() and (path[:, 0] < g.x_max_m - 1).all()
        assert (path[:, 1] > g.y_min_m + 1).all() and (path[:, 1] < g.y_max_m - 1).all()


def test_a_plan_that_cannot_fit_the_geofence_is_refused_before_flying() -> None:
    m = load_mission(TRIANGLE)
    with pytest.raises(MissionError, match=r"reaches 18\.0 m east of the starts \(5 m/s for 3\.6 s\), but uav_0 has only 9\.0 m"):
        plan_for_mission(m, 5.0, 3.5)
    with pytest.raises(MissionError, match="--step-s must be at least one control period"):
        plan_for_mission(m, 1.0, 0.1)
    with pytest.raises(MissionError, match="--speed-m-s must be > 0"):
        plan_for_mission(m, 0.0, 2.0)


def test_step_log_round_trip(tmp_path: Path) -> None:
    records = [
        StepRecord(i, np.array([0.0, 0.3]), np.array([[0.0, 0.0], [1.0, -0.5]]), np.array([0.05, 0.15, 0.25]) + i,
                   np.array([[0.0, 0.0], [0.1, 0.2], [0.3, -0.1]]))
        for i in range(2)
    ]
    plan = default_plan(1.0, 1.0, 0.3)
    raw = [np.array([[10.0, 0.05, 0.0, 0.0, 0.0]]), np.zeros((0, 5))]
    path = write_step_log(tmp_path / "steps.jsonl", records, plan, {"mission": "x", "timing": "vehicle"}, raw)
    assert '"kind": "raw"' in path.read_text()  # kept for diagnosis, skipped on reading
    header, again = read_step_log(path)
    assert header["mission"] == "x" and header["num_drones"] == 2 and header["timing"] == "vehicle"
    for r, a in zip(records, again, strict=True):
        assert a.drone_id == r.drone_id
        for name in ("cmd_t_s", "cmd_m_s", "t_s", "vel_m_s"):
            np.testing.assert_array_equal(getattr(a, name), getattr(r, name))


@given(
    rate=st.floats(0.5, 1.5),
    offset=st.floats(-1e4, 1e4),
    delays=st.lists(st.floats(0.0, 0.05), min_size=40, max_size=200),
    stall=st.floats(0.0, 20.0),
)
def test_the_clock_map_follows_the_least_delayed_samples(rate, offset, delays, stall) -> None:
    # A client that fell far behind in the middle third (a backlog of ``stall`` seconds) must not tilt the map.
    boot = np.linspace(0.0, 100.0, len(delays))
    d = np.asarray(delays)
    d[len(d) // 3: 2 * len(d) // 3] += stall
    d[0] = 0.0  # at least one sample came straight through
    arrival = rate * boot + offset + d
    got_rate, got_offset = clock_map(arrival, boot)
    assert got_rate == pytest.approx(rate, abs=2e-3)
    assert np.all(arrival - (got_rate * boot + got_offset) >= -1e-9)  # every delay >= 0
    # the median sample is an unstalled one: its delay is its own (<= 0.05 s) plus the rate error over 100 s
    assert delay_percentiles_s(arrival, boot, got_rate, got_offset)[0] < 0.05 + 100 * 2e-3


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ('{"kind": "cmd"}\n', r"steps.jsonl:1: not a swarmctl step log"),
        ('{"kind": "header", "format": "swarmctl-step-test/1", "num_drones": 1}\n{"kind": "vel", "drone_id": 3}\n',
         r"steps.jsonl:2: drone_id 3 outside 0..0"),
        ('{"kind": "header", "format": "swarmctl-step-test/1", "num_drones": 1}\nnot json\n',
         r"steps.jsonl:2: malformed step-log line \(JSONDecodeError"),
        ('{"kind": "header", "format": "swarmctl-step-test/1", "num_drones": 1}\n', r"unusable step log: uav_0"),
        ("", r"empty step log"),
    ],
)
def test_bad_step_logs_are_named(tmp_path: Path, text: str, match: str) -> None:
    p = tmp_path / "steps.jsonl"
    p.write_text(text)
    with pytest.raises(MissionError, match=match):
        read_step_log(p)
    with pytest.raises(MissionError, match="cannot read step log"):
        read_step_log(tmp_path / "missing.jsonl")


async def test_a_step_test_on_a_fake_swarm_fits_back_its_dynamics(tmp_path: Path) -> None:
    m = load_mission(TRIANGLE)
    true = DynamicsParams(2.2, 4.0, 0.45, m.dynamics.substeps, m.control_period_s, m.dynamics.model, 0.0)
    swarm = FakeSwarm(m, true, speedup=25.0)
    plan = StepPlan(default_plan(2.75, 2.0, m.control_period_s).steps_m_s, 2.0, m.control_period_s, settle_s=1.0)
    result = await run_step_test(swarm, plan, log_path=tmp_path / "steps.jsonl")
    assert result.timing == "arrival" and result.notes == ()
    records = result.records
    assert swarm.events == ["takeoff", "fly_to", "hold", "land", "landed"]
    assert len(records) == 3
    assert all(len(r.t_s) > 0.8 * plan.duration_s / 0.1 for r in records)  # ~10 Hz samples were recorded
    fit = fit_dynamics(records, DynamicsParams.from_mission(m))
    got, want = params_vector(fit.fitted), params_vector(true)
    # Wall-clock scheduling jitter at 25x smears the command times a little; the constants still come back.
    assert np.all(np.abs(got / want - 1) < 0.1), (got, want)
    assert fit.overall_after_m_s < 0.5 * fit.overall_before_m_s
    _, again = read_step_log(tmp_path / "steps.jsonl")
    np.testing.assert_array_equal(again[2].vel_m_s, records[2].vel_m_s)


async def test_a_lost_link_mid_test_aborts_and_still_lands_everyone(tmp_path: Path) -> None:
    m = load_mission(TRIANGLE)
    swarm = FakeSwarm(m, DynamicsParams.from_mission(m), speedup=25.0, lose_link_at_s=3.0)
    plan = StepPlan(default_plan(2.0, 2.0, m.control_period_s).steps_m_s, 2.0, m.control_period_s, settle_s=1.0)
    with pytest.raises(FlightAborted, match=r"uav_1: link lost .* during the step test; landing all"):
        await run_step_test(swarm, plan, log_path=tmp_path / "steps.jsonl")
    assert swarm.events[-3:] == ["hold", "land", "landed"]
    assert (tmp_path / "steps.jsonl").exists()  # what was recorded before the abort is kept


async def test_cancellation_mid_test_still_lands_everyone() -> None:
    m = load_mission(TRIANGLE)
    swarm = FakeSwarm(m, DynamicsParams.from_mission(m), speedup=25.0)
    plan = StepPlan(default_plan(2.0, 2.0, m.control_period_s).steps_m_s, 2.0, m.control_period_s)
    task = asyncio.create_task(run_step_test(swarm, plan))
    await asyncio.sleep(swarm.clock.wall_s(5.0))
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert swarm.events[-3:] == ["hold", "land", "landed"]
    assert math.isfinite(swarm.t_s)


async def test_status_ports_in_use_fall_back_to_arrival_stamps_with_a_note() -> None:
    import socket

    m = load_mission(TRIANGLE)
    swarm = FakeSwarm(m, DynamicsParams.from_mission(m), speedup=25.0)
    plan = StepPlan(default_plan(2.0, 1.0, m.control_period_s).steps_m_s[:3], 1.0, m.control_period_s, settle_s=0.6)
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blocker.bind(("127.0.0.1", 0))  # e.g. a `swarmctl sitl-status` listening on uav_0's status port
    try:
        result = await run_step_test(swarm, plan, status_ports=[blocker.getsockname()[1], 1, 2])
    finally:
        blocker.close()
    assert result.timing == "arrival"
    assert len(result.notes) == 1 and result.notes[0].startswith("vehicle timing unavailable (uav_0: status port")
    assert result.notes[0].endswith("in use by another process); using arrival stamps")
    assert swarm.events[-3:] == ["hold", "land", "landed"] and len(result.records) == 3
