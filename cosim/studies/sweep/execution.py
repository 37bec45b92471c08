"""Running a sweep: in this process, on a local pool of worker processes, or on a Dask cluster.

:func:`run_sweep` picks where the cars are computed (:func:`where`): in this
process when the cars take little time one after the other
(:data:`IN_PROCESS_SECONDS`) or with one worker; on a local
:class:`~cosim.studies.sweep.pool.WorkerPool` of worker processes (the standard
library's) otherwise; on a Dask :class:`~dask.distributed.LocalCluster` of
worker processes (one thread each: pythonfmu FMUs hold the GIL) for a local
sweep longer than :data:`DASK_SECONDS` when Dask is installed; and on an
existing Dask cluster given by its scheduler address or a client.  Dask is
imported only for the last two.  On Dask, the FMUs' bytes are broadcast to
the workers once (:class:`~cosim.studies.sweep.evaluate.FmuBundle`); the workers
must run the same eps-cosim code as the client (checked:
:func:`~cosim.studies.sweep.spec.code_fingerprint`).
"""

import gc
import json
import logging
import math
import os
import signal
import threading
import time
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from cosim.master.fixed_step import FORMATS
from cosim.studies.sweep.evaluate import FmuBundle, evaluate_samples, warm_up
from cosim.studies.sweep.spec import Sampler, SweepError, SweepSpec, code_fingerprint
from cosim.studies.sweep.store import (
    _SAMPLES_FILE,
    _SPEC_FILE,
    _SUMMARY_FILE,
    _CsvAppender,
    _prepare_folder,
    check_format,
    keep_results,
    write_table,
)
from cosim.studies.sweep.summary import _jsonable, plot_sweep, remove_parts, summarize, sweep_plots


def _run_batch(spec, indices, values, bundle, fingerprint, reuse):
    """The Dask task: check the code, find the FMUs, evaluate one batch."""
    mine = code_fingerprint()
    if mine != fingerprint:
        from cosim import __version__

        raise RuntimeError(f"this worker runs different eps-cosim code ({__version__}, sources {mine}) "
                           f"than the client (sources {fingerprint}): install the same eps-cosim on the workers")
    paths = bundle.local_paths() if bundle is not None else None
    return evaluate_samples(spec, indices, values, fmu_paths=paths, reuse=reuse)


# Seconds one car costs in a warm process, on the 2-core development machine (idle): the
# linear analysis, and one simulated second of the parking co-simulation with the pythonfmu
# FMUs or with the native ones.  Measured by timing evaluate_samples over 39 analysis cars and
# 5 co-simulated cars of 1 s (after a first car that loads the FMUs): 2.0 ms, 60 ms and 18 ms
# per car, rounded up here; a loaded machine takes longer.
ANALYSIS_SECONDS = 0.003
COSIM_SECONDS_PER_SECOND = 0.07
NATIVE_COSIM_SECONDS_PER_SECOND = 0.02


def _seconds_per_car(spec, native=False):
    if not spec.cosim:
        return ANALYSIS_SECONDS
    rate = NATIVE_COSIM_SECONDS_PER_SECOND if native else COSIM_SECONDS_PER_SECOND
    return ANALYSIS_SECONDS + rate * spec.effective_stop_time


def auto_batch_size(spec, workers, todo, native=False):
    """Cars per task: about 1 s of work, and at least four tasks per worker."""
    by_time = max(1, int(1.0 / _seconds_per_car(spec, native)))
    by_balance = max(1, math.ceil(todo / (4 * max(1, workers))))
    return max(1, min(by_time, by_balance))


#: A local sweep without ``workers`` runs in this process when its cars take at most this long
#: one after the other: what a second worker saves (half of it) is then within what starting the
#: workers and loading their FMUs cost (a tenth of a second or more), and nothing on a machine
#: whose other core is busy.
IN_PROCESS_SECONDS = 1.0

#: A local sweep on several workers whose cars take longer than this one after the other goes to
#: a Dask LocalCluster (when Dask is installed; else the local pool): there its start and stop
#: (1.5-2.5 s) are small beside the sweep, and it gives a dashboard and replaces a lost worker.
DASK_SECONDS = 600.0

