"""The per-drone runtime: the ground flight (``swarmctl.fly.runtime.Flight``) flown by one drone, with its peers
seen over MQTT.

An ``AgentFlight`` is a ``Flight`` whose swarm holds one link (drone ``drone_id``) and whose view of the swarm
(``observe``) is its own telemetry plus every peer's last published state (``PeerSource``). Everything else is
the ground runtime's: takeoff, the layered transit (its own layer), the control loop with the safety monitor
(speed clamp, geofence, the separation shield against the peers' states extrapolated by their age), the
formation rule, the hold, the landing in ``finally``, Ctrl-C/SIGTERM, the watchdog and the exit codes.

What differs:

- it waits on the ground for a signed ``start`` (``swarmctl mqtt-command start``); then it takes off and flies
  to its start, and waits there until the command's start time (and until every peer is at its start), then
  runs its actor;
- the peers are "connected" only while the broker is: a lost broker is a lost link for every peer (hold now,
  land after ``hold_grace_s``), and a peer whose state is older than ``safety.telemetry_timeout_s`` is stale
  telemetry (the same);
- it sends only its own command (its row of the monitor's verdict);
- it publishes its own state on every new autopilot sample, and at least at twice the control rate
  (``publish_states``); the summary adds the peers' ages at the moment the policy used them.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from swarmctl.errors import FlightAborted, MissionError
from swarmctl.fly.runtime import Flight, FlightResult, FlyOptions, LoadedPolicy, run_flight
from swarmctl.safety.rules import OPERATOR_KINDS, Action, SwarmSnapshot, evaluate, shield_horizon_s
from swarmctl.telemetry.sink import TelemetrySink

if TYPE_CHECKING:
    from swarmctl.mission import Mission
    from swarmctl.telemetry.flightlog import FlightLog
    from swarmctl.telemetry.peers import PeerState
    from swarmctl.vehicles.swarm import Swarm

READY_PHASES = ("ready", "control", "policy", "hold")
"""A peer in one of these phases is at its start (or already flying the formation)."""


class PeerSource(Protocol):
    """The peers as the agent sees them (``swarmctl.telemetry.peers.PeerListener``)."""

    connected: bool

    def latest(self) -> Mapping[int, PeerState]: ...


@dataclass
class AgentOptions(FlyOptions):
    """``FlyOptions`` plus what an agent needs."""

    start_timeout_s: float | None = None
    """Wall seconds to wait on the ground for ``start`` (None: until one comes, or Ctrl-C)."""
    clock_unix_s: Callable[[], float] = time.time
    """The wall clock start times and peer stamps are read on (docs/onboard.md: clocks)."""


@dataclass
class AgentResult(FlightResult):
    """A flight's result plus the agent's own numbers."""

    drone_id: int = 0
    start_unix_s: float | None = None
    peer_ages_s: list[float] = field(default_factory=list)
    """Every peer's state age (vehicle seconds) at each policy step."""
    control_period_s: float = math.nan

    def peer_age_stats(self) -> dict[str, Any]:
        a = np.asarray([x for x in self.peer_ages_s if math.isfinite(x)])
        if not a.size:
            return {"n": 0, "p50": None, "p95": None, "max": None, "control_period_s": self.control_period_s}
        return {"n": int(a.size), "p50": round(float(np.percentile(a, 50)), 4),
                "p95": round(float(np.percentile(a, 95)), 4), "max": round(float(a.max()), 4),
                "control_period_s": self.control_period_s}

    def summary(self) -> dict[str, Any]:
        return {**super().summary(), "drone_id": self.drone_id, "start_unix_s": self.start_unix_s,
                "peer_age_s": self.peer_age_stats()}


class _DroneStateOnly:
    """The sink an agent publishes through: its own drone state only (each agent would otherwise publish its own
    view of the swarm status on the one swarm topic)."""

    def __init__(self, sink: TelemetrySink) -> None:
        self.inner = sink
        self.cfg = getattr(sink, "cfg", None)

    def drone_state(self, drone_id: int, state: dict[str, Any]) -> None:
        self.inner.drone_state(drone_id, state)

    def swarm_status(self, status: dict[str, Any]) -> None:
        return None

    def training_progress(self, progress: dict[str, Any]) -> None:
        return None

    def close(self) -> None:
        return None


