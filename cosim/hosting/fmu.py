"""An FMI 2.0 or FMI 3.0 co-simulation FMU as a component of the master, through fmpy.

:class:`FmuComponent` calls the FMI functions of the FMU's shared
library directly, with value-reference arrays prepared once: fmpy's
convenience wrappers cost microseconds per call.  An FMI 3.0 FMU goes through
fmpy's ``FMU3Slave`` and FMI 3.0's calls; the C helper's Stage and the C loop
call FMI 2.0 functions, so its steps go through ctypes and the Python loop
(with the same results).
"""

import atexit
import ctypes
import operator
import os
import weakref
from array import array
from pathlib import Path

from cosim.hosting import fmi_stage
from cosim.hosting.components import Component, ComponentError, VariableInfo, _overrides

__all__ = ["FmuComponent", "extract_fmu", "fmi2_callbacks"]

_STATUS = ["OK", "Warning", "Discard", "Error", "Fatal", "Pending"]
_FATAL = 4


_extracted = {}  # (path, mtime) -> folder the FMU was unzipped into by this process
_extracted_by = {}  # folder -> the process that made it (a forked child must leave it alone)


def extract_fmu(path):
    """Unzip an FMU once per process (keyed by path and modification time).

    The folders are removed when the process exits (the FMUs' libraries and
    modules stay loaded until then, so not earlier); those of a killed process are
    reclaimed by a later one (:mod:`cosim.base.scratch`).
    """
    import fmpy

    from cosim.base.scratch import make_folder

    path = Path(path).resolve()
    key = (str(path), path.stat().st_mtime_ns)
    folder = _extracted.get(key)
    if folder is None or not Path(folder).is_dir():
        folder = fmpy.extract(str(path), unzipdir=make_folder(f"eps_{path.stem}_"))
        _extracted[key] = folder
        _extracted_by[folder] = os.getpid()
    return folder


@atexit.register
def _remove_extracted():
    from cosim.base.scratch import release

    for folder, pid in _extracted_by.items():
        if pid == os.getpid():
            release(folder)


def missing_slave_script(path):
    """For a pythonfmu FMU whose slave script is missing, the script's path in the archive; else None.

    pythonfmu 0.7.0's fmi2Instantiate crashes the process (in any importer) on
    such an FMU, so importers check before they instantiate.
    """
    import zipfile

    with zipfile.ZipFile(path) as archive:
        names = set(archive.namelist())
        if "resources/slavemodule.txt" not in names:
            return None
        module = archive.read("resources/slavemodule.txt").decode("utf-8", "replace").strip()
    script = f"resources/{module}.py"
    return None if script in names else script


_descriptions = {}  # (path, mtime_ns, size) -> fmpy's model description, read once per process


def _read_description(name, path):
    """fmpy's model description of ``path``, or a ComponentError naming the file and the problem.

    Read once per process and file version (path, modification time, size):
    a sweep or a notebook that makes many instances of one FMU parses it once.
    """
    try:
        stat = path.stat()
        key = (str(path.resolve()), stat.st_mtime_ns, stat.st_size)
    except OSError:
        key = None
    if key is not None and key in _descriptions:
        return _descriptions[key]
    description = _checked_description(name, path)
    if key is not None:
        _descriptions[key] = description
    return description


def _checked_description(name, path):
    import zipfile
    from xml.etree import ElementTree

    from fmpy import read_model_description

    if not path.exists():
        raise ComponentError(f"{name}: FMU file {path} does not exist")
    if path.is_dir():
        raise ComponentError(f"{name}: {path} is a folder; give the .fmu file")
    if not path.is_file():  # a device (/dev/zero) or a pipe: read without end
        raise ComponentError(f"{name}: {path} is not a regular file (a device or a pipe); give the .fmu file")
    if not zipfile.is_zipfile(path):
        raise ComponentError(f"{name}: {path} is not an FMU: not a zip archive")
    try:
        with zipfile.ZipFile(path) as archive:
            archive.getinfo("modelDescription.xml")
    except KeyError:
        raise ComponentError(f"{name}: {path} is not an FMU: the archive has no modelDescription.xml") from None
    except Exception as error:
        raise ComponentError(f"{name}: {path} is not a readable zip archive: {error}") from None
    try:
        with zipfile.ZipFile(path) as archive, archive.open("modelDescription.xml") as xml:
            version = next(ElementTree.iterparse(xml, events=("start",)))[1].get("fmiVersion")
    except Exception as error:
        text = " ".join(str(error).split())
        raise ComponentError(f"{name}: {path} has an unreadable modelDescription.xml: {text}") from None
    if version not in ("2.0", "3.0"):
        raise ComponentError(f"{name}: {path} is an FMI {version or '(no fmiVersion)'} FMU; "
                             "only FMI 2.0 and FMI 3.0 co-simulation FMUs are supported")
    try:
        description = read_model_description(str(path), validate=False)
    except Exception as error:
        text = " ".join(str(error).split())
        raise ComponentError(f"{name}: {path} has an unreadable modelDescription.xml: {text}") from None
    script = missing_slave_script(path)
    if script is not None:
        raise ComponentError(f"{name}: {path} is a pythonfmu FMU without its slave script {script}; "
                             "instantiating it would crash")
    return description


