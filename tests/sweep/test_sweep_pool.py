"""Sweeps on the local pool of worker processes, and what a sweep imports (cosim/studies/sweep/pool.py, execution.py).

Every subprocess started here is shut down in a ``finally`` (conftest), and
everything that waits has a timeout.
"""

import json
import os
import signal
import subprocess
import sys

import pytest
from sweep_children import SLOWER, group_is_gone, group_left, start_child, stop_group
from sweep_helpers import COSIM_ARGS, SAMPLES, WAIT, by_sample, cosim_spec, read_rows

from cosim.base.paper import TABLE_IV
from cosim.cli.main import main
from cosim.studies import sweep
from cosim.studies.sweep import SweepSpec, evaluate_samples, generate_samples, run_sweep
from cosim.studies.sweep import execution as ex
from cosim.studies.sweep.pool import WorkerPool, _cars

ANALYSIS_ARGS = ["--controller", "4", "--spread", "plant.J1=10%", "--spread", "plant.C2=20%", "--seed", "0"]

# A child that runs the command, then prints which of these modules it imported and how its
# pools started their workers.
_REPORTING_CHILD = """
import json, sys
from cosim.studies.sweep import pool
methods = []
_init = pool.WorkerPool.__init__
def _recording(self, *args, **kwargs):
    _init(self, *args, **kwargs)
    methods.append(self.method)
pool.WorkerPool.__init__ = _recording
from cosim.cli.main import main
status = main(sys.argv[1:])
print(json.dumps({"loaded": sorted(m for m in ("dask", "distributed") if m in sys.modules), "methods": methods}))
sys.exit(status)
"""


def _reporting_cli(*argv):
    done = subprocess.run([sys.executable, "-c", _REPORTING_CHILD, *map(str, argv)], capture_output=True, text=True,
                          timeout=WAIT)
    return done, json.loads(done.stdout.strip().splitlines()[-1])


def test_a_small_sweep_runs_in_this_process_without_importing_dask(tmp_path):
    done, report = _reporting_cli("sweep", *ANALYSIS_ARGS, "--samples", "5", "--quiet", "--no-plot",
                                  "--out", tmp_path / "s")
    assert done.returncode == 0, done.stderr
    assert report == {"loaded": [], "methods": []}
    assert len(read_rows(tmp_path / "s" / "samples.csv")) == 5


def test_a_sweep_on_a_pool_forks_its_workers_and_does_not_import_dask(tmp_path):
    done, report = _reporting_cli("sweep", *COSIM_ARGS, "--workers", "2", "--quiet", "--no-plot",
                                  "--out", tmp_path / "s")
    assert done.returncode == 0, done.stderr
    assert report == {"loaded": [], "methods": ["fork"]}
    spec = cosim_spec()
    rows = sweep.read_samples(tmp_path / "s" / "samples.csv", spec.columns)
    assert sorted(rows, key=lambda r: r["sample"]) == evaluate_samples(spec, range(SAMPLES), generate_samples(spec))


def test_where_a_sweep_runs():
    small = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1}, samples=10)
    cosim = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1}, samples=10, cosim=True)  # 4 s each
    assert ex.where(small, 10) == "here"  # a few milliseconds of cars
    assert ex.where(small, 10, workers=2, in_process=False) == "pool"
    assert ex.where(cosim, 10) == "pool"  # seconds of cars, on the default 2 workers
    assert ex.where(cosim, 10, workers=1) == "here"
    assert ex.where(cosim, 10, in_process=True) == "here"
    assert ex.where(cosim, 10, scheduler="tcp://127.0.0.1:8786") == "dask"
    many = int(ex.DASK_SECONDS / ex.estimated_seconds(cosim, 1)) + 1
    assert ex.where(cosim, many) == ("dask" if ex.dask_installed() else "pool")
    assert ex.where(cosim, many, native=True) == "pool"  # the native FMUs are faster
    assert ex.estimated_seconds(cosim, 10, native=True) < ex.estimated_seconds(cosim, 10)


