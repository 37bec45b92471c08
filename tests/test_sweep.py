"""Robustness sweeps on Dask (issue 10): sampling, per-sample results, clusters, determinism, resume.

Every cluster and subprocess started here is shut down in a ``finally``, and
everything that waits has a timeout.
"""

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import spearmanr

from cosim import sweep
from cosim.analysis import analyze
from cosim.cli import main
from cosim.paper import TABLE_IV
from cosim.scenarios import VIBRATION_THRESHOLD, run_scenario
from cosim.sweep import FmuBundle, SweepError, SweepSpec, evaluate_samples, generate_samples, run_sweep

WAIT = 120  # s: the longest any single wait here may take before the test fails

# The cosim sweep that the interrupted and resumed local-cluster runs, the remote-cluster run
# and the in-process evaluation must all agree on, sample by sample.
SAMPLES = 32
COSIM_ARGS = ["--controller", "3", "--spread", "plant.J1=10%", "--spread", "plant.C2=20%",
              "--spread", "tire.K_tire_park=20%", "--samples", str(SAMPLES), "--seed", "7", "--cosim",
              "--stop-time", "0.05"]


def cosim_spec():
    return SweepSpec.create(TABLE_IV[3], {"plant.J1": 0.1, "plant.C2": 0.2, "tire.K_tire_park": 0.2},
                            samples=SAMPLES, seed=7, cosim=True, stop_time=0.05, controller=3)


def read_rows(path):
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


def by_sample(rows):
    return {int(row["sample"]): row for row in rows}


# --------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def local_client():
    """A LocalCluster of two worker processes on loopback, shared by the API-level tests."""
    from dask.distributed import Client, LocalCluster

    cluster = client = None
    try:
        cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None, silence_logs=40)
        client = Client(cluster, timeout=WAIT)
        yield client
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()


