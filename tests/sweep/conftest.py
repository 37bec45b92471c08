"""Fixtures of the sweep tests: Dask clusters, and a sweep interrupted then resumed.

Every cluster and subprocess started here is shut down in a ``finally``, and
everything that waits has a timeout.
"""

import json
import os
import signal
import subprocess
import sys
import time

import pytest
from sweep_helpers import COSIM_ARGS, WAIT, read_rows

from cosim.cli import main


@pytest.fixture(scope="module")
def local_client():
    """A LocalCluster of two worker processes on loopback, shared by the API-level tests."""
    from dask.distributed import Client, LocalCluster

    cluster = client = None
    try:
        cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=":0", silence_logs=40)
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
    args = [*COSIM_ARGS, "--batch-size", "1", "--workers", "2", "--out", str(out)]  # a cluster, not in-process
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
