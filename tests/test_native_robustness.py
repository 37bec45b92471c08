"""Bad input on the native FMUs: as the pythonfmu FMUs do it (tests/test_robustness.py), and better.

Over both FMI versions of the native FMUs (the ``fmus`` fixture; FMI 3.0 through
``fmi3_view``, which makes each FMI 2.0 call as the FMI 3.0 one that does the same).
Raw FMI calls through ctypes, so that every status is seen: a refused
step is fmi2Error with the state unchanged; bad parameters are refused at
exitInitializationMode with the core's own message; finite values that
would give a non-finite result are refused; every error reaches the logger
whatever loggingOn says; the GUID, the resource URI, call order and saved
states are checked; memory does not grow; instances are independent across
threads.
"""

import ctypes
import math
import threading
from pathlib import Path

import fmi3_view
import numpy as np
import pytest
from test_robustness import INSTANCES, Extracted, Raw, inputs_at

from cosim.hosting.fmu import fmi2_callbacks
from cosim.models import CORES

OK, ERROR = 0, 3
H = 1e-3


class Extracted2(Extracted):
    version = 2


@pytest.fixture(scope="module", params=[2, 3], ids=["fmi2", "fmi3"])
def fmus(request, native_fmu_paths, native3_fmu_paths, tmp_path_factory):
    """The native FMUs, extracted: FMI 2.0, then FMI 3.0."""
    paths, kind = (native_fmu_paths, Extracted2) if request.param == 2 else (native3_fmu_paths, fmi3_view.Extracted3)
    return {name: kind(path, tmp_path_factory.mktemp(name)) for name, path in paths.items()}


@pytest.fixture(scope="module")
def fmus2(native_fmu_paths, tmp_path_factory):
    """The FMI 2.0 native FMUs, for what is FMI 2.0's own (fmi2Instantiate's GUID, fmuType and resource URI;
    FMI 3.0's instantiation: tests/test_native_fmi3.py)."""
    return {name: Extracted2(path, tmp_path_factory.mktemp(name)) for name, path in native_fmu_paths.items()}


class Native(Raw):
    """A raw instance of a native FMU; its state compared as serialised bytes.  An FMI 3.0 FMU's
    instance is made through :mod:`fmi3_view`."""

    def __init__(self, extracted, name="raw", logging_on=True):
        if getattr(extracted, "version", 2) == 2:
            super().__init__(extracted, name, logging_on)
            return
        self.x = extracted
        self.log = []
        self.fmu, self.c, self.dll = fmi3_view.instance(extracted, name, logging_on, self.log)
        self._callbacks = ctypes.c_void_p()  # what fmi2Instantiate is given: the view logs through its own

    def state_bytes(self):
        state = self.fmu.getFMUstate()
        data = bytes(self.fmu.serializeFMUstate(state))
        self.fmu.freeFMUstate(state)
        return data


def make(fmus, instance, name="raw", **kwargs):
    raw = Native(fmus[instance], name, **kwargs)
    raw.instance = instance
    return raw


@pytest.mark.parametrize("instance", INSTANCES)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_native_nonfinite_input_is_an_error_and_keeps_the_state(fmus, instance, bad):
    reference, fmu = make(fmus, instance, "reference"), make(fmus, instance, "faulty")
    assert reference.init() == OK and fmu.init() == OK
    reference.drive(0, 20)
    fmu.drive(0, 20)
    expected = reference.drive(20, 30)
    name = fmus[instance].inputs[-1]
    before = fmu.reals()
    assert fmu.set_real({name: bad}) == OK
    assert fmu.step(20 * H, H) == ERROR
    (message,) = fmu.errors()
    assert f"input {name} = {bad!r} at t = 0.02 is not finite" in message and "state is unchanged" in message
    keep = [i for i, n in enumerate(fmus[instance].reals) if n != name]
    assert fmu.reals()[keep].tobytes() == before[keep].tobytes()
    np.testing.assert_array_equal(fmu.drive(20, 30), expected)  # a retry goes on as if nothing happened
    reference.free()
    fmu.free()


