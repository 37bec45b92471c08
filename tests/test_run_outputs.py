"""What a run leaves behind: its files (formats, atomic replacement, a locked folder), on a full disk,
after SIGTERM or a second Ctrl-C, in TMPDIR; and the limits on its size and memory."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from fmpy.util import read_csv

import cosim.hosting.fmi_stage
import cosim.master.fixed_step
import cosim.master.recording
from cosim.base.errors import ConfigurationError
from cosim.cli.main import main
from cosim.hosting.fmi_stage import row_formatter
from cosim.master.fixed_step import read_result
from cosim.scenarios.runner import SCENARIOS, build_master, prepare_output, resolve_parameters, run_scenario


def one_line_error(capsys, argv, status=2):
    code = main(argv)
    out, err = capsys.readouterr()
    assert code == status, (argv, out, err)
    assert "Traceback" not in out + err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("eps-cosim: error: "), err
    return lines[0]


def cores_run(out, *extra):
    return ["run", "parking", "--cores", "--stop-time", "0.05", "--out", str(out), "--quiet", *extra]


# ----------------------------------------------------------------------------- formats


@pytest.mark.parametrize("output_format", ["csv", "mat", "parquet"])
def test_each_result_format_reads_back_exactly(tmp_path, output_format):
    if output_format == "parquet":
        pytest.importorskip("pyarrow")
    result = run_scenario("parking", fmus=(), stop_time=0.05, out_dir=tmp_path, output_format=output_format)
    path = tmp_path / f"result.{output_format}"
    assert result.files["result"] == path and path.is_file()
    back = read_result(path)
    assert back.dtype.names == result.data.dtype.names and len(back) == 501
    assert back.tobytes() == result.data.tobytes()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["format"] == output_format and summary["result_file"] == str(path)
    assert summary["result_csv"] == (str(path) if output_format == "csv" else None)


def test_the_mat_file_has_one_matlab_variable_per_signal_and_time(tmp_path):
    from scipy.io import loadmat

    result = run_scenario("parking", fmus=(), stop_time=0.02, out_dir=tmp_path, output_format="mat")
    found = loadmat(str(tmp_path / "result.mat"))
    assert found["time"].shape == (201, 1)
    np.testing.assert_array_equal(found["plant_tau_s"][:, 0], result.data["plant.tau_s"])
    np.testing.assert_array_equal(found["driver_theta_ref"][:, 0], result.data["driver.theta_ref"])
    assert [str(name[0]) for name in found["signal_names"].ravel()] == list(result.data.dtype.names[1:])


def test_parquet_without_pyarrow_is_a_clear_usage_error(tmp_path, capsys, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "pyarrow" else real(name, *a))
    line = one_line_error(capsys, cores_run(tmp_path / "o", "--format", "parquet"))
    assert "--format parquet" in line and "pyarrow" in line and "not installed" in line
    assert not (tmp_path / "o").exists()


def test_format_with_an_ssp_is_a_clear_usage_error(tmp_path, capsys):
    line = one_line_error(capsys, ["run", "--ssp", str(tmp_path / "x.ssp"), "--format", "mat"])
    assert "--format mat is not available with --ssp" in line


def test_the_csv_text_is_that_of_numpy_savetxt(tmp_path):
    import io

    result = run_scenario("parking", fmus=(), stop_time=0.05, out_dir=tmp_path)
    expected = io.StringIO()
    names = result.data.dtype.names
    np.savetxt(expected, result.data.view((float, len(names))), fmt="%.17g", delimiter=",",
               header=",".join(f'"{name}"' for name in names), comments="")
    assert (tmp_path / "result.csv").read_text() == expected.getvalue()


def test_no_plot_makes_no_figure_and_says_so(tmp_path, capsys):
    assert main(cores_run(tmp_path, "--no-plot", "--json")) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["plot"] is None and not (tmp_path / "tau_s.png").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.csv", "result.units.csv", "summary.json"]


def test_the_plot_is_drawn_from_a_preview_of_a_few_thousand_points(tmp_path):
    result = run_scenario("parking", fmus=(), stop_time=1.0, out_dir=tmp_path)
    preview, data = result.run.preview, result.data
    assert len(data) == 10001 and len(preview) <= 2 * cosim.master.fixed_step.PREVIEW_BUCKETS
    # each pair of rows is the min and max of a bucket of consecutive rows
    bucket = _bucket(len(data))
    n = -(-len(data) // bucket)
    assert n > cosim.master.fixed_step.PREVIEW_BUCKETS // 2
    assert len(preview) == 2 * n
    for name in data.dtype.names[1:]:
        padded = np.full(n * bucket, np.nan)
        padded[:len(data)] = data[name]
        rows = padded.reshape(n, bucket)
        np.testing.assert_array_equal(preview[name][0::2], np.nanmin(rows, axis=1))
        np.testing.assert_array_equal(preview[name][1::2], np.nanmax(rows, axis=1))
    np.testing.assert_array_equal(preview["time"][0::2], data["time"][::bucket])
    assert (tmp_path / "tau_s.png").stat().st_size > 10_000


def _bucket(rows):
    """The preview's bucket size for ``rows`` rows: the least power of two that fits them in
    PREVIEW_BUCKETS buckets."""
    bucket = 1
    while bucket * cosim.master.fixed_step.PREVIEW_BUCKETS < rows:
        bucket *= 2
    return bucket


def test_a_run_that_stops_early_is_previewed_at_its_own_resolution():
    """The buckets follow the rows recorded, not the planned run: a run planned for 10^6 rows that
    stops after 3,000 is previewed in buckets of 2 rows, as a run planned for 3,000 is."""
    rng = np.random.default_rng(5)
    rows = np.column_stack([np.arange(3000) * 1e-3, rng.normal(size=3000)])
    short = cosim.master.fixed_step.Recorder(["time", "v"], 2, [0, 1], 3000, keep=True)
    planned_long = cosim.master.fixed_step.Recorder(["time", "v"], 2, [0, 1], 1_000_000, keep=False)
    previews = [_recorded(recorder, rows, [700]) for recorder in (short, planned_long)]
    assert previews[0].tobytes() == previews[1].tobytes()
    assert len(previews[0]) == 2 * 1500
    np.testing.assert_array_equal(previews[0]["v"][0::2], np.minimum(rows[0::2, 1], rows[1::2, 1]))


def _recorded(recorder, rows, flushes):
    """Hand ``rows`` to ``recorder`` in blocks of the sizes ``flushes`` (cycled), as a run's loop does."""
    sizes, i, k = list(flushes), 0, 0
    while i < len(rows):
        n = sizes[k % len(sizes)]
        recorder.rows.extend(rows[i:i + n].ravel())
        recorder.flush()
        i, k = i + n, k + 1
    return recorder.preview


