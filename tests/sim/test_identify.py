"""Fitting the surrogate dynamics to step tests: known constants come back; the fit never gets worse."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from swarmctl.mission.load import mission_from_dict
from swarmctl.sim.dynamics import DynamicsParams, make_stepper
from swarmctl.sim.identify import (
    PARAM_NAMES,
    StepRecord,
    dynamics_yaml,
    fit_dynamics,
    params_vector,
    simulate_records,
)

PERIOD_S = 0.3
START = DynamicsParams(2.0, 3.0, 0.35, 4, PERIOD_S)  # the mission defaults


def step_sequence(speed_m_s: float) -> list[tuple[float, float]]:
    v = speed_m_s  # the shape of swarmctl.vehicles.step_response.default_plan: +v, -v, 0 per axis, then at v/2
    return [(v, 0), (-v, 0), (0, 0), (0, v), (0, -v), (0, 0), (v / 2, 0), (-v / 2, 0), (0, 0),
            (0, v / 2), (0, -v / 2), (0, 0)]


def generate(true: DynamicsParams, speed_m_s: float, *, step_s: float = 3.0, drones: int = 2,
             noise_m_s: float = 0.0, seed: int = 0, phase_s: float = 0.0) -> list[StepRecord]:
    """Fly the sequence through the surrogate's stepper for ``true`` (its model, acceleration state and delay
    line persist across periods); sample the velocity after every period.

    ``phase_s`` shifts each drone's clock (drones are not sampled at the same instants)."""
    rng = np.random.default_rng(seed)
    periods = round(step_s / true.control_period_s)
    out = []
    for d in range(drones):
        t0 = d * phase_s
        pos = np.zeros((1, 2))
        vel = np.zeros((1, 2))
        stepper = make_stepper(true, (1,))
        cmd_t, cmd, t, v = [], [], [t0], [vel[0].copy()]
        k = 0
        for c in [(0.0, 0.0)] + step_sequence(speed_m_s):
            for _ in range(periods):
                cmd_t.append(t0 + k * true.control_period_s)
                cmd.append(c)
                stepper.step(pos, vel, np.array([c], dtype=np.float64))
                k += 1
                t.append(t0 + k * true.control_period_s)
                v.append(vel[0].copy())
        vel_m_s = np.array(v) + rng.normal(0.0, noise_m_s, (len(v), 2))
        out.append(StepRecord(d, np.array(cmd_t), np.array(cmd, dtype=np.float64), np.array(t), vel_m_s))
    return out


def test_replay_reproduces_step_dynamics_exactly() -> None:
    true = DynamicsParams(2.6, 4.0, 0.5, 4, PERIOD_S)
    recs = generate(true, 3.0, phase_s=0.13)
    for rec, sim in zip(recs, simulate_records(recs, true), strict=True):
        np.testing.assert_allclose(sim, rec.vel_m_s, atol=1e-9)


@pytest.mark.parametrize("delay_s", [0.0, 0.15, 0.3])
def test_the_guided_model_and_its_delay_are_fitted_back(delay_s: float) -> None:
    """ArduCopter's shaping (accel, jerk = accel / tau) behind a delay: all of it comes back from exact data,
    starting from other constants and another delay."""
    true = DynamicsParams(2.6, 2.5, 0.5, 4, PERIOD_S, "guided", delay_s)
    start = DynamicsParams(2.0, 3.0, 0.35, 4, PERIOD_S, "guided", 0.2)
    fit = fit_dynamics(generate(true, 3.3), start)
    np.testing.assert_allclose(params_vector(fit.fitted), params_vector(true), rtol=2e-3)
    # The jerk limit sets the onset of every response, whatever the size of the command, so a delay is seen
    # only to within one integration substep (0.075 s here): 0.15 s and 0.205 s fit these data to 3e-5 m/s.
    assert fit.fitted.delay_s == pytest.approx(delay_s, abs=PERIOD_S / 4) and fit.fitted.model == "guided"
    assert fit.overall_after_m_s < 1e-3 < fit.overall_before_m_s
    block = dynamics_yaml(fit.fitted)
    assert "model: guided" in block and f"delay_s: {fit.fitted.delay_s:.4g}"[:12] in block


def test_exact_data_is_fitted_back_from_the_mission_defaults() -> None:
    true = DynamicsParams(2.6, 4.0, 0.5, 4, PERIOD_S)
    fit = fit_dynamics(generate(true, 3.3), START)
    np.testing.assert_allclose(params_vector(fit.fitted), params_vector(true), rtol=1e-3)
    assert fit.overall_after_m_s < 1e-3 < fit.overall_before_m_s
    assert all(fit.excited.values()) and not fit.notes
    assert fit.fitted.substeps == START.substeps and fit.fitted.control_period_s == PERIOD_S


