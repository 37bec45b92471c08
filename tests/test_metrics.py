"""The vibration index's band-pass: scipy.signal's definition to rounding, and the streamed index equal to it."""

import subprocess
import sys

import numpy as np
import pytest
import scipy.signal

from cosim.base.paper import TABLE_IV
from cosim.scenarios import metrics
from cosim.scenarios.metrics import VibrationIndexStream, VibrationIndexUnavailable, band_pass, vibration_index
from cosim.scenarios.monolithic import simulate_monolithic


@pytest.fixture(scope="module")
def vibrating_trace():
    """tau_s of the parking scenario with Table IV controller 2 (which vibrates), every step."""
    run = simulate_monolithic("parking", sections=TABLE_IV[2])
    return run["time"], run["tau_s"]


def reference_index(time, tau_s, stop_time, sample_time):
    sos = scipy.signal.butter(4, (15.0, 100.0), btype="bandpass", fs=1.0 / sample_time, output="sos")
    filtered = scipy.signal.sosfiltfilt(sos, tau_s)
    return filtered, float(np.sqrt(np.mean(filtered[time >= stop_time / 3.0] ** 2)))


def test_the_filter_is_scipys_butterworth_design():
    """The same filter as scipy's butter and sosfilt_zi (other sections, so compared by what they do)."""
    sos, zi = metrics.butter_band_pass(1e-4)
    expected = scipy.signal.butter(4, (15.0, 100.0), btype="bandpass", fs=10000.0, output="sos")
    w, ours = scipy.signal.sosfreqz(sos, worN=512, fs=10000.0)
    _, theirs = scipy.signal.sosfreqz(expected, worN=512, fs=10000.0)
    assert np.max(np.abs(ours - theirs)) < 1e-10  # |H| <= 1: rounding of a 16-digit design
    # the steady state of a unit step: both cascades then give their DC gain (0) at once
    step = np.ones(50)
    assert np.max(np.abs(metrics._sosfilt(sos, step, zi.copy()))) < 1e-12
    assert np.max(np.abs(scipy.signal.sosfilt(expected, step, zi=scipy.signal.sosfilt_zi(expected))[0])) < 1e-12


@pytest.mark.parametrize("sample_time", [1e-4, 2.5e-4])
def test_band_pass_equals_scipy_sosfiltfilt_on_a_cosimulated_trace(vibrating_trace, sample_time):
    time, tau_s = vibrating_trace
    expected, _ = reference_index(time, tau_s, 4.0, sample_time)
    found = band_pass(tau_s, sample_time)
    assert np.max(np.abs(found - expected)) <= 1e-9 * np.max(np.abs(expected))


def test_vibration_index_equals_the_scipy_definition(vibrating_trace):
    time, tau_s = vibrating_trace
    _, expected = reference_index(time, tau_s, 4.0, 1e-4)
    assert vibration_index(time, tau_s, 4.0) == pytest.approx(expected, rel=1e-9)
    assert vibration_index(time, tau_s, 4.0) == pytest.approx(0.196816952351, rel=1e-9)


def test_the_compiled_recursion_is_scipys_sosfilt():
    from cosim.hosting import fmi_stage

    module = fmi_stage.load()
    if module is None:
        pytest.skip(f"no C helper here: {fmi_stage.status()}")
    sos, zi = metrics.butter_band_pass(1e-4)
    x = np.random.default_rng(3).standard_normal(5000)
    state = zi * 0.7
    y = np.empty_like(x)
    module.sosfilt(sos, x, state, y)
    expected, final = scipy.signal.sosfilt(sos, x, zi=zi * 0.7)
    assert np.max(np.abs(y - expected)) < 1e-12 and np.max(np.abs(state - final)) < 1e-12
    with pytest.raises(ValueError, match="sosfilt"):
        module.sosfilt(sos, x, zi[:2].copy(), y)


@pytest.mark.parametrize("piece", [1, 13, 2000, 50_000])
def test_streamed_index_equals_the_whole_trace_index_bit_for_bit(vibrating_trace, piece):
    time, tau_s = vibrating_trace
    stream = VibrationIndexStream(0.0, 4.0, 1e-4, len(tau_s) - 1)
    for start in range(0, len(tau_s), piece):
        stream.feed(tau_s[start:start + piece])
    index, max_abs, note = stream.result()
    assert index == vibration_index(time, tau_s, 4.0) and note is None
    assert max_abs == float(np.abs(tau_s).max())
    # it keeps the window's samples only, not the whole trace
    assert stream.n_window < 0.7 * len(tau_s)


@pytest.mark.parametrize("in_memory, piece", [(10, 1 << 16), (10, 100), (1 << 30, 37)])
def test_streamed_index_from_a_temporary_file_and_in_small_sums_is_the_same(vibrating_trace, monkeypatch,
                                                                             in_memory, piece):
    time, tau_s = vibrating_trace
    monkeypatch.setattr(VibrationIndexStream, "in_memory", in_memory)
    monkeypatch.setattr(VibrationIndexStream, "piece", piece)
    stream = VibrationIndexStream(0.0, 4.0, 1e-4, len(tau_s) - 1)
    assert (stream.file is not None) == (in_memory == 10)
    for start in range(0, len(tau_s), 2000):
        stream.feed(tau_s[start:start + 2000])
    assert stream.result()[0] == vibration_index(time, tau_s, 4.0)
    assert stream.file is None


