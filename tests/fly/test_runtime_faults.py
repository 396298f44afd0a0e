"""The runtime in-process against a surrogate fleet, with policies of the test's own: one that steers two
drones at each other (the separation shield must stop them), one that hangs the event loop (the watchdog
thread must zero the setpoints and land), ones that raise or return NaN mid-flight and a step that raises (the
drones must land, the summary print, the exit code be 4, no traceback reach the terminal), and operator land
commands before and after the formation (docs/safety.md)."""

from __future__ import annotations

import asyncio
import json
import time

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from swarmctl.cli.boundary import reports_user_errors
from swarmctl.cli.fly_cmd import report_flight
from swarmctl.errors import FlightAborted
from swarmctl.fly.runtime import FlyOptions, LoadedPolicy, fly
from swarmctl.mission import load_mission
from swarmctl.telemetry.flightlog import FlightLog, read_flightlog
from swarmctl.telemetry.sink import NullSink
from swarmctl.vehicles.swarm import endpoints, open_swarm


async def test_shield_stops_drones_steered_at_each_other(fleet, mission_path, tmp_path):
    m = load_mission(mission_path)
    # uav_0 starts at (0, 0) and uav_1 at (0, -3): push them straight at each other at full speed.
    def collide(pos, vel):  # noqa: ARG001
        a = np.zeros((3, 2))
        a[0] = (0.0, -1.0)
        a[1] = (0.0, 1.0)
        return a

    log_path = tmp_path / "collide.jsonl"
    async with open_swarm(m, endpoints(m, fleet.run_dir)) as swarm:
        result = await fly(swarm, LoadedPolicy(collide, "collide"), FlyOptions(hold_s=0.0, max_steps=25),
                           FlightLog(log_path))
    rec = read_flightlog(log_path)
    sep01 = np.linalg.norm(rec.pos_m[:, 0] - rec.pos_m[:, 1], axis=-1)
    assert sep01[0] > 2.5  # they started apart
    assert sep01.min() >= m.safety.min_separation_m, sep01.min()
    assert sep01.min() < 2.0  # they did close in: stopped by the shield, not by never moving
    assert result.shield_interventions > 0
    steps = [ln for ln in log_path.read_text().splitlines() if '"type": "step"' in ln]
    assert any('"monitor": "separation"' in ln and '"drones": [0, 1]' in ln for ln in steps)
    assert result.outcome == "failed" and not result.formation_reached  # the policy never formed anything
    assert result.landed
    # 25 periods (7.5 s) are too short a stop to be a deadlock (swarmctl.safety.deadlock.DEADLOCK_S): the hint
    # stays the slow policy's.
    assert result.deadlock is None and result.error is not None and "raise --max-steps" in (result.error.hint or "")


async def test_watchdog_zeroes_setpoints_when_the_loop_hangs(fleet, mission_path, tmp_path):
    m = load_mission(mission_path)
    calls = {"n": 0}

    def hang_on_step_5(pos, vel):  # noqa: ARG001
        calls["n"] += 1
        if calls["n"] == 5:
            time.sleep(3.0)  # blocks the event loop itself: only the watchdog thread can act
        a = np.zeros((3, 2))
        a[:, 0] = 0.5  # everyone east at 1 m/s
        return a

    log_path = tmp_path / "hang.jsonl"
    async with open_swarm(m, endpoints(m, fleet.run_dir)) as swarm:
        result = await fly(swarm, LoadedPolicy(hang_on_step_5, "hang"), FlyOptions(hold_s=0.0, max_steps=40),
                           FlightLog(log_path))
        speedup = swarm.clock.speedup
    assert isinstance(result.error, FlightAborted) and result.exit_code == 4
    assert "watchdog" in str(result.error)
    rec = read_flightlog(log_path)
    trips = [e for e in rec.events if e["kind"] == "trip" and e["message"].startswith("watchdog")]
    assert trips and "setpoints zeroed" in trips[0]["message"]
    # Without the watchdog the drones would have flown 1 m/s for the whole hang (3 s wall = 3 * speedup s).
    before, after = rec.pos_m[3], rec.pos_m[-1]
    moved = np.abs(after[:, 0] - before[:, 0]).max()
    assert moved < 0.5 * 1.0 * 3.0 * speedup, moved
    assert result.landed


# ------------------------------------------------------------------ a failure in the control loop ends on the ground
def _cli_report(result):
    """What ``swarmctl fly`` does with a flown flight's result, behind the CLI's one error boundary."""
    app = typer.Typer()

    @app.command()
    @reports_user_errors
    def report() -> None:
        report_flight(result)

    return CliRunner().invoke(app, [])


