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
from sweep_children import ON_DASK, SLOWER, SLOWER_RUN, group_is_gone, group_left, start_child, stop_group
from sweep_helpers import COSIM_ARGS, WAIT, read_rows

from cosim.cli.main import main
from cosim.studies.sweep.execution import close_dask, collection_paused


@pytest.fixture(scope="module")
def local_client():
    """A LocalCluster of two worker processes on loopback, shared by the API-level tests."""
    from dask.distributed import Client, LocalCluster

    cluster = client = None
    try:
        with collection_paused():
            cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                   dashboard_address=":0", silence_logs=40)
        with collection_paused():
            client = Client(cluster, timeout=WAIT)
        yield client
    finally:
        # each close bounded (a Client.close() once waited in distributed's LoopRunner.stop for
        # more than 13 minutes), the workers killed if it does not end in time
        assert close_dask(client, cluster, timeout=WAIT / 4), "the Dask client or cluster did not close in time"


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

        with collection_paused():  # see docs/faults.md: a collection as a client starts
            client = Client(address, timeout=WAIT)
        with client:
            client.wait_for_workers(2, timeout=WAIT)
        yield address
    finally:
        for process in reversed(processes):
            stop_group(process)
        for log in logs:
            log.close()


def _interrupt_then_resume(out, preamble, args, signum=signal.SIGINT):
    """Ctrl-C (or ``signum``) a ``sweep ... --cosim`` once two rows are in; what it left.

    SIGINT goes to the whole process group, as Ctrl-C in a terminal does; another signal to the
    command alone, as ``kill`` does."""
    process = start_child(preamble, ["sweep", *args, "--quiet"], out.parent / f"{out.name}_tmp")
    try:
        csv_path = out / "samples.csv"
        deadline = time.monotonic() + WAIT
        while not (csv_path.is_file() and csv_path.read_text().count("\n") >= 2):
            assert process.poll() is None, process.communicate()
            assert time.monotonic() < deadline, "no samples arrived"
            time.sleep(0.02)
        if signum == signal.SIGINT:
            os.killpg(process.pid, signal.SIGINT)  # Ctrl-C in a terminal reaches the whole process group
        else:
            process.send_signal(signum)
        try:
            _, err = process.communicate(timeout=WAIT)
        except subprocess.TimeoutExpired:
            process.kill()
            _, err = process.communicate()
            raise AssertionError(f"the command did not end within {WAIT} s of the signal; its stderr: {err[-6000:]}")
        left = [] if group_is_gone(process) else group_left(process)
    finally:
        stop_group(process)
    interrupted = {"status": process.returncode, "stderr": err, "rows": read_rows(out / "samples.csv"),
                   "summary": json.loads((out / "summary.json").read_text()), "group_gone": not left,
                   "group_left": left,
                   "tmp_left": sorted(p.name for p in (out.parent / f"{out.name}_tmp").iterdir())}
    return interrupted


@pytest.fixture(scope="module")
def interrupted_then_resumed(tmp_path_factory, fmu_paths):
    """``eps-cosim sweep ... --cosim`` on a local Dask cluster interrupted by Ctrl-C, then the same command again.

    Both runs start their own LocalCluster of two worker processes, as for a user of a large sweep.
    """
    from cosim.studies.sweep import execution

    out = tmp_path_factory.mktemp("sweep_local") / "out"
    args = [*COSIM_ARGS, "--batch-size", "1", "--workers", "2", "--out", str(out)]  # a cluster, not in-process
    interrupted = _interrupt_then_resume(out, ON_DASK, args)
    saved, execution.DASK_SECONDS = execution.DASK_SECONDS, 0.0
    try:
        status = main(["sweep", *args, "--json", "--timeout", str(WAIT)])
    finally:
        execution.DASK_SECONDS = saved
    return out, interrupted, status


@pytest.fixture(scope="module")
def interrupted_then_resumed_on_a_pool(tmp_path_factory, fmu_paths):
    """The same on the local pool of worker processes (forked in the child), resumed on a pool in this process."""
    out = tmp_path_factory.mktemp("sweep_pool") / "out"
    args = [*COSIM_ARGS, "--batch-size", "1", "--workers", "2", "--out", str(out)]
    interrupted = _interrupt_then_resume(out, SLOWER, args)
    status = main(["sweep", *args, "--json", "--timeout", str(WAIT)])
    return out, interrupted, status


@pytest.fixture(scope="module")
def terminated_on_a_pool(tmp_path_factory, fmu_paths):
    """A sweep on a pool of two workers sent SIGTERM (to the command alone), as ``kill`` does."""
    out = tmp_path_factory.mktemp("sweep_pool_term") / "out"
    args = [*COSIM_ARGS, "--batch-size", "1", "--workers", "2", "--out", str(out)]
    return _interrupt_then_resume(out, SLOWER, args, signum=signal.SIGTERM)


@pytest.fixture(scope="module", params=[signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def interrupted_in_process(request, tmp_path_factory, fmu_paths):
    """A ``--workers 1`` sweep (its cars co-simulated in the command's own process) interrupted."""
    out = tmp_path_factory.mktemp("sweep_here") / "out"
    args = [*COSIM_ARGS, "--workers", "1", "--out", str(out)]
    return _interrupt_then_resume(out, SLOWER_RUN, args, signum=request.param)
