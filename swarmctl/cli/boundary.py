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


def cancel_on_stop_signals(task) -> None:  # noqa: ANN001 - an asyncio.Task
    """Ctrl-C (SIGINT) and SIGTERM cancel ``task`` once, so its ``finally`` blocks stop processes or land drones;
    later signals are ignored while that runs.

    Installed explicitly, because ``asyncio.run``'s own Ctrl-C handling is skipped when the process inherits
    SIGINT as ignored (any command started in the background by a non-interactive shell, e.g. a CI script):
    measured here, ``sitl-up`` then never stopped on SIGINT.
    """
    import asyncio
    import signal

    loop = asyncio.get_running_loop()
    fired: list[str] = []

    def on_signal(name: str) -> None:
        if not fired:
            fired.append(name)
            task.cancel()

    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, on_signal, sig.name)
