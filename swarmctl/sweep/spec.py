"""Sweep files: the typed, frozen model, the one loader, and the expansion into validated trials.

A sweep file names a base mission, parameters by dotted mission path (``training.gamma``) with grid or random
values, the seeds, and what each trial runs (docs/sweeps.md). ``load_sweep`` reads it and ``expand_trials``
turns it into trials, each with its mission validated by the mission loader itself
(``swarmctl.mission.mission_from_dict``), so a sweep value that a mission would refuse is refused with the
same message, before Ray starts.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, Strict, ValidationError, field_validator, model_validator

from swarmctl.errors import MissionError
from swarmctl.mission import Mission, dump_mission, load_mission, mission_from_dict
from swarmctl.mission.load import parse_mission_yaml, read_yaml_file, validation_lines

SWEEP_HINT = "see docs/sweeps.md for every field of a sweep file"
SEED_PATHS = {"train": "training.seed", "eval": "eval.seed"}
"""Where a trial's seed goes: the mission's ``training.seed``, or the evaluation's starts seed."""
METRICS = (
    "success_rate", "time_to_formation_s", "final_rms_error_m", "min_separation_m", "min_separation_mean_m",
    "collisions", "near_misses", "boundary_exits", "in_formation_at_end_rate", "overshoot_m", "path_length_m",
    "sim_gap_rms_m", "train_episodes", "train_updates", "train_wall_s",
)
"""The metrics a trial records (those of ``swarmctl eval``'s summary, the sim gap of a live one, and the
training's counts); ``metrics:`` picks the ones the report shows."""
MAX_TRIALS = 10_000
_STAGE_METRIC = re.compile(r"^stage[1-9][0-9]?_(episodes|converged)$")


def is_metric(name: str) -> bool:
    """A metric a trial records: one of ``METRICS``, or ``stageK_episodes`` / ``stageK_converged`` (training)."""
    return name in METRICS or bool(_STAGE_METRIC.match(name))



class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True, allow_inf_nan=False)


