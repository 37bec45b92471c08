"""An FMI 3.0 native FMU under the FMI 2.0 names the bad-input tests call, so that those tests run
over both versions of the native FMUs (tests/test_native_robustness.py, test_fmu_time_and_states.py).

Each FMI 2.0 call is made as the FMI 3.0 call that does the same (``fmi2GetReal`` as
``fmi3GetFloat64`` with ``nValues``, ``fmi2DoStep`` as ``fmi3DoStep`` with its out-arguments,
``fmi2SetupExperiment`` + ``fmi2EnterInitializationMode`` as ``fmi3EnterInitializationMode``),
and each message is read back in FMI 2.0's names (``fmi3`` -> ``fmi2``, ``Float64`` -> ``Real``,
``Int32`` -> ``Integer``, ``FMUState`` -> ``FMUstate``): the FMI 3.0 FMU must give the statuses
and, but for those names, the messages of the FMI 2.0 one.
"""

import ctypes
from pathlib import Path

from fmpy import extract, read_model_description

OK = 0

#: FMI 3.0's words in a message -> FMI 2.0's.
_WORDS = (("fmi3InstantiateCoSimulation", "fmi2Instantiate"), ("fmi3DeserializeFMUState", "fmi2DeSerializeFMUstate"),
          ("fmi3", "fmi2"), ("Float64", "Real"), ("Int32", "Integer"), ("FMUState", "FMUstate"))
_TYPES = {"Float64": "Real", "Int32": "Integer"}
#: fmpy's FMU2Slave methods the tests use -> FMU3Slave's.
_METHODS = {"getReal": "getFloat64", "setReal": "setFloat64", "getInteger": "getInt32", "setInteger": "setInt32",
            "getFMUstate": "getFMUState", "setFMUstate": "setFMUState", "freeFMUstate": "freeFMUState",
            "serializeFMUstate": "serializeFMUState", "deSerializeFMUstate": "deserializeFMUState"}
_SAME_ARGUMENTS = {"fmi2GetFMUstate": "fmi3GetFMUState", "fmi2SetFMUstate": "fmi3SetFMUState",
                   "fmi2FreeFMUstate": "fmi3FreeFMUState", "fmi2SerializedFMUstateSize": "fmi3SerializedFMUStateSize"}


def as_fmi2_text(message):
    for new, old in _WORDS:
        message = message.replace(new, old)
    return message


class Extracted3:
    """An FMI 3.0 FMU file, extracted once, and its variables as ``test_robustness.Extracted`` has them
    (FMI 2.0's type names; ``time``, the independent variable, left out)."""

    version = 3

    def __init__(self, path, folder):
        self.path = Path(path)
        self.md = read_model_description(str(path))
        self.dir = extract(str(path), unzipdir=str(folder))
        variables = [v for v in self.md.modelVariables if v.causality != "independent"]
        self.vr = {v.name: v.valueReference for v in variables}
        self.types = {v.name: _TYPES.get(v.type, v.type) for v in variables}
        self.reals = [v.name for v in variables if self.types[v.name] == "Real"]
        self.inputs = [v.name for v in variables if v.causality == "input"]


class Fmu2Names:
    """fmpy's FMU3Slave under the FMU2Slave method names the tests call."""

    def __init__(self, fmu):
        self._fmu = fmu

    def __getattr__(self, name):
        return getattr(self._fmu, _METHODS.get(name, name))


