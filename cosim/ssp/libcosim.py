"""Run an SSP with libcosim (PyPI ``libcosimpy``), the Open Simulation Platform's engine.

By default in a child process (``python -m cosim.ssp libcosim ...``), so
that a crash of libcosim or of an FMU is an error, not a dead caller.
"""

import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from cosim.base.errors import ConfigurationError
from cosim.ssp.ssd import read_ssp


class LibcosimError(RuntimeError):
    """libcosim is missing, could not load the SSP, failed, or crashed."""


def _import_libcosim():
    try:
        from libcosimpy.CosimExecution import CosimExecution  # noqa: F401
    except ImportError as error:
        raise LibcosimError(
            f"libcosim is not available ({error}): install libcosimpy, e.g. pip install libcosimpy "
            "(it comes with eps-cosim's test extra: pip install -e '.[test]')") from None


def run_ssp_with_libcosim(path, step=None, stop_time=None, record=("plant.tau_s",), isolate=True, timeout=None):
    """Run an SSP with libcosim (the Open Simulation Platform's engine) and return the recorded outputs.

    libcosim (its ``fixed_step_algorithm``) sets the bound values in the
    instantiated state, then, in initialisation mode, transfers outputs to
    inputs a few times, leaves initialisation mode and transfers once more.
    Each step is Jacobi: every component gets the inputs transferred after
    the previous step (the outputs at ``t``), all step over ``[t, t+h]`` (in
    a thread pool), then every output is read and transferred.  That is
    exactly our master's ``algorithm="jacobi"``.  Its clock counts integer
    nanoseconds: the FMUs get ``t = k*h_ns/1e9`` and ``h = t_(k+1) - t_k``
    as doubles, which differ from a floating-point master's ``k*h`` and
    ``h`` by an ulp now and then; that is the only difference (fed these
    times, our Jacobi master reproduces libcosim bit for bit).

    Parameters
    ----------
    path : path-like
        A ``.ssp`` archive (or a folder with ``SystemStructure.ssd``).
    step : float, optional
        Communication step, s; a whole number of nanoseconds.  Default: the
        file's (libcosim then reads it from the OSP annotation itself).
    stop_time : float, optional
        Default: the DefaultExperiment's; a whole number of steps after its start.
    record : sequence of str
        ``"instance.output"`` Real outputs to record at every step.
    isolate : bool
        Run libcosim in a child Python process (default), so that a crash
        of libcosim or of an FMU raises :class:`LibcosimError` instead of
        killing the caller.  (pythonfmu 0.7.0's fmi2Instantiate segfaults
        when the FMU's slave script is missing, in any importer;
        :func:`read_ssp` checks for that case.)  ``False`` runs libcosim in
        this process: its worker threads then call the Python FMUs, which
        take this interpreter's GIL in turn.
    timeout : float, optional
        Seconds, with ``isolate``.

    Returns
    -------
    numpy structured array
        ``time`` (libcosim's time points, s) and each recorded output, one
        row per step from the start time (after initialisation) on.

    Raises
    ------
    LibcosimError
        libcosimpy is not installed, libcosim rejected the SSP, a step
        failed, or the child process crashed or timed out.
    ConfigurationError
        For a malformed SSP, an unknown recorded variable, or no step or
        stop time.
    """
    _import_libcosim()
    path = Path(path).resolve()
    record = list(record)
    if path.is_file() and path.suffix.lower() not in (".ssp", ".ssd"):
        raise ConfigurationError(f"{path}: libcosim reads an SSP archive only when its name ends in .ssp")
    system = read_ssp(path)
    try:
        file_step = system.step
        stop_time = system.stop_time if stop_time is None else float(stop_time)
        chosen_step = file_step if step is None else float(step)
        start_time = system.start_time
        if stop_time is None:
            raise ConfigurationError(f"{path}: no stopTime in ssd:DefaultExperiment; give a stop time")
        if chosen_step is None:
            raise ConfigurationError(f"{path}: no osp:FixedStepAlgorithm baseStepSize; give a step")
        references = []
        for text in record:
            instance, _, name = text.partition(".")
            component = system.components.get(instance)
            var = component.variables.get(name) if component is not None else None
            if var is None or var.causality != "output" or var.type != "Real":
                raise ConfigurationError(f"recorded variable {text!r} is not a Real output of the SSP's components")
            references.append((instance, var.valueReference))
    finally:
        system.close()
    step_ns = round(chosen_step * 1e9)
    if step_ns < 1 or abs(step_ns - chosen_step * 1e9) > 1e-6 * max(1.0, chosen_step * 1e9):
        raise ConfigurationError(f"step {chosen_step!r} s is not a whole number of nanoseconds (libcosim's time unit)")
    start_ns = round(start_time * 1e9)
    span = stop_time - start_time
    n_steps = round(span / chosen_step)
    if n_steps < 1 or abs(n_steps * chosen_step - span) > 1e-9 * max(1.0, span):
        raise ConfigurationError(f"stop time {stop_time!r} s is not a whole number of {chosen_step!r} s steps after "
                                 f"{start_time!r} s (libcosim takes whole steps)")
    if not isolate:
        return _libcosim_run(path, None if step is None else step_ns, start_ns + n_steps * step_ns, n_steps,
                             record, references)
    return _libcosim_in_child(path, step, stop_time, record, timeout)