OVERFLOWING_INPUTS = {
    "plant": {"tau_h": 1e308, "tau_a_ref": 0.0, "tau_l": -1e308},
    "controller": {"tau_s": 1.7e308, "v_car": 0.0},
    "tire": {"theta_2": 1e308, "v_car": 0.0},
    "driver": {"theta_1": -1e308, "omega_1": 1e308},
}


@pytest.mark.parametrize("instance", INSTANCES)
def test_native_finite_input_with_a_nonfinite_result_is_refused_not_answered_with_nan(fmus, instance):
    """The core steps to inf/NaN here; the native FMU refuses the step and keeps its state."""
    params = {"tire": {"mode": 2}, "controller": {"tau_a_max": 1e12}}.get(instance, {})
    core = CORES[instance](**params)
    core.initialize(0.0)
    for name, value in OVERFLOWING_INPUTS[instance].items():
        setattr(core, name, value)
    core.step(0.0, H)
    assert not all(math.isfinite(getattr(core, v.name)) for v in core.SPEC.outputs)  # the core does overflow
    fmu = make(fmus, instance)
    assert fmu.init(params) == OK
    assert fmu.set_real(OVERFLOWING_INPUTS[instance]) == OK
    assert fmu.step(0.0, H) == ERROR
    (message,) = fmu.errors()
    assert "would make the state or an output non-finite" in message and "state is unchanged" in message
    assert np.all(np.isfinite(fmu.reals()[[fmus[instance].reals.index(v.name) for v in core.SPEC.outputs]]))
    assert fmu.set_real(inputs_at(instance, 0)) == OK
    after = fmu.state_bytes()
    fmu.free()
    fresh = make(fmus, instance)
    assert fresh.init(params) == OK and fresh.set_real(inputs_at(instance, 0)) == OK
    assert after == fresh.state_bytes()  # nothing of the refused step stayed
    fresh.free()


BAD_PARAMETERS = [
    ("plant", {"J1": 0.0, "C1": -1.0}),
    ("plant", {"h_max": math.nan}),
    ("plant", {"K": math.inf}),
    ("controller", {"n_sections": 5}),
    ("controller", {"Ts": -1e-4, "tau_a_max": 0.0, "kv_points": 0}),
    ("tire", {"mode": 3, "theta_max": 0.0}),
    ("driver", {"Kp": 2e4, "amplitude": 20.0, "frequency": -1.0}),
    ("driver", {"manoeuvre": 6}),
]


@pytest.mark.parametrize("instance, params", BAD_PARAMETERS)
def test_native_bad_parameters_are_refused_at_exit_initialization_with_the_cores_message(fmus, instance, params):
    core = CORES[instance](**params)
    expected = f"{core.SPEC.model_name}: " + "; ".join(core.problems())
    fmu = make(fmus, instance, logging_on=False)
    assert fmu.init(params) == ERROR
    assert fmu.errors() == [expected]
    # A failed instance refuses to step, can be reset and initialised again with good parameters.
    assert fmu.step(0.0, H) == ERROR and "before exitInitializationMode" in fmu.errors()[-1]
    assert fmu.dll.fmi2Reset(fmu.c) == OK
    assert fmu.init() == OK
    fmu.drive(0, 3)
    fmu.free()


