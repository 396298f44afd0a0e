"""Fit the surrogate's velocity-loop constants to recorded step tests (``swarmctl sitl-identify``).

A step test records, per drone, the horizontal velocity commands it was sent (with the time each was sent) and
the horizontal velocity it reported (with the time each sample arrived). ``simulate_records`` replays the
commands through ``swarmctl.sim.dynamics`` -- the very model the surrogate World trains on, integrated with
the same step (``control_period_s / substeps``) -- and reads the simulated velocity at the sample times.
``fit_dynamics`` then chooses ``max_speed_m_s``, ``max_accel_m_s2`` and ``time_constant_s`` by bounded least
squares (``scipy.optimize.least_squares``, in log-parameters) to minimise the velocity residual, and reports
the RMS velocity error before (the mission's current constants) and after.

Pure numpy/scipy: no I/O, no asyncio, no MAVLink. All times are vehicle seconds on one clock.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from swarmctl.mission.models import MAX_ACCEL_M_S2, MAX_SPEED_M_S
from swarmctl.sim.dynamics import DynamicsParams, make_stepper

PARAM_NAMES = ("max_speed_m_s", "max_accel_m_s2", "time_constant_s")
"""The fitted fields of ``DynamicsParams`` / the mission's ``dynamics:`` block, in vector order."""

DEFAULT_BOUNDS: dict[str, tuple[float, float]] = {
    "max_speed_m_s": (0.05, MAX_SPEED_M_S),
    "max_accel_m_s2": (0.05, MAX_ACCEL_M_S2),
    "time_constant_s": (0.005, 20.0),
}
"""Search bounds of the fit, per parameter: inside the mission model's limits (docs/missions.md), so a fitted
``dynamics:`` block always loads."""


@dataclass(frozen=True)
class StepRecord:
    """One drone's recorded step test.

    ``cmd_m_s[j]`` is in force from ``cmd_t_s[j]`` until the next command; before the first command the drone is
    taken to hold its first measured velocity.

    Shapes:
        cmd_t_s: (C,) increasing; cmd_m_s: (C, 2); t_s: (K,) increasing; vel_m_s: (K, 2). K >= 2, C >= 1.
    """

    drone_id: int
    cmd_t_s: np.ndarray
    cmd_m_s: np.ndarray
    t_s: np.ndarray
    vel_m_s: np.ndarray

    def __post_init__(self) -> None:
        for name, ndim in (("cmd_t_s", 1), ("cmd_m_s", 2), ("t_s", 1), ("vel_m_s", 2)):
            arr = np.asarray(getattr(self, name), dtype=np.float64)
            if arr.ndim != ndim or (ndim == 2 and arr.shape[1] != 2):
                raise ValueError(f"uav_{self.drone_id}: {name} has shape {arr.shape}")
            if not np.isfinite(arr).all():
                raise ValueError(f"uav_{self.drone_id}: {name} has non-finite values")
            object.__setattr__(self, name, arr)
        if len(self.cmd_t_s) != len(self.cmd_m_s) or len(self.cmd_t_s) < 1:
            raise ValueError(f"uav_{self.drone_id}: {len(self.cmd_t_s)} command times, {len(self.cmd_m_s)} commands")
        if len(self.t_s) != len(self.vel_m_s) or len(self.t_s) < 2:
            raise ValueError(f"uav_{self.drone_id}: {len(self.t_s)} sample times, {len(self.vel_m_s)} samples")
        if (np.diff(self.t_s) <= 0).any() or (np.diff(self.cmd_t_s) < 0).any():
            raise ValueError(f"uav_{self.drone_id}: sample times must increase and command times must not decrease")


