"""The FMUs against bad input and misuse from other hosts: refused with fmi2Error or NULL and a
logged reason, never fmi2OK with a wrong answer, never a crash.

Raw FMI 2.0 calls through fmpy's ctypes functions (statuses are returned, not raised), with the
helpers of ``test_robustness``.  What could crash a process before the fixes runs in a subprocess.
"""

import ctypes
import json
import math
import os
import shutil
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import extract
from test_robustness import ERROR, OK, Extracted, H, make, seal

from cosim.hosting.fmu import fmi2_callbacks


@pytest.fixture(scope="module")
def fmus(fmu_paths, tmp_path_factory):
    return {name: Extracted(path, tmp_path_factory.mktemp(name)) for name, path in fmu_paths.items()}


# --- a step whose result is not finite --------------------------------------------------------

HUGE_INPUTS = [
    ("plant", {"tau_h": 1e308}),
    ("plant", {"tau_l": -1e308}),
    ("controller", {"tau_s": 1e308}),
    ("tire", {"theta_2": 1e308, "v_car": 10.0}),
    ("driver", {"theta_1": 1e308}),
]


@pytest.mark.parametrize("instance, inputs", HUGE_INPUTS, ids=[f"{i}-{'-'.join(v)}" for i, v in HUGE_INPUTS])
def test_a_step_whose_result_is_not_finite_is_refused_with_the_state_unchanged(fmus, instance, inputs):
    fmu = make(fmus, instance)
    assert fmu.init() == OK
    fmu.drive(0, 10)
    outputs = [fmus[instance].reals.index(v.name) for v in fmu.x.md.modelVariables if v.causality == "output"]
    before, state_before = fmu.reals(), fmu.state_json()
    assert fmu.set_real(inputs) == OK
    assert fmu.step(10 * H, H) == ERROR
    (message,) = fmu.errors()
    assert "not finite" in message and "the state is unchanged" in message
    assert fmu.reals()[outputs].tobytes() == before[outputs].tobytes()
    state_after = fmu.state_json()
    for name in inputs:
        state_after["core"][name] = state_before["core"][name]
    assert state_after == state_before
    # Finite inputs again: the instance goes on.
    rows = fmu.drive(10, 15)
    assert np.all(np.isfinite(rows))
    fmu.free()


# --- FMU state deserialisation ----------------------------------------------------------------

def _flipped(data):
    """data with one bit of its payload flipped (a 0.0 made 2.0: still valid JSON and a valid state)."""
    at = data.index(b"0.0")
    return data[:at] + b"2" + data[at + 1:]


def _bad_states(good, driver_state):
    def edited(change):
        state = json.loads(json.dumps(good))
        change(state)
        return seal(json.dumps(state).encode())

    return {
        "a string for a Real": (edited(lambda s: s["core"].__setitem__("theta_1", "1.0")),
                                "theta_1 is a str"),
        "NaN": (edited(lambda s: s["core"].__setitem__("omega_2", math.nan)), "omega_2 = nan is not finite"),
        "a Driver state": (seal(json.dumps(driver_state).encode()), "a state of 'Driver', not of EpsPlant"),
        "a missing key": (edited(lambda s: s["core"].pop("tau_a")), "missing tau_a"),
        "an unknown key": (edited(lambda s: s["core"].__setitem__("evil", 1.0)), "unknown evil"),
        "a bool for a Real": (edited(lambda s: s["core"].__setitem__("J1", True)), "J1 is a bool"),
        "an invalid parameter": (edited(lambda s: s["core"].__setitem__("J1", 0.0)), "J1 = 0.0 is out of range"),
        "a list for a Real": (edited(lambda s: s.__setitem__("time", [1.0])), "time is a list"),
        "not JSON": (seal(b"\xff{not json"), "not a serialized FMU state"),
        "a JSON list": (seal(b"[1, 2]"), "not a dict"),
        "no CRC-32": (json.dumps(good).encode(), "no CRC-32 at their end"),
        "one bit flipped": (_flipped(seal(json.dumps(good).encode())), "CRC-32 does not match"),
    }