#: Seconds allowed for connecting to a scheduler (``--scheduler``), unless ``timeout`` is shorter.
CONNECT_TIMEOUT = 20.0

#: Seconds a Dask client, and then its local cluster, may take to close: past it the close is
#: abandoned and the cluster's worker processes are killed (a close could wait for ever).
CLOSE_TIMEOUT = 30.0


def close_dask(client=None, cluster=None, timeout=CLOSE_TIMEOUT):
    """Close ``client``, then ``cluster`` (a LocalCluster), each within ``timeout`` seconds.

    Each close runs in a daemon thread that is abandoned if it is not done in time (distributed's
    own ``timeout`` does not bound every wait of a close); the cluster's worker processes are then
    killed, so that none is left.  Returns whether everything closed in time.
    """
    # a LocalCluster's workers are Nannies, whose public ``pid`` is their worker process's (None when
    # it is not running)
    pids = [pid for nanny in (getattr(cluster, "workers", None) or {}).values()
            if (pid := getattr(nanny, "pid", None))]
    closed = True
    for each in (client, cluster):
        if each is None:
            continue
        done = threading.Event()

        def close(each=each, done=done):
            try:
                with collection_paused():  # the close takes LoopRunner's lock too
                    each.close(timeout=timeout)
            except Exception:  # a timeout, or a loop already gone: the processes are ended below
                return
            done.set()

        thread = threading.Thread(target=close, name="eps-cosim-dask-close", daemon=True)
        thread.start()
        thread.join(timeout + 2.0)
        closed = closed and done.is_set()
    if not closed:
        for pid in pids:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:  # already ended
                pass
    return closed


def _progress(spec, done, enabled):
    from cosim.base.progress import bar

    return bar(spec.samples, "sweep", unit="car", initial=done, quiet=not enabled)


def estimated_seconds(spec, samples, native=False):
    """Seconds ``samples`` cars take one after the other in a warm process (2-core development machine)."""
    return samples * _seconds_per_car(spec, native)


def dask_installed():
    """Whether dask and distributed can be imported (found, not imported)."""
    from cosim.base.extras import installed

    return installed("dask", "distributed")


def _require_dask(purpose):
    from cosim.base.extras import INSTALL, MissingExtra

    if not dask_installed():
        raise MissingExtra(f"{purpose} need dask and distributed, which are not installed: {INSTALL['dask']}")


def where(spec, cars, client=None, scheduler=None, workers=2, in_process=None, native=False):
    """Where :func:`run_sweep` computes ``cars`` cars: ``"here"``, ``"pool"`` or ``"dask"``.

    ``"here"``: ``in_process``, or by default with neither ``client`` nor
    ``scheduler`` when ``workers`` is 1 or the cars take at most
    :data:`IN_PROCESS_SECONDS` one after the other.  ``"dask"``: a
    ``client`` or ``scheduler``, or a local sweep longer than
    :data:`DASK_SECONDS` when Dask is installed.  ``"pool"``: the other local
    sweeps (:class:`~cosim.studies.sweep.pool.WorkerPool` of ``workers`` processes).
    """
    remote = client is not None or scheduler is not None
    seconds = estimated_seconds(spec, cars, native)
    if in_process is None:
        in_process = not remote and (workers == 1 or seconds <= IN_PROCESS_SECONDS)
    if in_process:
        return "here"
    if remote or (seconds > DASK_SECONDS and dask_installed()):
        return "dask"
    return "pool"


