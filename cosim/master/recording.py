"""Recording a run: the rows at the output interval, streamed to a CSV, MAT or Parquet file,
kept in memory and folded into a preview; and the full-rate traces of watched signals.

The master (:mod:`cosim.master.fixed_step`) appends each row to :attr:`Recorder.rows` and each traced
sample to :attr:`Tracer.buffer` (flat ``array('d')`` buffers) and flushes them between
blocks of steps; everything else about files and tables is here (see docs/running.md).
"""

from array import array
from pathlib import Path

import numpy as np

from cosim.base.errors import ConfigurationError

__all__ = ["FORMATS", "KEEP_VALUES", "PREVIEW_BUCKETS", "RecordingError", "Recorder", "Tracer", "last_time",
           "read_result", "units_of", "units_path", "result_format", "check_format"]

#: Result file formats, by file suffix.
FORMATS = {"csv": ".csv", "mat": ".mat", "parquet": ".parquet"}

#: Recorded values (rows x columns) and traced samples kept in memory by default
#: when they are also streamed to a file or consumed: 32 MB of doubles each.
KEEP_VALUES = 4_000_000

#: Buckets of the run's preview (the min/max envelope a plot draws) at most; a run of more rows than
#: this has at least half as many, more than a figure's pixel columns, whatever its planned length.
PREVIEW_BUCKETS = 2000


class RecordingError(OSError):
    """The result file could not be written (e.g. a full disk); the rows written before are complete."""


def read_result(path):
    """A result file (CSV, MAT or Parquet, by its suffix) as a numpy structured array."""
    path = Path(path)
    if path.suffix == ".mat":
        from scipy.io import loadmat

        found = loadmat(str(path), squeeze_me=True, chars_as_strings=True)
        names = ["time"] + [str(name) for name in np.atleast_1d(found["signal_names"])]
        columns = [np.atleast_1d(found[_mat_name(name)]).astype(float) for name in names]
    elif path.suffix == ".parquet":
        import pyarrow.parquet

        table = pyarrow.parquet.read_table(str(path))
        names = table.column_names
        columns = [table.column(name).to_numpy() for name in names]
    else:
        with open(path) as handle:
            names = [name.strip().strip('"') for name in handle.readline().rstrip("\n").split(",")]
            block = np.loadtxt(handle, delimiter=",", ndmin=2).reshape(-1, len(names))
        columns = [block[:, j] for j in range(len(names))]
    data = np.empty(len(columns[0]) if columns else 0, dtype=[(name, "f8") for name in names])
    for name, column in zip(names, columns):
        data[name] = column
    return data


def units_of(names):
    """The unit of each signal ``instance.variable`` (``time``: s) from the component declarations
    (:data:`cosim.models.SPECS`, by instance name); "" for a signal none declares."""
    from cosim.models import SPECS

    declared = {f"{instance}.{var.name}": var.unit for instance, spec in SPECS.items() for var in spec.variables}
    return ["s" if name == "time" else declared.get(name, "") for name in names]


def separate_names(names):
    """For each signal of a combined component (``system.tau_s``: EpsSystem, ``vehicle.tau_l``), the
    signal it stands for in the separate plant/controller/tire layout (``plant.tau_s``), else ""."""
    from cosim.models import SPECS

    outputs = {instance: {var.name for var in SPECS[instance].variables if var.causality == "output"}
               for instance in ("plant", "controller", "tire")}
    found = []
    for name in names:
        instance, _, variable = name.partition(".")
        found.append(next((f"{other}.{variable}" for other in outputs if variable in outputs[other]), "")
                     if instance in ("system", "vehicle") else "")
    return found


def units_path(path):
    """The companion of a CSV result file that gives each column's unit: ``result.units.csv``."""
    path = Path(path)
    return path.with_name(f"{path.stem}.units.csv")


def last_time(path):
    """The last time in a result file, or None when it holds no row or cannot be read (cut short)."""
    path = Path(path)
    try:
        if path.suffix == ".csv":  # its last line (the writer cuts a failed write after a whole row)
            with open(path, "rb") as handle:
                handle.seek(max(0, handle.seek(0, 2) - 65536))
                lines = handle.read().splitlines()
            return float(lines[-1].split(b",")[0])  # the header alone: no float, None
        times = read_result(path)["time"]
        return float(times[-1]) if len(times) else None
    except Exception:  # a file cut short: scipy, pyarrow and float() each fail their own way
        return None