def _east_until_fault(fault: str, at_call: int):
    calls = {"n": 0}

    def policy(pos, vel):  # noqa: ARG001
        calls["n"] += 1
        if calls["n"] == at_call:
            if fault == "raises":
                raise ValueError("matmul: Input operand 1 has a mismatch in its core dimension 0 (size 48 is "
                                 "different from 64)")
            if fault == "shape":
                return np.full(3, 0.5)  # one number per drone: would broadcast into nonsense commands
            out = np.full((3, 2), 0.5)
            out[1] = (np.nan, 0.5)  # one drone's action is enough
            return out
        a = np.zeros((3, 2))
        a[:, 0] = 0.5  # everyone east at 1 m/s
        return a

    return policy, calls


@pytest.mark.parametrize("fault", ["raises", "nan", pytest.param("shape", marks=pytest.mark.slow)])  # ~7 s each
async def test_policy_fault_mid_flight_lands_all_prints_summary_exit_4(fleet, mission_path, tmp_path, fault):
    m = load_mission(mission_path)
    policy, calls = _east_until_fault(fault, at_call=6)  # step 5
    log_path = tmp_path / "fault.jsonl"
    async with open_swarm(m, endpoints(m, fleet.run_dir)) as swarm:
        result = await fly(swarm, LoadedPolicy(policy, "faulty"), FlyOptions(hold_s=0.0, max_steps=40),
                           FlightLog(log_path))
    assert result.outcome == "fault" and result.exit_code == 4 and isinstance(result.error, FlightAborted)
    assert result.landed and result.landed_per_drone == [True, True, True]
    assert not result.formation_reached
    assert calls["n"] == 6  # the policy is never asked again after its fault
    want = {"raises": "raised ValueError at step 5", "nan": "proposed non-finite actions for uav_1 at step 5",
            "shape": "returned actions of shape (3,) at step 5, expected (3, 2)"}[fault]
    assert any(t.startswith("policy: ") and want in t for t in result.trips), result.trips
    rec = read_flightlog(log_path)
    assert len(rec.actions) == 6 and rec.actions[-1] == "LAND", rec.actions
    assert not rec.cmd_m_s[-1].any() and np.isfinite(rec.cmd_m_s).all()  # nothing of the fault was sent
    kinds = [e["kind"] for e in rec.events]
    assert kinds.index("starts") < kinds.index("trip") < kinds.index("land") < kinds.index("landed")
    if fault == "raises":  # the policy's traceback is kept, in the log
        assert any(e["kind"] == "error" and "ValueError" in e.get("traceback", "") for e in rec.events)
    assert rec.summary["outcome"] == "fault" and rec.summary["exit_code"] == 4
    # what the CLI prints: the JSON summary as the last stdout line, a plain error, exit 4, no traceback
    res = _cli_report(result)
    assert res.exit_code == 4
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["outcome"] == "fault" and summary["landed"] and summary["exit_code"] == 4
    assert "error: " in res.output and want in res.output
    assert "Traceback" not in res.output and "ExceptionGroup" not in res.output


class _SinkFailingAtStep(NullSink):
    """A telemetry sink with a bug: its ``swarm_status`` raises at the k-th control step (not the policy's fault,
    and not a ``SwarmctlError``)."""

    def __init__(self, k: int) -> None:
        self.k, self.n = k, 0

    def swarm_status(self, status):  # noqa: ARG002
        self.n += 1
        if self.n == self.k:
            raise KeyError("formation_error_m")


@pytest.mark.slow  # ~7 s; the policy faults above take the same landing path in the default run
async def test_unexpected_error_in_a_step_lands_all_and_reports_fault(fleet, mission_path, tmp_path):
    m = load_mission(mission_path)
    policy, _ = _east_until_fault("never", at_call=0)
    log_path = tmp_path / "bug.jsonl"
    async with open_swarm(m, endpoints(m, fleet.run_dir)) as swarm:
        result = await fly(swarm, LoadedPolicy(policy, "east"), FlyOptions(hold_s=0.0, max_steps=40),
                           FlightLog(log_path), sink=_SinkFailingAtStep(4))
    assert result.outcome == "fault" and result.exit_code == 4 and isinstance(result.error, FlightAborted)
    assert "control loop failed: KeyError" in str(result.error) and "traceback" in (result.error.hint or "")
    assert result.landed and result.landed_per_drone == [True, True, True]
    rec = read_flightlog(log_path)
    assert len(rec.actions) == 4
    errors = [e for e in rec.events if e["kind"] == "error"]
    assert errors and "KeyError" in errors[0]["traceback"]
    res = _cli_report(result)
    assert res.exit_code == 4 and json.loads(res.stdout.strip().splitlines()[-1])["outcome"] == "fault"
    assert "Traceback" not in res.output and "ExceptionGroup" not in res.output


