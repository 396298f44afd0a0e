"""The live ``World``: a SITL swarm (or real copters) behind the same contract as ``SurrogateWorld``.

``FormationEnv(mission, world=LiveWorld(...))`` computes observations, rewards and episode ends with the very
code it uses on the surrogate; only the motion is real. The World contract is synchronous, the links are
async, so ``LiveWorld`` runs its own event loop in a background thread and every call waits for it.

- ``reset(mask, starts_m)`` (E = 1): take off if needed, fly to the starts (layered transit, as ``fly``
  does) and hover there.
- ``step(cmd_m_s)``: every command goes through the safety monitor (speed clamp, geofence and separation
  shields, stale/lost telemetry, watchdog) exactly as in ``swarmctl fly``; then one control period of
  *vehicle* time passes (wall time / speedup under SITL), and the state is read from the telemetry
  snapshots. A monitor that ends the flight lands every drone and raises ``FlightAborted``.
- ``close()`` lands every drone and disconnects (idempotent).

What is done with a live world (``eval --backend sitl``, fine-tuning) is the library core's
(``swarmctl.pipeline``); this module is the vehicle edge only and imports nothing from ``learn``, ``envs`` or
``telemetry``. An observer (``on_step``) sees every control period's state and verdict, e.g. to publish it.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from swarmctl.errors import FlightAborted
from swarmctl.safety.deadlock import shielded_drones
from swarmctl.safety.rules import Action, MonitorState, SafetyParams, evaluate, shield_horizon_s
from swarmctl.safety.shielded import counts_as_intervention
from swarmctl.safety.watchdog import Watchdog, stall_timeout_wall_s
from swarmctl.vehicles.swarm import Endpoints, Swarm, open_swarm

if TYPE_CHECKING:
    from swarmctl.mission import Mission
    from swarmctl.safety.rules import Verdict
    from swarmctl.vehicles.swarm import SwarmSnapshot

T = TypeVar("T")



@dataclass(frozen=True)
class LiveStep:
    """What one control period of a live world saw and decided (given to ``LiveWorld(on_step=...)``).

    Shapes:
        snap.pos_m, snap.vel_m_s: (A, 2); alt_m: (A,).
    """

    links: list[Any]
    snap: SwarmSnapshot
    alt_m: np.ndarray
    verdict: Verdict
    now_s: float
    episode_t_s: float
    episode: int


class LiveWorld:
    """E = 1 swarm of live vehicles. Implements ``swarmctl.envs.world.World``.

    Shapes:
        pos_m, vel_m_s: (1, A, 2); reset(mask (1,), starts_m (1, A, 2)); step(cmd_m_s (1, A, 2)).
    """

    def __init__(self, mission: Mission, eps: Endpoints, *, connect_timeout_s: float = 15.0,
                 ready_timeout_s: float = 120.0, on_step: Callable[[LiveStep], None] | None = None) -> None:
        self.mission = mission
        self.on_step = on_step
        self.episode = 0
        self._episode_t0_s: float | None = None
        self._last_sent_m_s: np.ndarray | None = None  # (A, 2), after the safety monitor
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="swarmctl-live-world", daemon=True)
        self._thread.start()
        self._closed = False
        self._cm = open_swarm(mission, eps, connect_timeout_s=connect_timeout_s, ready_timeout_s=ready_timeout_s)
        try:
            self.swarm: Swarm = self._run(self._cm.__aenter__())
        except BaseException:
            self._stop_loop()
            raise
        self.clock = self.swarm.clock
        # A lost drone lands everyone here, whatever safety.on_drone_lost says: re-forming is the flight
        # runtime's (``fly``); an evaluation episode has no formation to go on with.
        self.params = replace(SafetyParams.from_mission(mission), on_drone_lost="land")
        self.period_s = float(mission.control_period_s)
        self._state = MonitorState()
        self._pos = np.zeros((1, mission.n_drones, 2))
        self._vel = np.zeros((1, mission.n_drones, 2))
        self._next_s: float | None = None
        self._last_step_s = self.period_s
        self.trips: list[str] = []
        self.shield_interventions = 0
        self.separation_now = np.zeros((1, mission.n_drones), dtype=bool)
        self.geofence_now = np.zeros((1, mission.n_drones), dtype=bool)
        """The drones whose command the separation (geofence) shield changed in the last step
        (``swarmctl.safety.deadlock.ReportsShields``)."""
        self.watchdog = Watchdog(
            stall_timeout_wall_s(self.period_s, self.clock.wall_s),
            self.clock.wall_s(self.params.hold_grace_s),
            on_stall=self.swarm.emergency_hold_blocking, on_grace=self.swarm.emergency_land_blocking,
        ).start()
        self._refresh()

    # ------------------------------------------------------------------------------------------- plumbing
    def _run(self, coro: Coroutine[Any, Any, T], timeout_s: float | None = None) -> T:
        fut = asyncio.run_coroutine_threadsafe(coro, self._loop)
        try:
            return fut.result(timeout_s)
        except KeyboardInterrupt:
            fut.cancel()
            raise

    def _refresh(self) -> None:
        snap, _ = self.swarm.state()
        self._pos[0] = np.nan_to_num(snap.pos_m)
        self._vel[0] = snap.vel_m_s

    # ------------------------------------------------------------------------------------------- World
    @property
    def num_envs(self) -> int:
        return 1

    @property
    def num_drones(self) -> int:
        return self.swarm.num_drones

    @property
    def pos_m(self) -> np.ndarray:
        return self._pos

    @property
    def vel_m_s(self) -> np.ndarray:
        return self._vel

    def reset(self, mask: np.ndarray, starts_m: np.ndarray) -> None:
        """Take off if needed and fly to ``starts_m[0]``; hover there (the watchdog rests meanwhile)."""
        if not bool(np.asarray(mask)[0]):
            return
        self.watchdog.disarm()

        async def go() -> None:
            await self.swarm.takeoff()
            await self.swarm.fly_to(np.asarray(starts_m[0], dtype=np.float64))

        self._run(go())
        self._last_sent_m_s = None
        self._state = MonitorState()
        self._episode_t0_s = None
        self._next_s = None
        self._last_step_s = self.period_s
        self._refresh()

    @property
    def last_command_m_s(self) -> np.ndarray:
        """The velocity commands last sent, after the safety monitor (zeros for a hold or before any), (1, A, 2)."""
        sent = self._last_sent_m_s
        return np.zeros((1, self.num_drones, 2)) if sent is None else sent[None].copy()

    def step(self, cmd_m_s: np.ndarray) -> None:
        """Send the monitored commands and let one control period of vehicle time pass."""
        if self.watchdog.tripped:
            raise FlightAborted(f"watchdog: {self.watchdog.tripped}")
        self._run(self._step(np.asarray(cmd_m_s, dtype=np.float64)[0]))
        self.watchdog.beat()
        self._refresh()

    async def _step(self, cmd: np.ndarray) -> None:
        now = self.clock.now_s()
        snap, _ = self.swarm.state()
        verdict, self._state = evaluate(self._state, snap, cmd, now, self.params,
                                        horizon_s=shield_horizon_s(self.params, self._last_step_s))
        self.separation_now[0], self.geofence_now[0] = shielded_drones(verdict, cmd, self.params.max_speed_m_s)
        if self.on_step is not None:  # e.g. eval --mqtt: every control period (the sink rate-limits)
            if self._episode_t0_s is None:
                self._episode_t0_s = now
            _, alt = self.swarm.state()
            self.on_step(LiveStep(list(self.swarm.links), snap, alt, verdict, now, now - self._episode_t0_s,
                                  self.episode))
        if verdict.trips:
            if verdict.action == Action.FLY:
                if counts_as_intervention([t.monitor for t in verdict.trips]):
                    self.shield_interventions += 1
            else:
                self.trips.extend(r for r in verdict.reasons if r not in self.trips)
        if verdict.ends_flight:
            raise FlightAborted("; ".join(verdict.reasons) or "safety monitor ended the flight")
        if verdict.action == Action.FLY:
            self._last_sent_m_s = np.array(verdict.cmd_m_s, dtype=np.float64)
            await self.swarm.send_velocities(verdict.cmd_m_s)
        else:
            self._last_sent_m_s = np.zeros_like(cmd)
            await self.swarm.hold_all()
        start = self._next_s if self._next_s is not None else now
        self._next_s = max(start + self.period_s, now)
        delay_s = self.clock.wall_s(self._next_s - self.clock.now_s())
        if delay_s > 0:
            await asyncio.sleep(delay_s)
        self._last_step_s = self.clock.now_s() - now

    def hold(self) -> None:
        """Zero velocity for every drone (stays GUIDED)."""
        self._run(self.swarm.hold_all())

    def close(self) -> list[bool]:
        """Land every drone, wait for them, disconnect. Returns who landed (idempotent; [] when closed)."""
        if self._closed:
            return []
        self._closed = True
        self.watchdog.disarm()
        landed: list[bool] = []
        try:
            async def end() -> np.ndarray:
                await self.swarm.land_all()
                return await self.swarm.wait_landed(90.0)

            landed = [bool(x) for x in self._run(end())]
        finally:
            self.watchdog.stop()
            try:
                self._run(self._cm.__aexit__(None, None, None), timeout_s=30.0)
            finally:
                self._stop_loop()
        return landed

    def _stop_loop(self) -> None:
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=10.0)
        if not self._thread.is_alive():
            self._loop.close()
