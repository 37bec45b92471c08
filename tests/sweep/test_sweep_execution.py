"""Sweeps on Dask clusters: resume, determinism whatever the batching, failures (cosim/studies/sweep/execution.py).

Every cluster and subprocess started here is shut down in a ``finally``, and
everything that waits has a timeout.
"""

import json
from pathlib import Path

import pytest
from scipy.stats import spearmanr
from sweep_helpers import COSIM_ARGS, SAMPLES, WAIT, by_sample, cosim_spec, read_rows

from cosim.base.paper import TABLE_IV
from cosim.cli.main import main
from cosim.studies import sweep
from cosim.studies.sweep import SweepError, SweepSpec, evaluate_samples, generate_samples, run_sweep
from cosim.studies.sweep.execution import collection_paused


def test_ctrl_c_stops_the_sweep_keeps_the_finished_samples_and_leaves_no_temporary_files(interrupted_then_resumed):
    _, interrupted, _ = interrupted_then_resumed
    assert interrupted["status"] == 130, interrupted["stderr"]
    assert interrupted["tmp_left"] == []  # no dask-scratch-space of the cluster, no FMU copies
    assert "run the same command again" in interrupted["stderr"] and "Traceback" not in interrupted["stderr"]
    assert 1 <= len(interrupted["rows"]) < SAMPLES
    assert all(row["status"] == "completed" for row in interrupted["rows"]), interrupted["rows"]
    assert interrupted["summary"]["status"] == "interrupted"
    assert interrupted["summary"]["finished"] == len(interrupted["rows"])


def test_the_same_command_resumes_on_a_local_cluster(interrupted_then_resumed, capsys, fmu_paths):
    out, interrupted, status = interrupted_then_resumed
    assert status == 0
    summary = json.loads((out / "summary.json").read_text())
    kept = len(interrupted["rows"])
    assert summary["status"] == "complete" and summary["finished"] == SAMPLES
    assert summary["resumed"] == kept and summary["computed_now"] == SAMPLES - kept
    spec = cosim_spec()
    assert json.loads((out / "sweep.json").read_text())["spreads"] == {"plant.J1": 0.1, "plant.C2": 0.2,
                                                                       "tire.K_tire_park": 0.2}
    rows = sweep.read_samples(out / "samples.csv", spec.columns)
    assert sorted(r["sample"] for r in rows) == list(range(SAMPLES))
    rows.sort(key=lambda r: r["sample"])
    # the interrupted run's rows are kept as they were
    assert all(by_sample(read_rows(out / "samples.csv"))[int(r["sample"])] == r for r in interrupted["rows"])
    # the union is the uninterrupted sweep: the same samples and results as evaluated in this process
    assert rows == evaluate_samples(spec, range(SAMPLES), generate_samples(spec), fmu_paths=fmu_paths)

    assert summary["fractions"]["condition_1"] == sum(r["condition_1"] for r in rows) / SAMPLES
    assert summary["fractions"]["condition_2"] == sum(r["condition_2"] for r in rows) / SAMPLES
    assert summary["counts"]["diverged"] == sum(r["diverged"] for r in rows)
    worst = min(rows, key=lambda r: r["pm_deg"])
    assert summary["worst"]["pm_deg"][0]["sample"] == worst["sample"]
    assert summary["worst"]["pm_deg"][0]["params"] == {t: worst[t] for t in spec.targets}
    assert summary["worst"]["hinf_tzw"][0]["hinf_tzw"] == max(r["hinf_tzw"] for r in rows)
    completed = [r for r in rows if r["status"] == "completed"]
    rho = spearmanr([r["hinf_tzw"] for r in completed], [r["vibration_index"] for r in completed]).statistic
    assert summary["vibration_vs_hinf"]["rho"] == pytest.approx(rho)
    for name in ("hist_pm", "hist_gm", "hist_hinf", "vibration_vs_hinf"):
        assert Path(summary["files"][name]).stat().st_size > 5_000
    # once more: every sample is done, nothing is computed
    assert main(["sweep", *COSIM_ARGS, "--out", str(out), "--json"]) == 0
    again = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert again["computed_now"] == 0 and again["resumed"] == SAMPLES
    assert again["fractions"] == summary["fractions"]


