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

``run_live_evaluation`` is ``swarmctl eval --backend sitl``: the same starts (sampler and seed) as the surrogate
evaluation, the same metric code (``swarmctl.learn.evaluate``), plus a sim-gap report comparing the surrogate
and the live trajectories of the same policy from the same starts.
"""

from __future__ import annotations

import asyncio
import math
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from swarmctl.errors import FlightAborted, Interrupted
from swarmctl.safety.rules import Action, MonitorState, SafetyParams, evaluate, shield_horizon_s
from swarmctl.safety.watchdog import Watchdog
from swarmctl.vehicles.swarm import Endpoints, Swarm, open_swarm


class LiveWorld:
    """E = 1 swarm of live vehicles. Implements ``swarmctl.envs.world.World``.

    Shapes:
        pos_m, vel_m_s: (1, A, 2); reset(mask (1,), starts_m (1, A, 2)); step(cmd_m_s (1, A, 2)).
    """

    def __init__(self, mission, eps: Endpoints, *, connect_timeout_s: float = 15.0,  # noqa: ANN001
                 ready_timeout_s: float = 120.0, sink=None) -> None:  # noqa: ANN001 - a TelemetrySink or None
        self.mission = mission
        self.sink = sink
        self.episode = 0
        self._episode_t0_s: float | None = None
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
        self.params = SafetyParams.from_mission(mission)
        self.period_s = float(mission.control_period_s)
        self._state = MonitorState()
        self._pos = np.zeros((1, mission.n_drones, 2))
        self._vel = np.zeros((1, mission.n_drones, 2))
        self._next_s: float | None = None
        self._last_step_s = self.period_s
        self.trips: list[str] = []
        self.shield_interventions = 0
        self.watchdog = Watchdog(
            max(0.5, self.clock.wall_s(3 * self.period_s)), self.clock.wall_s(self.params.hold_grace_s),
            on_stall=self.swarm.emergency_hold_blocking, on_grace=self.swarm.emergency_land_blocking,
        ).start()
        self._refresh()

    # ------------------------------------------------------------------------------------------- plumbing
    def _run(self, coro, timeout_s: float | None = None):  # noqa: ANN001, ANN202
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
        self._state = MonitorState()
        self._episode_t0_s = None
        self._next_s = None
        self._last_step_s = self.period_s
        self._refresh()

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
        if self.sink is not None:  # eval --mqtt: every control period, the sink rate-limits
            from swarmctl.telemetry.eval_publish import publish_live_step

            if self._episode_t0_s is None:
                self._episode_t0_s = now
            _, alt = self.swarm.state()
            publish_live_step(self.sink, self.swarm.links, snap, alt, self.mission.targets_m, verdict, now,
                              now - self._episode_t0_s, self.episode)
        if verdict.trips:
            if verdict.action == Action.FLY:
                self.shield_interventions += 1
            else:
                self.trips.extend(r for r in verdict.reasons if r not in self.trips)
        if verdict.ends_flight:
            raise FlightAborted("; ".join(verdict.reasons) or "safety monitor ended the flight")
        if verdict.action == Action.FLY:
            await self.swarm.send_velocities(verdict.cmd_m_s)
        else:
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


# ----------------------------------------------------------------------------------------------- evaluation
@dataclass
class SimGap:
    """Surrogate vs live, per episode and drone.

    Shapes:
        traj_rms_m: (N, A) RMS over time of |p_live - p_surrogate|; success_*: (N,); ttf_*_s: (N,) (NaN: never).
    """

    traj_rms_m: np.ndarray
    success_surrogate: np.ndarray
    success_live: np.ndarray
    ttf_surrogate_s: np.ndarray
    ttf_live_s: np.ndarray

    def summary(self) -> dict[str, Any]:
        def nanmean(x: np.ndarray) -> float | None:
            x = x[np.isfinite(x)]
            return float(x.mean()) if x.size else None

        return {
            "traj_rms_diff_m_mean": float(self.traj_rms_m.mean()),
            "traj_rms_diff_m_max": float(self.traj_rms_m.max()),
            "traj_rms_diff_m_per_drone": [float(v) for v in self.traj_rms_m.mean(axis=0)],
            "success_rate_surrogate": float(self.success_surrogate.mean()),
            "success_rate_live": float(self.success_live.mean()),
            "time_to_formation_surrogate_s": nanmean(self.ttf_surrogate_s),
            "time_to_formation_live_s": nanmean(self.ttf_live_s),
        }

    def table(self, agent_names: list[str]):  # noqa: ANN201 - rich Table
        from rich.table import Table

        t = Table(title="sim gap: same policy, same starts (surrogate vs live)")
        t.add_column("episode")
        for name in agent_names:
            t.add_column(f"{name} RMS diff", justify="right")
        t.add_column("success sur/live")
        t.add_column("time to formation sur/live", justify="right")

        def ttf(v: float) -> str:
            return "-" if not math.isfinite(v) else f"{v:.1f} s"

        for k in range(self.traj_rms_m.shape[0]):
            t.add_row(
                str(k), *[f"{v:.2f} m" for v in self.traj_rms_m[k]],
                f"{'yes' if self.success_surrogate[k] else 'no'}/{'yes' if self.success_live[k] else 'no'}",
                f"{ttf(self.ttf_surrogate_s[k])} / {ttf(self.ttf_live_s[k])}",
            )
        return t


def sim_gap(mission, sur_pos_m: np.ndarray, live_pos_m: np.ndarray) -> SimGap:  # noqa: ANN001
    """Compare two sets of trajectories of the same episodes.

    Shapes:
        sur_pos_m, live_pos_m: (N, T + 1, A, 2), same N, T, A.
    """
    from swarmctl.learn.evaluate import distances_to_targets, first_formation_step

    diff = np.linalg.norm(live_pos_m - sur_pos_m, axis=-1)  # (N, T+1, A)
    rms = np.sqrt(np.mean(diff**2, axis=1))
    targets = np.asarray(mission.targets_m)
    thr = float(mission.final_threshold_m)
    out = []
    for pos in (sur_pos_m, live_pos_m):
        first = first_formation_step(distances_to_targets(pos, targets), thr)
        ok = first >= 0
        out.append((ok, np.where(ok, first * mission.control_period_s, np.nan)))
    return SimGap(rms, out[0][0], out[1][0], out[0][1], out[1][1])


def rollout_live(mission, world: LiveWorld, controller, starts_m: np.ndarray, steps: int,  # noqa: ANN001
                 hold_after_formation: bool = True, on_episode=None) -> np.ndarray:  # noqa: ANN001
    """``rollout_surrogate``'s loop on a live world: per episode, fly to its start, run ``steps`` control periods
    (holding once formed, as the surrogate evaluation and ``fly`` do), record positions.

    Shapes:
        starts_m: (N, A, 2). Returns (N, steps + 1, A, 2).
    """
    from swarmctl.sim.observations import observe

    targets = np.asarray(mission.targets_m, dtype=np.float64)[None]
    vmax = float(mission.dynamics.max_speed_m_s)
    thr = float(mission.final_threshold_m)
    n, a = starts_m.shape[0], starts_m.shape[1]
    out = np.empty((n, steps + 1, a, 2))
    for k in range(n):
        world.episode = k
        world.reset(np.ones(1, dtype=bool), starts_m[k][None])
        out[k, 0] = world.pos_m[0]
        formed = False
        for t in range(steps):
            pos, vel = world.pos_m, world.vel_m_s
            if hold_after_formation:
                formed |= bool((np.linalg.norm(pos - targets, axis=-1) < thr).all())
            obs, _ = observe(pos, vel, targets, mission.observation)
            act = np.clip(np.asarray(controller(obs, pos, vel), dtype=np.float64), -1.0, 1.0)
            if formed:
                act[:] = 0.0
            world.step(act * vmax)
            out[k, t + 1] = world.pos_m[0]
        world.hold()
        if on_episode is not None:  # (k, that episode's positions (steps + 1, A, 2))
            on_episode(k, out[k])
    return out


def load_controller(mission, policy: str, checkpoint: Path | None):  # noqa: ANN001, ANN201
    """``greedy``, or a checkpoint through its torch-free export (the same numbers ``fly`` would fly)."""
    from swarmctl.learn.evaluate import greedy_controller, policy_controller

    if policy == "greedy":
        return greedy_controller(mission), "greedy"
    import tempfile

    from swarmctl.errors import MissionError
    from swarmctl.fly.policy import NumpyPolicy

    if checkpoint is None:
        raise MissionError("--policy maddpg needs --checkpoint", hint="or use --policy greedy")
    if checkpoint.suffix == ".npz":
        pol = NumpyPolicy.load(checkpoint)
    else:
        from swarmctl.learn.checkpoint import resolve_checkpoint_path
        from swarmctl.learn.export import export_policy

        with tempfile.TemporaryDirectory() as tmp:
            pol = NumpyPolicy.load(export_policy(resolve_checkpoint_path(checkpoint), Path(tmp) / "policy.npz"))
    pol.check_mission(mission)
    return policy_controller(pol), f"checkpoint {checkpoint}"


def run_live_evaluation(mission, *, policy: str, checkpoint: Path | None, episodes: int, starts: str,  # noqa: ANN001
                        seed: int, run_dir: Path | None, console, json_path: Path | None = None,  # noqa: ANN001
                        steps: int | None = None, sink=None) -> dict[str, Any]:  # noqa: ANN001
    """``swarmctl eval --backend sitl``: the eval table on the live swarm, then the sim-gap report.

    With a telemetry ``sink``: drone states and swarm status every control period, progress per episode and
    the result at the end (``swarmctl.telemetry.eval_publish``)."""
    import json

    from swarmctl.envs.formation import sample_starts
    from swarmctl.learn.evaluate import Rollouts, evaluate_rollouts, rollout_surrogate
    from swarmctl.vehicles.swarm import endpoints

    controller, label = load_controller(mission, policy, checkpoint)
    steps = int(mission.training.max_steps_per_episode if steps is None else steps)
    r, arena = mission.reward, mission.arena
    # The very starts rollout_surrogate draws for this seed (same sampler, same order).
    starts_m = sample_starts(
        starts, np.asarray(mission.starts_m, dtype=np.float64), episodes, np.random.default_rng(seed),
        jitter_m=float(mission.training.start_jitter_m), bounds_min_m=(arena.x_min_m, arena.y_min_m),
        bounds_max_m=(arena.x_max_m, arena.y_max_m), s1_m=r.s1_m, s2_m=r.s2_m,
    )
    sur = rollout_surrogate(mission, controller, episodes, starts=starts, seed=seed, steps=steps)
    assert np.array_equal(sur.starts_m, starts_m), "surrogate and live starts must match"
    eps = endpoints(mission, run_dir)
    console.print(f"live swarm: {len(eps.drones)} drones from {eps.source} (speedup {eps.speedup:g}); "
                  f"{episodes} episode(s) of {steps} steps, policy {label}, starts {starts}")
    world = LiveWorld(mission, eps, sink=sink)
    on_episode = None
    if sink is not None:
        from swarmctl.learn.evaluate import distances_to_targets, first_formation_step
        from swarmctl.telemetry.eval_publish import publish_eval_progress

        formed: list[bool] = []

        def on_episode(k: int, pos_m: np.ndarray) -> None:
            dist = distances_to_targets(pos_m[None], np.asarray(mission.targets_m))
            formed.append(bool(first_formation_step(dist, float(mission.final_threshold_m))[0] >= 0))
            publish_eval_progress(sink, episodes_done=k + 1, episodes=episodes, successes=sum(formed),
                                  threshold_m=float(mission.final_threshold_m), backend="sitl")
    landed: list[bool] = []
    try:
        live_pos = rollout_live(mission, world, controller, starts_m, steps, on_episode=on_episode)
    except KeyboardInterrupt:
        landed = world.close()
        raise Interrupted(f"evaluation interrupted; drones landed: {landed}") from None
    finally:
        if not landed:
            landed = world.close()
    context = {"mission": mission.name, "policy": label, "starts": starts, "seed": seed, "backend": eps.source,
               "speedup": eps.speedup, "landed": landed, "shield_interventions": world.shield_interventions,
               "monitor_trips": world.trips}
    report = evaluate_rollouts(mission, Rollouts(live_pos, starts_m), context=context)
    console.print(report.table(title=f"evaluation on the live swarm ({eps.source})"))
    gap = sim_gap(mission, sur.pos_m, live_pos)
    console.print(gap.table(mission.agent_names))
    g = gap.summary()
    console.print(f"sim gap: trajectory RMS difference mean {g['traj_rms_diff_m_mean']:.2f} m (max "
                  f"{g['traj_rms_diff_m_max']:.2f} m); success surrogate {100 * g['success_rate_surrogate']:.0f} % vs "
                  f"live {100 * g['success_rate_live']:.0f} %")
    out = {**report.summary(), **context, "sim_gap": g}
    if sink is not None:
        from swarmctl.telemetry.eval_publish import publish_eval_progress

        publish_eval_progress(sink, episodes_done=report.episodes, episodes=episodes,
                              successes=int(report.metrics.success.sum()), threshold_m=report.threshold_m,
                              backend="sitl", summary=out)
    if json_path is not None:
        Path(json_path).write_text(json.dumps(out, indent=2, sort_keys=True))
    return out