@dataclass
class SweepResult:
    """What :func:`run_sweep` did.

    Attributes
    ----------
    spec : SweepSpec
    out_dir : pathlib.Path
    rows : list of dict
        Every finished sample of the sweep (earlier runs included), by sample number.
    summary : dict
        :func:`summarize` of ``rows`` with the status and the file names, as
        written to ``summary.json`` (non-finite numbers as ``None``).
    status : {"complete", "partial", "interrupted", "timeout", "failed"}
        ``partial``: stopped at ``limit``; ``timeout``: stopped at
        ``timeout``; ``failed``: some batches raised (their samples are not
        in the file), or some cars failed to evaluate (their rows carry the
        ``error``); a rerun computes both again.
    computed, resumed : int
        Samples computed now, and found finished from an earlier run.
    failures : list of str
        Messages of failed batches.
    wall_time_s : float
    """

    spec: SweepSpec
    out_dir: Path
    rows: list
    summary: dict
    status: str
    computed: int
    resumed: int
    failures: list = field(default_factory=list)
    wall_time_s: float = 0.0

    def to_pandas(self):
        """The finished cars as a :class:`pandas.DataFrame` indexed by ``sample`` (needs pandas).

        The columns of ``samples.csv``: each spread parameter's value and the
        analysis (and co-simulation) results of that car.
        """
        from cosim.base.extras import require

        pd = require("pandas", "results as tables")
        return pd.DataFrame(self.rows).set_index("sample")

    @property
    def files(self):
        return self.summary.get("files", {})


@contextmanager
def collection_paused():
    """No garbage collection while a Dask client or cluster starts (``docs/faults.md``).

    distributed holds ``LoopRunner``'s lock, which is not reentrant, while a client starts its
    loop; a collection there can run an unclosed client's ``__del__``, whose ``close`` takes the
    same lock, and the thread deadlocks, and with it every later client of the process.
    """
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def _connect(scheduler, timeout, reason=None):
    """A client of the scheduler at ``scheduler``, or SweepError within ``timeout`` seconds.

    Dask's own ``timeout`` does not cover a peer that accepts the connection
    but never answers the handshake, so the connection is made in a thread
    that is abandoned (it is a daemon) if it has not succeeded in time.
    """
    from dask.distributed import Client

    found = {}
    lock = threading.Lock()

    def connect():
        try:
            with collection_paused():
                client = Client(scheduler, timeout=f"{timeout}s")
        except BaseException as error:  # reported by the caller
            found["error"] = error
            return
        with lock:
            late = found.setdefault("abandoned", False)
            found["client"] = client
        if late:  # the caller gave up on it: closed here, not left to the garbage collector
            client.close(timeout=CONNECT_TIMEOUT)

    thread = threading.Thread(target=connect, name="eps-cosim-connect", daemon=True)
    thread.start()
    thread.join(timeout)
    with lock:
        if "client" in found:
            return found["client"]
        found["abandoned"] = True
    if "error" in found:
        error = found["error"]
        raise SweepError(f"--scheduler {scheduler}: cannot connect to the Dask scheduler at {scheduler}: "
                         f"{error}") from None
    raise SweepError(f"--scheduler {scheduler}: cannot connect to the Dask scheduler at {scheduler}: "
                     f"{reason or f'no answer within {timeout:g} s'}")


def _start_client(scheduler, workers, timeout=None, total=None):
    """A client and, for a local cluster it owns, the function that closes that cluster (else None);
    ``timeout``: seconds left of ``total``."""
    import dask
    from dask.distributed import Client, LocalCluster

    from cosim.base.scratch import make_folder, release

    if scheduler is not None:
        if timeout is not None and timeout < CONNECT_TIMEOUT:
            return _connect(scheduler, timeout, f"no answer before the --timeout of {total:g} s"), None
        return _connect(scheduler, CONNECT_TIMEOUT), None
    # The cluster's scratch space (Dask leaves its lock files there) in a folder of its own,
    # removed with the cluster (or, the process killed, by a later one: cosim.base.scratch), not
    # dask-scratch-space in the temporary folder.
    scratch = make_folder("eps-cosim-dask-")

    def close(cluster=None):
        try:
            if cluster is not None:
                close_dask(cluster=cluster)
        finally:
            release(scratch)

    # The worker processes inherit an ignored SIGINT, so that Ctrl-C in a terminal (sent to the
    # whole process group) interrupts only this client, which then shuts the cluster down.
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
        # The dashboard on a free port (":0"), not 8787 with a warning when that one is taken.
        # Workers' log lines stay quiet (a heartbeat that races the shutdown after Ctrl-C logs a
        # traceback at ERROR); a task's error comes back as its exception, a lost worker as KilledWorker.
        with dask.config.set({"temporary-directory": scratch}), collection_paused():
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                   dashboard_address=":0", silence_logs=logging.CRITICAL)
    except BaseException:
        close()
        raise
    finally:
        if main:
            signal.signal(signal.SIGINT, previous)
    try:
        with collection_paused():
            client = Client(cluster)
    except BaseException:
        close(cluster)
        raise
    return client, lambda: close(cluster)


