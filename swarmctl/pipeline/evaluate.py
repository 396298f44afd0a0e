"""Evaluate a policy on any world: the surrogate, or a live swarm (SITL or real copters) with a sim-gap report.

Both backends draw the same starts for the same seed (``swarmctl.learn.evaluate.eval_starts``), fly them with
the same loop (``swarmctl.learn.evaluate.rollout``) and score them with the same metric code, so a number means
the same thing on each. A live evaluation also flies the surrogate from the very same starts and compares the
trajectories (``SimGap``).

Every evaluation ends with a **verdict** (``judge``): GO, or NO-GO with each reason: a collision, a pass below
``safety.min_separation_m`` (a near-miss), a drone outside the geofence (the flight's monitor would land the
swarm), a deadlock (the shields held drones still with no progress, ``swarmctl.safety.deadlock``), or a success
rate below the mission's bar (``success_bar``: the last curriculum stage's ``promote_success_rate``).

By default the surrogate evaluation flies the flight's safety monitor in the loop (the speed clamp and the
geofence and separation shields, ``swarmctl.safety.shielded.ShieldedWorld``, the code ``swarmctl fly`` runs), so
what ``fly`` will do is what the evaluation shows; ``EvalOptions(safety=False)`` scores the raw policy instead.

These functions print nothing: they return typed results and report progress through ``on_event``
(``swarmctl.pipeline.events``), which the CLI draws and ``publish_events`` sends to MQTT.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from swarmctl.errors import Interrupted, MissionError
from swarmctl.learn.evaluate import (
    EvalReport,
    PhaseTrace,
    Rollouts,
    assigns_from_starts,
    eval_starts,
    evaluate_rollouts,
    first_formation_step,
    outside,
    records_phases,
    rollout,
    rollout_surrogate,
)
from swarmctl.pipeline.events import EvalProgress, EventHandler, Note, emit
from swarmctl.pipeline.policy import ResolvedPolicy
from swarmctl.safety.deadlock import Stalls, StallTracker
from swarmctl.sim.rewards import distances_to_targets

if TYPE_CHECKING:
    from swarmctl.mission import Mission
    from swarmctl.telemetry.sink import TelemetrySink
    from swarmctl.vehicles.live import LiveStep
    from swarmctl.vehicles.swarm import Endpoints

STARTS = ("fixed", "jitter", "random")
AfterFormation = Literal["hold", "policy"]


@dataclass(frozen=True)
class EvalOptions:
    """What to evaluate on.

    Attributes:
        episodes: episodes to fly.
        starts: ``fixed``, ``jitter`` or ``random`` (``swarmctl.envs.formation.sample_starts``).
        seed: seed of the starts.
        after_formation: ``hold`` (zero velocity once formed, as ``fly`` does) or ``policy`` (keep flying it).
        steps: control periods per episode (default: the mission's ``training.max_steps_per_episode``).
        safety: fly the flight's safety monitor in the loop (speed clamp, geofence and separation shields), as
            ``fly`` does; False scores the raw policy (surrogate only: a live swarm always flies through it).
    """

    episodes: int = 200
    starts: str = "jitter"
    seed: int = 0
    after_formation: AfterFormation = "hold"
    steps: int | None = None
    safety: bool = True

    def __post_init__(self) -> None:
        if self.starts not in STARTS:
            raise MissionError(f"--starts {self.starts!r} is not one of {', '.join(STARTS)}")
        if self.after_formation not in ("hold", "policy"):
            raise MissionError(f"--after-formation {self.after_formation!r} is not hold or policy")

    def steps_for(self, mission: Mission) -> int:
        return int(mission.training.max_steps_per_episode if self.steps is None else self.steps)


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

        per_episode = self.traj_rms_m.mean(axis=1)
        n = per_episode.size
        return {
            "traj_rms_diff_m_mean": float(self.traj_rms_m.mean()),
            # the mean's standard error over episodes (each episode's mean over drones), so that two gaps can be
            # told apart from the noise between episodes; None with one episode
            "traj_rms_diff_m_stderr": float(per_episode.std(ddof=1) / np.sqrt(n)) if n > 1 else None,
            "traj_rms_diff_m_max": float(self.traj_rms_m.max()),
            "traj_rms_diff_m_per_drone": [float(v) for v in self.traj_rms_m.mean(axis=0)],
            "success_rate_surrogate": float(self.success_surrogate.mean()),
            "success_rate_live": float(self.success_live.mean()),
            "time_to_formation_surrogate_s": nanmean(self.ttf_surrogate_s),
            "time_to_formation_live_s": nanmean(self.ttf_live_s),
        }


def formation_distances(mission: Mission, pos_m: np.ndarray, phases: PhaseTrace | None = None) -> np.ndarray:
    """Each drone's distance to its target at each step, for the success rule: toward the mission's formation, or
    along a sequence (``phases``) toward the current targets, and inf in every step before the last formation.

    Shapes:
        pos_m: (N, T + 1, A, 2). Returns (N, T + 1, A).
    """
    if phases is None:
        return distances_to_targets(pos_m, np.asarray(mission.targets_m))
    last = (phases.phase == len(mission.phases) - 1)[..., None]
    return np.where(last, distances_to_targets(pos_m, phases.targets_m), np.inf)


def sim_gap(mission: Mission, sur_pos_m: np.ndarray, live_pos_m: np.ndarray,
            sur_phases: PhaseTrace | None = None, live_phases: PhaseTrace | None = None) -> SimGap:
    """Compare two sets of trajectories of the same episodes (with their phases, for a formation sequence).

    Shapes:
        sur_pos_m, live_pos_m: (N, T + 1, A, 2), same N, T, A.
    """
    diff = np.linalg.norm(live_pos_m - sur_pos_m, axis=-1)  # (N, T+1, A)
    rms = np.sqrt(np.mean(diff**2, axis=1))
    thr = float(mission.final_threshold_m)
    out = []
    for pos, phases in ((sur_pos_m, sur_phases), (live_pos_m, live_phases)):
        first = first_formation_step(formation_distances(mission, pos, phases), thr)
        ok = first >= 0
        out.append((ok, np.where(ok, first * mission.control_period_s, np.nan)))
    return SimGap(rms, out[0][0], out[1][0], out[0][1], out[1][1])


def success_bar(mission: Mission) -> float:
    """The success rate a policy needs for a GO: the last curriculum stage's ``promote_success_rate`` (the rate at
    which training calls the mission's own threshold learnt; 0.9 by default)."""
    return float(mission.curriculum.stages[-1].promote_success_rate)


@dataclass(frozen=True)
class GoNoGo:
    """An evaluation's verdict: GO, or NO-GO with every reason (plain words with the numbers).

    Attributes:
        go: no reason against flying.
        reasons: why not, one line each (empty for GO).
        success_bar: the success rate it needed (``success_bar``).
        safety: whether the flight's safety monitor flew in the loop.
    """

    go: bool
    reasons: tuple[str, ...]
    success_bar: float
    safety: bool

    @property
    def label(self) -> str:
        """``GO`` or ``NO-GO``."""
        return "GO" if self.go else "NO-GO"

    @property
    def exit_code(self) -> int:
        """0 for GO, 1 for NO-GO (``swarmctl eval``'s exit status)."""
        return 0 if self.go else 1

    def to_json(self) -> dict[str, Any]:
        return {"verdict": self.label, "verdict_reasons": list(self.reasons), "success_bar": self.success_bar,
                "safety_monitor": self.safety}


def _episodes(mask: np.ndarray) -> str:
    n = int(np.count_nonzero(mask))
    return f"{n} of {mask.shape[0]} episode{'s' if mask.shape[0] != 1 else ''}"


def judge(mission: Mission, report: EvalReport, rollouts: Rollouts, *, safety: bool) -> GoNoGo:
    """The verdict on an evaluation (the module docstring's rules). Episode numbers in the reasons are 0-based,
    in the order of the starts (``eval_starts``)."""
    m = report.metrics
    reasons: list[str] = []
    sep = m.min_separation_m
    if m.collision.any():
        k = int(np.argmin(sep))
        reasons.append(f"collisions: {_episodes(m.collision)} had a pair within reward.s2_m = "
                       f"{mission.reward.s2_m:g} m (closest {sep[k]:.2f} m, episode {k})")
    if m.near_miss.any():
        k = int(np.flatnonzero(m.near_miss)[np.argmin(sep[m.near_miss])])
        reasons.append(f"near-misses: {_episodes(m.near_miss)} passed below safety.min_separation_m = "
                       f"{mission.safety.min_separation_m:g} m (closest {sep[k]:.2f} m, episode {k})")
    g = mission.geofence
    fence = outside(rollouts.pos_m, (g.x_min_m, g.y_min_m), (g.x_max_m, g.y_max_m))
    if fence.any():
        reasons.append(f"geofence: in {_episodes(fence)} a drone left the geofence (the flight's monitor lands "
                       f"every drone then, exit 4; first: episode {int(np.argmax(fence))})")
    if m.deadlock is not None and m.deadlock.any() and rollouts.stalls is not None:
        k = int(np.argmax(m.stall_s)) if m.stall_s is not None else int(np.argmax(m.deadlock))
        reasons.append(f"deadlocks: in {_episodes(m.deadlock)} "
                       f"{rollouts.stalls.describe(k, float(mission.control_period_s))} (longest: episode {k}): "
                       "a deadlock, not a slow policy"
                       + ("" if mission.safety.deadlock_breaker != "off" else
                          " (safety.deadlock_breaker: right_hand turns a held pair round each other; docs/safety.md)"))
    bar = success_bar(mission)
    rate = float(m.success.mean())
    if rate < bar:
        reasons.append(f"success: {int(m.success.sum())} of {report.episodes} episodes reached the formation "
                       f"({100 * rate:.1f} %), below the mission's bar of {100 * bar:g} % "
                       "(curriculum.stages[-1].promote_success_rate)")
    return GoNoGo(not reasons, tuple(reasons), bar, safety)


def worst_episodes(report: EvalReport, k: int = 4) -> list[int]:
    """The ``k`` worst episodes, worst first: collisions, then deadlocks, failures and near-misses, each by the
    smallest separation (a tie keeps the start order)."""
    m = report.metrics
    n = report.episodes
    dead = m.deadlock if m.deadlock is not None else np.zeros(n, dtype=bool)
    order = np.lexsort((np.arange(n), m.min_separation_m, ~m.near_miss, m.success, ~dead, ~m.collision))
    return [int(i) for i in order[: max(0, k)]]


def episode_caption(report: EvalReport, k: int) -> str:
    """What went wrong in episode ``k`` (or that it formed), for the plot's panel titles."""
    m = report.metrics
    what = []
    if m.collision[k]:
        what.append("collision")
    elif m.near_miss[k]:
        what.append("near-miss")
    if m.deadlock is not None and m.deadlock[k]:
        what.append("deadlock")
    what.append("formed" if m.success[k] else "not formed")
    return f"episode {k}: {', '.join(what)}, min sep {m.min_separation_m[k]:.2f} m"


@dataclass
class EvalResult:
    """An evaluation: the report (metrics and context), the recorded episodes, and for a live one the sim gap.

    Attributes:
        report: the metrics table's numbers (``EvalReport.summary``) and context (mission, policy, seed, ...).
        rollouts: the recorded episodes.
        backend: ``surrogate``, or the live swarm's source (``sitl-up``, ``mission``).
        gap: surrogate vs live from the same starts (live evaluations only).
        verdict: GO or NO-GO with the reasons (``judge``).
    """

    report: EvalReport
    rollouts: Rollouts
    backend: str = "surrogate"
    gap: SimGap | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    verdict: GoNoGo | None = None

    def summary(self) -> dict[str, Any]:
        """What ``--json`` writes: the summary, the context, the verdict, and for a live evaluation the sim gap."""
        out = {**self.report.summary(), **self.report.context, **self.extra}
        if self.verdict is not None:
            out.update(self.verdict.to_json())
        if self.gap is not None:
            out["sim_gap"] = self.gap.summary()
        return out

    def write_json(self, path: Path) -> Path:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.summary(), indent=2, sort_keys=True) + "\n")
        return path

    def plot(self, mission: Mission, path: Path, title: str, worst: int = 4) -> Path:
        """Trajectory PNG of the ``worst`` worst episodes (``worst_episodes``), one panel each, captioned with
        what went wrong."""
        from swarmctl.plots import plot_episode_panels

        path.parent.mkdir(parents=True, exist_ok=True)
        a = mission.arena
        picks = worst_episodes(self.report, worst)
        ph = self.rollouts.phases  # each episode's last targets (a sequence's, or assigned from random starts)
        targets = mission.targets_m if ph is None else [ph.targets_m[k, -1] for k in picks]
        plot_episode_panels(path, [self.rollouts.pos_m[k] for k in picks], [self.rollouts.starts_m[k] for k in picks],
                            [episode_caption(self.report, k) for k in picks], targets,
                            self.report.threshold_m, title=title, bounds_m=(a.x_min_m, a.x_max_m, a.y_min_m, a.y_max_m))
        return path


