"""`eps-cosim bench` runs every measurement and reports them (figures only: nothing here is timed)."""

import json

from cosim.bench import measure, report
from cosim.cli import main


def test_bench_measures_every_way_and_reports_the_targets():
    results = measure(repeat=1, stop_time=0.02, libcosim=True)
    for name in ("cosim", "master_no_recording", "master_ctypes", "direct_fmi", "direct_fmi_ctypes",
                 "core_steps_tire_driver", "monolithic"):
        assert results[name] > 0.0, name
    assert isinstance(results["libcosim"], float) and results["libcosim"] > 0.0, results["libcosim"]
    assert results["fmu_calls_through"].startswith("the C helper")
    text = report(results)
    for words in ("co-simulation (eps-cosim run)", "the same, FMU calls via ctypes", "master bookkeeping",
                  "<= 3x the monolithic loop", ">= 2x faster than libcosim"):
        assert words in text


def test_bench_command_prints_json(capsys):
    assert main(["bench", "--repeat", "1", "--stop-time", "0.01", "--no-libcosim", "--json"]) == 0
    figures = json.loads(capsys.readouterr().out)
    assert figures["steps"] == 100 and figures["libcosim"] is None


def test_bench_refuses_bad_arguments(capsys):
    assert main(["bench", "--repeat", "0"]) == 2
    assert "--repeat must be >= 1" in capsys.readouterr().err


def test_bench_sweeps_runs_every_process_and_reports_the_sweep_targets():
    from cosim.bench import measure_sweeps, report_sweeps

    results = measure_sweeps(repeat=1, cars=2, cosim_cars=1, cosim_stop_time=0.05)
    for name in ("sweep_process", "plain_loop_process", "cosim_workers_1", "cosim_workers_2"):
        assert results[name] > 0.0, name
    text = report_sweeps(results)
    assert "sweep <= 1.5x the plain loop" in text and "a second worker speeds --cosim up" in text
