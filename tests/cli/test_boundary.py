"""The CLI boundary: help text reflow (the error path is pinned by every command's tests)."""

from __future__ import annotations

from typer.testing import CliRunner

from swarmctl.cli.app import app
from swarmctl.cli.boundary import reflow_help


def test_reflow_joins_plain_paragraphs_and_keeps_lists() -> None:
    doc = """First line
    goes on.

    Second paragraph
    wraps here.

    - a list item
    - another
    """
    assert reflow_help(doc) == "First line goes on.\n\nSecond paragraph wraps here.\n\n- a list item\n- another"
    assert reflow_help(None) is None


def test_train_help_has_no_source_line_breaks_inside_a_paragraph() -> None:
    r = CliRunner().invoke(app, ["train", "--help"], env={"COLUMNS": "200"})
    assert r.exit_code == 0
    text = r.output
    assert "a checkpoint at each stage end" in text  # was broken after "at" in the source
    assert "--backend sitl --init C fine-tunes C on the live swarm" in text
