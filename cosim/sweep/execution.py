"""Running a sweep on a Dask cluster.

Samples go to the cluster in batches: by default a
:class:`~dask.distributed.LocalCluster` of worker *processes* with one
thread each (pythonfmu FMUs hold the GIL), or an existing cluster given by
its scheduler address.  The FMUs' bytes are broadcast to the workers once
(:class:`~cosim.sweep.evaluate.FmuBundle`); the workers must run the same
eps-cosim code as the client (checked: :func:`~cosim.sweep.spec.code_fingerprint`).
"""

import json
import logging
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from .evaluate import FmuBundle, evaluate_samples
from .spec import SweepError, SweepSpec, code_fingerprint, generate_samples
from .store import _SAMPLES_FILE, _SPEC_FILE, _SUMMARY_FILE, _CsvAppender, _prepare_folder
from .summary import _jsonable, plot_sweep, summarize


def _run_batch(spec, indices, values, bundle, fingerprint, reuse):
    """The Dask task: check the code, find the FMUs, evaluate one batch."""
    mine = code_fingerprint()
    if mine != fingerprint:
        from .. import __version__

        raise RuntimeError(f"this worker runs different eps-cosim code ({__version__}, sources {mine}) "
                           f"than the client (sources {fingerprint}): install the same eps-cosim on the workers")
    paths = bundle.local_paths() if bundle is not None else None
    return evaluate_samples(spec, indices, values, fmu_paths=paths, reuse=reuse)


def auto_batch_size(spec, workers, todo):
    """Samples per Dask task: about 1 s of work, and at least four tasks per worker.

    An analysis takes about 15 ms; a co-simulation about 0.45 s per simulated
    second (2-core development machine).
    """
    per_sample = 0.015 + (0.45 * spec.effective_stop_time if spec.cosim else 0.0)
    by_time = max(1, int(1.0 / per_sample))
    by_balance = max(1, math.ceil(todo / (4 * max(1, workers))))
    return max(1, min(by_time, by_balance))


class _Progress:
    """One line on stderr, only on a terminal."""

    def __init__(self, total, done, enabled):
        self.total, self.done = total, done
        self.start_done = done
        self.enabled = enabled and sys.stderr.isatty()
        self.start = time.perf_counter()
        self.update(0)

    def update(self, n):
        self.done += n
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.start
        new = self.done - self.start_done
        rate = new / elapsed if elapsed > 0 and new else 0.0
        eta = f", {(self.total - self.done) / rate:.0f} s left" if rate and self.done < self.total else ""
        width = 30
        filled = int(width * self.done / max(1, self.total))
        sys.stderr.write(f"\rsweep [{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} samples, "
                         f"{elapsed:.0f} s{eta}   ")
        sys.stderr.flush()

    def close(self):
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()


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
        from ..extras import require

        pd = require("pandas", "results as tables")
        return pd.DataFrame(self.rows).set_index("sample")

    @property
    def files(self):
        return self.summary.get("files", {})


def _start_client(scheduler, workers):
    from dask.distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout="20s")
        except Exception as error:
            raise RuntimeError(f"cannot connect to the Dask scheduler at {scheduler}: {error}") from None
        return client, None
    # The worker processes inherit an ignored SIGINT, so that Ctrl-C in a terminal (sent to the
    # whole process group) interrupts only this client, which then shuts the cluster down.
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None, silence_logs=logging.ERROR)
    finally:
        if main:
            signal.signal(signal.SIGINT, previous)
    try:
        client = Client(cluster)
    except Exception:
        cluster.close()
        raise
    return client, cluster