def _ensure_fmus(native):
    """The FMUs of this checkout's sources: the native ones (``native`` true; 3: the FMI 3.0 ones),
    or the pythonfmu ones.

    The C libraries a co-simulation compiles on first use (the master's C helper, the native
    loop) are made here too, in the sweep's own process: a worker ended while it compiled one
    (a Ctrl-C) left the compiler running, its files in the cache, and its process unreaped.
    """
    from cosim.hosting import fmi_stage

    fmi_stage.load()
    if native:
        from cosim.building.native import ensure_native_fmus
        from cosim.hosting.native_loop import load_library

        load_library()
        return ensure_native_fmus(3 if native == 3 else 2)
    from cosim.building.pythonfmu import ensure_fmus

    return ensure_fmus()


def _run_here(spec, todo, wanted, sampler, appender, bar, reuse, deadline, native=False):
    """Evaluate the cars one after the other in this process; returns (rows, status)."""
    from cosim.studies.sweep.evaluate import close_pool

    paths = _ensure_fmus(native) if spec.cosim else None
    rows = []
    try:
        for i in todo[:wanted]:
            if deadline is not None and time.monotonic() >= deadline:
                return rows, "timeout"
            keep_results(evaluate_samples(spec, [i], sampler([i]), fmu_paths=paths, reuse=reuse), rows, wanted,
                         appender, bar)
    finally:
        close_pool()
    return rows, None


def _run_on_dask(spec, todo, wanted, sampler, appender, bar, reuse, deadline, client, scheduler, workers,
                 batch_size, failures, timeout, native=False):
    """Evaluate the cars on a cluster, a few batches ahead of the results; returns (rows, status)."""
    from dask.distributed import as_completed

    bundle = FmuBundle.from_paths(_ensure_fmus(native)) if spec.cosim else None
    own_client = close_cluster = None
    futures, rows, cars = [], [], {}
    remaining = None if deadline is None else max(0.001, deadline - time.monotonic())
    try:
        own_client, close_cluster = ((client, None) if client is not None
                                     else _start_client(scheduler, workers, remaining, timeout))
        if client is None and scheduler is not None:
            wait = 60.0 if deadline is None else max(0.001, min(60.0, deadline - time.monotonic()))
            try:
                own_client.wait_for_workers(1, timeout=wait)
            except TimeoutError:
                raise RuntimeError(f"no worker joined the Dask cluster at {scheduler} within {wait:g} s") from None
        nthreads = sum(own_client.nthreads().values()) or 1
        size = batch_size or auto_batch_size(spec, nthreads, wanted, native)
        shipped = own_client.scatter(bundle, broadcast=True, hash=False) if bundle is not None else None
        fingerprint = code_fingerprint()
        # Batches are submitted a few per worker ahead of the results, so that the work, the
        # memory and the task graph follow the cars computed (--limit), not the cars of the sweep.
        ahead = 2 * nthreads
        batches = iter(range(0, len(todo), size))

        def submit():
            k = next(batches, None)
            if k is None:
                return None
            indices = list(todo[k:k + size])
            future = own_client.submit(_run_batch, spec, indices, sampler(indices), shipped, fingerprint,
                                       reuse, pure=False)
            futures.append(future)
            cars[future.key] = indices
            return future

        pending = as_completed([f for f in (submit() for _ in range(ahead)) if f is not None])
        try:
            while True:
                left = None if deadline is None else max(0.0, deadline - time.monotonic())
                try:
                    future = _next(pending, left)
                except StopIteration:
                    break
                try:
                    found = future.result()
                except Exception as error:
                    from cosim.studies.sweep.pool import _cars

                    failures.append(f"cars {_cars(cars.pop(future.key, []))}: {type(error).__name__}: {error}")
                    found = None
                finally:
                    future.release()
                if found is not None:
                    keep_results(found, rows, wanted, appender, bar)
                    if len(rows) >= wanted:
                        break
                if len(rows) + size * pending.count() < wanted:
                    nxt = submit()
                    if nxt is not None:
                        pending.add(nxt)
        except TimeoutError:
            return rows, "timeout"
    finally:
        for future in futures:
            if not future.done():
                future.cancel()
        if client is None and own_client is not None:
            close_dask(own_client)
        if close_cluster is not None:
            close_cluster()
    return rows, None


