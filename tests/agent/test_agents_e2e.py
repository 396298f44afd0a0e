"""Three ``swarmctl agent`` processes, each on its own surrogate copter, sharing state through a real mosquitto:
the formation, a killed broker, a killed agent, a stale peer. Every test checks the flight logs, not only the
exit codes, and that every process it started is gone afterwards (the fixtures stop them by PID)."""

from __future__ import annotations

import asyncio
import os
import signal
import time

import numpy as np
import pytest
from swarmctl_testing.agents import HOLD_GRACE_S, SPEEDUP, TELEMETRY_TIMEOUT_S, events, read_log, send_start

pytestmark = pytest.mark.mqtt


def _steps(path):
    return [r for r in read_log(path) if r.get("type") == "step"]


def _hold_steps(path) -> int:
    return sum(1 for r in _steps(path) if r.get("phase") == "hold")


def test_three_agents_form_the_triangle_and_land(fleet, broker, agents, mission_path):
    agents.start(fleet, broker.url("vehicle"), "--policy", "greedy", "--hold-s", "2")
    agents.wait_listening()
    from swarmctl_testing.agents import SECRET, send_and_collect_acks

    from swarmctl.telemetry.commands import sign_command

    now = time.time()
    payload = sign_command("start", "agent-test", SECRET.encode(), now_s=now, start_unix_s=now + 4.0)
    acks = asyncio.run(send_and_collect_acks(broker.cfg("operator"), "agent-test", payload))
    assert [a["reason"] for a in acks] == ["accepted"] * 3, acks
    replayed = asyncio.run(send_and_collect_acks(broker.cfg("operator"), "agent-test", payload))
    assert [a["reason"] for a in replayed] == ["replayed"] * 3, replayed
    # `swarmctl monitor` shows every agent (they publish fly's per-drone schema)
    import subprocess
    import sys

    from swarmctl_testing.agents import ENV, REPO

    mon = subprocess.run([sys.executable, "-m", "swarmctl", "monitor", "agent-test", "--mqtt",
                          broker.url("monitor"), "--plain", "--duration-s", "2"], capture_output=True, text=True, timeout=60,
                         env=ENV, cwd=REPO)
    assert mon.returncode == 0, mon.stderr
    assert all(f"uav_{i}" in mon.stdout for i in range(3)), mon.stdout
    codes = agents.wait_exit()
    assert codes == {0: 0, 1: 0, 2: 0}, {i: agents.stderr(i)[-2000:] for i in codes}
    begin = {}
    for i in range(3):
        s = agents.summary(i)
        assert s["outcome"] == "formed" and s["formation_reached"] and s["landed"], s
        assert s["drone_id"] == i and s["min_separation_m"] >= 1.0
        ages = s["peer_age_s"]
        # Every peer seen at every policy step, never older than the mission allows (no hold). At 8x speedup on
        # a shared, loaded 2-core machine 40 ms of scheduling delay are 0.32 s of vehicle time, so how fresh the
        # peers are is not asserted here: the target (p95 within one control period) is measured on real-time
        # SITL by benchmarks/agents_sitl.py (docs/onboard.md).
        assert ages["n"] == 2 * s["steps"] - 2 * _hold_steps(agents.log(i)), (ages, s["steps"])
        assert 0.0 <= ages["p50"] <= ages["max"] <= TELEMETRY_TIMEOUT_S, ages
        assert not events(agents.log(i), "hold"), events(agents.log(i), "hold")
        (ev,) = events(agents.log(i), "formation")
        begin[i] = ev
        steps = _steps(agents.log(i))
        assert steps and all(np.isfinite(st["pos_m"]).all() for st in steps[:3])  # it saw every peer
    # They began together: the start time was the same for all (the drones took off and waited at their starts).
    starts = {agents.summary(i)["start_unix_s"] for i in range(3)}
    assert starts == {round(now + 4.0, 3)}
    for i in range(3):
        assert len(events(agents.log(i), "start")) == 1  # the replay was not a second start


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


