"""Evaluation: metrics over recorded trajectories (any world), and surrogate rollouts to record them.

The metric functions are pure: they take positions over time, so the same table is computed for surrogate
rollouts and for SITL or real flights (``swarmctl.pipeline.evaluate``), from episodes flown by the one loop
``rollout`` on any ``World``. Definitions (per episode):

- ``success``: at some step every drone is within ``threshold_m`` of its target at once (the env's success).
- ``time_to_formation_s``: the first such step times the control period (successful episodes only).
- ``final_rms_error_m``: ``sqrt(mean_i d_i^2)`` at the last recorded step (does the formation hold?).
- ``in_formation_at_end``: every drone within ``threshold_m`` at the last step.
- ``min_separation_m``: the smallest pairwise distance over the episode.
- ``collision``: some pair at or within ``s2_m`` (the reward's crash distance); ``near_miss``: some pair closer
  than ``safety.min_separation_m`` but no collision.
- ``boundary_exit``: some drone outside the arena at some step.
- ``overshoot_m``: the largest distance any drone travels *past* its target along its approach direction
  (start -> target), i.e. ``max_t max(0, (p_i(t) - target_i) . u_i)`` (the paper names overshoot as its policy's
  weakness).
- ``path_length_m``: distance flown, averaged over the drones.
- ``shield_interventions``: control periods in which the geofence or separation shield changed a command
  (``swarmctl.safety.shielded``; the surrogate evaluation flies through the same shields as a live swarm).
- ``deadlock``: the shields held drones still for at least ``swarmctl.safety.deadlock.DEADLOCK_S`` with no
  progress toward the formation (``stall_s``: the episode's longest such stall; the rule is
  ``swarmctl.safety.deadlock``'s, the one ``swarmctl fly`` uses).

Surrogate evaluation rolls out the full time limit (``training.max_steps_per_episode``). By default the drones
hold their positions once the formation is reached (held for ``training.success_hold_s``), as ``swarmctl fly``
does; with
``hold_after_formation=False`` the policy keeps flying them, which shows what it does after the formation.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from swarmctl.errors import CheckpointError
from swarmctl.sim.rewards import distances_to_targets

if TYPE_CHECKING:
    from swarmctl.envs.world import World
    from swarmctl.mission import Mission
    from swarmctl.safety.deadlock import Stalls, StallTracker

Controller = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""``controller(obs (E, A, D), pos_m (E, A, 2), vel_m_s (E, A, 2), targets_m (E, A, 2)) -> actions (E, A, 2)`` in
[-1, 1]. ``targets_m`` are the current targets (a formation sequence changes them in flight,
``swarmctl.mission.sequence``); ``obs`` is built toward them, so a learned policy needs only ``obs``."""

JSON_KEYS = (
    "episodes",
    "success_rate",
    "collisions",
    "near_misses",
    "boundary_exits",
    "min_separation_m",
    "time_to_formation_s",
    "final_rms_error_m",
    "in_formation_at_end_rate",
    "in_formation_at_end",
    "shield_interventions_per_episode",
    "overshoot_m",
    "path_length_m",
)


def pairwise_min_distance(pos_m: np.ndarray) -> np.ndarray:
    """Smallest pairwise distance per time step (inf with one drone).

    Shapes:
        pos_m: (..., T, A, 2). Returns (..., T).
    """
    a = pos_m.shape[-2]
    if a < 2:
        return np.full(pos_m.shape[:-2], np.inf)
    d = np.linalg.norm(pos_m[..., :, None, :] - pos_m[..., None, :, :], axis=-1)
    iu = np.triu_indices(a, k=1)
    return d[..., iu[0], iu[1]].min(axis=-1)


def first_formation_step(dist_m: np.ndarray, threshold_m: float) -> np.ndarray:
    """Index of the first step where every drone is within the threshold; -1 if never.

    Shapes:
        dist_m: (N, T, A). Returns (N,) int.
    """
    inside = (dist_m < threshold_m).all(axis=-1)
    any_in = inside.any(axis=-1)
    return np.where(any_in, inside.argmax(axis=-1), -1)


