"""The sine-test experiment and its runners on the core, the FMU and the master (cosim/studies/sysid/experiment.py).

The friction test checks what physics says friction must (and must not) change.
"""

import math

import numpy as np
import pytest
from sysid_helpers import relative_errors, state_space_frf

from cosim.base.paper import EQ14, TABLE_II
from cosim.studies import sysid


def test_table_ii_grid():
    freq = sysid.table_ii_frequencies()
    assert len(freq) == 51
    np.testing.assert_allclose(freq, 1.0 * 1.0615 ** np.arange(51), rtol=1e-12)
    short = sysid.table_ii_frequencies(6)
    assert short[0] == pytest.approx(1.0) and short[-1] == pytest.approx(1.0615 ** 50)
    np.testing.assert_allclose(np.diff(np.log(short)), np.log(1.0615) * 10, rtol=1e-12)


def test_sine_fit_takes_out_offset_and_drift():
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 3.3, 1e-3)
    f = 2.7
    w = 2 * np.pi * f
    # A decaying transient before t_start, then a sine riding on an offset and a ramp.
    y = (0.8 * np.cos(w * t) - 0.35 * np.sin(w * t) + 5.0 + 2.0 * t
         + 3.0 * np.exp(-t / 0.05) + rng.normal(0.0, 1e-3, t.size))
    (phasor,), periods = sysid.fit_sine(t, y[:, None], f, t_start=1.0)
    assert periods == math.floor((t[-1] - 1.0) * f)
    assert phasor == pytest.approx(0.8 + 0.35j, abs=2e-4)
    with pytest.raises(ValueError):
        sysid.fit_sine(t, y, f, t_start=t[-1] - 0.5 / f)


def test_synthetic_experiment_on_the_core_recovers_eq14_with_noise():
    # Table II's 51 frequencies, one amplitude (the plant is linear with F_c = 0), 1 % noise.
    runner = sysid.CoreSineRunner()
    frf = sysid.run_experiment(runner, amplitudes_nm=[7.0], noise=0.01, seed=11)
    assert len(frf) == 51
    # The estimated magnitudes are the plant's frequency response (transient and drift handled).
    expected = state_space_frf(frf.freq_hz, **EQ14, K_m=TABLE_II["K_m"])
    for measured, exact in zip((frf.mag_theta2_per_iq, frf.mag_tau_s_per_iq, frf.mag_theta2_per_tau_s),
                               expected):
        np.testing.assert_allclose(measured, exact, rtol=2e-3)
    result = sysid.identify(frf, K=EQ14["K"])
    for name, error in relative_errors(result.parameters, EQ14).items():
        assert abs(error) < 0.02, (name, error)
        assert 0.0 < result.std[name] < 0.02 * EQ14[name]
    assert result.residual_rms < 0.01
    assert result.wheel.at_bound == () and result.column.at_bound == ()


def test_current_is_the_measured_one_not_the_command():
    # i_q is tau_a / K_m: behind the command by the motor lag G_m = w_m/(s + w_m).
    f, amplitude, K_m = 15.0, 7.0, 0.8
    runner = sysid.CoreSineRunner({"omega_m": 2 * np.pi * 20.0}, K_m=K_m)
    time, i_q, _, _ = runner(f, amplitude, 1.0, 1e-4)
    (phasor,), _ = sysid.fit_sine(time, i_q[:, None], f, t_start=0.5)
    lag = 1.0 / (1.0 + 1j * f / 20.0)
    # The command A sin(w t) is held over each step: on average half a step late.
    hold = np.exp(-1j * np.pi * f * 1e-4)
    assert phasor == pytest.approx(-1j * amplitude / K_m * lag * hold, rel=1e-4)


def test_friction_biases_the_column_fit_but_not_the_wheel_fit():
    truth = sysid.synthetic_plant_parameters({"F_c": 2.0})
    settings = sysid.SweepSettings(settle_s=1.5, measure_s=0.5)
    frf = sysid.run_experiment(sysid.CoreSineRunner({"F_c": 2.0}), sysid.table_ii_frequencies(6),
                               [5.0, 9.0], settings)
    small, large = frf.amplitude_nm == 5.0, frf.amplitude_nm == 9.0
    # Friction makes theta_2/i_q depend on the amplitude (more so at low frequency)...
    ratio = frf.mag_theta2_per_iq[large] / frf.mag_theta2_per_iq[small]
    assert ratio[0] > 1.2
    # ...but theta_2/tau_s involves only the wheel, on which no friction acts.
    np.testing.assert_allclose(frf.mag_theta2_per_tau_s[large], frf.mag_theta2_per_tau_s[small], rtol=5e-3)
    result = sysid.identify(frf, K=truth["K"])
    errors = relative_errors(result.parameters, truth)
    assert abs(errors["J1"]) < 0.02 and abs(errors["C1"]) < 0.02
    # Friction dissipates: the equivalent column damping is higher, and the fit shows the misfit.
    assert errors["C2"] > 0.2
    assert result.column.residual_rms > 10 * result.wheel.residual_rms


def test_fmu_experiment_agrees_with_the_core(fmu_paths):
    frequencies = sysid.table_ii_frequencies(6)
    settings = sysid.SweepSettings(settle_s=1.5, measure_s=0.3, min_periods=2)
    params = {"J2": 0.13, "C2": 1.2}
    core = sysid.run_experiment(sysid.CoreSineRunner(params), frequencies, [9.0], settings)
    with sysid.FmuSineRunner(fmu_paths["plant"], params) as runner:
        fmu = sysid.run_experiment(runner, frequencies, [9.0], settings)
        # The runner restarts from rest: a repeated sine gives the same record.
        first = runner(3.0, 5.0, 0.2, 2e-4)
        again = runner(3.0, 5.0, 0.2, 2e-4)
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a, b)
    for name in ("mag_theta2_per_iq", "mag_tau_s_per_iq", "mag_theta2_per_tau_s"):
        np.testing.assert_allclose(getattr(fmu, name), getattr(core, name), rtol=1e-9)
    truth = sysid.synthetic_plant_parameters(params)
    result = sysid.identify(fmu, K=truth["K"])
    for name, error in relative_errors(result.parameters, truth).items():
        assert abs(error) < 0.02, (name, error)


def test_fmu_runner_gives_the_same_record_through_the_c_helper_and_ctypes(fmu_paths, monkeypatch):
    records = {}
    from cosim.hosting import fmi_stage

    for way in ("1", "0"):
        if way == "0":  # as without a compiler
            monkeypatch.setattr(fmi_stage, "load", lambda: None)
        with sysid.FmuSineRunner(fmu_paths["plant"], {"J2": 0.13}) as runner:
            assert (runner._stage is not None) == (way == "1")
            records[way] = runner(3.0, 5.0, 0.2, 2e-4)
    for a, b in zip(records["1"], records["0"]):
        assert a.tobytes() == b.tobytes()


def test_bad_synthetic_plant_is_refused():
    with pytest.raises(ValueError, match="J1"):
        sysid.CoreSineRunner({"J1": -1.0})
    with pytest.raises(KeyError):
        sysid.CoreSineRunner({"no_such": 1.0})