class Fmi2Calls:
    """An FMI 3.0 library's functions under the FMI 2.0 names and arguments the tests use."""

    def __init__(self, dll, log):
        self._dll = dll
        self._log = log
        self._start = {}
        self._entered = set()
        self._outs = (ctypes.c_bool(), ctypes.c_bool(), ctypes.c_bool(), ctypes.c_double())
        self._pointers = tuple(ctypes.byref(out) for out in self._outs)
        self._logger = logger(log)

    def __getattr__(self, name):  # the calls whose arguments are the same in both versions
        return getattr(self._dll, _SAME_ARGUMENTS.get(name, name.replace("fmi2", "fmi3", 1)))

    def fmi2Instantiate(self, name, kind, guid, uri, callbacks, visible, logging_on):
        from fmpy.fmi3 import fmi3IntermediateUpdateCallback

        path = None if uri is None else uri.decode().removeprefix("file://").encode() + b"/"
        if kind != 1:  # model exchange
            return self._dll.fmi3InstantiateModelExchange(name, guid, path, visible, logging_on, None, self._logger)
        return self._dll.fmi3InstantiateCoSimulation(name, guid, path, visible, logging_on, False, False, None, 0,
                                                     None, self._logger, fmi3IntermediateUpdateCallback())

    def fmi2SetupExperiment(self, c, tolerance_defined, tolerance, start, stop_defined, stop):
        if c in self._entered:  # FMI 3.0 takes the start time at fmi3EnterInitializationMode: refused there
            return self._dll.fmi3EnterInitializationMode(c, False, 0.0, start, False, 0.0)
        self._start[c] = start
        return OK

    def fmi2EnterInitializationMode(self, c):
        status = self._dll.fmi3EnterInitializationMode(c, False, 0.0, self._start.get(c, 0.0), False, 0.0)
        if status == OK:
            self._entered.add(c)
        return status

    def fmi2Reset(self, c):
        self._entered.discard(c)
        self._start.pop(c, None)
        return self._dll.fmi3Reset(c)

    def fmi2FreeInstance(self, c):
        self._entered.discard(c)
        self._start.pop(c, None)
        return self._dll.fmi3FreeInstance(c)

    def fmi2DoStep(self, c, t, h, no_set):
        return self._dll.fmi3DoStep(c, t, h, bool(no_set), *self._pointers)

    def fmi2GetReal(self, c, vr, n, values):
        return self._dll.fmi3GetFloat64(c, vr, n, values, n)

    def fmi2SetReal(self, c, vr, n, values):
        return self._dll.fmi3SetFloat64(c, vr, n, values, n)

    def fmi2GetInteger(self, c, vr, n, values):
        return self._dll.fmi3GetInt32(c, vr, n, values, n)

    def fmi2SetInteger(self, c, vr, n, values):
        return self._dll.fmi3SetInt32(c, vr, n, values, n)

    def fmi2GetString(self, c, vr, n, values):
        return self._dll.fmi3GetString(c, vr, n, values, n)

    def fmi2SetString(self, c, vr, n, values):
        return self._dll.fmi3SetString(c, vr, n, values, n)

    def fmi2SerializeFMUstate(self, c, state, data, size):
        return self._dll.fmi3SerializeFMUState(c, state, ctypes.cast(data, ctypes.POINTER(ctypes.c_uint8)), size)

    def fmi2DeSerializeFMUstate(self, c, data, size, state):
        return self._dll.fmi3DeserializeFMUState(c, ctypes.cast(data, ctypes.POINTER(ctypes.c_uint8)), size, state)


def logger(log):
    """An FMI 3.0 logMessage callback appending ``(status, message in FMI 2.0's names)`` to ``log``
    (keep it alive as long as the instance)."""
    from fmpy.fmi3 import fmi3LogMessageCallback

    def log_message(environment, status, category, message):
        log.append((status, as_fmi2_text(message.decode("utf-8", "replace"))))

    return fmi3LogMessageCallback(log_message)


def instance(extracted, name, logging_on, log):
    """``(fmu, c, dll)`` of a new FMI 3.0 instance of ``extracted`` under FMI 2.0's names, its
    messages going to ``log``."""
    from fmpy.fmi3 import FMU3Slave

    md = extracted.md
    fmu = FMU3Slave(guid=md.guid, unzipDirectory=extracted.dir, modelIdentifier=md.coSimulation.modelIdentifier,
                    instanceName=name)

    def log_message(environment, status, category, message):
        log.append((status, as_fmi2_text(message.decode("utf-8", "replace"))))

    fmu.instantiate(loggingOn=logging_on, logMessage=log_message)
    return Fmu2Names(fmu), fmu.component, Fmi2Calls(fmu.dll, log)
