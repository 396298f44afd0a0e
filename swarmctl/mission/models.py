"""Typed, frozen mission models: the one shape every part of swarmctl reads a mission in.

A mission file (YAML) becomes a ``Mission`` in exactly one function, ``swarmctl.mission.load.load_mission``.
Nothing past it sees a dict. Every field carries its unit in its name; the mission frame is ENU metres
(x east, y north) about ``origin``. The reference for every field is ``docs/missions.md``.

Every number in a mission is finite (the models' ``allow_inf_nan=False``) and strictly typed: a number field is
a ``Real``, ``Coord`` or ``Count`` (a YAML ``true`` is not 1, a quoted ``"5"`` is not 5) and a switch is a
``Flag`` (1 is not ``true``); ints are fine where a float is expected. Each field also has a range that a copter
can fly, so nothing past the loader sees NaN, infinity or an absurd value. The limits are the constants below;
``docs/missions.md`` lists each field's.
"""

from __future__ import annotations

import hashlib
import json
import math
from functools import cached_property
from typing import Annotated, Literal

import numpy as np
from annotated_types import Ge, Gt, Le
from pydantic import BaseModel, ConfigDict, Field, Strict, model_validator

from swarmctl.mission.formations import resolve_targets

# -- limits: what a copter swarm can physically fly (docs/missions.md lists each field's) --------------------
MAX_DRONES = 254
"""Drone i has MAVLink sysid i + 1, and sysids are 1..255 with 255 the ground station's by convention."""
MAX_COORD_M = 10_000.0
"""Mission-frame coordinates (starts, targets, arena, geofence) and lengths stay within 10 km of the origin:
far beyond visual line of sight, and where the flat ENU frame is still accurate to centimetres."""
MAX_ALTITUDE_M = 120.0
"""Flight altitude above the origin: 120 m (400 ft) is the legal ceiling for small drones in the EU, UK, US
(FAA Part 107) and many other countries."""
ORIGIN_ALT_RANGE_M = (-500.0, 9_000.0)
"""Origin altitude (WGS-84): from the Dead Sea shore (-430 m) to above Everest (8,849 m)."""
CONTROL_PERIOD_RANGE_S = (0.01, 5.0)
"""A policy step: 100 Hz (faster than a MAVLink velocity target is useful) to one step per 5 s."""
MAX_SPEED_M_S = 30.0
"""Horizontal speed: ArduCopter's WPNAV_SPEED tops out at 20 m/s; 30 m/s leaves a margin above it."""
MAX_ACCEL_M_S2 = 20.0
"""Horizontal acceleration: about 2 g, well above what a multicopter's WPNAV_ACCEL is set to."""
TIME_CONSTANT_RANGE_S = (0.005, 20.0)
"""The velocity loop's time constant: the range ``swarmctl sitl-identify`` searches (its fits always load)."""
MAX_DELAY_S = 2.0
"""Command-to-motion latency: a link slower than 2 s is not one a formation can be flown over."""
MAX_SEPARATION_M = 100.0
"""Separation and collision distances (min_separation_m, s1_m, s2_m)."""
MAX_JITTER_M = 100.0
"""Half-width of the start jitter."""
MAX_NOISE = 10.0
"""Standard deviation of observation noise, metres or m/s: a GPS that bad cannot hold a formation."""
MAX_TELEMETRY_TIMEOUT_S = 60.0
"""Stale telemetry: flying blind for more than a minute is not a timeout."""
MAX_GRACE_S = 600.0
"""Hover time before landing after a hold: 10 minutes, about a multicopter's reserve."""
MAX_COMMAND_WINDOW_S = 600.0
"""Age (or clock skew) of a signed operator command: beyond 10 minutes it is a replay, not a late command."""
MAX_SIGMA = 10.0
"""Exploration noise standard deviation, action units (actions are in [-1, 1], so 10 is pure noise)."""
MAX_HOLD_S = 3_600.0
"""Hold times and windows measured in seconds (an hour; a battery lasts well under one)."""
MAX_REWARD = 1e6
"""Magnitude of any reward coefficient (unitless): far beyond any useful scale, and finite in float32 sums."""
MAX_EPISODES = 1_000_000
"""Episode counts (stage limits, windows, warm-up, decay)."""
MAX_STEPS = 100_000
"""Control periods in one episode (8 hours at 0.3 s)."""
MAX_ENVS = 4_096
"""Surrogate envs collected from in parallel."""
MAX_BATCH = 65_536
"""Minibatch size."""
MAX_TRANSITIONS = 10_000_000
"""Replay buffer capacity and warm-up transitions."""
MAX_WIDTH = 4_096
"""Width of a hidden layer."""
MAX_LAYERS = 16
MAX_NEIGHBOURS = 32
"""Hidden layers per network."""
MAX_SEED = 2**32 - 1
"""Seeds are 0..2^32-1 (numpy's SeedSequence refuses negative ones)."""
MAX_QUEUE = 1_000_000
"""Telemetry publisher queue bound, messages."""
MAX_STAGES = 100
"""Curriculum stages."""

Real = Annotated[float, Strict()]
"""A finite number (an int is fine; a bool or a string is not). Fields add their own range with ``Field``."""
Count = Annotated[int, Strict()]
"""A whole number (not a bool, not 3.0). Fields add their own range with ``Field``."""
Flag = Annotated[bool, Strict()]
"""A switch: YAML true/false (yes/no), never a number."""
Coord = Annotated[float, Strict(), Ge(-MAX_COORD_M), Le(MAX_COORD_M)]
"""One mission-frame coordinate, metres, within ``MAX_COORD_M`` of the origin."""
Vec2 = tuple[Coord, Coord]
Accel = Annotated[float, Strict(), Gt(0), Le(MAX_ACCEL_M_S2)]
"""An acceleration, m/s^2 (a randomize range's end)."""
TimeConstant = Annotated[float, Strict(), Ge(TIME_CONSTANT_RANGE_S[0]), Le(TIME_CONSTANT_RANGE_S[1])]
"""A velocity-loop time constant, seconds (a randomize range's end)."""
Delay = Annotated[float, Strict(), Ge(0), Le(MAX_DELAY_S)]
"""A command delay, seconds (a randomize range's end)."""
Width = Annotated[int, Strict(), Ge(1), Le(MAX_WIDTH)]
"""A hidden layer's width."""
ObservationMode = Literal["joint", "local", "relative", "neighbours"]
NetworkKind = Literal["mlp", "deepsets"]
StartMode = Literal["fixed", "jitter", "random"]