CROSS_PARAMETER_PROBLEMS = [
    ("controller", {"kv_speed_3": 2.0}, "kv_speed_3 = 2.0 must be > kv_speed_2 = 2.7778: the K_v speed table "
     "must increase strictly"),
    ("driver", {"manoeuvre": 5}, "manoeuvre 5 (table) needs an angle_table"),
    ("driver", {"angle_table": "0,0; 1"}, "angle_table entry 2 '1' is not 'time,angle'"),
    ("driver", {"angle_table": "0,0; 0x1,1"}, "angle_table entry 2 '0x1,1' is not numeric"),
    ("driver", {"angle_table": "0,0; 1,nan"}, "angle_table entry 2 (1.0, nan) is not finite"),
    ("driver", {"angle_table": "0,0; 1,-Infinity"}, "angle_table entry 2 (1.0, -inf) is not finite"),
    ("driver", {"angle_table": "0,0; 1,nan; 2"}, "angle_table entry 3 '2' is not 'time,angle'"),
    ("driver", {"angle_table": "0,0; 1,13"}, "angle_table entry 2: the angle 13.0 rad is beyond +-12.5664 rad"),
    ("driver", {"angle_table": "0,0; 1_,1"}, "angle_table entry 2 '1_,1' is not numeric"),
    ("driver", {"angle_table": "0,0; 0,1"}, "angle_table times must increase: entry 2 has 0.0 after 0.0"),
    ("driver", {"angle_table": "0,0; 0.001,1"}, "the angle changes faster than 100 rad/s"),
    ("driver", {"angle_table": " ; ; ", "manoeuvre": 5}, "angle_table has no 'time,angle' entries"),
    ("driver", {"angle_table": " \t ", "manoeuvre": 5}, "manoeuvre 5 (table) needs an angle_table"),
    ("driver", {"manoeuvre": 3, "rate": 0.0}, "ramp: rate must not be 0"),
    ("driver", {"manoeuvre": 2, "rise_time": 0.001, "amplitude": 1.0}, "rises faster than 100 rad/s"),
    ("driver", {"manoeuvre": 1, "angle_table": "0,0"}, "angle_table is given but manoeuvre 1 does not use it"),
]


@pytest.mark.parametrize("instance, params, text", CROSS_PARAMETER_PROBLEMS)
def test_native_checks_spanning_parameters_match_the_core(fmus, instance, params, text):
    core = CORES[instance](**params)
    assert core.problems()  # the core refuses them too
    fmu = make(fmus, instance)
    assert fmu.init(params) == ERROR
    (message,) = fmu.errors()
    assert message == f"{core.SPEC.model_name}: {core.problems()[0]}"
    assert text in message
    fmu.free()


@pytest.mark.parametrize("table", ["0,0; 1e-5,0", "0,0; 1e1_0,1", " +.5 , -1.25e-1 ;\t1.5,+0.25;;", "0,1_0.0"])
def test_native_driver_reads_tables_as_pythons_float_does(fmus, table):
    core = CORES["driver"](angle_table=table)
    core.initialize(0.0)
    fmu = make(fmus, "driver")
    assert fmu.init({"angle_table": table}) == OK, fmu.errors()
    for k in range(40):
        t = k * 0.05
        core.step(t, 0.05)
        assert fmu.step(t, 0.05) == OK
        assert list(fmu.fmu.getReal([fmus["driver"].vr["theta_ref"]])) == [core.theta_ref]
    fmu.free()


def test_native_finite_start_values_with_a_nonfinite_initial_output_are_refused(fmus):
    core = CORES["tire"](mode=2, theta_2=1e308)
    core.initialize(0.0)
    assert math.isinf(core.tau_l)  # the core computes it
    fmu = make(fmus, "tire")
    assert fmu.init({"mode": 2, "theta_2": 1e308}) == ERROR
    (message,) = fmu.errors()
    assert "give a non-finite initial output" in message
    fmu.free()


def test_native_errors_reach_the_logger_with_logging_off(fmus):
    fmu = make(fmus, "plant", logging_on=False)
    assert fmu.step(0.0, H) == ERROR
    assert fmu.init({"J1": -1.0}) == ERROR
    assert len(fmu.errors()) == 2
    # Also after fmi2SetDebugLogging(off, only some categories).
    categories = (ctypes.c_char_p * 1)(b"logStatusWarning")
    assert fmu.dll.fmi2SetDebugLogging(fmu.c, 0, 1, categories) == OK
    assert fmu.dll.fmi2DoStep(fmu.c, 0.0, H, 1) == ERROR
    assert len(fmu.errors()) == 3
    fmu.free()