def run_sweep(spec, out_dir, client=None, scheduler=None, workers=2, batch_size=None, fresh=False,
              limit=None, reuse=True, progress=True, plots=True, worst=3, timeout=None, native=False):
    """Run (or resume) a sweep on Dask, streaming the samples to ``out_dir/samples.csv``.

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
        Worker processes of the local cluster (neither ``client`` nor ``scheduler``).
    batch_size : int, optional
        Samples per task; default :func:`auto_batch_size`.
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
        Seconds to wait for the samples; then the sweep stops with status
        ``"timeout"`` (finished samples stay in the file).
    native : bool
        Co-simulate with the native FMUs (C, no Python inside) instead of the
        pythonfmu ones; the results are the same bit for bit.

    Returns
    -------
    SweepResult
    """
    start = time.perf_counter()
    if limit is not None and (isinstance(limit, bool) or limit < 1):
        raise SweepError(f"limit {limit!r} must be >= 1")
    if batch_size is not None and (isinstance(batch_size, bool) or batch_size < 1):
        raise SweepError(f"batch size {batch_size!r} must be >= 1")
    out = Path(out_dir)
    finished = _prepare_folder(spec, out, fresh)
    done = {row["sample"] for row in finished}
    todo = [i for i in range(spec.samples) if i not in done]
    wanted = len(todo) if limit is None else min(limit, len(todo))
    new_rows, failures, status = [], [], "complete"
    if todo:
        from dask.distributed import as_completed

        values = generate_samples(spec)
        bundle = None
        if spec.cosim:
            if native:
                from ..fmi.native import ensure_native_fmus as ensure_fmus
            else:
                from ..build import ensure_fmus

            bundle = FmuBundle.from_paths(ensure_fmus())
        own_client = cluster = bar = None
        futures = []
        appender = _CsvAppender(out / _SAMPLES_FILE, spec.columns)
        try:
            own_client, cluster = (client, None) if client is not None else _start_client(scheduler, workers)
            if client is None and scheduler is not None:
                try:
                    own_client.wait_for_workers(1, timeout=60)
                except TimeoutError:
                    raise RuntimeError(f"no worker joined the Dask cluster at {scheduler} within 60 s") from None
            nthreads = sum(own_client.nthreads().values()) or 1
            size = batch_size or auto_batch_size(spec, nthreads, len(todo))
            shipped = own_client.scatter(bundle, broadcast=True, hash=False) if bundle is not None else None
            fingerprint = code_fingerprint()
            for k in range(0, len(todo), size):
                indices = todo[k:k + size]
                futures.append(own_client.submit(_run_batch, spec, indices, values[indices], shipped, fingerprint,
                                                 reuse, pure=False))
            bar = _Progress(spec.samples, len(done), progress)
            try:
                for future in as_completed(futures, timeout=timeout):
                    try:
                        rows = future.result()
                    except Exception as error:
                        failures.append(f"{type(error).__name__}: {error}")
                        continue
                    finally:
                        future.release()
                    rows = rows[:wanted - len(new_rows)]
                    appender.write(rows)
                    new_rows.extend(rows)
                    bar.update(len(rows))
                    if len(new_rows) >= wanted:
                        break
            except TimeoutError:
                status = "timeout"
        except KeyboardInterrupt:
            status = "interrupted"
        finally:
            appender.close()
            if bar is not None:
                bar.close()
            for future in futures:
                if not future.done():
                    future.cancel()
            if client is None and own_client is not None:
                own_client.close()
            if cluster is not None:
                cluster.close()
        if status not in ("interrupted", "timeout"):
            if failures or any(row.get("error") is not None for row in new_rows):
                status = "failed"
            elif len(new_rows) < len(todo):
                status = "partial"
    rows = sorted(finished + new_rows, key=lambda row: row["sample"])
    summary = summarize(spec, rows, worst=worst)
    summary["status"] = status
    summary["computed_now"] = len(new_rows)
    summary["resumed"] = len(finished)
    summary["failures"] = failures
    files = {"spec": str(out / _SPEC_FILE), "samples": str(out / _SAMPLES_FILE), "summary": str(out / _SUMMARY_FILE)}
    if plots and rows and status not in ("interrupted", "timeout"):
        files.update({key: str(path) for key, path in plot_sweep(spec, rows, out, summary).items()})
    summary["files"] = files
    summary["wall_time_s"] = time.perf_counter() - start
    summary = _jsonable(summary)
    (out / _SUMMARY_FILE).write_text(json.dumps(summary, indent=2) + "\n")
    return SweepResult(spec=spec, out_dir=out, rows=rows, summary=summary, status=status,
                       computed=len(new_rows), resumed=len(finished), failures=failures,
                       wall_time_s=summary["wall_time_s"])