def fmi2_callbacks(log):
    """FMI 2.0 callback functions whose logger appends ``(status, message)`` to the list ``log``.

    Keep the returned object alive as long as the instance: the FMU holds its pointer.
    FMI 2.0 makes the message a printf format; ctypes cannot read the variable
    arguments, so only the one conversion a message without arguments can hold,
    ``%%``, is applied (eps-cosim's FMUs pass their text that way).
    """
    from fmpy import calloc, free
    from fmpy.fmi2 import (
        fmi2CallbackAllocateMemoryTYPE,
        fmi2CallbackFreeMemoryTYPE,
        fmi2CallbackFunctions,
        fmi2CallbackLoggerTYPE,
    )

    def logger(env, instance, status, category, message):
        log.append((status, message.decode("utf-8", "replace").replace("%%", "%")))

    callbacks = fmi2CallbackFunctions()
    callbacks.logger = fmi2CallbackLoggerTYPE(logger)
    callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    return callbacks


#: FMI 3.0's names of the variable types, as FMI 2.0 names them (what the components speak).
_FMI3_TYPES = {"Float64": "Real", "Int32": "Integer", "Boolean": "Boolean", "String": "String"}


#: The FMI functions of a step by FMI version, as the messages name them: get, set, step.
_CALL_NAMES = {"2.0": ("fmi2GetReal", "fmi2SetReal", "fmi2DoStep"),
               "3.0": ("fmi3GetFloat64", "fmi3SetFloat64", "fmi3DoStep")}