def test_deserialising_an_invalid_state_is_an_error_and_keeps_the_instance(fmus):
    plant, driver = make(fmus, "plant"), make(fmus, "driver")
    assert plant.init() == OK and driver.init() == OK
    plant.drive(0, 10)
    driver_state = driver.state_json()
    good = plant.state_json()
    expected = plant.reals()
    for case, (data, reason) in _bad_states(good, driver_state).items():
        del plant.log[:]
        handle = ctypes.c_void_p()
        buffer = ctypes.create_string_buffer(data, len(data))
        status = plant.dll.fmi2DeSerializeFMUstate(plant.c, buffer, len(data), ctypes.byref(handle))
        assert status == ERROR, case
        (message,) = plant.errors()
        assert reason in message, (case, message)
        # Nothing changed and nothing is pending: the instance answers as before.
        assert plant.reals().tobytes() == expected.tobytes(), case
    # A good state still loads, and the instance steps on.
    data = seal(json.dumps(good).encode())
    handle = plant.fmu.deSerializeFMUstate(data)
    assert plant.dll.fmi2SetFMUstate(plant.c, handle) == OK
    plant.fmu.freeFMUstate(handle)
    assert np.all(np.isfinite(plant.drive(10, 12)))
    plant.free()
    driver.free()


def _edited(good, change):
    state = json.loads(json.dumps(good))
    change(state["core"])
    return seal(json.dumps(state).encode())


DAMAGED_DERIVED = {
    "controller": [
        (lambda c: c.__setitem__("_tolerance", -1e-320), "_tolerance is not what its parameters give"),
        (lambda c: c["_coefficients"].__setitem__(0, 2.0), "_coefficients is not what its parameters give"),
        (lambda c: c.__setitem__("_sample_count", -5), "its sample count is not a whole number from 0"),
        (lambda c: c.__setitem__("_next_sample", c["_next_sample"] + 1.0), "its next sample is not where"),
        (lambda c: c.__setitem__("_memory", c["_memory"] + [0.0]), "one number per section"),
        (lambda c: c.__setitem__("start_time", 1e300), "cannot start the model: EpsController: the start time"),
    ],
    "system": [
        (lambda c: c.__setitem__("_tolerance", -1e-320), "_tolerance is not what its parameters give"),
        (lambda c: c.__setitem__("_vib_sum", -1.0), "its vibration sums are not"),
        (lambda c: c["_controller"].__setitem__("_tolerance", 0.0),
         "inner EpsController (_controller): _tolerance is not what its parameters give"),
    ],
}


@pytest.mark.parametrize("instance", sorted(DAMAGED_DERIVED))
def test_a_state_whose_derived_values_or_sample_count_are_not_its_parameters_is_refused(fmus, instance):
    # Values that setup derives from the parameters (a filter's coefficients, a tolerance) and
    # the sample count are in a state too: made up, they could hang a step (a negative
    # tolerance did, in EpsSystem). A state must hold them as its parameters give them.
    fmu = make(fmus, instance)
    assert fmu.init() == OK

    def drive(k0, k1):
        for k in range(k0, k1):
            assert fmu.set_real({"tau_s" if instance == "controller" else "tau_h": 2.0 + 0.1 * k}) == OK
            assert fmu.step(k * H, H) == OK
        return fmu.reals()

    drive(0, 25)
    good = fmu.state_json()
    expected = fmu.reals()
    for change, reason in DAMAGED_DERIVED[instance]:
        del fmu.log[:]
        data = _edited(good, change)
        handle = ctypes.c_void_p()
        buffer = ctypes.create_string_buffer(data, len(data))
        assert fmu.dll.fmi2DeSerializeFMUstate(fmu.c, buffer, len(data), ctypes.byref(handle)) == ERROR, reason
        (message,) = fmu.errors()
        assert reason in message, (reason, message)
        assert fmu.reals().tobytes() == expected.tobytes()
    handle = fmu.fmu.deSerializeFMUstate(seal(json.dumps(good).encode()))  # the state as taken is fine
    assert fmu.dll.fmi2SetFMUstate(fmu.c, handle) == OK
    fmu.fmu.freeFMUstate(handle)
    assert np.all(np.isfinite(drive(25, 30)))
    fmu.free()


def test_a_state_handle_of_another_model_is_refused(fmus):
    plant, tire = make(fmus, "plant"), make(fmus, "tire")
    assert plant.init() == OK and tire.init() == OK
    handle = tire.fmu.getFMUstate()
    assert plant.dll.fmi2SetFMUstate(plant.c, handle) == ERROR
    (message,) = plant.errors()
    assert "a state of 'TireLoad', not of EpsPlant" in message
    tire.fmu.freeFMUstate(handle)
    assert np.all(np.isfinite(plant.drive(0, 3)))
    plant.free()
    tire.free()