@dataclass(frozen=True)
class FitResult:
    """What ``fit_dynamics`` found.

    Shapes:
        rms_before_m_s, rms_after_m_s, n_samples: (R,) per record, in the order of the records passed in.
    """

    start: DynamicsParams
    fitted: DynamicsParams
    drone_ids: tuple[int, ...]
    rms_before_m_s: np.ndarray
    rms_after_m_s: np.ndarray
    n_samples: np.ndarray
    overall_before_m_s: float
    overall_after_m_s: float
    stderr: dict[str, float]
    """Approximate 1-sigma uncertainty of each fitted value (Gauss-Newton, from the Jacobian): inf where the
    data does not constrain that parameter (e.g. the commands never exceeded the speed cap)."""
    excited: dict[str, bool]
    """Whether the fitted model actually used each constant: the speed cap clipped some command, the
    acceleration limit was active during some step, the lag shaped some response."""
    nfev: int
    message: str
    kept_start: bool = False
    """True when no candidate beat the starting constants, so they were returned unchanged."""
    latency_s: float = 0.0
    """The fitted pure delay from setpoint stamp to telemetry (the start's ``delay_s`` unless fitted). The
    surrogate's ``dynamics.delay_s`` is this, clipped at 0 (``fitted.delay_s``)."""
    notes: tuple[str, ...] = field(default_factory=tuple)

    def as_dict(self) -> dict[str, float | str]:
        """The fitted ``dynamics:`` fields, rounded for a mission file (the model, the three constants, the delay)."""
        out: dict[str, float | str] = {"model": self.fitted.model}
        out.update({name: float(f"{getattr(self.fitted, name):.4g}") for name in (*PARAM_NAMES, "delay_s")})
        return out


def params_vector(p: DynamicsParams) -> np.ndarray:
    """``(max_speed_m_s, max_accel_m_s2, time_constant_s)`` of ``p``.

    Shapes:
        returns (3,).
    """
    return np.array([getattr(p, n) for n in PARAM_NAMES], dtype=np.float64)


def with_vector(p: DynamicsParams, x: np.ndarray) -> DynamicsParams:
    """``p`` with its three fitted fields replaced by ``x`` (same order as ``PARAM_NAMES``)."""
    vmax, amax, tau = (float(v) for v in x)
    return replace(p, max_speed_m_s=vmax, max_accel_m_s2=amax, time_constant_s=tau)


def _grid(records: Sequence[StepRecord], h_s: float) -> tuple[np.ndarray, int]:
    """Each record's grid start (R,) -- aligned to its first command, at or before its first sample -- and the
    number of steps that covers the longest record."""
    t0 = np.array([r.cmd_t_s[0] - h_s * math.ceil(max(0.0, r.cmd_t_s[0] - r.t_s[0]) / h_s - 1e-9)
                   for r in records])
    n = max(int(math.ceil((r.t_s[-1] - t) / h_s)) + 1 for r, t in zip(records, t0, strict=True))
    return t0, n


def _command_grid(records: Sequence[StepRecord], t0: np.ndarray, n: int, h_s: float,
                  latency_s: float = 0.0) -> np.ndarray:
    """The mean command over each integration step, per record, with every command taking effect
    ``latency_s`` after it was sent: (n, R, 2).

    Averaging (rather than sampling) makes the replay a continuous, piecewise-linear function of the command
    times and of ``latency_s``, so a least-squares fit can move them smoothly.
    """
    out = np.empty((n, len(records), 2))
    for k, r in enumerate(records):
        edges = t0[k] + np.arange(n + 1) * h_s
        times = r.cmd_t_s + latency_s
        knots = np.concatenate([[min(edges[0], times[0]) - h_s], times, [max(edges[-1], times[-1]) + h_s]])
        # value j holds on [knots[j], knots[j + 1]): the first measured velocity, then each command.
        values = np.vstack([r.vel_m_s[:1], r.cmd_m_s])
        integral = np.vstack([np.zeros((1, 2)), np.cumsum(values * np.diff(knots)[:, None], axis=0)])
        for c in range(2):
            out[:, k, c] = np.diff(np.interp(edges, knots, integral[:, c])) / h_s
    return out


def simulate_records(records: Sequence[StepRecord], p: DynamicsParams, latency_s: float = 0.0) -> list[np.ndarray]:
    """Replay each record's commands through the surrogate dynamics; the velocity at its sample times.

    Every record is integrated on its own grid, aligned to its first command, with the step the surrogate
    World uses (``p.control_period_s / p.substeps``), starting from its first measured velocity; each step's
    command is the mean of the commands in force during it (each taking effect ``latency_s`` after it was
    sent), and the velocity between grid points is linear. (All records are stepped together as one batch;
    a shorter record just runs past its last sample.)

    Shapes:
        records: R of them. Returns R arrays, the r-th of shape (K_r, 2) like ``records[r].vel_m_s``.
    """
    h_s = p.control_period_s / p.substeps
    t0, n = _grid(records, h_s)
    cmd = _command_grid(records, t0, n, h_s, latency_s)
    return _simulate_on_grid(records, p, t0, h_s, cmd)[0]


