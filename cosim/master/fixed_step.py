"""A fixed-step co-simulation master for FMUs and plain-Python cores.

Components (:mod:`cosim.hosting.components`) are connected by name, ``"instance.variable ->
instance.variable"``; every connection and every unconnected input is checked before anything
runs.  Each communication step of size ``h`` from ``t``, as fmpy's ``simulateCS`` or libcosim's
``fixed_step_algorithm::do_step``: every component sets its inputs, steps and reads its outputs;
then the signals are checked (divergence) and the row is recorded.

* **Gauss-Seidel** (default): the components step one after another in the given order, each
  taking its inputs from the outputs as they are at that moment (for the EPS loop driver, tire,
  controller, plant: the plant steps with its neighbours' new outputs, no extra step of delay).
* **Jacobi**: every component takes its inputs from the outputs at ``t``.

Recording (:mod:`cosim.master.recording`) and Ctrl-C (:mod:`cosim.master.signals`) are kept apart from the
steps.  When every component is a native FMU the same steps run in C
(:mod:`cosim.hosting.native_loop`), with the same results bit for bit.
"""

import functools
import math
import time
from array import array
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cosim.base.errors import ConfigurationError
from cosim.hosting.components import ComponentError
from cosim.master.recording import (  # noqa: F401  (re-exported: the run's file formats and errors)
    FORMATS,
    KEEP_VALUES,
    PREVIEW_BUCKETS,
    Recorder,
    RecordingError,
    Tracer,
    _mat_name,
    check_format,
    read_result,
    result_format,
)
from cosim.master.signals import catch_signals, pass_on, restore_signals, signals_deferred, signals_raising  # noqa: F401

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
    "step_count_problem",
]

ALGORITHMS = ("gauss-seidel", "jacobi")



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
        themselves when they are few).  The buckets are a power of two rows,
        as few as fit the rows recorded (not those planned) in
        ``PREVIEW_BUCKETS`` buckets.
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


@dataclass
class StepPlan:
    """A run's steps as the loops take them (the Python one here, the C one of native FMUs).

    ``parts``: per component in stepping order, ``(instance, component, input_names,
    input_slots, output_names, offset)``: its inputs come from ``values[slot]``, its outputs go
    to ``values[offset:offset + len(output_names)]``.  After each step the ``traced_slots`` go
    to ``traced``; the signals are checked (non-finite, ``watched``: ``(name, slot, limit)``);
    every ``every`` steps and at the last a row, ``t + h`` and ``values[slot]`` for
    ``record_slots`` (all of ``values`` when None), goes to ``rows``.
    """

    parts: list
    jacobi: bool
    values: array
    start_time: float
    stop_time: float
    step: float
    n_steps: int
    every: int
    record_slots: list | None
    watched: list
    traced_slots: list
    rows: array
    traced: array
    failed_at: list = field(default_factory=lambda: [None])

    @property
    def width(self):
        return 1 + (len(self.values) if self.record_slots is None else len(self.record_slots))


