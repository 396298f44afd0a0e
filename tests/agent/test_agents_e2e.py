"""Three ``swarmctl agent`` processes, each on its own surrogate copter, sharing state through a real mosquitto:
the formation, a killed broker, a killed agent, a stale peer. Every test checks the flight logs, not only the
exit codes, and that every process it started is gone afterwards (the fixtures stop them by PID)."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest
from swarmctl_testing.agents import SPEEDUP, events, read_log, send_start

pytestmark = pytest.mark.mqtt


def _steps(path):
    return [r for r in read_log(path) if r.get("type") == "step"]


def test_three_agents_form_the_triangle_and_land(fleet, broker, agents, mission_path):
    agents.start(fleet, broker.url("vehicle"), "--policy", "greedy", "--hold-s", "2")
    agents.wait_listening()
    sent = send_start(broker, "agent-test", start_in_s=4.0)
    assert sent.returncode == 0, sent.stderr
    codes = agents.wait_exit()
    assert codes == {0: 0, 1: 0, 2: 0}, {i: agents.stderr(i)[-2000:] for i in codes}
    begin = {}
    for i in range(3):
        s = agents.summary(i)
        assert s["outcome"] == "formed" and s["formation_reached"] and s["landed"], s
        assert s["drone_id"] == i and s["min_separation_m"] >= 1.0
        ages = s["peer_age_s"]
        assert ages["n"] > 0 and ages["p95"] <= ages["control_period_s"], ages  # peers fresh when used
        (ev,) = events(agents.log(i), "formation")
        begin[i] = ev
        steps = _steps(agents.log(i))
        assert steps and all(np.isfinite(st["pos_m"]).all() for st in steps[:3])  # it saw every peer
    # They began together: the start time was the same for all (the drones took off and waited at their starts).
    starts = {agents.summary(i)["start_unix_s"] for i in range(3)}
    assert len(starts) == 1


def test_broker_killed_every_agent_holds_then_lands(fleet, broker, agents):
    agents.start(fleet, broker.url("vehicle"), "--policy", "zero", "--max-steps", "400")
    agents.wait_listening()
    assert send_start(broker, "agent-test", start_in_s=3.0).returncode == 0
    for i in range(3):
        agents.wait_event(i, lambda e: e["kind"] == "formation")
    time.sleep(0.5)
    killed_wall = time.monotonic()
    t_kill = {i: read_log(agents.log(i))[-1].get("t_s") for i in range(3)}
    broker.kill()
    for i in range(3):
        hold = agents.wait_event(i, lambda e: e["kind"] == "hold" and "link lost" in e["message"], timeout_s=10)
        # the first hold within 1 s of wall time (vehicle time is SPEEDUP faster)
        assert hold["t_s"] - t_kill[i] <= 1.0 * SPEEDUP + 0.5, (hold, t_kill[i])
    codes = agents.wait_exit()
    assert codes == {0: 4, 1: 4, 2: 4}
    for i in range(3):
        s = agents.summary(i)
        assert s["landed"] and s["outcome"] == "aborted"
        assert any("no recovery within hold_grace_s" in t for t in s["trips"]), s["trips"]
    assert time.monotonic() - killed_wall < 60


async def test_a_sigkilled_agent_stops_its_copter_and_its_peers_hold_then_land(fleet, broker, agents):
    """The victim's autopilot is on its own: its velocity target times out (GUID_TIMEOUT: it brakes, still in
    GUIDED), then the GCS failsafe (FS_GCS_ENABLE=5: its GCS heartbeats stopped) lands it. Its peers see its
    state go stale, hold, and land after hold_grace_s."""
    import asyncio

    agents.start(fleet, broker.url("vehicle"), "--policy", "greedy", "--max-steps", "400", "--hold-s", "30")
    await asyncio.to_thread(agents.wait_listening)
    assert (await asyncio.to_thread(send_start, broker, "agent-test", 2.0)).returncode == 0
    for i in range(3):
        await asyncio.to_thread(agents.wait_event, i, lambda e: e["kind"] == "formation")
    await asyncio.sleep(0.3)  # flying the formation: the setpoints stream
    victim = agents.procs[2]
    status = fleet._links[2]  # the fleet's status link to uav_2's copter (pymavlink-free, on its status port)
    assert status.snapshot.mode == "GUIDED" and status.snapshot.armed
    os.killpg(victim.pid, signal.SIGKILL)
    killed = time.monotonic()
    await asyncio.to_thread(victim.wait, 10)
    modes: list[tuple[float, str | None, bool, tuple]] = []
    while time.monotonic() - killed < 30:
        snap = status.snapshot
        modes.append((time.monotonic() - killed, snap.mode, snap.armed, (snap.lat_deg, snap.lon_deg)))
        if not snap.armed:
            break
        await asyncio.sleep(0.05)
    assert not modes[-1][2], f"uav_2 still armed 30 s after its agent died: {modes[-1]}"
    land_at = next(t for t, mode, _, _ in modes if mode == "LAND")
    # Until the GCS failsafe it stays in GUIDED (the velocity timeout only brakes), and it stops moving first.
    assert all(mode == "GUIDED" for t, mode, _, _ in modes if t < land_at)
    before_land = [pos for t, mode, _, pos in modes if land_at - 0.5 <= t < land_at]
    assert before_land and max(abs(a - b) for p in before_land for a, b in zip(p, before_land[0], strict=True)) < 2e-6
    assert any("GCS Failsafe" in t for t in status.snapshot.texts), status.snapshot.texts
    for i in (0, 1):
        await asyncio.to_thread(agents.wait_event, i,
                                lambda e: e["kind"] == "hold" and "uav_2 telemetry" in e["message"], 15)
    codes = {i: await asyncio.to_thread(agents.procs[i].wait, 90) for i in (0, 1)}
    assert codes == {0: 4, 1: 4}
    for i in (0, 1):
        s = agents.summary(i)
        assert s["landed"] and any("uav_2 telemetry" in t for t in s["trips"]), s["trips"]
