"""A fixed-step co-simulation master for FMUs and plain-Python cores.

Components (:mod:`cosim.components`) are connected by name,
``"instance.variable -> instance.variable"``; every connection and every
unconnected input is checked before anything runs.  Each communication step
of size ``h`` from ``t``:

* **Gauss-Seidel** (default): the components step one after another in the
  given order; each first takes its inputs from the outputs as they are at
  that moment, so a component later in the order sees the new outputs of
  those before it.  For the EPS loop the order is driver, tire, controller,
  plant: the first three read the plant at ``t``, the plant then steps over
  ``[t, t+h]`` with their new outputs, which keeps the torque loop free of an
  extra step of delay.
* **Jacobi**: every component takes its inputs from the outputs at ``t``,
  then all step.

The run stops at once when any signal turns non-finite or a watched signal
exceeds its limit (divergence); whatever was recorded is kept, and written
to the CSV file as the run goes.

For speed, a run compiles its steps into one Python function: each
component gives its part of a step as lines of code
(:meth:`cosim.components.Component.step_code`), the master adds the checks
and the recording (:attr:`Master.loop_source` is the result).  FMUs' calls
go through a small C helper when it can be compiled (:mod:`cosim.fmi.fmi_stage`),
else through ctypes, with the same results.
"""

import ctypes
import functools
import math
import os
import time
from array import array
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .components import ComponentError

__all__ = [
    "ConfigurationError",
    "Connection",
    "parse_connection",
    "Master",
    "RunResult",
    "Recorder",
    "RecordingError",
    "read_result",
    "step_end",
    "ALGORITHMS",
    "FORMATS",
    "MAX_STEPS",
]

ALGORITHMS = ("gauss-seidel", "jacobi")


class ConfigurationError(ValueError):
    """The system is wired or parameterised wrongly; the message lists what would be valid."""


@dataclass(frozen=True)
class Connection:
    """``source.output -> target.input``."""

    source: str
    output: str
    target: str
    input: str

    def __str__(self):
        return f"{self.source}.{self.output} -> {self.target}.{self.input}"


def _split_name(text, what):
    text = text.strip()
    if "." not in text:
        raise ConfigurationError(f"{what} {text!r} is not INSTANCE.VARIABLE")
    instance, name = text.split(".", 1)
    if not instance or not name:
        raise ConfigurationError(f"{what} {text!r} is not INSTANCE.VARIABLE")
    return instance, name


def parse_connection(text):
    """``"a.x -> b.y"`` -> :class:`Connection`."""
    if isinstance(text, Connection):
        return text
    if text.count("->") != 1:
        raise ConfigurationError(f"connection {text!r} is not 'instance.output -> instance.input'")
    left, right = text.split("->")
    source, output = _split_name(left, "connection source")
    target, input_ = _split_name(right, "connection target")
    return Connection(source, output, target, input_)


#: At most this many communication steps in one run (a step count is checked before anything runs).
MAX_STEPS = 100_000_000

#: Result file formats, by file suffix.
FORMATS = {"csv": ".csv", "mat": ".mat", "parquet": ".parquet"}

#: Recorded values (rows x columns) and traced samples kept in memory by default
#: when they are also streamed to a file or consumed: 32 MB of doubles each.
KEEP_VALUES = 4_000_000

#: Buckets of the run's preview (the min/max envelope a plot draws): more than a figure's pixel columns.
PREVIEW_BUCKETS = 2000


class RecordingError(OSError):
    """The result file could not be written (e.g. a full disk); the rows written before are complete."""


def step_end(start_time, stop_time, step, n_steps, i):
    """The time at the end of step ``i`` of ``n_steps``: ``t + h``, the last step landing on ``stop_time``."""
    t = start_time + i * step
    h = step if i < n_steps - 1 else stop_time - t
    return t + h