ADDED_AT_DEFAULT: tuple[tuple[str, object], ...] = (
    ("formations", None),
    ("safety.on_drone_lost", "land"),
    ("safety.fall_zone_m", 2.0),
    ("safety.deadlock_breaker", "off"),
    ("safety.avoidance", "off"),
    ("safety.breaker_stall_s", 2.0),
    ("safety.breaker_speed_m_s", 1.0),
    ("reward.c_precision", 0.0),
    ("reward.c_arrival", 0.0),
    ("reward.settle_radius_m", None),
    ("reward.c_command", 0.0),
    ("training.success_truncates", False),
    ("curriculum.stages[].min_episodes", 0),
    ("observation_neighbours", 6),
    ("training.network", "mlp"),
    ("training.phi_hidden", [64, 64]),
    ("task", None),
    ("training.shielded", False),
    ("reward.c_shield", 0.0),
    ("training.target_noise_std", 0.0),
    ("training.target_noise_clip", 0.5),
    ("training.caps_temporal", 0.0),
    ("training.caps_spatial", 0.0),
    ("training.caps_sigma", 0.1),
    ("training.bc_weight", 0.0),
    ("training.bc_radius_m", None),
    ("training.bc_kp_per_s", 1.0),
    ("training.bc_brake_accel_m_s2", 2.0),
    ("training.bc_brake_lag_s", 0.5),
    ("training.bc_shield_weight", 0.0),
    ("training.bc_shield_slowdowns_only", True),
    ("training.bc_shield_target", "sent"),
    ("training.bc_shield_margin", 1.0),
)
"""Mission fields (dotted paths) added after fingerprints were first recorded, with their defaults;
``Mission.fingerprint`` leaves each out while it has its default, so the runs and policies of every earlier mission
keep their fingerprint."""


class Frozen(BaseModel):
    """Base for every mission model: immutable, unknown keys are errors, every float finite, docstrings become
    descriptions."""

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True, allow_inf_nan=False)


class Origin(Frozen):
    """The geodetic origin of the mission frame (WGS-84)."""

    lat_deg: Annotated[Real, Field(ge=-90, le=90)]
    """Latitude of the mission frame's origin, degrees north."""
    lon_deg: Annotated[Real, Field(ge=-180, le=180)]
    """Longitude of the mission frame's origin, degrees east."""
    alt_m: Real = Field(default=0.0, ge=ORIGIN_ALT_RANGE_M[0], le=ORIGIN_ALT_RANGE_M[1])
    """Altitude of the origin above the WGS-84 ellipsoid (AMSL in SITL's --home), metres."""


class DroneSpec(Frozen):
    """One drone of the swarm."""

    start_m: Vec2
    """Start position [x, y] in the mission frame (ENU metres: x east, y north)."""
    connect: str | None = None
    """MAVSDK connection URL for real flight, e.g. ``serial:///dev/ttyAMA0:921600`` or
    ``udpin://0.0.0.0:14541``. Unused on the surrogate; SITL links come from ``sitl-up``'s state file."""


class FormationSpec(Frozen):
    """Where the drones should end up: explicit target points, or a generated shape."""

    targets_m: list[Vec2] | None = None
    """Explicit target points [x, y] (mission frame, metres), one per drone. Excludes ``shape``."""
    shape: Literal["triangle", "line", "circle", "grid", "v"] | None = None
    """A generated shape instead of ``targets_m``: triangle (3 drones), line, circle (regular polygon), grid, or
    v (slot 0 at the apex, due south of the others at rotation 0, then one slot per arm in turn, the arms 90 deg
    apart)."""
    circumradius_m: Real | None = Field(default=None, gt=0, le=MAX_COORD_M)
    """triangle/circle: distance from the centre to every slot, metres."""
    side_m: Real | None = Field(default=None, gt=0, le=MAX_COORD_M)
    """triangle/circle: side length of the regular polygon, metres (alternative to ``circumradius_m``)."""
    spacing_m: Real | None = Field(default=None, gt=0, le=MAX_COORD_M)
    """line/grid/v: distance between neighbouring slots (along an arm for a v), metres."""
    columns: Count | None = Field(default=None, ge=1, le=MAX_DRONES)
    """grid: number of columns (default: ceil(sqrt(n)))."""
    center_m: Vec2 = (0.0, 0.0)
    """Centre of the generated shape in the mission frame, metres."""
    rotation_deg: Real = Field(default=0.0, ge=-360, le=360)
    """Counter-clockwise rotation of the generated shape about its centre, degrees. At 0 a triangle or
    circle has a vertex due south of the centre (the paper's (0, -5))."""
    assignment: Literal["fixed", "optimal"] = "fixed"
    """How drones get slots: ``fixed`` (drone i gets slot i) or ``optimal`` (minimum total start-to-slot
    distance, Hungarian algorithm)."""

    @model_validator(mode="after")
    def _one_source(self) -> FormationSpec:
        if (self.targets_m is None) == (self.shape is None):
            raise ValueError("give exactly one of targets_m or shape")
        if self.shape in ("triangle", "circle"):
            if (self.circumradius_m is None) == (self.side_m is None):
                raise ValueError(f"shape {self.shape!r} needs exactly one of circumradius_m or side_m")
        if self.shape in ("line", "grid", "v") and self.spacing_m is None:
            raise ValueError(f"shape {self.shape!r} needs spacing_m")
        return self


class FormationPhase(FormationSpec):
    """One formation of a sequence (``formations:``): a formation, and how long to hold it once reached."""

    hold_s: Real = Field(default=0.0, ge=0, le=MAX_HOLD_S)
    """Once this formation is reached (the mission's success rule: every drone within the final threshold for
    ``training.success_hold_s``), the drones hold their positions this long before the next formation's targets
    are given, seconds of vehicle time. The last formation ends the flight as a single ``formation:`` does: ``fly``
    holds it ``max(hold_s, --hold-s)`` and lands."""
    assignment: Literal["fixed", "optimal"] = "optimal"
    """How drones get this formation's slots when it starts: ``optimal`` (the default here: minimum total distance
    from where the drones are at that moment, Hungarian algorithm) or ``fixed`` (drone i gets slot i). The first
    formation is assigned from the mission's starts, as a single ``formation:`` is."""


class Bounds(Frozen):
    """An axis-aligned rectangle in the mission frame."""

    x_min_m: Coord = -10.0
    """West edge, metres."""
    x_max_m: Coord = 10.0
    """East edge, metres."""
    y_min_m: Coord = -10.0
    """South edge, metres."""
    y_max_m: Coord = 10.0
    """North edge, metres."""

    @model_validator(mode="after")
    def _ordered(self) -> Bounds:
        if not (self.x_min_m < self.x_max_m and self.y_min_m < self.y_max_m):
            raise ValueError("need x_min_m < x_max_m and y_min_m < y_max_m")
        return self

    def contains(self, xy_m: Vec2, margin_m: float = 0.0) -> bool:
        """Whether a point lies inside the rectangle shrunk by ``margin_m``."""
        x, y = xy_m
        return (
            self.x_min_m + margin_m <= x <= self.x_max_m - margin_m
            and self.y_min_m + margin_m <= y <= self.y_max_m - margin_m
        )

    def as_array(self) -> np.ndarray:
        """``[[x_min, y_min], [x_max, y_max]]`` as float64, shape (2, 2)."""
        return np.array([[self.x_min_m, self.y_min_m], [self.x_max_m, self.y_max_m]], dtype=np.float64)