def test_native_call_order_errors_are_refused(fmus):
    fmu = make(fmus, "controller")
    dll, c = fmu.dll, fmu.c
    assert dll.fmi2ExitInitializationMode(c) == ERROR and "call fmi2EnterInitializationMode first" in fmu.errors()[-1]
    assert dll.fmi2SetDebugLogging(c, 1, 2, None) == ERROR and "categories is NULL" in fmu.errors()[-1]
    unknown = (ctypes.c_char_p * 1)(b"logNothing")
    assert dll.fmi2SetDebugLogging(c, 1, 1, unknown) == ERROR and "unknown log category" in fmu.errors()[-1]
    assert fmu.init() == OK
    assert dll.fmi2SetupExperiment(c, 0, 0.0, 0.0, 0, 0.0) == ERROR
    fmu.drive(0, 5)
    # A parameter after initialisation; an output; a value reference that does not exist.
    assert fmu.set_real({"Ts": 1e-3}) == ERROR and "Ts is a parameter (variability fixed)" in fmu.errors()[-1]
    assert fmu.set_real({"tau_a_ref": 1.0}) == ERROR and "tau_a_ref is an output" in fmu.errors()[-1]
    vr = (ctypes.c_uint * 1)(999)
    value = (ctypes.c_double * 1)(0.0)
    assert dll.fmi2GetReal(c, vr, 1, value) == ERROR and "no variable has value reference 999" in fmu.errors()[-1]
    vr[0] = fmus["controller"].vr["n_sections"]
    assert dll.fmi2GetReal(c, vr, 1, value) == ERROR and "n_sections, a Integer, not a Real" in fmu.errors()[-1]
    # A communication point that goes backwards.
    assert fmu.step(0.001, H) == ERROR and "must be where the last step ended, t = 0.005" in fmu.errors()[-1]
    assert dll.fmi2Terminate(c) == OK
    assert fmu.step(5 * H, H) == ERROR and "terminated" in fmu.errors()[-1]
    dll.fmi2FreeInstance(c)


def test_native_sets_are_all_or_nothing(fmus):
    """A set with one value reference that may not be set sets none of the others (as the pythonfmu
    FMUs' entry library does): before, the values ahead of it were set."""
    fmu = make(fmus, "controller")
    vr = fmus["controller"].vr
    n_sections = (ctypes.c_uint * 1)(vr["n_sections"])
    before = (ctypes.c_int * 1)()
    assert fmu.dll.fmi2GetInteger(fmu.c, n_sections, 1, before) == OK
    # before initialisation: an Integer parameter and a Real's value reference
    both = (ctypes.c_uint * 2)(vr["n_sections"], vr["tau_s"])
    assert fmu.dll.fmi2SetInteger(fmu.c, both, 2, (ctypes.c_int * 2)(before[0] - 1, 0)) == ERROR
    assert "not a Integer" in fmu.errors()[-1]
    after = (ctypes.c_int * 1)()
    assert fmu.dll.fmi2GetInteger(fmu.c, n_sections, 1, after) == OK and after[0] == before[0]
    assert fmu.init() == OK
    fmu.drive(0, 3)
    tau_s = list(fmu.fmu.getReal([vr["tau_s"]]))
    # after initialisation: an input, then a parameter, then an output
    for other in ("Ts", "tau_a_ref"):
        assert fmu.set_real({"tau_s": tau_s[0] + 7.0, other: 1e-3}) == ERROR
        assert list(fmu.fmu.getReal([vr["tau_s"]])) == tau_s, other
    assert fmu.set_real({"tau_s": tau_s[0] + 7.0}) == OK  # alone it is set
    assert list(fmu.fmu.getReal([vr["tau_s"]])) == [tau_s[0] + 7.0]
    fmu.free()