def _simulate_on_grid(
    records: Sequence[StepRecord], p: DynamicsParams, t0: np.ndarray, h_s: float, cmd: np.ndarray
) -> tuple[list[np.ndarray], dict[str, bool]]:
    n, r_count = cmd.shape[0], cmd.shape[1]
    step_p = DynamicsParams(p.max_speed_m_s, p.max_accel_m_s2, p.time_constant_s, 1, h_s, p.model, 0.0)
    stepper = make_stepper(step_p, (r_count,))  # the latency is in the command grid
    pos = np.zeros((r_count, 2))
    vel = np.ascontiguousarray([r.vel_m_s[0] for r in records], dtype=np.float64)
    vel_grid = np.empty((n + 1, r_count, 2))
    vel_grid[0] = vel
    cmd_now = np.empty((r_count, 2))  # one buffer, so the stepper keeps its cached views of it
    for i in range(n):
        cmd_now[...] = cmd[i]
        stepper.step(pos, vel, cmd_now)
        vel_grid[i + 1] = vel
    steps = np.arange(n + 1) * h_s
    out = []
    for k, r in enumerate(records):
        grid_t = t0[k] + steps
        out.append(np.stack([np.interp(r.t_s, grid_t, vel_grid[:, k, c]) for c in range(2)], axis=-1))
    # Which constants shaped the simulated response (for ``FitResult.excited``).
    speed = np.linalg.norm(cmd, axis=-1)
    clipped = np.minimum(1.0, p.max_speed_m_s / np.maximum(speed, 1e-12))[..., None] * cmd
    err = np.linalg.norm(clipped - vel_grid[:-1], axis=-1)
    gain = min(1.0, h_s / p.time_constant_s)
    knee = p.max_accel_m_s2 * h_s / gain
    excited = {
        "max_speed_m_s": bool((speed > 1.02 * p.max_speed_m_s).any()),
        "max_accel_m_s2": bool((err > 1.02 * knee).any()),
        "time_constant_s": bool(((err > 0.02) & (err < 0.98 * knee)).any()) and gain < 1.0,
    }
    return out, excited


def rms_errors(records: Sequence[StepRecord], sims: Sequence[np.ndarray]) -> tuple[np.ndarray, float]:
    """Per-record and overall RMS of the velocity error vector (m/s), over every sample.

    Shapes:
        returns ((R,), float).
    """
    sq = [np.sum((s - r.vel_m_s) ** 2, axis=-1) for r, s in zip(records, sims, strict=True)]
    per = np.array([math.sqrt(float(np.mean(e))) for e in sq])
    overall = math.sqrt(float(np.mean(np.concatenate(sq))))
    return per, overall


def initial_guess(records: Sequence[StepRecord], p: DynamicsParams) -> DynamicsParams:
    """A data-driven starting point: the top measured speed, the steepest measured acceleration, and the
    lag that acceleration implies for the largest commanded jump."""
    speeds = np.concatenate([np.linalg.norm(r.vel_m_s, axis=-1) for r in records])
    accels = [
        np.linalg.norm(np.diff(r.vel_m_s, axis=0), axis=-1) / np.diff(r.t_s) for r in records if len(r.t_s) > 2
    ]
    vmax = max(float(np.percentile(speeds, 99)), 1e-3)
    amax = max(float(np.percentile(np.concatenate(accels), 95)), 1e-3) if accels else p.max_accel_m_s2
    jumps = [np.linalg.norm(np.diff(r.cmd_m_s, axis=0), axis=-1) for r in records if len(r.cmd_m_s) > 1]
    jump = min(vmax, max((float(j.max()) for j in jumps if j.size), default=vmax))
    tau = jump / amax if amax > 0 else p.time_constant_s
    return with_vector(p, _clip_to_bounds(np.array([vmax, amax, tau]), DEFAULT_BOUNDS))


def _clip_to_bounds(x: np.ndarray, bounds: dict[str, tuple[float, float]]) -> np.ndarray:
    lo = np.array([bounds[n][0] for n in PARAM_NAMES])
    hi = np.array([bounds[n][1] for n in PARAM_NAMES])
    return np.clip(x, lo, hi)