class ArenaSpec(Bounds):
    """The area the drones may use: the boundary penalty, and the default geofence."""

    terminate_on_exit: Flag = False
    """End the episode (as terminated) when a drone leaves the arena, besides the penalty."""


class RandomizationSpec(Frozen):
    """Domain randomization of the surrogate during training: every training env draws its own dynamics from
    these ranges at each of its episode starts, and its observations get Gaussian noise. Off by default (each
    range ``None``: the ``dynamics:`` value itself). See docs/surrogate.md."""

    max_accel_m_s2: tuple[Accel, Accel] | None = None
    """Range (low, high) of ``max_accel_m_s2``, m/s^2."""
    time_constant_s: tuple[TimeConstant, TimeConstant] | None = None
    """Range of ``time_constant_s`` (the guided model's accel / jerk), seconds."""
    delay_s: tuple[Delay, Delay] | None = None
    """Range of ``delay_s``, seconds."""
    obs_noise_m: Real = Field(default=0.0, ge=0, le=MAX_NOISE)
    """Standard deviation of the noise added to observed positions (dx, dy), metres (GPS/EKF jitter)."""
    obs_noise_m_s: Real = Field(default=0.0, ge=0, le=MAX_NOISE)
    """Standard deviation of the noise added to observed velocities, m/s."""

    @model_validator(mode="after")
    def _ranges(self) -> RandomizationSpec:
        for name in ("max_accel_m_s2", "time_constant_s", "delay_s"):
            r = getattr(self, name)
            if r is not None and not r[0] <= r[1]:
                raise ValueError(f"{name} must be a range [low, high] with low <= high, got {list(r)}")
        return self

    @property
    def active(self) -> bool:
        """Whether anything is randomized."""
        return (any(getattr(self, n) is not None for n in ("max_accel_m_s2", "time_constant_s", "delay_s"))
                or self.obs_noise_m > 0 or self.obs_noise_m_s > 0)


class DynamicsSpec(Frozen):
    """The surrogate's model of ArduCopter's GUIDED velocity loop (fitted by ``swarmctl sitl-identify``).

    The defaults are ``sitl-identify``'s fit of a stock ArduCopter V4.7.0-dev SITL (git 90700977, default
    parameters, speedup 4; docs/surrogate.md): acceleration 2.54 m/s^2 (WPNAV_ACCEL 250 cm/s^2), time
    constant 0.46 s (accel / PSC_JERK_XY 5 m/s^3 = 0.5 s), delay 0.19 s."""

    model: Literal["guided", "lag"] = "guided"
    """``guided``: ArduCopter's position-controller shaping of a velocity target (square-root controller,
    acceleration and jerk limits, acceleration as state) behind a command delay; ``lag``: an
    acceleration-limited first-order lag (the first wave's model). docs/surrogate.md has both."""
    max_speed_m_s: Real = Field(default=2.0, gt=0, le=MAX_SPEED_M_S)
    """Horizontal speed at action magnitude 1 per axis (the action is scaled by this), and the speed cap. The
    surrogate also caps at ``safety.max_speed_m_s``, as the flight's clamp does."""
    max_accel_m_s2: Real = Field(default=2.54, gt=0, le=MAX_ACCEL_M_S2)
    """Acceleration limit of the velocity loop, m/s^2 (ArduCopter: ``WPNAV_ACCEL`` / ``WP_ACC``)."""
    time_constant_s: Real = Field(default=0.46, ge=TIME_CONSTANT_RANGE_S[0], le=TIME_CONSTANT_RANGE_S[1])
    """``lag``: time constant of the first-order lag. ``guided``: the shaping's time constant ``accel / jerk``
    (ArduCopter: ``WPNAV_ACCEL / PSC_JERK_XY``), so the jerk limit is ``max_accel_m_s2 / time_constant_s``."""
    delay_s: Real = Field(default=0.19, ge=0, le=MAX_DELAY_S)
    """Time from sending a velocity command to the copter acting on it, seconds (link, scheduling and
    telemetry latency, as ``sitl-identify`` measures it from setpoint to telemetry)."""
    substeps: Count = Field(default=4, ge=1, le=100)
    """Integration substeps per control period."""
    randomize: RandomizationSpec = Field(default_factory=RandomizationSpec)
    """Domain randomization for training (off by default)."""


class RewardSpec(Frozen):
    """Coefficients of the paper's shaped reward table. The paper gives no values; these are swarmctl's own."""

    c1: Real = Field(default=0.1, ge=0, le=MAX_REWARD)
    """Target distance term: reward -c1 * (|dx| + |dy|) per step (metres)."""
    c2: Real = Field(default=2.0, ge=0, le=MAX_REWARD)
    """Collision term slope (a magnitude): for s2 < d_ij < s1 each drone of the pair gets -c2 * (s1 - d_ij).
    The paper's Eq. 1 writes c2 * (s1 - d_ij); with c2 >= 0 that is a penalty only if applied with a minus."""
    s1_m: Real = Field(default=1.5, gt=0, le=MAX_SEPARATION_M)
    """Distance at which pairwise repulsion starts, metres."""
    s2_m: Real = Field(default=0.5, gt=0, le=MAX_SEPARATION_M)
    """Collision distance, metres: d_ij <= s2 is a crash and terminates the episode."""
    r_crash: Real = Field(default=50.0, ge=0, le=MAX_REWARD)
    """Crash penalty (subtracted), per drone of the colliding pair."""
    r_done: Real = Field(default=20.0, ge=0, le=MAX_REWARD)
    """Formation success bonus, per drone inside d_done (d_done is the curriculum stage's threshold)."""
    r_bound: Real = Field(default=5.0, ge=0, le=MAX_REWARD)
    """Boundary penalty (subtracted) per step a drone is outside the arena."""
    near_radius_m: Real | None = Field(default=None, gt=0, le=MAX_COORD_M)
    """Radius of the 'near target' zone for the near term; None means the stage's d_done."""
    near_enter: Real = Field(default=1.0, ge=-MAX_REWARD, le=MAX_REWARD)
    """Near term: reward on the step a drone enters the near zone."""
    near_stay: Real = Field(default=0.2, ge=-MAX_REWARD, le=MAX_REWARD)
    """Near term: reward per step a drone stays inside the near zone."""
    near_leave: Real = Field(default=-1.0, ge=-MAX_REWARD, le=MAX_REWARD)
    """Near term: reward on the step a drone leaves the near zone (negative)."""
    progress_improving: Real = Field(default=0.05, ge=-MAX_REWARD, le=MAX_REWARD)
    """Progress term: reward when the distance to target shrank this step."""
    progress_worsening: Real = Field(default=-0.05, ge=-MAX_REWARD, le=MAX_REWARD)
    """Progress term: reward when the distance to target grew this step (negative)."""
    c_settle: Real = Field(default=0.0, ge=0, le=MAX_REWARD)
    """Settle term (swarmctl's addition; 0, the paper, turns it off): reward -c_settle * speed (m/s) per step
    while a drone is within the stage's d_done, so arriving slowly and staying put pays."""
    c_precision: Real = Field(default=0.0, ge=0, le=MAX_REWARD)
    """Precision term (swarmctl's addition; 0, the paper, turns it off): reward -c_precision * distance to the
    target (metres) per step while a drone is within the stage's d_done, so the done bonus pays more at the
    target than at the radius's edge and an overshoot inside the radius costs something."""
    c_arrival: Real = Field(default=0.0, ge=0, le=MAX_REWARD)
    """Arrival term (swarmctl's addition; 0, the paper, turns it off): reward -c_arrival * speed (m/s) on the
    step a drone enters the stage's d_done, so arriving slowly pays."""
    settle_radius_m: Real | None = Field(default=None, gt=0, le=MAX_COORD_M)
    """Radius inside which the settle, precision, arrival and command terms apply, metres (swarmctl's addition);
    None means the stage's d_done. A fixed radius (the last stage's) keeps the early, wide stages' terms
    from outweighing the done bonus (with d_done 3 m, ``c_precision`` 10 costs up to 30 per step)."""
    c_command: Real = Field(default=0.0, ge=0, le=MAX_REWARD)
    """Command term (swarmctl's addition; 0, the paper, turns it off): reward -c_command * |a|^2 per step while
    a drone is within the stage's d_done, ``a`` its normalized action (in [-1, 1] per axis; 1 is
    ``dynamics.max_speed_m_s``), so commanding a stop inside the radius pays, not full-speed corrections."""
    c_shield: Real = Field(default=0.0, ge=0, le=MAX_REWARD)
    """Shield term (swarmctl's addition; 0, the paper, turns it off): reward -c_shield per step for each drone whose
    command the separation or geofence shield changed in that step, so the policy learns not to lean on the
    shield. Needs ``training.shielded: true`` (only a shielded training world reports what its shields did)."""

    @model_validator(mode="after")
    def _distances(self) -> RewardSpec:
        if not self.s2_m < self.s1_m:
            raise ValueError(f"need s2_m < s1_m (collision inside repulsion), got s2_m={self.s2_m}, s1_m={self.s1_m}")
        return self


