"""Issue #15, problem 4: every command's ``--help`` follows docs/cli.md. The walk starts from the Typer app's
registered commands, so a command added later is checked without being listed here."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
import typer
import typer.main
from typer.core import TyperArgument, TyperOption
from typer.testing import CliRunner

from swarmctl.cli.app import app

ROOT = Path(__file__).resolve().parents[2]
CLI_DOC = (ROOT / "docs" / "cli.md").read_text()
runner = CliRunner()

ENUMERATED = {"--starts", "--eval-starts", "--backend", "--after-formation", "--end", "--shape", "--assignment"}
"""Options that take one of a fixed set of words, wherever they appear."""
OPEN_VALUES = {("sitl-fetch", "--version")}
"""Options whose help lists some words but that take others too (a pinned release such as stable-4.6.3)."""
DURATION_WORDS = re.compile(r"\bseconds?\b|timeout|\bwait|duration|delay|grace|\bhold\b", re.IGNORECASE)


def _commands() -> list[tuple[list[str], Any]]:
    out: list[tuple[list[str], Any]] = []

    def walk(cmd: Any, path: list[str]) -> None:
        out.append((path, cmd))
        for name, sub in sorted(getattr(cmd, "commands", {}).items()):
            walk(sub, [*path, name])

    walk(typer.main.get_command(app), [])
    return out


COMMANDS = _commands()
LEAVES = [(p, c) for p, c in COMMANDS if p and not getattr(c, "commands", None)]


def _help(path: list[str]) -> str:
    r = runner.invoke(app, [*path, "--help"], env={"COLUMNS": "200"})
    assert r.exit_code == 0, r.output
    return r.output


def _params(cmd: Any) -> list[Any]:
    ctx = typer.Context(cmd, info_name=cmd.name)
    return cmd.get_params(ctx)


def test_the_walk_finds_every_command() -> None:
    names = {" ".join(p) for p, _ in LEAVES}
    assert {"sim", "train", "eval", "fly", "monitor", "mqtt-command", "sitl-up", "mission validate"} <= names
    assert len(names) >= 20


@pytest.mark.parametrize(("path", "cmd"), COMMANDS, ids=[" ".join(p) or "swarmctl" for p, _ in COMMANDS])
def test_flags_show_as_flags_and_usage_lines_name_arguments(path: list[str], cmd: Any) -> None:
    text = _help(path)
    assert "<bool>" not in text  # `--yes -y <bool>`, `--help <bool>`
    usage = next(line for line in text.splitlines() if "Usage:" in line)
    assert not re.search(r"\{\w+\}", usage), usage  # `{mission}`
    for p in _params(cmd):
        if isinstance(p, TyperArgument):
            assert re.search(rf"\b{re.escape(p.display_name_raw)}\b", usage), (usage, p.name)
            assert p.display_name_raw == p.name.upper(), p.name


@pytest.mark.parametrize(("path", "cmd"), LEAVES, ids=[" ".join(p) for p, _ in LEAVES])
def test_enumerated_options_list_their_choices(path: list[str], cmd: Any) -> None:
    text = " ".join(_help(path).replace("│", " ").split())
    for p in _params(cmd):
        long = ([o for o in p.opts if o.startswith("--")] or [p.name])[0]
        desc = p.type_descriptor
        hand_listed = re.match(r"^[a-z]+(, [a-z]+)*,? or [a-z]+\b", (p.help or "").strip())
        if (long in ENUMERATED or hand_listed) and (path[-1], long) not in OPEN_VALUES:
            assert desc.is_choice, f"{' '.join(path)} {long}: an enumerated value must be a choice, not {desc}"
        if desc.is_choice:
            choices = "|".join(str(getattr(c, "value", c)) for c in desc.choices)
            assert f"<{choices}>" in text, f"{' '.join(path)} {long} does not list <{choices}>"


@pytest.mark.parametrize(("path", "cmd"), LEAVES, ids=[" ".join(p) for p, _ in LEAVES])
def test_durations_end_in_s_and_the_mission_is_positional(path: list[str], cmd: Any) -> None:
    wrong = []
    for p in _params(cmd):
        if not isinstance(p, TyperOption) or p.is_flag:
            continue
        long = [o for o in p.opts if o.startswith("--")]
        if "--mission" in long:
            wrong.append("the mission is a positional MISSION, not --mission")
        number = p.type_descriptor.annotation in (float, int, float | None, int | None)
        if number and long and DURATION_WORDS.search(f"{long[0]} {p.help or ''}") and not long[0].endswith("-s"):
            wrong.append(f"{long[0]} is a duration: name it {long[0]}-s")
    args = [p for p in _params(cmd) if isinstance(p, TyperArgument)]
    if any(a.name == "mission" for a in args) and args[0].name != "mission":
        wrong.append("MISSION comes first")
    assert not wrong, f"swarmctl {' '.join(path)}: {'; '.join(wrong)}"


@pytest.mark.parametrize(("path", "cmd"), LEAVES, ids=[" ".join(p) for p, _ in LEAVES])
def test_every_command_is_documented_in_docs_cli_md(path: list[str], cmd: Any) -> None:
    assert f"`swarmctl {' '.join(path)}" in CLI_DOC, f"docs/cli.md does not list swarmctl {' '.join(path)}"


def test_a_mistyped_choice_gets_did_you_mean() -> None:
    r = runner.invoke(app, ["eval", str(ROOT / "missions" / "triangle.yaml"), "--policy", "greedy",
                            "--starts", "jiter"], env={"COLUMNS": "200"})
    assert r.exit_code == 2
    assert "'jiter' is not one of 'fixed', 'jitter', 'random'. (did you mean `jitter`?)" in r.output
    r = runner.invoke(app, ["fly", str(ROOT / "missions" / "triangle.yaml"), "--end", "xyz"], env={"COLUMNS": "200"})
    assert r.exit_code == 2 and "did you mean" not in r.output  # nothing close: no guess


def test_the_walk_catches_what_it_guards() -> None:
    """The checks above, run against a command written the way main's were, fail."""
    bad = typer.Typer()

    @bad.command()
    def old(mission: Path, starts: str = "jitter", duration: float = 0.0, yes: bool = False) -> None:
        """A command in the old grammar."""

    cmd = typer.main.get_command(bad)
    params = {p.name: p for p in _params(cmd)}
    assert not params["starts"].type_descriptor.is_choice  # test_enumerated_options_list_their_choices fails
    help_text = runner.invoke(bad, ["--help"], env={"COLUMNS": "200"}).output
    assert "<bool>" in help_text and "{mission}" in help_text  # the stock rendering this CLI replaces