def _mat_name(name):
    """The MAT-file variable of a signal: ``plant.tau_s`` -> ``plant_tau_s`` (MATLAB names have no dots)."""
    return name.replace(".", "_")


class _CsvWriter:
    """Streams rows to an fmpy-compatible CSV, a chunk of rows formatted at a time.

    The text is that of ``np.savetxt(fmt="%.17g", delimiter=",")`` (Python's
    ``%`` formatting of each double, 17 significant digits: every value reads
    back exactly).  Where the master's C helper formats rows
    (:func:`cosim.hosting.fmi_stage.row_formatter`, the same text, checked) a
    thread of this writer formats and writes each chunk while the run goes
    on, at most two chunks behind; otherwise the chunk is formatted here, in
    Python.  A failed write (e.g. a full disk) cuts the file after the last
    complete row and raises :class:`RecordingError`, from the thread at the
    next chunk handed over or at :meth:`close`.
    """

    pending = 2  # chunks handed to the thread and not yet written: memory stays bounded

    def __init__(self, path, names):
        self.path = Path(path)
        self.file = open(self.path, "wb", buffering=0)
        self.size = 0
        self.width = len(names)
        self._write((",".join(f'"{name}"' for name in names) + "\n").encode())
        from cosim.hosting.fmi_stage import row_formatter

        self._format = row_formatter()
        self._thread = self._failure = None
        self._held = []  # chunks not handed over (an interrupted wait for room), written at close
        if self._format is not None:
            import threading

            self._queue = _hand_over_queue(self.pending)
            self._thread = threading.Thread(target=self._drain, name="eps-cosim-csv", daemon=True)
            self._thread.start()

    def append(self, block):
        """Write the rows of the 2-D float array ``block`` (not changed afterwards: the thread reads it)."""
        if not len(block):
            return
        if self._thread is None:
            line = ",".join(["%.17g"] * self.width) + "\n"
            self._write(((line * len(block)) % tuple(block.ravel().tolist())).encode())
            return
        if self._failure is not None:
            raise self._failure
        block = np.ascontiguousarray(block)
        if self._held:  # after an interrupted hand-over, the rest follows the held chunk
            self._held.append(block)
            return
        try:
            self._queue.put(block)
        except BaseException:  # Ctrl-C while waiting for room: the chunk is written at close
            if not self._handed(block):  # (a Ctrl-C just after the put must not write it twice)
                self._held.append(block)
            raise

    def _handed(self, block):
        """Whether ``block`` went into the queue: it is there, or the thread took it last."""
        queue = self._queue
        mutex = getattr(queue, "mutex", None)
        if mutex is None:
            return False
        with mutex:
            return queue.last_taken is block or any(item is block for item in queue.queue)

    def _drain(self):
        """The thread: format and write the chunks handed over, until None; keep the first failure."""
        while True:
            block = self._queue.get()
            if block is None:
                return
            if self._failure is None:
                try:
                    self._write(self._format(block, self.width))
                except BaseException as error:  # raised in the run's thread (RecordingError, MemoryError)
                    self._failure = error

    def _write(self, data):
        view = memoryview(data)
        done = 0
        try:
            while done < len(view):
                done += self.file.write(view[done:])
        except OSError as error:
            complete = data.rfind(b"\n", 0, done) + 1
            try:
                self.file.truncate(self.size + complete)
            except OSError:
                pass
            self.size += complete
            raise RecordingError(error.errno, f"cannot write {self.path}: {error.strerror}") from None
        self.size += len(data)

    def _write_held(self):
        held, self._held = self._held, []
        for block in held:
            if self._failure is None:
                try:
                    self._write(self._format(block, self.width))
                except RecordingError as error:
                    self._failure = error

    def close(self):
        """Write what is pending and close the file; raises the thread's failure, if any."""
        try:
            if self._thread is not None:
                # A Ctrl-C here waits for the last rows (a few milliseconds), then goes on.
                interrupted = _uninterrupted(lambda: self._queue.put(None))
                interrupted |= _uninterrupted(self._thread.join)
                self._thread = None
                if interrupted:
                    self._write_held()
                    raise KeyboardInterrupt
                self._write_held()
                if self._failure is not None:
                    raise self._failure
        finally:
            self.file.close()


