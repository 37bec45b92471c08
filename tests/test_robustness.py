"""Bad input, faults and limits: clear errors, no crash, nothing lost.

1. The FMUs, through raw FMI 2.0 calls (fmpy's ``FMU2Slave`` and its
   ctypes functions, so that every status is seen, not raised): non-finite
   inputs, bad step sizes and times, steps far longer than the internal
   step, exceptions inside a core, invalid parameters and calls out of
   order.  A refused step is fmi2Error with the state unchanged; invalid
   parameters are fmi2Error at exitInitializationMode, after which the
   instance refuses every call but fmi2FreeInstance (the FMUs' Linux entry
   points, ``fmu_src/status_guard.c``, in front of pythonfmu 0.7.0, which
   itself could only say fmi2Discard or fmi2Fatal).  The cases that leave
   an instance failed, or that might crash, run in a subprocess.
2. The CLI, end to end through ``cosim.cli.main.main``: every bad name, value or
   FMU file is exit status 2 with one line that names the problem and what
   would be valid, never a traceback.
3. Results are never lost: a run that fails or is interrupted mid-way keeps
   its CSV and says so in summary.json; a rerun into the same folder leaves
   no file of the earlier run.
"""

import ctypes
import json
import math
import os
import re
import subprocess
import sys
import textwrap
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
from fmpy.util import read_csv
from helpers import usage_error as _usage_error

import cosim.scenarios.runner
from cosim.base.errors import ConfigurationError
from cosim.cli.main import main
from cosim.hosting.fmu import fmi2_callbacks
from cosim.models import CORES, DriverCore
from cosim.models.variables import ParameterError
from cosim.scenarios.runner import SCENARIOS, build_master, resolve_parameters, run_scenario

OK, DISCARD, ERROR, FATAL = 0, 2, 3, 4
H = 1e-3
INSTANCES = ["plant", "controller", "tire", "driver"]


def inputs_at(instance, k):
    """Finite, deterministic inputs for step ``k``."""
    t = k * H
    if instance == "plant":
        return {"tau_h": 3.0 * math.sin(20 * t), "tau_a_ref": 15.0 * math.sin(50 * t + 0.3),
                "tau_l": -4.0 * math.cos(30 * t)}
    if instance == "controller":
        return {"tau_s": 5.0 * math.sin(40 * t), "v_car": 3.0 + 2.0 * math.sin(10 * t)}
    if instance == "tire":
        return {"theta_2": 0.9 * math.sin(25 * t), "v_car": 0.0}
    return {"theta_1": 0.4 * math.sin(15 * t), "omega_1": 6.0 * math.cos(15 * t)}


class Extracted:
    """One FMU file, extracted once, and its variables."""

    def __init__(self, path, folder):
        self.path = Path(path)
        self.md = read_model_description(str(path))
        self.dir = extract(str(path), unzipdir=str(folder))
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.types = {v.name: v.type for v in self.md.modelVariables}
        self.reals = [v.name for v in self.md.modelVariables if v.type == "Real"]
        self.inputs = [v.name for v in self.md.modelVariables if v.causality == "input"]


def seal(data):
    """A pythonfmu FMU's serialised state of JSON bytes ``data``: the JSON, then its CRC-32."""
    return b"%s\ncrc32 %08x" % (data, zlib.crc32(data))


def unseal(data):
    """The JSON of a pythonfmu FMU's serialised state (its CRC-32 checked)."""
    text, mark, crc = bytes(data).rpartition(b"\ncrc32 ")
    assert mark and crc == b"%08x" % zlib.crc32(text), data[-40:]
    return text


