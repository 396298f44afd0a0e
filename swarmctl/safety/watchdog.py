"""The control-loop watchdog: a thread that holds, then lands, the drones when the control loop goes silent.

MAVSDK re-sends the last setpoint at 20 Hz, so a hung controller would keep a copter flying its last command
(ArduCopter's GUID_TIMEOUT never fires). The watchdog runs outside the event loop and acts through callbacks the
owner gives it (zero the setpoints, land), deciding with ``swarmctl.safety.rules.watchdog_stalled``. Used by
``swarmctl fly`` (``fly.runtime``) and by the live ``World`` (``vehicles.live``) that ``eval --backend sitl`` and
``train --backend sitl`` fly.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any

from swarmctl.safety.rules import WATCHDOG_PERIODS, watchdog_stalled

WATCHDOG_MIN_WALL_S = 0.5
"""The watchdog never fires on a shorter silence than this (wall seconds): asyncio jitter on a busy computer
must not land a swarm. By default it fires after ``WATCHDOG_PERIODS`` control periods of vehicle time."""


def stall_timeout_wall_s(control_period_s: float, wall_s: Callable[[float], float]) -> float:
    """The default heartbeat timeout: ``WATCHDOG_PERIODS`` control periods of vehicle time in wall seconds
    (``wall_s`` converts, e.g. ``VehicleClock.wall_s`` under a SITL speedup), at least ``WATCHDOG_MIN_WALL_S``."""
    return max(WATCHDOG_MIN_WALL_S, wall_s(WATCHDOG_PERIODS * control_period_s))


class Watchdog:
    """A thread that checks the control loop's heartbeat (wall clock) and acts without the event loop.

    ``on_stall`` runs once when the heartbeat is older than ``timeout_s``; ``on_grace`` once if it stays stalled
    ``grace_s`` longer. ``tripped`` then holds the reason; the control loop ends the flight when it sees it.
    """

    def __init__(self, timeout_s: float, grace_s: float, on_stall: Callable[[], Any], on_grace: Callable[[], Any],
                 poll_s: float = 0.05) -> None:
        self.timeout_s = timeout_s
        self.grace_s = grace_s
        self._on_stall = on_stall
        self._on_grace = on_grace
        self._poll_s = poll_s
        self._last = math.nan
        self._armed = False
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.tripped: str | None = None
        self.landed_by_watchdog = False
        self._thread = threading.Thread(target=self._run, name="swarmctl-watchdog", daemon=True)

    def start(self) -> Watchdog:
        self._thread.start()
        return self

    def beat(self) -> None:
        with self._lock:
            self._last = time.monotonic()
            self._armed = True

    def disarm(self) -> None:
        with self._lock:
            self._armed = False

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        stalled_at: float | None = None
        while not self._stop.wait(self._poll_s):
            with self._lock:
                armed, last = self._armed, self._last
            now = time.monotonic()
            if not armed or not watchdog_stalled(last, now, self.timeout_s):
                stalled_at = None
                continue
            if stalled_at is None:
                stalled_at = now
                self.tripped = f"control loop silent for {now - last:.2f} s (> {self.timeout_s:.2f} s wall): setpoints zeroed"
                self._on_stall()
            elif not self.landed_by_watchdog and now - stalled_at >= self.grace_s:
                assert self.tripped is not None  # set when this stall began
                self.tripped += f"; still silent after {self.grace_s:.2f} s: landing all"
                self.landed_by_watchdog = True
                self._on_grace()