class StageSpec(Frozen):
    """One curriculum stage."""

    threshold_m: Real = Field(gt=0, le=MAX_COORD_M)
    """Success radius d_done of this stage, metres: every drone within it at once is a success."""
    max_episodes: Count = Field(default=600, ge=1, le=MAX_EPISODES)
    """Episodes after which the stage ends even if it has not converged (recorded as not converged)."""
    success_window: Count = Field(default=20, ge=1, le=MAX_EPISODES)
    """Episodes in the sliding window the promotion rule looks at."""
    promote_success_rate: Real = Field(default=0.9, gt=0, le=1)
    """Promote when the success rate over the window reaches this. The last stage's is also the mission's bar for
    a GO from ``swarmctl eval`` (docs/training.md)."""
    min_episodes: Count = Field(default=0, ge=0, le=MAX_EPISODES)
    """Episodes the stage runs at least before it may end as converged (swarmctl's addition; 0, the paper: it
    ends as soon as the promotion rule holds); at ``max_episodes`` it ends anyway. On the last stage, it keeps training
    once the formation is reached, so that what only pays after arriving (settling) is learnt too."""


class CurriculumSpec(Frozen):
    """Algorithm 1's curriculum: stages of shrinking success radius, each warm-started from the last."""

    stages: list[StageSpec] = Field(
        default_factory=lambda: [StageSpec(threshold_m=3.0), StageSpec(threshold_m=2.0), StageSpec(threshold_m=1.0)],
        min_length=1,
        max_length=MAX_STAGES,
    )
    """The stages, loosest first. The last stage's threshold is the mission's final success radius."""
    warmup_episodes: Count = Field(default=10, ge=0, le=MAX_EPISODES)
    """Episodes at the start of every stage with exploration noise and no network updates."""

    @model_validator(mode="after")
    def _decreasing(self) -> CurriculumSpec:
        t = [s.threshold_m for s in self.stages]
        if any(b >= a for a, b in zip(t, t[1:], strict=False)):
            raise ValueError(f"stage thresholds must strictly decrease, got {t}")
        return self

    @property
    def thresholds_m(self) -> list[float]:
        """Every stage's success radius, loosest first."""
        return [s.threshold_m for s in self.stages]


class NoiseSpec(Frozen):
    """Exploration noise on the actions during training."""

    kind: Literal["gaussian", "ou"] = "gaussian"
    """Gaussian (independent per step) or Ornstein-Uhlenbeck (correlated) noise."""
    sigma_start: Real = Field(default=0.3, ge=0, le=MAX_SIGMA)
    """Noise standard deviation at the start of each stage (action units, actions are in [-1, 1])."""
    sigma_end: Real = Field(default=0.05, ge=0, le=MAX_SIGMA)
    """Noise standard deviation at the end of the decay."""
    decay_episodes: Count = Field(default=50, ge=1, le=MAX_EPISODES)
    """Episodes over which sigma decays linearly from sigma_start to sigma_end, per stage (swarmctl's default 50:
    promotion is judged on these noisy episodes, so the noise must be small by then; docs/results.md)."""
    ou_theta: Real = Field(default=0.15, ge=0, le=1)
    """OU mean-reversion rate (per step), ``kind: ou`` only."""


