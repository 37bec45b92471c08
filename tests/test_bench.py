"""`eps-cosim bench` runs every measurement and reports them (figures only: nothing here is timed)."""

import json
import statistics

import pytest

from cosim.cli.main import main
from cosim.studies.bench import measure, report


def test_bench_measures_every_way_and_reports_the_targets():
    import tempfile
    from pathlib import Path

    results = measure(repeat=1, stop_time=0.02, libcosim=True)
    assert not list(Path(tempfile.gettempdir()).glob("eps_bench_*"))  # the exported SSP's folder is gone
    for name in ("cosim", "master_no_recording", "master_ctypes", "direct_fmi",
                 "direct_fmi_ctypes", "core_steps_tire_driver", "monolithic"):
        assert results[name] > 0.0, name
    assert isinstance(results["libcosim"], float) and results["libcosim"] > 0.0, results["libcosim"]
    assert results["fmu_calls_through"].startswith("the C helper")
    # the loop's ratio to the monolithic loop: the median of the rounds' ratios (one round here)
    assert results["cosim_x_monolithic"] == results["cosim"] / results["monolithic"]
    text = report(results)
    assert f"<= 2x the monolithic loop           {'met' if results['cosim_x_monolithic'] <= 2 else 'NOT met'} " \
           f"({results['cosim_x_monolithic']:.2f}x)" in text
    for words in ("co-simulation (eps-cosim run)", "the same, FMU calls via ctypes", "master bookkeeping",
                  "<= 2x the monolithic loop", "native FMUs (C), master's C loop", "the same, master's Python loop",
                  ">= 2x faster than libcosim"):
        assert words in text


def test_the_loops_ratio_is_taken_round_by_round():
    """Pairs measured as the machine slowed down: the ratio of the medians (1.5 / 1.25 = 1.2) mixes
    rounds, the median of the rounds' ratios (1.1) does not."""
    from cosim.studies.bench import paired_ratio

    assert paired_ratio([1.1, 1.5, 2.2], [1.0, 1.25, 2.0]) == statistics.median([1.1, 1.2, 1.1])


def test_a_timed_process_that_outlasts_its_bound_is_killed_and_named():
    from cosim.studies.bench import _process_time

    with pytest.raises(RuntimeError, match=r"exited with -9 \(killed after 0.5 s\)"):
        _process_time(["-c", "import time; time.sleep(60)"], timeout=0.5)
    with pytest.raises(RuntimeError, match="exited with 3$"):
        _process_time(["-c", "raise SystemExit(3)"])
    assert _process_time(["-c", "pass"]) > 0.0


def test_bench_command_prints_json(capsys):
    assert main(["bench", "--repeat", "1", "--stop-time", "0.01", "--no-libcosim", "--no-processes", "--json"]) == 0
    figures = json.loads(capsys.readouterr().out)
    assert figures["steps"] == 100 and figures["libcosim"] is None


def test_bench_refuses_bad_arguments(capsys):
    assert main(["bench", "--repeat", "0"]) == 2
    assert "--repeat must be >= 1" in capsys.readouterr().err


def test_bench_sweeps_runs_every_process_and_reports_the_sweep_targets():
    from cosim.studies.bench import measure_sweeps, report_sweeps

    results = measure_sweeps(repeat=1, cars=2, cosim_sweeps=((1, 0.05),))
    for name in ("sweep_process", "sweep_no_plot_process", "plain_loop_process"):
        assert results[name] > 0.0, name
    (case,) = results["cosim"]
    assert case["cars"] == 1 and case["workers_1"] > 0.0 and case["workers_2"] > 0.0
    text = report_sweeps(results)
    assert "sweep <= 1.5x the plain loop" in text and "a second worker speeds --cosim up" in text


def test_bench_times_whole_processes_taking_turns_and_reports_the_ratio():
    from cosim.studies.bench import measure_processes, report_processes

    found = measure_processes(repeat=1, stop_time=0.02)
    import os

    for name in ("run", "run_figure_here", "run_no_plot", "monolithic"):
        assert found[name]["wall_s"] > 0.0, name
        if os.access("/usr/bin/time", os.X_OK):  # the child's own peak, not this process's
            assert 10.0 < found[name]["peak_mb"] < 500.0, name
        else:
            assert found[name]["peak_mb"] is None
    assert found["run"]["x_monolithic"] == found["run"]["wall_s"] / found["monolithic"]["wall_s"]
    text = report_processes(found)
    assert "eps-cosim run (CSV, plot, summary)" in text and "the monolithic process" in text
    assert "the same, figure drawn in-process" in text
    assert "target: eps-cosim run <= 2x the monolithic process" in text


def test_bench_memory_compares_a_long_and_a_short_run():
    from cosim.studies.bench import measure_memory, report_memory

    found = measure_memory(long_stop_time=0.4, short_stop_time=0.04)
    assert found["long"]["stop_time"] == 0.4 and found["short"]["stop_time"] == 0.04
    assert found["long_x_short"] == found["long"]["peak_mb"] / found["short"]["peak_mb"]
    assert "target: <= 1.2x" in report_memory(found) and found["long_every_step"]["peak_mb"] > 10.0