async def test_a_stale_peer_holds_the_others_then_they_land(fleet, broker, agents):
    """uav_2's copter freezes (SIGSTOP): its agent still publishes, but its samples stop advancing. Its peers see
    a stale peer (the broker is fine), hold within the telemetry timeout, and land after hold_grace_s."""
    import asyncio

    agents.start(fleet, broker.url("vehicle"), "--policy", "zero", "--max-steps", "400", "--hold-s", "30")
    await asyncio.to_thread(agents.wait_listening)
    assert (await asyncio.to_thread(send_start, broker, "agent-test", 2.0)).returncode == 0
    for i in range(3):
        await asyncio.to_thread(agents.wait_event, i, lambda e: e["kind"] == "formation")
    copter = next(inst.pid for inst in fleet.state.instances if inst.drone_id == 2)
    os.kill(copter, signal.SIGSTOP)
    try:
        for i in (0, 1):
            ev = await asyncio.to_thread(agents.wait_event, i,
                                         lambda e: e["kind"] == "hold" and "uav_2 telemetry" in e["message"], 15)
            assert "link lost" not in ev["message"]  # the broker is up: stale, not lost
        codes = {i: await asyncio.to_thread(agents.procs[i].wait, 60) for i in (0, 1)}
        assert codes == {0: 4, 1: 4}
        for i in (0, 1):
            s = agents.summary(i)
            assert s["landed"] and any("no recovery within hold_grace_s" in t for t in s["trips"]), s["trips"]
            # the hold began before the landing, at least hold_grace_s (vehicle time) earlier
            hold = next(e for e in events(agents.log(i), "hold") if "uav_2" in e["message"])
            land = next(e for e in events(agents.log(i), "land"))
            assert land["t_s"] - hold["t_s"] >= HOLD_GRACE_S - 0.05
    finally:
        os.kill(copter, signal.SIGCONT)


async def test_forged_stale_and_earlier_starts_are_refused_and_nothing_flies(fleet, broker, agents, mission_path):
    """On the ground, waiting: a start signed with another secret, one signed a minute ago, and one captured
    before the agents started are refused (acknowledged with the reason); no agent takes off. SIGTERM: exit 130."""
    import asyncio

    from swarmctl_testing.agents import SECRET

    from swarmctl.telemetry.commands import send_command, sign_command

    cfg = broker.cfg("operator")
    earlier = sign_command("start", "agent-test", SECRET.encode(), now_s=time.time(), start_unix_s=time.time() + 5)
    await asyncio.sleep(0.05)
    agents.start(fleet, broker.url("vehicle"), "--policy", "zero")
    await asyncio.to_thread(agents.wait_listening)
    now = time.time()
    cases = {
        "bad-signature": sign_command("start", "agent-test", b"not-the-operators-secret!", now_s=now,
                                      start_unix_s=now + 5),
        "stale": sign_command("start", "agent-test", SECRET.encode(), now_s=now - 60, start_unix_s=now + 5),
        "before-start": earlier,
    }
    for reason, payload in cases.items():
        ack = await send_command(cfg, "agent-test", payload, wait_s=5)
        assert ack is not None and not ack["accepted"] and ack["reason"] == reason, (reason, ack)
    await asyncio.sleep(1.0)
    for i in range(3):
        assert not events(agents.log(i), "start") and not events(agents.log(i), "takeoff")
        assert agents.procs[i].poll() is None
        agents.procs[i].send_signal(signal.SIGTERM)
    codes = {i: await asyncio.to_thread(agents.procs[i].wait, 30) for i in range(3)}
    assert codes == {0: 130, 1: 130, 2: 130}
    for i in range(3):
        s = agents.summary(i)
        assert s["interrupted"] == "SIGTERM" and s["landed"] and s["steps"] == 0
    assert all(not link.snapshot.armed for link in fleet._links)