class TrainingSpec(Frozen):
    """MADDPG hyperparameters (the paper's table as defaults), network sizes and collection."""

    batch_size: Count = Field(default=64, ge=1, le=MAX_BATCH)
    """Minibatch size per update."""
    lr_actor: Real = Field(default=5e-4, gt=0, le=1)
    """Actor learning rate (Adam)."""
    lr_critic: Real = Field(default=1e-3, gt=0, le=1)
    """Critic learning rate (Adam)."""
    gamma: Real = Field(default=0.85, gt=0, lt=1)
    """Discount factor."""
    buffer_size: Count = Field(default=15000, ge=1, le=MAX_TRANSITIONS)
    """Replay buffer capacity, in joint transitions."""
    tau: Real = Field(default=0.005, gt=0, le=1)
    """Soft target-network update rate."""
    actor_hidden: list[Width] = Field(default_factory=lambda: [64, 32, 16], min_length=1, max_length=MAX_LAYERS)
    """Actor hidden layer widths (the paper: [obs, 64, 32, 16, 2])."""
    critic_hidden: list[Width] = Field(default_factory=lambda: [64, 32, 32], min_length=1, max_length=MAX_LAYERS)
    """Critic hidden layer widths (the paper: [joint obs + joint action, 64, 32, 32, 1])."""
    network: NetworkKind = "mlp"
    """``mlp``: one MLP per drone (the paper; actors ``[obs, *actor_hidden, 2]``, critics ``[joint obs + joint
    action, *critic_hidden, 1]``), tied to the drone count. ``deepsets``: one actor shared by every drone and one
    shared critic, both pooling over the neighbour slots (``phi_hidden``, then ``actor_hidden`` / ``critic_hidden``
    on [own, pooled]); their size does not depend on the drone count, so the policy flies any N. Needs
    ``observation: neighbours``."""
    phi_hidden: list[Width] = Field(default_factory=lambda: [64, 64], min_length=1, max_length=MAX_LAYERS)
    """``deepsets`` only: the per-neighbour encoder's layer widths (ReLU after each); its last width is pooled
    by a masked mean and a masked max."""
    noise: NoiseSpec = Field(default_factory=NoiseSpec)
    """Exploration noise."""
    max_steps_per_episode: Count = Field(default=100, ge=1, le=MAX_STEPS)
    """Time limit: an episode is truncated after this many control periods."""
    success_hold_s: Real = Field(default=0.0, ge=0, le=MAX_HOLD_S)
    """A training episode succeeds (and ends) once every drone has been within the stage's threshold for this
    long without a break, seconds of vehicle time. 0 (the paper): at the first step they all are. A hold time
    teaches the policy to arrive and stay, not to fly through the formation."""
    success_truncates: Flag = False
    """A success ends a training episode as the time limit does, not as a terminal state: the learner
    bootstraps through the formation's last state, so the formation is worth what holding it would earn
    (swarmctl's addition; false, the paper: a success is terminal, worth nothing after it, so with a done bonus
    per step inside the radius, completing the hold forfeits the bonuses that breaking it would keep)."""
    seed: Count = Field(default=0, ge=0, le=MAX_SEED)
    """Seed for networks, noise, starts and sampling."""
    num_envs: Count = Field(default=8, ge=1, le=MAX_ENVS)
    """Surrogate envs collected from in parallel (swarmctl's default 8: measured in docs/results.md)."""
    updates_per_step: Real = Field(default=2.0, gt=0, le=1000)
    """Gradient updates per batched env step (fractions allowed); with ``num_envs`` E the update-to-data ratio
    is ``updates_per_step / E`` updates per transition (default 2/8 = 0.25, swarmctl's own)."""
    actor_preact_l2: Real = Field(default=1e-3, ge=0, le=1000)
    """Actor regulariser: this times the mean squared pre-tanh output is added to each actor's loss (as in
    OpenAI's MADDPG code); it keeps the tanh out of saturation. 0 disables it. swarmctl's own default."""
    target_noise_std: Real = Field(default=0.0, ge=0, le=1)
    """Target policy smoothing (TD3, Fujimoto et al. 2018; swarmctl's addition, 0 = off, the paper): the TD
    target's next actions are the target actors' plus Gaussian noise of this standard deviation (in normalized
    action units), clipped to +-``target_noise_clip``, then to [-1, 1]. The critic then values a small region
    of actions rather than one point, and the actors cannot exploit a narrow peak of it (docs/training.md,
    "Target policy smoothing")."""
    target_noise_clip: Real = Field(default=0.5, gt=0, le=2)
    """Bound on each component of the target policy smoothing noise (TD3's 0.5); used only with
    ``target_noise_std`` > 0."""
    caps_temporal: Real = Field(default=0.0, ge=0, le=1000)
    """CAPS's temporal smoothness (Mysore et al. 2021; swarmctl's addition, 0 = off, the paper): each actor's
    loss gains this times the mean distance between its actions in consecutive observations,
    ``|mu_i(o_i) - mu_i(o'_i)|``, so it cannot flip its command from one control period to the next
    (docs/training.md, "Smooth actors")."""
    caps_spatial: Real = Field(default=0.0, ge=0, le=1000)
    """CAPS's spatial smoothness (0 = off): each actor's loss gains this times the mean distance between its
    actions in an observation and in the same observation plus Gaussian noise of ``caps_sigma``, so similar
    states get similar commands: no bang-bang switch across the target."""
    caps_sigma: Real = Field(default=0.1, gt=0, le=10)
    """The spatial term's observation noise, standard deviation in the observation's own units (metres, m/s,
    normalized commands); used only with ``caps_spatial`` > 0."""
    bc_weight: Real = Field(default=0.0, ge=0, le=1000)
    """Settling by demonstration (swarmctl's addition, 0 = off, the paper): each actor's loss gains this times
    the mean |Q| of its critic times the mean squared gap between its action and the braked P-controller's
    (``swarmctl.sim.brake``: P-control toward the drone's own target, its approach capped at a speed it can
    still stop from), on the samples whose drone is within ``bc_radius_m`` of its target. The |Q| scale is
    TD3+BC's (Fujimoto and Gu 2021), so the weight means the same whatever the reward's size. The demonstrator
    needs only the drone's own [dx, dy, vx, vy]; the learner still routes (and crosses) by its critic
    (docs/training.md, "Settling by demonstration")."""
    bc_radius_m: Real | None = Field(default=None, gt=0, le=MAX_COORD_M)
    """The demonstration applies to samples whose drone is closer than this to its target, metres; None: to
    every sample."""
    bc_kp_per_s: Real = Field(default=1.0, gt=0, le=100)
    """The demonstrator's P gain, 1/s (commanded speed = gain * distance, until max speed)."""
    bc_brake_accel_m_s2: Real = Field(default=2.0, gt=0, le=100)
    """The deceleration the demonstrator's approach brake plans with, m/s^2."""
    bc_brake_lag_s: Real = Field(default=0.5, ge=0, le=10)
    """The time the demonstrator's brake assumes the drone keeps going before it decelerates, seconds."""
    bc_shield_weight: Real = Field(default=0.0, ge=0, le=1000)
    """Learning the shields' corrections (swarmctl's addition, 0 = off, the paper): on the training samples where
    the flight's monitor changed a drone's command beyond its speed clamp (the separation or geofence shield, the
    deadlock breaker, avoidance), the actor is pulled toward the command the monitor sent instead, with this
    weight in the demonstration term's form (TD3+BC: times its critic's mean |Q|; on those samples it replaces
    the braked P-controller's target). A policy that has learned it asks for what the shields let through, so
    they need not act. Needs ``training.shielded: true``, and with ``bc_shield_target: sent`` also
    ``observation_last_command: true`` (the sent command is read back from the next observation).
    docs/training.md, "The shield count"."""
    bc_shield_slowdowns_only: Flag = True
    """With ``bc_shield_weight``: demonstrate only the corrections that slowed a command along its own direction
    (the separation shield's scaling); false: every correction, stops and turns (the deadlock breaker, the
    geofence's projection) included."""
    bc_shield_target: Literal["sent", "policy", "closing"] = "sent"
    """With ``bc_shield_weight``, which correction is taught. ``sent``: the command the monitor sent for the
    exploring (noisy) action the step took, read back from the next observation. ``policy``: what the monitor
    would have sent for the actors' own noise-free actions in that state, worked out as the step is collected
    (so a drone is not taught to slow down only because its neighbour's exploration noise pushed it closer);
    ``closing``: the same corrections, but the command taught is the noise-free action with only its part toward
    the drone's nearest neighbour cut by the shield's factor (times ``bc_shield_margin``), its part across kept,
    so a slowed drone learns to step aside rather than to wait. ``policy`` and ``closing`` need
    ``training.shielded`` only."""
    bc_shield_margin: Real = Field(default=1.0, gt=0, le=1)
    """With ``bc_shield_weight``: the taught command is this fraction of the corrected one (below 1 leaves a margin,
    so that the flight's shield need not act on a policy that has learned it)."""
    learning_starts: Count = Field(default=256, ge=0, le=MAX_TRANSITIONS)
    """Transitions in the buffer before the first update."""
    starts: StartMode = "fixed"
    """Episode start positions: the mission's ``start_m`` (fixed), those plus uniform jitter, or random."""
    start_jitter_m: Real = Field(default=0.5, ge=0, le=MAX_JITTER_M)
    """Half-width of the uniform jitter added to each start, metres (``starts: jitter``)."""
    shielded: Flag = False
    """Train through the flight's speed clamp and shields (swarmctl's addition; false, the paper: training flies
    the raw commands): every training and policy-check step's command goes through
    ``swarmctl.safety.shielded.ShieldedWorld`` built from ``safety:``, exactly as ``swarmctl eval`` and ``fly``
    send it, so the policy learns under the limits a flight imposes (docs/training.md, "Training through the
    shields")."""