def fit_dynamics(
    records: Sequence[StepRecord],
    start: DynamicsParams,
    *,
    fit_latency: bool = True,
    max_latency_s: float = 0.5,
    loss: str = "linear",
    f_scale_m_s: float = 0.1,
    bounds: dict[str, tuple[float, float]] | None = None,
    max_nfev: int = 400,
) -> FitResult:
    """Fit ``max_speed_m_s``, ``max_accel_m_s2`` and ``time_constant_s`` to the recorded velocities.

    Bounded least squares (trust-region reflective) on the log of the three constants, from two starting points:
    ``start`` (the mission's constants) and ``initial_guess(records)``; the better end point wins (and, with
    ``fit_latency``, is then refined with the delay, starting from zero delay). The result is never worse than
    ``start``: if no candidate lowers the error, ``start`` is returned with ``kept_start``.
    ``substeps`` and ``control_period_s`` are taken from ``start`` and not fitted.

    With ``fit_latency`` a fourth parameter is fitted alongside: a pure delay in [-max_latency_s,
    max_latency_s] between stamping a setpoint and seeing its effect in the stamped telemetry (uplink, the
    vehicle's loop phase, downlink; negative only if the two clocks disagree). Without it the time constant
    would absorb the link's latency. It is ``FitResult.latency_s``, and, clipped at 0, the surrogate's
    ``dynamics.delay_s`` (``fitted.delay_s``), so training sees the delay that flight has. The model
    (``guided`` or ``lag``) is ``start.model``.

    Args:
        records: one ``StepRecord`` per drone (at least one).
        start: the constants in use (``DynamicsParams.from_mission``); their error, with their own delay, is
            the "before" figure.
        fit_latency: fit the delay as well (else it is 0).
        max_latency_s: the delay's upper bound, vehicle seconds.
        bounds: per-parameter (low, high) search bounds; defaults to ``DEFAULT_BOUNDS``.
        max_nfev: residual evaluations per starting point.

    Shapes:
        records[r]: see ``StepRecord``. Errors are per record, (R,).
    """
    from scipy.optimize import least_squares

    if not records:
        raise ValueError("fit_dynamics needs at least one record")
    b = {**DEFAULT_BOUNDS, **(bounds or {})}
    lo = np.log([b[n][0] for n in PARAM_NAMES])
    hi = np.log([b[n][1] for n in PARAM_NAMES])
    if fit_latency:
        lo, hi = np.append(lo, -max_latency_s), np.append(hi, max_latency_s)
    h_s = start.control_period_s / start.substeps
    t0, n = _grid(records, h_s)
    cmd_no_latency = _command_grid(records, t0, n, h_s)
    measured = np.concatenate([r.vel_m_s.ravel() for r in records])

    def split(x: np.ndarray) -> tuple[DynamicsParams, float]:
        return with_vector(start, np.exp(x[:3])), (float(x[3]) if fit_latency else start.delay_s)

    def simulate(x: np.ndarray) -> tuple[list[np.ndarray], dict[str, bool]]:
        p, latency_s = split(x)
        cmd = _command_grid(records, t0, n, h_s, latency_s) if latency_s else cmd_no_latency
        return _simulate_on_grid(records, p, t0, h_s, cmd)

    def residual(x: np.ndarray) -> np.ndarray:
        sims, _ = simulate(x)
        return np.concatenate([s.ravel() for s in sims]) - measured

    x_start = np.log(params_vector(start))
    if fit_latency:
        x_start = np.append(x_start, start.delay_s)
    before_sims, _ = simulate(x_start)
    per_before, overall_before = rms_errors(records, before_sims)

    def solve(fun: Callable[[np.ndarray], np.ndarray], x0: np.ndarray, lo_: np.ndarray,
              hi_: np.ndarray) -> Any:
        return least_squares(fun, np.clip(x0, lo_ + 1e-9, hi_ - 1e-9), bounds=(lo_, hi_), method="trf",
                             loss=loss, f_scale=f_scale_m_s, diff_step=1e-4, ftol=1e-6, xtol=1e-6,
                             max_nfev=max_nfev)

    # Stage 1: the three constants at a fixed delay, from both starting points, for each delay of a coarse
    # scan (the start's, 0, and every 0.1 s up to the bound): the response is far from convex in the delay, so
    # a local search from one delay stops where the constants have absorbed a wrong delay (seen: from 0.2 s
    # on exact 0 s data). Stage 2: all four from the best of them (fitting all four at once from far away can
    # trade the delay against the acceleration limit and stop in a worse basin).
    best = None
    best_delay = start.delay_s
    nfev = 0
    delays = [start.delay_s]
    if fit_latency:
        delays += [d for d in np.round(np.arange(0.0, max_latency_s + 1e-9, 0.1), 6) if abs(d - start.delay_s) > 1e-9]
    for delay in delays:
        for guess in (start, initial_guess(records, start)):
            def at_delay(x3: np.ndarray, d: float = float(delay)) -> np.ndarray:
                return residual(np.append(x3, d)) if fit_latency else residual(x3)

            sol = solve(at_delay, np.log(params_vector(guess)), lo[:3], hi[:3])
            nfev += int(sol.nfev)
            if best is None or sol.cost < best.cost:
                best, best_delay = sol, float(delay)
    assert best is not None
    if fit_latency:
        stage1 = best
        best = solve(residual, np.append(stage1.x, best_delay), lo, hi)
        nfev += int(best.nfev)
        if not best.cost <= stage1.cost:
            best = stage1
            best.x = np.append(stage1.x, best_delay)
            best.jac = np.hstack([stage1.jac, np.zeros((stage1.jac.shape[0], 1))])
    assert best is not None

    fitted_sims, excited = simulate(best.x)
    per_after, overall_after = rms_errors(records, fitted_sims)
    kept_start = not overall_after < overall_before
    fitted_x = x_start if kept_start else best.x
    if kept_start:
        per_after, overall_after = per_before, overall_before
        _, excited = simulate(fitted_x)
    # Kept: the start itself, not exp(log(start)), which differs in the last bit (hypothesis found 0.125 ->
    # 0.12500000000000003).
    fitted, latency_s = (start, start.delay_s) if kept_start else split(fitted_x)
    fitted = replace(fitted, delay_s=max(0.0, round(latency_s, 4)))
    if kept_start:
        stderr = dict.fromkeys((*PARAM_NAMES, "delay_s"), math.inf)
    else:
        stderr = _stderr(best.jac, best.fun, np.exp(fitted_x[:3]))
        if not fit_latency:
            stderr["delay_s"] = math.inf
    notes = [f"{name} is not constrained by this test ({_why_unexcited(name)})"
             for name in PARAM_NAMES if not excited[name]]
    if fit_latency and not kept_start and latency_s > 0.98 * max_latency_s:
        notes.append(f"the fitted latency sits at its bound ({max_latency_s:g} s): the data may not fit this model")
    return FitResult(
        start=start,
        fitted=fitted,
        drone_ids=tuple(r.drone_id for r in records),
        rms_before_m_s=per_before,
        rms_after_m_s=per_after,
        n_samples=np.array([len(r.t_s) for r in records]),
        overall_before_m_s=overall_before,
        overall_after_m_s=overall_after,
        stderr=stderr,
        excited=excited,
        nfev=nfev,
        message=str(best.message),
        kept_start=kept_start,
        latency_s=latency_s,
        notes=tuple(notes),
    )