@dataclass
class RunResult:
    """What a run produced.

    Attributes
    ----------
    data : numpy structured array
        ``time`` and each recorded variable (``"instance.variable"``), at the
        output interval, up to where the run stopped.  When the rows were
        streamed to a file and are too many to keep (see ``keep`` of
        :meth:`Master.run`), they are read back from the file on first use.
    status : {"completed", "diverged", "failed", "interrupted"}
    diverged_at : float or None
        Time of the step at which divergence was detected.
    reason : str or None
        Why the run stopped early.
    traces : dict
        Full-rate (every communication step) trace of each watched variable,
        ``{"instance.variable": (time, values)}``, for the metrics; without
        the variables whose trace went to a consumer and was too long to keep.
    preview : numpy structured array
        The recorded columns decimated to at most ``2 * PREVIEW_BUCKETS`` rows
        for a figure: the minimum and the maximum of each column over each
        bucket of rows, at the time of the bucket's first row (the rows
        themselves when they are few).
    csv_path : Path or None
        The result file (of any format) the rows were streamed to.
    """

    status: str
    stop_time: float
    step: float
    steps: int
    wall_time_s: float
    algorithm: str
    diverged_at: float | None = None
    reason: str | None = None
    traces: dict = field(default_factory=dict)
    csv_path: Path | None = None
    _preview: object = field(default=None, repr=False)  # the preview, or a function that makes it
    _data: np.ndarray | None = field(default=None, repr=False)

    @property
    def preview(self):
        if callable(self._preview):
            self._preview = self._preview()
        return self._preview

    @property
    def data(self):
        if self._data is None and self.csv_path is not None:
            self._data = read_result(self.csv_path)
        return self._data

    @property
    def diverged(self):
        return self.status == "diverged"

    @property
    def completed(self):
        return self.status == "completed"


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


def _mat_name(name):
    """The MAT-file variable of a signal: ``plant.tau_s`` -> ``plant_tau_s`` (MATLAB names have no dots)."""
    return name.replace(".", "_")


class _CsvWriter:
    """Streams rows to an fmpy-compatible CSV, a chunk of rows formatted at a time.

    The text is that of ``np.savetxt(fmt="%.17g", delimiter=",")`` (Python's
    ``%`` formatting of each double, 17 significant digits: every value reads
    back exactly).  Where the master's C helper formats rows
    (:func:`cosim.fmi.fmi_stage.row_formatter`, the same text, checked) a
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
        from .fmi.fmi_stage import row_formatter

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
        schema = pyarrow.schema([(name, pyarrow.float64()) for name in self.names])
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
        table = self.pyarrow.table({name: block[:, j] for j, name in enumerate(self.names)})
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

    One column vector per signal (``time``, ``plant_tau_s``, ...) and
    ``signal_names``, a cell array of the signals' own names.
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

    The compiled loop appends each row to :attr:`rows`, a flat ``array('d')``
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
        self._bucket = max(1, -(-capacity // PREVIEW_BUCKETS))
        buckets = -(-capacity // self._bucket)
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
        flushes they came in: the preview is the same bit for bit whether it
        is made as the rows go or at the end from the kept table.
        """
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


class _Tracer:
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