def test_sweep_on_a_scheduler_on_loopback(loopback_scheduler, interrupted_then_resumed, tmp_path, capsys):
    from dask.distributed import Client

    out = tmp_path / "remote"
    assert main(["sweep", *COSIM_ARGS, "--scheduler", loopback_scheduler, "--batch-size", "4", "--out", str(out),
                 "--json", "--timeout", str(WAIT)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["status"] == "complete" and summary["computed_now"] == SAMPLES
    # the same samples and results as on the local cluster
    local, _, _ = interrupted_then_resumed
    assert by_sample(read_rows(out / "samples.csv")) == by_sample(read_rows(local / "samples.csv"))
    with collection_paused():  # see docs/faults.md: a collection as a client starts
        client = Client(loopback_scheduler, timeout=WAIT)
    with client:
        stats = client.run(sweep.worker_stats)
    assert len(stats) == 2
    assert sum(s["cosim_runs"] for s in stats.values()) == SAMPLES
    for s in stats.values():
        if s["cosim_runs"]:
            # each worker instantiated the plant and the controller once and reset them after every run
            assert s["fmus_instantiated"] == 2 and s["fmu_resets"] == 2 * s["cosim_runs"]


def test_same_seed_same_results_whatever_the_batching(local_client, tmp_path):
    spec = SweepSpec.create(TABLE_IV[2], {"plant.J1": 0.2, "plant.C2": 0.3, "plant.omega_m": 0.2}, samples=20,
                            seed=11, method="mc")
    one = run_sweep(spec, tmp_path / "one", client=local_client, batch_size=3, plots=False, timeout=WAIT)
    two = run_sweep(spec, tmp_path / "two", client=local_client, batch_size=7, plots=False, timeout=WAIT)
    assert one.status == two.status == "complete"
    assert one.rows == two.rows and len(one.rows) == 20
    assert read_rows(tmp_path / "one" / "samples.csv") != []
    assert by_sample(read_rows(tmp_path / "one" / "samples.csv")) == by_sample(read_rows(tmp_path / "two" / "samples.csv"))
    # controller 2 sits near its stability limit: the spread moves some cars across Condition 1
    assert 0 < one.summary["counts"]["condition_1"] < 20
    other = run_sweep(SweepSpec.create(TABLE_IV[2], {"plant.J1": 0.2, "plant.C2": 0.3, "plant.omega_m": 0.2},
                                       samples=20, seed=12, method="mc"),
                      tmp_path / "other", client=local_client, plots=False, timeout=WAIT)
    assert [r["pm_deg"] for r in other.rows] != [r["pm_deg"] for r in one.rows]


def test_limit_then_resume_equals_an_uninterrupted_sweep(local_client, tmp_path):
    spec = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1, "plant.K": 0.1}, samples=24, seed=5)
    whole = run_sweep(spec, tmp_path / "whole", client=local_client, batch_size=4, plots=False, timeout=WAIT)
    out = tmp_path / "parts"
    first = run_sweep(spec, out, client=local_client, batch_size=4, limit=5, plots=False, timeout=WAIT)
    assert first.status == "partial" and first.computed == 5 and len(read_rows(out / "samples.csv")) == 5
    assert first.summary["complete"] is False and first.summary["finished"] == 5
    with open(out / "samples.csv", "a") as file:
        file.write("17,0.04")  # a row cut short by a crash
    rest = run_sweep(spec, out, client=local_client, batch_size=4, plots=False, timeout=WAIT)
    assert rest.status == "complete" and rest.resumed == 5 and rest.computed == 19
    assert rest.rows == whole.rows
    assert by_sample(read_rows(out / "samples.csv")) == by_sample(read_rows(tmp_path / "whole" / "samples.csv"))
    assert len(read_rows(out / "samples.csv")) == 24
    # a different sweep does not mix with it
    other = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1, "plant.K": 0.1}, samples=24, seed=6)
    with pytest.raises(SweepError, match="differs in: seed"):
        run_sweep(other, out, client=local_client)
    replaced = run_sweep(other, out, client=local_client, fresh=True, plots=False, timeout=WAIT)
    assert replaced.resumed == 0 and replaced.computed == 24


