"""Sweep test fixtures: one local Ray per test module (Ray takes seconds to start)."""

from __future__ import annotations

import os

import pytest


@pytest.fixture(scope="module")
def local_ray():
    """A 2-CPU local Ray for the module (``run_sweep`` uses a Ray this process already runs, and leaves it)."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        yield ray
    finally:
        ray.shutdown()
