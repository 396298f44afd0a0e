"""``swarmctl sitl-fetch``: download (or check) ArduPilot's publicly built ArduCopter SITL binary.

``RichDownloadProgress`` is the progress bar other SITL commands (``sitl-up``) pass to ``resolve_binary``.
"""

from __future__ import annotations

from pathlib import Path
from types import TracebackType
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    DownloadColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeRemainingColumn,
    TransferSpeedColumn,
)

from swarmctl.cli.boundary import reports_user_errors
from swarmctl.cli.options import MAX_WAIT_S, check_number


class RichDownloadProgress:
    """A rich progress bar on stderr, one row per file; silent when stderr is not a terminal.

    Use as a context manager around ``resolve_binary``/``fetch_binary`` and pass it as ``progress``.
    """

    def __init__(self, console: Console | None = None) -> None:
        self._console = console if console is not None else Console(stderr=True)
        self._progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            DownloadColumn(),
            TransferSpeedColumn(),
            TimeRemainingColumn(),
            console=self._console,
            disable=not self._console.is_terminal,
            transient=True,
        )
        self._task: TaskID | None = None

    def __enter__(self) -> RichDownloadProgress:
        self._progress.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._progress.stop()

    def begin(self, label: str, total_bytes: int | None) -> None:
        self._task = self._progress.add_task(label, total=total_bytes)

    def advance(self, n_bytes: int) -> None:
        if self._task is not None:
            self._progress.advance(self._task, n_bytes)

    def end(self) -> None:
        self._task = None


@reports_user_errors
def sitl_fetch(
    version: Annotated[
        str, typer.Option("--version", help="stable, beta, latest, or a pinned release such as stable-4.6.3.")
    ] = "stable",
    base_url: Annotated[
        str | None,
        typer.Option(
            help="Firmware server (or mirror; file:// works). Default: $SWARMCTL_SITL_BASE_URL, "
            "else https://firmware.ardupilot.org.",
            show_default=False,
        ),
    ] = None,
    params_base_url: Annotated[
        str | None,
        typer.Option(
            help="Raw-file base of ArduPilot's source repository, for copter.parm. Default: "
            "$SWARMCTL_SITL_PARAMS_BASE_URL, else https://raw.githubusercontent.com/ArduPilot/ardupilot.",
            show_default=False,
        ),
    ] = None,
    cache_dir: Annotated[
        Path | None,
        typer.Option(
            help="swarmctl's cache root; files go in DIR/sitl/<version>/<board>/. Default: $SWARMCTL_CACHE_DIR, "
            "else $XDG_CACHE_HOME/swarmctl, else ~/.cache/swarmctl.",
            show_default=False,
        ),
    ] = None,
    force: Annotated[
        bool, typer.Option("--force", help="Download again even if the cache holds this version.")
    ] = False,
    timeout_s: Annotated[
        float, typer.Option("--timeout-s", help="Network timeout per connect and read.")
    ] = 30.0,
) -> None:
    """Download ArduPilot's publicly built ArduCopter SITL and its default parameters into the cache.

    With a cached copy, only verify its SHA-256 checksums. `sitl-up` uses the cached copy unless --binary or
    SWARMCTL_SITL_BINARY names another (docs/sitl-binaries.md).
    """
    from swarmctl.sitl.binaries import fetch_binary

    check_number("--timeout-s", timeout_s, gt=0, le=MAX_WAIT_S)
    with RichDownloadProgress() as progress:
        resolved = fetch_binary(
            version,
            force=force,
            base_url=base_url,
            params_base_url=params_base_url,
            cache_dir=cache_dir,
            progress=progress,
            timeout_s=timeout_s,
        )
    how = "downloaded" if resolved.source == "download" else "cached, checksums verified"
    typer.echo(f"ok  {resolved.describe()}: {how}")
    typer.echo(f"  firmware: {resolved.firmware_version}")
    typer.echo(f"  binary:   {resolved.path}")
    typer.echo(f"  sha256:   {resolved.sha256}")
    typer.echo(f"  defaults: {resolved.defaults_parm_path}")
    typer.echo(f"  manifest: {resolved.manifest_path}")


def register(app: typer.Typer) -> None:
    """Add ``sitl-fetch`` to the root app."""
    app.command("sitl-fetch")(sitl_fetch)
