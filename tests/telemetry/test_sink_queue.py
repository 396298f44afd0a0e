"""The sink's caller side without a broker: bounded drop-oldest queue, rate limit, normalisation, never raising."""

from __future__ import annotations

import json
import math
import time

import jsonschema
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from swarmctl.telemetry.mqtt import MqttSink, parse_mqtt_url
from swarmctl.telemetry.schemas import DRONE_STATE_SCHEMA, SWARM_STATUS_SCHEMA, TRAINING_SCHEMA
from swarmctl.telemetry.sink import TelemetrySink


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _sink(**kwargs) -> MqttSink:
    # Never started: nothing drains the queue, so we can look at exactly what the caller side queued.
    return MqttSink(parse_mqtt_url("mqtt://127.0.0.1:1/p", env={}), "tri", **kwargs)


def _queued(sink: MqttSink) -> list[dict]:
    return [item.payload for item in sink._queue]


def test_is_a_telemetry_sink() -> None:
    sink: TelemetrySink = _sink()
    sink.close()
    sink.close()  # idempotent


def test_overflow_drops_the_oldest_and_counts() -> None:
    sink = _sink(queue_size=5)
    for episode in range(12):
        sink.training_progress({"stage": 0, "episode": episode, "success_rate": 0.5})
    kept = [p["episode"] for p in _queued(sink)]
    assert kept == [7, 8, 9, 10, 11]  # the 7 oldest went
    stats = sink.stats()
    assert (stats.dropped, stats.queued, stats.sent) == (7, 5, 0)
    assert [p["seq"] for p in _queued(sink)] == [7, 8, 9, 10, 11]  # seq gaps show consumers the drops


def test_rate_limit_per_drone() -> None:
    clock = FakeClock()
    sink = _sink(rate_hz=2.0, clock=clock)
    for step in range(10):  # 10 calls per drone over 1 s of fake time at 10 Hz
        clock.t = step * 0.1
        for drone_id in range(3):
            sink.drone_state(drone_id, {"time_s": clock.t, "pos_m": [0.0, 0.0]})
        sink.swarm_status({"time_s": clock.t, "min_separation_m": 3.0})
    per_drone = [sum(1 for p in _queued(sink) if p.get("drone_id") == i) for i in range(3)]
    assert per_drone == [2, 2, 2]  # at t=0.0 and t=0.5
    assert sum(1 for p in _queued(sink) if "verdict" in p) == 2
    assert sink.stats().throttled == 3 * 8 + 8


def test_messages_are_normalised_to_the_schemas() -> None:
    sink = _sink(rate_hz=1e9)
    pos = np.array([1.5, -2.0, 5.0], dtype=np.float32)
    sink.drone_state(
        np.int64(1),
        {
            "time_s": np.float64(0.3),
            "pos_m": pos,
            "vel_m_s": np.array([0.1, 0.2]),
            "mode": "GUIDED",
            "armed": np.bool_(True),
            "battery": 87,
            "link_age_s": float("nan"),
            "sysid": np.int32(2),
            "note": object(),
        },
    )
    pos[:] = 99.0  # the caller reuses its array: the queued message must not change
    sink.swarm_status({"formation_error_m": np.float32(0.25), "verdict": "ok", "pairs": np.ones((2, 2))})
    verdict = {"action": "HOLD", "aborted": False,
               "trips": [{"monitor": "operator", "reason": "hold", "drones": (), "action": "HOLD"}]}
    sink.swarm_status({"verdict": verdict})  # the flight runtime's Verdict.to_json()
    sink.training_progress({"stage": 1, "episode": 40, "success_rate": 1.5, "mean_reward": -3.0})
    drone, swarm, swarm2, training = _queued(sink)
    assert swarm2["verdict"]["trips"][0]["drones"] == [] and swarm2["verdict"]["action"] == "HOLD"
    for payload, schema in ((drone, DRONE_STATE_SCHEMA), (swarm, SWARM_STATUS_SCHEMA), (swarm2, SWARM_STATUS_SCHEMA),
                            (training, TRAINING_SCHEMA)):
        jsonschema.validate(json.loads(json.dumps(payload, allow_nan=False)), schema)
    assert drone["drone_id"] == 1 and drone["agent"] == "uav_1"
    assert drone["pos_m"] == [1.5, -2.0, 5.0] and drone["armed"] is True and drone["battery"] == 87.0
    assert drone["link_age_s"] is None  # NaN is not JSON
    assert drone["extra"]["sysid"] == 2 and drone["extra"]["note"].startswith("<object")
    assert swarm["extra"]["pairs"] == [[1.0, 1.0], [1.0, 1.0]] and swarm["min_separation_m"] is None
    assert training["success_rate"] is None  # out of [0, 1]: not passed off as a rate
    assert math.isclose(swarm["formation_error_m"], 0.25)