def _instantiate(extracted, log, guid=None, kind=1, uri=None, logging_on=True):
    callbacks = fmi2_callbacks(log)
    library = ctypes.CDLL(str(Path(extracted.dir) / "binaries" / "linux64" /
                              f"{extracted.md.coSimulation.modelIdentifier}.so"))
    library.fmi2Instantiate.restype = ctypes.c_void_p
    library.fmi2Instantiate.argtypes = [ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_char_p,
                                        ctypes.c_void_p, ctypes.c_int, ctypes.c_int]
    library.fmi2FreeInstance.argtypes = [ctypes.c_void_p]
    handle = library.fmi2Instantiate(b"x", kind, (guid or extracted.md.guid).encode(),
                                     None if uri is None else uri.encode(), ctypes.addressof(callbacks), 0,
                                     int(logging_on))
    if handle:
        library.fmi2FreeInstance(handle)
    return handle


def test_native_guid_and_interface_type_are_checked_at_instantiate(fmus2):
    log = []
    assert not _instantiate(fmus2["tire"], log, guid="{00000000-0000-0000-0000-000000000000}")
    assert "does not match this FMU's" in log[-1][1]
    assert not _instantiate(fmus2["tire"], log, guid=fmus2["plant"].md.guid)
    assert not _instantiate(fmus2["tire"], log, kind=0)
    assert "co-simulation FMU only" in log[-1][1]
    assert _instantiate(fmus2["tire"], log)


@pytest.mark.parametrize("uri, path", [
    ("file:///tmp/a%20b/%C3%BC%2Fres", "/tmp/a b/ü/res"),
    ("file:/tmp/x", "/tmp/x"),
    ("file://localhost/tmp/x%25", "/tmp/x%"),
    ("file:///C:/models/r%C3%A9s", "C:/models/rés"),
    ("file:///tmp/caf\u00e9", "/tmp/caf\u00e9"),
])
def test_native_resource_uris_are_decoded(fmus2, uri, path):
    log = []
    assert _instantiate(fmus2["plant"], log, uri=uri)
    assert any(f"resources at '{path}'" in message for _, message in log), log


@pytest.mark.parametrize("uri, why", [
    ("http://example.com/r", "not a file: URI"),
    ("file://server/share/r", "names a host other than localhost"),
    ("file:relative/r", "not absolute"),
    ("file:///tmp/a%2", "not followed by two hexadecimal digits"),
    ("file:///tmp/a%zz", "not followed by two hexadecimal digits"),
    ("file:///tmp/a%00b", "NUL"),
])
def test_native_malformed_resource_uri_gives_null_with_a_message(fmus2, uri, why):
    log = []
    assert not _instantiate(fmus2["plant"], log, uri=uri, logging_on=False)
    assert why in log[-1][1] and uri in log[-1][1]


def test_native_damaged_or_foreign_serialised_states_are_refused(fmus):
    plant, tire = make(fmus, "plant"), make(fmus, "tire")
    assert plant.init() == OK and tire.init() == OK
    plant.drive(0, 10)
    tire.drive(0, 10)
    state = plant.fmu.getFMUstate()
    good = bytes(plant.fmu.serializeFMUstate(state))
    foreign = bytes(tire.fmu.serializeFMUstate(tire.fmu.getFMUstate()))
    before = plant.state_bytes()
    damaged = {
        "truncated": (good[:-1], "does not match the size"),
        "padded": (good + b"\0", "does not match the size"),
        "short": (good[:20], "too short"),
        "magic": (b"X" + good[1:], "not a serialised FMU state"),
        "version": (good[:8] + b"\x07" + good[9:], "another version"),
        "model": (foreign, "GUID differs"),
    }
    for name, (data, why) in damaged.items():
        out = ctypes.c_void_p()
        buffer = (ctypes.c_char * len(data)).from_buffer_copy(data)
        assert plant.dll.fmi2DeSerializeFMUstate(plant.c, buffer, len(data), ctypes.byref(out)) == ERROR, name
        assert why in plant.errors()[-1], (name, plant.errors()[-1])
    assert plant.state_bytes() == before
    restored = plant.fmu.deSerializeFMUstate(good)
    plant.fmu.setFMUstate(restored)
    assert plant.state_bytes() == good
    plant.fmu.freeFMUstate(restored)
    plant.fmu.freeFMUstate(state)
    plant.free()
    tire.free()


