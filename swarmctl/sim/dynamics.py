"""The surrogate's model of ArduCopter's GUIDED velocity loop.

Two models (``DynamicsParams.model``):

- ``guided`` (the default): what ArduCopter's position controller does with a GUIDED velocity target
  (``AC_PosControl::input_vel_accel_xy`` -> ``shape_vel_accel_xy`` in ArduPilot's ``AP_Math/control.cpp``).
  The acceleration toward the commanded velocity comes from a square-root controller on the velocity error
  (gain ``1 / time_constant_s``, so ``time_constant_s`` is ArduPilot's ``accel_max / jerk_max``), is limited to
  ``max_accel_m_s2``, and the acceleration itself may change by at most ``jerk_max = max_accel_m_s2 /
  time_constant_s`` per second: the acceleration is state, so a copter decelerates smoothly and does not stop
  dead when the command drops to zero. A command takes effect ``delay_s`` after it is sent (the setpoint ->
  motion -> telemetry latency that ``swarmctl sitl-identify`` measures).
- ``lag``: the first wave's acceleration-limited first-order lag (no jerk limit, no delay unless given).

Both clip the command to ``max_speed_m_s`` first. ``DynamicsStepper`` runs ``lag``, ``GuidedStepper`` runs
``guided``; ``make_stepper`` picks one. Every env may have its own constants (domain randomization):
``GuidedStepper.set_env_params``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

if TYPE_CHECKING:
    from swarmctl.mission import Mission

MODELS = ("guided", "lag")


@dataclass(frozen=True, slots=True)
class DynamicsParams:
    """Plain numbers for the hot path (built from ``DynamicsSpec`` and the control period)."""

    max_speed_m_s: float
    max_accel_m_s2: float
    time_constant_s: float
    substeps: int
    control_period_s: float
    model: str = "lag"
    delay_s: float = 0.0

    @property
    def max_jerk_m_s3(self) -> float:
        """The ``guided`` model's jerk limit, ``max_accel_m_s2 / time_constant_s`` (ArduPilot's PSC_JERK_XY)."""
        return self.max_accel_m_s2 / self.time_constant_s

    @classmethod
    def from_mission(cls, mission: Mission) -> DynamicsParams:
        """The mission's ``dynamics:`` as they are: the vehicle's model (what ``sitl-identify`` fits)."""
        d = mission.dynamics
        return cls(d.max_speed_m_s, d.max_accel_m_s2, d.time_constant_s, d.substeps, mission.control_period_s,
                   d.model, d.delay_s)

    @classmethod
    def as_flown(cls, mission: Mission) -> DynamicsParams:
        """``from_mission`` with the command clipped where the flight's safety clamp clips it
        (``min(dynamics.max_speed_m_s, safety.max_speed_m_s)``): what the surrogate trains and evaluates on, so
        training sees the limits that flight imposes."""
        p = cls.from_mission(mission)
        return cls(min(p.max_speed_m_s, mission.safety.max_speed_m_s), p.max_accel_m_s2, p.time_constant_s,
                   p.substeps, p.control_period_s, p.model, p.delay_s)


class Stepper(Protocol):
    """Advances a fixed batch of drones by one control period, in place (``DynamicsStepper``, ``GuidedStepper``)."""

    def step(self, pos_m: np.ndarray, vel_m_s: np.ndarray, cmd_m_s: np.ndarray) -> None: ...

    def reset(self, mask: np.ndarray | None = None) -> None: ...

    def state_dict(self) -> dict[str, Any]:
        """The state beyond position and velocity (plain values and arrays), for an exact resume."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


