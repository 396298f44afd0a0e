"""The CLI's rendering of core results."""

from __future__ import annotations

from pathlib import Path

from swarmctl.mission import load_mission

REPO = Path(__file__).resolve().parents[2]


def test_the_eval_table_renders_the_report() -> None:
    from rich.console import Console

    from swarmctl.cli.render import eval_table
    from swarmctl.learn.evaluate import evaluate_rollouts, rollout_surrogate
    from swarmctl.pipeline.policy import greedy_controller

    m = load_mission(REPO / "missions" / "triangle.yaml")
    rep = evaluate_rollouts(m, rollout_surrogate(m, greedy_controller(m), 4, seed=1))
    console = Console(record=True, width=100)
    console.print(eval_table(rep, "t"))
    text = console.export_text()
    assert "success rate (all within 1 m)" in text and f"{100 * rep.summary()['success_rate']:.1f} %" in text