@pytest.mark.parametrize("whole", [False, True])
def test_the_preview_is_the_same_made_as_the_rows_go_or_from_the_kept_rows(tmp_path, whole):
    """Kept rows give their preview when asked for, from the table; rows that are not kept fold in as
    they are flushed.  Each bucket takes its rows in order either way: the same bytes, whatever the
    flushes' sizes, also for signed zeros (min(0.0, -0.0) depends on the order) and NaN."""
    rng = np.random.default_rng(3)
    n = 10_007
    values = rng.choice([0.0, -0.0, 1.5, -2.0, np.nan, np.inf, -np.inf], size=(n, 4), p=[.3, .3, .1, .1, .01, .09, .1])
    rows = np.column_stack([np.arange(n) * 1e-3, values])  # the time and four values, as the loop appends them
    # whole: the loop appends every value, and the recorded ones are picked out of them
    columns = [0, 2, 1, 4] if whole else [0, 1, 2, 3, 4]
    names = ["time"] + [f"v{j}" for j in columns[1:]]
    found = {}
    for label, keep, flushes in (("kept", True, [2000]), ("streamed", False, [2000]),
                                 ("streamed in odd blocks", False, [1, 7, 333, 19, 2])):
        recorder = cosim.master.fixed_step.Recorder(names, 5, columns, n, tmp_path / f"{label}.csv", keep=keep)
        found[label] = _recorded(recorder, rows, flushes)
    assert found["kept"].tobytes() == found["streamed"].tobytes() == found["streamed in odd blocks"].tobytes()
    # and it is each bucket's min and max (NaN where the bucket has one), at the time of its first row
    bucket = _bucket(n)
    table = rows[:, columns]
    padded = np.concatenate([table, np.repeat(table[-1:], -n % bucket, axis=0)]).reshape(-1, bucket, len(columns))
    preview = found["kept"]
    for j, name in enumerate(names[1:], start=1):
        np.testing.assert_array_equal(preview[name][0::2], padded[:, :, j].min(axis=1))
        np.testing.assert_array_equal(preview[name][1::2], padded[:, :, j].max(axis=1))
    np.testing.assert_array_equal(preview["time"][0::2], table[::bucket, 0])


# ----------------------------------------------------------------------------- the output folder