class Master:
    """Connects components and runs them at a fixed communication step.

    Parameters
    ----------
    components : dict
        ``{instance name: Component}``.
    connections : list of str or Connection
        ``"source.output -> target.input"``.
    inputs : dict, optional
        ``{"instance.input": value}`` for inputs held constant instead of
        connected (e.g. ``controller.v_car`` when parking).
    parameters : dict, optional
        ``{instance: {name: value}}``, set before initialisation.
    order : list of str, optional
        Gauss-Seidel stepping order; default: the order of ``components``.
    algorithm : {"gauss-seidel", "jacobi"}

    Attributes
    ----------
    loop_source : str or None
        The Python source of the last run's compiled steps, for reading.

    Raises
    ------
    ConfigurationError
        Listing every unknown name, wrong causality or type, and unconnected
        input, with what exists.
    """

    loop_source = None

    def __init__(self, components, connections, inputs=None, parameters=None, order=None,
                 algorithm="gauss-seidel"):
        if algorithm not in ALGORITHMS:
            raise ConfigurationError(f"algorithm {algorithm!r} is not one of {', '.join(ALGORITHMS)}")
        self.components = dict(components)
        self.connections = [parse_connection(c) for c in connections]
        self.inputs = dict(inputs or {})
        self.parameters = {k: dict(v) for k, v in (parameters or {}).items()}
        self.order = list(order) if order is not None else list(self.components)
        self.algorithm = algorithm
        self._check()

    def _variable(self, instance, name, causalities, what):
        if instance not in self.components:
            raise ConfigurationError(f"{what}: unknown instance {instance!r}; instances: "
                                     f"{', '.join(self.components)}")
        component = self.components[instance]
        var = component.variables.get(name)
        wanted = " or ".join(causalities)
        if var is None or var.causality not in causalities:
            valid = ", ".join(n for n, v in component.variables.items() if v.causality in causalities)
            found = "no variable" if var is None else f"{name!r} as {var.causality}, not as {wanted}"
            raise ConfigurationError(f"{what}: {instance} has {found if var is not None else found + ' ' + repr(name)}; "
                                     f"its {wanted} variables: {valid}")
        return var

    def _check(self):
        problems = []
        if sorted(self.order) != sorted(self.components):
            problems.append(f"order {self.order} must name each instance once: {', '.join(self.components)}")
        fed = {}
        for connection in self.connections:
            try:
                out = self._variable(connection.source, connection.output, ("output",),
                                     f"connection {connection}")
                inp = self._variable(connection.target, connection.input, ("input",),
                                     f"connection {connection}")
            except ConfigurationError as error:
                problems.append(str(error))
                continue
            if out.type != "Real" or inp.type != "Real":
                problems.append(f"connection {connection}: only Real to Real is supported "
                                f"({out.type} -> {inp.type})")
            key = (connection.target, connection.input)
            if key in fed:
                problems.append(f"{connection.target}.{connection.input} is connected twice "
                                f"({fed[key]} and {connection})")
            fed[key] = connection
        for text in self.inputs:
            try:
                instance, name = _split_name(text, "input")
                self._variable(instance, name, ("input",), f"input value {text!r}")
            except ConfigurationError as error:
                problems.append(str(error))
                continue
            if (instance, name) in fed:
                problems.append(f"{text} is both connected and given a value")
        for instance, values in self.parameters.items():
            for name in values:
                try:
                    self._variable(instance, name, ("parameter", "input"), f"parameter {instance}.{name}")
                except ConfigurationError as error:
                    problems.append(str(error))
        for instance, component in self.components.items():
            for name, var in component.variables.items():
                if var.causality == "input" and (instance, name) not in fed \
                        and f"{instance}.{name}" not in self.inputs:
                    problems.append(f"input {instance}.{name} is not connected and has no value")
        if problems:
            raise ConfigurationError("; ".join(problems))

    def run(self, stop_time, step, start_time=0.0, record=(), output_interval=None, limits=None,
            csv_path=None, progress=None, trace_to=None, output_format=None, keep=None):
        """Initialise the components and run from ``start_time`` to ``stop_time``.

        Parameters
        ----------
        stop_time, step, start_time : float
            In seconds; the last step is shortened to land on ``stop_time``.
            At most :data:`MAX_STEPS` steps.
        record : sequence of str
            ``"instance.output"`` names to record.
        output_interval : float, optional
            Recording interval, a multiple of ``step`` (default: every step).
        limits : dict, optional
            ``{"instance.output": limit}``: the run diverges when the absolute
            value exceeds the limit.  Watched outputs are also traced at every
            step, whatever the output interval.
        csv_path : path-like, optional
            Stream the recording there as the run goes: a CSV file (fmpy
            ``read_csv`` format), or as ``output_format`` says.
        progress : callable, optional
            ``progress(fraction_done)``, called about every 2000 steps and at the end.
        trace_to : dict, optional
            ``{"instance.output": consumer}``: trace these outputs at every step
            and hand their samples, in order, to ``consumer.feed(array)`` as
            the run goes (e.g. a :class:`cosim.metrics.VibrationIndexStream`).
        output_format : {"csv", "mat", "parquet"}, optional
            The format of ``csv_path``; default: from its suffix, else CSV.
        keep : bool, optional
            Keep the rows and the traces in memory too.  Default: yes, unless
            they also went to a file or a consumer and are more than
            :data:`KEEP_VALUES` values (then :attr:`RunResult.data` reads the
            file back when asked for).

        Returns
        -------
        RunResult
            Also when the run diverges, fails or is interrupted: then with
            what was recorded so far (and written to ``csv_path``).  A file
            that cannot be written (a full disk) fails the run, with the rows
            up to the last complete one kept in the file.
        """
        n_steps, every = self._timing(stop_time, step, start_time, output_interval)
        spent = [name for name, component in self.components.items() if component.freed]
        if spent:
            raise ConfigurationError(f"{', '.join(spent)}: freed when an earlier run ended; a master runs "
                                     "once: make a new one (e.g. cosim.scenarios.build_master) for each run")
        limits = dict(limits or {})
        trace_to = dict(trace_to or {})
        record = list(record)
        for text in record + list(limits) + list(trace_to):
            instance, name = _split_name(text, "recorded variable")
            self._variable(instance, name, ("output",), f"recorded variable {text!r}")
        traced_names = list(limits) + [name for name in trace_to if name not in limits]
        slots, readers, n_values = self._slot_layout(record + traced_names)
        # A flat array of doubles: FMUs write their outputs straight into it,
        # and a recorded row is a copy of all of it, one memcpy.
        values = array("d", bytes(8 * n_values))

        wall_start = time.perf_counter()
        self._initialize(start_time, stop_time)

        record_slots = [slots[text] for text in record]
        whole = bool(record) and n_values <= 2 * len(set(record_slots))
        width = 1 + (n_values if whole else len(record_slots))
        columns = [0] + ([1 + slot for slot in record_slots] if whole else list(range(1, width)))
        recorder = Recorder(["time"] + record, width, columns, n_steps // every + 3, csv_path, output_format, keep)
        tracer = _Tracer(traced_names, trace_to, n_steps, keep)
        watched = [(text, slots[text], float(limit)) for text, limit in limits.items()]
        traced = [slots[text] for text in traced_names]

        def store_row(t):
            recorder.rows.append(t)
            recorder.rows.extend(values if whole else [values[slot] for slot in record_slots])

        failed_at = [None]
        try:
            for instance, (names_read, offset) in readers.items():
                self.components[instance].output_reader(names_read, values, offset)()
            loop_arguments = (values, slots, readers, start_time, stop_time, step, n_steps, every,
                              None if whole else record_slots, watched, recorder.rows, tracer.buffer, failed_at,
                              traced)
            # Every component a native FMU: the same loop in C (cosim/fmi/native/loop.py).
            from .fmi.native.loop import native_advance

            compiled = native_advance(self, *loop_arguments) or self._compile_loop(*loop_arguments)
            advance, self.loop_source = compiled
            recorder.open()
        except Exception as error:  # e.g. an FMU output that is not Real, fmi2GetReal failing, no file
            for component in self.components.values():
                component.terminate()
            raise ConfigurationError(str(error) if isinstance(error, (ComponentError, RecordingError))
                                     else f"{type(error).__name__}: {error}") from None

        store_row(start_time)
        tracer.buffer.extend(values[slot] for slot in traced)
        end = functools.partial(step_end, start_time, stop_time, step, n_steps)
        # Ctrl-C and SIGTERM set a flag that the loop reads between blocks of
        # steps: a KeyboardInterrupt raised inside an FMU's Python code would
        # make pythonfmu report fmi2Fatal.  A second one stops a block of steps
        # at once (a step that hangs), and is only noted anywhere else: the
        # rows handed to the file between blocks must not be cut.
        interrupted, holding = [], [True]
        previous_handlers = _catch_signals(interrupted, holding)
        try:
            taken = 0
            try:
                status, reason, diverged_at, taken = self._take_steps(
                    advance, start_time, step, n_steps, end, slots, values, watched, store_row, recorder, tracer,
                    progress, failed_at, interrupted, holding)
            finally:
                holding.append(True)  # the steps are over: a Ctrl-C now must not cut the writing of their rows
                for instance in self.order:
                    self.components[instance].terminate()
                if recorder.error is None:
                    try:
                        recorder.flush()
                    except RecordingError:
                        pass
                recorder.close()
                tracer.flush(upto=taken + 1)
            result = self._run_result(status, reason, diverged_at, taken, recorder, tracer, progress, end,
                                      start_time, stop_time, step, n_steps, wall_start)
            if interrupted and result.status != "interrupted":  # it came after the last steps
                _pass_on(interrupted, previous_handlers)
            return result
        finally:
            _restore_signals(previous_handlers)  # a signal held until now is the caller's no more

    def _run_result(self, status, reason, diverged_at, taken, recorder, tracer, progress, end, start_time,
                    stop_time, step, n_steps, wall_start):
        """The :class:`RunResult` of steps taken (signals are held meanwhile)."""
        if recorder.error is not None and status != "failed":
            written = recorder.error.strerror
            status, reason = "failed", f"{written}; the run reached t = {end(taken - 1) if taken else start_time:.6g} s"
        if progress is not None:
            progress(1.0 if status == "completed" else taken / n_steps)

        traces = {}
        if tracer.kept:
            times = start_time + np.arange(taken + 1) * step
            times[-1] = min(times[-1], stop_time)
            traces = tracer.traces(times)
        return RunResult(status=status, stop_time=stop_time, step=step, steps=taken,
                         wall_time_s=time.perf_counter() - wall_start, algorithm=self.algorithm,
                         diverged_at=diverged_at, reason=reason, traces=traces,
                         csv_path=recorder.path, _preview=recorder.preview_source(), _data=recorder.data)

    def _take_steps(self, advance, start_time, step, n_steps, end, slots, values, watched, store_row, recorder,
                    tracer, progress, failed_at, interrupted, holding):
        """Run the compiled steps in blocks to the end or the first event; ``(status, reason, diverged_at, taken)``.

        Between blocks: Ctrl-C/SIGTERM (``interrupted``), and every 2000 steps the
        recorder's and the tracer's flush and the progress callback.  ``holding``
        (the signal handler's, see :func:`_catch_signals`) is empty while a block
        of steps is taken, and only then does a second signal raise at once.
        """
        status, reason, diverged_at = "completed", None, None
        taken = 0
        chunk, block = 2000, 100
        isfinite = math.isfinite
        try:
            while taken < n_steps:
                last = min(n_steps, taken + block)
                rows_before, traced_before = len(recorder.rows), len(tracer.buffer)
                holding.clear()
                try:
                    event = advance(taken, last)
                except KeyboardInterrupt:
                    # Raised by a second Ctrl-C as advance returned, not in a step: its rows are in.
                    if failed_at[0] is None and (len(recorder.rows), len(tracer.buffer)) != (rows_before,
                                                                                             traced_before):
                        failed_at[0] = last
                    raise
                finally:
                    holding.append(True)
                if event is not None:
                    i, watch = event
                    taken = i + 1
                    status, diverged_at = "diverged", end(i)
                    if watch is None:
                        bad = [text for text, slot in slots.items() if not isfinite(values[slot])]
                        reason = f"{', '.join(bad)} not finite at t = {end(i):.6g} s"
                    else:
                        text, slot, limit = watched[watch]
                        reason = f"|{text}| = {abs(values[slot]):.4g} exceeds {limit:g} at t = {end(i):.6g} s"
                    store_row(end(i))
                    break
                taken = last
                if interrupted:
                    raise KeyboardInterrupt
                if taken % chunk == 0:
                    recorder.flush()
                    tracer.flush()
                    if progress is not None:
                        progress(taken / n_steps)
        except RecordingError as error:
            status, reason = "failed", f"{error.strerror}; stopped at t = {end(taken - 1) if taken else start_time:.6g} s"
        except ComponentError as error:
            taken = failed_at[0] if failed_at[0] is not None else taken
            status, reason = "failed", str(error)
            bad = [text for text, slot in slots.items() if not isfinite(values[slot])]
            if len(interrupted) > 1:
                # A second Ctrl-C raised KeyboardInterrupt inside a component's step
                # (e.g. an FMU that hangs), which reported it as its own failure.
                status = "interrupted"
                reason = (f"interrupted at t = {start_time + taken * step:.6g} s by a second Ctrl-C or SIGTERM "
                          f"inside a step of a component (which then reported: {str(error).strip() or 'nothing'})")
            elif bad:
                # A component refused a non-finite input that another produced
                # earlier in this step: the loop diverged, nothing failed.
                status, diverged_at = "diverged", end(taken)
                reason = f"{', '.join(bad)} not finite at t = {end(taken):.6g} s ({error})"
                store_row(end(taken))
                taken += 1  # the step that produced it, as when the check after a step finds it
        except KeyboardInterrupt:
            taken = failed_at[0] if failed_at[0] is not None else taken
            status, reason = "interrupted", f"interrupted at t = {start_time + taken * step:.6g} s"
        except Exception as error:  # a core or a callback raised: the run failed, its results stay
            taken = failed_at[0] if failed_at[0] is not None else taken
            status, reason = "failed", (f"{type(error).__name__} at t = {start_time + taken * step:.6g} s: "
                                        f"{error}")
        return status, reason, diverged_at, taken

    @staticmethod
    def count_steps(stop_time, step, start_time=0.0):
        """The number of communication steps of a run; ConfigurationError as :meth:`run` raises it."""
        return Master._timing(stop_time, step, start_time, None)[0]

    @staticmethod
    def _timing(stop_time, step, start_time, output_interval):
        """``(n_steps, every)`` of a run, or ConfigurationError naming the value that is not usable."""
        if not (step > 0.0 and math.isfinite(step)):
            raise ConfigurationError(f"step {step!r} must be a finite number > 0 (s)")
        if not (stop_time > start_time and math.isfinite(stop_time)):
            raise ConfigurationError(f"stop time {stop_time!r} must be finite and after the start time {start_time!r}")
        steps = (stop_time - start_time) / step
        if not steps <= MAX_STEPS:
            raise ConfigurationError(f"a stop time of {stop_time:g} s with a step of {step:g} s makes "
                                     f"{f'{steps:.3g}' if steps < math.inf else 'over 1e+308'} "
                                     f"steps; at most {MAX_STEPS:.0e} are allowed")
        n_steps = max(1, math.ceil(steps - 1e-9))
        every = 1
        if output_interval is not None:
            if not output_interval > 0:
                raise ConfigurationError(f"output interval {output_interval!r} must be a number > 0 (s)")
            ratio = output_interval / step
            every = n_steps if not ratio < n_steps else max(1, round(ratio))
        return n_steps, every

    def _slot_layout(self, names):
        """``(slots, readers, size)``: one slot per output anybody reads, contiguous per component.

        ``names``: the ``"instance.output"`` recorded or traced, besides the
        connections' sources.  ``slots[name]`` is its index in the run's value
        array; ``readers[instance] = (outputs, offset)``.
        """
        needed = {instance: set() for instance in self.components}
        for connection in self.connections:
            needed[connection.source].add(connection.output)
        for text in names:
            instance, name = text.split(".", 1)
            needed[instance].add(name)
        slots, readers, size = {}, {}, 0
        for instance in self.order:
            outputs = [n for n in self.components[instance].variables if n in needed[instance]]
            if not outputs:
                continue
            for i, name in enumerate(outputs):
                slots[f"{instance}.{name}"] = size + i
            readers[instance] = (outputs, size)
            size += len(outputs)
        return slots, readers, size

    def _initialize(self, start_time, stop_time):
        """Set parameters and constant inputs and initialise every component; on failure, release them all."""
        for instance, component in self.components.items():
            for name, value in self.parameters.get(instance, {}).items():
                component.set(name, value)
        for text, value in self.inputs.items():
            instance, name = text.split(".", 1)
            self.components[instance].set(name, value)
        for instance in self.order:
            try:
                self.components[instance].initialize(start_time, stop_time)
            except Exception as error:
                for component in self.components.values():
                    component.terminate()
                message = str(error) if isinstance(error, ComponentError) else f"{instance}: {error}"
                raise ConfigurationError(message) from None

    def _compile_loop(self, values, slots, readers, start_time, stop_time, step, n_steps, every,
                      record_slots, watched, rows, traced, failed_at, traced_slots):
        """Compile the communication steps into one function, ``advance(first, last)``.

        Each component gives its part of a step as lines of Python
        (:meth:`cosim.components.Component.step_code`); they are put in the
        algorithm's order into one loop with the checks and the recording,
        every slot a constant index, every object a local name.  Calls between
        components, per-step tuples and ctypes conversions of the closures this
        replaces cost the master more than the FMU calls themselves.

        A recorded row is the time and ``values[slot]`` for ``record_slots``,
        or all of ``values`` when ``record_slots`` is None.

        ``advance`` takes steps ``first`` to ``last - 1`` and returns None, or
        ``(i, None)`` when step ``i`` left a signal non-finite, or ``(i, k)``
        when it took ``watched[k]`` over its limit.  After each step the
        values of ``traced_slots`` are appended to ``traced``.  When a step raises, the
        exception goes on, ``failed_at[0]`` is the step's index and ``rows`` and
        ``traced`` hold what the steps before it appended (an exception after a
        step's trace or row went in, a second Ctrl-C there, takes them out again).

        Returns
        -------
        (function, str)
            ``advance`` and its source.
        """
        namespace = {
            "values": values, "rows_append": rows.append, "rows_extend": rows.extend,
            "traced_append": traced.append, "traced_extend": traced.extend, "failed_at": failed_at,
            "start_time": float(start_time), "stop_time": float(stop_time), "step": float(step),
            "c_double": ctypes.c_double, "step_c": ctypes.c_double(step), "sum": sum, "abs": abs,
            "range": range,
        }
        codes = []
        for k, instance in enumerate(self.order):
            fed = [c for c in self.connections if c.target == instance]
            outputs, offset = readers.get(instance, ((), 0))
            code = self.components[instance].step_code(
                f"c{k}_", values, [c.input for c in fed], [slots[f"{c.source}.{c.output}"] for c in fed],
                list(outputs), offset)
            foreign = [name for name in code.namespace if not name.startswith(f"c{k}_")]
            if foreign:
                raise TypeError(f"{instance}: step_code names {foreign} lack the prefix c{k}_")
            namespace.update(code.namespace)
            codes.append(code)
        if self.algorithm == "gauss-seidel":
            body = [line for code in codes
                    for line in (code.whole if code.whole is not None
                                 else code.set_inputs + code.step + code.get_outputs)]
        else:
            body = ([line for code in codes for line in code.set_inputs]
                    + [line for code in codes for line in code.step]
                    + [line for code in codes for line in code.get_outputs])
        in_c = self._c_loop(codes, values, start_time, stop_time, step, n_steps, every, record_slots, watched,
                            rows, traced, failed_at, traced_slots)
        if in_c is not None:
            return in_c
        ctypes_times = any(code.uses_ctypes_times for code in codes)
        final = n_steps - 1
        loop = ["t = start_time + i * step",
                f"if i < {final}:",
                "    h = step"]
        loop += ["    h_c = step_c"] if ctypes_times else []
        loop += ["else:",
                 "    h = stop_time - t"]
        loop += ["    h_c = c_double(h)", "t_c = c_double(t)"] if ctypes_times else []
        loop += body
        if len(traced_slots) == 1:
            loop.append(f"traced_append(values[{traced_slots[0]}])")
        elif traced_slots:
            loop.append(f"traced_extend(({', '.join(f'values[{slot}]' for slot in traced_slots)},))")
        loop += ["total = sum(values)",
                 "if total - total != 0.0:  # NaN or inf somewhere; cheaper than isfinite per value",
                 "    return i, None"]
        for k, (_, slot, limit) in enumerate(watched):
            namespace[f"limit_{k}"] = limit
            loop += [f"if abs(values[{slot}]) > limit_{k}:", f"    return i, {k}"]
        if record_slots is None:
            row = ["rows_append(t + h)", "rows_extend(values)"]
        elif not record_slots:
            row = ["rows_append(t + h)"]
        else:
            row = [f"rows_extend((t + h, {''.join(f'values[{slot}], ' for slot in record_slots)}))"]
        loop += row if every == 1 else [f"if (i + 1) % {every} == 0 or i == {final}:"] + ["    " + line for line in row]
        loop.append("done = i + 1")
        width = 1 + (len(values) if record_slots is None else len(record_slots))

        def cut(first, done, rows_before, traced_before):
            # What the steps first .. done - 1 appended, and no more.
            del traced[traced_before + (done - first) * len(traced_slots):]
            recorded = sum(1 for k in range(first, done) if (k + 1) % every == 0 or k == final)
            del rows[rows_before + recorded * width:]

        namespace.update(cut=cut, rows_length=rows.__len__, traced_length=traced.__len__)
        parameters = ", ".join(f"{name}={name}" for name in namespace)
        source = "\n".join(
            [f"def advance(first, last, *, {parameters}):",
             "    i = done = first",
             "    rows_before, traced_before = rows_length(), traced_length()",
             "    try:",
             "        for i in range(first, last):"]
            + ["            " + line for line in loop]
            + ["    except BaseException:",
               "        failed_at[0] = done",
               "        cut(first, done, rows_before, traced_before)",
               "        raise",
               "    return None", ""])
        scope = dict(namespace)
        exec(compile(source, "<cosim.master loop>", "exec"), scope)
        # Taken out of its own globals: else the function and its scope form a
        # cycle that keeps the run's buffers alive until the garbage collector runs.
        return scope.pop("advance"), source

    def _c_loop(self, codes, values, start_time, stop_time, step, n_steps, every, record_slots, watched, rows,
                traced, failed_at, traced_slots):
        """The loop that :meth:`_compile_loop` would write, taken in C, or None.

        For a Gauss-Seidel run whose every component gives a ``c_op`` (plain
        cores, FMUs with a Stage) when the C helper is built
        (:mod:`cosim.fmi.fmi_stage`'s ``Loop``, which does step for step what
        the Python source says; ``EPS_COSIM_C_LOOP=0`` keeps to the Python
        loop; the tests compare the two bit for bit).
        """
        if self.algorithm != "gauss-seidel" or os.environ.get("EPS_COSIM_C_LOOP", "1").strip() == "0":
            return None
        if not codes or any(code.c_op is None for code in codes):
            return None
        from .fmi import fmi_stage

        helper = fmi_stage.load()
        if helper is None:
            return None
        loop = helper.Loop(values=values, ops=[code.c_op for code in codes], start_time=float(start_time),
                           stop_time=float(stop_time), step=float(step), n_steps=n_steps, every=every,
                           record_slots=None if record_slots is None else list(record_slots),
                           watched_slots=[slot for _, slot, _ in watched],
                           limits=[limit for _, _, limit in watched], traced_slots=list(traced_slots),
                           rows=rows, traced=traced, failed_at=failed_at)
        return loop.advance, ("advance(first, last) in C: cosim/fmi/fmi_stage.c's Loop over "
                              + ", ".join(self.order))


def _catch_signals(flag, holding=(), at_once=False):
    """Make SIGINT and SIGTERM append to ``flag`` instead of stopping the process; return what to restore.

    Only signals left to Python's defaults (Ctrl-C raising KeyboardInterrupt,
    SIGTERM ending the process) or to another handler of this function are
    taken: somebody else's handler is left alone.  A second signal raises
    KeyboardInterrupt at once while ``holding`` is empty (the master empties
    it while it takes a block of steps, so that a step that hangs can be
    stopped), and is only noted while it is not (rows being handed to the
    file between blocks, or after the steps: two quick Ctrl-Cs cut a block of
    rows, or lost them all); with ``at_once`` every signal raises.  Signals
    the handler taken over had noted move to ``flag``: a Ctrl-C held before
    the steps stops them at once.
    """
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return {}

    def handler(signum, frame):
        flag.append(signum)
        if at_once or (len(flag) > 1 and not holding):  # a second Ctrl-C: stop now
            raise KeyboardInterrupt

    handler.eps_cosim_noted = flag
    previous, inherited = {}, []
    for number, defaults in ((signal.SIGINT, (signal.default_int_handler,)),
                             (signal.SIGTERM, (signal.SIG_DFL, signal.default_int_handler))):
        current = signal.getsignal(number)
        noted = getattr(current, "eps_cosim_noted", None)
        if current in defaults or noted is not None:
            previous[number] = current
            signal.signal(number, handler)
            if noted and not any(noted is other for other in inherited):  # taken over: acted on here
                inherited.append(noted)
                flag.extend(noted)
                del noted[:]
    return previous


class signals_deferred:
    """SIGINT and SIGTERM, where Python's defaults handle them, only noted while the block runs.

    For work that must not be cut, e.g. a run's results put together after its steps (two quick
    Ctrl-Cs lost them all). ``with signals_deferred() as noted:``; ``noted`` is not empty when one
    came, for the caller to act on once the work is done.  A master's run inside the block takes
    the signals over for its steps (a Ctrl-C noted before them stops them at once), and
    :class:`signals_raising` for what may be cut.
    """

    def __enter__(self):
        self.noted = []
        self.previous = _catch_signals(self.noted, holding=(True,))
        return self.noted

    def __exit__(self, *exc):
        _restore_signals(self.previous)
        return False


class signals_raising:
    """Within the block, SIGINT and SIGTERM raise KeyboardInterrupt at once, also inside a
    :class:`signals_deferred` block; one the deferral had noted already raises as the block begins.

    For optional work inside a deferral that a Ctrl-C may cut, e.g. a run's figure.
    """

    def __enter__(self):
        self.noted = []
        self.previous = _catch_signals(self.noted, at_once=True)
        if self.noted:  # noted before: the user has asked to stop
            _restore_signals(self.previous)
            raise KeyboardInterrupt
        return self

    def __exit__(self, *exc):
        _restore_signals(self.previous)
        return False


def _pass_on(noted, previous):
    """Signals ``noted`` that did not stop the steps, for the caller's deferral (if the handler
    being put back is one) to act on."""
    outer = next((getattr(handler, "eps_cosim_noted", None) for handler in previous.values()), None)
    if outer is not None and outer is not noted:
        outer.extend(noted)


def _restore_signals(previous):
    if previous:
        import signal

        for number, handler in previous.items():
            signal.signal(number, handler)