def _libcosim_run(path, step_ns, stop_ns, n_steps, record, references):
    import ctypes

    from libcosimpy._internal import get_last_error_message, libcosimc, wrap_function
    from libcosimpy.CosimEnums import CosimVariableType
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver

    log_output_level(CosimLogLevel.ERROR)
    try:
        if step_ns is None:
            execution = CosimExecution.from_ssp_file(str(path))
        else:
            execution = CosimExecution.from_ssp_file(str(path), step_size=step_ns)
    except AssertionError:
        message = " ".join(get_last_error_message().split())
        raise LibcosimError(f"libcosim could not load {path}: {message}") from None
    observer = CosimObserver.create_time_series(buffer_size=n_steps + 1)
    if not execution.add_observer(observer):
        raise LibcosimError(f"libcosim: adding an observer failed: {get_last_error_message()}")
    indices = {}
    for (instance, reference), text in zip(references, record):
        index = execution.slave_index_from_instance_name(instance)
        if index is None:
            raise LibcosimError(f"libcosim has no instance {instance!r} in {path}")
        indices[text] = index
        if not observer.start_time_series(index, reference, CosimVariableType.REAL):
            raise LibcosimError(f"libcosim: observing {text} failed: {get_last_error_message()}")
    if not execution.simulate_until(stop_ns):
        raise LibcosimError(f"libcosim: the run failed at t = {execution.status().current_time * 1e-9:.6g} s: "
                            f"{get_last_error_message()}")
    # libcosimpy 0.0.6's time_series_real_samples drops a sample (it trims by counting step
    # numbers equal to 0, which the initial sample has), so call libcosimc directly.
    get_samples = wrap_function(
        lib=libcosimc(), funcname="cosim_observer_slave_get_real_samples",
        argtypes=[ctypes.c_void_p, ctypes.c_int, ctypes.c_uint32, ctypes.c_int64, ctypes.c_size_t,
                  ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_int64), ctypes.POINTER(ctypes.c_int64)],
        restype=ctypes.c_int64)
    count = n_steps + 1
    data = np.zeros(count, dtype=[("time", "f8")] + [(text, "f8") for text in record])
    observer_ptr = ctypes.cast(observer.ptr(), ctypes.c_void_p)
    times_ns = None
    for (instance, reference), text in zip(references, record):
        values = np.zeros(count, dtype=np.float64)
        steps = np.zeros(count, dtype=np.int64)
        times = np.zeros(count, dtype=np.int64)
        got = get_samples(observer_ptr, indices[text], reference, 0, count,
                          values.ctypes.data_as(ctypes.POINTER(ctypes.c_double)),
                          steps.ctypes.data_as(ctypes.POINTER(ctypes.c_int64)),
                          times.ctypes.data_as(ctypes.POINTER(ctypes.c_int64)))
        if got != count or not np.array_equal(steps, np.arange(count)):
            raise LibcosimError(f"libcosim returned {got} samples of {text}, expected {count} (steps 0..{n_steps})")
        if times_ns is None:
            times_ns = times
        data[text] = values
    data["time"] = times_ns.astype(np.float64) / 1e9 if times_ns is not None else 0.0
    del execution, observer
    return data


#: Prefix of the line in which the child process reports its error.
_CHILD_ERROR = "eps-cosim-libcosim-error: "


def _child_command(path, out, step, stop_time, record):
    """The child process that runs libcosim for :func:`run_ssp_with_libcosim` (``isolate=True``)."""
    command = [sys.executable, "-m", "cosim.ssp", "libcosim", str(path), str(out), "--stop-time", repr(stop_time)]
    if step is not None:
        command += ["--step", repr(float(step))]
    for text in record:
        command += ["--record", text]
    return command


def _libcosim_in_child(path, step, stop_time, record, timeout):
    with tempfile.TemporaryDirectory(prefix="eps_libcosim_") as tmp:
        out = Path(tmp) / "result.npy"
        command = _child_command(path, out, step, stop_time, record)
        try:
            done = subprocess.run(command, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            raise LibcosimError(f"libcosim did not finish {path} within {timeout:g} s") from None
        if done.returncode == 0 and out.is_file():
            return np.load(out)
        lines = [line.strip() for line in done.stderr.splitlines() if line.strip()]
        reported = [line[len(_CHILD_ERROR):] for line in lines if line.startswith(_CHILD_ERROR)]
        if reported:
            kind, _, message = reported[-1].partition(": ")
            raise (ConfigurationError if kind == "ConfigurationError" else LibcosimError)(message)
        if done.returncode < 0:
            import signal

            try:
                name = signal.Signals(-done.returncode).name
            except ValueError:
                name = f"signal {-done.returncode}"
            tail = f"; its last output: {lines[-1]}" if lines else ""
            raise LibcosimError(f"libcosim crashed ({name}) running {path}{tail}")
        tail = f": {lines[-1]}" if lines else ""
        raise LibcosimError(f"the libcosim process for {path} failed (exit status {done.returncode}){tail}")


def _main(argv=None):
    """``python -m cosim.ssp libcosim SSP OUT.npy [--step S] [--stop-time T] [--record X ...]``."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m cosim.ssp")
    parser.add_argument("mode", choices=["libcosim"])
    parser.add_argument("ssp")
    parser.add_argument("out")
    parser.add_argument("--step", type=float)
    parser.add_argument("--stop-time", type=float)
    parser.add_argument("--record", action="append", default=[])
    args = parser.parse_args(argv)
    try:
        data = run_ssp_with_libcosim(args.ssp, step=args.step, stop_time=args.stop_time,
                                     record=args.record or ["plant.tau_s"], isolate=False)
    except (ConfigurationError, LibcosimError) as error:
        message = " ".join(str(error).split())
        print(f"{_CHILD_ERROR}{type(error).__name__}: {message}", file=sys.stderr)
        return 1
    np.save(args.out, data)
    return 0