def test_timeout_stops_waiting_and_keeps_the_file_for_a_resume(local_client, tmp_path):
    """One batch of 4 cars, each with its 4 s parking co-simulation (seconds of work), cannot
    finish within 50 ms, however warm the workers are."""
    spec = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1}, samples=4, seed=3, cosim=True)
    out = tmp_path / "slow"
    stopped = run_sweep(spec, out, client=local_client, batch_size=4, plots=False, timeout=0.05)
    assert stopped.status == "timeout" and stopped.computed == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "timeout" and summary["complete"] is False and summary["finished"] == 0
    resumed = run_sweep(spec, out, client=local_client, plots=False, timeout=WAIT)
    assert resumed.status == "complete" and resumed.computed == 4 and len(read_rows(out / "samples.csv")) == 4


def test_a_monte_carlo_sweep_can_be_extended(local_client, tmp_path):
    small = SweepSpec.create(TABLE_IV[4], {"plant.C2": 0.3}, samples=6, method="mc", seed=2)
    large = SweepSpec.create(TABLE_IV[4], {"plant.C2": 0.3}, samples=10, method="mc", seed=2)
    run_sweep(small, tmp_path / "grow", client=local_client, plots=False, timeout=WAIT)
    grown = run_sweep(large, tmp_path / "grow", client=local_client, plots=False, timeout=WAIT)
    assert grown.resumed == 6 and grown.computed == 4
    assert grown.rows == run_sweep(large, tmp_path / "direct", client=local_client, plots=False, timeout=WAIT).rows


def test_cars_that_fail_to_evaluate_fail_the_sweep_and_are_retried(tmp_path, monkeypatch, capsys):
    """A car whose analysis raises: exit 1 naming it, its row marked; the rerun computes it again."""
    from dask.distributed import Client

    real = sweep.evaluate._analysis_row
    broken = {"on": True}

    def flaky(spec, plant):
        if broken["on"] and plant["J1"] > 0.044:
            raise RuntimeError("the rig was unplugged")
        return real(spec, plant)

    monkeypatch.setattr(sweep.evaluate, "_analysis_row", flaky)
    out = tmp_path / "flaky"
    spec = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1}, samples=6, seed=1)
    with collection_paused():  # see docs/faults.md: a collection as a client starts
        client = Client(processes=False, n_workers=1, threads_per_worker=1, dashboard_address=":0")
    with client:
        first = run_sweep(spec, out, client=client, plots=False, timeout=WAIT)
        failed = [row for row in first.rows if row["error"] is not None]
        assert first.status == "failed" and 0 < len(failed) < 6
        assert all("RuntimeError: the rig was unplugged" == row["error"] for row in failed)
        assert json.loads((out / "summary.json").read_text())["errors"] == len(failed)
        broken["on"] = False
        second = run_sweep(spec, out, client=client, plots=False, timeout=WAIT)
    assert second.status == "complete" and second.computed == len(failed) and second.resumed == 6 - len(failed)
    assert all(row["error"] is None for row in second.rows)
    assert len(read_rows(out / "samples.csv")) == 6


def test_the_cli_exits_1_when_cars_fail(tmp_path, monkeypatch, capsys):
    """The command's message and exit status, on a real sweep in which one car's analysis raises."""
    from dask.distributed import Client

    real_row, real_sweep = sweep.evaluate._analysis_row, sweep.run_sweep

    def flaky(spec, plant):
        if plant["J1"] > 0.044:
            raise RuntimeError("the rig was unplugged")
        return real_row(spec, plant)

    with collection_paused():  # see docs/faults.md: a collection as a client starts
        client = Client(processes=False, n_workers=1, threads_per_worker=1, dashboard_address=":0")
    with client:
        monkeypatch.setattr(sweep.evaluate, "_analysis_row", flaky)
        # The command's own cluster would run in other processes, out of the patch's reach.
        monkeypatch.setattr(sweep, "run_sweep", lambda spec, out, **kwargs: real_sweep(
            spec, out, **{**kwargs, "client": client, "scheduler": None}))
        status = main(["sweep", "--controller", "4", "--spread", "plant.J1=10%", "--samples", "4",
                       "--out", str(tmp_path / "s"), "--quiet"])
    err = capsys.readouterr().err
    assert status == 1, err
    assert "cars failed to evaluate (car " in err and "RuntimeError: the rig was unplugged" in err
    assert "run the same command again to retry them" in err