def _stop_group(process):
    """Stop a subprocess started with ``start_new_session`` and everything it started."""
    if process.poll() is None:
        try:
            os.killpg(process.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        try:
            process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            pass
    try:
        os.killpg(process.pid, signal.SIGKILL)  # leftovers of the group, if any
    except ProcessLookupError:
        pass
    process.wait(timeout=20)


@pytest.fixture
def loopback_scheduler(tmp_path):
    """``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1; yields the scheduler address."""
    scheduler_file = tmp_path / "scheduler.json"
    processes = []
    logs = []

    def start(name, args):
        log = open(tmp_path / f"{name}.log", "w")
        logs.append(log)
        processes.append(subprocess.Popen([sys.executable, "-m", "dask", *args], stdout=log,
                                          stderr=subprocess.STDOUT, start_new_session=True, cwd=tmp_path))

    try:
        start("scheduler", ["scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                            "--scheduler-file", str(scheduler_file), "--idle-timeout", "300"])
        deadline = time.monotonic() + WAIT
        while not scheduler_file.is_file() or not scheduler_file.read_text().strip():
            assert processes[0].poll() is None, (tmp_path / "scheduler.log").read_text()
            assert time.monotonic() < deadline, "the scheduler did not start"
            time.sleep(0.1)
        address = json.loads(scheduler_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        for k in (1, 2):
            start(f"worker{k}", ["worker", address, "--host", "127.0.0.1", "--nthreads", "1", "--nworkers", "1",
                                 "--no-dashboard", "--death-timeout", "60", "--name", f"w{k}",
                                 "--local-directory", str(tmp_path / f"w{k}")])
        from dask.distributed import Client

        with Client(address, timeout=WAIT) as client:
            client.wait_for_workers(2, timeout=WAIT)
        yield address
    finally:
        for process in reversed(processes):
            _stop_group(process)
        for log in logs:
            log.close()


@pytest.fixture(scope="module")
def interrupted_then_resumed(tmp_path_factory, fmu_paths):
    """``eps-cosim sweep ... --cosim`` interrupted by Ctrl-C, then the same command again.

    Both runs start their own LocalCluster of two worker processes, as for a user.
    """
    out = tmp_path_factory.mktemp("sweep_local")
    args = [*COSIM_ARGS, "--batch-size", "1", "--out", str(out)]
    process = subprocess.Popen([sys.executable, "-m", "cosim", "sweep", *args, "--quiet"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        csv_path = out / "samples.csv"
        deadline = time.monotonic() + WAIT
        while not (csv_path.is_file() and csv_path.read_text().count("\n") >= 2):
            assert process.poll() is None, process.communicate()
            assert time.monotonic() < deadline, "no samples arrived"
            time.sleep(0.02)
        os.killpg(process.pid, signal.SIGINT)  # Ctrl-C in a terminal reaches the whole process group
        _, err = process.communicate(timeout=WAIT)
    finally:
        _stop_group(process)
    interrupted = {"status": process.returncode, "stderr": err, "rows": read_rows(out / "samples.csv"),
                   "summary": json.loads((out / "summary.json").read_text())}
    status = main(["sweep", *args, "--json", "--timeout", str(WAIT)])
    return out, interrupted, status


# --------------------------------------------------------------------------- specification

@pytest.mark.parametrize("args, message", [
    (["--spread", "plant.J1=10"], "in percent"),
    (["--spread", "plant.J1=ten%"], "is not a number"),
    (["--spread", "plant.J1=0%"], "> 0%"),
    (["--spread", "plant.J1=150%"], "<= 100%"),
    (["--spread", "plant.J1=100%"], "outside the declared range"),
    (["--spread", "plant.J9=10%"], "no parameter 'plant.J9'"),
    (["--spread", "plant.h_max=10%"], "not a car-to-car parameter"),
    (["--spread", "driver.Kp=10%"], "not a car-to-car parameter"),
    (["--spread", "J1=10%"], "is not INSTANCE.NAME"),
    (["--spread", "plant.J1"], "INSTANCE.NAME=PERCENT%"),
    (["--spread", "plant.J1=10%", "--spread", "plant.J1=5%"], "spread twice"),
    (["--spread", "tire.K_tire_park=10%"], "add --cosim"),
    (["--spread", "plant.F_c=10%"], "add --cosim"),
    (["--spread", "plant.J1=10%", "--stop-time", "1"], "give cosim"),
    (["--spread", "plant.J1=10%", "--param", "plant.J1=-1"], "out of range"),
    (["--spread", "plant.J1=10%", "--param", "controller.Ts=1e-3"], "only plant and tire"),
    (["--spread", "plant.J1=10%", "--samples", "0"], "--samples 0 must be >= 1"),
    (["--spread", "plant.J1=10%", "--workers", "2", "--scheduler", "tcp://127.0.0.1:1"], "--workers"),
    ([], "at least one --spread"),
])
def test_bad_sweep_options_are_one_line_usage_errors(args, message, capsys, tmp_path):
    status = main(["sweep", "--controller", "3", *args, "--out", str(tmp_path / "never")])
    err = capsys.readouterr().err
    assert status == 2
    assert err.startswith("eps-cosim: error: ") and err.count("\n") == 1, err
    assert message in err
    assert not (tmp_path / "never").exists()


def test_the_controller_is_required(capsys):
    assert main(["sweep", "--spread", "plant.J1=10%"]) == 2
    assert "--controller N" in capsys.readouterr().err


def test_spec_is_canonical_and_nominal_values_can_be_given():
    one = SweepSpec.create(TABLE_IV[4], [("plant", "C2", 0.2), ("plant", "J1", 0.1)], params={"plant": {"J1": 0.05}})
    two = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1, "plant.C2": 0.2}, params={"plant": {"J1": 0.05}})
    assert one == two and one.targets == ("plant.J1", "plant.C2")
    assert one.spreads[0].nominal == 0.05 and one.spreads[1].nominal == 1.35
    assert one.identity() == two.identity()
    assert SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1}, seed=1).identity() != one.identity()


# --------------------------------------------------------------------------- sampling

@pytest.mark.parametrize("method", ["mc", "lhs"])
def test_samples_are_reproducible_and_inside_the_spread(method):
    spec = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1, "plant.C2": 0.3, "plant.K": 0.05}, samples=50, seed=3,
                            method=method)
    values = generate_samples(spec)
    assert values.shape == (50, 3)
    np.testing.assert_array_equal(values, generate_samples(spec))
    other = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1, "plant.C2": 0.3, "plant.K": 0.05}, samples=50, seed=4,
                             method=method)
    assert not np.any(values == generate_samples(other))
    for j, s in enumerate(spec.spreads):
        assert np.all((values[:, j] >= s.low) & (values[:, j] <= s.high))
        # the draws fill the range, not just its middle
        assert values[:, j].min() < s.nominal * (1 - 0.8 * s.fraction)
        assert values[:, j].max() > s.nominal * (1 + 0.8 * s.fraction)
        if method == "lhs":
            # Latin hypercube: exactly one sample in each of the N equal strata of every parameter
            strata = np.floor(50 * (values[:, j] - s.low) / (s.high - s.low)).astype(int)
            assert sorted(strata) == list(range(50))


def test_monte_carlo_sample_i_does_not_depend_on_the_number_of_samples():
    small = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1, "plant.C2": 0.3}, samples=5, method="mc")
    large = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1, "plant.C2": 0.3}, samples=12, method="mc")
    np.testing.assert_array_equal(generate_samples(small), generate_samples(large)[:5])
    assert small.identity() == large.identity()  # so a Monte Carlo sweep can be extended


# --------------------------------------------------------------------------- one sample