def test_after_reset_a_restored_state_keeps_its_parameters_fixed(fmus):
    plant = make(fmus, "plant")
    assert plant.init() == OK
    plant.drive(0, 5)
    saved = plant.fmu.getFMUstate()
    assert plant.dll.fmi2Reset(plant.c) == OK
    assert plant.dll.fmi2SetFMUstate(plant.c, saved) == OK
    assert plant.set_real({"J1": 0.0}) == ERROR
    assert "J1 is a parameter (variability fixed)" in plant.errors()[-1]
    # The restored instance continues where the state was taken.
    assert np.all(np.isfinite(plant.drive(5, 8)))
    plant.fmu.freeFMUstate(saved)
    plant.free()


# --- calls out of order and bad arguments -----------------------------------------------------

def test_null_debug_logging_category_is_an_error_not_an_abort(fmus):
    plant = make(fmus, "plant")
    categories = (ctypes.c_char_p * 2)(b"logStatusError", None)
    assert plant.dll.fmi2SetDebugLogging(plant.c, 1, 2, categories) == ERROR
    assert "category 2 of 2 is NULL" in plant.errors()[-1]
    assert plant.dll.fmi2SetDebugLogging(plant.c, 1, 1, None) == ERROR
    assert plant.init() == OK
    plant.free()


def test_do_step_and_set_real_after_terminate_are_errors(fmus):
    plant = make(fmus, "plant")
    assert plant.init() == OK
    plant.drive(0, 3)
    assert plant.dll.fmi2Terminate(plant.c) == OK
    assert plant.step(3 * H, H) == ERROR
    assert "fmi2DoStep after fmi2Terminate" in plant.errors()[-1]
    assert plant.set_real({"tau_h": 1.0}) == ERROR
    assert "fmi2SetReal after fmi2Terminate" in plant.errors()[-1]
    plant.dll.fmi2FreeInstance(plant.c)


def test_a_communication_point_that_goes_back_is_refused(fmus):
    for instance in ("plant", "controller"):
        fmu = make(fmus, instance)
        assert fmu.init() == OK
        fmu.drive(0, 10)
        before = fmu.reals()
        assert fmu.step(5 * H, H) == ERROR
        assert fmu.errors()[-1].startswith("doStep(t = 0.005, h = 0.001): the communication point must be where "
                                           "the last step ended, t = 0.01")  # (0.010000000000000002: a sum)
        assert fmu.errors()[-1].endswith(" (within 1e-09 relative); restore a saved FMU state to go elsewhere")
        assert fmu.reals().tobytes() == before.tobytes()
        # Rounding is not going back: t = 10*H computed another way continues.
        assert fmu.step(sum([H] * 10), H) == OK
        fmu.free()


def _instantiate(extracted, uri, kind=1, logging_on=0):
    """fmi2Instantiate through the FMU's library; returns (component or None, log)."""
    log = []
    callbacks = fmi2_callbacks(log)
    probe = make_probe(extracted)
    dll = probe.dll
    component = dll.fmi2Instantiate(b"probe", kind, extracted.md.guid.encode(),
                                    uri if isinstance(uri, bytes) else uri.encode("utf-8"),
                                    ctypes.byref(callbacks), 0, logging_on)
    if component:
        dll.fmi2FreeInstance(component)
    probe.free()
    return bool(component), [message for _, message in log]


def make_probe(extracted):
    raw = make({"x": extracted}, "x", "holder")
    return raw


def test_instantiating_as_model_exchange_is_refused(fmus):
    folder = Path(fmus["plant"].dir) / "resources"
    made, log = _instantiate(fmus["plant"], folder.as_uri(), kind=0)
    assert not made
    assert "co-simulation only" in log[-1]


def _copy_to(extracted, folder):
    shutil.copytree(extracted.dir, folder)
    return Path(folder) / "resources"


def test_resource_uris_are_decoded_per_rfc_8089(fmus, tmp_path):
    plant = fmus["plant"]
    resources = Path(plant.dir) / "resources"
    spaced = _copy_to(plant, tmp_path / "a dir ü")
    good = {
        "file:///": resources.as_uri(),
        "file:/ (no authority)": "file:" + str(resources),
        "file://localhost/": "file://localhost" + str(resources),
        "trailing slash": resources.as_uri() + "/",
        "percent-encoded space and non-ASCII": spaced.as_uri(),
    }
    for case, uri in good.items():
        made, log = _instantiate(plant, uri)
        assert made, (case, uri, log)
    bad = {
        "http": ("http://example.com/resources", "is not a file URI"),
        "empty": ("", "no resource location was given"),
        "another host": ("file://server" + str(resources), "names the host server"),
        "a relative path": ("resources", "is not a file URI"),
        "bad percent-encoding": (resources.as_uri() + "%zz", "bad percent-encoding"),
        "a missing folder": ((tmp_path / "nowhere").as_uri(), "does not exist"),
    }
    for case, (uri, reason) in bad.items():
        made, log = _instantiate(plant, uri)
        assert not made, case
        assert any(reason in m for m in log), (case, log)


