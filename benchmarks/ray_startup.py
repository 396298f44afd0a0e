"""Ray's fixed cost on this machine: import, a local ``ray.init`` as ``swarmctl sweep`` makes it, the first tasks, shutdown.

    .venv/bin/python benchmarks/ray_startup.py [--repeat 3]

Each repeat runs in a fresh Python process (a second ``ray.init`` in one process would find Ray's modules
already imported) and prints one JSON line: ``import_s`` (``import ray``), ``init_s`` (``ray.init`` with every core,
no dashboard, as ``swarmctl.sweep.run.run_sweep`` starts a local Ray), ``first_tasks_s`` (one trivial task per
core, which waits for the workers), ``shutdown_s``, and Ray's version and whether its ``[default]`` extra (the
dashboard's dependencies) is installed. This is the part of a sweep's wall time that does not shrink with
more cores (docs/sweeps.md, "Speed"); run it with another venv's Python to compare Ray installs, e.g. the core
package alone: ``python3 -m venv /tmp/rayv && /tmp/rayv/bin/pip install ray==2.61.0 && /tmp/rayv/bin/python
benchmarks/ray_startup.py``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

CHILD = r"""
import json, os, time, importlib.util
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
t0 = time.perf_counter()
import ray
t1 = time.perf_counter()
n = os.cpu_count() or 1
ray.init(num_cpus=n, include_dashboard=False, log_to_driver=False, configure_logging=False)
t2 = time.perf_counter()

@ray.remote(num_cpus=1)
def pid():
    return os.getpid()

ray.get([pid.remote() for _ in range(n)])
t3 = time.perf_counter()
ray.shutdown()
t4 = time.perf_counter()
print(json.dumps({"benchmark": "ray_startup", "ray": ray.__version__,
                  "default_extra": importlib.util.find_spec("aiohttp") is not None,
                  "cpus": n, "import_s": round(t1 - t0, 2), "init_s": round(t2 - t1, 2),
                  "first_tasks_s": round(t3 - t2, 2), "shutdown_s": round(t4 - t3, 2),
                  "total_s": round(t4 - t0, 2), "loadavg": [round(x, 2) for x in os.getloadavg()]}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    for _ in range(args.repeat):
        out = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, check=True,
                             env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"})
        print(out.stdout.strip().splitlines()[-1], flush=True)


if __name__ == "__main__":
    main()
