"""Running a sweep on a local pool of worker processes (the standard library's, not Dask's).

A :class:`WorkerPool` is a :class:`concurrent.futures.ProcessPoolExecutor`, forked on Linux when
that is safe (no FMU loaded, no other thread), else ``forkserver`` or ``spawn``; each worker keeps
its FMU instances between batches, ignores SIGINT, dies with its parent and keeps its temporary
files in a folder of the pool's.  The details: ``docs/sweeps.md`` (where a sweep runs).
"""

import os
import signal
import sys
import tempfile
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

from cosim.base import scratch
from cosim.studies.sweep import evaluate
from cosim.studies.sweep.store import keep_results

__all__ = ["WorkerPool", "fork_is_safe"]

# Environment of workers that start fresh: one BLAS thread each, as Dask's workers get (a
# forked worker keeps the BLAS of this process, which uses one thread for matrices this small).
_WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _fmu_loaded():
    """Whether a shared library of an unzipped FMU (``.../binaries/<platform>/``) is mapped in this process."""
    try:
        with open("/proc/self/maps") as maps:
            return any("/binaries/" in line for line in maps)
    except OSError:
        return True  # cannot tell: do not fork


def fork_is_safe():
    """Whether worker processes may be forked from this one: Linux, one thread, no FMU loaded."""
    return sys.platform.startswith("linux") and threading.active_count() == 1 and not _fmu_loaded()


def _start_method():
    if fork_is_safe():
        return "fork"
    return "forkserver" if sys.platform.startswith("linux") else "spawn"


def _die_with_parent():
    """Linux: the kernel sends SIGTERM to this process when its parent exits (even killed)."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return


def _end_now(signum, frame):
    # Ended by the signal itself (the pool tells a worker it stopped from one that broke it).
    signal.signal(signum, signal.SIG_DFL)
    os.kill(os.getpid(), signum)


def _init_worker(scratch, parent):
    """A new worker: no SIGINT, its temporary files in ``scratch``, its own counters, FMUs freed at its end.

    SIGTERM (from the pool, or from the kernel when the parent dies) ends it at once: a handler of
    its own, which a car's run leaves alone (it would take SIGTERM's default, or Python's
    KeyboardInterrupt the parent may have set, as a request to stop that car, and the worker
    would go on to the next)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _end_now)
    _die_with_parent()
    if parent is not None and os.getppid() != parent:  # the parent died before the line above
        os._exit(1)
    tempfile.tempdir = scratch
    with evaluate._POOL_LOCK:
        evaluate._STATS.update(dict.fromkeys(evaluate._STATS, 0))
        evaluate._POOL.clear()  # instances of the parent (none, when forked safely) are not this worker's
    # A worker stopped in order frees its FMU instances on its way out (multiprocessing runs these
    # finalizers when the worker's loop returns; atexit handlers do not run in a forked process).
    from multiprocessing.util import Finalize

    Finalize(None, evaluate.close_pool, exitpriority=10)


def _run_batch(spec, indices, values, fmu_paths, reuse):
    """A worker's task: evaluate one batch; its rows and this worker's counters."""
    rows = evaluate.evaluate_samples(spec, indices, values, fmu_paths=fmu_paths, reuse=reuse)
    return rows, evaluate.worker_stats()


def _cars(indices):
    """``[3, 4, 5, 9]`` as ``"3-5, 9"``."""
    parts, indices = [], sorted(indices)
    start = prev = None
    for i in indices:
        if prev is not None and i == prev + 1:
            prev = i
            continue
        if start is not None:
            parts.append(str(start) if start == prev else f"{start}-{prev}")
        start = prev = i
    if start is not None:
        parts.append(str(start) if start == prev else f"{start}-{prev}")
    return ", ".join(parts)


def _how(exitcode):
    if exitcode is None:
        return "it died"
    if exitcode < 0:
        try:
            return f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exit status {exitcode}"


