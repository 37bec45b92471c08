"""System identification (issue 6, paper Sec. II-B): the experiment, the fit, the files, the CLI.

Expectations are independent of the code under test: the frequency responses
come from a state-space model written here from the spec's equations, the
true parameters are the ones the data were made with, and the friction test
checks what physics says friction must (and must not) change.
"""

import json
import math
import re

import numpy as np
import pytest

from cosim import cli, sysid
from cosim.cliargs import UsageError
from cosim.paper import EQ14, TABLE_II

FITTED = ("J1", "C1", "J2", "C2")


def state_space_frf(freq_hz, J1, C1, J2, C2, K, K_m):
    """|theta_2/i_q|, |tau_s/i_q|, |theta_2/tau_s| of the two-mass ODEs (spec section 1), tau_h = tau_l = 0.

    States (theta_1, omega_1, theta_2, omega_2), input tau_a = K_m * i_q.
    """
    A = np.array([[0.0, 1.0, 0.0, 0.0],
                  [-K / J1, -C1 / J1, K / J1, 0.0],
                  [0.0, 0.0, 0.0, 1.0],
                  [K / J2, 0.0, -K / J2, -C2 / J2]])
    B = np.array([0.0, 0.0, 0.0, K_m / J2])
    theta2, tau_s = [], []
    for f in np.atleast_1d(freq_hz):
        x = np.linalg.solve(2j * np.pi * f * np.eye(4) - A, B)
        theta2.append(x[2])
        tau_s.append(K * (x[0] - x[2]))
    theta2, tau_s = np.array(theta2), np.array(tau_s)
    return np.abs(theta2), np.abs(tau_s), np.abs(theta2 / tau_s)


def relative_errors(found, truth):
    return {name: found[name] / truth[name] - 1.0 for name in FITTED}


def run_cli(capsys, *argv):
    status = cli.main(["identify", *map(str, argv)])
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def write_csv(path, header, rows):
    with open(path, "w") as handle:
        handle.write(",".join(header) + "\n")
        for row in rows:
            handle.write(",".join(str(v) for v in row) + "\n")
    return path


# ---------------------------------------------------------------- model and sine fit

def test_eqs_11_to_13_match_the_plant_equations():
    freq = np.geomspace(0.5, 40.0, 200)
    params = dict(J1=0.05, C1=0.3, J2=0.13, C2=1.1, K=160.0)
    expected = state_space_frf(freq, **params, K_m=0.9)
    model = sysid.model_frf(freq, **params, K_m=0.9)
    np.testing.assert_allclose(model.mag_theta2_per_iq, expected[0], rtol=1e-10)
    np.testing.assert_allclose(model.mag_tau_s_per_iq, expected[1], rtol=1e-10)
    np.testing.assert_allclose(model.mag_theta2_per_tau_s, expected[2], rtol=1e-10)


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


# ---------------------------------------------------------------- the synthetic experiment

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
    for way in ("1", "0"):
        monkeypatch.setenv("EPS_COSIM_C_STAGE", way)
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


# ---------------------------------------------------------------- the fit

def random_plant(rng):
    """A plausible column EPS: about +-40 % around eq. 14, antiresonance inside the sweep."""
    return dict(K=rng.uniform(100.0, 200.0), J1=rng.uniform(0.03, 0.06), C1=rng.uniform(0.15, 0.4),
                J2=rng.uniform(0.07, 0.16), C2=rng.uniform(0.8, 2.0))


def test_frf_files_of_random_plants_are_recovered(tmp_path, capsys):
    rng = np.random.default_rng(2017)
    freq = np.tile(sysid.table_ii_frequencies(), 3)  # three amplitudes per frequency, as Table II
    for trial in range(6):
        plant = random_plant(rng)
        K_m = rng.uniform(0.5, 1.5)
        mags = state_space_frf(freq, **plant, K_m=K_m)
        # 1 % multiplicative measurement noise on every magnitude.
        noisy = [m * np.exp(rng.normal(0.0, 0.01, m.size)) for m in mags]
        path = write_csv(tmp_path / f"plant{trial}.csv", sysid.FRF_COLUMNS, zip(freq, *noisy))
        status, out, err = run_cli(capsys, "--frf", path, "--param", f"plant.K={plant['K']!r}",
                                   "--km", repr(K_m), "--json")
        assert status == 0, err
        found = json.loads(out)
        assert found["K"] == pytest.approx(plant["K"]) and found["K_m"] == pytest.approx(K_m)
        for name, error in relative_errors(found, plant).items():
            assert abs(error) < 0.02, (trial, name, error, plant)
        # The residual is the noise level (1 % in ln units), not a misfit.
        assert 0.005 < found["residual"] < 0.02