@settings(max_examples=6)
@given(
    vmax=st.floats(1.0, 4.0),
    amax=st.floats(1.5, 8.0),
    tau=st.floats(0.15, 0.8),
    seed=st.integers(0, 2**16),
)
def test_noisy_data_from_known_constants_is_fitted_back(vmax: float, amax: float, tau: float, seed: int) -> None:
    # Identifiable by design: the big step clips at the cap and saturates the acceleration limit, and every
    # step ends in the lag's exponential tail, which is long enough (amax * tau) to be seen through the noise.
    assume(1.3 * vmax / tau > 1.5 * amax)
    assume(amax * tau > 0.4)
    true = DynamicsParams(vmax, amax, tau, 4, PERIOD_S)
    noise = 0.02
    recs = generate(true, 1.3 * vmax, step_s=max(3.0, vmax / amax + 6 * tau), drones=1, noise_m_s=noise,
                    seed=seed)
    fit = fit_dynamics(recs, START)
    got, want = params_vector(fit.fitted), params_vector(true)
    assert np.all(np.abs(got / want - 1) < np.array([0.03, 0.15, 0.15])), (got, want)
    assert fit.overall_after_m_s <= fit.overall_before_m_s
    # Down to the noise (RMS of a 2-vector of N(0, noise^2) components is noise * sqrt 2).
    assert fit.overall_after_m_s < 1.25 * noise * np.sqrt(2)
    assert all(np.isfinite(fit.stderr[n]) for n in PARAM_NAMES)


@settings(max_examples=15)
@given(
    data=st.lists(st.tuples(st.floats(-3, 3), st.floats(-3, 3)), min_size=4, max_size=30),
    cmds=st.lists(st.tuples(st.floats(-4, 4), st.floats(-4, 4)), min_size=1, max_size=6),
    vmax=st.floats(0.2, 10.0),
    amax=st.floats(0.2, 20.0),
    tau=st.floats(0.02, 3.0),
)
def test_the_fit_is_never_worse_than_the_start(data, cmds, vmax, amax, tau) -> None:
    # Arbitrary velocities that no model explains: the fit must still not raise the error.
    t = np.arange(len(data)) * 0.1
    cmd_t = np.linspace(0.0, t[-1], len(cmds))
    rec = StepRecord(0, cmd_t, np.array(cmds, dtype=np.float64), t, np.array(data, dtype=np.float64))
    start = DynamicsParams(vmax, amax, tau, 4, PERIOD_S)
    fit = fit_dynamics([rec], start, max_nfev=40)
    assert fit.overall_after_m_s <= fit.overall_before_m_s
    assert np.all(fit.rms_after_m_s <= fit.rms_before_m_s + 1e-12) or fit.overall_after_m_s < fit.overall_before_m_s
    if fit.kept_start:
        assert fit.fitted == start


def test_a_speed_cap_never_reached_is_reported_as_unconstrained() -> None:
    true = DynamicsParams(3.0, 4.0, 0.4, 4, PERIOD_S)
    fit = fit_dynamics(generate(true, 2.0), START)  # every command below the cap
    assert not fit.excited["max_speed_m_s"]
    assert any(n.startswith("max_speed_m_s is not constrained") for n in fit.notes)
    # The constants that were exercised still come back.
    assert fit.fitted.time_constant_s == pytest.approx(0.4, rel=0.02)
    assert fit.fitted.max_accel_m_s2 == pytest.approx(4.0, rel=0.02)


def test_the_yaml_block_is_a_valid_mission_dynamics_section() -> None:
    import yaml

    p = DynamicsParams(2.345678, 3.5, 0.41234, 6, PERIOD_S)
    block = yaml.safe_load(dynamics_yaml(p))
    m = mission_from_dict({
        "name": "t", "origin": {"lat_deg": 0.0, "lon_deg": 0.0, "alt_m": 0.0},
        "drones": [{"start_m": [0.0, 0.0]}], "formation": {"targets_m": [[1.0, 1.0]]},
        **block,
    })
    assert m.dynamics.max_speed_m_s == 2.346 and m.dynamics.time_constant_s == 0.4123
    assert m.dynamics.substeps == 6


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"t_s": np.array([0.0, 0.0, 1.0])}, "sample times must increase"),
        ({"vel_m_s": np.zeros((3, 3))}, r"vel_m_s has shape \(3, 3\)"),
        ({"cmd_m_s": np.zeros((2, 2))}, "1 command times, 2 commands"),
        ({"vel_m_s": np.array([[0.0, 0.0], [np.nan, 0.0], [0.0, 0.0]])}, "vel_m_s has non-finite"),
    ],
)
def test_malformed_records_name_the_drone_and_the_field(kwargs, match) -> None:
    base = {"drone_id": 2, "cmd_t_s": np.array([0.0]), "cmd_m_s": np.zeros((1, 2)),
            "t_s": np.array([0.0, 0.1, 0.2]), "vel_m_s": np.zeros((3, 2))}
    with pytest.raises(ValueError, match=f"uav_2: {match}"):
        StepRecord(**{**base, **kwargs})
