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
import math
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
    """Appends rows to an fmpy-compatible CSV as the run goes.

    ``rows`` is a flat buffer of rows of ``width`` values, of which
    ``columns`` are written, under ``names``.
    """

    def __init__(self, path, names, width, columns):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.file = open(self.path, "w", newline="")
        self.file.write(",".join(f'"{name}"' for name in names) + "\n")
        self.width, self.columns = width, columns
        self.written = 0

    def append(self, rows):
        """Write the rows of ``rows`` not yet written."""
        width = self.width
        upto = len(rows) // width
        if upto > self.written:
            block = np.frombuffer(rows, dtype=float)[self.written * width:upto * width].reshape(-1, width)
            np.savetxt(self.file, block[:, self.columns], fmt="%.17g", delimiter=",")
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
        spent = [name for name, component in self.components.items() if component.freed]
        if spent:
            raise ConfigurationError(f"{', '.join(spent)}: freed when an earlier run ended; a master runs "
                                     "once: make a new one (e.g. cosim.scenarios.build_master) for each run")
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
        readers = {}
        n_values = 0
        for instance in self.order:
            component = self.components[instance]
            names = [n for n in component.variables if n in set(needed[instance])]
            if not names:
                continue
            for i, name in enumerate(names):
                slots[f"{instance}.{name}"] = n_values + i
            readers[instance] = (names, n_values)
            n_values += len(names)
        # A flat array of doubles: FMUs write their outputs straight into it,
        # and a recorded row is a copy of all of it, one memcpy.
        values = array("d", bytes(8 * n_values))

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

        # Rows and traces grow in flat array('d') buffers, where a numpy row
        # assignment would cost microseconds.  A row is the time and the
        # recorded signals; when they are most of the signals, it is the time
        # and all of them (one memcpy instead of a tuple), and the recorded
        # columns are picked when the rows are written out.
        names = ["time"] + record
        record_slots = [slots[text] for text in record]
        whole = bool(record) and n_values <= 2 * len(set(record_slots))
        width = 1 + (n_values if whole else len(record_slots))
        columns = [0] + ([1 + slot for slot in record_slots] if whole else list(range(1, width)))
        rows = array("d")
        watched = [(text, slots[text], float(limit)) for text, limit in limits.items()]
        traced = array("d")

        def store_row(t):
            rows.append(t)
            rows.extend(values if whole else [values[slot] for slot in record_slots])

        failed_at = [None]
        try:
            for instance, (names_read, offset) in readers.items():
                self.components[instance].output_reader(names_read, values, offset)()
            loop_arguments = (values, slots, readers, start_time, stop_time, step, n_steps, every,
                              None if whole else record_slots, watched, rows, traced, failed_at)
            # Every component a native FMU: the same loop in C (cosim/fmi/native/loop.py).
            from .fmi.native.loop import native_advance

            compiled = native_advance(self, *loop_arguments) or self._compile_loop(*loop_arguments)
            advance, self.loop_source = compiled
        except Exception as error:  # e.g. an FMU output that is not Real, or fmi2GetReal failing
            for component in self.components.values():
                component.terminate()
            raise ConfigurationError(str(error) if isinstance(error, ComponentError)
                                     else f"{type(error).__name__}: {error}") from None

        writer = _CsvWriter(csv_path, names, width, columns) if csv_path is not None else None
        store_row(start_time)
        if watched:
            traced.extend(values[slot] for _, slot, _ in watched)
        status, reason, diverged_at = "completed", None, None
        taken = 0
        chunk, block = 2000, 100
        isfinite = math.isfinite
        # Ctrl-C sets a flag that the loop reads between blocks of steps: a
        # KeyboardInterrupt raised inside an FMU's Python code would make
        # pythonfmu report fmi2Fatal.
        interrupted = []
        previous_handler = _catch_sigint(interrupted)
        try:
            while taken < n_steps:
                last = min(n_steps, taken + block)
                event = advance(taken, last)
                if event is not None:
                    i, watch = event
                    taken = i + 1
                    t = start_time + i * step
                    h = step if i < n_steps - 1 else stop_time - t
                    status, diverged_at = "diverged", t + h
                    if watch is None:
                        bad = [text for text, slot in slots.items() if not isfinite(values[slot])]
                        reason = f"{', '.join(bad)} not finite at t = {t + h:.6g} s"
                    else:
                        text, slot, limit = watched[watch]
                        reason = f"|{text}| = {abs(values[slot]):.4g} exceeds {limit:g} at t = {t + h:.6g} s"
                    store_row(t + h)
                    break
                taken = last
                if interrupted:
                    raise KeyboardInterrupt
                if taken % chunk == 0:
                    if writer is not None:
                        writer.append(rows)
                    if progress is not None:
                        progress(taken / n_steps)
        except ComponentError as error:
            taken = failed_at[0] if failed_at[0] is not None else taken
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
            taken = failed_at[0] if failed_at[0] is not None else taken
            status, reason = "interrupted", f"interrupted at t = {start_time + taken * step:.6g} s"
        except Exception as error:  # a core or a callback raised: the run failed, its results stay
            taken = failed_at[0] if failed_at[0] is not None else taken
            status, reason = "failed", (f"{type(error).__name__} at t = {start_time + taken * step:.6g} s: "
                                        f"{error}")
        finally:
            _restore_sigint(previous_handler)
            if writer is not None:
                writer.append(rows)
                writer.close()
            for instance in self.order:
                self.components[instance].terminate()
        if progress is not None:
            progress(1.0 if status == "completed" else taken / n_steps)

        table = np.frombuffer(rows, dtype=float).reshape(-1, width)
        data = np.empty(len(table), dtype=[(name, "f8") for name in names])
        for name, column in zip(names, columns):
            data[name] = table[:, column]
        times = start_time + np.arange(taken + 1) * step
        times[-1] = min(times[-1], stop_time)
        trace = np.array(traced).reshape(-1, max(1, len(watched)))
        traces = {text: (times, trace[:taken + 1, j].copy()) for j, (text, _, _) in enumerate(watched)}
        return RunResult(data=data, status=status, stop_time=stop_time, step=step, steps=taken,
                         wall_time_s=time.perf_counter() - wall_start, algorithm=self.algorithm,
                         diverged_at=diverged_at, reason=reason, traces=traces,
                         csv_path=Path(csv_path) if csv_path is not None else None)

    def _compile_loop(self, values, slots, readers, start_time, stop_time, step, n_steps, every,
                      record_slots, watched, rows, traced, failed_at):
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
        when it took ``watched[k]`` over its limit.  When a step raises, the
        exception goes on, and ``failed_at[0]`` is the step's index.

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
        if len(watched) == 1:
            loop.append(f"traced_append(values[{watched[0][1]}])")
        elif watched:
            loop.append(f"traced_extend(({', '.join(f'values[{slot}]' for _, slot, _ in watched)},))")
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
        parameters = ", ".join(f"{name}={name}" for name in namespace)
        source = "\n".join(
            [f"def advance(first, last, *, {parameters}):",
             "    i = first",
             "    try:",
             "        for i in range(first, last):"]
            + ["            " + line for line in loop]
            + ["    except BaseException:",
               "        failed_at[0] = i",
               "        raise",
               "    return None", ""])
        scope = dict(namespace)
        exec(compile(source, "<cosim.master loop>", "exec"), scope)
        # Taken out of its own globals: else the function and its scope form a
        # cycle that keeps the run's buffers alive until the garbage collector runs.
        return scope.pop("advance"), source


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