def _why_unexcited(name: str) -> str:
    return {
        "max_speed_m_s": "no command exceeded the fitted speed cap; command a faster step (--speed-m-s)",
        "max_accel_m_s2": "no step was large enough to hit the acceleration limit",
        "time_constant_s": "every response was acceleration-limited or instant",
    }[name]


def _stderr(jac: np.ndarray, fun: np.ndarray, x: np.ndarray) -> dict[str, float]:
    """Gauss-Newton 1-sigma errors of the constants (not their logs) from the Jacobian at the optimum, and of
    the delay (fitted as itself) when the Jacobian has its column."""
    dof = max(1, fun.size - jac.shape[1])
    s2 = float(fun @ fun) / dof
    jtj = jac.T @ jac
    out = {}
    names = (*PARAM_NAMES, "delay_s")[: jac.shape[1]]
    x = np.append(x, 1.0) if jac.shape[1] > len(x) else x  # the delay's scale: it is not a log
    for i, name in enumerate(names):
        if not np.linalg.norm(jac[:, i]) > 1e-9 * max(1.0, float(np.linalg.norm(jac))):
            out[name] = math.inf
            continue
        try:
            cov = np.linalg.inv(jtj) * s2
            var = float(cov[i, i])
        except np.linalg.LinAlgError:
            var = math.inf
        out[name] = math.sqrt(var) * float(x[i]) if var >= 0 and math.isfinite(var) else math.inf
    return out


def dynamics_yaml(p: DynamicsParams) -> str:
    """The ``dynamics:`` block of a mission file for ``p`` (4 significant digits; model and substeps kept)."""
    lines = ["dynamics:", f"  model: {p.model}"]
    for name in (*PARAM_NAMES, "delay_s"):
        lines.append(f"  {name}: {float(f'{getattr(p, name):.4g}')}")
    lines.append(f"  substeps: {p.substeps}")
    return "\n".join(lines) + "\n"
