"""The broker dies (SIGKILL) and comes back on the same port while a real-time surrogate loop publishes:
the loop's step timing is unaffected, and publishing resumes after the restart."""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING

import numpy as np
import pytest

from swarmctl.telemetry.mqtt import MqttSink

if TYPE_CHECKING:
    from .conftest import Broker

pytestmark = pytest.mark.mqtt

PERIOD_S = 0.02  # a 50 Hz loop: stricter than the flight loop's 0.3 s control period
STEPS = 200  # 4 s
KILL_AT_S, RESTART_AT_S = 1.0, 2.5


def _stats(d: np.ndarray) -> str:
    return f"median {np.median(d) * 1e3:.2f} ms, p99 {np.percentile(d, 99) * 1e3:.2f} ms, max {d.max() * 1e3:.2f} ms"


def test_broker_restart_mid_run(broker: Broker, sim_loop, paho_subscriber, capsys) -> None:
    sub = paho_subscriber(broker.cfg("monitor"), "swarmctl/#")
    # A small queue, so that it overflows during the outage: the loop must not wait for room either.
    sink = MqttSink(broker.cfg("vehicle"), "triangle", role="fly", rate_hz=10.0, queue_size=20,
                    backoff_initial_s=0.1, backoff_max_s=0.4).start()
    assert sink.wait_connected(5.0)
    events: dict[str, float] = {}

    def chaos(t0: float) -> None:
        time.sleep(max(t0 + KILL_AT_S - time.perf_counter(), 0))
        broker.kill()
        events["killed"] = time.monotonic()
        time.sleep(max(t0 + RESTART_AT_S - time.perf_counter(), 0))
        broker.start()
        events["restarted"] = time.monotonic()

    threads: list[threading.Thread] = []
    starts: list[float] = []

    def start_chaos(t0: float) -> None:
        starts.append(t0)
        threads.append(threading.Thread(target=chaos, args=(t0,), daemon=True))
        threads[0].start()

    try:
        rec = sim_loop(sink, steps=STEPS, period_s=PERIOD_S, on_start=start_chaos)
        wall_s = time.perf_counter() - starts[0]
        threads[0].join(5.0)
        # Publishing resumes: a state stamped after the restart reaches a subscriber of the new broker.
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            got = [(t, b) for t, topic, b in sub.snapshot() if topic.endswith("/drone/0/state")]
            if any(t > events["restarted"] and b["time_s"] > RESTART_AT_S for t, b in got):
                break
            time.sleep(0.05)
    finally:
        sink.close()
    msgs = sub.snapshot()
    stats = sink.stats()
    states = [(t, b) for t, topic, b in msgs if topic.endswith("/drone/0/state")]
    before = [b for t, b in states if t < events["killed"]]
    after = [b for t, b in states if t > events["restarted"]]
    assert len(before) >= 5, f"only {len(before)} states before the kill"
    assert any(b["time_s"] > RESTART_AT_S for b in after), f"publishing did not resume: {stats}"
    onlines = [b for t, topic, b in msgs if topic.endswith("/status") and b["state"] == "online"]
    assert len(onlines) >= 2, "the sink did not announce itself again after reconnecting"
    assert stats.failures >= 1 and stats.connects >= 2, stats
    assert stats.dropped > 0, "the queue should have overflowed during the 1.5 s outage"

    # The loop never waited for the broker.
    d = np.asarray(rec.durations_s)
    started = np.asarray(rec.started_s)
    outage = d[(started > KILL_AT_S) & (started < RESTART_AT_S)]
    normal = d[started < KILL_AT_S]
    assert len(rec.durations_s) == STEPS and len(outage) > 50
    # Bounds far above a step's ~1 ms of work yet far below a connect timeout or a backoff sleep; loose
    # enough for a loaded 2-core CI machine.
    assert outage.max() < 0.1, f"a step took {outage.max() * 1e3:.1f} ms during the outage ({_stats(outage)})"
    assert np.median(outage) < 3 * np.median(normal) + 1e-3, f"outage {_stats(outage)} vs up {_stats(normal)}"
    assert wall_s < STEPS * PERIOD_S + 0.5, f"the loop fell behind: {wall_s:.2f} s for {STEPS * PERIOD_S:.2f} s"
    lateness = started - np.arange(STEPS) * PERIOD_S
    assert lateness.max() < 0.1, f"a step started {lateness.max() * 1e3:.1f} ms late"
    with capsys.disabled():
        print(f"\n  step work, broker up:   {_stats(normal)}\n  step work, broker down: {_stats(outage)}"
              f"\n  max start lateness {lateness.max() * 1e3:.2f} ms; sink {stats}")