def test_a_second_run_into_a_folder_in_use_is_refused(tmp_path, capsys):
    held = prepare_output(tmp_path)  # as another run holds it
    try:
        line = one_line_error(capsys, cores_run(tmp_path))
        assert f"output folder {tmp_path} is in use by another run" in line
        assert not (tmp_path / "summary.json").exists()
    finally:
        held.discard()
    assert main(cores_run(tmp_path)) == 0
    capsys.readouterr()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_earlier_results_stay_whole_until_the_rerun_ends(tmp_path):
    first = run_scenario("parking", fmus=(), stop_time=0.05, out_dir=tmp_path)
    before = {name: (tmp_path / name).read_bytes() for name in ("result.csv", "summary.json", "tau_s.png")}
    seen = []

    def look(fraction):
        seen.append({name: (tmp_path / name).read_bytes() for name in before})

    second = run_scenario("parking", fmus=(), stop_time=0.4, out_dir=tmp_path, progress=look)
    assert seen and all(files == before for files in seen)
    assert json.loads((tmp_path / "summary.json").read_text())["steps"] == second.run.steps == 4000
    assert len(read_csv(str(tmp_path / "result.csv"))) == 4001
    assert first.files["result"] == second.files["result"] == tmp_path / "result.csv"


def test_a_rerun_in_another_format_leaves_no_file_of_the_earlier_one(tmp_path):
    run_scenario("parking", fmus=(), stop_time=0.02, out_dir=tmp_path)
    run_scenario("parking", fmus=(), stop_time=0.02, out_dir=tmp_path, output_format="mat", plot=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.mat", "summary.json"]


def test_a_run_that_raises_leaves_the_folder_as_it_was(tmp_path, monkeypatch):
    run_scenario("parking", fmus=(), stop_time=0.02, out_dir=tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())

    def refuse(*args, **kwargs):
        raise ConfigurationError("plant: bad parameter at initialisation")

    monkeypatch.setattr(cosim.master.fixed_step.Master, "run", refuse)
    with pytest.raises(ConfigurationError):
        run_scenario("parking", fmus=(), stop_time=0.02, out_dir=tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def _cli(*args, env=None):
    return subprocess.Popen([sys.executable, "-m", "cosim", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)


def _wait_for_rows(folder, timeout=60.0):
    """Wait until the running run's private result file has rows."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        partial = [p for p in folder.glob(".partial-*/result.csv") if p.stat().st_size > 10_000]
        if partial:
            return partial[0]
        time.sleep(0.05)
    raise AssertionError("the run wrote no rows")


def test_sigterm_interrupts_a_run_as_ctrl_c_does(tmp_path):
    out = tmp_path / "o"
    process = _cli("run", "parking", "--cores", "--stop-time", "200", "--out", str(out), "--quiet")
    _wait_for_rows(out)
    process.send_signal(signal.SIGTERM)
    printed, err = process.communicate(timeout=60)
    assert process.returncode == 130 and err.endswith("eps-cosim: interrupted\n"), err
    assert "INTERRUPTED: interrupted at t =" in printed and "Traceback" not in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted"
    assert len(read_csv(str(out / "result.csv"))) == summary["steps"] + 1
    assert not list(out.glob(".partial-*"))


@pytest.mark.parametrize("gap", [0.0, 0.005, 0.02, 0.05, 0.1])
def test_two_quick_ctrl_cs_keep_the_results(tmp_path, gap):
    # The second Ctrl-C came while the rows were being written (or the results put together)
    # and raised there: everything was lost, although seconds had been simulated.
    out = tmp_path / "o"
    process = _cli("run", "parking", "--cores", "--stop-time", "200", "--out", str(out), "--quiet")
    _wait_for_rows(out)
    process.send_signal(signal.SIGINT)
    time.sleep(gap)
    process.send_signal(signal.SIGINT)
    printed, err = process.communicate(timeout=60)
    assert process.returncode in (1, 130), err
    assert "Traceback" not in err
    left = sorted(p.name for p in out.iterdir())
    assert "summary.json" in left, (process.returncode, left, printed[-1500:], err[-1500:])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted"
    assert len(read_csv(str(out / "result.csv"))) == summary["steps"] + 1 > 1
    assert not list(out.glob(".partial-*"))


def _two_ctrl_cs():
    """Ctrl-C twice, each taken by the handler (two signals before it runs would count as one)."""
    os.kill(os.getpid(), signal.SIGINT)
    taken = [0]  # a bytecode or two: the handler of the first runs here
    taken[0] += 1
    os.kill(os.getpid(), signal.SIGINT)
    taken[0] += 1


def test_two_ctrl_cs_as_rows_are_handed_to_the_file_cut_no_block(tmp_path, monkeypatch, capsys):
    # The second Ctrl-C raised in the hand-over of a block of rows between steps: the block
    # (2000 rows) was lost from the file, or written twice, while the summary counted the steps.
    from cosim.master.recording import _CsvWriter

    if row_formatter() is None:
        pytest.skip("no C helper here (no compiler): the Python writer takes no hand-over")
    append, calls = _CsvWriter.append, []

    def interrupted(self, block):
        calls.append(len(block))
        if len(calls) == 1:
            _two_ctrl_cs()
        return append(self, block)

    monkeypatch.setattr(_CsvWriter, "append", interrupted)
    out = tmp_path / "o"
    assert main(["run", "parking", "--cores", "--stop-time", "2", "--no-plot", "--quiet", "--out", str(out)]) == 130
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and 2000 <= summary["steps"] < 20000
    assert len(read_csv(str(out / "result.csv"))) == summary["steps"] + 1
    assert "interrupted" in capsys.readouterr().out.lower()


def test_two_ctrl_cs_as_the_files_are_moved_into_place_lose_none_of_them(tmp_path, monkeypatch, capsys):
    # The second Ctrl-C came as the summary was written or the files moved: all of them were lost.
    from cosim.scenarios.runner import OutputFiles

    commit = OutputFiles.commit

    def interrupted(self):
        _two_ctrl_cs()
        return commit(self)

    monkeypatch.setattr(OutputFiles, "commit", interrupted)
    out = tmp_path / "o"
    assert main(["run", "parking", "--cores", "--stop-time", "0.3", "--no-plot", "--quiet", "--out", str(out)]) == 130
    assert sorted(p.name for p in out.iterdir()) == ["result.csv", "result.units.csv", "summary.json"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and len(read_csv(str(out / "result.csv"))) == summary["steps"] + 1
    capsys.readouterr()


def test_two_ctrl_cs_as_the_master_hands_the_signals_back_lose_no_file(tmp_path, monkeypatch, capsys):
    # Between the master's run putting the previous handler back and the deferral of the results,
    # Python's own handler raised: run_scenario threw every file away.
    restore, calls = cosim.master.fixed_step.restore_signals, []

    def restored_then_interrupted(previous):
        restore(previous)
        calls.append(previous)
        if len(calls) == 1:  # the master's run, at its end
            _two_ctrl_cs()

    monkeypatch.setattr(cosim.master.fixed_step, "restore_signals", restored_then_interrupted)
    out = tmp_path / "o"
    assert main(["run", "parking", "--cores", "--stop-time", "0.3", "--no-plot", "--quiet", "--out", str(out)]) == 130
    assert sorted(p.name for p in out.iterdir()) == ["result.csv", "result.units.csv", "summary.json"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and len(read_csv(str(out / "result.csv"))) == summary["steps"] + 1
    assert "vibration index" in capsys.readouterr().out  # the summary was printed too


def test_two_ctrl_cs_as_the_summary_is_printed_lose_no_file(tmp_path, monkeypatch, capsys):
    # The summary was printed, then a Ctrl-C before the files were moved lost them all. The summary
    # is printed once the files are in place now (so that it lists only files that were written).
    import cosim.cli.commands.run as command

    printed = command.print_summary

    def print_then_interrupted(text):
        done = printed(text)
        _two_ctrl_cs()
        return done

    monkeypatch.setattr(command, "print_summary", print_then_interrupted)
    monkeypatch.setenv("EPS_COSIM_FIGURE_PROCESS", "0")
    out = tmp_path / "o"
    assert main(["run", "parking", "--cores", "--stop-time", "0.3", "--quiet", "--out", str(out)]) == 130
    assert sorted(p.name for p in out.iterdir()) == ["result.csv", "result.units.csv", "summary.json", "tau_s.png"]
    assert json.loads((out / "summary.json").read_text())["plot"] == str(out / "tau_s.png")
    capsys.readouterr()


def test_a_ctrl_c_as_the_run_starts_stops_it_at_once_with_what_it_has(tmp_path, monkeypatch, capsys):
    # It raised inside the master's set-up: every file was thrown away. Now it is held, and the
    # steps stop at their first check.
    from cosim.master.fixed_step import Master

    initialize = Master._initialize

    def interrupted(self, *args, **kwargs):
        os.kill(os.getpid(), signal.SIGINT)
        return initialize(self, *args, **kwargs)

    monkeypatch.setattr(Master, "_initialize", interrupted)
    out = tmp_path / "o"
    assert main(["run", "parking", "--cores", "--stop-time", "4", "--no-plot", "--quiet", "--out", str(out)]) == 130
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and 0 < summary["steps"] <= 100
    assert len(read_csv(str(out / "result.csv"))) == summary["steps"] + 1
    assert "INTERRUPTED" in capsys.readouterr().out


def test_a_ctrl_c_after_the_last_steps_is_not_lost(tmp_path, monkeypatch, capsys):
    # The master noted it as the last rows were written, after its last check: nobody heard it.
    from cosim.master.fixed_step import Recorder

    close = Recorder.close

    def interrupted(self):
        os.kill(os.getpid(), signal.SIGINT)
        return close(self)

    monkeypatch.setattr(Recorder, "close", interrupted)
    out = tmp_path / "o"
    assert main(["run", "parking", "--cores", "--stop-time", "0.3", "--no-plot", "--quiet", "--out", str(out)]) == 130
    assert json.loads((out / "summary.json").read_text())["status"] == "completed"
    assert sorted(p.name for p in out.iterdir()) == ["result.csv", "result.units.csv", "summary.json"]
    capsys.readouterr()


def test_a_figure_that_fails_to_draw_loses_no_other_result(tmp_path, monkeypatch, capsys):
    # An exception from matplotlib (or the figure process's fallback) went up through the run
    # before the files were moved: all of them were lost.
    import cosim.scenarios.plots

    def broken(*args):
        raise RuntimeError("a broken font cache")

    monkeypatch.setattr(cosim.scenarios.plots, "plot_run", broken)
    monkeypatch.setenv("EPS_COSIM_FIGURE_PROCESS", "0")
    out = tmp_path / "o"
    assert main(["run", "parking", "--cores", "--stop-time", "0.3", "--quiet", "--out", str(out)]) == 1
    assert sorted(p.name for p in out.iterdir()) == ["result.csv", "result.units.csv", "summary.json"]
    assert json.loads((out / "summary.json").read_text())["plot"] is None
    assert capsys.readouterr().err == ("eps-cosim: error: no tau_s.png: drawing it failed: RuntimeError: "
                                       "a broken font cache\n")


def test_a_killed_run_leaves_the_earlier_results_and_the_next_run_clears_its_leftovers(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(cores_run(out)) == 0
    capsys.readouterr()
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    process = _cli("run", "parking", "--cores", "--stop-time", "200", "--out", str(out), "--quiet")
    _wait_for_rows(out)
    process.kill()
    process.communicate(timeout=60)
    assert {p.name: p.read_bytes() for p in out.iterdir() if not p.name.startswith(".")} == before
    assert main(cores_run(out)) == 0
    capsys.readouterr()
    assert sorted(p.name for p in out.iterdir()) == sorted(before)


# ----------------------------------------------------------------------------- a full disk


class _DiskThatFills:
    """A file that takes ``room`` bytes, then raises ENOSPC (as a full disk does), after a short write."""

    def __init__(self, file, room):
        self.file, self.room = file, room

    def write(self, data):
        if self.room <= 0:
            raise OSError(28, "No space left on device")
        taken = min(len(data), self.room)
        self.room -= taken
        return self.file.write(data[:taken])

    def __getattr__(self, name):
        return getattr(self.file, name)


@pytest.mark.parametrize("c_helper", ["1", "0"], ids=["writer-thread", "python-writer"])
def test_a_full_disk_fails_the_run_and_keeps_the_complete_rows(tmp_path, capsys, monkeypatch, c_helper):
    if c_helper == "0":  # as without a compiler
        monkeypatch.setattr(cosim.hosting.fmi_stage, "load", lambda: None)
    original = cosim.master.recording._CsvWriter.__init__

    def small_disk(self, path, names):
        original(self, path, names)
        self.file = _DiskThatFills(self.file, 300_000)

    monkeypatch.setattr(cosim.master.recording._CsvWriter, "__init__", small_disk)
    out = tmp_path / "o"
    status = main(["run", "parking", "--cores", "--stop-time", "1", "--out", str(out), "--quiet"])
    printed, err = capsys.readouterr()
    assert status == 1 and "Traceback" not in printed + err
    (line,) = err.strip().splitlines()
    # The rows fill the room within the first 2000-step chunk (t = 0.2 s); what the file holds is said
    # as it is, whichever chunk the run stopped at (a thread that writes the file is behind the run).
    assert "No space left on device" in line
    assert not (out / "summary.json").exists() and not (out / "result.csv").exists()  # nothing went in place
    text = (out / "result.partial.csv").read_text()
    header = text.index("\n") + 1
    assert text.endswith("\n") and len(text) <= header + 300_000
    last = float(text.splitlines()[-1].split(",")[0])
    assert f"holds the rows up to t = {last!r} s" in line
    data = read_csv(str(out / "result.partial.csv"))
    rows = len(text.splitlines()) - 1
    assert len(data) == rows > 100
    # the rows kept are exactly the first ones of the run
    reference = run_scenario("parking", fmus=(), stop_time=1.0)
    np.testing.assert_array_equal(data["plant.tau_s"], reference.data["plant.tau_s"][:rows])


def _tmpfs(tmp_path, size):
    folder = tmp_path / "small"
    folder.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)],
                          capture_output=True)
    if done.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    return folder


def test_a_real_full_disk_fails_the_run_cleanly(tmp_path, capsys):
    small = _tmpfs(tmp_path, "1m")
    try:
        out = small / "o"
        status = main(["run", "parking", "--cores", "--stop-time", "1", "--out", str(out), "--quiet"])
        printed, err = capsys.readouterr()
        assert status == 1 and "Traceback" not in printed + err
        assert "No space left on device" in err
        assert "FAILED" in printed and "No space left on device" in printed
        text = (out / "result.partial.csv").read_text()
        assert text.endswith("\n")
        assert len(read_csv(str(out / "result.partial.csv"))) == len(text.splitlines()) - 1 > 100
        assert not list(out.glob(".partial-*"))
    finally:
        subprocess.run(["umount", str(small)], check=False)


# ----------------------------------------------------------------------------- temporary files


def _count(folder):
    return sorted(p.name for p in Path(folder).iterdir())


@pytest.mark.parametrize("case", ["completed", "failed", "interrupted"])
def test_extracted_fmus_are_removed_from_tmpdir_when_the_run_ends(tmp_path, fmu_paths, case):
    tmpdir = tmp_path / "tmp"
    tmpdir.mkdir()
    env = {**os.environ, "TMPDIR": str(tmpdir)}
    fmus = [option for instance in ("plant", "controller")
            for option in ("--fmu", f"{instance}={fmu_paths[instance]}")]
    out = tmp_path / "o"
    if case == "completed":
        args = ["--stop-time", "0.05", "--out", str(out)]
    elif case == "failed":  # the FMUs are loaded, then the output folder cannot be made
        (tmp_path / "file").write_text("x")
        args = ["--stop-time", "0.05", "--out", str(tmp_path / "file" / "o")]
    else:
        args = ["--stop-time", "200", "--out", str(out)]
    process = _cli("run", "parking", "--quiet", *fmus, *args, env=env)
    if case == "interrupted":
        _wait_for_rows(out)
        process.send_signal(signal.SIGINT)
    printed, err = process.communicate(timeout=120)
    assert process.returncode == {"completed": 0, "failed": 2, "interrupted": 130}[case], err
    assert _count(tmpdir) == []


# ----------------------------------------------------------------------------- limits


@pytest.mark.parametrize("argv, words", [
    (["--step", "1e-300"], ["--step 1e-300", "4e+300 steps", "at most 1e+08"]),
    (["--stop-time", "1e308"], ["--stop-time 1e+308", "over 1e+308 steps", "at most 1e+08"]),
    (["--step", "1e-9", "--stop-time", "1000"], ["--step 1e-09", "1e+12 steps"]),
    (["--output-interval", "1e308"], ["--output-interval 1e+308", "longer than the run (4 s)"]),
])
def test_a_run_too_long_to_take_is_refused_naming_the_option(tmp_path, capsys, argv, words):
    line = one_line_error(capsys, ["run", "parking", "--cores", "--out", str(tmp_path / "o"), *argv])
    for word in words:
        assert word in line, line
    assert not (tmp_path / "o").exists()


def test_the_master_bounds_the_step_count_and_takes_any_output_interval():
    scenario = SCENARIOS["parking"]
    for stop_time, step in ((1e308, 1e-4), (4.0, 1e-300)):
        master = build_master(scenario, resolve_parameters(scenario), fmus=())
        with pytest.raises(ConfigurationError, match="steps; at most 1e\\+08 are allowed"):
            master.run(stop_time, step)
    master = build_master(scenario, resolve_parameters(scenario), fmus=())
    result = master.run(0.01, 1e-4, record=["plant.tau_s"], output_interval=1e308)
    assert result.completed and list(result.data["time"]) == [0.0, pytest.approx(0.01)]


def test_a_second_ctrl_c_inside_a_hanging_step_gives_a_clear_reason(tmp_path):
    """The second Ctrl-C lands inside a component's step, which reports its own failure (an FMU
    says little more than "failed: ;"): the run is interrupted, and says so."""
    from cosim.hosting.components import ComponentError

    scenario = SCENARIOS["parking"]
    master = build_master(scenario, resolve_parameters(scenario), fmus=())
    plant = master.components["plant"].core
    original = plant.step

    def hang(t, h):
        if t >= 0.02 - 1e-12:
            try:
                os.kill(os.getpid(), signal.SIGINT)  # the first Ctrl-C waits for the step to end,
                while True:                          # which does not come: the user presses again
                    os.kill(os.getpid(), signal.SIGINT)
                    time.sleep(0.01)
            except KeyboardInterrupt:
                raise ComponentError("plant: fmi2DoStep failed: ;") from None
        original(t, h)

    plant.step = hang
    result = master.run(0.5, 1e-4, record=["plant.tau_s"], csv_path=tmp_path / "r.csv")
    assert result.status == "interrupted"
    assert result.reason.startswith("interrupted at t = 0.02 s by a second Ctrl-C or SIGTERM inside a step"), \
        result.reason
    assert "plant: fmi2DoStep failed: ;" in result.reason
    assert len(read_csv(str(tmp_path / "r.csv"))) == 201
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_long_streamed_run_keeps_neither_its_rows_nor_its_trace(tmp_path, monkeypatch):
    """Over KEEP_VALUES, rows are only in the file and tau_s only in the streamed index."""
    kept = run_scenario("parking", fmus=(), stop_time=0.6, out_dir=tmp_path / "kept")
    monkeypatch.setattr(cosim.master.recording, "KEEP_VALUES", 1000)
    streamed = run_scenario("parking", fmus=(), stop_time=0.6, out_dir=tmp_path / "streamed")
    assert streamed.run._data is None and "plant.tau_s" not in streamed.run.traces
    assert kept.run._data is not None and "plant.tau_s" in kept.run.traces
    assert streamed.vibration_index == kept.vibration_index and streamed.vibration_index is not None
    assert streamed.max_abs_tau_s == kept.max_abs_tau_s
    # the rows are read back from the file when asked for
    assert streamed.data.tobytes() == kept.data.tobytes()
    assert streamed.run.preview.tobytes() == kept.run.preview.tobytes()


# ----------------------------------------------------------------------------- the CSV text


def test_the_c_row_formatter_prints_every_double_as_pythons_percent_17g_ties_and_near_ties_too():
    formatter = row_formatter()
    if formatter is None:
        pytest.skip("no C helper here (no compiler): the Python writer is the only one")
    rng = np.random.default_rng(3)
    bits = rng.integers(0, 2**63, size=20000, dtype=np.int64).view(np.float64)  # every exponent, NaNs too
    # Exact ties at the 17th digit (dyadic values with more digits than that) and the doubles
    # nearest 18-digit decimals ending in 5, at every exponent.
    ties = rng.integers(1, 2**53, size=20000).astype(np.float64) * np.exp2(rng.integers(-60, 10, size=20000))
    near = [float(f"{m}5e{k}") for m, k in zip(rng.integers(10**16, 10**17, size=20000).tolist(),
                                              rng.integers(-340, 300, size=20000).tolist())]
    powers = [2.0**k for k in range(-1074, 1024)] + [10.0**k for k in range(-323, 309)] + [5e-324, 1.7976931348623157e308]
    values = np.concatenate([bits, rng.normal(size=20000), -bits[:100], ties, near, powers,
                             [0.0, -0.0, np.inf, -np.inf, -np.nan]])
    values = values[: len(values) // 5 * 5]
    block = values.reshape(-1, 5)
    expected = "".join(",".join("%.17g" % x for x in row) + "\n" for row in block.tolist())
    assert formatter(block, 5) == expected.encode()
    with pytest.raises(ValueError, match="not whole rows"):
        formatter(block, 3)


def test_the_writer_thread_and_the_python_writer_write_the_same_bytes(tmp_path, monkeypatch):
    if row_formatter() is None:
        pytest.skip("no C helper here (no compiler): the Python writer is the only one")
    files = {}
    for helper in ("1", "0"):
        if helper == "0":  # as without a compiler
            monkeypatch.setattr(cosim.hosting.fmi_stage, "load", lambda: None)
        out = tmp_path / helper
        assert main(["run", "parking", "--cores", "--stop-time", "0.5", "--no-plot", "--quiet",
                     "--out", str(out)]) == 0
        files[helper] = (out / "result.csv").read_bytes()
    assert files["1"] == files["0"] and files["1"].count(b"\n") == 5002


def _hand_over_interrupted_at_the_third(writer, blocks):
    """Append ``blocks`` to ``writer`` (whose third hand-over ends in Ctrl-C), close it: the rows read back."""
    for k, block in enumerate(blocks):
        if k == 2:
            with pytest.raises(KeyboardInterrupt):
                writer.append(block)
        else:
            writer.append(block)
    writer.close()
    return read_csv(str(writer.path))


def test_a_ctrl_c_while_the_writer_thread_is_behind_loses_no_row(tmp_path):
    from cosim.master.recording import _CsvWriter

    if row_formatter() is None:
        pytest.skip("no C helper here (no compiler): the Python writer is the only one")
    writer = _CsvWriter(tmp_path / "r.csv", ["time", "x"])
    blocks = [np.column_stack([np.arange(k * 10, k * 10 + 10) * 0.5, np.full(10, float(k))]) for k in range(6)]

    class Interrupted:
        """A queue that is full once: the wait for room ends in Ctrl-C."""

        def __init__(self, queue):
            self.queue, self.calls = queue, 0

        def put(self, item):
            self.calls += 1
            if self.calls == 3:
                raise KeyboardInterrupt
            self.queue.put(item)

        def get(self):
            return self.queue.get()

    writer._queue = Interrupted(writer._queue)
    data = _hand_over_interrupted_at_the_third(writer, blocks)
    np.testing.assert_array_equal(data["time"], np.concatenate(blocks)[:, 0])
    np.testing.assert_array_equal(data["x"], np.concatenate(blocks)[:, 1])


def test_a_ctrl_c_just_after_a_block_is_handed_to_the_writer_thread_writes_it_once(tmp_path):
    from cosim.master.recording import _CsvWriter

    if row_formatter() is None:
        pytest.skip("no C helper here (no compiler): the Python writer is the only one")
    writer = _CsvWriter(tmp_path / "r.csv", ["time", "x"])
    blocks = [np.column_stack([np.arange(k * 10, k * 10 + 10) * 0.5, np.full(10, float(k))]) for k in range(6)]
    put, calls = writer._queue.put, []

    def put_then_interrupted(item):
        calls.append(item)
        put(item)
        if len(calls) == 3:  # in the block's hand-over, after it went in
            raise KeyboardInterrupt

    writer._queue.put = put_then_interrupted
    data = _hand_over_interrupted_at_the_third(writer, blocks)
    np.testing.assert_array_equal(data["x"], np.concatenate(blocks)[:, 1])  # each row once, in order


def test_a_ctrl_c_while_the_writer_finishes_still_writes_every_row_then_goes_on(tmp_path, monkeypatch):
    from cosim.master.recording import _CsvWriter

    if row_formatter() is None:
        pytest.skip("no C helper here (no compiler): the Python writer is the only one")
    writer = _CsvWriter(tmp_path / "r.csv", ["time", "x"])
    block = np.column_stack([np.arange(50) * 0.5, np.arange(50) * 2.0])
    writer.append(block)
    thread, joins = writer._thread, []

    class ImpatientThread:
        """The writer's thread, whose first join a Ctrl-C interrupts."""

        def join(self):
            joins.append(1)
            if len(joins) == 1:
                raise KeyboardInterrupt
            thread.join()

        def is_alive(self):
            return thread.is_alive()

    writer._thread = ImpatientThread()
    with pytest.raises(KeyboardInterrupt):
        writer.close()
    assert len(joins) == 2 and writer.file.closed
    data = read_csv(str(tmp_path / "r.csv"))
    np.testing.assert_array_equal(data["x"], block[:, 1])


def test_the_c_row_formatter_writes_a_point_in_a_process_whose_locale_writes_a_comma(tmp_path):
    from helpers import comma_locale

    locales = comma_locale(tmp_path / "locales")
    code = ("import locale; from array import array; from cosim.hosting.fmi_stage import row_formatter\n"
            "fmt = row_formatter()\n"
            "locale.setlocale(locale.LC_ALL, 'de_DE.UTF-8')\n"
            "assert locale.localeconv()['decimal_point'] == ','\n"
            "values = array('d', [0.5, -1.25e-7, 3.0, float('nan'), 1125899906842624.25, 2.5e-300])\n"
            "print(fmt(values, 2).decode(), end='')\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={**os.environ, "LOCPATH": locales})
    assert done.returncode == 0, done.stderr
    # Python's text, with points: also for a tie at the 17th digit
    assert done.stdout == "%.17g,%.17g\n%.17g,nan\n%.17g,%.17g\n" % (0.5, -1.25e-7, 3.0, 1125899906842624.25, 2.5e-300)


def test_run_s_printed_summary_says_whether_it_vibrates_names_controller_4_and_warns_once(tmp_path, capsys):
    from cosim.cli.main import main

    assert main(["run", "parking", "--stop-time", "0.3", "--quiet", "--no-plot", "--out", str(tmp_path / "a")]) == 0
    out = capsys.readouterr().out
    assert out.startswith("scenario parking, controller 4, sections")  # as the figure's title, not "default"
    assert "no vibration (the threshold is 0.05 N.m)" in out
    assert main(["run", "parking", "--controller", "1", "--stop-time", "0.3", "--quiet", "--no-plot",
                 "--out", str(tmp_path / "b")]) == 0
    out, err = capsys.readouterr()
    assert "VIBRATES (the threshold is 0.05 N.m)" in out
    (warning,) = err.splitlines()
    assert warning.count("unstable") == 1 and "unstable at every communication step" in warning


def test_an_option_value_a_subcommand_does_not_take_is_a_usage_error_naming_it(capsys):
    from cosim.cli.main import main

    assert main(["analyze", "--max-step", "1e-3"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("eps-cosim: error: analyze --max-step 1e-3: analyze's --max-step takes no value")
    assert "--step H" in err
    assert main(["analyze", "--controller", "4", "--kv", "35", "stray"]) == 2
    assert capsys.readouterr().err == ("eps-cosim: error: eps-cosim analyze: unrecognized arguments: stray "
                                       "(see eps-cosim analyze --help)\n")
    assert main(["analyze", "--controller", "4", "--max-step", "--json"]) == 0  # the old flag still works
    out, err = capsys.readouterr()
    assert "max_step_s" in out and err == ("eps-cosim: note: analyze --max-step is deprecated and will be removed; "
                                           "use analyze --step-limit\n")