def _resident_kb():
    with open("/proc/self/statm") as file:
        return int(file.read().split()[1]) * 4


def test_native_no_memory_growth_over_10000_cycles_with_a_table_and_saved_states(fmus):
    """Instantiate, initialise with an angle table, step, save/serialise/restore, reset, free: 10,000 times."""
    host = make(fmus, "driver", logging_on=False)  # keeps the library loaded; raw calls below
    dll, md = host.dll, fmus["driver"].md
    table = "; ".join(f"{k * 0.01:.2f},{0.3 * math.sin(k / 7):.6f}" for k in range(200)).encode()
    vr = (ctypes.c_uint * 1)(fmus["driver"].vr["angle_table"])
    text = (ctypes.c_char_p * 1)(table)
    size = ctypes.c_size_t()

    def cycle():
        c = dll.fmi2Instantiate(b"cycle", 1, md.guid.encode(), b"file:///tmp", ctypes.byref(host._callbacks), 0, 0)
        assert c
        assert dll.fmi2SetupExperiment(c, 0, 0.0, 0.0, 0, 0.0) == OK
        assert dll.fmi2EnterInitializationMode(c) == OK
        assert dll.fmi2SetString(c, vr, 1, text) == OK
        assert dll.fmi2ExitInitializationMode(c) == OK
        assert dll.fmi2DoStep(c, 0.0, H, 1) == OK
        state, again = ctypes.c_void_p(), ctypes.c_void_p()
        assert dll.fmi2GetFMUstate(c, ctypes.byref(state)) == OK
        assert dll.fmi2SerializedFMUstateSize(c, state, ctypes.byref(size)) == OK
        data = (ctypes.c_char * size.value)()
        assert dll.fmi2SerializeFMUstate(c, state, data, size) == OK
        assert dll.fmi2DeSerializeFMUstate(c, data, size, ctypes.byref(again)) == OK
        assert dll.fmi2SetFMUstate(c, again) == OK
        assert dll.fmi2FreeFMUstate(c, ctypes.byref(again)) == OK
        assert dll.fmi2FreeFMUstate(c, ctypes.byref(state)) == OK
        assert dll.fmi2Reset(c) == OK
        dll.fmi2FreeInstance(c)

    for _ in range(1000):
        cycle()
    early = _resident_kb()
    for _ in range(10_000):
        cycle()
    assert _resident_kb() - early < 1024  # kB: a leaked table (3.2 kB) a cycle would be 32 MB
    host.free()


def test_native_deserialising_into_a_state_given_back_reuses_it_without_a_leak(fmus):
    plant = make(fmus, "plant")
    assert plant.init() == OK
    plant.drive(0, 10)
    data = bytes(plant.fmu.serializeFMUstate(plant.fmu.getFMUstate()))
    buffer = (ctypes.c_char * len(data)).from_buffer_copy(data)
    state = ctypes.c_void_p()
    assert plant.dll.fmi2DeSerializeFMUstate(plant.c, buffer, len(data), ctypes.byref(state)) == OK
    first = state.value
    for _ in range(1000):
        assert plant.dll.fmi2DeSerializeFMUstate(plant.c, buffer, len(data), ctypes.byref(state)) == OK
    early = _resident_kb()
    for _ in range(100_000):
        plant.dll.fmi2DeSerializeFMUstate(plant.c, buffer, len(data), ctypes.byref(state))
    assert state.value == first  # the same state, refilled
    assert _resident_kb() - early < 1024  # kB: a state lost each time would be several MB
    plant.fmu.setFMUstate(state.value)
    assert plant.state_bytes() == data
    assert plant.dll.fmi2FreeFMUstate(plant.c, ctypes.byref(state)) == OK and state.value is None
    plant.free()