class FmuComponent(Component):
    """An FMI 2.0 or FMI 3.0 co-simulation FMU as a component, driven through fmpy.

    An FMI 3.0 FMU is instantiated with ``eventModeUsed`` and
    ``earlyReturnAllowed`` false, gets its start time at
    ``fmi3EnterInitializationMode``, and its variables' types are named as
    FMI 2.0 names them (``Real`` for ``Float64``, ``Integer`` for ``Int32``);
    ``time``, its independent variable, is not among them.

    A master's :meth:`terminate` frees the instance at the end of a run;
    :meth:`reset` instead makes it ready for another run (the sweep's
    workers reuse their instances that way).
    """

    kind = "fmu"

    def __init__(self, name, path):
        self.name = name
        self.path = Path(path)
        description = _read_description(name, self.path)
        #: "2.0" or "3.0"
        self.fmi_version = description.fmiVersion
        self._CALL_NAMES = _CALL_NAMES[self.fmi_version]
        self._PREFIX = "fmi2" if self.fmi_version == "2.0" else "fmi3"
        if description.coSimulation is None:
            raise ComponentError(f"{name}: {self.path} has no co-simulation interface "
                                 f"(model exchange only); an FMI {self.fmi_version} co-simulation FMU is needed")
        self.description = description
        self.model_name = description.modelName
        self.variables = {
            v.name: VariableInfo(v.name, v.causality, _FMI3_TYPES.get(v.type, v.type), v.unit or "",
                                 v.description or "", v.valueReference)
            for v in description.modelVariables if v.causality != "independent"
        }
        self.log = []
        try:
            folder = extract_fmu(self.path)
            self.fmu = self._slave(description, folder)
        except Exception as error:
            raise ComponentError(f"{name}: could not load {self.path} (a corrupt archive, or no binary "
                                 f"for this platform?): {error}") from None
        try:
            self._instantiate()
        except Exception as error:
            raise ComponentError(f"{name}: could not instantiate {self.path}: {error}{self._log_text()}") from None
        self._pending = []
        self._component = self.fmu.component
        # The calls of every step go through a second handle of the same
        # library, without argtypes, whose per-argument conversion costs more
        # than the call itself: the arguments are ready ctypes objects.  For an
        # eps-cosim FMU (its pythonfmu library beside the entry library) it is a
        # PyDLL handle, so the GIL stays held instead of being released and
        # taken back around each call: the model's Python code needs it at
        # once.  Measured: fmi2GetReal of 4 values 2.3 us through fmpy's
        # function, 0.5 us this way.  Other FMUs keep the GIL released while
        # they run, as they may call back (the logger) from threads of theirs.
        library = Path(self.fmu.dll._name)
        ours = library.with_name(library.stem + ".pythonfmu.so").is_file()
        self._keeps_gil = ours
        hot = (ctypes.PyDLL if ours else ctypes.CDLL)(str(library))
        self._hot = {name: getattr(hot, name) for name in self._CALL_NAMES}
        self._handle = ctypes.c_void_p(self._component)
        self._initialized = False
        self._started = False  # initialize() has made FMI calls since instantiation or reset()
        self._freed = False
        self._fatal = False
        self._stages = weakref.WeakSet()

    def _slave(self, description, folder):
        from fmpy.fmi2 import FMU2Slave
        from fmpy.fmi3 import FMU3Slave

        slave = FMU2Slave if self.fmi_version == "2.0" else FMU3Slave
        return slave(guid=description.guid, unzipDirectory=folder,
                     modelIdentifier=description.coSimulation.modelIdentifier, instanceName=self.name)

    def _instantiate(self):
        if self.fmi_version == "2.0":
            self._callbacks = fmi2_callbacks(self.log)  # the FMU keeps the pointer: keep the object alive
            self.fmu.instantiate(callbacks=self._callbacks, loggingOn=True)
            return
        log = self.log

        def log_message(environment, status, category, message):
            log.append((status, message.decode("utf-8", "replace")))

        # fmpy keeps the ctypes callback made of log_message alive with the FMU3Slave.
        self.fmu.instantiate(loggingOn=True, eventModeUsed=False, earlyReturnAllowed=False, logMessage=log_message)

    def _step_calls(self):
        """``(get_real, set_real, do_step)`` of a step (from ``_hot``), called as FMI 2.0's
        ``(handle, refs, n, buffer)`` and ``(handle, c_double t, c_double h, no_set)``: an FMI 3.0
        FMU's functions through wrappers that add ``nValues`` and ``fmi3DoStep``'s out-arguments."""
        calls = tuple(self._hot[name] for name in self._CALL_NAMES)
        if self.fmi_version == "2.0":
            return calls
        get, set_, step = calls
        # The FMU never asks for event handling, an end or an early return.
        outs = (ctypes.c_bool(), ctypes.c_bool(), ctypes.c_bool(), ctypes.c_double())
        pointers = tuple(ctypes.byref(out) for out in outs)
        no_set = ctypes.c_bool(True)

        def get_real(handle, refs, count, buffer):
            return get(handle, refs, count, buffer, count)

        def set_real(handle, refs, count, buffer):
            return set_(handle, refs, count, buffer, count)

        def do_step(handle, t, h, _no_set, outs=outs):  # outs: kept alive with the function
            return step(handle, t, h, no_set, *pointers)
        return get_real, set_real, do_step

    def _log_text(self):
        # One line: pythonfmu's fatal messages contain newlines.
        messages = [" ".join(message.split()) for status, message in self.log if status >= 2]
        return ("; FMU log: " + " | ".join(messages[-3:])) if messages else ""

    def _call(self, what, function, *args):
        try:
            return function(*args)
        except Exception as error:
            if getattr(error, "status", None) == _FATAL:
                self._fatal = True
            raise ComponentError(f"{self.name}: {what} failed ({error}){self._log_text()}") from None

    @property
    def freed(self):
        return self._freed

    def _check_not_freed(self):
        # Any call on a freed instance would crash the process.
        if self._freed:
            raise ComponentError(f"{self.name}: this FMU instance was freed when its run ended; "
                                 "make a new component (or master) for each run")

    def set(self, name, value):
        self._check_not_freed()
        var = self.variables[name]
        setter = self._setters()[var.type]
        if var.type == "Real":
            value = float(value)
        elif var.type == "Integer":
            value = int(value)
        elif var.type == "String":
            value = str(value)  # fmpy's setString encodes to UTF-8 itself
        if self._initialized:
            self._call(f"setting {name}", setter, [var.value_reference], [value])
        else:
            self._pending.append((name, setter, var.value_reference, value))

    def _setters(self):
        fmu = self.fmu
        if self.fmi_version == "3.0":
            return {"Real": fmu.setFloat64, "Integer": fmu.setInt32, "Boolean": fmu.setBoolean,
                    "String": fmu.setString}
        return {"Real": fmu.setReal, "Integer": fmu.setInteger, "Boolean": fmu.setBoolean, "String": fmu.setString}

    def _enter_initialization(self, start_time, stop_time):
        if self.fmi_version == "3.0":
            self._call("fmi3EnterInitializationMode", self.fmu.enterInitializationMode, None, start_time, stop_time)
            return
        self._call("fmi2SetupExperiment", self.fmu.setupExperiment, None, start_time, stop_time)
        self._call("fmi2EnterInitializationMode", self.fmu.enterInitializationMode)

    def initialize(self, start_time, stop_time):
        self._check_not_freed()
        self._started = True
        self._enter_initialization(start_time, stop_time)
        for name, setter, vr, value in self._pending:
            self._call(f"setting {name} = {value!r}", setter, [vr], [value])
        self._pending = []
        self._call(f"{self._PREFIX}ExitInitializationMode", self.fmu.exitInitializationMode)
        self._initialized = True

    def _references(self, names):
        for name in names:
            if self.variables[name].type != "Real":
                raise ComponentError(f"{self.name}.{name} is {self.variables[name].type}: "
                                     "only Real variables can be connected or recorded")
        n = len(names)
        return (ctypes.c_uint * n)(*[self.variables[name].value_reference for name in names]), n

    def output_reader(self, names, values, offset):
        refs, n = self._references(names)
        buffer = (ctypes.c_double * n)()
        get_real, call = self._step_calls()[0], self._CALL_NAMES[0]
        handle, count = self._handle, ctypes.c_size_t(n)
        pairs = tuple((offset + j, j) for j in range(n))

        def read():
            status = get_real(handle, refs, count, buffer)
            if status > 1:
                self._raise_call_failure(call, status)
            for slot, j in pairs:
                values[slot] = buffer[j]
        return read

    def input_writer(self, names, values, slots):
        refs, n = self._references(names)
        buffer = (ctypes.c_double * n)()
        set_real, call = self._step_calls()[1], self._CALL_NAMES[1]
        handle, count = self._handle, ctypes.c_size_t(n)
        fail = self._raise_call_failure

        if n == 1:
            (slot,) = slots

            def write():
                buffer[0] = values[slot]
                status = set_real(handle, refs, count, buffer)
                if status > 1:
                    fail(call, status)
        else:
            pick = operator.itemgetter(*slots)

            def write():
                buffer[:] = pick(values)
                status = set_real(handle, refs, count, buffer)
                if status > 1:
                    fail(call, status)
        return write

    def stage(self, input_names, slots, values, output_names, offset, inputs=None):
        """The FMU's calls of a step (see :meth:`Component.stage`): through the C helper's Stage
        when it is available here and ``values`` is an ``array('d')``, else through ctypes."""
        if _overrides(self, FmuComponent):
            return super().stage(input_names, slots, values, output_names, offset, inputs)
        if isinstance(values, array):
            stage = self.c_stage(values, input_names, slots, output_names, offset, inputs)
            if stage is not None:
                return stage.advance
        source = values if inputs is None else inputs
        write = self.input_writer(input_names, source, slots) if input_names else None
        refs_out = self._references(output_names)[0] if output_names else None
        # The FMU writes into a scratch array (after a failed fmi2GetReal FMI leaves the outputs
        # undefined), copied as a whole on success.
        scratch = array("d", bytes(8 * len(output_names)))
        buffer_out = (ctypes.c_double * len(output_names)).from_buffer(scratch) if output_names else None
        count_out = ctypes.c_size_t(len(output_names))
        get_real, _, do_step = self._step_calls()
        get_call = self._CALL_NAMES[0]
        handle, c_double, fail, end = self._handle, ctypes.c_double, self._raise_call_failure, offset + len(output_names)

        def advance(t, h):
            if write is not None:
                write()
            status = do_step(handle, c_double(t), c_double(h), 1)
            if status > 1:
                return status
            if output_names:
                status = get_real(handle, refs_out, count_out, buffer_out)
                if status > 1:
                    fail(get_call, status)
                values[offset:end] = scratch
            return 0
        return advance

    def c_stage(self, values, input_names, slots, output_names, offset, inputs=None):
        """A :mod:`cosim.hosting.fmi_stage` Stage making this FMU's calls of a step from C, or None.

        None when the C helper is not available here or the FMU is an FMI 3.0 one (the helper calls
        FMI 2.0 functions).  ``values`` (and ``inputs``, where the inputs are read when given) must be
        an ``array('d')``; the arguments are as for :meth:`stage`.
        """
        helper = fmi_stage.load() if self.fmi_version == "2.0" else None
        if helper is None:
            return None

        def address(function):
            return ctypes.cast(function, ctypes.c_void_p).value

        self._check_not_freed()
        input_refs = self._references(input_names)[0] if input_names else ()
        output_refs = self._references(output_names)[0] if output_names else ()
        stage = helper.Stage(
            set_real=address(self._hot["fmi2SetReal"]), do_step=address(self._hot["fmi2DoStep"]),
            get_real=address(self._hot["fmi2GetReal"]), component=self._handle.value, values=values,
            input_refs=list(input_refs), input_slots=list(slots), output_refs=list(output_refs),
            output_offset=offset, release_gil=not self._keeps_gil, inputs=inputs)
        # terminate() closes it: a Stage kept beyond the instance refuses calls instead of crashing.
        self._stages.add(stage)
        return stage

    def raise_stage_failure(self, stage, status, t, h):
        """Raise :class:`ComponentError` for ``stage`` (a Stage or the ``advance`` of :meth:`stage`)
        having returned ``status``."""
        call = getattr(getattr(stage, "__self__", stage), "failed_call", self._CALL_NAMES[2])
        if call == self._CALL_NAMES[2]:
            self.raise_step_failure(status, t, h)
        self._raise_call_failure(call, status)

    def _raise_call_failure(self, call, status):
        self._fatal = self._fatal or status == _FATAL  # then no more FMI calls
        raise ComponentError(f"{self.name}: {call} failed{self._log_text()}")

    def step_failure(self, status, t, h):
        """The message for a failed fmi2DoStep (and, after fmi2Fatal, no more calls)."""
        if status == _FATAL:
            self._fatal = True
        if status in (2, 3) and any(message.startswith("KeyboardInterrupt") for _, message in self.log[-2:]):
            # Ctrl-C landed in the FMU's Python code (eps-cosim FMUs then refuse the step):
            # the run was interrupted, it did not fail.
            raise KeyboardInterrupt
        label = _STATUS[status] if 0 <= status < len(_STATUS) else str(status)
        return (f"{self.name}: {self._CALL_NAMES[2]}(t={t:.6g}, h={h:.6g}) returned {self._PREFIX}{label}"
                f"{self._log_text()}")

    def bind_step(self):
        """A ``step(t, h)`` that returns the FMI status instead of raising, for the master's loop."""
        do_step = self._step_calls()[2]
        handle = self._handle
        c_double = ctypes.c_double

        def step(t, h):
            return do_step(handle, c_double(t), c_double(h), 1)
        return step

    def reset(self):
        """Make the instance as new, for another run without reading and instantiating the FMU again.

        Values given to :meth:`set` and not yet applied are dropped.  If the
        instance has been initialised (or tried to be), it gets
        ``fmi2Terminate`` (when initialised) and ``fmi2Reset``, and the log is
        cleared; :meth:`set` and :meth:`initialize` then start the next run
        as on a fresh instance.  A master's :meth:`terminate` frees the
        instance instead: a subclass that reuses instances makes its
        ``terminate`` call this.

        Returns
        -------
        bool
            Whether the FMU was reset (False: it had not been initialised,
            and only the pending values were dropped).

        Raises
        ------
        ComponentError
            When the instance was freed, reported ``fmi2Fatal``, or
            ``fmi2Terminate`` or ``fmi2Reset`` failed: it cannot be reused,
            and :meth:`terminate` frees it.
        """
        self._check_not_freed()
        self._pending = []
        if not self._started:
            return False
        if self._fatal:
            raise ComponentError(f"{self.name}: the FMU reported fmi2Fatal; the instance cannot be reset")
        if self._initialized:
            self._call(f"{self._PREFIX}Terminate", self.fmu.terminate)
            self._initialized = False
        self._call(f"{self._PREFIX}Reset", self.fmu.reset)
        self._started = False
        self.log.clear()
        return True

    def terminate(self):
        if self._freed:
            return
        self._freed = True
        for stage in list(self._stages):
            stage.close()
        if self._fatal:
            # FMI 2.0 allows no call after fmi2Fatal; pythonfmu has already
            # destroyed the Python side, and fmi2FreeInstance would free it twice.
            return
        try:
            if self._initialized:
                self.fmu.terminate()
        except Exception:
            pass
        try:
            # Free the instance but keep the library loaded: other instances of
            # the same FMU may still use it.
            getattr(self.fmu, f"{self._PREFIX}FreeInstance")(self._component)
        except Exception:
            pass