class ParamSpec(_Frozen):
    """One swept parameter: exactly one of ``grid``, ``choice``, ``uniform``, ``log_uniform``."""

    grid: list[Any] | None = Field(default=None, min_length=1)
    """Every value, each a trial (the grid parameters' product)."""
    choice: list[Any] | None = Field(default=None, min_length=1)
    """Random: one of these per sample."""
    uniform: tuple[float, float] | None = None
    """Random: uniform in [low, high] per sample."""
    log_uniform: tuple[Annotated[float, Field(gt=0)], Annotated[float, Field(gt=0)]] | None = None
    """Random: log-uniform in [low, high] per sample (both > 0)."""

    @model_validator(mode="after")
    def _one(self) -> ParamSpec:
        given = [k for k in ("grid", "choice", "uniform", "log_uniform") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError("give exactly one of grid, choice, uniform, log_uniform"
                             + (f" (got {', '.join(given)})" if given else ""))
        for k in ("uniform", "log_uniform"):
            r = getattr(self, k)
            if r is not None and not r[0] <= r[1]:
                raise ValueError(f"{k}: low {r[0]:g} is above high {r[1]:g}")
        return self

    @property
    def random(self) -> bool:
        return self.grid is None


class TrainSpec(_Frozen):
    """``run: train``: what each trial's ``train_mission`` gets (the flags of ``swarmctl train``)."""

    episodes: Annotated[int, Strict(), Field(ge=1)] | None = None
    """Max episodes per stage (default: the mission's)."""
    curriculum: bool = True
    """False: train directly at the final threshold."""
    warmup_episodes: Annotated[int, Strict(), Field(ge=0)] | None = None
    eval_episodes: Annotated[int, Strict(), Field(ge=0)] = 200
    """Episodes of the final surrogate evaluation (its numbers are the trial's metrics)."""
    eval_starts: Literal["fixed", "jitter", "random"] | None = None
    """Starts of the final evaluation (default: the mission's ``training.starts``, as ``swarmctl train``)."""
    eval_seed: Annotated[int, Strict(), Field(ge=0)] | None = None
    """Seed of the evaluation's starts (default: the trial's seed + 1000, as ``swarmctl train``); one seed for
    every trial scores them all on the same starts."""
    eval_after_formation: Literal["hold", "policy"] = "hold"
    """hold: zero velocity once formed (as ``fly`` does); policy: keep flying it."""


class Variant(_Frozen):
    """A named set of changes made together (crossed with the grid and the seeds): mission paths, and
    ``train.FIELD`` for the training's own options (``train.curriculum: false``)."""

    name: str = Field(min_length=1, max_length=100)
    set: dict[str, Any] = Field(default_factory=dict)


class EvalSpec(_Frozen):
    """``run: eval``: evaluate one policy per trial, on the surrogate or on a swarm of its own."""

    policy: str = "greedy"
    """greedy, orca, zero, a policy .npz, a .pt checkpoint or a run directory (relative to the sweep file)."""
    backend: Literal["surrogate", "sitl"] = "sitl"
    """sitl: each trial launches its own swarm (own instance base and ports) and stops it at the end."""
    episodes: Annotated[int, Strict(), Field(ge=1)] = 4
    starts: Literal["fixed", "jitter", "random"] = "fixed"
    steps: Annotated[int, Strict(), Field(ge=1)] | None = None
    """Control periods per episode (default: the mission's ``training.max_steps_per_episode``)."""
    after_formation: Literal["hold", "policy"] = "hold"
    binary: str | None = None
    """sitl: an arducopter binary (relative to the sweep file); none: surrogate copters (swarmctl's stand-in)."""
    speedup: Annotated[float, Field(gt=0, le=100)] = 8.0
    """sitl: vehicle time runs this much faster than wall time."""
    cpus_per_trial: Annotated[float, Field(gt=0, le=1024)] | None = None
    """CPUs a trial reserves on its node (default: 1; a real-binary swarm 0.5 per drone, at least 1)."""


class SweepFile(_Frozen):
    """A sweep file (docs/sweeps.md)."""

    name: str = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
    """The sweep's name: its directory is ``runs/NAME`` unless ``--out`` says otherwise."""
    mission: str
    """The base mission file, relative to the sweep file."""
    run: Literal["train", "eval"] = "train"
    """train: train_mission, then its surrogate evaluation. eval: evaluate ``eval.policy``."""
    parameters: dict[str, ParamSpec] = Field(default_factory=dict)
    """Dotted mission path (``training.gamma``, ``formation.targets_m``) -> values."""
    variants: list[Variant] = Field(default_factory=list)
    """Named sets of changes, one trial group each (none: the base mission)."""
    seeds: list[Annotated[int, Strict(), Field(ge=0)]] = Field(default_factory=lambda: [0], min_length=1)
    """Each combination runs once per seed (``training.seed``, or the evaluation's seed)."""
    samples: Annotated[int, Strict(), Field(ge=1, le=MAX_TRIALS)] = 1
    """Draws of the random parameters (each crossed with the grid and the seeds)."""
    sample_seed: Annotated[int, Strict(), Field(ge=0)] = 0
    """Seed of those draws (the same file always gives the same trials)."""
    metrics: list[str] = Field(
        default_factory=lambda: ["success_rate", "time_to_formation_s", "final_rms_error_m"], min_length=1)
    """The metrics ``sweep-report`` tabulates and plots (every trial records all of them)."""
    train: TrainSpec = Field(default_factory=TrainSpec)
    eval: EvalSpec = Field(default_factory=EvalSpec)
    tensorboard: bool = False
    """Log every trial's training curves and evaluation to ``SWEEP_DIR/tensorboard/TRIAL``."""

    @field_validator("metrics")
    @classmethod
    def _known_metrics(cls, v: list[str]) -> list[str]:
        unknown = [m for m in v if not is_metric(m)]
        if unknown:
            raise ValueError(f"unknown metric {unknown[0]!r} (one of: {', '.join(METRICS)}, stageK_episodes, "
                             "stageK_converged)")
        return v


@dataclass(frozen=True)
class Trial:
    """One trial: its id (``trial_id``: a hash of its parameters, seed and what it runs, so a rerun finds it),
    parameters, seed, mission."""

    trial_id: str
    params: dict[str, Any]
    seed: int
    mission: Mission
    train_options: dict[str, Any] | None = None
    """``run: train``: the sweep's ``train:`` with its variant's ``train.*`` changes."""


@dataclass(frozen=True)
class Sweep:
    """A loaded sweep file: the model, where it lives, its base mission, and its trials (all validated)."""

    spec: SweepFile
    path: Path
    mission_path: Path
    trials: tuple[Trial, ...]

    @property
    def name(self) -> str:
        return self.spec.name

    def resolve(self, rel: str) -> Path:
        """A path given in the sweep file, relative to the file's directory; absolute (a Ray worker's working
        directory is not the driver's)."""
        p = Path(rel).expanduser()
        return (p if p.is_absolute() else (self.path.parent / p)).absolute()

    @property
    def policy_spec(self) -> str:
        from swarmctl.pipeline.policy import BUILTIN

        pol = self.spec.eval.policy
        return pol if pol in BUILTIN else str(self.resolve(pol))

    @property
    def binary(self) -> Path | None:
        return None if self.spec.eval.binary is None else self.resolve(self.spec.eval.binary)

    @property
    def cpus_per_trial(self) -> float:
        """What each trial reserves: 1, or for a real-binary SITL swarm 0.5 CPU per drone (at least 1)."""
        e = self.spec.eval
        if e.cpus_per_trial is not None:
            return float(e.cpus_per_trial)
        if self.spec.run == "eval" and e.backend == "sitl" and e.binary is not None:
            n = self.trials[0].mission.n_drones if self.trials else 1
            return max(1.0, 0.5 * n)
        return 1.0


def load_sweep(path: str | Path) -> Sweep:
    """Read a sweep file, its base mission, and every trial's mission, all validated.

    Raises:
        MissionError: the sweep file (invalid YAML or fields), its mission, a dotted path the mission does not
            have, a value the mission refuses (named by trial and path), or a policy that does not fit.
    """
    p = Path(path)
    text = read_yaml_file(p, "sweep", "sweeps/")
    data = parse_mission_yaml(text, source=str(p))
    if not isinstance(data, dict):
        raise MissionError(f"{p}: a sweep file must be a YAML mapping (key: value)", hint=SWEEP_HINT)
    try:
        spec = SweepFile.model_validate(data)
    except ValidationError as err:
        lines = validation_lines(err)
        body = "\n".join(f"  {line}" for line in lines)
        raise MissionError(f"{p}: {len(lines)} invalid field{'s' if len(lines) != 1 else ''}\n{body}",
                           hint=SWEEP_HINT) from None
    mp = Path(spec.mission).expanduser()
    mission_path = mp if mp.is_absolute() else p.parent / mp
    base = load_mission(mission_path)
    policy_id = _policy_identity(p, spec) if spec.run == "eval" else ""
    sweep = Sweep(spec, p, mission_path, expand_trials(spec, base, source=str(p), policy_id=policy_id))
    if spec.run == "eval":
        _check_policy(sweep)
    return sweep


def _policy_identity(path: Path, spec: SweepFile) -> str:
    """The policy spec, and the SHA-256 of its file (a run directory's ``final.pt``): part of each trial's id."""
    from swarmctl.pipeline.policy import BUILTIN

    pol = spec.eval.policy
    if pol in BUILTIN:
        return pol
    rel = Path(pol).expanduser()
    f = rel if rel.is_absolute() else path.parent / rel
    if f.is_dir():
        f = f / "final.pt"
    if not f.is_file():
        return pol  # missing: resolve_policy names it below
    h = hashlib.sha256()
    with f.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return f"{pol} sha256:{h.hexdigest()}"


def _check_policy(sweep: Sweep) -> None:
    """Resolve the policy against every distinct trial mission (a checkpoint that does not fit fails here)."""
    from swarmctl.pipeline.policy import resolve_policy

    seen: set[str] = set()
    for t in sweep.trials:
        fp = t.mission.fingerprint()
        if fp not in seen:
            seen.add(fp)
            resolve_policy(sweep.policy_spec, t.mission)


def _lookup(data: Any, dotted: str) -> tuple[bool, str]:
    """Whether ``dotted`` names a field of the resolved mission ``data``; else the message why not."""
    cur = data
    walked: list[str] = []
    for part in dotted.split("."):
        if isinstance(cur, dict):
            if part not in cur:
                where = ".".join(walked) or "the mission"
                fields = ", ".join(sorted(cur)) if cur else "none"
                return False, f"{where} has no field {part!r} (its fields: {fields})"
            cur = cur[part]
        elif isinstance(cur, list) and part.isdigit():
            if int(part) >= len(cur):
                return False, f"{'.'.join(walked)} has {len(cur)} items, there is no [{part}]"
            cur = cur[int(part)]
        else:
            return False, f"{'.'.join(walked)} is a value, not a section: it has no field {part!r}"
        walked.append(part)
    return True, ""


def _set(data: Any, dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    cur = data
    for part in parts[:-1]:
        cur = cur[int(part)] if isinstance(cur, list) else cur[part]
    last = parts[-1]
    if isinstance(cur, list):
        cur[int(last)] = value
    else:
        cur[last] = value


def trial_id(params: dict[str, Any], seed: int, config: dict[str, Any] | None = None) -> str:
    """``seedS-HASH``: a hash of the parameters, the seed and what the trial runs (``config``: its mission's
    fingerprint, its options, the policy file's hash), so the same trial has the same id in every rerun, and a
    changed sweep file (another episode budget, an edited base mission, a retrained policy) gives new ids."""
    blob = json.dumps({"params": params, "seed": seed, "config": config}, sort_keys=True, default=str)
    return f"seed{seed}-{hashlib.sha256(blob.encode()).hexdigest()[:10]}"


def _draw(spec: ParamSpec, rng: np.random.Generator) -> Any:
    if spec.choice is not None:
        v = spec.choice[int(rng.integers(len(spec.choice)))]
        return copy.deepcopy(v)
    if spec.uniform is not None:
        return float(rng.uniform(*spec.uniform))
    assert spec.log_uniform is not None
    lo, hi = spec.log_uniform
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def _check_path(resolved: dict[str, Any], dotted: str, where: str, spec: SweepFile, source: str) -> None:
    seed_path = SEED_PATHS[spec.run]
    if dotted == seed_path or dotted == "training.seed":
        raise MissionError(f"{source}: {where}: the seed is swept by `seeds:`",
                           hint=f"list the seeds under seeds: [0, 1, 2] (they set {seed_path})")
    ok, why = _lookup(resolved, dotted)
    if not ok:
        raise MissionError(f"{source}: {where}: unknown mission path: {why}",
                           hint="a parameter is a dotted path into the mission, such as training.gamma; "
                           "`swarmctl mission schema` lists every field")


def _variant_train(spec: SweepFile, v: Variant, i: int, source: str) -> dict[str, Any]:
    """The ``train:`` options with variant ``v``'s ``train.*`` changes, validated as a ``TrainSpec``."""
    changes = {k.removeprefix("train."): val for k, val in v.set.items() if k.startswith("train.")}
    if changes and spec.run != "train":
        raise MissionError(f"{source}: variants[{i}].set: train.* changes need run: train")
    try:
        return TrainSpec.model_validate({**spec.train.model_dump(), **changes}).model_dump()
    except ValidationError as err:
        lines = "; ".join(validation_lines(err))
        raise MissionError(f"{source}: variants[{i}] ({v.name}).set: train.{lines}", hint=SWEEP_HINT) from None


def expand_trials(spec: SweepFile, base: Mission, source: str = "<sweep>", policy_id: str = "") -> tuple[Trial, ...]:
    """The trials of ``spec`` over ``base``: variants x grid product x random samples x seeds, each mission
    validated.

    Raises:
        MissionError: a dotted path the mission does not have, the seed path given as a parameter, too many
            trials, or a value the mission refuses (the mission loader's message, naming trial and path).
    """
    resolved = base.model_dump(mode="json")
    for dotted in spec.parameters:
        _check_path(resolved, dotted, f"parameters.{dotted}", spec, source)
    names = [v.name for v in spec.variants]
    if len(set(names)) != len(names):
        raise MissionError(f"{source}: variants: two variants are named {next(n for n in names if names.count(n) > 1)!r}",
                           hint="give each variant its own name")
    for i, v in enumerate(spec.variants):
        for dotted in v.set:
            if not dotted.startswith("train."):
                _check_path(resolved, dotted, f"variants[{i}].set.{dotted}", spec, source)
            if dotted in spec.parameters:
                raise MissionError(f"{source}: variants[{i}].set.{dotted} is also swept under parameters:",
                                   hint="set a path in one place")
    variants: list[tuple[str | None, dict[str, Any], dict[str, Any]]] = [
        (v.name, v.set, _variant_train(spec, v, i, source)) for i, v in enumerate(spec.variants)
    ] or [(None, {}, spec.train.model_dump())]
    grid = {k: v.grid for k, v in spec.parameters.items() if v.grid is not None}
    rand = {k: v for k, v in spec.parameters.items() if v.random}
    n_combos = len(variants) * math.prod(len(g) for g in grid.values()) * (spec.samples if rand else 1)
    if n_combos * len(spec.seeds) > MAX_TRIALS:
        raise MissionError(f"{source}: {n_combos * len(spec.seeds):,} trials; a sweep has at most {MAX_TRIALS:,}",
                           hint="fewer variants, grid values, samples or seeds")
    rng = np.random.default_rng(spec.sample_seed)
    draws = [{k: _draw(v, rng) for k, v in rand.items()} for _ in range(spec.samples if rand else 1)]
    trials: list[Trial] = []
    seen: set[str] = set()
    for vname, vset, train_opts in variants:
        for combo in itertools.product(*grid.values()):
            for draw in draws:
                swept = {**dict(zip(grid, combo, strict=True)), **draw}
                params: dict[str, Any] = {} if vname is None else {"variant": vname}
                params.update({k: swept[k] for k in spec.parameters})  # file order
                data = copy.deepcopy(resolved)
                for k, val in [*vset.items(), *swept.items()]:
                    if not k.startswith("train."):
                        _set(data, k, copy.deepcopy(val))
                for seed in spec.seeds:
                    if spec.run == "train":
                        data_s = copy.deepcopy(data)
                        _set(data_s, "training.seed", seed)
                    else:
                        data_s = data
                    desc = ", ".join(f"{k}={val!r}" for k, val in params.items()) or "the base mission"
                    mission = mission_from_dict(data_s, source=f"{source}: trial ({desc}, seed {seed})")
                    config = {"mission": mission.fingerprint(), "run": spec.run,
                              "options": train_opts if spec.run == "train" else spec.eval.model_dump(),
                              "policy": policy_id}
                    tid = trial_id(params, seed, config)
                    if tid in seen:
                        continue  # the same values twice in a grid: one trial
                    seen.add(tid)
                    trials.append(Trial(tid, params, seed, mission, train_opts))
    return tuple(trials)


def trial_mission_yaml(trial: Trial) -> str:
    """The trial's resolved mission, as ``train_mission`` writes it into the trial directory."""
    return dump_mission(trial.mission)
