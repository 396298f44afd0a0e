"""Peer states for onboard agents: what a drone-state message gives (``parse_peer_state``), and the newest-wins
memory of ``PeerListener``; with a real broker, the listener sees another agent's sink and notices a dead broker."""

from __future__ import annotations

import asyncio
import json
import math
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st

from swarmctl.telemetry.mqtt import MqttSink
from swarmctl.telemetry.peers import PeerListener, parse_peer_state


def _msg(drone_id=1, pos=(1.0, 2.0, 5.0), vel=(0.5, -0.5, 0.0), sample=100.0, phase="policy", mission="m", v=1):
    return json.dumps({"v": v, "mission": mission, "seq": 0, "stamp_unix_s": sample, "drone_id": drone_id,
                       "agent": f"uav_{drone_id}", "time_s": 1.0, "pos_m": list(pos) if pos else None,
                       "vel_m_s": list(vel) if vel else None, "mode": "GUIDED", "armed": True, "battery": None,
                       "link_age_s": 0.01, "extra": {"sample_unix_s": sample, "phase": phase, "agent": True}})


def test_a_drone_state_gives_the_peer_state():
    p = parse_peer_state(_msg(), "m", own_id=0, received_unix_s=101.0)
    assert p is not None
    assert (p.drone_id, p.pos_m, p.alt_m, p.vel_m_s, p.sample_unix_s, p.phase) == (1, (1.0, 2.0), 5.0, (0.5, -0.5),
                                                                                  100.0, "policy")


@pytest.mark.parametrize("payload", [
    _msg(drone_id=0),            # this drone's own message
    _msg(mission="other"),       # another mission
    _msg(v=2),                   # another schema version
    _msg(pos=None),              # no position yet
    _msg(sample=float("nan")).replace("NaN", "null"),  # no sample time
    b"not json", b"[1, 2]", "{}",
])
def test_what_is_not_a_peer_state_is_skipped(payload):
    assert parse_peer_state(payload, "m", own_id=0, received_unix_s=1.0) is None


@given(st.binary(max_size=200))
def test_random_bytes_never_raise(payload):
    parse_peer_state(payload, "m", own_id=0, received_unix_s=1.0)


@given(st.dictionaries(st.sampled_from(["v", "mission", "drone_id", "pos_m", "vel_m_s", "extra"]),
                       st.one_of(st.none(), st.integers(), st.floats(), st.text(max_size=3),
                                 st.lists(st.floats(), max_size=4), st.dictionaries(st.text(max_size=3), st.floats()))))
def test_random_objects_never_raise_and_a_result_is_finite(fields):
    p = parse_peer_state(json.dumps(fields), "m", own_id=0, received_unix_s=1.0)
    if p is not None:
        assert all(math.isfinite(x) for x in (*p.pos_m, *p.vel_m_s, p.sample_unix_s))


def test_the_newest_sample_wins_whatever_the_arrival_order():
    from swarmctl.telemetry.mqtt import MqttConfig

    lis = PeerListener(MqttConfig("127.0.0.1", 1), "m", own_id=0, clock=lambda: 200.0)
    lis.offer(_msg(sample=105.0, pos=(5.0, 5.0, 5.0)))
    lis.offer(_msg(sample=104.0, pos=(4.0, 4.0, 4.0)))  # QoS 0 reordered: older, dropped
    lis.offer(_msg(drone_id=2, sample=90.0))
    peers = lis.latest()
    assert set(peers) == {1, 2} and peers[1].pos_m == (5.0, 5.0) and peers[1].received_unix_s == 200.0


@pytest.mark.mqtt
async def test_the_listener_sees_an_agents_state_and_a_dead_broker(broker):
    sink = MqttSink(broker.cfg("vehicle"), "m", role="agent-1", rate_hz=50.0)
    sink_task = asyncio.create_task(sink.run())
    lis = PeerListener(broker.cfg("vehicle"), "m", own_id=0)
    task = asyncio.create_task(lis.run())
    try:
        async with asyncio.timeout(10):
            await lis.subscribed.wait()
            while 1 not in lis.latest():
                sink.drone_state(1, {"pos_m": [1.0, 2.0, 5.0], "vel_m_s": [0.0, 0.0], "sample_unix_s": time.time(),
                                     "phase": "ready"})
                await asyncio.sleep(0.05)
        assert lis.connected and lis.latest()[1].phase == "ready"
        broker.kill()
        t0 = time.monotonic()
        async with asyncio.timeout(5):
            while lis.connected:
                await asyncio.sleep(0.01)
        assert time.monotonic() - t0 < 1.0  # a killed broker is noticed at once (the TCP connection closes)
    finally:
        task.cancel()
        sink.close()
        await asyncio.gather(task, asyncio.wait_for(sink_task, 5), return_exceptions=True)
        assert task.done() and sink_task.done()


def test_the_peers_last_command_is_read_when_published():
    """A last-command policy (observation_last_command) sees what each peer really sent."""
    msg = json.loads(_msg())
    assert parse_peer_state(json.dumps(msg), "m", own_id=0, received_unix_s=101.0).cmd_m_s is None
    msg["extra"]["cmd_m_s"] = [0.6, -0.2]
    assert parse_peer_state(json.dumps(msg), "m", own_id=0, received_unix_s=101.0).cmd_m_s == (0.6, -0.2)
    msg["extra"]["cmd_m_s"] = [0.6, "x"]  # malformed: no command, not a refused state
    p = parse_peer_state(json.dumps(msg), "m", own_id=0, received_unix_s=101.0)
    assert p is not None and p.cmd_m_s is None