def test_uncertainty_matches_the_scatter():
    rng = np.random.default_rng(5)
    freq = sysid.table_ii_frequencies()
    exact = state_space_frf(freq, **EQ14, K_m=TABLE_II["K_m"])
    estimates, stds = [], []
    for _ in range(30):
        noisy = [m * np.exp(rng.normal(0.0, 0.02, m.size)) for m in exact]
        result = sysid.identify(sysid.FrequencyResponse(freq, *noisy), K=EQ14["K"])
        estimates.append([result.parameters[n] for n in FITTED])
        stds.append([result.std[n] for n in FITTED])
    estimates, stds = np.array(estimates), np.array(stds)
    scatter = estimates.std(axis=0, ddof=1)
    predicted = stds.mean(axis=0)
    # 30 samples: the sample standard deviation is within about +-35 % of the true one.
    np.testing.assert_array_less(0.6 * predicted, scatter)
    np.testing.assert_array_less(scatter, 1.6 * predicted)
    inside = np.abs(estimates - np.array([EQ14[n] for n in FITTED])) < 2.0 * stds
    assert np.all(inside.mean(axis=0) >= 0.8)


def test_log_fit_finds_a_plant_far_from_the_defaults():
    plant = dict(K=90.0, J1=0.02, C1=0.05, J2=0.6, C2=6.0)
    freq = sysid.table_ii_frequencies(40)
    mags = state_space_frf(freq, **plant, K_m=1.2)
    result = sysid.identify(sysid.FrequencyResponse(freq, *mags), K=plant["K"], K_m=1.2)
    for name, error in relative_errors(result.parameters, plant).items():
        assert abs(error) < 1e-6, (name, error)


# ---------------------------------------------------------------- time-series files

def test_timeseries_file_gives_the_same_fit_as_the_records(tmp_path, capsys):
    settings = sysid.SweepSettings(step_s=1e-3, settle_s=1.2, measure_s=0.4)
    frequencies = sysid.table_ii_frequencies(6)
    _, records = sysid.run_experiment(sysid.CoreSineRunner({"C1": 0.3}), frequencies, [7.0], settings,
                                      noise=0.01, seed=4, keep_records=True)
    path = tmp_path / "sweep.csv"
    sysid.write_timeseries_csv(path, records, pause_s=0.05)
    # A rig's file: no segment column, pauses marked freq_hz = 0 between the sines.
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    keep = [i for i, name in enumerate(header) if name not in ("segment", "amplitude_nm")]
    rig = [",".join(header[i] for i in keep)]
    last_time = None
    for line in lines[1:]:
        fields = line.split(",")
        time = float(fields[0])
        if last_time is not None and time - last_time > 0.01:
            rig.append(f"{last_time + 0.02!r},0.001,0.0,0.0,0")  # a pause sample
        rig.append(",".join(fields[i] for i in keep))
        last_time = time
    rig_path = tmp_path / "rig.csv"
    rig_path.write_text("\n".join(rig) + "\n")

    read = sysid.read_timeseries_csv(rig_path, settle_s=1.2)
    assert [r.frequency_hz for r in read] == pytest.approx(list(frequencies))
    direct = sysid.frf_from_records(records)
    from_file = sysid.frf_from_records(read)
    np.testing.assert_allclose(from_file.mag_theta2_per_iq, direct.mag_theta2_per_iq, rtol=1e-8)
    np.testing.assert_allclose(from_file.mag_theta2_per_tau_s, direct.mag_theta2_per_tau_s, rtol=1e-8)

    status, out, err = run_cli(capsys, "--timeseries", rig_path, "--settle", "1.2", "--json",
                               "--write-frf", tmp_path / "frf.csv")
    assert status == 0, err
    found = json.loads(out)
    truth = sysid.synthetic_plant_parameters({"C1": 0.3})
    for name, error in relative_errors(found, truth).items():
        assert abs(error) < 0.02, (name, error)
    again = sysid.read_frf_csv(tmp_path / "frf.csv")
    np.testing.assert_allclose(again.mag_theta2_per_iq, direct.mag_theta2_per_iq, rtol=1e-8)


