"""The CLI's one error boundary: user errors become one plain message and an exit code."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import ParamSpec, TypeVar

import typer

from swarmctl.errors import SwarmctlError

P = ParamSpec("P")
R = TypeVar("R")


def format_error(err: SwarmctlError) -> str:
    """Render a user error as the text the CLI prints (message, then an indented hint)."""
    text = f"error: {err.message}"
    if err.hint:
        text += f"\n  hint: {err.hint}"
    return text


def reports_user_errors(fn: Callable[P, R]) -> Callable[P, R]:
    """Wrap a Typer command so that a ``SwarmctlError`` prints plainly and exits with its code."""

    @functools.wraps(fn)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        try:
            return fn(*args, **kwargs)
        except SwarmctlError as err:
            print(format_error(err), file=sys.stderr)
            raise typer.Exit(err.exit_code) from None

    return wrapper