def python_loop(plan):
    """``advance(first, last)``: take steps ``first`` to ``last - 1`` of ``plan``.

    Returns None, or ``(i, None)`` when step ``i`` left a signal non-finite, or ``(i, k)`` when
    it took ``plan.watched[k]`` over its limit.  When a step raises, the exception goes on,
    ``plan.failed_at[0]`` is the step's index and ``rows`` and ``traced`` hold what the steps
    before it appended.
    """
    values, rows, traced, failed_at = plan.values, plan.rows, plan.traced, plan.failed_at
    # Jacobi: every component reads its inputs from the signals as they were at t.
    held = array("d", values) if plan.jacobi else None
    stages = [(component.stage(names, slots, values, outputs, offset, inputs=held), component.raise_stage_failure)
              for _, component, names, slots, outputs, offset in plan.parts]
    start_time, stop_time, step, every = plan.start_time, plan.stop_time, plan.step, plan.every
    final = plan.n_steps - 1
    traced_slots, record_slots, watched = plan.traced_slots, plan.record_slots, plan.watched
    limits = [(k, slot, limit) for k, (_, slot, limit) in enumerate(watched)]
    rows_append, rows_extend, traced_append = rows.append, rows.extend, traced.append
    width = plan.width

    def advance(first, last):
        done = first
        rows_before, traced_before = len(rows), len(traced)
        try:
            for i in range(first, last):
                t = start_time + i * step
                h = step if i < final else stop_time - t
                if held is not None:
                    held[:] = values
                for stage, failed in stages:  # set inputs, step, read outputs
                    status = stage(t, h)
                    if status:
                        failed(stage, status, t, h)
                for slot in traced_slots:
                    traced_append(values[slot])
                total = sum(values)
                if total - total != 0.0:  # NaN or inf somewhere; cheaper than isfinite per value
                    return i, None
                for k, slot, limit in limits:
                    if abs(values[slot]) > limit:
                        return i, k
                if (i + 1) % every == 0 or i == final:
                    rows_append(t + h)
                    rows_extend(values if record_slots is None else [values[slot] for slot in record_slots])
                done = i + 1
        except BaseException:
            failed_at[0] = done
            # What the steps first .. done - 1 appended and no more (a second Ctrl-C may land anywhere).
            del traced[traced_before + (done - first) * len(traced_slots):]
            recorded = sum(1 for k in range(first, done) if (k + 1) % every == 0 or k == final)
            del rows[rows_before + recorded * width:]
            raise
        return None
    return advance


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
    loop : str or None
        Which loop took the last run's steps: ``"python"``, or ``"c"`` (every component a native FMU).

    Raises
    ------
    ConfigurationError
        Listing every unknown name, wrong causality or type, and unconnected
        input, with what exists.
    """

    loop = None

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
            the run goes (e.g. a :class:`cosim.scenarios.metrics.VibrationIndexStream`).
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
        limits = dict(limits or {})
        trace_to = dict(trace_to or {})
        record = list(record)
        self._check_run(record + list(limits) + list(trace_to))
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
        tracer = Tracer(traced_names, trace_to, n_steps, keep)
        watched = [(text, slots[text], float(limit)) for text, limit in limits.items()]
        plan = StepPlan(self._parts(slots, readers), self.algorithm == "jacobi", values, float(start_time),
                        float(stop_time), float(step), n_steps, every, None if whole else record_slots, watched,
                        [slots[text] for text in traced_names], recorder.rows, tracer.buffer)

        def store_row(t):
            recorder.rows.append(t)
            recorder.rows.extend(values if whole else [values[slot] for slot in record_slots])

        advance = self._start(plan, readers, values, recorder)
        store_row(start_time)
        tracer.buffer.extend(values[slot] for slot in plan.traced_slots)
        end = functools.partial(step_end, start_time, stop_time, step, n_steps)
        # Ctrl-C and SIGTERM set a flag that is read between blocks of steps (cosim.master.signals).
        interrupted, holding = [], [True]
        previous_handlers = catch_signals(interrupted, holding)
        try:
            taken = 0
            try:
                status, reason, diverged_at, taken = self._take_steps(
                    advance, plan, end, slots, store_row, recorder, tracer, progress, interrupted, holding)
            finally:
                holding.append(True)  # the steps are over: a Ctrl-C now must not cut the writing of their rows
                self._end(recorder, tracer, taken)
            result = self._run_result(status, reason, diverged_at, taken, recorder, tracer, progress, end,
                                      start_time, stop_time, step, n_steps, wall_start)
            if interrupted and result.status != "interrupted":  # it came after the last steps
                pass_on(interrupted, previous_handlers)
            return result
        finally:
            restore_signals(previous_handlers)  # a signal held until now is the caller's no more


    def _start(self, plan, readers, values, recorder):
        """Read the first outputs, choose the loop (the C one when every component is a native FMU) and
        open the result file; returns the loop's ``advance``.  A failure ends the components."""
        try:
            for instance, (names_read, offset) in readers.items():
                self.components[instance].output_reader(names_read, values, offset)()
            from cosim.hosting.native_loop import native_loop

            advance = native_loop(plan)
            self.loop = "python" if advance is None else "c"
            advance = advance or python_loop(plan)
            recorder.open()
        except Exception as error:  # e.g. an FMU output that is not Real, fmi2GetReal failing, no file
            for component in self.components.values():
                component.terminate()
            raise ConfigurationError(str(error) if isinstance(error, (ComponentError, RecordingError))
                                     else f"{type(error).__name__}: {error}") from None
        return advance

    def _end(self, recorder, tracer, taken):
        """After the steps: end the components, write the last rows (a file that cannot take them has
        its error kept), close the file, pass on the traces of the ``taken`` steps."""
        for instance in self.order:
            self.components[instance].terminate()
        if recorder.error is None:
            try:
                recorder.flush()
            except RecordingError:
                pass
        recorder.close()
        tracer.flush(upto=taken + 1)

    def _check_run(self, names):
        """Refuse a second run of the same components, and any recorded, watched or traced name that is
        not an output."""
        spent = [name for name, component in self.components.items() if component.freed]
        if spent:
            raise ConfigurationError(f"{', '.join(spent)}: freed when an earlier run ended; a master runs "
                                     "once: make a new one (e.g. cosim.scenarios.runner.build_master) for each run")
        for text in names:
            instance, name = _split_name(text, "recorded variable")
            self._variable(instance, name, ("output",), f"recorded variable {text!r}")

    def _parts(self, slots, readers):
        """Per instance in stepping order: ``(name, component, inputs fed, their slots, outputs read,
        their first slot)``, what :class:`StepPlan` steps."""
        parts = []
        for instance in self.order:
            fed = [c for c in self.connections if c.target == instance]
            outputs, offset = readers.get(instance, ((), 0))
            parts.append((instance, self.components[instance], [c.input for c in fed],
                          [slots[f"{c.source}.{c.output}"] for c in fed], list(outputs), offset))
        return parts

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

    def _take_steps(self, advance, plan, end, slots, store_row, recorder, tracer, progress, interrupted, holding):
        """Run the steps in blocks to the end or the first event; ``(status, reason, diverged_at, taken)``.

        Between blocks: Ctrl-C/SIGTERM (``interrupted``), and every 2000 steps the
        recorder's and the tracer's flush and the progress callback.  ``holding``
        (the signal handler's, see :func:`cosim.master.signals.catch_signals`) is empty while a block
        of steps is taken, and only then does a second signal raise at once.
        """
        start_time, step, n_steps, values, watched = plan.start_time, plan.step, plan.n_steps, plan.values, plan.watched
        failed_at = plan.failed_at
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


def step_count_problem(stop_time, step, start_time=0.0):
    """Why ``(stop_time - start_time) / step`` steps cannot be run, or ``None`` when they can.

    More than :data:`cosim.master.fixed_step.MAX_STEPS` steps (the master's own limit), or a
    count that is not finite, is refused.
    """
    try:
        steps = (float(stop_time) - float(start_time)) / float(step)
    except (ZeroDivisionError, OverflowError):
        steps = math.inf
    if not steps <= MAX_STEPS:
        return (f"{stop_time:g} s in steps of {step:g} s would be {steps:.3g} steps; at most {MAX_STEPS:.0e} "
                "are allowed")
    return None
