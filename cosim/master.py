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
"""

import math
import operator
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
    "ALGORITHMS",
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


@dataclass
class RunResult:
    """What a run produced.

    Attributes
    ----------
    data : numpy structured array
        ``time`` and each recorded variable (``"instance.variable"``), at the
        output interval, up to where the run stopped.
    status : {"completed", "diverged", "failed", "interrupted"}
    diverged_at : float or None
        Time of the step at which divergence was detected.
    reason : str or None
        Why the run stopped early.
    traces : dict
        Full-rate (every communication step) trace of each watched variable,
        ``{"instance.variable": (time, values)}``, for the metrics.
    """

    data: np.ndarray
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

    @property
    def diverged(self):
        return self.status == "diverged"

    @property
    def completed(self):
        return self.status == "completed"


class _CsvWriter:
    """Appends rows to an fmpy-compatible CSV as the run goes."""

    def __init__(self, path, names):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.file = open(self.path, "w", newline="")
        self.file.write(",".join(f'"{name}"' for name in names) + "\n")
        self.written = 0

    def append(self, rows, width):
        """Write the rows of the flat buffer ``rows`` not yet written."""
        upto = len(rows) // width
        if upto > self.written:
            block = np.array(rows[self.written * width:upto * width]).reshape(-1, width)
            np.savetxt(self.file, block, fmt="%.17g", delimiter=",")
            self.file.flush()
            self.written = upto

    def close(self):
        self.file.close()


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

    Raises
    ------
    ConfigurationError
        Listing every unknown name, wrong causality or type, and unconnected
        input, with what exists.
    """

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
            csv_path=None, progress=None):
        """Initialise the components and run from ``start_time`` to ``stop_time``.

        Parameters
        ----------
        stop_time, step, start_time : float
            In seconds; the last step is shortened to land on ``stop_time``.
        record : sequence of str
            ``"instance.output"`` names to record.
        output_interval : float, optional
            Recording interval, a multiple of ``step`` (default: every step).
        limits : dict, optional
            ``{"instance.output": limit}``: the run diverges when the absolute
            value exceeds the limit.  Watched outputs are also traced at every
            step, whatever the output interval.
        csv_path : path-like, optional
            Write the recording there as the run goes (fmpy ``read_csv`` format).
        progress : callable, optional
            ``progress(fraction_done)``, called about every 2000 steps and at the end.

        Returns
        -------
        RunResult
            Also when the run diverges, fails or is interrupted: then with
            what was recorded so far (and written to ``csv_path``).
        """
        if not (step > 0.0 and math.isfinite(step)):
            raise ConfigurationError(f"step {step!r} must be a finite number > 0 (s)")
        if not (stop_time > start_time and math.isfinite(stop_time)):
            raise ConfigurationError(f"stop time {stop_time!r} must be finite and after the start time {start_time!r}")
        limits = dict(limits or {})
        record = list(record)
        for text in record + list(limits):
            instance, name = _split_name(text, "recorded variable")
            self._variable(instance, name, ("output",), f"recorded variable {text!r}")
        every = 1 if output_interval is None else max(1, round(output_interval / step))
        n_steps = max(1, math.ceil((stop_time - start_time) / step - 1e-9))

        # One slot per output anybody reads: contiguous per component.
        needed = {instance: [] for instance in self.components}
        for connection in self.connections:
            needed[connection.source].append(connection.output)
        for text in record + list(limits):
            instance, name = text.split(".", 1)
            needed[instance].append(name)
        slots = {}
        values = []
        readers = {}
        for instance in self.order:
            component = self.components[instance]
            names = [n for n in component.variables if n in set(needed[instance])]
            if not names:
                continue
            offset = len(values)
            for i, name in enumerate(names):
                slots[f"{instance}.{name}"] = offset + i
            values.extend([0.0] * len(names))
            readers[instance] = (names, offset)

        wall_start = time.perf_counter()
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

        read = {instance: self.components[instance].output_reader(names, values, offset)
                for instance, (names, offset) in readers.items()}
        for reader in read.values():
            reader()
        # Per component: the inputs it is fed and the slots they come from.
        feeds = {}
        for instance in self.order:
            mine = [c for c in self.connections if c.target == instance]
            feeds[instance] = ([c.input for c in mine], [slots[f"{c.source}.{c.output}"] for c in mine])

        gauss_seidel = self.algorithm == "gauss-seidel"
        if gauss_seidel:
            # One closure per component does its inputs, step and outputs.
            advances = []
            for instance in self.order:
                (inputs, sources), (outputs, offset) = feeds[instance], readers.get(instance, ((), 0))
                advances.append((self.components[instance].stage(inputs, sources, values, outputs, offset),
                                 instance))
        else:
            stages = []
            for instance in self.order:
                component, (inputs, sources) = self.components[instance], feeds[instance]
                writer = component.input_writer(inputs, values, sources) if inputs else None
                stages.append((writer, component.bind_step(), read.get(instance), instance))

        # Rows and traces grow in flat array('d') buffers: appending a tuple of
        # floats is one C call, where a numpy row assignment costs microseconds.
        names = ["time"] + record
        width = len(names)
        rows = array("d")
        record_get = operator.itemgetter(*[slots[text] for text in record]) if record else None
        single = len(record) == 1
        watched = [(text, slots[text], float(limit)) for text, limit in limits.items()]
        traced = array("d")
        trace_get = operator.itemgetter(*[slot for _, slot, _ in watched]) if watched else None
        single_watch = len(watched) == 1

        def store_row(t):
            rows.append(t)
            if record_get is not None:
                if single:
                    rows.append(record_get(values))
                else:
                    rows.extend(record_get(values))

        trace_add = traced.append if single_watch else traced.extend
        rows_append = rows.append
        row_add = rows.append if single else rows.extend

        def store_trace():
            if watched:
                trace_add(trace_get(values))

        writer = _CsvWriter(csv_path, names) if csv_path is not None else None
        store_row(start_time)
        store_trace()
        status, reason, diverged_at = "completed", None, None
        taken = 0
        chunk = 2000
        isfinite = math.isfinite
        # Ctrl-C sets a flag that the loop reads between steps: a KeyboardInterrupt
        # raised inside an FMU's Python code would make pythonfmu report fmi2Fatal.
        interrupted = []
        previous_handler = _catch_sigint(interrupted)
        try:
            for i in range(n_steps):
                t = start_time + i * step
                h = step if i < n_steps - 1 else stop_time - t
                if gauss_seidel:
                    for advance, instance in advances:
                        code = advance(t, h)
                        if code:
                            raise ComponentError(self.components[instance].step_failure(code, t, h))
                else:
                    for write_inputs, _, _, _ in stages:
                        if write_inputs is not None:
                            write_inputs()
                    for _, step_function, _, instance in stages:
                        code = step_function(t, h)
                        if code and code > 1:
                            raise ComponentError(self.components[instance].step_failure(code, t, h))
                    for _, _, read_outputs, _ in stages:
                        if read_outputs is not None:
                            read_outputs()
                taken = i + 1
                if watched:
                    trace_add(trace_get(values))
                total = sum(values)
                if total - total != 0.0:  # NaN or inf somewhere; cheaper than isfinite per value
                    bad = [text for text, slot in slots.items() if not isfinite(values[slot])]
                    status, diverged_at = "diverged", t + h
                    reason = f"{', '.join(bad)} not finite at t = {t + h:.6g} s"
                    store_row(t + h)
                    break
                exceeded = None
                for watch in watched:
                    if abs(values[watch[1]]) > watch[2]:
                        exceeded = watch
                        break
                if exceeded is not None:
                    text, slot, limit = exceeded
                    status, diverged_at = "diverged", t + h
                    reason = f"|{text}| = {abs(values[slot]):.4g} exceeds {limit:g} at t = {t + h:.6g} s"
                    store_row(t + h)
                    break
                if every == 1:
                    rows_append(t + h)
                    if record_get is not None:
                        row_add(record_get(values))
                elif taken % every == 0 or taken == n_steps:
                    store_row(t + h)
                if taken % 64 == 0 and interrupted:
                    raise KeyboardInterrupt
                if taken % chunk == 0:
                    if writer is not None:
                        writer.append(rows, width)
                    if progress is not None:
                        progress(taken / n_steps)
        except ComponentError as error:
            status, reason = "failed", str(error)
            bad = [text for text, slot in slots.items() if not isfinite(values[slot])]
            if bad:
                # A component refused a non-finite input that another produced
                # earlier in this step: the loop diverged, nothing failed.
                t = start_time + taken * step
                h = step if taken < n_steps - 1 else stop_time - t
                taken += 1  # the step that produced it, as when the check after a step finds it
                status, diverged_at = "diverged", t + h
                reason = f"{', '.join(bad)} not finite at t = {t + h:.6g} s ({error})"
                store_row(t + h)
        except KeyboardInterrupt:
            status, reason = "interrupted", f"interrupted at t = {start_time + taken * step:.6g} s"
        except Exception as error:  # a core or a callback raised: the run failed, its results stay
            status, reason = "failed", (f"{type(error).__name__} at t = {start_time + taken * step:.6g} s: "
                                        f"{error}")
        finally:
            _restore_sigint(previous_handler)
            if writer is not None:
                writer.append(rows, width)
                writer.close()
            for instance in self.order:
                self.components[instance].terminate()
        if progress is not None:
            progress(1.0 if status == "completed" else taken / n_steps)

        table = np.array(rows).reshape(-1, width)
        data = np.empty(len(table), dtype=[(name, "f8") for name in names])
        for j, name in enumerate(names):
            data[name] = table[:, j]
        times = start_time + np.arange(taken + 1) * step
        times[-1] = min(times[-1], stop_time)
        trace = np.array(traced).reshape(-1, max(1, len(watched)))
        traces = {text: (times, trace[:taken + 1, j].copy()) for j, (text, _, _) in enumerate(watched)}
        return RunResult(data=data, status=status, stop_time=stop_time, step=step, steps=taken,
                         wall_time_s=time.perf_counter() - wall_start, algorithm=self.algorithm,
                         diverged_at=diverged_at, reason=reason, traces=traces,
                         csv_path=Path(csv_path) if csv_path is not None else None)


def _catch_sigint(flag):
    """Make SIGINT append to ``flag`` instead of raising; return the previous handler (or None)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None
    previous = signal.getsignal(signal.SIGINT)
    if previous is not signal.default_int_handler:
        return None  # somebody else handles Ctrl-C: leave it alone

    def handler(signum, frame):
        if flag:  # a second Ctrl-C: stop now
            raise KeyboardInterrupt
        flag.append(True)

    signal.signal(signal.SIGINT, handler)
    return previous


def _restore_sigint(previous):
    if previous is not None:
        import signal

        signal.signal(signal.SIGINT, previous)