def evaluate_surrogate(
    mission: Mission,
    policy: ResolvedPolicy,
    opts: EvalOptions,
    *,
    sink: TelemetrySink | None = None,
    on_event: EventHandler | None = None,
) -> EvalResult:
    """Roll out ``opts.episodes`` surrogate episodes of ``policy`` and score them.

    With a telemetry ``sink``, the first episode's drone states are published while it runs
    (``swarmctl.telemetry.eval_publish``), and progress and result go out as events.
    """
    context: dict[str, Any] = {"mission": mission.name, "policy": policy.kind if policy.kind in ("greedy", "orca", "zero")
                               else "maddpg", "starts": opts.starts, "seed": opts.seed,
                               "after_formation": opts.after_formation}
    if policy.checkpoint_path is not None:
        context["checkpoint"] = str(policy.checkpoint_path)
    elif policy.kind == "npz":
        context["policy_file"] = policy.label.removeprefix("policy ")
    for note in policy.notes:
        emit(on_event, Note(note, level="warning"))
    controller = policy.controller
    if sink is not None:
        from swarmctl.telemetry.eval_publish import SurrogateEvalPublisher

        controller = SurrogateEvalPublisher(sink, mission, opts.steps_for(mission)).wrap(controller)
    t0 = time.perf_counter()
    rollouts = rollout_surrogate(mission, controller, opts.episodes, starts=opts.starts, seed=opts.seed,
                                 steps=opts.steps, hold_after_formation=opts.after_formation == "hold",
                                 shield=opts.safety)
    report = evaluate_rollouts(mission, rollouts, context=context)
    report.context["eval_wall_s"] = round(time.perf_counter() - t0, 3)
    result = EvalResult(report, rollouts, verdict=judge(mission, report, rollouts, safety=opts.safety))
    emit(on_event, EvalProgress(report.episodes, opts.episodes, int(report.metrics.success.sum()),
                                report.threshold_m, "surrogate", result.summary()))
    return result