def _hand_over_queue(maxsize):
    """A ``queue.Queue`` that keeps the last item taken from it (``last_taken``, under its mutex)."""
    import queue

    class HandOver(queue.Queue):
        last_taken = None

        def _get(self):
            self.last_taken = super()._get()
            return self.last_taken

    return HandOver(maxsize=maxsize)


def _uninterrupted(call):
    """Call ``call()`` until it returns without a KeyboardInterrupt; whether one came."""
    interrupted = False
    while True:
        try:
            call()
            return interrupted
        except KeyboardInterrupt:
            interrupted = True


class _ParquetWriter:
    """Streams rows to a Parquet file (pyarrow), a row group per 65536 rows."""

    group = 65536

    def __init__(self, path, names):
        import pyarrow
        import pyarrow.parquet

        self.path, self.names, self.pyarrow = Path(path), list(names), pyarrow
        schema = pyarrow.schema([pyarrow.field(name, pyarrow.float64(), metadata={"unit": unit})
                                 for name, unit in zip(self.names, units_of(self.names))])
        try:
            self.writer = pyarrow.parquet.ParquetWriter(str(self.path), schema)
        except OSError as error:
            raise RecordingError(getattr(error, "errno", None) or 0, f"cannot write {self.path}: {error}") from None
        self.pending = []
        self.rows = 0

    def append(self, block):
        if len(block):
            self.pending.append(block.copy())
            self.rows += len(block)
            if self.rows >= self.group:
                self._flush()

    def _flush(self):
        if not self.pending:
            return
        block = np.concatenate(self.pending)
        self.pending, self.rows = [], 0
        table = self.pyarrow.table({name: block[:, j] for j, name in enumerate(self.names)},
                                   schema=self.writer.schema)
        try:
            self.writer.write_table(table)
        except OSError as error:
            raise RecordingError(getattr(error, "errno", None) or 0, f"cannot write {self.path}: {error}") from None

    def close(self):
        try:
            self._flush()
        finally:
            self.writer.close()


class _MatWriter:
    """Writes the kept rows as a MAT file (scipy.io.savemat, version 5) when the run ends.

    One column vector per signal (``time``, ``plant_tau_s``, ...),
    ``signal_names``, a cell array of the signals' own names, and ``units``, a
    struct of each column's unit (``units.plant_tau_s = 'N.m'``).
    """

    needs_rows = True

    def __init__(self, path, names):
        self.path, self.names = Path(path), list(names)
        self.path.write_bytes(b"")  # fail now, not at the end, if the folder cannot be written

    def append(self, block):
        pass

    def write(self, data):
        from scipy.io import savemat

        variables = {_mat_name(name): np.ascontiguousarray(data[name]) for name in self.names}
        variables["signal_names"] = np.array(self.names[1:], dtype=object)
        variables["units"] = {_mat_name(name): unit for name, unit in zip(self.names, units_of(self.names))}
        try:
            savemat(str(self.path), variables, oned_as="column")
        except OSError as error:
            raise RecordingError(error.errno, f"cannot write {self.path}: {error.strerror}") from None

    def close(self):
        pass


_WRITERS = {"csv": _CsvWriter, "parquet": _ParquetWriter, "mat": _MatWriter}


def result_format(path, output_format=None):
    """The format of a result file: ``output_format``, else from the suffix (CSV by default)."""
    if output_format is not None:
        if output_format not in FORMATS:
            raise ConfigurationError(f"format {output_format!r} is not one of {', '.join(FORMATS)}")
        return output_format
    suffix = Path(path).suffix
    return next((name for name, ending in FORMATS.items() if ending == suffix), "csv")


def check_format(output_format):
    """Raise ConfigurationError when ``output_format`` cannot be written here (Parquet without pyarrow)."""
    if output_format not in FORMATS:
        raise ConfigurationError(f"format {output_format!r} is not one of {', '.join(FORMATS)}")
    if output_format == "parquet":
        import importlib.util

        if importlib.util.find_spec("pyarrow") is None:
            raise ConfigurationError("the parquet format needs pyarrow, which is not installed "
                                     "(pip install pyarrow), or give --format csv or mat")


