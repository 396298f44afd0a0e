"""``swarmctl monitor``: a snapshot of what a publisher sends, read back from a real broker; user errors."""

from __future__ import annotations

import socket
import threading
import time
from typing import TYPE_CHECKING

import pytest
from typer.testing import CliRunner

from swarmctl.cli.app import app
from swarmctl.cli.monitor_cmd import render_view
from swarmctl.telemetry.mqtt import MqttSink
from swarmctl.telemetry.watch import SwarmView

if TYPE_CHECKING:
    from .conftest import Broker


def _run(args: list[str]):
    return CliRunner().invoke(app, args, env={"SWARMCTL_MQTT_URL": "", "COLUMNS": "120"})


@pytest.mark.mqtt
def test_monitor_shows_a_running_swarm(broker: Broker, sim_loop) -> None:
    sink = MqttSink(broker.cfg("vehicle"), "triangle", role="fly", rate_hz=10.0).start()
    assert sink.wait_connected(5.0)

    stepping = threading.Event()
    stop = threading.Event()

    def publish() -> None:
        while not stop.is_set():  # 1 s loops until the monitor has run
            sim_loop(sink, steps=50, period_s=0.02, on_start=lambda _: stepping.set())

    def train() -> None:
        episode = 0
        while not stop.is_set():
            sink.training_progress({"stage": 1, "threshold_m": 2.0, "episode": episode, "success_rate": 0.85})
            episode += 1
            time.sleep(0.1)

    threads = [threading.Thread(target=f, daemon=True) for f in (publish, train)]
    for t in threads:
        t.start()
    try:
        assert stepping.wait(30.0), "the surrogate loop never started"
        result = _run(["monitor", "--mqtt", broker.url("monitor"), "--duration-s", "1.5", "--plain"])
    finally:
        stop.set()
        for t in threads:
            t.join(10)
        sink.close()
    assert result.exit_code == 0, result.output
    out = result.output
    assert "triangle: online (fly, connected)" in out
    for i in range(3):
        assert f"uav_{i}" in out
    assert "surrogate" in out and "swarm: formation error" in out and "verdict ok" in out
    assert "training: stage 1 (threshold 2.0 m), episode" in out and "success rate 0.85" in out
    assert "messages)" in out


@pytest.mark.mqtt
def test_monitor_refused(broker: Broker) -> None:
    result = _run(["monitor", "--mqtt", broker.url("monitor", "bad-password"), "--duration-s", "1", "--plain"])
    assert result.exit_code == 3
    assert "refused the connection" in result.output and "bad-password" not in result.output


def test_monitor_user_errors() -> None:
    assert "no broker given" in (r := _run(["monitor", "--duration-s", "1", "--plain"])).output and r.exit_code == 2
    r = _run(["monitor", "--mqtt", "http://x", "--duration-s", "1", "--plain"])
    assert r.exit_code == 2 and "--mqtt 'http://x': the scheme must be mqtt:// or mqtts://" in r.output
    r = _run(["monitor", "--mqtt", "mqtt://127.0.0.1:1", "--plain"])
    assert r.exit_code == 2 and "--plain needs --duration-s" in r.output


def test_monitor_unreachable_broker() -> None:
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    r = _run(["monitor", "--mqtt", f"mqtt://127.0.0.1:{port}", "--duration-s", "1", "--plain"])
    assert r.exit_code == 3 and f"MQTT broker mqtt://127.0.0.1:{port}/swarmctl" in r.output


def test_swarm_view_renders_what_it_got() -> None:
    from rich.console import Console

    state = SwarmView("swarmctl")
    state.update("swarmctl/swarm/tri/status", b'{"state": "online", "role": "fly", "reason": "connected"}')
    state.update("swarmctl/swarm/tri/drone/1/state",
                 b'{"pos_m": [1.0, 2.0, 5.0], "vel_m_s": [0.5, 0], "mode": "GUIDED", "armed": true, '
                 b'"battery": 76.0, "link_age_s": 0.12, "stamp_unix_s": 100.0}')
    state.update("swarmctl/swarm/tri/ack", b'{"kind": "land", "accepted": false, "reason": "stale"}')
    state.update("swarmctl/swarm/tri/drone/x/state", b"{}")
    state.update("swarmctl/swarm/tri/drone/0/state", b"not json")
    console = Console(width=120, record=True)
    console.print(render_view(state, now_unix_s=102.5, connection="test"))
    text = console.export_text()
    assert "tri: online (fly, connected)" in text
    assert "uav_1" in text and "[1.00, 2.00, 5.00]" in text and "GUIDED" in text and "76" in text
    assert "2.5" in text  # message age
    assert "last command: land REJECTED (stale)" in text
    assert (state.messages, state.unreadable) == (3, 1)


def test_mqtt_command_user_errors() -> None:
    runner = CliRunner()
    base = ["mqtt-command", "--mqtt", "mqtt://127.0.0.1:1/p"]
    env = {"SWARMCTL_CMD_SECRET": "x" * 20, "SWARMCTL_MQTT_URL": "", "COLUMNS": "200"}
    r = runner.invoke(app, [*base, "tri", "explode"], env=env)
    assert r.exit_code == 2 and "'explode' is not one of 'start', 'hold', 'resume', 'land', 'rtl', 'abort'" in r.output
    r = runner.invoke(app, [*base, "tri", "hlod"], env=env)
    assert r.exit_code == 2 and "did you mean `hold`?" in r.output
    r = runner.invoke(app, [*base, "hold"], env=env)
    assert r.exit_code == 2 and "Missing argument 'KIND'" in r.output  # the mission comes first, as everywhere
    r = runner.invoke(app, [*base, "", "hold"], env=env)
    assert r.exit_code == 2 and "no mission given" in r.output
    r = runner.invoke(app, [*base, "tri", "hold"], env={**env, "SWARMCTL_CMD_SECRET": ""})
    assert r.exit_code == 2 and "SWARMCTL_CMD_SECRET is not set" in r.output
    r = runner.invoke(app, [*base, "tri", "hold", "--operator", "bad name"], env=env)
    assert r.exit_code == 2 and "--operator 'bad name'" in r.output


def test_open_sink_warns_when_the_broker_is_not_up(capsys, monkeypatch) -> None:
    monkeypatch.delenv("SWARMCTL_MQTT_URL", raising=False)
    from swarmctl.cli.mqtt_options import open_sink_from_options, sink_summary
    from swarmctl.telemetry.sink import NullSink

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    sink = open_sink_from_options(f"mqtt://127.0.0.1:{port}/p", mission_name="tri", role="train",
                                  connect_timeout_s=0.5)
    try:
        assert time.monotonic() - t0 < 2.0
        sink.training_progress({"episode": 1})  # queued, never raises
        assert "cannot reach the MQTT broker mqtt://127.0.0.1:" in capsys.readouterr().err
    finally:
        sink.close()
    assert sink_summary(sink) == "telemetry: 0 messages sent, 0 dropped (queue full), 1 unsent, 0 reconnects"
    assert isinstance(open_sink_from_options(None, mission_name="tri", role="train"), NullSink)


@pytest.mark.mqtt
def test_monitor_live_view_runs_and_stops(broker: Broker) -> None:
    result = _run(["monitor", "--mqtt", broker.url("monitor"), "--duration-s", "0.5"])
    assert result.exit_code == 0, result.output
    assert "waiting for messages" in result.output and "topic swarmctl/swarm/+/#" in result.output