def test_a_large_local_sweep_without_dask_runs_on_the_pool(monkeypatch):
    cosim = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1}, samples=10**6, cosim=True)
    monkeypatch.setattr(ex, "dask_installed", lambda: False)
    assert ex.where(cosim, 10**6) == "pool"


class _Recorded(WorkerPool):
    made = []

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.made.append(self)


def test_the_pool_gives_the_rows_of_this_process_bit_for_bit_and_reuses_each_worker_s_fmus(tmp_path, monkeypatch,
                                                                                            fmu_paths):
    spec = cosim_spec()
    here = run_sweep(spec, tmp_path / "here", in_process=True, plots=False, progress=False)
    monkeypatch.setattr("cosim.studies.sweep.pool.WorkerPool", _Recorded)  # where the execution imports it from
    _Recorded.made.clear()
    pooled = run_sweep(spec, tmp_path / "pool", in_process=False, workers=2, batch_size=3, plots=False,
                       progress=False, timeout=WAIT)
    assert here.status == pooled.status == "complete"
    assert pooled.rows == here.rows == evaluate_samples(spec, range(SAMPLES), generate_samples(spec),
                                                        fmu_paths=fmu_paths)
    # the file holds the same text (every float's repr) for every car, in the order the batches came back
    assert by_sample(read_rows(tmp_path / "pool" / "samples.csv")) == by_sample(read_rows(tmp_path / "here"
                                                                                          / "samples.csv"))
    (pool,) = _Recorded.made
    stats = pool.stats.values()
    assert sum(s["cosim_runs"] for s in stats) == SAMPLES
    for s in stats:
        # more batches (11 of 3 cars) than workers: each worker loaded the plant and the controller
        # once and reset them after every run, across its batches
        assert s["fmus_instantiated"] == 2 and s["fmu_resets"] == 2 * s["cosim_runs"]
    assert not pool.scratch.exists()  # the workers' temporary files are gone


def test_a_sweep_compiles_the_c_helper_before_its_workers_fork_so_no_worker_compiles(tmp_path, monkeypatch):
    # A worker ended by a Ctrl-C while it compiled the helper (a fresh cache) left its compiler
    # running, and then a zombie in the command's process group.
    from cosim.hosting import fmi_stage

    compiled = tmp_path / "compiled_by"
    compile_helper = fmi_stage._compile

    def recorded(target):
        with open(compiled, "a") as log:
            log.write(f"{os.getpid()}\n")
        compile_helper(target)

    monkeypatch.setattr(fmi_stage, "_library_path", lambda: tmp_path / "helper" / "_fmi_stage_fresh.so")
    monkeypatch.setattr(fmi_stage, "_compile", recorded)
    monkeypatch.setattr(fmi_stage, "_state", {})
    monkeypatch.setattr(fmi_stage, "_formatter", {})
    result = run_sweep(cosim_spec(), tmp_path / "s", in_process=False, workers=2, plots=False, progress=False,
                       timeout=WAIT)
    assert result.status == "complete"
    assert compiled.read_text().split() == [str(os.getpid())]  # here, once, not in a worker


def test_the_pool_stops_at_a_limit_and_at_a_timeout_and_resumes(tmp_path):
    spec = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1}, samples=1_000_000, seed=3, method="mc")
    limited = run_sweep(spec, tmp_path / "huge", in_process=False, workers=2, limit=5, plots=False, progress=False,
                        timeout=WAIT)
    assert limited.status == "partial" and [row["sample"] for row in limited.rows] == [0, 1, 2, 3, 4]
    # one batch of 4 cars with a 4 s parking run each: seconds of work, which 50 ms cannot hold
    slow = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1}, samples=4, seed=3, cosim=True)
    stopped = run_sweep(slow, tmp_path / "slow", in_process=False, workers=2, batch_size=4, plots=False,
                        progress=False, timeout=0.05)
    assert stopped.status == "timeout" and stopped.computed == 0
    resumed = run_sweep(slow, tmp_path / "slow", in_process=False, workers=2, plots=False, progress=False,
                        timeout=WAIT)
    assert resumed.status == "complete" and resumed.computed == 4