def evaluate_live(
    mission: Mission,
    policy: ResolvedPolicy,
    opts: EvalOptions,
    endpoints: Endpoints,
    *,
    sink: TelemetrySink | None = None,
    on_event: EventHandler | None = None,
) -> EvalResult:
    """Fly ``opts.episodes`` episodes on a live swarm (every command through the safety monitor), then the same
    starts on the surrogate, and compare.

    Each episode: fly to its start (``LiveWorld.reset``), run the policy for ``steps`` control periods (holding
    once formed unless ``after_formation`` is ``policy``), hold. The drones land at the end, also on Ctrl-C
    (``Interrupted``) or a tripped monitor (``FlightAborted``).
    """
    from swarmctl.vehicles.live import LiveWorld

    if not opts.safety:
        raise MissionError("--no-safety is for the surrogate only: a live swarm always flies through the safety "
                           "monitor", hint="drop --no-safety, or evaluate with --backend surrogate")
    steps = opts.steps_for(mission)
    hold = opts.after_formation == "hold"
    starts_m = eval_starts(mission, opts.starts, opts.episodes, opts.seed)
    sur = rollout_surrogate(mission, policy.controller, opts.episodes, starts=opts.starts, seed=opts.seed,
                            steps=steps, hold_after_formation=hold)
    emit(on_event, Note(f"live swarm: {len(endpoints.drones)} drones from {endpoints.source} (speedup "
                        f"{endpoints.speedup:g}); {opts.episodes} episode(s) of {steps} steps, flying {policy.label}, "
                        f"starts {opts.starts}, seed {opts.seed}"))
    current = CurrentTargets(np.asarray(mission.targets_m, dtype=np.float64))
    world = LiveWorld(mission, endpoints, on_step=live_step_publisher(mission, sink, current))
    live_pos = np.empty_like(sur.pos_m)
    traces: list[PhaseTrace] = []
    shielded = np.zeros(opts.episodes, dtype=np.int64)
    stalls: list[Stalls] = []
    landed: list[bool] = []
    successes = 0
    thr = float(mission.final_threshold_m)
    try:
        for k in range(opts.episodes):
            world.episode = k
            before = world.shield_interventions
            tracker = StallTracker(1, mission.n_drones)
            trace = PhaseTrace.empty(1, steps, mission.n_drones) if records_phases(mission, opts.starts) else None
            live_pos[k] = rollout(mission, world, policy.controller, starts_m[k][None], steps,
                                  hold_after_formation=hold, stalls=tracker, trace=trace,
                                  assign_from_starts=assigns_from_starts(opts.starts), on_targets=current.update)[0]
            if trace is not None:
                traces.append(trace)
            shielded[k] = world.shield_interventions - before
            stalls.append(tracker.longest())
            world.hold()
            dist = formation_distances(mission, live_pos[k][None], trace)
            successes += int(first_formation_step(dist, thr)[0] >= 0)
            emit(on_event, EvalProgress(k + 1, opts.episodes, successes, thr, "sitl"))
    except KeyboardInterrupt:
        landed = world.close()
        raise Interrupted(f"evaluation interrupted; drones landed: {landed}") from None
    finally:
        if not landed:
            landed = world.close()
    context = {"mission": mission.name, "policy": policy.label, "starts": opts.starts, "seed": opts.seed,
               "backend": endpoints.source, "speedup": endpoints.speedup, "landed": landed,
               "shield_interventions": world.shield_interventions, "monitor_trips": world.trips}
    live_phases = PhaseTrace.concat(traces) if traces else None
    live = Rollouts(live_pos, starts_m, shielded, Stalls.concat(stalls) if len(stalls) == opts.episodes else None,
                    live_phases)
    report = evaluate_rollouts(mission, live, context=context)
    gap = sim_gap(mission, sur.pos_m, live_pos, sur.phases, live_phases)
    result = EvalResult(report, live, endpoints.source, gap, extra={"sim_gap_rms_m": float(gap.traj_rms_m.mean())},
                        verdict=judge(mission, report, live, safety=True))
    emit(on_event, EvalProgress(report.episodes, opts.episodes, int(report.metrics.success.sum()),
                                report.threshold_m, "sitl", result.summary()))
    return result


@dataclass
class CurrentTargets:
    """The targets a live episode's drones fly toward in this control period: the mission's first formation
    until ``rollout`` says otherwise (a sequence's next formation, or an episode's own assignment of random starts).

    Shapes:
        targets_m: (A, 2); update(targets_m (1, A, 2)).
    """

    targets_m: np.ndarray

    def update(self, targets_m: np.ndarray) -> None:
        self.targets_m = np.asarray(targets_m, dtype=np.float64)[0].copy()


def live_step_publisher(mission: Mission, sink: TelemetrySink | None,
                        current: CurrentTargets | None = None) -> Callable[[LiveStep], None] | None:
    """A live world's per-step drone states and swarm status on MQTT (None without a sink); the formation error
    is toward ``current``'s targets (default: the mission's first formation)."""
    if sink is None:
        return None
    from swarmctl.telemetry.eval_publish import publish_live_step

    targets = current if current is not None else CurrentTargets(np.asarray(mission.targets_m, dtype=np.float64))

    def on_step(step: LiveStep) -> None:
        publish_live_step(sink, step.links, step.snap, step.alt_m, targets.targets_m, step.verdict, step.now_s,
                          step.episode_t_s, step.episode)

    return on_step