def test_native_instances_are_independent_across_threads(fmus):
    plant = fmus["plant"]

    def run(k, results):
        fmu = Native(plant, f"thread{k}", logging_on=False)
        assert fmu.init({"K": 100.0 + k}) == OK
        rows = []
        for i in range(3000):
            assert fmu.set_real({"tau_h": math.sin(i * 1e-3 * (k + 1)), "tau_a_ref": 0.0, "tau_l": 0.0}) == OK
            assert fmu.step(i * 1e-4, 1e-4) == OK
            rows.append(fmu.reals())
        fmu.free()
        results[k] = np.array(rows)

    alone = {}
    for k in range(4):
        run(k, alone)
    together = {}
    threads = [threading.Thread(target=run, args=(k, together)) for k in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    for k in range(4):
        assert np.array_equal(alone[k], together[k])
    assert not np.array_equal(alone[0], alone[1])


def test_native_step_needing_too_many_internal_steps_is_refused(fmus):
    fmu = make(fmus, "plant")
    assert fmu.init() == OK
    before = fmu.state_bytes()
    assert fmu.step(0.0, 1e4) == ERROR
    assert "internal steps of 0.0001 s, more than 10000000" in fmu.errors()[-1]
    assert fmu.state_bytes() == before
    fmu.free()


_LOCALE_HOST = r"""
import locale, sys
locale.setlocale(locale.LC_ALL, "de_DE.UTF-8")  # as a German host application may
assert locale.localeconv()["decimal_point"] == ","
from cosim.hosting.components import ComponentError
from cosim.hosting.fmu import FmuComponent

def driver(table):
    fmu = FmuComponent("driver", sys.argv[1])
    fmu.set("manoeuvre", 5)
    fmu.set("angle_table", table)
    return fmu

from array import array
fmu = driver("0, 0; 0.5, 0.25; 1.0, 0.5")
fmu.initialize(0.0, 1.0)
step, values = fmu.bind_step(), array("d", [0.0])
for k in range(5001):
    assert step(k * 1e-4, 1e-4) in (0, None)
fmu.output_reader(["theta_ref"], values, 0)()
print(repr(values[0]))
fmu.terminate()
try:
    driver("0, 0; 0.5, 20.5").initialize(0.0, 1.0)
except ComponentError as error:
    print(error)
"""


@pytest.mark.parametrize("version", [2, 3])
def test_native_fmus_read_and_write_numbers_with_a_point_in_a_host_whose_locale_writes_a_comma(
        native_fmu_paths, native3_fmu_paths, tmp_path, version):
    import os
    import subprocess
    import sys

    from helpers import comma_locale

    locales = comma_locale(tmp_path / "locales")
    path = (native_fmu_paths if version == 2 else native3_fmu_paths)["driver"]
    done = subprocess.run([sys.executable, "-c", _LOCALE_HOST, str(path)],
                          capture_output=True, text=True, env={**os.environ, "LOCPATH": locales})
    assert done.returncode == 0, done.stderr
    angle, message = done.stdout.strip().splitlines()
    assert float(angle) == pytest.approx(0.25 + 0.5 * 1e-4 / 1.0, rel=1e-6)  # the table read as written
    assert "20.5 rad" in message and "20,5" not in message  # and its numbers written back with a point
    assert "beyond +-12.5664 rad" in message  # the bound too (printf's %g, then the point put back)


@pytest.mark.parametrize("instance", ["controller", "system"])
def test_native_start_time_too_far_from_zero_for_the_sample_time_is_refused_as_the_core_does(fmus, instance):
    core = CORES[instance]()
    (expected,) = core._start_time_problem(1e300, core.Ts)
    fmu = make(fmus, instance, logging_on=False)
    assert fmu.init(start=1e300) == ERROR
    assert fmu.errors() == [f"{core.SPEC.model_name}: {expected}"]
    fmu.free()
    fmu = make(fmus, instance)
    assert fmu.init(start=1e12) == OK
    assert fmu.step(1e12, H) == OK
    fmu.free()


_FUZZ = r'''
import ctypes, math, struct, sys
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
from cosim.hosting.fmu import fmi2_callbacks
path = sys.argv[1]
md = read_model_description(path)
outputs = [v.valueReference for v in md.modelVariables if v.causality == "output" and v.type in ("Real", "Float64")]
log = []
if md.fmiVersion == "3.0":  # FMI 2.0's calls made as FMI 3.0's (tests/fmi3_view.py)
    import tempfile
    sys.path.insert(0, sys.argv[2])
    import fmi3_view
    fmu, c, dll = fmi3_view.instance(fmi3_view.Extracted3(path, tempfile.mkdtemp()), "fuzz", False, log)
else:
    callbacks = fmi2_callbacks(log)
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(path), modelIdentifier=md.coSimulation.modelIdentifier)
    fmu.instantiate(callbacks=callbacks)
    dll, c = fmu.dll, fmu.component
assert dll.fmi2SetupExperiment(c, 0, 0.0, 0.0, 0, 0.0) == 0
assert dll.fmi2EnterInitializationMode(c) == 0
assert dll.fmi2ExitInitializationMode(c) == 0
for k in range(30):
    assert dll.fmi2DoStep(c, k * 1e-3, 1e-3, 1) == 0
good = bytes(fmu.serializeFMUstate(fmu.getFMUstate()))


def fnv1a(data):
    h = 14695981039346656037
    for byte in data:
        h = ((h ^ byte) * 1099511628211) & 0xFFFFFFFFFFFFFFFF
    return h


def restore(data):
    data = data[:-8] + struct.pack("=Q", fnv1a(data[:-8]))  # sealed again: the checks behind the checksum
    state = ctypes.c_void_p()
    buffer = (ctypes.c_char * len(data)).from_buffer_copy(data)
    if dll.fmi2DeSerializeFMUstate(c, buffer, len(data), ctypes.byref(state)) != 0:
        return False
    taken = dll.fmi2SetFMUstate(c, state) == 0
    dll.fmi2FreeFMUstate(c, ctypes.byref(state))
    return taken


taken = tried = 0
for at in range(128, len(good) - 15, 4):  # past the header: the core's bytes, each double's in turn
    for value in (math.nan, 1e300, -1e300, -1.0, 0.0):
        data = bytearray(good)
        data[at:at + 8] = struct.pack("<d", value)
        tried += 1
        if restore(bytes(data)):
            taken += 1
            if dll.fmi2DoStep(c, 30e-3, 1e-3, 1) == 0:
                assert all(math.isfinite(y) for y in fmu.getReal(outputs)), (at, value)
        assert restore(good)
print(taken, tried)
'''


@pytest.mark.parametrize("version", [2, 3])
@pytest.mark.parametrize("instance", ["plant", "controller", "tire", "driver", "system", "vehicle"])
def test_a_damaged_native_state_is_refused_or_steps_safely_never_a_crash_hang_or_nan(native_fmu_paths,
                                                                                    native3_fmu_paths, instance,
                                                                                    version):
    # Every double of a saved state's core, in turn, made NaN, +-1e300, -1 or 0 behind a valid
    # header: fmi2SetFMUstate refuses it (a parameter out of range, a count that is not one, what
    # the parameters derive not as they derive it), or the next step is taken with finite
    # outputs or refused. Before, a section count of 10^6 crashed the host and Ts = 0 hung it.
    import subprocess
    import sys

    path = (native_fmu_paths if version == 2 else native3_fmu_paths)[instance]
    done = subprocess.run([sys.executable, "-c", _FUZZ, str(path), str(Path(__file__).parent)], capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    taken, tried = map(int, done.stdout.split())
    assert 0 < taken < tried  # some are harmless (an output the step recomputes), some refused
