"""The surrogate's model of ArduCopter's GUIDED velocity loop."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class DynamicsParams:
    """Plain numbers for the hot path (built from ``DynamicsSpec`` and the control period)."""

    max_speed_m_s: float
    max_accel_m_s2: float
    time_constant_s: float
    substeps: int
    control_period_s: float

    @classmethod
    def from_mission(cls, mission) -> DynamicsParams:  # noqa: ANN001 - avoids importing pydantic models here
        d = mission.dynamics
        return cls(d.max_speed_m_s, d.max_accel_m_s2, d.time_constant_s, d.substeps, mission.control_period_s)


def clip_norm(v: np.ndarray, max_norm: float) -> np.ndarray:
    """Scale each 2-vector down to at most ``max_norm`` (direction kept).

    Shapes:
        v: (..., 2). Returns the same shape.
    """
    n = np.sqrt(np.einsum("...i,...i->...", v, v))[..., None]
    return v * np.minimum(1.0, max_norm / np.maximum(n, 1e-12))


def step_dynamics(
    pos_m: np.ndarray, vel_m_s: np.ndarray, cmd_m_s: np.ndarray, p: DynamicsParams
) -> tuple[np.ndarray, np.ndarray]:
    """Advance every drone in every env by one control period.

    ArduCopter's GUIDED velocity loop is modelled as an acceleration-limited first-order lag toward the
    commanded velocity (itself clipped to ``max_speed_m_s``), integrated with ``p.substeps`` semi-implicit
    Euler steps; ``swarmctl sitl-identify`` fits the constants (docs/surrogate.md). Allocating wrapper around
    ``DynamicsStepper`` (the hot path steps in place).

    Shapes:
        pos_m, vel_m_s, cmd_m_s: (..., A, 2), e.g. (E, A, 2). Returns new arrays of the same shape.
    """
    pos = np.array(pos_m, dtype=np.float64, order="C", copy=True)
    vel = np.array(vel_m_s, dtype=np.float64, order="C", copy=True)
    DynamicsStepper(p, pos.shape[:-1]).step(pos, vel, np.asarray(cmd_m_s, dtype=np.float64))
    return pos, vel


class DynamicsStepper:
    """In-place, allocation-free ``step_dynamics`` for a fixed batch shape.

    Within one control period the command is constant, so the velocity error ``e = cmd - vel`` keeps its
    direction and only its magnitude evolves: one substep maps ``|e|`` to
    ``max((1 - gain) * |e|, |e| - max_dv)`` (the lag step, or the acceleration-limited step when that one
    is shorter). The substep loop therefore runs on the real (E, A) ratio ``s_k = |e_k| / |e_0|`` with three
    ufuncs per substep, and ``vel = cmd - s_m e_0``, ``pos += dt * sum_k vel_k`` close it. 2-vectors are
    handled as complex numbers (zero-copy views of the float (..., 2) arrays), so a norm is one ``abs``. At
    small batch sizes numpy's per-call overhead, not arithmetic, is the cost, hence the low op count and the
    0-d constants of matching dtype.

    The same code runs for every batch size, so a batched step is bit-identical to stepping each env alone.
    (A closed form of the substeps, ``|e_m| = max_k (1-gain)^(m-k) (|e_0| - k max_dv)``, would save ops at
    E = 1 but costs n(n+1)/4 times the arithmetic; choosing it by batch size would break that identity.)

    Shapes:
        batch_shape: e.g. (E, A). ``step`` takes pos_m, vel_m_s, cmd_m_s of batch_shape + (2,), float64;
        pos_m and vel_m_s C-contiguous (updated in place).
    """

    def __init__(self, p: DynamicsParams, batch_shape: tuple[int, ...]) -> None:
        self.p = p
        self.dt_s = p.control_period_s / p.substeps
        # dt / tau > 1 would overshoot the command; cap the lag gain at 1 (reach the command in one substep).
        gain = min(1.0, self.dt_s / p.time_constant_s)
        f = np.float64
        # 0-d constants, complex where they scale complex arrays: numpy converts Python scalars, and casts
        # a real operand of a complex op, on every call (2-3x the op at E = 1).
        self._keep = np.array(f(1.0 - gain))
        self._max_dv = np.array(f(p.max_accel_m_s2 * self.dt_s))
        self._vmax = np.array(f(p.max_speed_m_s))
        self._period_c = np.array(np.complex128(p.control_period_s))
        self._neg_dt = np.array(f(-self.dt_s))
        self._tiny = np.array(f(1e-300))
        self._one = np.array(f(1.0))
        self._cmd = np.empty(batch_shape, dtype=np.complex128)
        self._err = np.empty(batch_shape, dtype=np.complex128)
        self._tmp_c = np.empty(batch_shape, dtype=np.complex128)
        self._e = np.empty(batch_shape, dtype=np.float64)
        self._dv = np.empty(batch_shape, dtype=np.float64)
        self._s_lag = np.empty(batch_shape, dtype=np.float64)
        self._ssum = np.empty(batch_shape, dtype=np.float64)
        self._s_all = np.empty((p.substeps,) + tuple(batch_shape), dtype=np.float64)
        self._rows = list(self._s_all) if p.substeps < 8 else None
        self._views: tuple[object, object, object, np.ndarray, np.ndarray, np.ndarray] | None = None

    def _complex_views(self, pos_m: np.ndarray, vel_m_s: np.ndarray, cmd_m_s: np.ndarray) -> tuple:
        # The world passes the same arrays every step: build their complex views once.
        v = self._views
        if v is None or v[0] is not pos_m or v[1] is not vel_m_s or v[2] is not cmd_m_s:
            cmd = cmd_m_s if cmd_m_s.flags.c_contiguous and cmd_m_s.dtype == np.float64 else None
            cmd_c = cmd.view(np.complex128)[..., 0] if cmd is not None else None
            v = (pos_m, vel_m_s, cmd_m_s, pos_m.view(np.complex128)[..., 0],
                 vel_m_s.view(np.complex128)[..., 0], cmd_c)
            if cmd_c is not None:
                self._views = v
        return v[3], v[4], v[5]

    def step(self, pos_m: np.ndarray, vel_m_s: np.ndarray, cmd_m_s: np.ndarray) -> None:
        """Advance ``pos_m`` and ``vel_m_s`` in place by one control period under command ``cmd_m_s``."""
        v = self._views
        if v is not None and v[0] is pos_m and v[1] is vel_m_s and v[2] is cmd_m_s:
            pos, vel, cmd_in = v[3], v[4], v[5]
        else:
            pos, vel, cmd_in = self._complex_views(pos_m, vel_m_s, cmd_m_s)
        cmd, w, tmp, e, dv = self._cmd, self._err, self._tmp_c, self._e, self._dv
        if cmd_in is None:
            cmd.real = cmd_m_s[..., 0]
            cmd.imag = cmd_m_s[..., 1]
            cmd_in = cmd
        # clip the command to max speed (direction kept): cmd *= vmax / max(|cmd|, vmax)
        np.abs(cmd_in, out=e)
        np.maximum(e, self._vmax, out=e)
        np.divide(self._vmax, e, out=e)
        np.multiply(cmd_in, e, out=cmd)
        # The velocity error w = cmd - vel keeps its direction; track its magnitude relative to the start,
        # s_k = |e_k| / |e_0| (s_0 = 1), so no unit vector is needed: s_{k+1} = max(keep s_k, s_k - max_dv / |e_0|).
        np.subtract(cmd, vel, out=w)
        np.abs(w, out=e)
        np.maximum(e, self._tiny, out=e)
        np.divide(self._max_dv, e, out=dv)
        keep, s_lag = self._keep, self._s_lag
        if self._rows is not None:
            # s after each substep goes to its own row, and one reduction sums the rows. numpy sums fewer
            # than 8 elements sequentially whatever the layout, so this rounds the same at every E.
            rows = self._rows
            prev = rows[0]
            np.subtract(self._one, dv, out=prev)  # first substep from s_0 = 1: max(keep, 1 - dv)
            np.maximum(prev, keep, out=prev)
            for row in rows[1:]:
                np.multiply(prev, keep, out=s_lag)
                np.subtract(prev, dv, out=row)
                np.maximum(row, s_lag, out=row)
                prev = row
            ssum, s = self._ssum, prev
            np.add.reduce(self._s_all, axis=0, out=ssum)
        else:
            # From 8 rows numpy may sum pairwise when the reduced axis ends up innermost (at E = 1 it
            # does): accumulate in the loop instead, one add per substep, in a fixed order.
            ssum, s = self._ssum, self._s_lag
            ssum.fill(0.0)
            s = self._s_all[0]
            s.fill(1.0)
            lag = self._s_all[1]
            for _ in range(self.p.substeps):
                np.multiply(s, keep, out=lag)
                np.subtract(s, dv, out=s)
                np.maximum(s, lag, out=s)
                np.add(ssum, s, out=ssum)
        # vel = cmd - s_m w ;  pos += sum_k dt * vel_k = period * cmd - dt * ssum * w
        np.multiply(w, s, out=tmp)
        np.subtract(cmd, tmp, out=vel)
        np.multiply(ssum, self._neg_dt, out=ssum)
        np.multiply(w, ssum, out=tmp)
        np.add(pos, tmp, out=pos)
        np.multiply(cmd, self._period_c, out=tmp)
        np.add(pos, tmp, out=pos)
