"""The web map in a real headless browser (Debian's chromium through selenium): ``swarmctl monitor --web`` run as
a process against a real broker, fed by a publisher of the test's own. Drones must appear, move, and go stale
when their messages stop; the page shows the phase and step; a command signed in the page (WebCrypto HMAC)
reaches a vehicle side that verifies it with the real ``CommandVerifier``; ``--replay`` draws a flight log.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest
from swarmctl_testing import browser

from swarmctl.telemetry.commands import CommandVerifier, command_stream
from swarmctl.telemetry.flightlog import FlightLog
from swarmctl.telemetry.mqtt import MqttSink

if TYPE_CHECKING:
    from ..conftest import Broker

REPO = Path(__file__).resolve().parents[3]
SECRET = "web-test-secret-0123456789"


@pytest.fixture(scope="module")
def chrome() -> Iterator[Any]:
    browser.require()
    driver = browser.chrome()
    try:
        yield driver
    finally:
        driver.quit()


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait(pred: Callable[[], Any], timeout_s: float, what: str, proc: subprocess.Popen[str] | None = None) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = pred()
        if got:
            return got
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the monitor exited ({proc.returncode}) before {what}: {proc.stderr.read()[-2000:]}")
        time.sleep(0.05)
    raise AssertionError(f"timed out ({timeout_s} s) waiting for {what}")


def _monitor(args: list[str]) -> tuple[subprocess.Popen[str], str]:
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "swarmctl", "monitor", *args, "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                            env={**os.environ, "SWARMCTL_MQTT_URL": ""})
    url = f"http://127.0.0.1:{port}/"

    def up() -> bool:
        import urllib.request

        try:
            with urllib.request.urlopen(url + "api/config", timeout=0.5):
                return True
        except OSError:
            return False

    _wait(up, 30.0, "the web map to listen", proc)
    return proc, url


def _stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


class Publisher:
    """Publishes ``n`` drones flying circles, and a swarm status, at ``rate_hz``; ``silence(i)`` stops drone i."""

    def __init__(self, sink: MqttSink, n: int, rate_hz: float = 5.0) -> None:
        self.sink, self.n, self.period_s = sink, n, 1.0 / rate_hz
        self.silent: set[int] = set()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self) -> None:
        k = 0
        while not self.stop.is_set():
            t = k * self.period_s
            for i in range(self.n):
                if i in self.silent:
                    continue
                a = 0.5 * t + 2 * math.pi * i / self.n
                self.sink.drone_state(i, {"time_s": t, "pos_m": [10 * math.cos(a), 10 * math.sin(a), 5.0],
                                          "vel_m_s": [-5 * math.sin(a), 5 * math.cos(a), 0.0], "mode": "GUIDED",
                                          "armed": True, "battery": 80.0, "link_age_s": 0.05})
            self.sink.swarm_status({"time_s": t, "formation_error_m": 1.0, "min_separation_m": 6.0,
                                    "verdict": {"action": "FLY", "aborted": False, "trips": []},
                                    "phase": "control", "step": k, "flight_id": "web-test-1"})
            k += 1
            time.sleep(self.period_s)


@pytest.mark.mqtt
def test_drones_appear_move_and_go_stale_in_the_browser(broker: Broker, chrome: Any) -> None:
    sink = MqttSink(broker.cfg("vehicle"), "webtest", role="fly", rate_hz=5.0).start()
    assert sink.wait_connected(5.0)
    pub = Publisher(sink, 3)
    pub.thread.start()
    proc, url = _monitor(["webtest", "--mqtt", broker.url("monitor"), "--web"])
    try:
        chrome.get(url)
        js = chrome.execute_script
        drones = _wait(lambda: len(js("return window.swarmctl.drones()") or []) == 3 and js("return window.swarmctl.drones()"),
                       15.0, "three drones on the page", proc)
        assert all(not d["stale"] for d in drones), drones
        first = {d["id"]: d["pos_m"] for d in drones}
        time.sleep(1.0)
        later = {d["id"]: d["pos_m"] for d in js("return window.swarmctl.drones()")}
        for i in range(3):
            moved = math.dist(first[i][:2], later[i][:2])
            assert moved > 1.0, (i, first[i], later[i])  # 5 m/s for a second
        assert js("return window.swarmctl.phase()") == "control"
        assert "phase control" in chrome.find_element("id", "phase").text
        assert chrome.find_element("id", "step").text.startswith("step ")
        # uav_2 falls silent: it must be drawn stale, the others not
        pub.silent.add(2)
        _wait(lambda: next(d for d in js("return window.swarmctl.drones()") if d["id"] == 2)["stale"], 5.0,
              "uav_2 to go stale", proc)
        now = {d["id"]: d for d in js("return window.swarmctl.drones()")}
        assert not now[0]["stale"] and not now[1]["stale"] and now[2]["armed"] is None, now
        # the table is redrawn with every snapshot: read a row's class and text in one go
        row = 'const r = document.querySelector(`tr[data-drone="${arguments[0]}"]`); return [r.className, r.innerText];'
        cls, text = js(row, 2)
        assert cls == "stale" and "STALE" in text and "yes (stale)" in text, (cls, text)
        cls, text = js(row, 0)
        assert cls == "fresh" and "STALE" not in text, (cls, text)
        # the page fetched nothing from anywhere but this server
        origins = js("return performance.getEntriesByType('resource').map(e => new URL(e.name).origin)")
        assert set(origins) <= {url.rstrip("/")}, origins
    finally:
        pub.stop.set()
        pub.thread.join(5)
        _stop(proc)
        sink.close()


@pytest.mark.mqtt
def test_a_command_signed_in_the_page_is_verified_by_the_vehicle_side(broker: Broker, chrome: Any) -> None:
    mission = "webtest"
    accepted: list[Any] = []
    ready = threading.Event()
    loop = asyncio.new_event_loop()

    async def vehicle() -> None:
        verifier = CommandVerifier(SECRET.encode(), mission, not_before_s=time.time() - 1)
        async for cmd in command_stream(broker.cfg("vehicle"), verifier, on_subscribed=ready.set):
            accepted.append(cmd)

    def run_vehicle() -> None:
        with contextlib.suppress(asyncio.CancelledError):
            loop.run_until_complete(vehicle())

    thread = threading.Thread(target=run_vehicle, daemon=True)
    thread.start()
    assert ready.wait(10.0)
    proc, url = _monitor([mission, "--mqtt", broker.url("operator"), "--web"])
    try:
        chrome.get(url)
        _wait(lambda: chrome.execute_script("return window.swarmctl.ready()"), 10.0, "the first snapshot", proc)
        assert chrome.find_element("id", "cmd-unlocked").get_attribute("hidden") is not None  # view-only at first
        chrome.find_element("id", "secret").send_keys(SECRET)
        chrome.find_element("css selector", "#unlock button").click()
        _wait(lambda: chrome.find_element("id", "cmd-hold").is_displayed(), 5.0, "the command buttons")
        assert chrome.find_element("id", "secret").get_attribute("value") == ""  # the secret left the field
        assert SECRET not in chrome.current_url
        chrome.find_element("id", "cmd-hold").click()
        _wait(lambda: "hold: accepted" in chrome.find_element("id", "cmd-result").text, 10.0, "the acknowledgement")
        assert [c.kind for c in accepted] == ["hold"] and accepted[0].mission == mission
        # a wrong secret is refused by the vehicle, and the page says so
        chrome.find_element("id", "lock").click()
        chrome.find_element("id", "secret").send_keys("not-the-secret-0123456789")
        chrome.find_element("css selector", "#unlock button").click()
        _wait(lambda: chrome.find_element("id", "cmd-land").is_displayed(), 5.0, "the command buttons")
        chrome.find_element("id", "cmd-land").click()
        _wait(lambda: "land: REJECTED" in chrome.find_element("id", "cmd-result").text, 10.0, "the rejection")
        assert [c.kind for c in accepted] == ["hold"]
    finally:
        _stop(proc)
        for task in asyncio.all_tasks(loop):
            loop.call_soon_threadsafe(task.cancel)
        thread.join(5)


def test_replay_draws_a_flight_log(chrome: Any, tmp_path: Path) -> None:
    log_path = tmp_path / "flight.jsonl"
    n = 4
    targets = [[8.0 * math.cos(2 * math.pi * i / n), 8.0 * math.sin(2 * math.pi * i / n)] for i in range(n)]
    with FlightLog(log_path) as log:
        log.header(mission="replayed", agent_names=[f"uav_{i}" for i in range(n)], targets_m=targets,
                   starts_m=[[0.0, 3.0 * i] for i in range(n)], geofence=[[-20, -20], [20, 20]],
                   min_separation_m=1.5, flight_id="f-1")
        log.event(0.0, "takeoff", "up")
        for k in range(40):
            a = k / 39
            pos = [[a * targets[i][0], (1 - a) * 3.0 * i + a * targets[i][1]] for i in range(n)]
            log.step(t_s=0.5 + 0.1 * k, step=k, phase="policy", pos_m=pos, vel_m_s=[[1.0, 0.0]] * n,
                     alt_m=[5.0] * n, verdict={"action": "FLY", "aborted": False, "trips": []},
                     formation_error_m=1 - a, min_separation_m=2.0, telemetry_age_s=[0.0] * n)
        log.event(4.5, "land", "land all")
    proc, url = _monitor(["--replay", str(log_path)])
    try:
        chrome.get(url)
        js = chrome.execute_script
        _wait(lambda: len(js("return window.swarmctl.drones()") or []) == n, 10.0, "the replayed drones", proc)
        assert chrome.find_element("id", "mode").text == "REPLAY"
        assert "View only (replay)" in chrome.find_element("id", "cmd-why").text
        _wait(lambda: js("return window.swarmctl.phase()") == "land", 10.0, "the land phase", proc)
        # the log ended: nothing more comes, so the drones go stale
        _wait(lambda: all(d["stale"] for d in js("return window.swarmctl.drones()")), 5.0, "the drones to go stale")
    finally:
        _stop(proc)


def test_the_page_signs_over_the_same_canonical_json_as_the_vehicle(chrome: Any) -> None:
    """The HMAC covers ``canonical_bytes``; the page's ``canonical()`` must give the very same text, for any
    mission or operator name (non-ASCII, astral, control characters, quotes)."""
    from swarmctl.telemetry.commands import canonical_bytes
    from swarmctl.telemetry.web.server import static_file

    chrome.get("about:blank")
    code = static_file("app.js").decode()
    for mission in ["tri", "drönen-ü", "swarm 😀", 'q"uo\\te', "tab\tnew\nline\x7f\x01"]:
        fields = {"v": 1, "kind": "hold", "mission": mission, "operator": "op.1", "issued_ms": 1_800_000_000_123,
                  "nonce": "ab" * 16}
        got = chrome.execute_script(code + "\n; return canonical(arguments[0]);", fields)
        assert got.encode() == canonical_bytes(fields), mission
