"""Benchmark: the per-control-step cost of the policy for a whole swarm, torch-free, on one core.

    .venv/bin/python benchmarks/policy_latency.py [--drones N] [--policy PATH.npz] [--steps 20000] [--repeats 3]

The swarm flies ``--drones N`` drones (default 3; with ``--policy``, the policy's own count) on the N-drone circle
mission of ``benchmarks/sim_throughput.py`` (``circle_mission``). Without ``--policy`` the policy is the paper's
MLP at N drones: the joint observation (4N inputs), ``[4N, 64, 32, 16, 2]``, random weights (latency does not
depend on the values), written to a temporary ``.npz`` and loaded like any other. ``--policy`` takes any ``.npz``
that ``swarmctl.fly.policy`` loads; the mission takes the policy's observation layout from its metadata.

Prints one JSON line per measurement (``us_per_step``: the best of ``--repeats`` runs, wall clock;
``cpu_us_per_step``: the best by this process's CPU time, what a step costs when it is not waiting for a core):

- ``impl: numpy, path: control_step`` - what ``fly`` calls once per control period: the observation from the
  swarm's positions and velocities, then every drone's actor (``ResolvedPolicy.for_flight().act``), E = 1.
- ``impl: numpy, path: actor`` - ``NumpyPolicy.act`` alone on a prepared observation, for 1 and 8 swarms.
- ``impl: greedy, path: control_step`` - the classical baseline through the same call.
- ``impl: safety_monitor, path: control_step`` - the monitor ``fly`` runs on the proposal each period
  (``swarmctl.safety.rules.evaluate``: clamp, geofence and separation shields over all pairs), with the drones
  at their starts (3 m apart) and random commands, so the shields have pairs to act on; then the same with
  ``safety.avoidance: orca`` (``"avoidance": "orca"`` in the line).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one thread, before numpy loads its BLAS

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from swarmctl.fly.policy import NumpyPolicy  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from sim_throughput import circle_mission  # noqa: E402


def _paper_policy(num_drones: int = 3) -> NumpyPolicy:
    rng = np.random.default_rng(0)
    sizes = [4 * num_drones, 64, 32, 16, 2]
    layers = [
        (
            rng.normal(scale=1 / np.sqrt(i), size=(num_drones, i, o)).astype(np.float32),
            np.zeros((num_drones, o), np.float32),
        )
        for i, o in zip(sizes[:-1], sizes[1:], strict=True)
    ]
    meta = {
        "observation_mode": "joint",
        "observation_last_command": False,
        "num_drones": num_drones,
        "obs_dim": sizes[0],
        "max_speed_m_s": 2.0,
        "actor_sizes": sizes,
    }
    return NumpyPolicy(layers, meta)


def best_us(run: Callable[[], object], steps: int, repeats: int) -> tuple[list[float], list[float]]:
    """Microseconds per call of ``run`` over ``steps`` calls, ``repeats`` times: (wall, CPU) lists."""
    for _ in range(min(200, steps)):
        run()
    wall, cpu = [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        for _ in range(steps):
            run()
        wall.append((time.perf_counter() - w0) / steps * 1e6)
        cpu.append((time.process_time() - c0) / steps * 1e6)
    return wall, cpu


def emit(impl: str, path: str, swarms: int, drones: int, wall: list[float], cpu: list[float], **extra: object) -> None:
    print(json.dumps({
        "benchmark": "policy_latency",
        "impl": impl,
        "path": path,
        "swarms": swarms,
        "drones": drones,
        **extra,
        "us_per_step": round(min(wall), 2),
        "us_per_step_all": [round(v, 2) for v in wall],
        "cpu_us_per_step": round(min(cpu), 2),
        "threads": 1,
        "numpy": np.__version__,
        "cpu": platform.processor() or platform.machine(),
    }), flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", help="a policy .npz that swarmctl.fly.policy loads (default: the paper MLP at "
                    "--drones drones, random weights)")
    ap.add_argument("--drones", type=int, default=None, metavar="N",
                    help="drones in the swarm (default: the policy's, or 3)")
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    if args.drones is not None and args.drones < 1:
        ap.error("--drones must be at least 1")

    from swarmctl.errors import SwarmctlError

    try:
        run(args)
    except SwarmctlError as err:  # a policy that does not load or fit: say why, no traceback
        print(f"error: {err}" + (f"\nhint: {err.hint}" if err.hint else ""), file=sys.stderr)
        return err.exit_code
    return 0


def run(args: argparse.Namespace) -> None:
    from swarmctl.mission import load_mission
    from swarmctl.pipeline.policy import resolve_policy
    from swarmctl.safety.rules import MonitorState, SafetyParams, SwarmSnapshot, evaluate

    with tempfile.TemporaryDirectory() as tmp:
        if args.policy:
            path = Path(args.policy)
            pol = NumpyPolicy.load(path)
        else:
            pol = _paper_policy(args.drones or 3)
            path = pol.save(Path(tmp) / "paper.npz")
        meta = pol.metadata
        n = args.drones or int(meta.get("num_drones") or 3)
        base = load_mission(ROOT / "missions" / "triangle.yaml")
        m = circle_mission(base, n).model_copy(update={
            "observation": meta.get("observation_mode", base.observation),
            "observation_last_command": bool(meta.get("observation_last_command", False)),
            **({"observation_neighbours": int(meta["observation_neighbours"])} if "observation_neighbours" in meta
               else {}),
        })
        label = {"policy": str(path) if args.policy else "paper MLP, random weights", "actor": meta.get("actor_sizes"),
                 "observation": m.observation, "last_command": m.observation_last_command}
        rng = np.random.default_rng(1)
        pos = np.asarray(m.starts_m, dtype=np.float64) + rng.normal(0.0, 0.1, (n, 2))
        vel = rng.uniform(-1.0, 1.0, (n, 2))
        last = rng.uniform(-1.0, 1.0, (n, 2))

        resolved = resolve_policy(path, m).for_flight()
        if m.observation_last_command:
            def step() -> object:
                return resolved.act(pos, vel, last)
        else:
            def step() -> object:
                return resolved.act(pos, vel)
        emit("numpy", "control_step", 1, n, *best_us(step, args.steps, args.repeats), **label)
        # a shared (deepsets) actor flies any count: time it at the swarm's; a per-drone MLP at its own
        na = n if meta.get("network") == "deepsets" else pol.num_drones
        for e in (1, 8):
            obs = rng.normal(size=(e, na, pol.obs_dim)).astype(np.float32)
            emit("numpy", "actor", e, na, *best_us(lambda o=obs: pol.act(o), args.steps, args.repeats), **label)

    greedy = resolve_policy("greedy", m).for_flight()
    emit("greedy", "control_step", 1, n, *best_us(lambda: greedy.act(pos, vel), args.steps, args.repeats))

    params = SafetyParams.from_mission(m)
    snap = SwarmSnapshot(pos, vel, np.zeros(n), np.ones(n, dtype=bool))
    proposed = rng.uniform(-1.0, 1.0, (n, 2)) * m.dynamics.max_speed_m_s
    state = MonitorState(last_cmd_m_s=last * m.dynamics.max_speed_m_s)
    verdict, _ = evaluate(state, snap, proposed, 0.0, params)
    emit("safety_monitor", "control_step", 1, n,
         *best_us(lambda: evaluate(state, snap, proposed, 0.0, params), max(10, args.steps // 20), args.repeats),
         state="drones at their starts (3 m grid), random commands",
         action=verdict.action.name, trips=sorted({t.monitor for t in verdict.trips}),
         separation_trips=sum(t.monitor == "separation" for t in verdict.trips))
    # the same with safety.avoidance: orca (ORCA's half-planes and LP for every drone before the breaker and shields)
    from dataclasses import replace

    orca = replace(params, avoidance="orca")
    emit("safety_monitor", "control_step", 1, n,
         *best_us(lambda: evaluate(state, snap, proposed, 0.0, orca), max(10, args.steps // 20), args.repeats),
         state="drones at their starts (3 m grid), random commands", avoidance="orca")


if __name__ == "__main__":
    sys.exit(main())
