"""Surrogate throughput: env-steps per second with the full reward and auto-reset, on one thread.

Prints one JSON line per measurement:

    {"benchmark": "sim_throughput", "api": "parallel" | "batched", "num_envs": E, "env_steps_per_s": X, ...}

env-steps/s = step calls x num_envs. ``api: parallel`` is the PettingZoo ``ParallelEnv`` view (E = 1, dict
actions in, dicts out, ``reset()`` when the episode ends); ``api: batched`` is ``FormationEnv.step`` on
(E, A, 2) arrays with masked auto-reset. Actions are uniform random in [-1, 1] (precomputed, so the RNG is not
timed), which makes drones crash, leave and time out, so resets happen throughout. ``env_steps_per_s`` is
the best of ``--repeats`` wall-clock runs (the least disturbed by other load); ``median`` and ``worst`` give
the spread. ``cpu_env_steps_per_s`` divides by this process's CPU time instead (best run): on a shared
machine it shows what the code costs when it is not waiting for a core.

``--torch`` also measures ``backend: torch``: a port of the same step (dynamics, six reward terms, joint
obs, masked reset to the fixed starts) written in torch with ``torch.set_num_threads(1)``, checked against
the numpy env on the same actions before it is timed. swarmctl uses numpy because it measured faster
(docs/performance.md).

``--drones N`` times an N-drone mission built here instead (``circle_mission``): the ``--mission`` file's
dynamics, reward, training and observation settings, with N drones started on a 3 m grid and flying out to a
circle whose neighbouring slots are at least 3 m apart (optimal assignment), in an arena 6 m beyond it. Every
line carries ``"num_drones"``, with or without ``--drones``.

``--shielded`` times the batched env as ``training.shielded`` trains on it (``swarmctl.learn.worlds.training_env``:
every command through the flight's clamp and shields, ``ShieldedWorld``); every line carries ``"shielded"`` (the
parallel view is never shielded). With random actions the drones meet far more often than a trained policy's do,
so the shields act on more steps than in training: an upper bound on their cost. ``--envs`` picks the batch sizes
(default 1 64 1024 8192; training runs 8).

Usage: python benchmarks/sim_throughput.py [--mission missions/triangle.yaml] [--drones N] [--repeats 5] [--torch]
    [--shielded] [--envs E ...]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one thread, before numpy loads its BLAS

import argparse  # noqa: E402
from typing import TYPE_CHECKING  # noqa: E402

if TYPE_CHECKING:
    from swarmctl.mission import Mission
import json  # noqa: E402
import math  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BATCHED_E = (1, 64, 1024, 8192)
STEPS = {1: 20_000, 64: 5_000, 1024: 1_000, 8192: 150}
ACTION_BANK = 64


def emit(api: str, num_envs: int, runs: list[tuple[float, float]], **extra: object) -> None:
    rates = [w for w, _ in runs]
    cpu_rates = [c for _, c in runs]
    line = {
        "benchmark": "sim_throughput",
        "api": api,
        "num_envs": num_envs,
        "env_steps_per_s": round(max(rates)),
        "median": round(statistics.median(rates)),
        "worst": round(min(rates)),
        "cpu_env_steps_per_s": round(max(cpu_rates)),
        "repeats": len(rates),
        "threads": 1,
        **extra,
    }
    print(json.dumps(line), flush=True)


def timed(run) -> tuple[float, float]:
    """(wall seconds, this process's CPU seconds) of ``run()``."""
    w0, c0 = time.perf_counter(), time.process_time()
    run()
    return time.perf_counter() - w0, time.process_time() - c0


def time_parallel(mission, steps: int, repeats: int) -> list[tuple[float, float]]:
    from swarmctl.envs.parallel import FormationParallelEnv

    env = FormationParallelEnv(mission, seed=0)
    rng = np.random.default_rng(0)
    bank = [{a: rng.uniform(-1, 1, 2) for a in env.possible_agents} for _ in range(ACTION_BANK)]

    def run() -> None:
        for i in range(steps):
            env.step(bank[i % ACTION_BANK])
            if not env.agents:
                env.reset()

    out = []
    for _ in range(repeats):
        env.reset(seed=0)
        wall_s, cpu_s = timed(run)
        out.append((steps / wall_s, steps / max(cpu_s, 1e-9)))
    return out


def time_batched(make_env, num_envs: int, steps: int, repeats: int,
                 num_drones: int) -> list[tuple[float, float]]:
    env = make_env(num_envs)
    rng = np.random.default_rng(0)
    bank = rng.uniform(-1, 1, (ACTION_BANK, num_envs, num_drones, 2))

    def run() -> None:
        for i in range(steps):
            env.step(bank[i % ACTION_BANK])

    out = []
    for _ in range(repeats):
        env.reset(seed=0)
        wall_s, cpu_s = timed(run)
        out.append((steps * num_envs / wall_s, steps * num_envs / max(cpu_s, 1e-9)))
    return out


class TorchFormationStep:
    """The FormationEnv step (fixed starts) ported to torch, for the backend comparison only."""

    def __init__(self, mission, num_envs: int) -> None:
        import torch

        self.torch = torch
        t = torch.float64
        self.E, self.A = num_envs, mission.n_drones
        d, r, a = mission.dynamics, mission.reward, mission.arena
        self.vmax, self.period = d.max_speed_m_s, mission.control_period_s
        self.substeps = d.substeps
        self.dt = self.period / d.substeps
        gain = min(1.0, self.dt / d.time_constant_s)
        self.keep, self.max_dv = 1.0 - gain, d.max_accel_m_s2 * self.dt
        self.r = r
        self.bounds = (a.x_min_m, a.x_max_m, a.y_min_m, a.y_max_m)
        self.terminate_on_exit = a.terminate_on_exit
        self.thr = mission.final_threshold_m
        self.near_r = r.near_radius_m if r.near_radius_m is not None else self.thr
        self.max_steps = mission.training.max_steps_per_episode
        starts = torch.tensor(np.asarray(mission.starts_m), dtype=t)
        targets = torch.tensor(np.asarray(mission.targets_m), dtype=t)
        self.sx, self.sy = starts[:, 0].expand(num_envs, -1).clone(), starts[:, 1].expand(num_envs, -1).clone()
        self.tx, self.ty = targets[:, 0], targets[:, 1]
        self.diag_inf = torch.diag(torch.full((self.A,), float("inf"), dtype=t))
        self.near_table = torch.tensor([0.0, r.near_leave, r.near_enter, r.near_stay], dtype=t)
        self.progress_table = torch.tensor([0.0, r.progress_worsening, r.progress_improving, 0.0], dtype=t)

    def reset(self, seed: int | None = None) -> None:
        torch = self.torch
        self.x, self.y = self.sx.clone(), self.sy.clone()
        self.vx, self.vy = torch.zeros_like(self.x), torch.zeros_like(self.y)
        self.prev_dist = torch.hypot(self.x - self.tx, self.y - self.ty)
        self.prev_near = self.prev_dist < self.near_r
        self.steps = torch.zeros(self.E, dtype=torch.int64)

    def step(self, actions):
        torch, r = self.torch, self.r
        act = torch.as_tensor(actions).clamp(-1.0, 1.0) * self.vmax
        ax, ay = act[..., 0], act[..., 1]
        f = self.vmax / torch.clamp(torch.hypot(ax, ay), min=self.vmax)
        cx, cy = ax * f, ay * f
        ex, ey = cx - self.vx, cy - self.vy
        e = torch.hypot(ex, ey)
        inv = 1.0 / torch.clamp(e, min=1e-300)
        ux, uy = ex * inv, ey * inv
        esum = torch.zeros_like(e)
        for _ in range(self.substeps):
            e = torch.maximum(e * self.keep, e - self.max_dv)
            esum += e
        self.vx, self.vy = cx - e * ux, cy - e * uy
        self.x = self.x + self.period * cx - self.dt * esum * ux
        self.y = self.y + self.period * cy - self.dt * esum * uy
        x, y = self.x, self.y

        dx, dy = x - self.tx, y - self.ty
        t_target = -r.c1 * (dx.abs() + dy.abs())
        dist = torch.hypot(dx, dy)
        d = torch.hypot(x[:, :, None] - x[:, None, :], y[:, :, None] - y[:, None, :]) + self.diag_inf
        g = -r.c2 * torch.clamp(r.s1_m - d, min=0.0)
        g = torch.where(d <= r.s2_m, -r.r_crash, g)
        t_danger = g.sum(-1)
        min_sep = d.flatten(1).amin(1)
        inside = dist < self.thr
        t_done = inside * r.r_done
        x0, x1, y0, y1 = self.bounds
        oob = (x < x0) | (x > x1) | (y < y0) | (y > y1)
        t_bound = oob * -r.r_bound
        near = dist < self.near_r
        t_near = self.near_table[near.long() * 2 + self.prev_near.long()]
        t_prog = self.progress_table[(dist < self.prev_dist).long() * 2 + (dist > self.prev_dist).long()]
        total = t_target + t_danger + t_done + t_bound + t_near + t_prog
        self.prev_dist, self.prev_near = dist, near

        self.steps += 1
        term = (min_sep <= r.s2_m) | inside.all(-1)
        if self.terminate_on_exit:
            term = term | oob.any(-1)
        trunc = (self.steps >= self.max_steps) & ~term
        feats = torch.stack([dx, dy, self.vx, self.vy], dim=-1).reshape(self.E, 1, 4 * self.A)
        obs = feats.expand(self.E, self.A, 4 * self.A).contiguous()
        ended = term | trunc
        if bool(ended.any()):
            m = ended[:, None]
            self.x, self.y = torch.where(m, self.sx, self.x), torch.where(m, self.sy, self.y)
            self.vx, self.vy = torch.where(m, 0.0, self.vx), torch.where(m, 0.0, self.vy)
            self.steps = torch.where(ended, 0, self.steps)
            self.prev_dist = torch.hypot(self.x - self.tx, self.y - self.ty)
            self.prev_near = self.prev_dist < self.near_r
            feats = torch.stack([self.x - self.tx, self.y - self.ty, self.vx, self.vy], dim=-1)
            obs = feats.reshape(self.E, 1, 4 * self.A).expand(self.E, self.A, 4 * self.A).contiguous()
        return obs, total, term, trunc


def with_model(mission: Mission, model: str) -> Mission:
    """``mission`` with another dynamics model (its delay, randomization and hold time kept)."""
    return mission.model_copy(update={"dynamics": mission.dynamics.model_copy(update={"model": model})})


def as_torch_port(mission: Mission) -> Mission:
    """What the torch port implements: the paper's env on the lag model (no delay, no randomization, an
    episode ends at the first step in formation, the paper's observation without the last commands)."""
    from swarmctl.mission.models import RandomizationSpec

    dyn = mission.dynamics.model_copy(update={"model": "lag", "delay_s": 0.0, "randomize": RandomizationSpec()})
    training = mission.training.model_copy(update={"success_hold_s": 0.0})
    return mission.model_copy(update={"dynamics": dyn, "training": training, "observation_last_command": False})


def check_torch_port(mission: Mission) -> None:
    """The torch port must match the numpy env step for step (fixed starts, random actions)."""
    from swarmctl.envs import FormationEnv

    env = FormationEnv(mission, num_envs=16, starts="fixed", seed=0)
    port = TorchFormationStep(mission, 16)
    env.reset()
    port.reset()
    rng = np.random.default_rng(1)
    for k in range(3 * mission.training.max_steps_per_episode):
        a = rng.uniform(-1.2, 1.2, (16, mission.n_drones, 2))
        obs, rew, term, trunc, _ = env.step(a)
        t_obs, t_rew, t_term, t_trunc = port.step(a)
        ok = (np.allclose(obs, t_obs.numpy(), atol=1e-9) and np.allclose(rew, t_rew.numpy(), atol=1e-9)
              and np.array_equal(term, t_term.numpy()) and np.array_equal(trunc, t_trunc.numpy()))
        if not ok:
            raise SystemExit(f"torch port diverges from the numpy env at step {k}; not timing it")


CIRCLE_SPACING_M = 3.0
"""Start-grid spacing and the least distance between neighbouring circle slots of ``circle_mission``."""


def circle_mission(base: Mission, num_drones: int) -> Mission:
    """``base`` with ``num_drones`` drones: starts on a row-major grid ``CIRCLE_SPACING_M`` apart about the
    origin, targets on a circle about the origin (radius at least 5 m, neighbouring slots at least
    ``CIRCLE_SPACING_M`` apart, optimal assignment), and an arena (the geofence) 6 m beyond the circle."""
    from swarmctl.mission.formations import grid_slots
    from swarmctl.mission.load import mission_from_dict

    n = num_drones
    radius_m = 5.0 if n < 2 else max(5.0, CIRCLE_SPACING_M / (2 * math.sin(math.pi / n)))
    half_m = float(math.ceil(radius_m + 6.0))
    starts = grid_slots(n, CIRCLE_SPACING_M, None)
    data = base.model_dump(mode="json")
    data.update(
        name=f"circle{n}",
        drones=[{"start_m": [float(x), float(y)]} for x, y in starts],
        formation={"shape": "circle", "circumradius_m": radius_m, "assignment": "optimal"},
        arena={**data["arena"], "x_min_m": -half_m, "x_max_m": half_m, "y_min_m": -half_m, "y_max_m": half_m},
    )
    data["safety"] = {**data["safety"], "geofence": None}
    return mission_from_dict(data, source=f"circle_mission({n})")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mission", default=str(ROOT / "missions" / "triangle.yaml"))
    ap.add_argument("--drones", type=int, default=None, metavar="N",
                    help="time an N-drone circle mission built from --mission (default: --mission as it is)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--scale", type=float, default=1.0, help="multiply the step counts (e.g. 0.01 for a smoke run)")
    ap.add_argument("--torch", action="store_true", help="also time the torch port of the lag model (backend comparison)")
    ap.add_argument("--model", choices=("mission", "guided", "lag"), default="mission",
                    help="the dynamics model to time (default: the mission's)")
    ap.add_argument("--shielded", action="store_true",
                    help="time the batched env through the flight's clamp and shields (training.shielded)")
    ap.add_argument("--envs", type=int, nargs="+", default=list(BATCHED_E), metavar="E",
                    help="batch sizes to time (default: %(default)s)")
    args = ap.parse_args(argv)

    from swarmctl.envs import FormationEnv
    from swarmctl.learn.worlds import training_env
    from swarmctl.mission import load_mission

    m = load_mission(args.mission)
    if args.drones is not None:
        if args.drones < 1:
            ap.error("--drones must be at least 1")
        m = circle_mission(m, args.drones)
    if args.model != "mission":
        m = with_model(m, args.model)
    def steps_for(e: int) -> int:  # the listed sizes' counts; others about 1e6 / E env steps (20k at most)
        return max(10, int(STEPS.get(e, min(20_000, 1_000_000 // e)) * args.scale))

    steps = {e: steps_for(e) for e in {1, *args.envs}}
    common = {"mission": m.name, "num_drones": m.n_drones, "model": m.dynamics.model,
              "delay_s": m.dynamics.delay_s, "substeps": m.dynamics.substeps}
    batched_m = m
    if args.shielded:
        batched_m = m.model_copy(update={"training": m.training.model_copy(update={"shielded": True})})

    def make(n: int) -> FormationEnv:
        return training_env(batched_m, n, threshold_m=batched_m.final_threshold_m,
                            starts=batched_m.training.starts, seed=0)

    emit("parallel", 1, time_parallel(m, steps[1], args.repeats), backend="numpy", shielded=False, **common)
    for e in args.envs:
        rates = time_batched(make, e, steps[e], args.repeats, m.n_drones)
        emit("batched", e, rates, backend="numpy", shielded=args.shielded, **common)
    if args.torch:
        import torch

        torch.set_num_threads(1)
        lag = as_torch_port(m)
        check_torch_port(lag)
        common_lag = {**common, "model": "lag", "delay_s": 0.0, "note": "the paper's env on the lag model"}
        with torch.inference_mode():
            for e in args.envs:
                rates = time_batched(lambda n: TorchFormationStep(lag, n), e, steps[e], args.repeats, m.n_drones)
                emit("batched", e, rates, backend="torch", shielded=False, **common_lag)
    return 0


if __name__ == "__main__":
    sys.exit(main())
