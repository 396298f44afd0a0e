"""User-fixable error conditions.

Every error a user can fix is a ``SwarmctlError`` subclass with its own exit code. The CLI's single error
boundary (``swarmctl.cli.boundary``) prints the message and hint as one plain block on stderr and exits with
``exit_code``; any other exception is a bug and keeps its traceback. Library code never prints or exits.
"""

from __future__ import annotations

from typing import ClassVar


class SwarmctlError(Exception):
    """A condition the user can fix; the CLI prints it without a traceback."""

    exit_code: ClassVar[int] = 1

    def __init__(self, message: str, *, hint: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.hint = hint

    def __str__(self) -> str:
        return self.message


class MissionError(SwarmctlError):
    """A bad mission file, checkpoint or command-line flag."""

    exit_code = 2


class MissingDependency(MissionError):
    """A command needs an optional extra that is not installed (e.g. torch: ``pip install "swarmctl[train]"``)."""


class CheckpointError(MissionError):
    """A corrupt checkpoint, or one that does not fit the mission."""


class VehicleError(SwarmctlError):
    """SITL binaries, processes, links and vehicles: missing, dead, or misbehaving."""

    exit_code = 3


class FlightAborted(SwarmctlError):
    """A safety monitor tripped (or the operator aborted); the drones were held or landed."""

    exit_code = 4


class Interrupted(SwarmctlError):
    """The user pressed Ctrl-C; whatever had to be saved or landed was."""

    exit_code = 130