def check_agent_mission(mission: Mission) -> None:
    """Refuse what the onboard agents cannot fly yet: a formation sequence, or re-forming after a lost drone
    (``safety.on_drone_lost: reform``). Each agent would decide on its own,
    from its own view of its peers, when a formation is reached and which slot of the next one is whose; two
    agents that disagree would fly to the same slot.

    Raises:
        MissionError: the mission lists ``formations``.
    """
    if mission.is_sequence:
        raise MissionError(
            f"mission {mission.name!r} lists {len(mission.phases)} formations (formations:); the onboard agent flies "
            "one formation only: each agent would reassign the slots on its own view of its peers",
            hint="fly the sequence from the ground (swarmctl fly), or give the agents a mission with one formation:")
    if mission.safety.on_drone_lost == "reform":
        raise MissionError(
            f"mission {mission.name!r} says safety.on_drone_lost: reform; the onboard agent cannot re-form: each agent "
            "would drop a peer and reassign the slots on its own view of the swarm",
            hint="set safety.on_drone_lost: land for the agents, or fly from the ground (swarmctl fly)")


class AgentFlight(Flight):
    """One drone's flight; ``fly_agent`` is the entry point."""

    def __init__(self, swarm: Swarm, policy: LoadedPolicy, opts: AgentOptions, log: FlightLog,
                 sink: TelemetrySink, operator: asyncio.Queue | None, peers: PeerSource) -> None:
        if len(swarm.links) != 1:
            raise ValueError(f"an agent flies one drone, its swarm has {len(swarm.links)} links")
        check_agent_mission(swarm.mission)
        super().__init__(swarm, policy, opts, log, _DroneStateOnly(sink), operator)
        self.aopts = opts
        self.drone_id = swarm.links[0].drone_id
        self.peers = peers
        self.phase = "ground"
        self.n = self.mission.n_drones
        self.agent_result = AgentResult(log=str(log.path), drone_id=self.drone_id,
                                        control_period_s=float(self.mission.control_period_s))
        self.result = self.agent_result
        self._broker_up = True
        self._last_cmd = np.zeros(2)

    # ------------------------------------------------------------------------------------- the swarm view
    def observe(self) -> tuple[SwarmSnapshot, np.ndarray]:
        """Own telemetry in row ``drone_id``, every peer's last state in its row (NaN where never heard), each
        stamped on the vehicle clock by its age; peers count as connected only while the broker is."""
        own, own_alt = self.swarm.state()
        a, i = self.n, self.drone_id
        pos = np.full((a, 2), np.nan)
        vel = np.zeros((a, 2))
        alt = np.full(a, np.nan)
        stamp = np.full(a, np.nan)
        connected = np.zeros(a, dtype=bool)
        pos[i], vel[i], alt[i], stamp[i], connected[i] = own.pos_m[0], own.vel_m_s[0], own_alt[0], own.stamp_s[0], \
            own.connected[0]
        up = bool(self.peers.connected)
        if up != self._broker_up:
            self._broker_up = up
            self.log.event(self.t(), "peers", "broker connection " + ("back" if up else "lost: every peer is a lost link"))
        now_v, now_wall = self.clock.now_s(), self.aopts.clock_unix_s()
        for j, p in self.peers.latest().items():
            if j == i or not 0 <= j < a:
                continue
            pos[j], vel[j], alt[j] = p.pos_m, p.vel_m_s, p.alt_m
            if p.cmd_m_s is not None:  # a last-command policy sees what the peer really sent, not our guess of it
                self._last_sent_m_s[j] = p.cmd_m_s
            stamp[j] = now_v - (now_wall - p.sample_unix_s) * self.clock.speedup
        others = np.arange(a) != i
        connected[others] = up
        return SwarmSnapshot(pos, vel, stamp, connected), alt

    def _record(self, step: int, phase: str, snap: SwarmSnapshot, alt: np.ndarray, proposed: np.ndarray,
                verdict: Any) -> float:
        self.phase = "hold" if phase == "hold" or verdict.action == Action.HOLD else "policy"
        if phase == "policy":
            ages = self.clock.now_s() - np.asarray(snap.stamp_s)
            self.agent_result.peer_ages_s.extend(float(x) for j, x in enumerate(ages) if j != self.drone_id)
        # What this drone's autopilot was last sent (published as cmd_m_s): zero velocity on a hold.
        self._last_cmd = (np.asarray(verdict.cmd_m_s[self.drone_id], dtype=np.float64) if verdict.action == Action.FLY
                          else np.zeros(2))
        return super()._record(step, phase, snap, alt, proposed, verdict)

    # ------------------------------------------------------------------------------------- publishing
    def _publish_drone_states(self, snap: SwarmSnapshot, alt: np.ndarray, ages: np.ndarray) -> None:
        return None  # the pump (publish_states) publishes this drone's state

    def publish_own_state(self) -> None:
        own, alt = self.swarm.state()
        ls = self.swarm.links[0].snapshot()
        age_v = self.clock.now_s() - float(own.stamp_s[0])
        sample_unix_s = self.aopts.clock_unix_s() - age_v / self.clock.speedup if math.isfinite(age_v) else None
        self.sink.drone_state(self.drone_id, {
            "time_s": self.t(), "pos_m": [*own.pos_m[0], alt[0]], "vel_m_s": own.vel_m_s[0],
            "mode": None if ls.flight_mode == "UNKNOWN" else ls.flight_mode,
            "armed": ls.armed if ls.connected else None, "battery": ls.battery_percent, "link_age_s": age_v,
            "phase": self.phase, "sample_unix_s": sample_unix_s, "cmd_m_s": self._last_cmd.tolist(), "agent": True,
        })

    async def publish_states(self) -> None:
        """This drone's state as soon as its autopilot sent a new sample (polled at an eighth of a control
        period), and at least every half period: a peer's state is then at most one telemetry interval plus the
        transport old when it is used."""
        period_wall_s = self.clock.wall_s(float(self.mission.control_period_s))
        last_stamp, last_sent = math.nan, -math.inf
        while True:
            stamp = self.swarm.links[0].snapshot().stamp_s
            now = time.monotonic()
            if stamp != last_stamp or now - last_sent >= period_wall_s / 2.0:
                self.publish_own_state()
                last_stamp, last_sent = stamp, now
            await asyncio.sleep(period_wall_s / 8.0)

    # ------------------------------------------------------------------------------------- phases
    def _drain(self) -> tuple[list[Any], list[str]]:
        """Accepted operator commands since the last call: (start commands, the monitor's kinds)."""
        starts: list[Any] = []
        kinds: list[str] = []
        if self.operator is None:
            return starts, kinds
        while True:
            try:
                cmd = self.operator.get_nowait()
            except asyncio.QueueEmpty:
                break
            kind = str(getattr(cmd, "kind", cmd))
            if kind == "start":
                starts.append(cmd)
            elif kind in OPERATOR_KINDS:
                kinds.append(kind)
                self.log.event(self.t(), "operator", f"operator command {kind}")
        return starts, kinds

    def _operator_commands(self) -> tuple[str, ...]:
        starts, kinds = self._drain()
        for cmd in starts:
            self.log.event(self.t(), "operator", f"start (formation at {getattr(cmd, 'start_unix_s', None)}) "
                           "ignored: already started")
        return tuple(kinds)

    async def to_starts(self) -> None:
        """Wait on the ground for ``start``, then take off and fly to this drone's start (its own layer)."""
        self.phase = "ground"
        self.log.event(self.t(), "waiting", "on the ground, waiting for a signed start command")
        t0 = time.monotonic()
        while True:
            starts, kinds = self._drain()
            if starts:
                start = float(starts[-1].start_unix_s)
                self.agent_result.start_unix_s = start
                self.log.event(self.t(), "start", f"start: formation at Unix {start:.3f} "
                               f"({start - self.aopts.clock_unix_s():+.2f} s from now)")
                break
            ends = [k for k in kinds if k in ("land", "rtl", "abort")]
            if ends:
                raise FlightAborted(f"operator {ends[0]} before start: nothing flown",
                                    hint="send `swarmctl mqtt-command start` to fly")
            self.swarm.check_links("the wait for start")
            if self.aopts.start_timeout_s is not None and time.monotonic() - t0 > self.aopts.start_timeout_s:
                raise FlightAborted(f"no start command within {self.aopts.start_timeout_s:g} s: nothing flown",
                                    hint="send `swarmctl mqtt-command NAME start --start-in-s S` (with the same "
                                    "$SWARMCTL_CMD_SECRET), or raise --start-timeout-s")
            await asyncio.sleep(0.05)
        self.phase = "takeoff"
        await super().to_starts()

    async def before_policy(self) -> bool:
        """At the start: wait for the start time and for every peer to be at its start, through the monitor
        (stale peers or a lost broker hold, then land after the grace)."""
        self.phase = "ready"
        start = self.agent_result.start_unix_s
        assert start is not None
        period = float(self.mission.control_period_s)
        zeros = np.zeros((self.n, 2))
        announced = False
        while True:
            self.watchdog.beat()
            if self.watchdog.tripped:
                raise FlightAborted(f"watchdog: {self.watchdog.tripped}")
            snap, _ = self.observe()
            verdict, self.state = evaluate(self.state, snap, zeros, self.clock.now_s(), self.params,
                                           self._operator_commands(), shield_horizon_s(self.params, period))
            if verdict.ends_flight:
                self._end_by_verdict(verdict)
                if verdict.action == Action.RTL:
                    self.opts.end = "rtl"
                return False
            if verdict.action == Action.HOLD:
                self.phase = "hold"
                self._note_hold_trips(verdict)
                await self._hold()
            else:
                self.phase = "ready"
                self._hold_keys.clear()
                self._warm_up(snap)
                peers = self.peers.latest()
                ready = all(j in peers and peers[j].phase in READY_PHASES for j in range(self.n) if j != self.drone_id)
                if ready and self.aopts.clock_unix_s() >= start:
                    late = self.aopts.clock_unix_s() - start
                    self.log.event(self.t(), "formation", f"formation begins ({late:.2f} s after the start time)")
                    return True
                if not ready and self.aopts.clock_unix_s() >= start and not announced:
                    announced = True
                    self.log.event(self.t(), "waiting", "start time passed; waiting for peers to reach their starts")
            # Wake at the start time itself, not up to a period after it: the agents begin within their clocks'
            # agreement of each other.
            delay_s, to_start_s = self.clock.wall_s(period), start - self.aopts.clock_unix_s()
            await asyncio.sleep(min(delay_s, to_start_s) if to_start_s > 0 else delay_s)


    def _warm_up(self, snap: SwarmSnapshot) -> None:
        """Run the policy once on what the drone sees while it waits (nothing is sent): its first real step is
        then not its first call (a cold first call took 38 ms, against well under 1 ms after, in the agent
        tests), so every agent's first control step stays on time when they all begin together."""
        try:
            self.policy.act(np.nan_to_num(snap.pos_m), np.nan_to_num(snap.vel_m_s))
        except Exception:  # noqa: BLE001 - a policy that raises is the control loop's to report, with its traceback
            pass

    async def land(self) -> None:
        self.phase = "landing"
        await super().land()


async def fly_agent(
    swarm: Swarm,
    policy: LoadedPolicy,
    opts: AgentOptions,
    log: FlightLog,
    sink: TelemetrySink,
    operator: asyncio.Queue | None,
    peers: PeerSource,
    header: dict[str, Any] | None = None,
) -> AgentResult:
    """Fly one drone's part of the formation (see the module docstring); always lands before returning.

    Returns the ``AgentResult``; ``result.error`` holds the ``SwarmctlError`` that ended it, as ``fly``'s does.
    """
    flight = AgentFlight(swarm, policy, opts, log, sink, operator, peers)
    result = await run_flight(flight, {"agent": flight.drone_id, **(header or {})})
    assert isinstance(result, AgentResult)
    return result