class SafetySpec(Frozen):
    """Limits the flight runtime's safety monitor enforces (see docs/safety.md)."""

    min_separation_m: Real = Field(default=1.0, gt=0, le=MAX_SEPARATION_M)
    """The separation shield slows or stops any pair predicted to come closer than this, metres."""
    max_speed_m_s: Real = Field(default=2.0, gt=0, le=MAX_SPEED_M_S)
    """Commanded horizontal speed is clamped to this, m/s."""
    geofence: Bounds | None = None
    """Horizontal geofence in the mission frame; None means the arena."""
    telemetry_timeout_s: Real = Field(default=1.0, gt=0, le=MAX_TELEMETRY_TIMEOUT_S)
    """Telemetry older than this (any drone) makes all drones hold, seconds."""
    hold_grace_s: Real = Field(default=5.0, ge=0, le=MAX_GRACE_S)
    """After a hold caused by stale telemetry or a lost link, land after this many seconds, seconds."""
    on_drone_lost: Literal["land", "reform"] = "land"
    """What ``fly`` does when one drone stays lost (stale telemetry or a lost link, that drone only) for
    ``hold_grace_s``: ``land`` every drone (they all held meanwhile), or ``reform``: land that drone (or leave it
    to its own failsafe if it does not answer) and re-form the formation with the others, keeping its fall zone
    clear (docs/safety.md, "Losing a drone"). A second loss, or two at once, lands every drone either way. Only
    policies that fly any number of drones (greedy, orca, zero, a shared deep-sets policy) can ``reform``; ``fly`` refuses the others before it
    connects."""
    fall_zone_m: Real = Field(default=2.0, gt=0, le=MAX_SEPARATION_M)
    """``on_drone_lost: reform``: radius of the circle about the lost drone's last known position that stays
    clear: no target inside it, and the shield keeps every other drone out of it, metres."""
    deadlock_breaker: Literal["off", "right_hand"] = "off"
    """What the monitor does about drones the separation shield keeps holding: ``off`` (they stay held, a deadlock)
    or ``right_hand``: a drone the separation shield has held for ``breaker_stall_s`` turns round the neighbour
    blocking it, to the right (every drone the same way, so a head-on pair passes left side to left side) unless the
    pair already leans left, by the least turn that heads it away from its near neighbours (or, with none, waits).
    The turn still goes through the geofence and separation shields (docs/safety.md, "The deadlock breaker")."""
    breaker_stall_s: Real = Field(default=2.0, gt=0, le=MAX_GRACE_S)
    """``deadlock_breaker``: how long the separation shield must have held a drone, without a break, before the
    breaker turns it, seconds of vehicle time."""
    breaker_speed_m_s: Real = Field(default=1.0, gt=0, le=MAX_SPEED_M_S)
    """``deadlock_breaker``: the least speed of a turned command, m/s (a slower one is sped up to this; the speed
    clamp still applies)."""
    avoidance: Literal["off", "orca"] = "off"
    """swarmctl's addition (``off``: the commands go to the breaker and shields as the policy sent them). ``orca``:
    after the speed clamp, each drone's command is replaced by the velocity that ORCA (reciprocal velocity
    obstacles, ``swarmctl.sim.orca``, with the ``--policy orca`` baseline's radius, horizon and look-ahead) picks
    closest to it from every drone's position and velocity, so a crowd's commands already give way to each
    other; the breaker and the geofence and separation shields then judge them as any command. It runs in
    ``fly``, the live world, the onboard agent and every shielded surrogate evaluation, and in training only with
    ``training.shielded``. Its changes are not shield interventions (docs/safety.md, "Avoidance")."""


class TelemetrySpec(Frozen):
    """MQTT telemetry and operator commands (see docs/mqtt.md). ``--mqtt`` and ``$SWARMCTL_MQTT_URL`` win
    over ``mqtt_url``."""

    mqtt_url: str | None = None
    """Broker URL, ``mqtt://user@host:1883/prefix`` or ``mqtts://...``; None means no telemetry unless
    ``--mqtt`` or ``$SWARMCTL_MQTT_URL`` is given. Keep passwords out of mission files: a URL with a user
    and no password takes ``$SWARMCTL_MQTT_PASSWORD``."""
    rate_hz: Real = Field(default=5.0, gt=0, le=100)
    """Per-drone state and swarm status are published at most this often, messages per second."""
    queue_size: Count = Field(default=1000, ge=1, le=MAX_QUEUE)
    """Publisher queue bound; when full the oldest message is dropped (and counted)."""
    command_window_s: Real = Field(default=10.0, gt=0, le=MAX_COMMAND_WINDOW_S)
    """Operator commands signed longer ago than this (or this far in the future) are refused, seconds."""

    @model_validator(mode="after")
    def _url_scheme(self) -> TelemetrySpec:
        if self.mqtt_url is not None and not self.mqtt_url.startswith(("mqtt://", "mqtts://")):
            raise ValueError("mqtt_url must start with mqtt:// or mqtts://")
        return self


TaskShape = Literal["circle", "line", "grid", "v", "random"]
TaskStarts = Literal["random", "rows", "line", "swap"]
TaskSpacing = Annotated[float, Strict(), Gt(0), Le(MAX_COORD_M)]
"""A task's neighbour spacing, metres (a range's end)."""
TaskRotation = Annotated[float, Strict(), Ge(-360), Le(360)]
"""A task's rotation, degrees (a range's end)."""
TASK_SHAPES: tuple[TaskShape, ...] = ("circle", "line", "grid", "v", "random")
TASK_STARTS: tuple[TaskStarts, ...] = ("random", "rows")