def test_a_rigs_file_without_frequencies_is_cut_into_its_sines(tmp_path, capsys):
    """The issue's format, time,i_q,theta_2,tau_s: the sines are found in the current."""
    settings = sysid.SweepSettings(step_s=1e-3, settle_s=1.2, measure_s=0.4)
    frequencies = sysid.table_ii_frequencies(6)
    truth = sysid.synthetic_plant_parameters({"C1": 0.3})
    _, records = sysid.run_experiment(sysid.CoreSineRunner({"C1": 0.3}), frequencies, [5.0, 7.0, 9.0], settings,
                                      noise=0.01, seed=4, keep_records=True)
    path = tmp_path / "sweep.csv"
    sysid.write_timeseries_csv(path, records, pause_s=0.05)  # three amplitudes per frequency, a pause between
    bare = tmp_path / "rig.csv"
    bare.write_text("".join(",".join(line.split(",")[:4]) + "\n" for line in path.read_text().splitlines()))
    assert bare.read_text().splitlines()[0] == "time,i_q,theta_2,tau_s"

    read = sysid.read_timeseries_csv(bare, settle_s=1.2)
    assert [r.frequency_hz for r in read] == pytest.approx([r.frequency_hz for r in records], rel=2e-3)
    # Each sine is found whole but for the few samples of its start inside the band around zero.
    for found, written in zip(read, records):
        assert 0 <= len(written.time) - len(found.time) < 0.02 * len(written.time)
    direct, from_file = sysid.frf_from_records(records), sysid.frf_from_records(read)
    np.testing.assert_allclose(from_file.mag_theta2_per_iq, direct.mag_theta2_per_iq, rtol=3e-3)
    np.testing.assert_allclose(from_file.mag_theta2_per_tau_s, direct.mag_theta2_per_tau_s, rtol=3e-3)

    status, out, err = run_cli(capsys, "--timeseries", bare, "--settle", "1.2", "--json")
    assert status == 0, err
    for name, error in relative_errors(json.loads(out), truth).items():
        assert abs(error) < 0.02, (name, error)


def test_sine_segments_splits_where_the_frequency_steps():
    step = 1e-3
    time = np.arange(0.0, 6.0, step)
    frequency = np.where(time < 3.0, 4.0, 7.0)
    phase = np.where(time < 3.0, 2 * np.pi * 4.0 * time, 2 * np.pi * 7.0 * (time - 3.0))
    segments = sysid.sine_segments(time, np.sin(phase))
    assert [round(f, 6) for _, _, f in segments] == [4.0, 7.0]
    (lo_a, hi_a, _), (lo_b, hi_b, _) = segments
    assert time[lo_a] < 0.01 and abs(time[hi_a] - 3.0) < 0.02 and abs(time[lo_b] - 3.0) < 0.02
    assert time[hi_b] > 5.97
    assert np.all(frequency[lo_a:hi_a + 1] == 4.0) and np.all(frequency[lo_b:hi_b + 1] == 7.0)
    assert sysid.sine_segments(time, np.zeros_like(time)) == []


def test_a_file_without_frequencies_and_without_sines_exits_2(tmp_path, capsys):
    rows = [[k * 1e-3, 0.0, 0.0, 0.0] for k in range(2000)]
    path = write_csv(tmp_path / "flat.csv", sysid.TIMESERIES_COLUMNS, rows)
    status, out, err = run_cli(capsys, "--timeseries", path)
    assert status == 2 and str(path) in err and "only 0 distinct sine frequencies found in i_q" in err


# ---------------------------------------------------------------- bad files

GOOD_FRF = [(f, 0.01 / f ** 2, 0.3, 0.01 / f ** 2 / 0.3) for f in (1.0, 2.0, 3.0, 5.0, 8.0, 13.0)]