# --------------------------------------------------------------------------------- operator commands (docs/safety.md)
def _greedy(m):
    from swarmctl.pipeline.policy import resolve_policy

    resolved = resolve_policy("greedy", m)
    return LoadedPolicy(lambda pos, vel: resolved.act(pos[None], vel[None])[0], "greedy")


def _events(log_path):
    if not log_path.exists():
        return []
    lines = [ln for ln in log_path.read_text().splitlines() if ln.endswith("}")]
    return [o for o in map(json.loads, lines) if o.get("type") == "event"]


async def test_operator_land_after_the_formation_was_reached_is_formed(fleet, mission_path, tmp_path):
    m = load_mission(mission_path)
    log_path = tmp_path / "land.jsonl"
    operator: asyncio.Queue = asyncio.Queue()
    async with open_swarm(m, endpoints(m, fleet.run_dir)) as swarm:
        flight = asyncio.ensure_future(fly(swarm, _greedy(m), FlyOptions(hold_s=600.0, max_steps=200),
                                           FlightLog(log_path), operator=operator))
        while not flight.done():  # the operator lands them once the log says the formation is reached
            if any(e["kind"] == "formed" for e in _events(log_path)):
                operator.put_nowait("land")
                break
            await asyncio.sleep(0.05)
        result = await flight
    assert result.formation_reached, result.summary()
    assert result.outcome == "formed" and result.exit_code == 0 and result.error is None, result.summary()
    assert result.landed and result.landed_per_drone == [True, True, True]
    assert "operator: commanded land" in result.trips  # the monitor's name once (issue #15, problem 6)
    ev = {e["kind"]: e["t_s"] for e in _events(log_path)}
    assert ev["formed"] < ev["operator"] < ev["land"] < ev["formed"] + 60.0  # the 600 s hold was cut short
    res = _cli_report(result)
    assert res.exit_code == 0 and json.loads(res.stdout.strip().splitlines()[-1])["outcome"] == "formed"


@pytest.mark.slow  # ~7 s
async def test_operator_land_before_the_formation_is_failed_exit_1(fleet, mission_path, tmp_path):
    m = load_mission(mission_path)
    log_path = tmp_path / "early.jsonl"
    operator: asyncio.Queue = asyncio.Queue()
    operator.put_nowait("land")  # read at the first control step
    async with open_swarm(m, endpoints(m, fleet.run_dir)) as swarm:
        result = await fly(swarm, _greedy(m), FlyOptions(hold_s=0.0, max_steps=200), FlightLog(log_path),
                           operator=operator)
    assert not result.formation_reached and result.steps == 1
    assert result.outcome == "failed" and result.exit_code == 1, result.summary()
    assert "before the formation was reached" in str(result.error)
    assert result.landed
    # the CLI exits 1 too (it used to exit 0: no error object, only the summary's exit_code said 1)
    res = _cli_report(result)
    assert res.exit_code == 1 and json.loads(res.stdout.strip().splitlines()[-1])["exit_code"] == 1


async def test_a_last_command_policy_is_fed_what_the_monitor_sent(fleet, mission_path, tmp_path):
    """observation_last_command: the flight hands the policy the commands it sent the step before (after the
    safety monitor; zeros before the first), normalized as actions, as the env and eval do."""
    m = load_mission(mission_path)
    seen: list[np.ndarray] = []

    def east(pos, vel, last_cmd):  # noqa: ARG001
        seen.append(np.array(last_cmd))
        return np.tile([0.3, 0.0], (3, 1))  # 0.6 m/s east for every drone: no shield, no clamp acts

    async with open_swarm(m, endpoints(m, fleet.run_dir)) as swarm:
        await fly(swarm, LoadedPolicy(east, "east", last_command=True), FlyOptions(hold_s=0.0, max_steps=6),
                  FlightLog(tmp_path / "east.jsonl"))
    assert len(seen) == 6
    np.testing.assert_array_equal(seen[0], np.zeros((3, 2)))
    for last in seen[1:]:
        np.testing.assert_allclose(last, np.tile([0.3, 0.0], (3, 1)), atol=1e-12)