class WorkerPool:
    """``workers`` local worker processes that evaluate batches of cars.

    Parameters
    ----------
    workers : int
    method : {"fork", "forkserver", "spawn"}, optional
        How the processes start; default fork when :func:`fork_is_safe`.

    Attributes
    ----------
    method : str
    stats : dict
        ``{pid: worker_stats()}`` of each worker, as of its last batch.
    """

    def __init__(self, workers, method=None):
        import multiprocessing

        self.workers = workers
        self.method = method or _start_method()
        self.stats = {}
        self.busy = False  # batches left running by the last run (a limit, a timeout, an interruption)
        self._scratch = scratch.make_folder("eps_sweep_pool_")  # a killed sweep's folder is reclaimed by a later one
        context = multiprocessing.get_context(self.method)
        main = threading.current_thread() is threading.main_thread()
        # The processes start now, within this window: with SIGINT ignored (they inherit it), and
        # before the caller starts any thread (the progress bar's).
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
        saved = {name: os.environ.get(name) for name in _WORKER_ENV}
        try:
            if self.method != "fork":
                os.environ.update({k: v for k, v in _WORKER_ENV.items() if saved[k] is None})
            parent = None if self.method == "forkserver" else os.getpid()  # forkserver: its server is the parent
            self._executor = ProcessPoolExecutor(workers, mp_context=context, initializer=_init_worker,
                                                 initargs=(self._scratch, parent))
            # One submit starts every forked process; a fresh start method starts one per submit.
            self._hello = [self._executor.submit(os.getpid) for _ in range(workers)]
            # ProcessPoolExecutor keeps no public list of its processes: their exit codes say how
            # one died (read only for that message).
            self._processes = list(getattr(self._executor, "_processes", {}).values())
        except BaseException:
            scratch.release(self._scratch)
            raise
        finally:
            for name, value in saved.items():
                if value is None:
                    os.environ.pop(name, None)
            if main:
                signal.signal(signal.SIGINT, previous)

    def run(self, spec, todo, wanted, sampler, appender, bar, reuse, deadline, size, fmu_paths, failures):
        """Evaluate the cars ``todo`` (up to ``wanted`` of them) in batches of ``size``; returns (rows, status).

        Batches are submitted a few per worker ahead of the results; each
        result is appended to ``appender`` as it arrives.  A worker that dies
        stops the sweep: the cars of the batches in flight are named in
        ``failures`` (they are not in the file; a rerun computes them).
        """
        rows = []
        batches = iter(range(0, len(todo), size))
        in_flight = {}

        def submit():
            k = next(batches, None)
            if k is None:
                return False
            indices = list(todo[k:k + size])
            future = self._executor.submit(_run_batch, spec, indices, sampler(indices), fmu_paths, reuse)
            in_flight[future] = indices
            return True

        try:
            for _ in range(2 * self.workers):
                if not submit():
                    break
        except BrokenProcessPool:
            pass  # a worker died at its start: reported below, with the batches it took down
        lost = []
        self.busy = True  # until the loop below ends normally
        while in_flight:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                return rows, "timeout"
            done, _ = wait(list(in_flight), timeout=left, return_when=FIRST_COMPLETED)
            for future in done:
                indices = in_flight.pop(future)
                try:
                    found, stats = future.result()
                except BrokenProcessPool:
                    lost.extend(indices)
                    continue
                except Exception as error:  # the task itself raised (not a car: those carry their error)
                    failures.append(f"cars {_cars(indices)}: {type(error).__name__}: {error}")
                    continue
                self.stats[stats["pid"]] = stats
                keep_results(found, rows, wanted, appender, bar)
            if len(rows) >= wanted:
                break
            if lost:
                continue  # the pool is broken: collect the other batches it took down
            while len(rows) + size * len(in_flight) < wanted:
                try:
                    if not submit():
                        break
                except BrokenProcessPool:
                    break  # seen on the batches in flight
        if lost or self._executor_broken():
            unstarted = max(0, wanted - len(rows) - len(lost))
            failures.append(f"a worker process died ({self._death()}) while computing cars {_cars(lost) or '(none)'}: "
                            f"they are not in the file" + (f", and {unstarted} other cars were not started"
                                                           if unstarted else ""))
        self.busy = bool(in_flight)
        return rows, None

    def _executor_broken(self):
        return bool(getattr(self._executor, "_broken", False))

    def _death(self):
        """How the worker that broke the pool ended (the others get SIGTERM from the pool itself)."""
        for _ in range(50):  # the pool's own thread joins the processes; give it a moment
            if all(p.exitcode is not None for p in self._processes):
                break
            time.sleep(0.02)
        codes = [p.exitcode for p in self._processes if p.exitcode not in (0, None, -signal.SIGTERM)]
        return _how(codes[0] if codes else None)

    def close(self, abort=None):
        """Stop the workers and remove the temporary files.

        ``abort`` (default: when batches are still running): stop them now,
        their batches dropped, rather than let them finish.
        """
        abort = self.busy if abort is None else abort
        main = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None  # a second Ctrl-C waits
        try:
            if abort:
                self._executor.shutdown(wait=False, cancel_futures=True)
                for process in self._processes:
                    if process.exitcode is None:
                        process.terminate()
            self._executor.shutdown(wait=True, cancel_futures=True)
        finally:
            scratch.release(self._scratch)
            if main:
                signal.signal(signal.SIGINT, previous)

    @property
    def scratch(self):
        """The folder of the workers' temporary files (removed by :meth:`close`)."""
        return Path(self._scratch)
