"""Options that several commands share, declared once so they read the same in every ``--help``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

POLICY_SPEC_HELP = "greedy, zero, a policy .npz, a .pt checkpoint, or a run directory (its final.pt)"

MissionFile = Annotated[Path, typer.Argument(help="Mission YAML file.", show_default=False)]
LiveRunDirOption = Annotated[
    Path | None,
    typer.Option("--run-dir", help="--backend sitl: the sitl-up run directory (default: sitl-up's)."),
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
