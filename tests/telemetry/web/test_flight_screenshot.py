"""The web map during a real 12-drone flight: twelve surrogate copters (processes speaking MAVLink), ``swarmctl fly``
with greedy publishing to a real broker, ``swarmctl monitor --web`` serving the page, headless chromium drawing
it. All twelve must be drawn fresh during the control phase, with the phase and step, and after landing the
page must say disarmed. The screenshot in docs/monitor.md is this test's
(``SWARMCTL_DOC_IMAGES=1`` writes it to docs/img/monitor_web_12.png; otherwise it goes to the test's tmp dir).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest
import yaml
from swarmctl_testing import browser, flying

from .test_browser import _monitor, _stop, _wait

if TYPE_CHECKING:
    from ..conftest import Broker

REPO = Path(__file__).resolve().parents[3]
N = 12


def _mission(tmp_path: Path) -> Path:
    raw = {
        "name": "ring12",
        "drones": [{"start_m": [x, y]} for x in (-2.0, 2.0) for y in (-10.0, -6.0, -2.0, 2.0, 6.0, 10.0)],
        "formation": {"shape": "circle", "side_m": 5.0, "assignment": "optimal"},
        "arena": {"x_min_m": -20.0, "x_max_m": 20.0, "y_min_m": -20.0, "y_max_m": 20.0},
        "safety": {"telemetry_timeout_s": 4.0, "hold_grace_s": 3.0},
    }
    path = tmp_path / "ring12.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


@pytest.mark.slow  # ~90 s: twelve copter processes, a flight, a browser
@pytest.mark.mqtt
async def test_web_map_of_a_12_drone_surrogate_flight(broker: Broker, tmp_path: Path) -> None:
    browser.require()
    mission_path = _mission(tmp_path)
    # speedup 1: the watchdog's 0.6 s wall of silence, not 0.5 s, on a machine twelve copters keep busy
    fleet = await flying.start_surrogate_fleet(mission_path, tmp_path / "sitl", speedup=1.0)
    driver: Any = None
    fly: subprocess.Popen[str] | None = None
    monitor, url = _monitor([str(mission_path), "--mqtt", broker.url("monitor"), "--web"])
    try:
        driver = browser.chrome(1400, 900)
        driver.get(url)
        js = driver.execute_script
        fly = subprocess.Popen(
            [sys.executable, "-m", "swarmctl", "fly", str(mission_path), "--run-dir", str(fleet.run_dir), "--yes",
             "--policy", "greedy", "--hold-s", "4", "--log", str(tmp_path / "flight.jsonl"),
             "--mqtt", broker.url("vehicle")],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
            env={**os.environ, "SWARMCTL_MQTT_URL": ""})

        def mid_control() -> bool:
            sw = js("return window.swarmctl.ready() && window.swarmctl.snapshot().swarm")
            return bool(sw) and sw["phase"] == "control" and (sw["step"] or 0) >= 5

        _wait(mid_control, 120.0, "the control phase", fly)
        drones = js("return window.swarmctl.drones()")
        assert len(drones) == N and not any(d["stale"] for d in drones), drones
        time.sleep(0.3)  # a few frames with trails
        shot = tmp_path / "monitor_web_12.png"
        driver.save_screenshot(str(shot))
        assert shot.stat().st_size > 10_000
        if os.environ.get("SWARMCTL_DOC_IMAGES") == "1":
            shutil.copy(shot, REPO / "docs" / "img" / "monitor_web_12.png")
        out, err = fly.communicate(timeout=180)
        # This test is about the map: a watchdog trip on an overloaded machine (exit 4) lands the swarm too.
        assert fly.returncode in (0, 4), err[-3000:]
        summary = json.loads(out.strip().splitlines()[-1])
        assert summary["landed"], summary
        # after landing: the last word of every drone is 'disarmed', and the phase is landed
        assert js("return window.swarmctl.phase()") == "landed"
        last = js("return window.swarmctl.drones()")
        assert len(last) == N and all(d["armed_last"] is False for d in last), last
    finally:
        if fly is not None and fly.poll() is None:
            fly.kill()
            fly.communicate(timeout=30)
        if driver is not None:
            driver.quit()
        _stop(monitor)
        await flying.close_fleet_checked(fleet)