def test_a_sample_is_the_analysis_and_the_parking_run_of_that_car(fmu_paths):
    spec = cosim_spec()
    values = generate_samples(spec)[:2]
    rows = evaluate_samples(spec, [0, 1], values, fmu_paths=fmu_paths)
    before = sweep.worker_stats()
    again = evaluate_samples(spec, [0, 1], values, fmu_paths=fmu_paths)  # the FMUs are reset and reused
    after = sweep.worker_stats()
    fresh = evaluate_samples(spec, [0, 1], values, fmu_paths=fmu_paths, reuse=False)
    assert rows == again == fresh
    assert after["fmus_instantiated"] == before["fmus_instantiated"]
    assert after["fmu_resets"] == before["fmu_resets"] + 4  # plant and controller, two runs

    for row, (j1, c2, k_tire) in zip(rows, values):
        assert row["error"] is None
        assert (row["plant.J1"], row["plant.C2"], row["tire.K_tire_park"]) == (j1, c2, k_tire)
        expected = analyze(TABLE_IV[3], plant={"J1": j1, "C2": c2})
        assert row["pm_deg"] == expected.pm_deg and row["gm_db"] == expected.gm_db
        assert row["hinf_tzw"] == expected.hinf_tzw
        assert row["condition_1"] == expected.condition_1 and row["condition_2"] == expected.condition_2
        run = run_scenario("parking", sections=TABLE_IV[3], params={"plant": {"J1": j1, "C2": c2},
                                                                    "tire": {"K_tire_park": k_tire}},
                           stop_time=spec.stop_time, fmu_paths=fmu_paths)
        assert row["status"] == run.run.status and row["diverged"] == run.diverged
        assert row["vibration_index"] == run.vibration_index
        assert row["max_abs_tau_s"] == run.max_abs_tau_s
        assert row["vibrates"] == (run.vibration_index >= VIBRATION_THRESHOLD)
    # a tire parameter changes the run but not the linear analysis
    softer = values[:1].copy()
    softer[0, 2] *= 0.9
    (other,) = evaluate_samples(spec, [0], softer, fmu_paths=fmu_paths)
    assert all(other[key] == rows[0][key] for key in sweep.ANALYSIS_COLUMNS)
    assert other["vibration_index"] != rows[0]["vibration_index"]


def test_a_worker_without_the_clients_files_gets_the_fmu_bytes(fmu_paths, tmp_path):
    bundle = FmuBundle.from_paths(fmu_paths)
    assert {i: Path(p) for i, p in bundle.local_paths().items()} == {i: Path(fmu_paths[i]) for i in bundle.files}
    _, digest, data = bundle.files["plant"]
    elsewhere = FmuBundle({"plant": (str(tmp_path / "not_here" / "EpsPlant.fmu"), digest, data)})
    local = elsewhere.local_paths()["plant"]
    assert local != fmu_paths["plant"] and local.name == "EpsPlant.fmu"
    assert local.read_bytes() == Path(fmu_paths["plant"]).read_bytes()


# --------------------------------------------------------------------------- on clusters

def test_ctrl_c_stops_the_sweep_and_keeps_the_finished_samples(interrupted_then_resumed):
    _, interrupted, _ = interrupted_then_resumed
    assert interrupted["status"] == 130, interrupted["stderr"]
    assert "run the same command again" in interrupted["stderr"] and "Traceback" not in interrupted["stderr"]
    assert 1 <= len(interrupted["rows"]) < SAMPLES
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
    with Client(loopback_scheduler, timeout=WAIT) as client:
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


def test_summary_counts_samples_that_fail():
    spec = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1}, samples=3)
    good = {"sample": 0, "plant.J1": 0.044, "pm_deg": 10.0, "gm_db": 5.0, "hinf_tzw": 0.9, "condition_1": True,
            "condition_2": True, "closed_loop_stable": True, "error": None}
    bad = {**good, "pm_deg": -3.0, "gm_db": -1.0, "hinf_tzw": 2.0, "condition_1": False, "condition_2": False,
           "sample": 1, "plant.J1": 0.047}
    broken = {**dict.fromkeys(good), "sample": 2, "plant.J1": 0.041, "error": "ValueError: boom"}
    summary = sweep.summarize(spec, [good, bad, broken])
    assert summary["errors"] == 1 and summary["finished"] == 3
    assert summary["fractions"]["condition_1"] == 0.5 and summary["fractions"]["both"] == 0.5
    assert summary["worst"]["pm_deg"][0]["sample"] == 1 and summary["worst"]["hinf_tzw"][0]["sample"] == 1
    assert math.isclose(summary["nominal"]["pm_deg"], analyze(TABLE_IV[4]).pm_deg)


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
    with Client(processes=False, n_workers=1, threads_per_worker=1, dashboard_address=":0") as client:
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

    with Client(processes=False, n_workers=1, threads_per_worker=1, dashboard_address=":0") as client:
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