class TaskSpec(Frozen):
    """A family of formation tasks (swarmctl's addition): every training episode round draws one.

    A drawn task has ``drones`` drones (uniform over the list), a ``shapes`` shape (uniform), a slot spacing
    uniform in ``spacing_m``, a rotation uniform in ``rotation_deg``, a start layout uniform over ``starts``,
    and its slots assigned by ``assignment``; it is centred on the arena's centre. See docs/training.md.
    """

    drones: list[Annotated[int, Strict(), Ge(2), Le(MAX_DRONES)]] = Field(min_length=1, max_length=64)
    """Drone counts to draw from (uniformly), e.g. ``[3, 4, 5, 6, 8]``."""
    shapes: list[TaskShape] = Field(default_factory=lambda: list(TASK_SHAPES), min_length=1, max_length=5)
    """Shapes to draw from (uniformly): ``circle`` (regular polygon, side = spacing), ``line``, ``grid``
    (row-major, ceil(sqrt(n)) columns), ``v`` (two arms at +-``v_angle_deg`` from the apex, opening north),
    ``random`` (points in a disc, pairwise at least the spacing apart)."""
    spacing_m: tuple[TaskSpacing, TaskSpacing] = Field(default=(2.5, 4.0))
    """Range [low, high] of the distance between neighbouring slots, metres (drawn uniformly)."""
    rotation_deg: tuple[TaskRotation, TaskRotation] = Field(default=(0.0, 360.0))
    """Range [low, high] of the shape's counter-clockwise rotation, degrees (drawn uniformly)."""
    v_angle_deg: Real = Field(default=35.0, gt=0, lt=90)
    """``v``: each arm's angle from the V's axis, degrees."""
    starts: list[TaskStarts] = Field(default_factory=lambda: list(TASK_STARTS), min_length=1, max_length=4)
    """Start layouts to draw from (uniformly): ``random`` (uniform in ``start_box_m`` about the centre, pairwise
    at least ``start_spacing_m`` apart), ``rows`` (two rows, ``start_spacing_m`` apart, in random order),
    ``line`` (one row), ``swap`` (each drone starts at its own slot mirrored through the slots' centre and keeps
    that slot whatever ``assignment`` says, so every path crosses the centre: on a circle, the antipodal swap of
    ``missions/hard/``)."""
    start_box_m: Real = Field(default=16.0, gt=0, le=2 * MAX_COORD_M)
    """``random`` starts: the side of the square they are drawn in, metres, centred on the arena's centre."""
    start_spacing_m: Real = Field(default=2.5, gt=0, le=MAX_COORD_M)
    """The least distance between two starts, metres (and the row spacing of ``rows`` and ``line``)."""
    assignment: Literal["fixed", "optimal"] = "optimal"
    """How drones get slots: ``optimal`` (minimum total start-to-slot distance, Hungarian) or ``fixed``."""
    fixed_fraction: Real = Field(default=0.0, ge=0, le=1)
    """With ``assignment: optimal``: the share of tasks drawn with a random fixed assignment instead (drones in
    random order to the slots, so paths may cross, as in the paper's triangle). 0: every task optimal."""

    @model_validator(mode="after")
    def _ranges(self) -> TaskSpec:
        for name in ("spacing_m", "rotation_deg"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"{name} is [{lo}, {hi}]: the low end is above the high end")
        return self