@pytest.mark.parametrize(
    "call",
    [
        lambda s: s.drone_state("not-an-id", {}),
        lambda s: s.drone_state(0, None),
        lambda s: s.swarm_status(42),
        lambda s: s.training_progress(["x"]),
    ],
)
def test_garbage_is_counted_never_raised(call) -> None:
    sink = _sink()
    call(sink)
    assert sink.stats().invalid == 1 and sink.stats().queued == 0


def test_caller_side_is_fast_with_no_broker() -> None:
    # The publisher is never connected here (port 1): each call must still return at once.
    sink = _sink(queue_size=100, rate_hz=1e6)
    state = {"time_s": 0.0, "pos_m": np.zeros(3), "vel_m_s": np.zeros(3), "mode": "GUIDED", "armed": True}
    durations = []
    for i in range(2000):
        t0 = time.perf_counter()
        sink.drone_state(i % 3, state)
        durations.append(time.perf_counter() - t0)
    assert sink.stats().dropped == 2000 - 100
    assert float(np.median(durations)) < 1e-3  # typically ~10 us; the bound only catches blocking


@given(st.integers(min_value=1, max_value=20), st.integers(min_value=0, max_value=60))
def test_queue_keeps_the_newest_and_counts_every_drop(queue_size: int, n: int) -> None:
    sink = _sink(queue_size=queue_size)
    for episode in range(n):
        sink.training_progress({"episode": episode})
    assert [p["episode"] for p in _queued(sink)] == list(range(max(0, n - queue_size), n))
    assert sink.stats().dropped == max(0, n - queue_size)


def test_close_returns_quickly_when_the_broker_is_unreachable() -> None:
    sink = _sink(backoff_initial_s=5.0).start()  # 127.0.0.1:1 refuses at once; then a long backoff sleep
    for i in range(10):
        sink.drone_state(0, {"time_s": float(i)})
    deadline = time.monotonic() + 5.0
    while sink.stats().failures == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    t0 = time.perf_counter()
    sink.close()
    assert time.perf_counter() - t0 < 1.0
    assert sink._thread is not None and not sink._thread.is_alive()
    assert not sink.stats().connected and "Connection refused" in (sink.stats().last_error or "")


def test_importing_telemetry_does_not_import_the_mqtt_client() -> None:
    import subprocess
    import sys

    code = (
        "import sys\n"
        "import swarmctl.telemetry.mqtt, swarmctl.telemetry.commands, swarmctl.telemetry.schemas, swarmctl.telemetry.watch\n"
        "import swarmctl.cli.monitor_cmd, swarmctl.cli.mqtt_options, swarmctl.cli.app\n"
        "print(sorted(m for m in ('aiomqtt', 'paho', 'paho.mqtt') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == "[]"


def test_numbers_are_rounded_to_a_tenth_of_a_millimetre() -> None:
    sink = _sink()
    sink.drone_state(0, {"pos_m": [-4.26e-10, 1.234567891, 5.0], "vel_m_s": np.array([-1e-12, 0.33333333]),
                         "time_s": 12.3456789})
    (p,) = _queued(sink)
    assert p["pos_m"] == [0.0, 1.2346, 5.0] and str(p["pos_m"][0]) == "0.0"
    assert p["vel_m_s"] == [0.0, 0.3333] and p["time_s"] == 12.3457