def test_a_limit_computes_only_the_cars_it_needs_whatever_the_number_of_samples(local_client, tmp_path):
    """--samples 1000000 --limit 5: batches go out a few ahead of the results, not all at once."""
    before = sum(stats["samples"] for stats in local_client.run(sweep.worker_stats).values())
    spec = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1}, samples=1_000_000, seed=3, method="mc")
    result = run_sweep(spec, tmp_path / "huge", client=local_client, limit=5, plots=False, timeout=WAIT)
    after = sum(stats["samples"] for stats in local_client.run(sweep.worker_stats).values())
    assert result.status == "partial" and result.computed == 5
    assert [row["sample"] for row in result.rows] == [0, 1, 2, 3, 4]
    assert after - before <= 5 + 2 * 2  # the five, and at most one batch in flight per worker slot


def test_a_small_sweep_runs_in_this_process_and_gives_the_cluster_s_results(local_client, tmp_path, monkeypatch):
    spec = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1, "plant.K": 0.1}, samples=8, seed=5)
    on_cluster = run_sweep(spec, tmp_path / "cluster", client=local_client, plots=False, timeout=WAIT)

    def no_cluster(*args, **kwargs):
        raise AssertionError("a cluster was started for a small sweep")

    monkeypatch.setattr(sweep.execution, "_start_client", no_cluster)
    here = run_sweep(spec, tmp_path / "here", plots=False)
    assert here.status == on_cluster.status == "complete"
    assert here.rows == on_cluster.rows
    # the cluster appends rows as batches finish, in any order; the same rows
    assert by_sample(read_rows(tmp_path / "here" / "samples.csv")) == by_sample(read_rows(tmp_path / "cluster"
                                                                                          / "samples.csv"))


def test_a_scheduler_that_accepts_but_never_answers_fails_within_the_timeout(tmp_path, capsys):
    """A socket on 127.0.0.1 that accepts connections and never answers the handshake."""
    import socket
    import time

    server = socket.socket()
    try:
        server.bind(("127.0.0.1", 0))
        server.listen(8)
        address = f"tcp://127.0.0.1:{server.getsockname()[1]}"
        started = time.monotonic()
        status = main(["sweep", "--controller", "4", "--spread", "plant.J1=10%", "--samples", "3",
                       "--scheduler", address, "--timeout", "2", "--out", str(tmp_path / "s"), "--quiet"])
        waited = time.monotonic() - started
    finally:
        server.close()
    err = capsys.readouterr().err
    assert status == 2 and err.count("\n") == 1, err
    assert f"--scheduler {address}: cannot connect" in err and "no answer before the --timeout of 2 s" in err
    assert waited < WAIT  # it returned (before the fix it hung for good)


def test_a_limited_sweep_of_ten_million_samples_holds_no_list_of_them(tmp_path):
    """Memory follows the cars computed: --samples 10**7 --limit 2 in this process stays small."""
    import tracemalloc

    spec = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1}, samples=10_000_000, seed=3, method="mc")
    tracemalloc.start()
    try:
        result = run_sweep(spec, tmp_path / "huge", workers=1, limit=2, plots=False, progress=False)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert result.status == "partial" and [row["sample"] for row in result.rows] == [0, 1]
    assert peak < 50e6, peak  # a list of the 10**7 sample numbers alone would take about 360 MB