class Recorder:
    """The recorded rows of a run: a buffer the loop appends to, a file, a table, a preview.

    The master's loop appends each row to :attr:`rows`, a flat ``array('d')``
    (a numpy row assignment would cost microseconds): the time, then the
    recorded values, or all the run's values when the recorded ones are
    most of them (one memcpy; ``columns`` then picks the recorded ones).
    :meth:`flush` hands the rows since the last flush to the file, the kept
    table and the preview, and empties the buffer, so the buffer holds at
    most a flush's worth of rows.

    Parameters
    ----------
    names : list of str
        ``["time", recorded...]``.
    width : int
        Values per buffered row.
    columns : list of int
        The index in a buffered row of each of ``names``.
    capacity : int
        The most rows the run can record.
    path : path-like, optional
        Stream the rows to this file.
    output_format : {"csv", "mat", "parquet"}, optional
        Default: from the suffix of ``path``.
    keep : bool or None
        Keep the rows in memory (:attr:`data`); None: when there is no file,
        or the format needs them (MAT), or they are at most :data:`KEEP_VALUES` values.
    """

    def __init__(self, names, width, columns, capacity, path=None, output_format=None, keep=None):
        self.names, self.width, self.columns = list(names), width, list(columns)
        self.capacity = capacity
        self.path = Path(path) if path is not None else None
        self.format = result_format(path, output_format) if path is not None else None
        if keep is None:
            keep = path is None or self.format == "mat" or capacity * len(self.names) <= KEEP_VALUES
        self.keep = keep or self.format == "mat"
        self.rows = array("d")
        self.count = 0
        self.writer = None
        self.error = None
        self._table = np.empty((capacity, len(self.names))) if self.keep else None
        # The bucket's size doubles (pairs of buckets merged) as the rows outgrow the buckets: it
        # follows the rows recorded, not the planned run, so that a run that stops early (diverged,
        # failed) is drawn at a resolution for its own length.
        self._bucket = 1
        buckets = PREVIEW_BUCKETS
        self._first = np.empty(buckets)
        self._folded = 0  # the rows folded into the preview
        self._all_columns = self.columns == list(range(width))
        self._column_index = np.array(self.columns, dtype=np.intp)
        self._low = np.full((buckets, len(self.names) - 1), np.inf)
        self._high = np.full((buckets, len(self.names) - 1), -np.inf)

    def open(self):
        """Create the file (raises RecordingError when it cannot be written)."""
        if self.path is not None:
            try:
                if self.format == "csv":  # the units beside: a units row would break fmpy's read_csv
                    units_path(self.path).write_text("".join(
                        f'"{name}","{unit}","{same}"\n' for name, unit, same in zip(
                            ["name", *self.names], ["unit", *units_of(self.names)],
                            ["separate_name", *separate_names(self.names)])))
                self.writer = _WRITERS[self.format](self.path, self.names)
            except RecordingError:
                raise
            except OSError as error:
                raise RecordingError(error.errno, f"cannot write {self.path}: {error.strerror}") from None

    def flush(self):
        """Pass on the buffered rows; raises RecordingError when the file cannot take them."""
        rows = self.rows
        if not rows:
            return
        block = np.frombuffer(rows, dtype=float).reshape(-1, self.width)
        first = self.count
        self.count += len(block)
        if self._table is not None:
            # Straight into the kept table (one copy), which the file then takes its rows from.
            kept = self._table[first:self.count]
            kept[...] = block if self._all_columns else block[:, self._column_index]
            block = kept
        else:
            block = block.copy() if self._all_columns else block[:, self._column_index]
            self._fold(first, block)  # the rows are not kept: the preview is made as they go
        del rows[:]
        if self.writer is not None and self.error is None:
            try:
                self.writer.append(block)
            except RecordingError as error:
                self.error = error
                raise

    def _fold(self, first, block):
        """Fold the rows ``first ..`` of ``block`` into the min/max of their buckets.

        Each bucket takes its rows one after the other, in order, whichever
        flushes they came in, and the buckets double at the same rows: the
        preview is the same bit for bit whether it is made as the rows go or
        at the end from the kept table.
        """
        while len(block):
            room = self._bucket * PREVIEW_BUCKETS - first
            if room <= 0:
                self._double()
                continue
            self._fold_within(first, block[:room])
            first, block = first + min(room, len(block)), block[room:]

    def _double(self):
        """Merge each pair of buckets into one of twice the size."""
        half = PREVIEW_BUCKETS // 2
        for bound, merge, empty in ((self._low, np.minimum, np.inf), (self._high, np.maximum, -np.inf)):
            bound[:half] = merge(bound[0:2 * half:2], bound[1:2 * half:2])
            bound[half:] = empty
        self._first[:half] = self._first[0:2 * half:2]
        self._bucket *= 2

    def _fold_within(self, first, block):
        """:meth:`_fold` for rows that all fall into the buckets there are."""
        k, n = self._bucket, len(block)
        if not n:
            return
        values = block[:, 1:]
        last = first + n  # rows first .. last - 1
        for j in range(k):  # the rows j places into their bucket, over all buckets at once
            start = first + (j - first) % k  # the first such row of this block
            if start >= last:
                continue
            taken = values[start - first::k]
            buckets = slice(start // k, start // k + len(taken))
            np.minimum(self._low[buckets], taken, out=self._low[buckets])
            np.maximum(self._high[buckets], taken, out=self._high[buckets])
        head = (-first) % k  # the first row of this block that begins a bucket
        begins = block[head::k, 0]
        start = (first + head) // k
        self._first[start:start + len(begins)] = begins
        self._folded = last

    def close(self):
        """Close the file; a MAT file is written now, from the kept rows."""
        writer, self.writer = self.writer, None
        if writer is None:
            return
        try:
            if getattr(writer, "needs_rows", False) and self.error is None:
                writer.write(self.data)
        except RecordingError as error:
            self.error = error
        finally:
            try:
                writer.close()
            except RecordingError as error:
                if self.error is None:
                    self.error = error
            except OSError as error:
                if self.error is None:
                    self.error = RecordingError(error.errno, f"cannot write {self.path}: {error.strerror}")

    @property
    def data(self):
        """The kept rows as a structured array (a view: no copy), or None."""
        if self._table is None:
            return None
        return self._table[:self.count].view([(name, "f8") for name in self.names]).reshape(-1)

    def preview_source(self):
        """The preview, or, when the rows are kept, a function that makes it from them when asked for
        (:attr:`RunResult.preview`): most runs that are not drawn never need it."""
        return self.preview if self._table is None else (lambda: self.preview)

    @property
    def preview(self):
        """See :attr:`RunResult.preview`."""
        if self._table is not None and self._folded < self.count:
            self._fold(self._folded, self._table[self._folded:self.count])
        dtype = [(name, "f8") for name in self.names]
        n = -(-self.count // self._bucket)
        if self._bucket == 1:
            found = np.empty(n, dtype=dtype)
            found["time"] = self._first[:n]
            for j, name in enumerate(self.names[1:]):
                found[name] = self._low[:n, j]
            return found
        found = np.empty(2 * n, dtype=dtype)
        found["time"] = np.repeat(self._first[:n], 2)
        for j, name in enumerate(self.names[1:]):
            found[name][0::2] = self._low[:n, j]
            found[name][1::2] = self._high[:n, j]
        return found


class Tracer:
    """Full-rate traces of some signals: buffered as the loop appends them, kept and/or consumed.

    ``consumers`` (``{"instance.output": object with feed(array)}``) get each
    signal's samples in order as the run goes; a signal's trace is kept in
    memory unless it has a consumer and is longer than :data:`KEEP_VALUES`
    (``keep`` None), or ``keep`` says otherwise.
    """

    def __init__(self, names, consumers, n_steps, keep=None):
        self.names = list(names)
        self.consumers = [consumers.get(name) for name in self.names]
        self.buffer = array("d")
        self.count = 0
        n = max(1, len(self.names))
        if keep is None:
            keep = (n_steps + 1) * n <= KEEP_VALUES
        self.kept = [name for name, consumer in zip(self.names, self.consumers) if consumer is None or keep]
        self._table = np.empty((n_steps + 2, n)) if self.kept else None

    def flush(self, upto=None):
        """Pass on the buffered samples (at most ``upto`` in all)."""
        if not self.buffer or not self.names:
            del self.buffer[:]
            return
        block = np.frombuffer(self.buffer, dtype=float).reshape(-1, len(self.names))
        if upto is not None:
            block = block[:max(0, upto - self.count)]
        first = self.count
        self.count += len(block)
        if self._table is not None:
            self._table[first:self.count] = block
        for j, consumer in enumerate(self.consumers):
            if consumer is not None:
                consumer.feed(block[:, j].copy())
        del block
        del self.buffer[:]

    def traces(self, times):
        taken = len(times)
        return {name: (times, self._table[:taken, self.names.index(name)].copy()) for name in self.kept}

