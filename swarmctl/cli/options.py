"""Options that several commands share, declared once so they read the same in every ``--help``."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal

import typer

POLICY_SPEC_HELP = "greedy, orca, zero, a policy .npz, a .pt checkpoint, or a run directory (its final.pt)"

MissionFile = Annotated[Path, typer.Argument(help="Mission YAML file.", show_default=False)]

Backend = Literal["surrogate", "sitl"]
"""Where ``train`` and ``eval`` fly: the vectorized surrogate, or a running sitl-up swarm (or real copters)."""
Starts = Literal["fixed", "jitter", "random"]
"""Start modes (``swarmctl.envs.formation.sample_starts``; docs/surrogate.md)."""
STARTS_HELP = ("fixed (the mission's starts), jitter (each +-training.start_jitter_m) or random (anywhere in the "
               "arena, each episode's first formation assigned from its own starts); default: the mission's "
               "training.starts")
SEED_HELP = "Seed of the start positions (default: training.seed + 1000, as train's final evaluation)"

StartsOption = Annotated[Starts | None, typer.Option("--starts", help=f"Start positions: {STARTS_HELP}.",
                                                     show_default=False)]
SeedOption = Annotated[int | None, typer.Option("--seed", help=f"{SEED_HELP}.", show_default=False)]
LiveRunDirOption = Annotated[
    Path | None,
    typer.Option("--run-dir", help="--backend sitl: the sitl-up run directory (default: the current swarm, "
                 "else sitl-up's default)."),
]
CheckpointOption = Annotated[
    Path | None,
    typer.Option("--checkpoint", help="The same as --policy CHECKPOINT (a .pt file or a run directory).",
                 show_default=False),
]


def policy_option(default_help: str) -> object:
    """``--policy SPEC``, with what the command does without it."""
    return typer.Option("--policy", help=f"The policy: {POLICY_SPEC_HELP}. {default_help}", show_default=False)


def one_policy(policy: str | None, checkpoint: Path | None, default: str | None = None) -> str:
    """``--policy`` or its older spelling ``--checkpoint``; exactly one, or ``default``.

    Raises:
        MissionError: both given, or neither and no default.
    """
    from swarmctl.errors import MissionError

    if policy is not None and checkpoint is not None:
        raise MissionError("give one of --policy or --checkpoint, not both",
                           hint="--checkpoint C is the same as --policy C")
    spec = policy if policy is not None else (str(checkpoint) if checkpoint is not None else default)
    if spec is None:
        raise MissionError("no policy given", hint=f"pass --policy: {POLICY_SPEC_HELP}")
    return spec


MAX_WAIT_S = 3_600.0
"""Upper limit of every wall-clock timeout, wait or grace flag: an hour."""


def _num(x: float) -> str:
    return f"{x:,}" if isinstance(x, int) else f"{x:g}"


def check_number(flag: str, value: float | None, *, le: float, ge: float | None = None,
                 gt: float | None = None) -> None:
    """Refuse a numeric flag that is not finite or lies outside its range (``None``, an unset flag, passes).

    Commands call it for each numeric flag before they read or start anything, so ``--hold-s nan`` or
    ``--speedup 1e300`` is one plain error naming the flag, never a value that reaches a vehicle.

    Raises:
        MissionError: naming the flag, the value and the range.
    """
    from swarmctl.errors import MissionError

    if value is None:
        return
    lo = f"{_num(gt)} < " if gt is not None else (f"{_num(ge)} <= " if ge is not None else "")
    hint = f"give {flag} a number with {lo}x <= {_num(le)}"
    if not math.isfinite(value):
        raise MissionError(f"{flag} must be a finite number, got {value}", hint=hint)
    if gt is not None and not value > gt:
        raise MissionError(f"{flag} must be > {_num(gt)}, got {_num(value)}", hint=hint)
    if ge is not None and not value >= ge:
        raise MissionError(f"{flag} must be >= {_num(ge)}, got {_num(value)}", hint=hint)
    if not value <= le:
        raise MissionError(f"{flag} must be <= {_num(le)}, got {_num(value)}", hint=hint)


def directory_option(path: Path, flag: str) -> Path:
    """``path`` as given to ``flag`` (e.g. ``--out``), if it is a directory or could be created as one.

    Raises:
        MissionError: ``path``, or the nearest of its parents that exists, is not a directory (exit 2).
    """
    from swarmctl.errors import MissionError

    for p in (path, *path.absolute().parents):
        if p.exists():
            if not p.is_dir():
                what = "is a file, not a directory" if p == path else f"cannot be created: {p} is not a directory"
                raise MissionError(f"{flag} {path} {what}", hint=f"pass {flag} a directory (a missing one is created)")
            break
    return path