@pytest.mark.parametrize("header, rows, line, problem", [
    (("freq_hz", "mag_theta2_per_iq", "mag_tau_s_per_iq"), GOOD_FRF, 1, "mag_theta2_per_tau_s"),
    (sysid.FRF_COLUMNS, GOOD_FRF[:2] + [(3.0, "abc", 0.3, 0.1)] + GOOD_FRF[3:], 4, "not a number"),
    (sysid.FRF_COLUMNS, GOOD_FRF[:4] + [(5.0, 0.01, 0.3, "nan")] + GOOD_FRF[5:], 6, "not a finite number"),
    (sysid.FRF_COLUMNS, GOOD_FRF[:3] + [(5.0, 0.0, 0.3, 0.1)] + GOOD_FRF[4:], 5, "must be > 0"),
    (sysid.FRF_COLUMNS, GOOD_FRF[:1] + [(2.0, 0.01, -0.3, 0.1)] + GOOD_FRF[2:], 3, "must be > 0"),
    (sysid.FRF_COLUMNS, GOOD_FRF[:4] + GOOD_FRF[:4], 2, "only 4 distinct frequencies"),
    (sysid.FRF_COLUMNS, [GOOD_FRF[0][:3]] + GOOD_FRF[1:], 2, "3 values for 4 columns"),
])
def test_bad_frf_files_exit_2_naming_file_line_and_problem(tmp_path, capsys, header, rows, line, problem):
    path = write_csv(tmp_path / "bad.csv", header, rows)
    status, out, err = run_cli(capsys, "--frf", path)
    assert status == 2
    assert str(path) in err and re.search(rf"\blines? {line}\b", err) and problem in err
    assert "Traceback" not in err and out == ""


def test_empty_and_missing_frf_files(tmp_path, capsys):
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    status, _, err = run_cli(capsys, "--frf", empty)
    assert status == 2 and str(empty) in err and "empty" in err
    status, _, err = run_cli(capsys, "--frf", tmp_path / "absent.csv")
    assert status == 2 and "absent.csv" in err


def test_frf_file_without_tau_s_column_and_with_comments(tmp_path):
    freq = sysid.table_ii_frequencies(8)
    mags = state_space_frf(freq, **EQ14, K_m=TABLE_II["K_m"])
    path = tmp_path / "frf.csv"
    text = "# measured on the rig\nmag_theta2_per_tau_s,freq_hz,mag_theta2_per_iq,note\n"
    text += "".join(f"{c:.17g},{f:.17g},{a:.17g},x\n" for f, a, c in zip(freq, mags[0], mags[2]))
    path.write_text(text)
    frf = sysid.read_frf_csv(path)
    np.testing.assert_allclose(frf.mag_tau_s_per_iq, mags[1], rtol=1e-12)


def _timeseries_rows(segments, step=1e-3, length=1.0):
    rows, t = [], 0.0
    for f in segments:
        for k in range(int(length / step)):
            rows.append([t, math.sin(2 * math.pi * f * t), 0.01 * math.sin(2 * math.pi * f * t + 1.0),
                         0.3 * math.cos(2 * math.pi * f * t), f])
            t += step
    return rows


@pytest.mark.parametrize("edit, line, problem", [
    (lambda rows: [r[:3] + r[4:] for r in rows], 1, "missing column(s) tau_s"),
    (lambda rows: rows[:9] + [[rows[9][0], "x", *rows[9][2:]]] + rows[10:], 11, "not a number"),
    (lambda rows: rows[:99] + [[rows[98][0], *rows[99][1:]]] + rows[100:], 101, "does not increase"),
    (lambda rows: rows[:3000], 2, "only 3 distinct sine frequencies"),
    (lambda rows: rows[:500] + rows[1000:], 2, "lasts"),
    (lambda rows: rows[:5] + [[*rows[5][:4], -2.0]] + rows[6:], 7, "must be >= 0"),
])
def test_bad_timeseries_files_exit_2(tmp_path, capsys, edit, line, problem):
    rows = edit(_timeseries_rows([3.0, 4.0, 5.0, 6.0, 7.0]))
    header = (*sysid.TIMESERIES_COLUMNS, "freq_hz") if len(rows[0]) == 5 else ("time", "i_q", "theta_2", "freq_hz")
    path = write_csv(tmp_path / "bad_ts.csv", header, rows)
    status, out, err = run_cli(capsys, "--timeseries", path, "--settle", "0.2")
    assert status == 2, err
    assert str(path) in err and re.search(rf"\blines? {line}\b", err) and problem in err
    assert out == ""