def test_a_local_cluster_keeps_its_scratch_space_in_a_folder_removed_with_it(tmp_path, monkeypatch):
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    client, close = sweep.execution._start_client(None, 1)
    try:
        assert client.submit(sum, [1, 2]).result(timeout=WAIT) == 3
        (scratch,) = tmp_path.iterdir()
        assert scratch.name.startswith("eps-cosim-dask-") and (scratch / "dask-scratch-space").is_dir()
    finally:
        client.close()
        close()
    assert list(tmp_path.iterdir()) == []


def test_a_sweep_in_this_process_stops_at_ctrl_c_or_sigterm_and_keeps_no_interrupted_car(interrupted_in_process):
    # Before, each signal stopped only the car being run, which was kept as a finished row with
    # no vibration index (and skipped on resume); the sweep went on.
    interrupted = interrupted_in_process
    assert interrupted["status"] == 130, interrupted["stderr"]
    assert "run the same command again" in interrupted["stderr"]
    assert 1 <= len(interrupted["rows"]) < SAMPLES
    assert all(row["status"] == "completed" for row in interrupted["rows"])
    assert interrupted["summary"]["finished"] == len(interrupted["rows"])
    assert interrupted["tmp_left"] == []


def test_a_new_sweep_that_fails_before_its_first_car_leaves_no_folder(tmp_path, capsys):
    # --scheduler foo was refused, but left sweep.json and an empty samples.csv behind.
    from helpers import usage_error

    out = tmp_path / "out"
    line = usage_error(capsys, ["sweep", "--controller", "4", "--samples", "3", "--spread", "plant.J1=10%",
                                "--scheduler", "foo", "--timeout", "5", "--out", str(out)])
    assert "--scheduler foo: cannot connect" in line
    assert not out.exists()
    out.mkdir()  # a folder that was there stays, empty
    usage_error(capsys, ["sweep", "--controller", "4", "--samples", "3", "--spread", "plant.J1=10%",
                         "--scheduler", "foo", "--timeout", "5", "--out", str(out)])
    assert out.is_dir() and not list(out.iterdir())


def test_the_workers_to_kill_are_found_by_the_nannies_public_pid(local_client):
    """close_dask finds a LocalCluster's worker processes by Nanny.pid: each is a live child of this
    process and runs the worker that the scheduler knows (distributed's own view of the pid)."""
    import multiprocessing
    import os

    cluster = local_client.cluster
    pids = sorted(nanny.pid for nanny in cluster.workers.values())
    assert len(pids) == 2 and all(pids)
    assert pids == sorted(local_client.run(os.getpid).values())
    assert set(pids) <= {child.pid for child in multiprocessing.active_children()}


def test_a_dask_close_that_never_ends_is_abandoned_in_time_and_its_workers_killed():
    """A Client.close() once waited in distributed's LoopRunner.stop for more than 13 minutes."""
    import subprocess
    import threading
    import time
    from types import SimpleNamespace

    from cosim.studies.sweep.execution import close_dask

    forever = threading.Event()
    worker = subprocess.Popen(["sleep", "600"])
    try:
        client = SimpleNamespace(close=lambda timeout: forever.wait())  # ignores its timeout, as that wait did
        cluster = SimpleNamespace(close=lambda timeout: forever.wait(),
                                  workers={"w": SimpleNamespace(pid=worker.pid)})
        start = time.monotonic()
        assert close_dask(client, cluster, timeout=0.5) is False
        assert time.monotonic() - start < 15.0
        assert worker.wait(timeout=10) == -9  # killed, not left behind
    finally:
        forever.set()
        worker.kill()
        worker.wait()
    closed = []
    assert close_dask(SimpleNamespace(close=lambda timeout: closed.append(timeout)), None, timeout=3.0) is True
    assert closed == [3.0]


def test_every_test_has_a_time_limit_so_that_a_hang_fails_one_test_not_the_run(request):
    """A hung Dask close stopped the whole suite for good (pytest-timeout, pyproject.toml)."""
    assert request.config.pluginmanager.hasplugin("timeout")
    assert float(request.config.getini("timeout")) == 600.0
    assert request.config.getini("timeout_method") == "signal"  # the test fails, the run goes on