def _next(pending, timeout):
    """The next finished future of ``pending`` (an ``as_completed``), TimeoutError after ``timeout`` s."""
    if pending.is_empty():
        raise StopIteration
    if timeout is None:
        return next(pending)
    deadline = time.monotonic() + timeout
    while True:
        if pending.has_ready():
            return next(pending)
        if time.monotonic() >= deadline:
            raise TimeoutError
        time.sleep(min(0.05, max(0.0, deadline - time.monotonic())))


def _checked_settings(spec, client, scheduler, limit, batch_size, native, fmi_version):
    """:func:`run_sweep`'s settings checked before any work; returns ``native`` (3 for FMI 3.0's)."""
    if scheduler is not None and client is None:
        _require_dask("sweeps on a Dask cluster (--scheduler)")
    if limit is not None and (isinstance(limit, bool) or limit < 1):
        raise SweepError(f"limit {limit!r} must be >= 1")
    if batch_size is not None and (isinstance(batch_size, bool) or batch_size < 1):
        raise SweepError(f"batch size {batch_size!r} must be >= 1")
    if fmi_version not in (2, 3):
        raise SweepError(f"FMI version {fmi_version!r}: it is 2 or 3")
    if fmi_version == 3:
        if not (native and spec.cosim):
            raise SweepError("FMI 3.0 is for the native FMUs of the co-simulations (native and cosim): the "
                             "pythonfmu FMUs are FMI 2.0 only")
        native = 3  # what _ensure_fmus builds
    return native


def _compute(spec, todo, wanted, done, appender_path, client, scheduler, workers, batch_size, reuse, progress,
             deadline, timeout, in_process, native):
    """Compute the cars ``todo`` where :func:`where` says, appending each to ``appender_path`` as it
    comes; returns ``(new rows, failures, status)``."""
    new_rows, failures, status = [], [], "complete"
    if todo:
        place = where(spec, wanted, client, scheduler, workers, in_process, native)
        sampler = Sampler(spec)
        stopped = None
        appender = None
        with ExitStack() as stack:  # closed in reverse: the bar's line ended, the file, then the pool
            try:
                if place == "pool":
                    paths = _ensure_fmus(native) if spec.cosim else None
                    warm_up(spec)
                    from cosim.studies.sweep.pool import WorkerPool  # (multiprocessing: imported only for a pool)

                    pool = WorkerPool(workers)  # before the file and the bar: the workers fork from one thread
                    stack.callback(pool.close)
                appender = _CsvAppender(appender_path, spec.columns)
                stack.callback(appender.close)
                bar = _progress(spec, len(done), progress)
                stack.callback(bar.close)
                if place == "here":
                    new_rows, stopped = _run_here(spec, todo, wanted, sampler, appender, bar, reuse, deadline,
                                                  native)
                elif place == "pool":
                    size = batch_size or auto_batch_size(spec, workers, wanted, native)
                    new_rows, stopped = pool.run(spec, todo, wanted, sampler, appender, bar, reuse, deadline,
                                                 size, paths, failures)
                else:
                    new_rows, stopped = _run_on_dask(spec, todo, wanted, sampler, appender, bar, reuse, deadline,
                                                     client, scheduler, workers, batch_size, failures, timeout,
                                                     native)
            except KeyboardInterrupt:
                stopped = "interrupted"
                new_rows = appender.rows if appender is not None else []
        if stopped is not None:
            status = stopped
        else:
            if failures or any(row.get("error") is not None for row in new_rows):
                status = "failed"
            elif len(new_rows) < len(todo):
                status = "partial"
    return new_rows, failures, status


