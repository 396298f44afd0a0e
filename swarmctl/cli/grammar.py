"""How every command's ``--help`` and usage errors read: one grammar for the whole CLI (docs/cli.md).

Typer's own rendering shows a ``<bool>`` placeholder after every flag (``--yes -y <bool>``, ``--help <bool>``)
and writes a required argument as ``{mission}`` in the usage line. The command and group classes here draw
flags as flags and arguments as ``MISSION`` / ``[MISSION]``, and add "did you mean" to a mistyped choice.
``app.py`` gives every registered command and group these classes, so a new command follows the grammar
without doing anything.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

import typer
from typer.core import TyperArgument, TyperCommand, TyperGroup, TyperOption

_NOT_ONE_OF = re.compile(r"(?P<value>'(?:[^'\\]|\\.)*'|\"(?:[^\"\\]|\\.)*\") is not one of ")


def _choices(param: Any) -> list[str]:
    desc = getattr(param, "type_descriptor", None)
    if desc is None or not desc.is_choice or not desc.choices:
        return []
    return [str(getattr(c, "value", c)) for c in desc.choices]


def _tidy(params: Sequence[Any]) -> None:
    """Flags get an empty type column; arguments show as their upper-case name."""
    for p in params:
        if isinstance(p, TyperOption) and (p.is_flag or p.count) and p.metavar is None:
            p.metavar = ""  # Typer draws the metavar instead of <bool>; empty draws nothing
        elif isinstance(p, TyperArgument) and p.metavar is None and p.name:
            p.metavar = p.name.upper()


def _usage_pieces(cmd: typer.core.TyperCommand | TyperGroup, ctx: Any) -> list[str]:
    pieces: list[str] = [cmd.options_metavar] if cmd.options_metavar else []
    for p in cmd.get_params(ctx):
        if isinstance(p, TyperArgument):
            name = p.display_name_raw + ("..." if p.nargs != 1 else "")
            pieces.append(name if p.required else f"[{name}]")
        else:
            pieces.extend(p.get_usage_pieces(ctx))
    return pieces


def _suggest(err: typer.BadParameter) -> None:
    """Append "did you mean" to a bad choice's message, in place."""
    from swarmctl.mission.load import did_you_mean  # the mission loader's rule; imported only on an error

    choices = _choices(err.param)
    match = _NOT_ONE_OF.search(err.message or "")
    if not choices or match is None:
        return
    word = match.group("value")[1:-1]
    err.message = f"{err.message.rstrip()}{did_you_mean(word, choices)}"


class SwarmctlCommand(TyperCommand):
    """A Typer command drawn in the swarmctl grammar."""

    def get_params(self, ctx: Any) -> list[Any]:
        params = super().get_params(ctx)
        _tidy(params)
        return params

    def collect_usage_pieces(self, ctx: Any) -> list[str]:
        return _usage_pieces(self, ctx)

    def parse_args(self, ctx: Any, args: list[str]) -> list[str]:
        try:
            return super().parse_args(ctx, args)
        except typer.BadParameter as err:
            _suggest(err)
            raise


class SwarmctlGroup(TyperGroup):
    """A Typer group drawn in the swarmctl grammar."""

    def get_params(self, ctx: Any) -> list[Any]:
        params = super().get_params(ctx)
        _tidy(params)
        return params

    def collect_usage_pieces(self, ctx: Any) -> list[str]:
        return [*_usage_pieces(self, ctx), self.subcommand_metavar]


def apply_grammar(app: typer.Typer) -> None:
    """Give every command registered on ``app`` (and on its sub-apps) the swarmctl classes."""
    for info in app.registered_commands:
        if info.cls in (None, TyperCommand):
            info.cls = SwarmctlCommand
    for group in app.registered_groups:
        if group.typer_instance is not None:
            if not isinstance(group.cls, type) or group.cls is TyperGroup:
                group.cls = SwarmctlGroup
            apply_grammar(group.typer_instance)
