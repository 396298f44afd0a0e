"""The CLI's one error boundary: user errors become one plain message and an exit code."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, ParamSpec, TypeVar

import typer

from swarmctl.errors import MissingDependency, SwarmctlError

if TYPE_CHECKING:
    import asyncio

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
        except ModuleNotFoundError as err:
            missing = missing_extra(err)
            if missing is None:
                raise  # not an optional dependency: a bug, with its traceback
            print(format_error(missing), file=sys.stderr)
            raise typer.Exit(missing.exit_code) from None

    wrapper.__doc__ = reflow_help(fn.__doc__)
    return wrapper


EXTRAS = {"torch": "train", "ray": "sweep", "tensorboard": "sweep"}
"""Optional top-level packages and the extra that installs each (pyproject.toml)."""


def missing_extra(err: ModuleNotFoundError) -> MissingDependency | None:
    """The user error for an optional package that is not installed (torch: ``swarmctl[train]``), else None."""
    top = (err.name or "").split(".")[0]
    extra = EXTRAS.get(top)
    if extra is None:
        return None
    return MissingDependency(
        f"this command needs {top}, which is not installed (a torch-free install runs agent, fly, sitl-*, monitor "
        "and numpy policies only)" if top == "torch" else f"this command needs {top}, which is not installed",
        hint=f'pip install "swarmctl[{extra}]"')


def reflow_help(doc: str | None) -> str | None:
    """A command docstring with each plain paragraph on one line, so ``--help`` wraps it to the terminal
    (Typer keeps the source's line breaks after the first paragraph). Paragraphs with list items or indented
    lines are kept as written."""
    if not doc:
        return doc
    import inspect

    out = []
    for para in inspect.cleandoc(doc).split("\n\n"):
        lines = para.splitlines()
        if any(line.lstrip().startswith(("- ", "* ")) or line.startswith(" ") for line in lines):
            out.append(para)
        else:
            out.append(" ".join(line.strip() for line in lines))
    return "\n\n".join(out)


def cancel_on_stop_signals(task: asyncio.Task[Any] | None) -> None:
    """Ctrl-C (SIGINT) and SIGTERM cancel ``task`` once, so its ``finally`` blocks stop processes or land drones;
    later signals are ignored while that runs.

    Installed explicitly, because ``asyncio.run``'s own Ctrl-C handling is skipped when the process inherits
    SIGINT as ignored (any command started in the background by a non-interactive shell, e.g. a CI script):
    measured here, ``sitl-up`` then never stopped on SIGINT.
    """
    import asyncio
    import signal

    # Optional only because callers pass ``asyncio.current_task()``, which is a task inside a coroutine.
    assert task is not None, "cancel_on_stop_signals runs inside a task"
    loop = asyncio.get_running_loop()
    fired: list[str] = []

    def on_signal(name: str) -> None:
        if not fired:
            fired.append(name)
            task.cancel()

    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, on_signal, sig.name)