def overshoot(pos_m: np.ndarray, starts_m: np.ndarray, targets_m: np.ndarray) -> np.ndarray:
    """How far each drone goes past its target along its approach direction, max over time (>= 0).

    Shapes:
        pos_m: (N, T, A, 2); starts_m: (N, A, 2) or (A, 2); targets_m: (A, 2) or (N, A, 2). Returns (N, A).
    """
    approach = targets_m - starts_m
    norm = np.linalg.norm(approach, axis=-1, keepdims=True)
    u = approach / np.maximum(norm, 1e-9)
    per_step = targets_m[:, None] if targets_m.ndim == 3 else targets_m
    past = np.einsum("ntak,nak->nta", pos_m - per_step, np.broadcast_to(u, (pos_m.shape[0], *u.shape[-2:])))
    return np.maximum(past.max(axis=1), 0.0)


def path_length(pos_m: np.ndarray) -> np.ndarray:
    """Distance flown by each drone.

    Shapes:
        pos_m: (N, T, A, 2). Returns (N, A).
    """
    return np.linalg.norm(np.diff(pos_m, axis=1), axis=-1).sum(axis=1)


def outside(
    pos_m: np.ndarray, bounds_min_m: tuple[float, float], bounds_max_m: tuple[float, float]
) -> np.ndarray:
    """Whether any drone is outside the rectangle at any step, per episode.

    Shapes:
        pos_m: (N, T, A, 2). Returns (N,) bool.
    """
    lo, hi = np.asarray(bounds_min_m), np.asarray(bounds_max_m)
    return np.asarray(((pos_m < lo) | (pos_m > hi)).any(axis=(1, 2, 3)))


@dataclass
class EpisodeMetrics:
    """Per-episode metrics (arrays over N episodes)."""

    success: np.ndarray
    time_to_formation_s: np.ndarray
    final_rms_error_m: np.ndarray
    in_formation_at_end: np.ndarray
    min_separation_m: np.ndarray
    collision: np.ndarray
    near_miss: np.ndarray
    boundary_exit: np.ndarray
    overshoot_m: np.ndarray
    path_length_m: np.ndarray
    shield_interventions: np.ndarray | None = None
    """Control periods in which the geofence or separation shield changed a command, per episode (None: the
    world had no shields)."""
    stall_s: np.ndarray | None = None
    """The longest stall per episode, seconds (``swarmctl.safety.deadlock``; None: the world had no shields)."""
    deadlock: np.ndarray | None = None
    """Episodes whose longest stall is a deadlock, (N,) bool (None: the world had no shields)."""


def episode_metrics(
    pos_m: np.ndarray,
    starts_m: np.ndarray,
    targets_m: np.ndarray,
    *,
    threshold_m: float,
    s2_m: float,
    min_separation_m: float,
    control_period_s: float,
    bounds_min_m: tuple[float, float],
    bounds_max_m: tuple[float, float],
    last_phase: np.ndarray | None = None,
) -> EpisodeMetrics:
    """Every metric of the module docstring, per episode.

    For a formation sequence (``targets_m`` per step, and ``last_phase``) success and time to formation are those
    of the last formation: only steps in which it is the current one count; overshoot is measured toward the last
    formation's targets.

    Args:
        pos_m: positions, the first step being the start (T >= 1 steps recorded).
        starts_m: each episode's start positions.
        targets_m: the targets, fixed or per step.
        last_phase: per step, whether the last formation of a sequence is the current one (None: always).
        threshold_m: success radius; s2_m: collision distance; min_separation_m: near-miss distance.
        control_period_s: seconds per recorded step.
        bounds_min_m, bounds_max_m: the arena corners.

    Shapes:
        pos_m: (N, T, A, 2); starts_m: (N, A, 2); targets_m: (A, 2) or (N, T, A, 2); last_phase: (N, T) bool.
    """
    pos_m = np.asarray(pos_m, dtype=np.float64)
    targets_m = np.asarray(targets_m, dtype=np.float64)
    dist = distances_to_targets(pos_m, targets_m)
    first = first_formation_step(dist if last_phase is None else np.where(last_phase[..., None], dist, np.inf),
                                 threshold_m)
    final_targets = targets_m[:, -1] if targets_m.ndim == 4 else targets_m
    success = first >= 0
    sep = pairwise_min_distance(pos_m).min(axis=-1)
    collision = sep <= s2_m
    return EpisodeMetrics(
        success=success,
        time_to_formation_s=np.where(success, first * control_period_s, np.nan),
        final_rms_error_m=np.sqrt((dist[:, -1] ** 2).mean(axis=-1)),
        in_formation_at_end=np.asarray((dist[:, -1] < threshold_m).all(axis=-1)),
        min_separation_m=sep,
        collision=collision,
        near_miss=(sep < min_separation_m) & ~collision,
        boundary_exit=outside(pos_m, bounds_min_m, bounds_max_m),
        overshoot_m=overshoot(pos_m, np.asarray(starts_m, dtype=np.float64), final_targets).max(axis=-1),
        path_length_m=path_length(pos_m).mean(axis=-1),
    )