def test_ctrl_c_stops_a_pool_keeps_the_rows_and_leaves_no_process_or_file(interrupted_then_resumed_on_a_pool):
    _, interrupted, _ = interrupted_then_resumed_on_a_pool
    assert interrupted["status"] == 130, interrupted["stderr"]
    assert "run the same command again" in interrupted["stderr"] and "Traceback" not in interrupted["stderr"]
    assert 1 <= len(interrupted["rows"]) < SAMPLES
    assert interrupted["summary"]["status"] == "interrupted"
    assert interrupted["summary"]["finished"] == len(interrupted["rows"])
    assert interrupted["group_gone"], f"a worker process outlived the command: {interrupted['group_left']}"
    assert interrupted["tmp_left"] == []


def test_the_same_command_resumes_on_a_pool(interrupted_then_resumed_on_a_pool, fmu_paths):
    out, interrupted, status = interrupted_then_resumed_on_a_pool
    assert status == 0
    summary = json.loads((out / "summary.json").read_text())
    kept = len(interrupted["rows"])
    assert summary["status"] == "complete" and summary["resumed"] == kept and summary["computed_now"] == SAMPLES - kept
    spec = cosim_spec()
    rows = sorted(sweep.read_samples(out / "samples.csv", spec.columns), key=lambda r: r["sample"])
    assert rows == evaluate_samples(spec, range(SAMPLES), generate_samples(spec), fmu_paths=fmu_paths)


# A preamble that makes the analysis of every car with J1 above the nominal 0.044 end its process.
_DYING = """
import os, signal
from cosim.studies.sweep import evaluate
_row = evaluate._analysis_row
def _dying(spec, plant):
    if plant["J1"] > 0.0445:
        {death}
    return _row(spec, plant)
evaluate._analysis_row = _dying
"""


@pytest.mark.parametrize("death, how", [("os.kill(os.getpid(), signal.SIGSEGV)", "killed by SIGSEGV"),
                                        ("os._exit(3)", "exit status 3")])
def test_a_worker_that_dies_fails_the_sweep_naming_the_cars_lost(tmp_path, death, how):
    out = tmp_path / "s"
    process = start_child(_DYING.format(death=death), ["sweep", *ANALYSIS_ARGS, "--samples", "40", "--workers", "2",
                                                       "--batch-size", "2", "--quiet", "--no-plot", "--out", str(out)],
                          tmp_path / "tmp")
    try:
        _, err = process.communicate(timeout=WAIT)
        left = [] if group_is_gone(process) else group_left(process)
    finally:
        stop_group(process)
    assert process.returncode == 1, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert f"a worker process died ({how}) while computing cars " in lines[0]
    assert "they are not in the file" in lines[0] and "run the same command again" in lines[0]
    lost = set()
    for part in lines[0].split("while computing cars ", 1)[1].split(":", 1)[0].split(", "):
        first, _, last = part.partition("-")
        lost.update(range(int(first), int(last or first) + 1))
    rows = read_rows(out / "samples.csv")
    assert lost and all(float(row["plant.J1"]) <= 0.0445 for row in rows)  # no car that died, no half row
    assert not lost & {int(row["sample"]) for row in rows}
    assert not left, f"a worker process outlived the command: {left}"
    assert list((tmp_path / "tmp").iterdir()) == []
    assert json.loads((out / "summary.json").read_text())["status"] == "failed"