# ---------------------------------------------------------------- the command line

def test_cli_synthetic_plant_that_differs_and_plots(tmp_path, capsys):
    status, out, err = run_cli(capsys, "--synthetic", "--count", 6, "--amplitudes", "7",
                               "--param", "plant.J2=0.15", "--param", "plant.C1=0.2", "--settle", "1.5",
                               "--step", "5e-4",
                               "--json", "--plot", tmp_path / "figs")
    assert status == 0, err
    found = json.loads(out)
    for key in ("J1", "C1", "J2", "C2", "K", "residual", "uncertainty"):
        assert key in found
    assert found["true"]["J2"] == 0.15 and found["true"]["C1"] == 0.2
    truth = dict(EQ14, J2=0.15, C1=0.2)
    for name, error in relative_errors(found, truth).items():
        assert abs(error) < 0.02, (name, error)
        assert found["relative_error"][name] == pytest.approx(error)
    names = sorted(p.name for p in (tmp_path / "figs").iterdir())
    assert names == ["fig3_theta2_per_tau_s.png", "fig4_tau_s_per_iq.png", "theta2_per_iq.png"]
    for path in (tmp_path / "figs").iterdir():
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("argv, problem", [
    (["--frf", "x.csv", "--param", "controller.Ts=1e-3"], "only plant parameters"),
    (["--frf", "x.csv", "--param", "plant.J1=0.05"], "only plant.K"),
    (["--frf", "x.csv", "--noise", "0.05"], "only to --synthetic"),
    (["--frf", "x.csv", "--runner", "core"], "--runner applies only to --synthetic"),
    (["--synthetic", "--noise", "-1"], "--noise"),
    (["--synthetic", "--count", "3"], "--count"),
    (["--synthetic", "--amplitudes", "5,x"], "amplitude"),
    (["--synthetic", "--step", "0.01"], "too coarse"),
    (["--synthetic", "--km", "0"], "--km"),
    (["--synthetic", "--param", "plant.K=-3"], "K"),
    (["--synthetic", "--param", "plant.tau_h=1"], "--param: plant 'tau_h' is an input, not a parameter"),
    (["--frf", "x.csv", "--synthetic"], "not allowed"),
])
def test_cli_usage_errors(capsys, argv, problem):
    status, out, err = run_cli(capsys, *argv)
    assert status == 2
    assert problem in err and out == ""


def test_usage_error_is_what_readers_raise(tmp_path):
    path = write_csv(tmp_path / "bad.csv", ("freq_hz",), [(1.0,)])
    with pytest.raises(UsageError):
        sysid.read_frf_csv(path)


def test_the_master_sysid_scenario_equals_the_core_runner(fmu_paths):
    """The sysid experiment as a co-simulation (signal source 'rig' -> plant FMU) gives the core's series."""
    from cosim.sysid import CoreSineRunner, MasterSineRunner

    reference = CoreSineRunner()(4.0, 7.0, 1.0, 2e-4)
    for runner in (MasterSineRunner(), MasterSineRunner(fmu_paths["plant"])):
        series = runner(4.0, 7.0, 1.0, 2e-4)
        for expected, found in zip(reference, series):
            assert len(found) == len(expected) == 5001
            np.testing.assert_allclose(found, expected, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("runner", [None, "fmu", "core"])
def test_identify_cli_recovers_eq14_with_1_percent_noise(fmu_paths, capsys, runner):
    """By default the master's sysid scenario on the plant FMU (issue 6.1), with 1 % noise (6.4)."""
    from cosim.cli import main

    extra = [] if runner is None else ["--runner", runner]
    assert main(["identify", "--synthetic", "--count", "8", "--noise", "0.01", "--json", *extra]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["input"]["runner"] == (runner or "master")
    for name, truth in (("J1", 0.044), ("C1", 0.25), ("J2", 0.11), ("C2", 1.35)):
        assert abs(result[name] / truth - 1) < 0.02, (name, result[name])