_C_LOCALE_HOST = textwrap.dedent('''
    import ctypes, json, os, sys
    from fmpy import read_model_description
    from fmpy.fmi2 import FMU2Slave
    from cosim.hosting.fmu import fmi2_callbacks
    fmu_path, folder = sys.argv[1], sys.argv[2]
    md = read_model_description(fmu_path)
    log = []
    callbacks = fmi2_callbacks(log)
    slave = FMU2Slave(guid=md.guid, unzipDirectory=folder, modelIdentifier=md.coSimulation.modelIdentifier,
                      instanceName="c")
    uri = b"file://" + os.fsencode(folder) + b"/resources"  # raw UTF-8 bytes, not percent-encoded
    component = slave.dll.fmi2Instantiate(b"c", 1, md.guid.encode(), uri, ctypes.byref(callbacks), 0, 0)
    status = slave.dll.fmi2SetupExperiment(component, 0, 0.0, 0.0, 0, 0.0) if component else None
    print(json.dumps({"made": bool(component), "status": status, "log": [m for _, m in log]}))
''')


def test_a_raw_utf8_resource_path_works_under_the_c_locale(fmu_paths, tmp_path):
    folder = tmp_path / "ünïcode"
    extract(str(fmu_paths["plant"]), unzipdir=str(folder))
    env = dict(os.environ, LC_ALL="C", LANG="C", PYTHONUTF8="0", PYTHONCOERCECLOCALE="0")
    result = subprocess.run([sys.executable, "-c", _C_LOCALE_HOST, str(fmu_paths["plant"]), str(folder)],
                            capture_output=True, text=True, timeout=120, env=env)
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["made"] and report["status"] == OK, report


def test_an_fmu_whose_slave_script_is_missing_is_not_instantiated(fmus, tmp_path):
    resources = _copy_to(fmus["plant"], tmp_path / "broken")
    module = (resources / "slavemodule.txt").read_text().strip()
    (resources / f"{module}.py").unlink()
    made, log = _instantiate(fmus["plant"], resources.as_uri())
    assert not made
    assert any(f"{module}.py (named by slavemodule.txt) is missing" in m for m in log), log


# --- errors reach the logger whatever loggingOn says ------------------------------------------

def test_fmpy_simulate_with_logging_off_prints_the_reason(fmu_paths):
    fmpy = shutil.which("fmpy", path=str(Path(sys.executable).parent)) or shutil.which("fmpy")
    command = ([fmpy] if fmpy else [sys.executable, "-m", "fmpy.command_line"]) + [
        "simulate", str(fmu_paths["controller"]), "--start-values", "Ts", "-1"]
    result = subprocess.run(command, capture_output=True, text=True, timeout=120)
    output = result.stdout + result.stderr
    assert result.returncode != 0
    assert "Ts = -1.0 is out of range: must be >= 1e-07" in output, output[-3000:]


# --- two FMUs that ship different modules under one name --------------------------------------

_COLLISION_HOST = textwrap.dedent('''
    import json, sys
    from cosim.hosting.fmu import fmi2_callbacks
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave
    report = {}
    for label, path in zip(sys.argv[1::2], sys.argv[2::2]):
        md = read_model_description(path)
        log = []
        callbacks = fmi2_callbacks(log)
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(path), modelIdentifier=md.coSimulation.modelIdentifier,
                        instanceName=label)
        fmu.instantiate(callbacks=callbacks, loggingOn=False)
        fmu.dll.fmi2SetupExperiment(fmu.component, 0, 0.0, 0.0, 0, 0.0)
        fmu.dll.fmi2EnterInitializationMode(fmu.component)
        status = fmu.dll.fmi2ExitInitializationMode(fmu.component)
        report[label] = [status, [m for _, m in log]]
        report.setdefault("_keep", []).append((fmu, callbacks))
    report.pop("_keep")
    print(json.dumps(report))
''')