def test_a_dead_worker_on_the_api_is_a_failure_not_an_exception(tmp_path):
    """The pool's own message, and the cars that were lost, when a worker is killed mid-batch."""
    spec = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1}, samples=4, seed=3, cosim=True)
    pool = WorkerPool(1, method="spawn")
    try:
        (hello,) = pool._hello
        pid = hello.result(timeout=WAIT)
        from cosim.studies.sweep.spec import Sampler
        from cosim.studies.sweep.store import _CsvAppender

        appender = _CsvAppender(tmp_path / "samples.csv", spec.columns)
        failures = []

        class Bar:
            def update(self, n):
                import os

                os.kill(pid, signal.SIGKILL)  # the worker dies after its first batch came back

        try:
            rows, status = pool.run(spec, range(4), 4, Sampler(spec), appender, Bar(), True, None, 1, None,
                                    failures)
        finally:
            appender.close()
    finally:
        pool.close()
    assert status is None and len(rows) == 1
    (failure,) = failures
    assert failure.startswith("a worker process died (killed by SIGKILL) while computing cars ")
    assert not pool.scratch.exists()


def test_workers_fork_only_from_a_process_without_fmus_or_threads(fmu_paths):
    """Forking copies an FMU's state and other threads' locks: then the workers start afresh."""
    code = f"""
import threading
from cosim.studies.sweep.pool import fork_is_safe, _start_method
print(fork_is_safe(), _start_method())
stop = threading.Event()
thread = threading.Thread(target=stop.wait)
thread.start()
print(fork_is_safe())
stop.set()
thread.join()
from cosim.hosting.fmu import FmuComponent
fmu = FmuComponent("plant", {str(fmu_paths["plant"])!r})
print(fork_is_safe(), _start_method())
fmu.terminate()
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=WAIT)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split("\n")[:3] == ["True fork", "False", "False forkserver"]


def test_cars_are_named_as_ranges():
    assert _cars([9, 3, 4, 5, 11, 12]) == "3-5, 9, 11-12"
    assert _cars([7]) == "7" and _cars([]) == ""


def test_scheduler_without_dask_names_the_sweep_extra(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(ex, "dask_installed", lambda: False)
    status = main(["sweep", *ANALYSIS_ARGS, "--samples", "3", "--scheduler", "tcp://127.0.0.1:1", "--quiet",
                   "--out", str(tmp_path / "s")])
    err = capsys.readouterr().err
    assert status == 1 and err.count("\n") == 1, err
    assert "need dask and distributed, which are not installed: pip install 'eps-cosim[sweep]'" in err
    assert not (tmp_path / "s").exists()


def test_sigterm_stops_a_pool_as_ctrl_c_does_and_leaves_no_process_or_file(terminated_on_a_pool):
    # Before, the command died at once (143) without a summary, and its workers and figure
    # process lived on, each car's run taking the SIGTERM as a request to stop that car alone.
    interrupted = terminated_on_a_pool
    assert interrupted["status"] == 130, interrupted["stderr"]
    assert "run the same command again" in interrupted["stderr"] and "Traceback" not in interrupted["stderr"]
    assert 1 <= len(interrupted["rows"]) < SAMPLES
    assert interrupted["summary"]["status"] == "interrupted"
    assert interrupted["group_gone"], f"a worker process outlived the command: {interrupted['group_left']}"
    assert interrupted["tmp_left"] == []


def test_a_folder_in_use_by_a_sweep_is_refused_to_another_sweep_and_to_a_run(tmp_path, capsys, fmu_paths):
    # Two sweeps in one folder wrote each car twice (593 rows for 300 cars); a run overwrote its summary.
    import time

    from helpers import usage_error

    out = tmp_path / "out"
    args = ["sweep", *COSIM_ARGS, "--batch-size", "1", "--workers", "2", "--out", str(out), "--quiet"]
    process = start_child(SLOWER, args, tmp_path / "tmp")
    try:
        deadline = time.monotonic() + WAIT
        while not ((out / "samples.csv").is_file() and (out / "samples.csv").read_text().count("\n") >= 2):
            assert process.poll() is None, process.communicate()
            assert time.monotonic() < deadline, "no samples arrived"
            time.sleep(0.02)
        for argv in (args, ["run", "parking", "--cores", "--stop-time", "0.05", "--out", str(out)]):
            line = usage_error(capsys, argv)
            assert f"output folder {out} is in use by another run or sweep" in line, line
    finally:
        stop_group(process)