class Raw:
    """One FMU instance driven by raw FMI calls; statuses are returned, not raised.

    The FMI log goes to ``self.log`` as ``(status, message)``, like
    ``cosim.hosting.fmu.FmuComponent`` collects it.
    """

    def __init__(self, extracted, name="raw", logging_on=True):
        self.x = extracted
        self.log = []
        self._callbacks = fmi2_callbacks(self.log)  # kept alive with the instance
        md = extracted.md
        self.fmu = FMU2Slave(guid=md.guid, unzipDirectory=extracted.dir,
                             modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        self.fmu.instantiate(callbacks=self._callbacks, loggingOn=logging_on)
        self.c = self.fmu.component
        self.dll = self.fmu.dll

    def init(self, params=None, start=0.0):
        dll, c = self.dll, self.c
        assert dll.fmi2SetupExperiment(c, 0, 0.0, start, 0, 0.0) == OK
        assert dll.fmi2EnterInitializationMode(c) == OK
        for name, value in (params or {}).items():
            vr = [self.x.vr[name]]
            {"Real": self.fmu.setReal, "Integer": self.fmu.setInteger,
             "String": self.fmu.setString}[self.x.types[name]](vr, [value])
        return dll.fmi2ExitInitializationMode(c)

    def set_real(self, values):
        n = len(values)
        vrs = (ctypes.c_uint * n)(*[self.x.vr[name] for name in values])
        data = (ctypes.c_double * n)(*values.values())
        return self.dll.fmi2SetReal(self.c, vrs, n, data)

    def reals(self):
        return np.array(self.fmu.getReal([self.x.vr[name] for name in self.x.reals]))

    def step(self, t, h):
        return self.dll.fmi2DoStep(self.c, t, h, 1)

    def drive(self, k0, k1):
        """Steps k0 .. k1-1 with :func:`inputs_at`; every Real after each step."""
        rows = []
        for k in range(k0, k1):
            assert self.set_real(inputs_at(self.instance, k)) == OK
            assert self.step(k * H, H) == OK, self.log
            rows.append(self.reals())
        return np.array(rows)

    def state_json(self):
        state = self.fmu.getFMUstate()
        data = json.loads(unseal(self.fmu.serializeFMUstate(state)))
        self.fmu.freeFMUstate(state)
        return data

    def errors(self):
        return [message for status, message in self.log if status >= ERROR]

    def free(self):
        # The master's way: free the instance, keep the library loaded for the other instances.
        self.dll.fmi2Terminate(self.c)
        self.dll.fmi2FreeInstance(self.c)


@pytest.fixture(scope="module")
def fmus(fmu_paths, tmp_path_factory):
    return {name: Extracted(path, tmp_path_factory.mktemp(name)) for name, path in fmu_paths.items()}


def make(fmus, instance, name="raw", **kwargs):
    raw = Raw(fmus[instance], name, **kwargs)
    raw.instance = instance
    return raw


# --- 1. The FMUs ----------------------------------------------------------------------------

NONFINITE_CASES = [(instance, name, value)
                   for instance, names in (("plant", ["tau_h", "tau_a_ref", "tau_l"]),
                                           ("controller", ["tau_s", "v_car"]),
                                           ("tire", ["theta_2", "v_car"]),
                                           ("driver", ["theta_1", "omega_1"]))
                   for name in names for value in (math.nan, math.inf, -math.inf)]


@pytest.mark.parametrize("instance, name, bad", NONFINITE_CASES)
def test_nonfinite_input_is_an_error_and_keeps_the_state(fmus, instance, name, bad):
    reference = make(fmus, instance, "reference")
    fmu = make(fmus, instance, "faulty")
    assert reference.init() == OK and fmu.init() == OK
    reference.drive(0, 20)
    fmu.drive(0, 20)
    expected = reference.drive(20, 30)  # the run the refused step must not disturb
    saved = fmu.fmu.getFMUstate()
    reals_before, state_before = fmu.reals(), fmu.state_json()

    assert fmu.set_real({name: bad}) == OK
    status = fmu.step(20 * H, H)
    assert status == ERROR
    (message,) = fmu.errors()
    assert f"input {name} = {bad!r}" in message and "not finite" in message
    # Nothing moved but the bad input itself.
    index = fmus[instance].reals.index(name)
    after = fmu.reals()
    assert math.isnan(after[index]) if math.isnan(bad) else after[index] == bad
    keep = [i for i in range(len(after)) if i != index]
    assert after[keep].tobytes() == reals_before[keep].tobytes()
    state_after = fmu.state_json()
    state_after["core"][name] = state_before["core"][name]
    assert state_after == state_before

    # A retry with a finite input goes on exactly as if the refused step had never been asked for.
    np.testing.assert_array_equal(fmu.drive(20, 30), expected)
    # So does a restore of the state saved before it.
    assert fmu.fmu.fmi2SetFMUstate(fmu.c, saved) == OK
    np.testing.assert_array_equal(fmu.drive(20, 30), expected)
    fmu.fmu.freeFMUstate(saved)
    assert not fmu.errors()[1:]
    reference.free()
    fmu.free()


def test_status_queries_after_a_refused_step(fmus):
    """What a master can ask after the fmi2Error of a refused step (documented in the README)."""
    fmu = make(fmus, "plant")
    assert fmu.init() == OK
    fmu.drive(0, 5)
    assert fmu.set_real({"tau_h": math.nan}) == OK
    assert fmu.step(5 * H, H) == ERROR
    last = ctypes.c_double()
    assert fmu.dll.fmi2GetRealStatus(fmu.c, 2, ctypes.byref(last)) == OK  # fmi2LastSuccessfulTime
    assert last.value == 5 * H  # the start of the refused step
    terminated = ctypes.c_int(7)
    assert fmu.dll.fmi2GetBooleanStatus(fmu.c, 3, ctypes.byref(terminated)) == OK  # fmi2Terminated
    assert terminated.value == 0  # the FMU never asks to end the simulation ...
    fmu.drive(5, 8)  # ... and steps on once the input is finite
    assert fmu.dll.fmi2GetBooleanStatus(fmu.c, 3, ctypes.byref(terminated)) == OK and terminated.value == 0
    assert fmu.dll.fmi2GetRealStatus(fmu.c, 2, ctypes.byref(last)) == OK and last.value == pytest.approx(8 * H)
    fmu.free()


BAD_STEPS = [
    (0.0, 0.0, "the step size must be finite and > 0 s"),
    (0.0, -1e-3, "the step size must be finite and > 0 s"),
    (0.0, math.nan, "the step size must be finite and > 0 s"),
    (0.0, math.inf, "the step size must be finite and > 0 s"),
    (math.nan, 1e-3, "the current time must be finite"),
    (math.inf, 1e-3, "the current time must be finite"),
]


@pytest.mark.parametrize("instance", INSTANCES)
def test_bad_step_size_or_time_is_refused(fmus, instance):
    fmu = make(fmus, instance)
    assert fmu.init() == OK
    fmu.drive(0, 5)
    before = fmu.state_json()
    for t, h, problem in BAD_STEPS:
        fmu.log.clear()
        assert fmu.step(t, h) == ERROR, (t, h)
        (message,) = fmu.errors()
        assert problem in message and f"h = {h!r}" in message
        assert fmu.state_json() == before
    fmu.drive(5, 8)  # and it goes on
    fmu.free()


def test_long_step_is_substepped_and_stays_finite(fmus):
    """A plant step of 0.5 s = 5000 internal RK4 steps: the same as 5000 steps of 1e-4 s."""
    inputs = {"tau_h": 2.0, "tau_a_ref": 10.0, "tau_l": -3.0}
    long_, short = make(fmus, "plant", "long"), make(fmus, "plant", "short")
    for fmu in (long_, short):
        assert fmu.init() == OK and fmu.set_real(inputs) == OK
    assert long_.step(0.0, 0.5) == OK
    for k in range(5000):
        assert short.step(k * 1e-4, 1e-4) == OK
    result = long_.reals()
    assert np.all(np.isfinite(result))
    np.testing.assert_allclose(result, short.reals(), rtol=1e-9, atol=1e-12)
    # The column has turned: the loads do not balance.
    assert abs(result[fmus["plant"].reals.index("theta_2")]) > 0.1
    long_.free()
    short.free()


def test_controller_long_step_takes_every_sample(fmus):
    long_, short = make(fmus, "controller", "long"), make(fmus, "controller", "short")
    for fmu in (long_, short):
        assert fmu.init({"Ts": 2e-4}) == OK and fmu.set_real({"tau_s": 4.0, "v_car": 0.0}) == OK
    assert long_.step(0.0, 0.5) == OK
    for k in range(2500):
        assert short.step(k * 2e-4, 2e-4) == OK
    np.testing.assert_allclose(long_.reals(), short.reals(), rtol=1e-12)
    long_.free()
    short.free()


def test_step_needing_too_many_internal_steps_is_refused(fmus):
    plant = make(fmus, "plant")
    assert plant.init() == OK
    before = plant.state_json()
    assert plant.step(0.0, 5000.0) == ERROR  # 5e7 RK4 steps of 1e-4 s
    (message,) = plant.errors()
    assert "5e+07 internal steps of 0.0001 s" in message and "shorter communication steps" in message
    assert plant.state_json() == before
    plant.drive(0, 3)
    plant.free()

    controller = make(fmus, "controller")
    assert controller.init() == OK
    controller.drive(0, 3)
    # A time far ahead of the controller's clock would take 1e10 samples of Ts to catch up.
    assert controller.step(1e6, H) == ERROR
    (message,) = controller.errors()
    assert "next sample is due at t = 0.003" in message and "continue from the previous step" in message
    controller.drive(3, 6)
    controller.free()


def test_exception_inside_the_core_is_an_error_not_fatal(fmus, monkeypatch):
    """The plant core raises in its step (patched in this interpreter, where the FMU runs)."""
    plant = make(fmus, "plant")
    assert plant.init() == OK
    plant.drive(0, 5)
    saved = plant.fmu.getFMUstate()
    core_class = next(m for name, m in sys.modules.items()
                      if name.startswith("eps_core_") and name.endswith(".plant")).PlantCore
    original = core_class.step

    def broken(self, t, h):
        raise ZeroDivisionError("float division by zero")

    before = plant.reals()
    monkeypatch.setattr(core_class, "step", broken)
    assert plant.step(5 * H, H) == ERROR
    (message,) = plant.errors()
    assert "ZeroDivisionError" in message and "the state is unchanged" in message
    assert plant.reals().tobytes() == before.tobytes()
    # The instance is alive: restore, go on, free.
    monkeypatch.setattr(core_class, "step", original)
    assert plant.fmu.fmi2SetFMUstate(plant.c, saved) == OK
    rows = plant.drive(5, 10)
    assert np.all(np.isfinite(rows))
    plant.fmu.freeFMUstate(saved)
    plant.free()


@pytest.mark.parametrize("instance, name, value, setter", [
    ("plant", "J1", -5.0, "Real"), ("plant", "J1", math.nan, "Real"), ("tire", "theta_max", -1.0, "Real"),
    ("driver", "Kp", math.nan, "Real"), ("controller", "n_sections", 2, "Integer"),
    ("driver", "angle_table", "0,0; 1,1", "String"),
])
def test_a_parameter_cannot_change_after_initialisation(fmus, instance, name, value, setter):
    """FMI 2.0 fixes parameters at initialisation: a later set is an fmi2Error that changes nothing."""
    fmu = make(fmus, instance)
    assert fmu.init() == OK
    fmu.drive(0, 5)
    before = fmu.state_json()
    vr = (ctypes.c_uint * 1)(fmu.x.vr[name])
    data = {"Real": ctypes.c_double, "Integer": ctypes.c_int, "String": ctypes.c_char_p}[setter]
    payload = (data * 1)(value.encode() if setter == "String" else value)
    assert getattr(fmu.dll, f"fmi2Set{setter}")(fmu.c, vr, 1, payload) == ERROR
    (message,) = fmu.errors()
    assert message == (f"fmi2Set{setter}: {name} is a parameter (variability fixed): it cannot change after "
                       "fmi2ExitInitializationMode; nothing was set")
    assert fmu.state_json() == before
    fmu.drive(5, 8)  # the instance goes on
    fmu.free()


# Cases that leave the instance failed (pythonfmu has then released its Python side; the guard
# refuses every later call but fmi2FreeInstance) or that might crash: in a fresh interpreter,
# which must print nothing.  After the case, each instance is asked for one more step, then
# terminated and freed, whatever its status.
_SUBPROCESS = textwrap.dedent(r'''
    import ctypes, json, sys, tempfile
    from fmpy import extract, read_model_description, calloc, free
    from fmpy.fmi2 import (FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE,
                           fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE)

    results = []
    scratch = tempfile.TemporaryDirectory(prefix="eps_robustness_")
    folders = {}
    for case in json.loads(sys.argv[1]):
        if case["fmu"] not in folders:
            folders[case["fmu"]] = extract(case["fmu"], unzipdir=f"{scratch.name}/{len(folders)}")
        md = read_model_description(case["fmu"])
        vr = {v.name: v.valueReference for v in md.modelVariables}
        types = {v.name: v.type for v in md.modelVariables}
        log = []
        def logger(env, instance, status, category, message, log=log):
            log.append([status, message.decode("utf-8", "replace")])
        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(logger)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=folders[case["fmu"]],
                        modelIdentifier=md.coSimulation.modelIdentifier, instanceName="sub")
        fmu.instantiate(callbacks=cb, loggingOn=case.get("logging", True))
        c, dll = fmu.component, fmu.dll
        status = None
        if case["what"] == "step_first":
            status = dll.fmi2DoStep(c, 0.0, 1e-3, 1)
        else:
            dll.fmi2SetupExperiment(c, 0, 0.0, case.get("start", 0.0), 0, 0.0)
            dll.fmi2EnterInitializationMode(c)
            for name, value in case.get("params", {}).items():
                {"Real": fmu.setReal, "Integer": fmu.setInteger, "String": fmu.setString}[types[name]](
                    [vr[name]], [value])
            status = dll.fmi2ExitInitializationMode(c)
            if case["what"] == "nan_input" and status == 0:
                fmu.setReal([vr[case["input"]]], [float("nan")])
                status = dll.fmi2DoStep(c, 0.0, 1e-3, 1)
        n_before = len(log)
        after = dll.fmi2DoStep(c, 0.0, 1e-3, 1)
        dll.fmi2Terminate(c)
        dll.fmi2FreeInstance(c)
        results.append({"status": status, "log": log[:n_before], "after": after, "after_log": log[n_before:]})
    print(json.dumps(results))
    scratch.cleanup()
''')

BAD_PARAMETERS = [
    ("plant", {"J1": 0.0}, ["J1 = 0.0 is out of range: must be >= 1e-06 and <= 1000"]),
    # Finite but unphysical: they would make the RK4 arithmetic overflow (a NaN after fmi2OK).
    ("plant", {"J1": 1e-300}, ["J1 = 1e-300 is out of range: must be >= 1e-06"]),
    ("plant", {"K": 1e308}, ["K = 1e+308 is out of range: must be >= 0.001 and <= 1e+07"]),
    ("plant", {"theta_1_start": 1e308}, ["theta_1_start = 1e+308 is out of range: must be >= -10000"]),
    ("controller", {"p_1": 1e-300}, ["p_1 = 1e-300 is out of range: must be >= 1e-06"]),
    ("tire", {"K_tire_park": 1e308}, ["K_tire_park = 1e+308 is out of range: must be >= 0 and <= 1e+07"]),
    ("plant", {"J2": -0.1}, ["J2 = -0.1 is out of range: must be >= 1e-06"]),
    ("plant", {"K": 0.0}, ["K = 0.0 is out of range: must be >= 0.001"]),
    ("plant", {"omega_m": -1.0}, ["omega_m = -1.0 is out of range: must be >= 0.001"]),
    ("plant", {"h_max": 0.0}, ["h_max = 0.0 is out of range: must be >= 1e-09"]),
    ("plant", {"C1": -0.5}, ["C1 = -0.5 is out of range: must be >= 0 and <= 100000"]),
    ("plant", {"J1": 0.0, "K": -1.0}, ["J1 = 0.0 is out of range", "K = -1.0 is out of range"]),
    ("controller", {"Ts": 0.0}, ["Ts = 0.0 is out of range: must be >= 1e-07 and <= 1"]),
    ("controller", {"p_1": 0.0}, ["p_1 = 0.0 is out of range: must be >= 1e-06"]),
    ("controller", {"z_2": -5.0}, ["z_2 = -5.0 is out of range: must be >= 1e-06"]),
    ("controller", {"n_sections": 5}, ["n_sections = 5 is out of range: must be >= 0 and <= 4"]),
    ("controller", {"n_sections": -1}, ["n_sections = -1 is out of range: must be >= 0 and <= 4"]),
    ("controller", {"kv_speed_3": 1.0}, ["kv_speed_3 = 1.0 must be > kv_speed_2 = 2.7778",
                                         "must increase strictly"]),
    ("controller", {"kv_points": 0}, ["kv_points = 0 is out of range: must be >= 1 and <= 6"]),
    ("tire", {"theta_max": 0.0}, ["theta_max = 0.0 is out of range: must be >= 1e-09"]),
    ("tire", {"mode": 3}, ["mode = 3 is out of range: must be >= 0 and <= 2"]),
    ("driver", {"angle_table": "0,0; 1"}, ["angle_table entry 2 '1' is not 'time,angle'"]),
    ("driver", {"angle_table": "0,0; 2,1; 1,0"}, ["angle_table times must increase"]),
    # Start values of inputs, from which the initial outputs and states are computed.
    ("tire", {"theta_2": math.nan}, ["input theta_2 = nan is not finite"]),
    ("controller", {"v_car": math.inf}, ["input v_car = inf is not finite"]),
    ("driver", {"theta_1": -math.inf}, ["input theta_1 = -inf is not finite"]),
]


@pytest.fixture(scope="module")
def subprocess_results(fmu_paths):
    cases = [{"fmu": str(fmu_paths[instance]), "what": "init", "params": params}
             for instance, params, _ in BAD_PARAMETERS]
    cases += [{"fmu": str(fmu_paths[instance]), "what": "step_first"} for instance in INSTANCES]
    cases.append({"fmu": str(fmu_paths["plant"]), "what": "init", "start": float("nan")})
    cases.append({"fmu": str(fmu_paths["plant"]), "what": "nan_input", "input": "tau_h", "logging": False})
    done = subprocess.run([sys.executable, "-c", _SUBPROCESS, json.dumps(cases)], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    return {"stdout": done.stdout, "stderr": done.stderr, "results": json.loads(done.stdout)}


@pytest.mark.parametrize("index", range(len(BAD_PARAMETERS)),
                         ids=[f"{i}-{'-'.join(p)}" for i, p, _ in BAD_PARAMETERS])
def test_invalid_parameter_is_rejected_at_exit_initialization_mode(subprocess_results, index):
    instance, params, expected = BAD_PARAMETERS[index]
    result = subprocess_results["results"][index]
    assert result["status"] == ERROR
    errors = [message for status, message in result["log"] if status == ERROR]
    # The FMU's message naming the parameters, pythonfmu's about the exception, then the
    # guard's: the instance is done.
    assert len(errors) == 3, result["log"]
    for text in expected:
        assert text in errors[0]
    assert errors[1].startswith("Fatal py exception encountered: [exitInitializationMode]")
    assert errors[2].startswith("fmi2ExitInitializationMode failed") and "fmi2FreeInstance" in errors[2]
    assert FATAL not in [status for status, _ in result["log"]]  # pythonfmu's own fatal line included
    # Later calls are refused with a reason instead of touching the released instance.
    assert result["after"] == ERROR
    assert [m for s, m in result["after_log"] if s == ERROR] == [
        "fmi2DoStep refused: this instance failed in fmi2ExitInitializationMode; only fmi2Reset or "
        "fmi2FreeInstance may follow",
        "fmi2Terminate refused: this instance failed in fmi2ExitInitializationMode; only fmi2Reset or "
        "fmi2FreeInstance may follow"]


def test_do_step_before_initialization_is_an_error_not_a_crash(subprocess_results):
    first = len(BAD_PARAMETERS)
    for result in subprocess_results["results"][first:first + len(INSTANCES)]:
        assert result["status"] == ERROR
        assert [m for s, m in result["log"] if s == ERROR] == [
            "doStep called before exitInitializationMode: call fmi2SetupExperiment, "
            "fmi2EnterInitializationMode and fmi2ExitInitializationMode first"]


def test_nonfinite_start_time_is_rejected(subprocess_results):
    result = subprocess_results["results"][len(BAD_PARAMETERS) + len(INSTANCES)]
    assert result["status"] == ERROR
    assert "start time nan (fmi2SetupExperiment) is not finite" in result["log"][0][1]


def test_messages_go_only_through_the_fmi_logger(subprocess_results):
    # Nothing printed by the FMUs in all the cases above; stdout is the one JSON line.
    assert subprocess_results["stderr"] == ""
    assert subprocess_results["stdout"].count("\n") == 1
    # Errors reach the logger whatever loggingOn says (pythonfmu alone would drop them with False).
    result = subprocess_results["results"][-1]
    assert result["status"] == ERROR
    assert result["log"] == [[ERROR, "input tau_h = nan at t = 0.0 is not finite; "
                                     "the step was not taken and the state is unchanged"]]


def test_fatal_at_initialization_in_the_master_is_a_configuration_error(fmu_paths):
    """Parameters that bypass the master's own checks reach the FMU: its log message is reported."""
    scenario = SCENARIOS["parking"]
    parameters = resolve_parameters(scenario, params={"plant": {"J1": -1.0}})
    master = build_master(scenario, parameters, fmus=("plant", "controller"), fmu_paths=fmu_paths)
    with pytest.raises(ConfigurationError) as error:
        master.run(0.01, 1e-4)
    text = str(error.value)
    assert "plant" in text and "J1 = -1.0 is out of range: must be >= 1e-06" in text and "\n" not in text
    assert not master.components["plant"]._fatal  # an fmi2Error: the instance was freed
    # The process is intact: the next run, with new instances, works.
    again = build_master(scenario, resolve_parameters(scenario), fmu_paths=fmu_paths)
    assert again.run(0.01, 1e-4).completed


# --- 2. The CLI -------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def bad_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("bad_fmus")
    (folder / "text.fmu").write_text("not an FMU")
    with zipfile.ZipFile(folder / "empty.fmu", "w") as archive:
        archive.writestr("resources/readme.txt", "no modelDescription.xml here")
    with zipfile.ZipFile(folder / "badxml.fmu", "w") as archive:
        archive.writestr("modelDescription.xml", "<fmiModelDescription fmiVersion='2.0'")
    (folder / "truncated.fmu").write_bytes(b"PK\x03\x04" + b"\x00" * 40)
    for version in ("1.0", "3.0"):
        with zipfile.ZipFile(folder / f"fmi{version[0]}.fmu", "w") as archive:
            archive.writestr("modelDescription.xml", f'<?xml version="1.0"?><fmiModelDescription '
                             f'fmiVersion="{version}" modelName="other"><ModelVariables/></fmiModelDescription>')
    return folder


def built(fmu_paths, *instances, but=None):
    """``--fmu`` options for the session's FMUs, so that the CLI does not rebuild while others edit sources."""
    return [option for instance in instances if instance != but
            for option in ("--fmu", f"{instance}={fmu_paths[instance]}")]


CLI_USAGE_ERRORS = [
    (["--param", "plnt.J1=0.05"], ["unknown instance 'plnt'", "instances: plant, controller, tire, driver"]),
    (["--param", "plant.J7=0.05"], ["plant has no parameter or input 'J7'", "it has: J1, C1"]),
    (["--param", "plant.theta_1=0.1"], ["plant has no parameter or input 'theta_1'", "tau_h"]),
    (["--param", "plant.J1=abc"], ["'abc' is not a valid Real for plant.J1"]),
    (["--param", "plant.J1"], ["'plant.J1' is not INSTANCE.NAME=VALUE"]),
    (["--param", "plant.J1=-1"], ["plant.J1 = -1.0 is out of range: must be >= 1e-06 and <= 1000"]),
    (["--param", "plant.J1=nan"], ["plant.J1 = nan is not finite"]),
    (["--param", "controller.n_sections=2.5"], ["'2.5' is not a valid Integer for controller.n_sections"]),
    (["--param", "controller.n_sections=7"], ["n_sections = 7 is out of range: must be >= 0 and <= 4"]),
    (["--param", "controller.kv_speed_3=1"], ["kv_speed_3 = 1.0 must be > kv_speed_2", "increase strictly"]),
    (["--param", "driver.angle_table=0,0;x"], ["angle_table entry 2 'x' is not 'time,angle'"]),
    (["--step", "abc"], ["argument --step: invalid float value: 'abc'"]),
    (["--step", "0"], ["--step 0.0 must be a finite number > 0"]),
    (["--stop-time", "nan"], ["--stop-time nan must be a finite number > 0"]),
    (["--section", "100"], ["--section '100' is not P:Z"]),
    (["--section", "a:5"], ["pole 'a' is not a number"]),
    (["--controller", "9"], ["argument --controller: invalid choice: 9"]),
    (["--algorithm", "newton"], ["argument --algorithm: invalid choice", "newton", "gauss-seidel", "jacobi"]),
    (["--fmu", "plnt=x.fmu"], ["unknown instance 'plnt'", "instances: plant, controller, tire, driver"]),
    (["--fmu", "plant"], ["--fmu 'plant' is not INSTANCE=PATH"]),
    (["--fmu", "plant=a.fmu", "--fmu", "plant=b.fmu"], ["--fmu given twice for plant"]),
    (["--fmu", "plant=a.fmu", "--cores"], ["--fmu does not apply to --cores"]),
]


@pytest.mark.parametrize("argv, expected", CLI_USAGE_ERRORS, ids=[" ".join(a) for a, _ in CLI_USAGE_ERRORS])
def test_cli_bad_value_is_exit_2_and_one_line(capsys, tmp_path, argv, expected):
    line = _usage_error(capsys, ["run", "parking", "--stop-time", "0.01", "--out", str(tmp_path / "o"),
                                 "--quiet"] + argv)
    for text in expected:
        assert text in line


def test_cli_unknown_scenario_and_command(capsys):
    line = _usage_error(capsys, ["run", "parkin"])
    assert "invalid choice" in line and "parkin" in line and "parking" in line and "driving" in line
    line = _usage_error(capsys, ["rn", "parking"])
    assert "invalid choice" in line and "rn" in line and "run" in line


BAD_FMUS = [
    ("plant", "missing.fmu", ["plant: FMU file", "missing.fmu does not exist"]),
    ("plant", "text.fmu", ["text.fmu is not an FMU: not a zip archive"]),
    ("controller", "empty.fmu", ["empty.fmu is not an FMU: the archive has no modelDescription.xml"]),
    ("plant", "badxml.fmu", ["badxml.fmu has an unreadable modelDescription.xml"]),
    ("tire", "truncated.fmu", ["truncated.fmu is not an FMU"]),
    ("plant", ".", ["is a folder; give the .fmu file"]),
    ("plant", "fmi3.fmu", ["fmi3.fmu has no co-simulation interface", "an FMI 3.0 co-simulation FMU is needed"]),
    ("controller", "fmi1.fmu", ["fmi1.fmu is an FMI 1.0 FMU; only FMI 2.0 and FMI 3.0 co-simulation FMUs are "
                                "supported"]),
]


@pytest.mark.parametrize("instance, name, expected", BAD_FMUS, ids=[f"{i}={n}" for i, n, _ in BAD_FMUS])
def test_cli_missing_or_corrupt_fmu_is_exit_2(capsys, tmp_path, bad_files, fmu_paths, instance, name, expected):
    path = bad_files / name
    line = _usage_error(capsys, ["run", "parking", "--stop-time", "0.01", "--out", str(tmp_path / "o"),
                                 "--quiet", "--fmu", f"{instance}={path}"] + built(fmu_paths, "plant", "controller",
                                                                                  but=instance))
    for text in expected:
        assert text in line


def test_cli_fmu_with_another_interface_is_exit_2(capsys, tmp_path, fmu_paths):
    """The Driver FMU where the plant belongs: every mismatch named, and what the plant needs."""
    line = _usage_error(capsys, ["run", "parking", "--stop-time", "0.01", "--out", str(tmp_path / "o"),
                                 "--quiet", "--fmu", f"plant={fmu_paths['driver']}"] + built(fmu_paths, "controller"))
    assert f"plant: {fmu_paths['driver']} (model Driver) does not have the interface of EpsPlant" in line
    for text in ("tau_h is output, not input", "no input tau_a_ref", "theta_1 is input, not output",
                 "no output tau_s",
                 "EpsPlant has inputs tau_h, tau_a_ref, tau_l; outputs theta_1, omega_1, theta_2, omega_2, tau_s"):
        assert text in line
    # A parameter the run sets must exist too: the tire's mode on a Driver FMU.
    line = _usage_error(capsys, ["run", "parking", "--stop-time", "0.01", "--out", str(tmp_path / "o"), "--quiet",
                                 "--fmu", f"tire={fmu_paths['driver']}", *built(fmu_paths, "plant", "controller")])
    assert "no input theta_2" in line and "no parameter mode" in line


@pytest.mark.parametrize("defect", ["script removed", "names a missing module"])
def test_cli_fmu_without_its_slave_script_is_exit_2_not_a_crash(tmp_path, fmu_paths, defect):
    """The check the SSP path makes, on --fmu too; a subprocess, since without it the run segfaults."""
    broken = tmp_path / "broken.fmu"
    with zipfile.ZipFile(fmu_paths["plant"]) as source, zipfile.ZipFile(broken, "w") as target:
        module = source.read("resources/slavemodule.txt").decode().strip()
        for info in source.infolist():
            data = source.read(info)
            if defect == "script removed" and info.filename == f"resources/{module}.py":
                continue
            if defect == "names a missing module" and info.filename == "resources/slavemodule.txt":
                module, data = "nowhere", b"nowhere\n"
            target.writestr(info, data)
    result = subprocess.run([sys.executable, "-m", "cosim", "run", "parking", "--stop-time", "0.01", "--quiet",
                             "--out", str(tmp_path / "o"), "--fmu", f"plant={broken}",
                             *built(fmu_paths, "controller")], capture_output=True, text=True, timeout=300)
    assert result.returncode == 2, result.stderr[-2000:]
    (line,) = result.stderr.strip().splitlines()
    assert f"{broken} is a pythonfmu FMU without its slave script resources/{module}.py" in line


def test_cli_fmu_option_runs_the_given_file(capsys, tmp_path, fmu_paths):
    copy = tmp_path / "my plant.fmu"
    copy.write_bytes(Path(fmu_paths["plant"]).read_bytes())
    out = tmp_path / "o"
    status = main(["run", "parking", "--stop-time", "0.02", "--out", str(out), "--quiet", "--json",
                   "--fmu", f"plant={copy}", "--fmu", f"tire={fmu_paths['tire']}"] + built(fmu_paths, "controller"))
    printed, err = capsys.readouterr()
    assert status == 0, err
    summary = json.loads(printed)
    assert summary["status"] == "completed" and summary["steps"] == 200
    # The same run with the built FMUs and the tire as a core gives the same result.
    reference = run_scenario("parking", stop_time=0.02, fmu_paths=fmu_paths)
    data = read_csv(str(out / "result.csv"))
    np.testing.assert_array_equal(data["plant.tau_s"], reference.data["plant.tau_s"])


# --- 3. Results are never lost ----------------------------------------------------------------

def _nan_driver_from(monkeypatch, t_bad):
    """The driver core's torque turns NaN from ``t_bad`` on: the plant FMU then refuses the step."""
    original = DriverCore.step

    def step(self, t, h):
        original(self, t, h)
        if t >= t_bad - 1e-12:
            self.tau_h = math.nan

    monkeypatch.setattr(DriverCore, "step", step)


def _check_files(out, status, rows):
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == status
    data = np.atleast_1d(read_csv(str(out / "result.csv")))
    assert len(data) == rows
    return summary, data


def test_fmu_failure_mid_run_keeps_the_csv(capsys, tmp_path, monkeypatch, fmu_paths):
    _break_fmu_core(monkeypatch, fmu_paths, "plant", "PlantCore", 0.25, RuntimeError("broken"))
    out = tmp_path / "o"
    status = main(["run", "parking", "--stop-time", "0.4", "--out", str(out), "--quiet"]
                  + built(fmu_paths, "plant", "controller"))
    printed, err = capsys.readouterr()
    assert status == 1
    assert "FAILED" in printed and "Traceback" not in printed + err
    (line,) = err.strip().splitlines()
    assert "plant: fmi2DoStep(t=0.25, h=0.0001) returned fmi2Error" in line
    assert "RuntimeError: broken" in line and f"results so far in {out / 'result.csv'}" in line
    # Rows for t = 0 .. 0.25 (the 2500 steps done): everything recorded, written as the run went.
    summary, data = _check_files(out, "failed", 2501)
    assert data["time"][-1] == pytest.approx(0.25)
    assert np.all(np.isfinite(data["plant.tau_s"]))
    assert "fmi2Error" in summary["reason"] and (out / "tau_s.png").is_file()


def test_a_nan_the_plant_fmu_refuses_is_a_divergence_with_the_csv_kept(capsys, tmp_path, monkeypatch, fmu_paths):
    _nan_driver_from(monkeypatch, 0.25)
    out = tmp_path / "o"
    status = main(["run", "parking", "--stop-time", "0.4", "--out", str(out), "--quiet", "--json"]
                  + built(fmu_paths, "plant", "controller"))
    printed, err = capsys.readouterr()
    assert status == 0, err
    summary = json.loads(printed)
    assert summary["diverged"] and summary["diverged_at"] == pytest.approx(0.2501)
    assert "driver.tau_h not finite" in summary["reason"] and "input tau_h = nan" in summary["reason"]
    _, data = _check_files(out, "diverged", 2502)  # t = 0 .. 0.25, and the row with the NaN
    assert math.isnan(data["driver.tau_h"][-1])


def _fmu_core_module(fmu_paths, instance):
    """The FMU's core module in this process (pythonfmu runs the FMU in the host's interpreter)."""
    name = f"eps_core_{Path(fmu_paths[instance]).parent.name}.{instance}"
    assert name in sys.modules, f"{name} is not loaded: the FMU did not run in this interpreter"
    return sys.modules[name]


def _break_fmu_core(monkeypatch, fmu_paths, instance, core_name, t_bad, error):
    """Make the core inside an FMU raise ``error`` at ``t_bad``."""
    run_scenario("parking", stop_time=0.01, fmu_paths=fmu_paths)  # load the FMUs' modules
    core_class = getattr(_fmu_core_module(fmu_paths, instance), core_name)
    original = core_class.step

    def step(self, t, h):
        if t >= t_bad - 1e-12:
            raise error
        original(self, t, h)

    monkeypatch.setattr(core_class, "step", step)


def test_exception_inside_an_fmu_core_mid_run_fails_the_run_cleanly(tmp_path, monkeypatch, fmu_paths):
    _break_fmu_core(monkeypatch, fmu_paths, "controller", "ControllerCore", 0.3, RuntimeError("broken"))
    result = run_scenario("parking", stop_time=0.5, fmu_paths=fmu_paths, out_dir=tmp_path)
    assert result.run.status == "failed"
    assert "controller: fmi2DoStep(t=0.3, h=0.0001) returned fmi2Error" in result.run.reason
    assert "RuntimeError: broken" in result.run.reason
    _check_files(tmp_path, "failed", 3001)
    # The FMU was not left Fatal: it was terminated and freed normally.
    monkeypatch.undo()
    assert run_scenario("parking", stop_time=0.01, fmu_paths=fmu_paths).run.completed


def test_ctrl_c_inside_an_fmu_step_is_an_interruption(tmp_path, monkeypatch, fmu_paths):
    _break_fmu_core(monkeypatch, fmu_paths, "plant", "PlantCore", 0.2, KeyboardInterrupt())
    result = run_scenario("parking", stop_time=0.5, fmu_paths=fmu_paths, out_dir=tmp_path)
    assert result.run.status == "interrupted"
    _check_files(tmp_path, "interrupted", 2001)


def test_ctrl_c_keeps_the_csv_and_says_interrupted(capsys, tmp_path, monkeypatch, fmu_paths):
    class Interrupting:
        """A progress bar whose first update is hit by Ctrl-C."""

        hits = 0

        def __init__(self, label):
            pass

        def __call__(self, fraction):
            if Interrupting.hits == 0:
                Interrupting.hits += 1
                raise KeyboardInterrupt

    monkeypatch.setattr(cosim.scenarios.runner, "ProgressBar", Interrupting)
    out = tmp_path / "o"
    status = main(["run", "parking", "--stop-time", "0.5", "--out", str(out)] + built(fmu_paths, "plant", "controller"))
    printed, err = capsys.readouterr()
    assert status == 130 and "INTERRUPTED: interrupted at t = 0.2 s" in printed
    assert err.endswith("eps-cosim: interrupted\n"), err
    # The progress update comes every 2000 steps, after the rows so far were written.
    summary, data = _check_files(out, "interrupted", 2001)
    assert data["time"][-1] == pytest.approx(0.2) and summary["steps"] == 2000


def test_rerun_into_the_same_folder_leaves_nothing_of_the_earlier_run(tmp_path, monkeypatch, fmu_paths):
    first = run_scenario("parking", stop_time=0.05, fmu_paths=fmu_paths, out_dir=tmp_path)
    assert first.run.completed
    for name in ("result.csv", "tau_s.png", "summary.json"):
        assert (tmp_path / name).is_file()
    # A rerun that fails at its first step records only t = 0 and makes no plot:
    # the earlier plot must not stay behind as if it were this run's.
    _break_fmu_core(monkeypatch, fmu_paths, "plant", "PlantCore", 0.0, RuntimeError("broken"))
    second = run_scenario("parking", stop_time=0.05, fmu_paths=fmu_paths, out_dir=tmp_path)
    assert second.run.status == "failed"
    assert not (tmp_path / "tau_s.png").exists()
    summary, data = _check_files(tmp_path, "failed", 1)
    assert summary["plot"] is None and summary["steps"] == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.csv", "result.units.csv", "summary.json"]


@pytest.mark.parametrize("extra, note", [
    (["--step", "0.01", "--param", "controller.tau_s0=1000"],
     "no vibration index: the sample time 0.01 s is too coarse for the 15-100 Hz band"),
    (["--stop-time", "0.001"], "no vibration index: 11 samples are too few for the zero-phase band-pass"),
])
def test_a_run_without_a_vibration_index_still_writes_everything(capsys, tmp_path, extra, note):
    """A completed run too coarse or too short for the index: exit 0, every file, the reason."""
    out = tmp_path / "o"
    status = main(["run", "parking", "--cores", "--out", str(out), "--quiet", "--json", *extra])
    printed, err = capsys.readouterr()
    assert status == 0, err
    summary = json.loads(printed)
    assert summary["status"] == "completed" and summary["vibration_index"] is None
    assert summary["note"].startswith(note)
    assert json.loads((out / "summary.json").read_text())["note"] == summary["note"]
    assert (out / "result.csv").is_file() and (out / "tau_s.png").is_file()


@pytest.mark.parametrize("instance", ["controller", "system"])
def test_a_start_time_too_far_from_zero_for_the_sample_time_is_refused_not_a_hang(fmus, instance):
    # At t = 1e300 the samples start + k*Ts are all the same double: a step would never reach
    # the next one. Refused at exitInitializationMode, with the core's message.
    core = CORES[instance]()
    (expected,) = core._start_time_problem(1e300, core.Ts)
    with pytest.raises(ParameterError, match="too far from zero"):
        core.initialize(1e300)
    fmu = make(fmus, instance, logging_on=False)
    assert fmu.init(start=1e300) == ERROR
    assert fmu.errors()[0] == f"{core.SPEC.model_name}: {expected}"
    assert "1.49e+284 s apart" in expected and "Ts = " in expected
    fmu.free()
    # Far from zero but with room for the samples (doubles 1.2e-4 s apart at 1e12): it runs.
    fmu = make(fmus, instance)
    assert fmu.init(start=1e12) == OK
    assert fmu.step(1e12, H) == OK
    fmu.free()


def test_null_pointers_and_a_short_buffer_are_errors_with_a_message_not_a_crash(fmus):
    from fmpy.fmi2 import fmi2FMUstate

    fmu = make(fmus, "plant", logging_on=False)
    assert fmu.init() == OK
    dll, c = fmu.dll, fmu.c
    assert dll.fmi2GetFMUstate(c, None) == ERROR
    assert dll.fmi2FreeFMUstate(c, None) == ERROR
    state, size = fmi2FMUstate(), ctypes.c_size_t()
    assert dll.fmi2FreeFMUstate(c, ctypes.byref(state)) == OK  # a NULL state: nothing to free
    assert dll.fmi2GetFMUstate(c, ctypes.byref(state)) == OK and state.value is not None
    assert dll.fmi2SerializedFMUstateSize(c, None, ctypes.byref(size)) == ERROR
    assert dll.fmi2SerializedFMUstateSize(c, state, None) == ERROR
    assert dll.fmi2SerializedFMUstateSize(c, state, ctypes.byref(size)) == OK and size.value > 4
    short, whole = ctypes.create_string_buffer(4), ctypes.create_string_buffer(size.value)
    assert dll.fmi2SerializeFMUstate(c, state, short, 4) == ERROR
    assert dll.fmi2SerializeFMUstate(c, state, None, size.value) == ERROR
    assert dll.fmi2SerializeFMUstate(c, state, whole, size.value) == OK
    assert dll.fmi2FreeFMUstate(c, ctypes.byref(state)) == OK
    assert state.value is None  # FMI 2.0: NULL afterwards, so a second free is ignored
    assert dll.fmi2FreeFMUstate(c, ctypes.byref(state)) == OK
    values = (ctypes.c_double * 1)(1.0)
    vrs = (ctypes.c_uint * 1)(fmu.x.vr["tau_h"])
    assert dll.fmi2SetReal(c, None, 1, values) == ERROR
    assert dll.fmi2GetReal(c, vrs, 1, None) == ERROR
    assert dll.fmi2GetRealStatus(c, 2, None) == ERROR
    assert fmu.errors() == [
        "fmi2GetFMUstate: the state pointer is NULL; nothing was saved",
        "fmi2FreeFMUstate: the state pointer is NULL; nothing was freed",
        "fmi2SerializedFMUstateSize: the state is NULL",
        "fmi2SerializedFMUstateSize: the size pointer is NULL",
        f"fmi2SerializeFMUstate: the buffer has 4 bytes; the state needs {size.value} "
        "(fmi2SerializedFMUstateSize); nothing was written",
        "fmi2SerializeFMUstate: the byte vector is NULL; nothing was written",
        "fmi2SetReal: n = 1 but the vector of value references is NULL; nothing was set",
        "fmi2GetReal: n = 1 but the vector of values is NULL; nothing was read",
        "fmi2GetRealStatus: the value pointer is NULL"]
    assert fmu.step(0.0, H) == OK  # the instance is still usable
    fmu.free()
    driver = make(fmus, "driver", logging_on=False)
    strings = (ctypes.c_char_p * 1)(None)
    vr = (ctypes.c_uint * 1)(driver.x.vr["angle_table"])
    assert driver.dll.fmi2SetString(driver.c, vr, 1, strings) == ERROR
    assert driver.errors() == [f"fmi2SetString: the value for value reference {vr[0]} is NULL; nothing was set"]
    assert driver.init() == OK
    driver.free()


def test_a_null_instance_name_is_taken_as_empty_and_a_wrong_or_null_guid_refused_not_an_abort(fmu_paths, tmp_path):
    folder = str(extract(str(fmu_paths["plant"]), unzipdir=str(tmp_path / "plant")))
    program = textwrap.dedent(f"""
        import ctypes
        from fmpy import read_model_description
        from fmpy.fmi2 import FMU2Slave
        from cosim.hosting.fmu import fmi2_callbacks
        md = read_model_description({folder!r})
        fmu = FMU2Slave(guid=md.guid, unzipDirectory={folder!r}, modelIdentifier=md.coSimulation.modelIdentifier)
        log = []
        callbacks = fmi2_callbacks(log)
        uri = ("file://" + {folder!r} + "/resources").encode()
        c = fmu.dll.fmi2Instantiate(None, 1, md.guid.encode(), uri, ctypes.byref(callbacks), 0, 0)
        assert c is not None
        fmu.dll.fmi2FreeInstance(c)
        for guid in (None, b"{{bogus}}"):
            assert fmu.dll.fmi2Instantiate(b"x", 1, guid, uri, ctypes.byref(callbacks), 0, 0) is None
        print("ok")
        for status, message in log:
            print(message)
    """)
    done = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.startswith("ok\n"), done.stderr[-2000:]
    guid = read_model_description(str(fmu_paths["plant"])).guid
    assert done.stdout.splitlines()[1:] == [
        f"fmi2Instantiate: the GUID {quoted} is not this FMU's, {guid} (from its modelDescription.xml): the host "
        "read another FMU's description, or the FMU was rebuilt since" for quoted in ("(NULL)", '"{bogus}"')]


def test_an_unknown_value_reference_or_an_output_set_is_an_error_that_keeps_the_instance(fmus):
    fmu = make(fmus, "plant", logging_on=False)
    assert fmu.init() == OK
    dll, c, vr = fmu.dll, fmu.c, fmu.x.vr
    before = fmu.reals()
    refs = (ctypes.c_uint * 2)(vr["tau_h"], 9999)
    values = (ctypes.c_double * 2)(1.5, 2.0)
    assert dll.fmi2SetReal(c, refs, 2, values) == ERROR
    assert fmu.reals().tobytes() == before.tobytes()  # nothing set, tau_h neither
    assert dll.fmi2GetReal(c, refs, 2, values) == ERROR
    output = (ctypes.c_uint * 1)(vr["tau_s"])
    assert dll.fmi2SetReal(c, output, 1, values) == ERROR
    last = len(fmu.x.md.modelVariables) - 1
    assert fmu.errors() == [
        f"fmi2SetReal: no Real variable has value reference 9999 (this FMU's value references are 0 to {last}); "
        "nothing was set",
        f"fmi2GetReal: no Real variable has value reference 9999 (this FMU's value references are 0 to {last}); "
        "nothing was read",
        f"fmi2SetReal: tau_s (value reference {vr['tau_s']}) is an output: it cannot be set; nothing was set"]
    assert fmu.set_real({"tau_h": 1.5}) == OK and fmu.step(0.0, H) == OK  # still usable
    fmu.free()


def test_calls_out_of_order_are_errors_that_change_nothing(fmus):
    # FMI 2.0's order: setup, enter, exit, steps, terminate. pythonfmu took any order: an enter and
    # exit mid-run started the model again, a setup after initialisation let the time go back.
    fmu = make(fmus, "plant", logging_on=False)
    dll, c = fmu.dll, fmu.c
    assert dll.fmi2ExitInitializationMode(c) == ERROR
    assert dll.fmi2Terminate(c) == ERROR
    assert fmu.init() == OK
    assert fmu.set_real({"tau_h": 1.0}) == OK
    for k in range(10):
        assert fmu.step(k * 0.01, 0.01) == OK
    running = fmu.reals()
    assert dll.fmi2EnterInitializationMode(c) == ERROR
    assert dll.fmi2ExitInitializationMode(c) == ERROR
    assert dll.fmi2SetupExperiment(c, 0, 0.0, 0.0, 0, 0.0) == ERROR
    assert fmu.reals().tobytes() == running.tobytes()  # not started again
    assert fmu.step(0.0, 1e-3) == ERROR  # the time still cannot go back
    assert fmu.step(0.1, 0.01) == OK
    assert dll.fmi2Terminate(c) == OK
    assert dll.fmi2Terminate(c) == ERROR
    assert fmu.errors()[:5] == [
        "fmi2ExitInitializationMode: call fmi2EnterInitializationMode first; nothing was done",
        "fmi2Terminate: the instance is not initialised: call fmi2ExitInitializationMode first; nothing was done",
        "fmi2EnterInitializationMode: the instance is initialised already (fmi2Reset starts it again); "
        "nothing was done",
        "fmi2ExitInitializationMode: call fmi2EnterInitializationMode first; nothing was done",
        "fmi2SetupExperiment: it must come before fmi2EnterInitializationMode (fmi2Reset starts it again); "
        "nothing was done"]
    assert fmu.errors()[-1] == "fmi2Terminate: the instance is terminated already; nothing was done"
    # fmi2Reset starts the order again.
    assert dll.fmi2Reset(c) == OK and fmu.init() == OK and fmu.step(0.0, 1e-3) == OK
    dll.fmi2FreeInstance(c)


@pytest.mark.parametrize("kind", ["device", "pipe"])
def test_a_device_or_a_pipe_given_for_an_input_file_is_refused_before_it_is_read(capsys, tmp_path, kind):
    # /dev/zero was read without end (6 GB in 10 s, until the kernel's OOM killer), a pipe with
    # no writer hung forever.
    if kind == "device":
        special = Path("/dev/zero")
    else:
        special = tmp_path / "pipe.csv"
        os.mkfifo(special)
    root = Path(__file__).resolve().parent.parent
    scenario = tmp_path / "lane.toml"
    text = (root / "examples" / "scenarios" / "lane-change.toml").read_text()
    scenario.write_text(re.sub(r'file = "[^"]*"', f'file = "{special}"', text))
    out = tmp_path / "out"
    cases = [
        (["scenarios", "--check", scenario], "a table file must be one"),
        (["run", "--scenario-file", special, "--out", out], "a scenario file must be one"),
        (["run", "parking", "--fmu", f"plant={special}", "--out", out], "give the .fmu file"),
        (["identify", "--frf", special], "give a CSV file"),
    ]
    for argv, remedy in cases:
        line = _usage_error(capsys, argv)
        assert f"{special}" in line and "not a regular file" in line and remedy in line, line


@pytest.mark.parametrize("argv, env, text", [
    (["sweep", "--controller", "4", "--samples", "3", "--spread", "plant.J1=10%", "--workers", "100000"], None,
     "--workers 100000 is more than"),  # it forked processes without end
    (["reproduce", "--quick", "--seed", "-1"], None, "--seed -1 must be >= 0"),  # a ValueError of numpy's
    (["analyze", "--controller", "4", "--step", "1e308"], None, "--step 1e308 is over 1 s"),  # an OverflowError
    (["run", "parking", "--stop-time", "0.01"], {"EPS_COSIM_CACHE": "/dev/null"},
     "EPS_COSIM_CACHE=/dev/null: not a folder"),  # a FileExistsError
], ids=["workers", "seed", "analyze-step", "cache"])
def test_out_of_range_options_are_usage_errors_naming_them(capsys, tmp_path, monkeypatch, argv, env, text):
    for name, value in (env or {}).items():
        monkeypatch.setenv(name, value)
    line = _usage_error(capsys, argv + (["--out", tmp_path / "out"] if argv[0] in ("sweep", "reproduce", "run")
                                       else []))
    assert text in line, line
    assert not (tmp_path / "out").exists()


def test_design_refuses_a_kv_no_controller_can_have(capsys):
    assert _usage_error(capsys, ["design", "--kv", "1e308"]) == (
        "eps-cosim: error: --kv 1e308: K_v = 1e+308 is out of range: must be >= 0 and <= 1e+06")


def test_an_output_path_that_cannot_be_written_is_named_as_given(capsys, tmp_path):
    # export-ssp named its hidden temporary file (/proc/.x.ssp.0lwijhao); build --out FILE was a FileExistsError.
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    assert _usage_error(capsys, ["export-ssp", "--out", "/proc/x.ssp"]) == (
        "eps-cosim: error: cannot write /proc/x.ssp: No such file or directory")
    assert _usage_error(capsys, ["build", "--out", a_file]) == f"eps-cosim: error: --out {a_file}: is a file; give a folder"


def test_output_paths_that_cannot_be_what_they_are_for_are_refused_before_any_work(capsys, tmp_path):
    # They were an OSError's class and errno after the work (reproduce --out FILE, identify
    # --write-frf DIR after its runs), or a NotADirectoryError.
    a_file, a_folder = tmp_path / "a_file", tmp_path / "a_folder"
    a_file.write_text("")
    a_folder.mkdir()
    for argv, line in [
            (["reproduce", "--out", a_file], f"--out {a_file}: is a file; give a folder"),
            (["analyze", "--controller", "4", "--plot", a_file / "x"], f"--plot {a_file / 'x'}: is inside {a_file}, "
                                                                        "a file; give a folder"),
            (["identify", "--synthetic", "--plot", a_file], f"--plot {a_file}: is a file; give a folder"),
            (["identify", "--synthetic", "--write-frf", a_folder], f"--write-frf {a_folder}: is a folder; give a "
                                                                   "file name"),
            (["identify", "--synthetic", "--write-timeseries", a_file / "t.csv"],
             f"--write-timeseries {a_file / 't.csv'}: is inside {a_file}, a file; give a file name")]:
        assert _usage_error(capsys, argv) == f"eps-cosim: error: {line}", argv
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "a_folder"] and not list(a_folder.iterdir())


def test_an_os_error_the_commands_do_not_foresee_is_one_line_naming_the_file(capsys, tmp_path):
    long_name = tmp_path / ("a" * 300)
    assert main(["run", "parking", "--cores", "--stop-time", "0.01", "--quiet", "--out", str(long_name)]) == 1
    assert capsys.readouterr().err == f"eps-cosim: error: {long_name}: File name too long\n"


def test_sizes_that_could_never_fit_in_memory_are_usage_errors_not_memory_errors(capsys, tmp_path):
    # Each was "MemoryError: Unable to allocate ... TiB" (exit 1) after the work had begun.
    out = tmp_path / "s"
    line = _usage_error(capsys, ["sweep", "--controller", "4", "--spread", "plant.J1=10%", "--samples", str(10**12),
                                 "--out", out])
    assert "a Latin hypercube keeps a permutation of all its samples" in line and "at most 10,000,000" in line
    assert not out.exists()
    assert _usage_error(capsys, ["design", "--popsize", "1001"]).startswith(
        "eps-cosim: error: --popsize '1001' must be <= 1000: ")
    assert _usage_error(capsys, ["design", "--robust", "--spread", "plant.J1=10%", "--samples", str(10**9)]).startswith(
        "eps-cosim: error: --samples '1000000000' must be <= 100000: ")


def test_a_monte_carlo_sweep_of_a_trillion_cars_draws_only_the_ones_it_runs(tmp_path):
    from cosim.base.paper import TABLE_IV
    from cosim.studies.sweep import SweepError, SweepSpec, run_sweep

    with pytest.raises(SweepError, match="at most 10,000,000"):
        SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1}, samples=10**7 + 1)
    spec = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1}, samples=10**12, method="mc")
    result = run_sweep(spec, tmp_path / "s", in_process=True, limit=3, plots=False, progress=False)
    assert result.status == "partial" and [row["sample"] for row in result.rows] == [0, 1, 2]


