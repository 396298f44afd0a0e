"""The terminal monitor never lies (issue #15, problem 5): it drops a previous flight's state when a new flight
starts, it never shows a stale ``armed`` as a fact, it marks stale ages, and it shows the phase and the step.

Messages go straight into a ``SwarmView`` (as the broker would deliver them) and the rendered screen is read
as text, the way an operator reads it."""

from __future__ import annotations

import json
import re
from typing import Any

from hypothesis import given, settings
from hypothesis import strategies as st
from rich.console import Console

from swarmctl.cli.monitor_cmd import render_view
from swarmctl.telemetry.watch import STALE_AFTER_S, SwarmView, armed_now

NOW = 1_800_000_000.0
BASE = "swarmctl/swarm/diamond"


def _status(client_id: str, state: str = "online", stamp: float = NOW) -> dict[str, Any]:
    return {"v": 1, "mission": "diamond", "state": state, "reason": "connected" if state == "online" else "closed",
            "role": "fly", "client_id": client_id, "stamp_unix_s": stamp}


def _swarm(err: float, action: str | None, stamp: float, **extra: Any) -> dict[str, Any]:
    verdict = None if action is None else {"action": action, "aborted": False, "trips": []}
    return {"v": 1, "mission": "diamond", "seq": 0, "stamp_unix_s": stamp, "time_s": 1.0, "formation_error_m": err,
            "min_separation_m": 3.0, "verdict": verdict, **extra}


def _drone(i: int, stamp: float, armed: bool | None = True, mode: str = "GUIDED") -> dict[str, Any]:
    return {"v": 1, "mission": "diamond", "seq": 0, "stamp_unix_s": stamp, "drone_id": i, "agent": f"uav_{i}",
            "time_s": 1.0, "pos_m": [float(i), 2.0, 5.0], "vel_m_s": [0.0, 0.0, 0.0], "mode": mode, "armed": armed,
            "battery": 90.0, "link_age_s": 0.1}


def _feed(view: SwarmView, topic: str, body: dict[str, Any]) -> None:
    view.update(f"{BASE}/{topic}", json.dumps(body))


def _screen(view: SwarmView, now: float = NOW) -> str:
    console = Console(width=160, record=True, force_terminal=False)
    console.print(render_view(view, now, "test"))
    return console.export_text()


def _armed_cell(screen: str, drone: str) -> str:
    """The armed column of one drone's row (columns: drone, pos_m, vel_m_s, mode, armed, ...)."""
    row = next(line for line in screen.splitlines() if drone in line)
    cells = [c.strip() for c in re.split(r"[│|]", row) if c.strip()]
    return cells[4]


def test_a_new_flight_drops_the_previous_flights_formation_error_and_verdict() -> None:
    view = SwarmView("swarmctl")
    _feed(view, "status", _status("swarmctl-fly-aaaa"))
    _feed(view, "swarm", _swarm(0.31, "FLY", NOW - 60))
    _feed(view, "status", _status("swarmctl-fly-aaaa", "offline", NOW - 50))
    # The next flight connects; during its takeoff and transit (main's fly published no swarm status then)
    # only drone states arrive.
    _feed(view, "status", _status("swarmctl-fly-bbbb"))
    for i in range(4):
        _feed(view, "drone/0/state".replace("0", str(i)), _drone(i, NOW))
    screen = _screen(view)
    assert "0.31" not in screen and "verdict FLY" not in screen, screen
    assert "no status yet for this flight" in screen


def test_a_new_flight_id_drops_the_previous_flight() -> None:
    view = SwarmView("swarmctl")
    _feed(view, "swarm", _swarm(0.31, "FLY", NOW - 1, flight_id="A", phase="hold", step=120))
    _feed(view, "drone/5/state", _drone(5, NOW - 1))  # a drone only the first flight had
    _feed(view, "swarm", _swarm(7.25, None, NOW, flight_id="B", phase="transit", step=None))
    screen = _screen(view)
    assert "phase transit" in screen and "7.25" in screen
    assert "0.31" not in screen and "FLY" not in screen and "uav_5" not in screen, screen
    m = view.missions["diamond"]
    assert m.flights == 1 and m.flight_id == "B" and len(m.history) == 1


def test_phase_and_step_are_shown() -> None:
    view = SwarmView("swarmctl")
    _feed(view, "swarm", _swarm(1.5, "FLY", NOW, flight_id="A", phase="control", step=42))
    screen = _screen(view)
    assert "phase control" in screen and "step 42" in screen, screen


def test_after_landing_the_monitor_shows_disarmed_not_the_touchdown_armed_state() -> None:
    view = SwarmView("swarmctl")
    # Touchdown: still armed in LAND; the publisher then stops (fly exits).
    _feed(view, "drone/0/state", _drone(0, NOW - 10, armed=True, mode="LAND"))
    # uav_1's last word came after it disarmed.
    _feed(view, "drone/1/state", _drone(1, NOW - 0.2, armed=False, mode="LAND"))
    screen = _screen(view)
    assert _armed_cell(screen, "uav_0") == "yes (stale)", screen  # the vehicle may have disarmed since
    assert _armed_cell(screen, "uav_1") == "no", screen


def test_stale_ages_are_marked() -> None:
    view = SwarmView("swarmctl")
    _feed(view, "drone/0/state", _drone(0, NOW - 0.3))
    _feed(view, "drone/1/state", _drone(1, NOW - 4.0))
    _feed(view, "swarm", _swarm(1.0, "FLY", NOW - 4.0, flight_id="A", phase="control", step=3))
    screen = _screen(view)
    row0 = next(line for line in screen.splitlines() if "uav_0" in line)
    row1 = next(line for line in screen.splitlines() if "uav_1" in line)
    assert "STALE" not in row0 and "4.0 STALE" in row1, screen
    assert "(STALE, 4.0 s old)" in screen


def test_trips_of_the_flight_are_listed_once() -> None:
    view = SwarmView("swarmctl")
    trip = {"monitor": "separation", "reason": "uav_0-uav_1 1.00 m < 1.5", "drones": [0, 1], "action": "HOLD"}
    for k in range(3):
        body = _swarm(2.0, "HOLD", NOW, flight_id="A", phase="control", step=k)
        body["verdict"]["trips"] = [trip]
        _feed(view, "swarm", body)
    assert len(view.missions["diamond"].trips) == 1
    assert "trips: separation: uav_0-uav_1 1.00 m < 1.5" in _screen(view)


@settings(max_examples=200, deadline=None)
@given(armed=st.sampled_from([True, False, None]), age_s=st.floats(0.0, 100.0))
def test_armed_is_only_stated_from_a_fresh_message(armed: bool | None, age_s: float) -> None:
    body = _drone(0, NOW - age_s, armed=armed)
    got = armed_now(body, NOW)
    if age_s > STALE_AFTER_S:
        assert got is None
    else:
        assert got is armed
