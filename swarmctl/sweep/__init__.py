"""Sweeps: many trainings or evaluations of one mission, varied by dotted path, run on Ray (docs/sweeps.md).

``load_sweep`` (``spec``) validates a sweep file and every trial's mission; ``run_sweep`` (``run``) runs the
trials not yet done as Ray tasks through the library core; ``report`` summarises ``results.jsonl``.
"""