def test_what_the_fmu_does_not_offer_is_refused_with_a_message_and_the_instance_goes_on(fmus):
    # pythonfmu refused these with fmi2Error and no word, whatever loggingOn said.
    fmu = make(fmus, "plant", logging_on=False)
    assert fmu.init() == OK
    dll, c = fmu.dll, fmu.c
    vr = (ctypes.c_uint * 1)(fmu.x.vr["tau_s"])
    value = (ctypes.c_double * 1)()
    order = (ctypes.c_int * 1)(1)
    status = ctypes.c_int()
    assert dll.fmi2GetDirectionalDerivative(c, vr, 1, vr, 1, value, value) == ERROR
    assert dll.fmi2SetRealInputDerivatives(c, vr, 1, order, value) == ERROR
    assert dll.fmi2GetRealOutputDerivatives(c, vr, 1, order, value) == ERROR
    assert dll.fmi2CancelStep(c) == ERROR
    assert dll.fmi2GetStatus(c, 0, ctypes.byref(status)) == ERROR
    assert [m.split(": this FMU does not offer it: ")[0] for m in fmu.errors()] == [
        "fmi2GetDirectionalDerivative", "fmi2SetRealInputDerivatives", "fmi2GetRealOutputDerivatives",
        "fmi2CancelStep", "fmi2GetStatus"]
    assert "providesDirectionalDerivative is false" in fmu.errors()[0]
    assert fmu.step(0.0, H) == OK
    fmu.free()