def _nanmean(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else None


@dataclass
class EvalReport:
    """Aggregated evaluation (see ``JSON_KEYS``), the per-episode metrics and context."""

    metrics: EpisodeMetrics
    threshold_m: float
    context: dict[str, Any] = field(default_factory=dict)

    @property
    def episodes(self) -> int:
        return int(self.metrics.success.shape[0])

    def summary(self) -> dict[str, Any]:
        """The aggregate numbers: rates over episodes, means over episodes (time to formation: successful
        ones), the worst minimum separation and the largest overshoot alongside the means."""
        m = self.metrics
        return {
            "episodes": self.episodes,
            "threshold_m": self.threshold_m,
            "success_rate": float(m.success.mean()),
            "collisions": int(m.collision.sum()),
            "near_misses": int(m.near_miss.sum()),
            "boundary_exits": int(m.boundary_exit.sum()),
            "min_separation_m": float(m.min_separation_m.min()),
            "min_separation_mean_m": float(m.min_separation_m.mean()),
            "time_to_formation_s": _nanmean(m.time_to_formation_s),
            "final_rms_error_m": float(m.final_rms_error_m.mean()),
            "in_formation_at_end_rate": float(m.in_formation_at_end.mean()),
            "in_formation_at_end": float(m.in_formation_at_end.mean()),
            "shield_interventions_per_episode": (None if m.shield_interventions is None
                                                 else float(np.mean(m.shield_interventions))),
            "shield_interventions_max": (None if m.shield_interventions is None
                                         else int(np.max(m.shield_interventions))),
            "deadlocks": None if m.deadlock is None else int(m.deadlock.sum()),
            "longest_stall_s": None if m.stall_s is None else round(float(m.stall_s.max()), 3),
            "overshoot_m": float(m.overshoot_m.mean()),
            "overshoot_max_m": float(m.overshoot_m.max()),
            "path_length_m": float(m.path_length_m.mean()),
        }

    def to_json(self) -> str:
        """The summary plus the context (mission, policy, starts, ...), as JSON text."""
        return json.dumps({**self.summary(), **self.context}, indent=2, sort_keys=True)


@dataclass
class Rollouts:
    """Recorded episodes (any world).

    Shapes:
        pos_m: (N, T + 1, A, 2), the first step being the start; starts_m: (N, A, 2);
        shield_interventions: (N,) (``swarmctl.safety.shielded``), or None for a world without shields;
        stalls: each episode's longest stall (``swarmctl.safety.deadlock``), or None for a world without shields.
    """

    pos_m: np.ndarray
    starts_m: np.ndarray
    shield_interventions: np.ndarray | None = None
    stalls: Stalls | None = None
    phases: PhaseTrace | None = None
    """Each step's formation phase and targets (``rollout``'s ``trace``: a sequence, or random starts with their own
    assignment, ``records_phases``), or None: the mission's one formation, its ``targets_m``."""


@dataclass
class PhaseTrace:
    """Each recorded step's formation phase and targets (``swarmctl.mission.sequence``), for metrics that follow
    a formation sequence.

    Shapes:
        phase: (N, T + 1) int; targets_m: (N, T + 1, A, 2).
    """

    phase: np.ndarray
    targets_m: np.ndarray

    @classmethod
    def empty(cls, episodes: int, steps: int, drones: int) -> PhaseTrace:
        """Room for ``episodes`` episodes of ``steps`` control periods (the start included)."""
        return cls(np.zeros((episodes, steps + 1), dtype=np.int64), np.zeros((episodes, steps + 1, drones, 2)))

    @staticmethod
    def concat(traces: list[PhaseTrace]) -> PhaseTrace:
        """The traces of consecutive batches as one."""
        return PhaseTrace(np.concatenate([t.phase for t in traces]), np.concatenate([t.targets_m for t in traces]))


HOLD_GAIN_1_S = 1.0
"""The position hold after the formation: commanded velocity per metre of error (ArduCopter's PSC_POSXY_P
default, 1 /s, the gain of the GUIDED position target ``swarmctl fly`` holds with)."""


def rollout(
    mission: Mission,
    world: World,
    controller: Controller,
    starts_m: np.ndarray,
    steps: int,
    *,
    hold_after_formation: bool = True,
    threshold_m: float | None = None,
    stalls: StallTracker | None = None,
    trace: PhaseTrace | None = None,
    assign_from_starts: bool = False,
    on_targets: Callable[[np.ndarray], None] | None = None,
) -> np.ndarray:
    """Fly one batch of episodes on any ``World`` (surrogate or live), recording positions.

    The targets are a ``swarmctl.mission.sequence.FormationSequence``'s (the mission's one formation, or its
    sequence: each formation reached, held for its ``hold_s``, then the next one assigned from where the drones
    are); ``trace`` (``PhaseTrace.empty(E, steps, A)``) records each step's phase and targets. The first
    formation's targets are the mission's (``targets_m``, assigned from its starts), or, with
    ``assign_from_starts``, each episode's own, assigned from its row of ``starts_m`` (``assigns_from_starts``).

    Every env of ``world`` is reset to its row of ``starts_m``, then ``steps`` control periods are flown. With
    ``hold_after_formation`` an env's drones hold where they are once the formation is reached, as
    ``swarmctl fly`` does (a position hold: ``HOLD_GAIN_1_S`` times the position error, as velocity commands): every drone within ``threshold_m`` (default: the final threshold) of its
    target for ``mission.formation_hold_steps`` steps in a row (``training.success_hold_s``, the same rule
    that ends a training episode; one step by default). Otherwise the controller keeps flying them. The same loop runs on every backend, so the metrics mean the
    same thing on each.

    With ``stalls`` (a ``StallTracker`` for this batch) the shields' stalls are followed while no env has formed:
    ``world`` must then report which drones its shields acted on (``swarmctl.safety.deadlock.ReportsShields``,
    e.g. a ``ShieldedWorld``).

    ``on_targets`` is called each control period, just before the world steps, with the targets the drones fly
    toward in it (e.g. so a live world's telemetry publishes the current formation of a sequence).

    Shapes:
        starts_m: (E, A, 2) with E = world.num_envs. Returns (E, steps + 1, A, 2); on_targets gets (E, A, 2).
    """
    from swarmctl.mission.sequence import FormationSequence
    from swarmctl.safety.deadlock import ReportsShields
    from swarmctl.sim.dynamics import clip_norm
    from swarmctl.sim.observations import observe_mission

    e, a = world.num_envs, world.num_drones
    reporter: ReportsShields | None = None
    if stalls is not None:
        if not isinstance(world, ReportsShields):
            raise TypeError(f"stalls need a world that reports its shields, not {type(world).__name__}")
        reporter = world
    vmax = float(mission.dynamics.max_speed_m_s)
    thr = float(mission.final_threshold_m if threshold_m is None else threshold_m)
    seq = FormationSequence.for_mission(mission, e, thr, starts_m if assign_from_starts else None)
    period_s = float(mission.control_period_s)
    out = np.empty((e, steps + 1, a, 2))
    world.reset(np.ones(e, dtype=bool), starts_m)
    out[:, 0] = world.pos_m
    if trace is not None:
        trace.phase[:, 0], trace.targets_m[:, 0] = seq.phase, seq.targets_m
    formed = np.zeros(e, dtype=bool)
    hold_at = np.zeros((e, a, 2))
    last_cmd = np.zeros((e, a, 2))  # normalized, as actions: nothing sent before the first step
    for t in range(steps):
        pos, vel = world.pos_m, world.vel_m_s
        change = seq.update(pos, t * period_s)
        if hold_after_formation:
            hold_at[change.reached] = pos[change.reached]
            formed = seq.reached
        tg = seq.targets_m
        obs, _ = observe_mission(mission, pos, vel, last_cmd, tg)
        raw = np.asarray(controller(obs, pos, vel, tg), dtype=np.float64)
        if not np.isfinite(raw).all():
            # Never fly (or score) a NaN: on the surrogate it would poison the metrics, and on a live swarm the
            # speed clamp would quietly turn it into a zero command. The live world lands in its own cleanup.
            env_i, drone_i = (int(k) for k in np.argwhere(~np.isfinite(raw))[0][:2])
            raise CheckpointError(
                f"the policy returned a non-finite action for uav_{drone_i} at step {t} of episode {env_i}",
                hint="its weights overflow for that observation: retrain it, or evaluate another checkpoint",
            )
        cmd = np.clip(raw, -1.0, 1.0) * vmax
        if formed.any():  # the position hold fly uses (GUIDED position target), as velocity commands
            cmd[formed] = clip_norm(HOLD_GAIN_1_S * (hold_at[formed] - pos[formed]), vmax)
        active = ~(formed | (np.linalg.norm(pos - tg, axis=-1) < thr).all(axis=-1))
        if on_targets is not None:
            on_targets(tg)
        world.step(cmd)
        # What the drones were really sent (a shielded world's clamp and shields included), as the flight feeds
        # its policy (observation_last_command).
        last_cmd = getattr(world, "last_command_m_s", cmd) / vmax
        out[:, t + 1] = world.pos_m
        if trace is not None:
            trace.phase[:, t + 1], trace.targets_m[:, t + 1] = seq.phase, seq.targets_m
        if stalls is not None and reporter is not None:
            err = np.sqrt((np.linalg.norm(world.pos_m - tg, axis=-1) ** 2).mean(axis=-1))
            stalls.update(reporter.separation_now, reporter.geofence_now, err, active)
    return out


def assigns_from_starts(starts: str) -> bool:
    """Whether episodes from ``starts`` get their first formation assigned from their own starts (its
    ``assignment``: Hungarian for ``optimal``): ``random`` starts have nothing to do with the mission's, so the
    assignment made from the mission's starts is no plan for them. ``fixed`` and ``jitter`` (the mission's starts,
    perturbed) keep the mission's ``targets_m``."""
    return starts == "random"


def records_phases(mission: Mission, starts: str) -> bool:
    """Whether a rollout records each step's targets (``PhaseTrace``): for a formation sequence, and for episodes
    whose first formation is assigned from their own starts (``assigns_from_starts``)."""
    return mission.is_sequence or assigns_from_starts(starts)


def eval_starts(mission: Mission, starts: str, episodes: int, seed: int) -> np.ndarray:
    """The start positions of an evaluation: the env's sampler with ``seed`` (same on every backend).

    Shapes:
        Returns (episodes, A, 2).
    """
    from swarmctl.envs.formation import sample_starts

    r, arena = mission.reward, mission.arena
    return sample_starts(
        starts,
        np.asarray(mission.starts_m, dtype=np.float64),
        episodes,
        np.random.default_rng(seed),
        jitter_m=float(mission.training.start_jitter_m),
        bounds_min_m=(arena.x_min_m, arena.y_min_m),
        bounds_max_m=(arena.x_max_m, arena.y_max_m),
        s1_m=r.s1_m,
        s2_m=r.s2_m,
    )


def rollout_surrogate(
    mission: Mission,
    controller: Controller,
    episodes: int,
    *,
    starts: str = "jitter",
    seed: int = 0,
    steps: int | None = None,
    batch: int = 256,
    hold_after_formation: bool = True,
    threshold_m: float | None = None,
    shield: bool = True,
) -> Rollouts:
    """``rollout`` on the vectorized surrogate, ``batch`` episodes at a time, from ``eval_starts``.

    With ``shield`` (the default) every command goes through the flight's speed clamp and shields
    (``swarmctl.safety.shielded.ShieldedWorld``), as on a live swarm, and the interventions and the stalls
    (``swarmctl.safety.deadlock``) are counted.
    """
    from swarmctl.envs.surrogate import SurrogateWorld
    from swarmctl.safety.deadlock import Stalls, StallTracker
    from swarmctl.safety.rules import SafetyParams
    from swarmctl.safety.shielded import ShieldedWorld
    from swarmctl.sim.dynamics import DynamicsParams

    steps = int(mission.training.max_steps_per_episode if steps is None else steps)
    all_starts = eval_starts(mission, starts, episodes, seed)
    params = DynamicsParams.as_flown(mission)
    safety = SafetyParams.from_mission(mission)
    out = np.empty((episodes, steps + 1, mission.n_drones, 2))
    counts = np.zeros(episodes, dtype=np.int64)
    stalls: list[Stalls] = []
    traces: list[PhaseTrace] = []
    for lo in range(0, episodes, batch):
        hi = min(episodes, lo + batch)
        world: World = SurrogateWorld(params, hi - lo, mission.n_drones)
        tracker = None
        if shield:
            world = ShieldedWorld(world, safety)
            tracker = StallTracker(hi - lo, mission.n_drones)
        trace = PhaseTrace.empty(hi - lo, steps, mission.n_drones) if records_phases(mission, starts) else None
        out[lo:hi] = rollout(mission, world, controller, all_starts[lo:hi], steps,
                             hold_after_formation=hold_after_formation, threshold_m=threshold_m, stalls=tracker,
                             trace=trace, assign_from_starts=assigns_from_starts(starts))
        if trace is not None:
            traces.append(trace)
        if isinstance(world, ShieldedWorld):
            counts[lo:hi] = world.interventions
        if tracker is not None:
            stalls.append(tracker.longest())
    return Rollouts(pos_m=out, starts_m=all_starts, shield_interventions=counts if shield else None,
                    stalls=Stalls.concat(stalls) if stalls else None,
                    phases=PhaseTrace.concat(traces) if traces else None)


def evaluate_rollouts(
    mission: Mission,
    rollouts: Rollouts,
    threshold_m: float | None = None,
    context: dict[str, Any] | None = None,
) -> EvalReport:
    """``episode_metrics`` with the mission's distances and arena, as an ``EvalReport``."""
    thr = float(mission.final_threshold_m if threshold_m is None else threshold_m)
    a = mission.arena
    ph = rollouts.phases
    m = episode_metrics(
        rollouts.pos_m,
        rollouts.starts_m,
        np.asarray(mission.targets_m) if ph is None else ph.targets_m,
        last_phase=None if ph is None else ph.phase == len(mission.phases) - 1,
        threshold_m=thr,
        s2_m=mission.reward.s2_m,
        min_separation_m=mission.safety.min_separation_m,
        control_period_s=mission.control_period_s,
        bounds_min_m=(a.x_min_m, a.y_min_m),
        bounds_max_m=(a.x_max_m, a.y_max_m),
    )
    if rollouts.shield_interventions is not None:
        m = replace(m, shield_interventions=np.asarray(rollouts.shield_interventions))
    if rollouts.stalls is not None:
        period = float(mission.control_period_s)
        m = replace(m, stall_s=rollouts.stalls.seconds(period), deadlock=rollouts.stalls.deadlocked(period))
    return EvalReport(metrics=m, threshold_m=thr, context=dict(context or {}))