def _edited_plant(fmu_paths, target):
    """The plant FMU with its shipped core edited to raise from t = 0.5 s (same module names)."""
    with zipfile.ZipFile(fmu_paths["plant"]) as source, zipfile.ZipFile(target, "w") as edited:
        for info in source.infolist():
            data = source.read(info)
            if info.filename.startswith("resources/eps_core_") and info.filename.endswith("/plant.py"):
                text = data.decode()
                text = text.replace("    def step(self, t, h):\n",
                                    "    def step(self, t, h):\n        if t >= 0.5:\n"
                                    "            raise RuntimeError('edited')\n", 1)
                assert "edited" in text
                data = text.encode()
            edited.writestr(info, data)
    return target


@pytest.mark.parametrize("order", ["genuine first", "edited first"])
def test_fmus_shipping_different_modules_under_one_name_are_refused(fmu_paths, tmp_path, order):
    edited = _edited_plant(fmu_paths, tmp_path / "EpsPlant.fmu")
    pairs = [("controller", str(fmu_paths["controller"])), ("plant", str(edited))]
    if order == "edited first":
        pairs.reverse()
    argv = [item for pair in pairs for item in pair]
    result = subprocess.run([sys.executable, "-c", _COLLISION_HOST, *argv], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout.strip().splitlines()[-1])
    first, second = (label for label, _ in pairs)
    assert report[first][0] == OK
    status, log = report[second]
    assert status == ERROR
    assert "differs from the module of that name already loaded in this process" in log[0], log


# --- building without a C compiler ------------------------------------------------------------

_UNGUARDED_RUN = textwrap.dedent('''
    import json, math, sys
    from fmpy import simulate_fmu
    result = simulate_fmu(sys.argv[1], stop_time=0.01, output_interval=1e-3, start_values={"tau_h": 1.0})
    print(json.dumps({"rows": len(result), "finite": all(math.isfinite(r["theta_1"]) for r in result)}))
''')


def test_without_a_c_compiler_the_fmus_fall_back_to_pythonfmus_library(tmp_path, monkeypatch, capsys):
    from cosim.building.binary_patch import is_mended
    from cosim.building.pythonfmu import ALL_FMU_MODELS, validate
    from cosim.cli.main import main

    monkeypatch.setenv("CC", "/nonexistent/cc")
    monkeypatch.setattr("cosim.building.pythonfmu._warned_no_compiler", [])
    monkeypatch.setattr("cosim.building.pythonfmu._guard_libraries", {})
    assert main(["build", "--out", str(tmp_path)]) == 0
    printed, err = capsys.readouterr()
    (warning,) = err.strip().splitlines()  # one warning for the four FMUs
    assert warning.startswith("eps-cosim: warning: no C compiler ('/nonexistent/cc' was not found")
    assert "a refused step is fmi2Discard, a refused call and a Python failure fmi2Fatal (not fmi2Error" in warning
    assert printed.count("No problems found") == len(ALL_FMU_MODELS)
    plant = tmp_path / "EpsPlant.fmu"
    with zipfile.ZipFile(plant) as archive:
        names = archive.namelist()
        library = archive.read("binaries/linux64/EpsPlant.so")
    assert "binaries/linux64/EpsPlant.pythonfmu.so" not in names
    assert is_mended(library)  # pythonfmu's own library, mended at exit as always
    assert validate(plant) == []
    result = subprocess.run([sys.executable, "-c", _UNGUARDED_RUN, str(plant)], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    assert json.loads(result.stdout.strip().splitlines()[-1]) == {"rows": 11, "finite": True}


# --- memory per instantiate/free cycle --------------------------------------------------------

def test_an_instantiate_free_cycle_no_longer_leaves_a_slave_class_behind(fmus):
    """pythonfmu 0.7.0 executes the script again per instance and leaks about 2.3 kB of Python
    objects each time (docs/faults.md); the entry library keeps a freed instance and resets it for
    the next instantiation, so a cycle reaches pythonfmu's findClass no more."""
    import tracemalloc

    holder = make(fmus, "plant", "holder")  # keeps the library loaded
    log = []
    callbacks = fmi2_callbacks(log)
    x = fmus["plant"]
    uri = (Path(x.dir) / "resources").as_uri().encode()

    def cycle():
        component = holder.dll.fmi2Instantiate(b"cycle", 1, x.md.guid.encode(), uri, ctypes.byref(callbacks), 0, 0)
        assert component
        holder.dll.fmi2FreeInstance(component)

    for _ in range(20):
        cycle()
    n = 300
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for _ in range(n):
            cycle()
        growth = (tracemalloc.get_traced_memory()[0] - before) / n
    finally:
        tracemalloc.stop()
    assert growth < 200, f"{growth:.0f} bytes per cycle"
    holder.free()