def _write_summary(spec, out, rows, new_rows, finished, failures, status, worst, output_format, plots, start):
    """Summarise the sweep's rows, write the table in ``output_format``, the plots and ``summary.json``;
    returns the summary."""
    summary = summarize(spec, rows, worst=worst)
    summary["status"] = status
    summary["computed_now"] = len(new_rows)
    summary["resumed"] = len(finished)
    summary["failures"] = failures
    files = {"spec": str(out / _SPEC_FILE), "samples": str(out / _SAMPLES_FILE), "summary": str(out / _SUMMARY_FILE)}
    if output_format != "csv":
        table = out / ("samples" + FORMATS[output_format])
        files[f"samples_{output_format}"] = str(write_table(table, rows, spec.columns, output_format))
    if plots and rows and status not in ("interrupted", "timeout"):
        files.update({key: str(path) for key, path in plot_sweep(spec, rows, out, summary).items()})
    summary["files"] = files
    summary["wall_time_s"] = time.perf_counter() - start
    summary = _jsonable(summary)
    (out / _SUMMARY_FILE).write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def run_sweep(spec, out_dir, client=None, scheduler=None, workers=2, batch_size=None, fresh=False,
              limit=None, reuse=True, progress=True, plots=True, worst=3, timeout=None, in_process=None,
              output_format="csv", native=False, fmi_version=2):
    """Run (or resume) a sweep, streaming the samples to ``out_dir/samples.csv``.

    The cars are computed where :func:`where` says: in this process, on a
    local pool of worker processes, or on Dask.

    Parameters
    ----------
    spec : SweepSpec
    out_dir : path-like
        Created if missing.  If it holds a sweep with the same
        :meth:`SweepSpec.identity`, its finished samples are kept and only the
        others computed (resume); a different sweep there is an error unless
        ``fresh``.
    client : dask.distributed.Client, optional
        Use this client (left open).
    scheduler : str, optional
        Address of an existing scheduler, e.g. ``"tcp://10.0.0.5:8786"``; its
        workers need eps-cosim installed (the same sources) and numpy.
    workers : int
        Worker processes of the local pool or cluster (neither ``client`` nor ``scheduler``).
    batch_size : int, optional
        Samples per task (on a pool or a cluster); default :func:`auto_batch_size`.
    fresh : bool
        Discard the sweep in ``out_dir`` first.
    limit : int, optional
        Stop after this many newly finished samples (a rerun continues).
    reuse : bool
        Reuse FMU instances on the workers (``fmi2Reset``) rather than fresh ones per sample.
    progress : bool
        Progress bar on stderr (shown only on a terminal).
    plots : bool
        Write the PNG plots.
    worst : int
        Worst cases listed per criterion in the summary.
    timeout : float, optional
        Seconds to wait for the samples (connecting to ``scheduler``
        included); then the sweep stops with status ``"timeout"`` (finished
        samples stay in the file).  In this process it is checked between
        cars; a pool's or a local cluster's workers are stopped at once.
    output_format : {"csv", "mat", "parquet"}
        Also write the rows as ``samples.mat`` or ``samples.parquet``
        (:func:`~cosim.studies.sweep.store.write_table`); ``samples.csv`` is always
        written, since a resume reads it.
    in_process : bool, optional
        Evaluate the cars in this process, one after the other (True), or
        in other processes (False).  Default: when neither ``client`` nor
        ``scheduler`` is given and ``workers`` is 1 or the cars take at most
        :data:`IN_PROCESS_SECONDS` (other processes would cost more than
        they save).
    native : bool
        Co-simulate with the native FMUs (C, no Python inside) instead of the
        pythonfmu ones; the results are the same bit for bit.
    fmi_version : {2, 3}
        With ``native``, the FMI version of the native FMUs (3: FMI 3.0, the same results).

    Returns
    -------
    SweepResult
    """
    start = time.perf_counter()
    deadline = None if timeout is None else time.monotonic() + timeout
    native = _checked_settings(spec, client, scheduler, limit, batch_size, native, fmi_version)
    check_format(output_format)
    out = Path(out_dir)
    made = not out.exists()
    lock = _take_folder(out)  # one sweep or run at a time in a folder: two sweeps wrote every car twice
    new_sweep = fresh or not (out / _SPEC_FILE).exists()
    try:
        finished = _prepare_folder(spec, out, fresh)
        done = {row["sample"] for row in finished}
        # A range while nothing is done: a sweep of 10**7 samples with --limit 5 holds no list of them.
        todo = [i for i in range(spec.samples) if i not in done] if done else range(spec.samples)
        wanted = len(todo) if limit is None else min(limit, len(todo))
        new_rows, failures, status = _compute(spec, todo, wanted, done, appender_path=out / _SAMPLES_FILE,
                                              client=client, scheduler=scheduler, workers=workers,
                                              batch_size=batch_size, reuse=reuse, progress=progress,
                                              deadline=deadline, timeout=timeout, in_process=in_process,
                                              native=native)
        rows = sorted(finished + new_rows, key=lambda row: row["sample"])
        summary = _write_summary(spec, out, rows, new_rows, finished, failures, status, worst, output_format,
                                 plots, start)
        return SweepResult(spec=spec, out_dir=out, rows=rows, summary=summary, status=status,
                           computed=len(new_rows), resumed=len(finished), failures=failures,
                           wall_time_s=summary["wall_time_s"])
    except Exception:
        if new_sweep:  # e.g. a scheduler that cannot be reached: a new sweep that computed no car leaves nothing
            _forget_empty_sweep(out, made)
        raise
    finally:
        if lock is not None:
            os.close(lock)