class Mission(Frozen):
    """A formation mission: the swarm, where it must go, and how to train and fly it."""

    name: str = Field(min_length=1)
    """Short name, used for run directories and logs."""
    origin: Origin = Field(default_factory=lambda: Origin(lat_deg=-35.363262, lon_deg=149.165237, alt_m=584.0))
    """Geodetic origin of the mission frame (default: ArduPilot's SITL home at CMAC, Canberra)."""
    altitude_m: Real = Field(default=5.0, gt=0, le=MAX_ALTITUDE_M)
    """Fixed flight altitude of the 2-D formation plane, metres above the origin."""
    control_period_s: Real = Field(default=0.3, ge=CONTROL_PERIOD_RANGE_S[0], le=CONTROL_PERIOD_RANGE_S[1])
    """One policy step, seconds of vehicle time (the paper: 0.3 s)."""
    drones: list[DroneSpec] = Field(min_length=1, max_length=MAX_DRONES)
    """The drones, one entry each; drone i has MAVLink sysid i+1 and agent name uav_i."""
    formation: FormationSpec | None = None
    """The target formation. Exactly one of ``formation`` and ``formations``."""
    formations: list[FormationPhase] | None = Field(default=None, min_length=1, max_length=MAX_STAGES)
    """Formations flown one after the other (docs/flying.md, "Formation sequences"): each is reached, held for its
    ``hold_s``, and the next one's slots are then assigned from where the drones are. Exactly one of
    ``formation`` and ``formations``."""
    arena: ArenaSpec = Field(default_factory=ArenaSpec)
    """The allowed area (boundary penalty, default geofence)."""
    dynamics: DynamicsSpec = Field(default_factory=DynamicsSpec)
    """The surrogate's velocity-loop model."""
    reward: RewardSpec = Field(default_factory=RewardSpec)
    """Reward coefficients."""
    curriculum: CurriculumSpec = Field(default_factory=CurriculumSpec)
    """Curriculum stages."""
    training: TrainingSpec = Field(default_factory=TrainingSpec)
    """MADDPG hyperparameters."""
    observation: ObservationMode = "joint"
    """What each actor sees: ``joint`` (all drones' [dx, dy, vx, vy], the paper), ``local`` (own 4-D only;
    such a drone cannot see the others, so it cannot learn avoidance), or ``relative`` (own 4-D plus the
    other drones' relative positions and velocities), or ``neighbours`` (own 4-D plus the
    ``observation_neighbours`` nearest drones' relative positions and velocities, nearest first, with a valid
    flag per slot: a size that does not depend on the drone count; swarmctl's addition)."""
    observation_neighbours: Count = Field(default=6, ge=1, le=MAX_NEIGHBOURS)
    """Neighbour slots K of the ``neighbours`` observation (unused by the other modes). With fewer than K other
    drones the empty slots are zeros with a valid flag of 0."""
    observation_last_command: Flag = False
    """swarmctl's addition (false: the paper's observation): each actor also sees the last velocity command sent
    to the drones it observes (normalized as actions), the command still in flight behind the autopilot's delay,
    and the critic sees every drone's. ``fly`` feeds the command it last sent, after the safety monitor."""
    task: TaskSpec | None = None
    """A task family to train over instead of this one formation (swarmctl's addition; see ``TaskSpec``): every
    training round draws a drone count, shape, size, rotation and start layout. ``drones`` and ``formation``
    stay the mission's own task (what ``eval``, ``sim`` and ``fly`` use). Needs ``training.network: deepsets``."""
    safety: SafetySpec = Field(default_factory=SafetySpec)
    """Flight safety limits."""
    telemetry: TelemetrySpec = Field(default_factory=TelemetrySpec)
    """MQTT telemetry and operator commands."""

    @model_validator(mode="after")
    def _cross_checks(self) -> Mission:
        n = len(self.drones)
        if (self.formation is None) == (self.formations is None):
            raise ValueError("give exactly one of formation (one formation) or formations (a sequence of them)")
        for i, d in enumerate(self.drones):
            if not self.arena.contains(d.start_m):
                raise ValueError(f"drones[{i}].start_m {list(d.start_m)} is outside the arena")
        starts = np.asarray([d.start_m for d in self.drones], dtype=np.float64)
        for name, f in zip(self.phase_fields, self.phases, strict=True):
            self._check_formation(name, f, n, starts)
        if n > 1:
            s = np.linalg.norm(starts[:, None] - starts[None], axis=-1)
            s[np.diag_indices(n)] = np.inf
            if s.min() <= self.reward.s2_m:
                i, j = map(int, np.unravel_index(np.argmin(s), s.shape))
                raise ValueError(f"drones[{i}] and drones[{j}] start {s.min():.3f} m apart, inside reward.s2_m")
        if self.reward.c_shield > 0 and not self.training.shielded:
            raise ValueError(f"reward.c_shield {self.reward.c_shield:g} needs training.shielded: true (it penalizes "
                             "the shields' interventions, which only a shielded training world has)")
        if (self.training.bc_shield_weight > 0 and self.training.bc_shield_target != "sent"
                and not self.training.shielded):
            raise ValueError(f"training.bc_shield_weight {self.training.bc_shield_weight:g} with bc_shield_target: "
                             f"{self.training.bc_shield_target} needs training.shielded: true (it learns what the "
                             "shields would send)")
        if (self.training.bc_shield_weight > 0 and self.training.bc_shield_target == "sent"
                and not (self.training.shielded and self.observation_last_command)):
            raise ValueError(f"training.bc_shield_weight {self.training.bc_shield_weight:g} needs training.shielded: "
                             "true and observation_last_command: true (it learns from the commands the shields sent, "
                             "read back from the next observation)")
        if self.task is not None and self.training.network != "deepsets":
            raise ValueError("a task: family needs training.network: deepsets (one policy for every drone count)")
        if self.training.network == "deepsets" and self.observation != "neighbours":
            raise ValueError(f"training.network 'deepsets' needs observation: neighbours, the mission has "
                             f"{self.observation!r}")
        return self

    def _check_formation(self, name: str, f: FormationSpec, n: int, starts: np.ndarray) -> None:
        """One formation's slots fit the swarm: one per drone, inside the arena, farther apart than s2."""
        if f.targets_m is not None and len(f.targets_m) != n:
            raise ValueError(f"{name}.targets_m has {len(f.targets_m)} points but there are {n} drones")
        if f.shape == "triangle" and n != 3:
            raise ValueError(f"{name}.shape 'triangle' needs 3 drones, the mission has {n}")
        targets = resolve_targets(f, starts)
        for i, t in enumerate(targets):
            if not self.arena.contains((float(t[0]), float(t[1]))):
                raise ValueError(f"{name} target {i} {t.round(3).tolist()} is outside the arena")
        if n > 1:
            d = np.linalg.norm(targets[:, None] - targets[None], axis=-1)
            d[np.diag_indices(n)] = np.inf
            if d.min() <= self.reward.s2_m:
                i, j = map(int, np.unravel_index(np.argmin(d), d.shape))
                raise ValueError(
                    f"{name} slots {i} and {j} are {d.min():.3f} m apart, not farther than "
                    f"reward.s2_m={self.reward.s2_m} (the collision distance)"
                )

    @property
    def phases(self) -> tuple[FormationSpec, ...]:
        """The formations in flying order: ``formations``, or the one ``formation``."""
        if self.formations is not None:
            return tuple(self.formations)
        assert self.formation is not None  # the validator: exactly one of the two
        return (self.formation,)

    @property
    def phase_fields(self) -> tuple[str, ...]:
        """Each phase's field path in the mission file (``formation``, or ``formations[k]``), for messages."""
        if self.formations is None:
            return ("formation",)
        return tuple(f"formations[{k}]" for k in range(len(self.formations)))

    @property
    def phase_hold_s(self) -> tuple[float, ...]:
        """Each phase's hold once reached, seconds (0 for a single ``formation``)."""
        return tuple(float(getattr(f, "hold_s", 0.0)) for f in self.phases)

    @property
    def is_sequence(self) -> bool:
        """Whether the mission flies more than one formation."""
        return len(self.phases) > 1

    @property
    def n_drones(self) -> int:
        """Number of drones A."""
        return len(self.drones)

    @property
    def agent_names(self) -> list[str]:
        """``uav_0 .. uav_{A-1}``."""
        return [f"uav_{i}" for i in range(self.n_drones)]

    @cached_property
    def starts_m(self) -> np.ndarray:
        """Start positions, float64, shape (A, 2)."""
        a = np.asarray([d.start_m for d in self.drones], dtype=np.float64)
        a.setflags(write=False)
        return a

    @cached_property
    def targets_m(self) -> np.ndarray:
        """Target of each drone after slot assignment (the first formation's, from the starts), float64, shape
        (A, 2)."""
        a = resolve_targets(self.phases[0], self.starts_m)
        a.setflags(write=False)
        return a

    @property
    def formation_hold_steps(self) -> int:
        """Control periods in a row every drone must be within the final threshold for the formation to count
        as reached (``training.success_hold_s``, at least 1). Training episodes, evaluation and ``fly`` share it."""
        return max(1, math.ceil(round(self.training.success_hold_s / self.control_period_s, 9)))

    @property
    def final_threshold_m(self) -> float:
        """The last curriculum stage's success radius: the mission's definition of success."""
        return self.curriculum.stages[-1].threshold_m

    @property
    def geofence(self) -> Bounds:
        """The safety geofence: ``safety.geofence``, or the arena."""
        return self.safety.geofence or Bounds(**self.arena.model_dump(exclude={"terminate_on_exit"}))

    def fingerprint(self) -> str:
        """SHA-256 (hex, 16 chars) of the whole resolved mission, defaults included. Runs and checkpoints
        record it; compatibility checks use the observation layout, not this."""
        payload = self.model_dump(mode="json")
        for path, default in ADDED_AT_DEFAULT:  # added later: at their default the fingerprint stays what it was
            *parents, key = path.split(".")
            sections: list[dict] = [payload]
            for name in parents:  # "stages[]" is every element of the list "stages"
                items = [sec.get(name.removesuffix("[]")) for sec in sections]
                if name.endswith("[]"):
                    sections = [el for item in items if isinstance(item, list) for el in item if isinstance(el, dict)]
                else:
                    sections = [item for item in items if isinstance(item, dict)]
            for section in sections:
                if key in section and section[key] == default:
                    del section[key]
        blob = json.dumps(payload, sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]