def make_stepper(p: DynamicsParams, batch_shape: tuple[int, ...]) -> Stepper:
    """The stepper of ``p.model`` for ``batch_shape`` (e.g. (E, A)); a ``lag`` model with a delay is a guided
    stepper's delay line in front of the lag (``GuidedStepper(lag=True)``)."""
    if p.model not in MODELS:
        raise ValueError(f"unknown dynamics model {p.model!r}; expected one of {MODELS}")
    if p.model == "lag" and p.delay_s == 0.0:
        return DynamicsStepper(p, batch_shape)
    return GuidedStepper(p, batch_shape, lag=p.model == "lag")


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
    make_stepper(p, pos.shape[:-1]).step(pos, vel, np.asarray(cmd_m_s, dtype=np.float64))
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
        self._views: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None] | None = None

    def reset(self, mask: np.ndarray | None = None) -> None:
        """The lag model has no state besides position and velocity."""

    def state_dict(self) -> dict[str, Any]:
        """Nothing: the lag model has no state besides position and velocity."""
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Nothing to restore (``state_dict``)."""

    def _complex_views(self, pos_m: np.ndarray, vel_m_s: np.ndarray, cmd_m_s: np.ndarray) -> tuple:
        # The world passes the same arrays every step: build their complex views once.
        v = self._views
        if v is None or v[0] is not pos_m or v[1] is not vel_m_s or v[2] is not cmd_m_s:
            cmd = cmd_m_s if cmd_m_s.flags.c_contiguous and cmd_m_s.dtype == np.float64 else None
            cmd_c = cmd.view(np.complex128)[..., 0] if cmd is not None else None
            new = (pos_m, vel_m_s, cmd_m_s, pos_m.view(np.complex128)[..., 0],
                   vel_m_s.view(np.complex128)[..., 0], cmd_c)
            if cmd_c is not None:
                self._views = new
            return new[3], new[4], new[5]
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


def sqrt_correction(err: np.ndarray, p: np.ndarray | float, second_ord_lim: np.ndarray | float,
                    dt_s: float) -> np.ndarray:
    """ArduPilot's ``sqrt_controller`` on a non-negative error magnitude: ``err * p`` near zero, a square root
    beyond ``second_ord_lim / p**2`` (so the rate of change of the output stays within ``second_ord_lim``), and
    never more than ``err / dt_s`` (no overshoot within one step).

    Shapes:
        err: any; p, second_ord_lim: broadcastable to it. Returns the same shape as err.
    """
    linear = err * p
    lin_dist = second_ord_lim / (np.asarray(p) ** 2)
    root = np.sqrt(np.maximum(2.0 * second_ord_lim * (err - 0.5 * lin_dist), 0.0))
    return np.minimum(np.where(err > lin_dist, root, linear), err / dt_s)


class GuidedStepper:
    """In-place ``guided`` model (see the module docstring) for a fixed batch shape, with a command delay line.

    State beyond position and velocity: each drone's acceleration (jerk-limited) and the commands of the last
    ``ceil(delay / period) + 1`` control periods. Substep ``j`` of a period flies the command that was sent
    ``delay_s`` earlier: with the delay ``d`` substeps, the command of ``ceil((d - j) / S)`` periods ago. All of it
    is batch array code (2-vectors as complex numbers), the same for every batch size, so a batched step
    equals stepping each env alone. ``lag=True`` runs the first-order lag model behind the same delay line.

    Per-env constants (domain randomization): ``set_env_params(max_accel_m_s2=(E,), time_constant_s=(E,),
    delay_s=(E,))`` for a batch shape (E, A); the delay line is sized for ``max_delay_s``.

    Shapes:
        batch_shape: e.g. (E, A). ``step`` takes pos_m, vel_m_s, cmd_m_s of batch_shape + (2,), float64;
        pos_m and vel_m_s C-contiguous (updated in place).
    """

    def __init__(self, p: DynamicsParams, batch_shape: tuple[int, ...], *, lag: bool = False,
                 max_delay_s: float | None = None) -> None:
        self.p = p
        self.lag = lag
        self.batch_shape = tuple(batch_shape)
        self.substeps = int(p.substeps)
        self.dt_s = p.control_period_s / p.substeps
        max_delay_s = p.delay_s if max_delay_s is None else max(max_delay_s, p.delay_s)
        self._periods = int(np.ceil(round((max_delay_s / self.dt_s + 1) / p.substeps, 9))) + 1
        self._hist = np.zeros((self._periods,) + self.batch_shape, dtype=np.complex128)
        self._ptr = 0
        self._acc = np.zeros(self.batch_shape, dtype=np.complex128)
        if not self.batch_shape:
            raise ValueError("GuidedStepper needs a batch shape, e.g. (E, A)")
        self._env_axis = (slice(None),) + (None,) * (len(self.batch_shape) - 1)
        shape, f = self.batch_shape, np.float64
        self._bufs = {n: np.empty(shape, dtype=f) for n in ("e", "lin", "root", "tmp", "c", "dan")}
        self._cbufs = {n: np.empty(shape, dtype=np.complex128) for n in ("w", "da", "cw")}
        self._gt = np.empty(shape, dtype=bool)
        # 0-d constants of matching dtype: numpy converts Python scalars on every call.
        self._c_inv_dt = np.array(f(1.0 / self.dt_s))
        self._c_dt = np.array(np.complex128(self.dt_s))
        self._c_tiny = np.array(f(1e-300))
        self._c_zero = np.array(f(0.0))
        self._c_one = np.array(f(1.0))
        self._c_vmax = np.array(f(p.max_speed_m_s))
        e = self.batch_shape[0]
        self.set_env_params(np.full(e, p.max_accel_m_s2), np.full(e, p.time_constant_s), np.full(e, p.delay_s))

    def set_env_params(self, max_accel_m_s2: np.ndarray, time_constant_s: np.ndarray, delay_s: np.ndarray) -> None:
        """Give every env (the first batch axis) its own constants.

        Shapes:
            max_accel_m_s2, time_constant_s, delay_s: (E,).
        """
        ax = self._env_axis
        amax = np.asarray(max_accel_m_s2, dtype=np.float64)[ax]
        tau = np.asarray(time_constant_s, dtype=np.float64)[ax]
        # (E, 1, ...) constants, broadcast over the drones
        self._amax = amax
        self._amax_dt = amax * self.dt_s
        self._kp = 1.0 / tau
        self._jerk = amax / tau
        self._jerk_dt = self._jerk * self.dt_s
        self._gain = np.minimum(1.0, self.dt_s / tau)
        self._c_lin = self._jerk / self._kp**2  # where the square-root controller leaves its linear part
        self._c_two_j = 2.0 * self._jerk
        self._c_j_lin = self._jerk * self._c_lin  # 2 J (e - lin / 2) = 2 J e - J lin
        d = np.asarray(delay_s, dtype=np.float64) / self.dt_s  # the delay in substeps, (E,)
        full = np.floor(d + 1e-9)
        frac = np.where(d - full > 1e-9, d - full, 0.0)
        if (np.ceil((full + 1) / self.substeps) + 1 > self._periods).any():
            raise ValueError(f"delay {np.max(delay_s):g} s is longer than the delay line was sized for")
        j = np.arange(self.substeps)[:, None]
        # Substep j flies (1 - frac) of the command in force at substep j - full and frac of the one before
        # (the mean command over the substep, as sitl-identify's replay has it), each from `ago` periods back.
        self._ago = np.ceil((full[None, :] - j) / self.substeps).clip(min=0).astype(np.int64)  # (S, E)
        self._ago_b = np.ceil((full[None, :] + 1 - j) / self.substeps).clip(min=0).astype(np.int64)
        self._frac = frac[self._env_axis]
        self._has_frac = bool((frac > 0).any())
        self._uniform = bool((self._ago == self._ago[:, :1]).all() and (self._ago_b == self._ago_b[:, :1]).all())
        self._env_index = np.arange(len(d))

    @property
    def acc_m_s2(self) -> np.ndarray:
        """Each drone's acceleration state (complex: x + iy), writable (e.g. to carry it into a new stepper)."""
        return self._acc

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Zero the acceleration and the delay line (a hovering copter) of every env, or of the masked envs."""
        if mask is None or np.all(mask):
            self._acc.fill(0.0)
            self._hist.fill(0.0)
        else:
            self._acc[mask] = 0.0
            self._hist[:, mask] = 0.0

    def state_dict(self) -> dict[str, Any]:
        """The delay line, its write position and the acceleration state (copies), for an exact resume. The
        per-env constants are not included: whoever set them (``set_env_params``) restores them."""
        return {"hist": self._hist.copy(), "ptr": int(self._ptr), "acc": self._acc.copy()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore ``state_dict()`` in place; ValueError if it is for another batch shape or delay line."""
        hist, acc = np.asarray(state["hist"]), np.asarray(state["acc"])
        if hist.shape != self._hist.shape or acc.shape != self._acc.shape:
            raise ValueError(f"stepper state of shape {hist.shape} does not fit this stepper's {self._hist.shape}")
        self._hist[...] = hist
        self._acc[...] = acc
        self._ptr = int(state["ptr"])

    def _command(self, j: int) -> np.ndarray:
        """The command flown in substep ``j`` of this period, (batch) complex."""
        h, per = self._hist, self._periods
        if self._uniform:
            a = h[(self._ptr - int(self._ago[j, 0])) % per]
        else:
            a = h[(self._ptr - self._ago[j]) % per, self._env_index]
        if not self._has_frac:
            return a
        if self._uniform:
            b = h[(self._ptr - int(self._ago_b[j, 0])) % per]
        else:
            b = h[(self._ptr - self._ago_b[j]) % per, self._env_index]
        return a + (b - a) * self._frac

    def step(self, pos_m: np.ndarray, vel_m_s: np.ndarray, cmd_m_s: np.ndarray) -> None:
        """Advance ``pos_m`` and ``vel_m_s`` in place by one control period under command ``cmd_m_s``."""
        b, cb = self._bufs, self._cbufs
        e, lin, root, tmp, c, dan = b["e"], b["lin"], b["root"], b["tmp"], b["c"], b["dan"]
        w, da, cw = cb["w"], cb["da"], cb["cw"]
        pos = pos_m.view(np.complex128)[..., 0]
        vel = vel_m_s.view(np.complex128)[..., 0]
        self._ptr = (self._ptr + 1) % self._periods
        new = self._hist[self._ptr]
        new.real = cmd_m_s[..., 0]
        new.imag = cmd_m_s[..., 1]
        np.abs(new, out=tmp)  # clip the command to max speed, direction kept
        np.maximum(tmp, self._c_vmax, out=tmp)
        np.divide(self._c_vmax, tmp, out=tmp)
        np.multiply(new, tmp, out=new)
        acc = self._acc
        for j in range(self.substeps):
            np.subtract(self._command(j), vel, out=w)
            np.abs(w, out=e)
            if self.lag:
                np.maximum(e, self._c_tiny, out=tmp)
                np.divide(self._amax_dt, tmp, out=tmp)
                np.minimum(tmp, self._gain, out=tmp)
                np.multiply(w, tmp, out=da)
                np.add(vel, da, out=vel)
            else:
                # the square-root controller (ArduPilot's sqrt_controller) on |w|, then the accel limit
                np.multiply(e, self._kp, out=lin)
                np.multiply(e, self._c_two_j, out=root)
                np.subtract(root, self._c_j_lin, out=root)
                np.maximum(root, self._c_zero, out=root)
                np.sqrt(root, out=root)
                np.greater(e, self._c_lin, out=self._gt)
                np.copyto(lin, root, where=self._gt)
                np.multiply(e, self._c_inv_dt, out=tmp)
                np.minimum(lin, tmp, out=c)
                np.minimum(c, self._amax, out=c)
                np.maximum(e, self._c_tiny, out=tmp)
                np.divide(c, tmp, out=c)
                # jerk limit: the acceleration moves toward its target by at most jerk * dt
                np.multiply(w, c, out=cw)
                np.subtract(cw, acc, out=da)
                np.abs(da, out=dan)
                np.maximum(dan, self._c_tiny, out=dan)
                np.divide(self._jerk_dt, dan, out=dan)
                np.minimum(dan, self._c_one, out=dan)
                np.multiply(da, dan, out=da)
                np.add(acc, da, out=acc)
                np.multiply(acc, self._c_dt, out=cw)
                np.add(vel, cw, out=vel)
            np.multiply(vel, self._c_dt, out=cw)
            np.add(pos, cw, out=pos)