def _forget_empty_sweep(out, made):
    """Remove the files a new sweep began in ``out`` when it holds no car, and ``out`` if it made it."""
    samples = out / _SAMPLES_FILE
    try:
        with open(samples, "rb") as file:
            if sum(1 for _ in file) > 1:  # a car is in: kept, to be resumed
                return
    except OSError:
        pass
    for name in (_SAMPLES_FILE, _SPEC_FILE):
        try:
            (out / name).unlink()
        except OSError:
            pass
    if made:
        try:
            out.rmdir()
        except OSError:  # something else is in it
            pass


def _take_folder(out):
    """The lock of the sweep's folder ``out`` (made if need be), held until the sweep ends; SweepError if
    another sweep or a run holds it."""
    from cosim.base.errors import ConfigurationError
    from cosim.scenarios.runner import lock_folder

    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise SweepError(f"cannot use the output folder {out}: {error.strerror or error}") from None
    try:
        return lock_folder(out)
    except ConfigurationError as error:
        raise SweepError(str(error)) from None


def add_plots(result, figures=None):
    """Draw the plots of a finished :func:`run_sweep` made with ``plots=False``; record them in its summary.

    For a caller that shows the summary first (the command does): the plots
    take longer than the summary.  ``figures``: a
    :class:`cosim.scenarios.figure_worker.FigureWorker` to draw them, side by side
    (started with the sweep, it has imported matplotlib meanwhile), else they
    are drawn here, one after the other.
    Returns ``{name: path}`` (empty when the sweep was interrupted, timed out
    or has no rows).
    """
    if not result.rows or result.status in ("interrupted", "timeout"):
        return {}
    arguments = (result.spec, result.rows, result.out_dir, result.summary)
    names = sweep_plots(result.spec)
    try:
        if figures is not None:
            drawn = dict(zip(names, figures.draw_each("cosim.studies.sweep.summary", "plot_sweep_one", arguments, names)))
        else:
            drawn = plot_sweep(*arguments)
    except BaseException:
        # Interrupted (Ctrl-C) or failed: the processes drawing are ended first, then the parts
        # of PNGs they were writing removed; the plots already whole stay.
        if figures is not None:
            figures.discard()
        remove_parts(result.spec, result.out_dir)
        raise
    files = {key: str(path) for key, path in drawn.items()}
    result.summary["files"].update(files)
    (result.out_dir / _SUMMARY_FILE).write_text(json.dumps(result.summary, indent=2) + "\n")
    return files