@pytest.mark.parametrize("stop_time", [0.3, 1.0, 2.05])
@pytest.mark.parametrize("piece", [1 << 16, 1000])
def test_streamed_index_is_bit_for_bit_for_other_stop_times(stop_time, piece, monkeypatch):
    """Their windows are not a multiple of numpy's pairwise blocks: the sum's order matters."""
    run = simulate_monolithic("parking", sections=TABLE_IV[4], stop_time=stop_time)
    time, tau_s = run["time"], run["tau_s"]
    monkeypatch.setattr(VibrationIndexStream, "piece", piece)
    stream = VibrationIndexStream(0.0, stop_time, 1e-4, len(tau_s) - 1)
    for start in range(0, len(tau_s), 2000):
        stream.feed(tau_s[start:start + 2000])
    assert stream.result()[0] == vibration_index(time, tau_s, stop_time)


def test_streamed_index_with_a_start_time_and_a_short_last_step():
    rng = np.random.default_rng(1)
    start, stop, step = 0.5, 1.73, 1e-4
    n = int(np.ceil((stop - start) / step - 1e-9))
    times = start + np.arange(n + 1) * step
    times[-1] = min(times[-1], stop)
    tau_s = np.sin(2 * np.pi * 40 * times) + 0.1 * rng.standard_normal(n + 1)
    stream = VibrationIndexStream(start, stop, step, n)
    for k in range(0, n + 1, 777):
        stream.feed(tau_s[k:k + 777])
    assert stream.result()[0] == vibration_index(times - start, tau_s, stop - start)


def test_streamed_index_says_why_there_is_none():
    coarse = VibrationIndexStream(0.0, 4.0, 0.01, 400)
    coarse.feed(np.zeros(401))
    assert coarse.result()[2].startswith("no vibration index: the sample time 0.01 s is too coarse")
    short = VibrationIndexStream(0.0, 0.002, 1e-4, 20)
    short.feed(np.zeros(21))
    assert "too few for the zero-phase band-pass" in short.result()[2]
    with pytest.raises(VibrationIndexUnavailable, match="too few"):
        vibration_index(np.arange(21) * 1e-4, np.zeros(21), 0.002)
    unfinished = VibrationIndexStream(0.0, 4.0, 1e-4, 40000)
    unfinished.feed(np.array([1.0, -3.0, np.nan]))
    assert unfinished.result(completed=False) == (None, 3.0, None)


def test_importing_the_metrics_does_not_import_scipy_signal():
    code = "import sys; import cosim.scenarios.metrics; print('scipy.signal' in sys.modules)"
    found = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert found.stdout.strip() == "False"


def test_a_whole_run_does_not_import_scipy_signal(tmp_path):
    """``eps-cosim run parking --no-plot`` with its vibration index: the C helper's recursion."""
    from cosim.hosting import fmi_stage

    if fmi_stage.load() is None:
        pytest.skip(f"no C helper here (a run then imports scipy.signal): {fmi_stage.status()}")
    code = ("import sys, json; from cosim.cli.main import main; code = main(['run', 'parking', '--out', sys.argv[1], "
            "'--quiet', '--no-plot']); print(json.dumps([code, 'scipy.signal' in sys.modules]))")
    found = subprocess.run([sys.executable, "-c", code, str(tmp_path / "out")], capture_output=True, text=True,
                           check=True, timeout=300)
    assert found.stdout.strip().splitlines()[-1] == "[0, false]"
    assert (tmp_path / "out" / "summary.json").is_file()


@pytest.mark.parametrize("stop_time", [1e-10, 5e-324, 1e-300, 0.002])
def test_a_run_too_short_for_the_vibration_index_says_so_instead_of_failing(tmp_path, capsys, stop_time):
    # 1e-10 s: one step of 1e-10 s, whose band-pass design was a singular matrix (LinAlgError).
    from cosim.cli.main import main

    # (a step longer than the run is refused, so the shortest runs take one step of their length)
    assert main(["run", "parking", "--stop-time", repr(stop_time), "--step", repr(min(stop_time, 1e-4)),
                 "--out", str(tmp_path / "out"), "--quiet", "--no-plot"]) == 0
    out = capsys.readouterr().out
    assert "no vibration index:" in out and "samples are too few" in out and "run longer" in out


def test_without_the_c_helper_scipys_sosfilt_gives_the_same_index(vibrating_trace, monkeypatch):
    """Where there is no compiler: scipy.signal.sosfilt, the streamed index still the whole trace's."""
    time, tau_s = vibrating_trace
    with_helper = vibration_index(time, tau_s, 4.0)
    monkeypatch.setattr(metrics, "_recursion", [None])
    stream = VibrationIndexStream(0.0, 4.0, 1e-4, len(tau_s) - 1)
    for start in range(0, len(tau_s), 2000):
        stream.feed(tau_s[start:start + 2000])
    assert stream.result()[0] == vibration_index(time, tau_s, 4.0) == pytest.approx(with_helper, rel=1e-12)
