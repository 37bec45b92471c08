"""The native FMUs as FMI 3.0 co-simulation FMUs (issue 32, item 2): built from the same sources as
the FMI 2.0 ones, the same interface, valid, their states, FMI 3.0's own checks, and runs through
the master, the command line, scenario files and SSPs bit for bit equal to FMI 2.0.

The bad-input tests run over FMI 3.0 too (tests/test_native_robustness.py, test_fmu_time_and_states.py).
"""

import ctypes
import subprocess
import sys
import zipfile

import pytest
from fmpy import extract, read_model_description
from fmpy.fmi3 import FMU3Slave, fmi3IntermediateUpdateCallback, fmi3LogMessageCallback

from cosim.building.pythonfmu import validate

OK, ERROR = 0, 3
INSTANCES = ["plant", "controller", "tire", "driver", "system", "vehicle"]
_TYPES = {"Float64": "Real", "Int32": "Integer", "String": "String"}


@pytest.mark.parametrize("instance", INSTANCES)
def test_fmi3_fmus_are_valid_fmi3_source_fmus_of_the_same_sources(native_fmu_paths, native3_fmu_paths, instance):
    path = native3_fmu_paths[instance]
    assert validate(path) == []
    md = read_model_description(str(path))
    assert md.fmiVersion == "3.0" and md.coSimulation is not None and md.modelExchange is None
    assert md.coSimulation.canGetAndSetFMUstate and md.coSimulation.canSerializeFMUstate
    with zipfile.ZipFile(path) as three, zipfile.ZipFile(native_fmu_paths[instance]) as two:
        names = set(three.namelist())
        model = md.coSimulation.modelIdentifier
        assert f"binaries/x86_64-linux/{model}.so" in names
        assert "sources/eps_fmi3.c" in names and "sources/eps_fmi2.c" not in names
        build = three.read("sources/buildDescription.xml").decode()
        listed = sorted(name[len("sources/"):] for name in names if name.endswith(".c"))
        assert all(f'<SourceFile name="{name}" />' in build for name in listed), build
        # The same sources but the entry file (and eps_model.h, which holds the GUID).
        for name in names:
            if name.startswith("sources/") and name.endswith((".c", ".h")) and name not in (
                    "sources/eps_fmi3.c", "sources/eps_model.h"):
                assert three.read(name) == two.read(name), name


def _fields(thing):
    return {key: getattr(thing, key) for key in getattr(thing, "__slots__", ()) if key != "__weakref__"} or vars(thing)


def _unknowns(group, by_vr):
    return {by_vr[u.variable.valueReference]: sorted(by_vr[d.valueReference] for d in u.dependencies)
            for u in group}


@pytest.mark.parametrize("instance", INSTANCES)
def test_fmi3_fmus_have_the_fmi2_fmus_variables_units_ranges_and_model_structure(native_fmu_paths,
                                                                               native3_fmu_paths, instance):
    two = read_model_description(str(native_fmu_paths[instance]))
    three = read_model_description(str(native3_fmu_paths[instance]))
    for key in ("modelName", "description", "author", "license", "variableNamingConvention"):
        assert getattr(three, key) == getattr(two, key), key
    assert three.coSimulation.modelIdentifier == two.coSimulation.modelIdentifier
    (time,) = [v for v in three.modelVariables if v.causality == "independent"]
    assert (time.name, time.type, time.unit, time.valueReference) == ("time", "Float64", "s",
                                                                        len(two.modelVariables))
    declared = [v for v in three.modelVariables if v is not time]
    assert len(declared) == len(two.modelVariables)
    for a, b in zip(two.modelVariables, declared):
        assert _TYPES[b.type] == a.type, a.name
        for key in ("name", "valueReference", "description", "causality", "variability", "initial", "unit", "min",
                    "max", "start"):
            assert getattr(b, key) == getattr(a, key), (a.name, key)
    units = {u.name: _fields(u.baseUnit) for u in two.unitDefinitions}
    units3 = {u.name: _fields(u.baseUnit) for u in three.unitDefinitions}
    assert units3 == {**units, "s": units3["s"]} and units3["s"]["s"] == 1
    assert _fields(three.defaultExperiment) == _fields(two.defaultExperiment)
    by_vr = {v.valueReference: v.name for v in three.modelVariables}
    by_vr2 = {v.valueReference: v.name for v in two.modelVariables}
    assert _unknowns(three.outputs, by_vr) == _unknowns(two.outputs, by_vr2)
    assert _unknowns(three.initialUnknowns, by_vr) == _unknowns(two.initialUnknowns, by_vr2)
    assert _unknowns(three.outputs, by_vr)  # there are outputs, and they have dependencies listed


class Instance:
    """An FMI 3.0 native FMU instance through fmpy's FMU3Slave, its messages in ``log``."""

    def __init__(self, path, tmp_path, **options):
        self.md = read_model_description(str(path))
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.log = []

        def log_message(environment, status, category, message):
            self.log.append((status, message.decode()))

        self.fmu = FMU3Slave(guid=self.md.guid, unzipDirectory=extract(str(path), unzipdir=str(tmp_path)),
                             modelIdentifier=self.md.coSimulation.modelIdentifier)
        self.fmu.instantiate(loggingOn=True, logMessage=log_message, **options)

    def call(self, name, *args):
        """A raw call's status (fmpy raises on an error)."""
        return getattr(self.fmu.dll, name)(self.fmu.component, *args)

    def refs(self, *names):
        return (ctypes.c_uint32 * len(names))(*[self.vr[n] for n in names])


def test_fmi3_state_get_set_and_serialise_restore_bit_for_bit(native3_fmu_paths, tmp_path):
    plant = Instance(native3_fmu_paths["plant"], tmp_path)
    fmu = plant.fmu
    fmu.enterInitializationMode(startTime=0.0)
    fmu.exitInitializationMode()
    outputs = [plant.vr[n] for n in ("theta_1", "omega_1", "tau_s", "tau_a")]

    def steps(k0, k1):
        rows = []
        for k in range(k0, k1):
            fmu.setFloat64([plant.vr["tau_h"], plant.vr["tau_a_ref"]], [2.0 * (k % 7 - 3), 0.5 * k])
            assert fmu.doStep(k * 1e-3, 1e-3)[3] == pytest.approx((k + 1) * 1e-3, abs=1e-15)
            rows.append(fmu.getFloat64(outputs))
        return rows

    steps(0, 10)
    state = fmu.getFMUState()
    data = bytes(fmu.serializeFMUState(state))
    first = steps(10, 30)
    fmu.setFMUState(state)
    assert steps(10, 30) == first  # the same floats, ==
    restored = fmu.deserializeFMUState(data)
    fmu.setFMUState(restored)
    assert fmu.getFloat64([plant.vr["time"]]) == [9 * 1e-3 + 1e-3]  # time, the independent variable: where it is
    assert steps(10, 30) == first
    assert bytes(fmu.serializeFMUState(restored)) == data
    fmu.freeFMUState(restored)
    fmu.freeFMUState(state)


def test_an_fmi2_state_is_refused_by_the_fmi3_fmu(native_fmu_paths, native3_fmu_paths, tmp_path):
    from fmpy.fmi2 import FMU2Slave

    md2 = read_model_description(str(native_fmu_paths["plant"]))
    two = FMU2Slave(guid=md2.guid, unzipDirectory=extract(str(native_fmu_paths["plant"]), unzipdir=str(tmp_path / "2")),
                    modelIdentifier="EpsPlant")
    two.instantiate()
    data = bytes(two.serializeFMUstate(two.getFMUstate()))
    three = Instance(native3_fmu_paths["plant"], tmp_path / "3")
    buffer = (ctypes.c_uint8 * len(data)).from_buffer_copy(data)
    state = ctypes.c_void_p()
    assert three.call("fmi3DeserializeFMUState", buffer, len(data), ctypes.byref(state)) == ERROR
    assert three.log[-1][1] == ("fmi3DeserializeFMUState: the serialised state cannot be used: it was saved by "
                                "another model or another build (the GUID differs)")


def _instantiate(path, tmp_path, token=None, event_mode=False, required=0, exchange=False):
    md = read_model_description(str(path))
    folder = str(extract(str(path), unzipdir=str(tmp_path)))
    library = ctypes.CDLL(f"{folder}/binaries/x86_64-linux/{md.coSimulation.modelIdentifier}.so")
    log = []
    callback = fmi3LogMessageCallback(lambda env, status, category, message: log.append((status, message.decode())))
    token = (token or md.guid).encode()
    for name in ("fmi3InstantiateCoSimulation", "fmi3InstantiateModelExchange"):
        getattr(library, name).restype = ctypes.c_void_p
    library.fmi3FreeInstance.argtypes = [ctypes.c_void_p]
    if exchange:
        handle = library.fmi3InstantiateModelExchange(b"x", token, None, False, True, None, callback)
    else:
        refs = (ctypes.c_uint32 * max(1, required))()
        handle = library.fmi3InstantiateCoSimulation(b"x", token, folder.encode() + b"/resources/", False, True,
                                                     ctypes.c_bool(event_mode), False, refs,
                                                     ctypes.c_size_t(required), None, callback,
                                                     fmi3IntermediateUpdateCallback())
    if handle:
        library.fmi3FreeInstance(ctypes.c_void_p(handle))
    return handle, log


def test_fmi3_instantiation_checks_the_token_and_refuses_what_the_fmu_does_not_have(native3_fmu_paths, tmp_path):
    path = native3_fmu_paths["tire"]
    handle, log = _instantiate(path, tmp_path / "a")
    assert handle and any("resources at '" in message for _, message in log)
    handle, log = _instantiate(path, tmp_path / "b", token="{00000000-0000-0000-0000-000000000000}")
    assert not handle and "instantiation token {00000000-0000-0000-0000-000000000000} does not match" in log[-1][1]
    handle, log = _instantiate(path, tmp_path / "c", token=read_model_description(
        str(native3_fmu_paths["plant"])).guid)
    assert not handle and "from different builds" in log[-1][1]
    handle, log = _instantiate(path, tmp_path / "d", event_mode=True)
    assert not handle and "has no event mode" in log[-1][1] and log[-1][0] == ERROR
    handle, log = _instantiate(path, tmp_path / "e", required=2)
    assert not handle and "2 required intermediate variables cannot be served" in log[-1][1]
    handle, log = _instantiate(path, tmp_path / "f", exchange=True)
    assert not handle and "co-simulation FMU only" in log[-1][1]


def test_fmi3_calls_are_checked_as_strictly_as_fmi2s(native3_fmu_paths, tmp_path):
    c = Instance(native3_fmu_paths["controller"], tmp_path)
    n = ctypes.c_size_t
    value = (ctypes.c_double * 2)()
    # nValues must be the number of value references: every variable is a scalar
    assert c.call("fmi3GetFloat64", c.refs("Ts"), n(1), value, n(2)) == ERROR
    assert "nValues is 2 but there are 1 value references" in c.log[-1][1]
    # a type the FMU has none of; time, which only fmi3GetFloat64 may read
    flag = (ctypes.c_bool * 1)()
    assert c.call("fmi3GetBoolean", c.refs("Ts"), n(1), flag, n(1)) == ERROR
    assert "Ts, a Float64, not a Boolean" in c.log[-1][1]
    assert c.call("fmi3GetFloat32", c.refs("Ts"), n(1), (ctypes.c_float * 1)(), n(1)) == ERROR
    assert c.call("fmi3GetInt32", c.refs("time"), n(1), (ctypes.c_int32 * 1)(), n(1)) == ERROR
    assert c.call("fmi3SetFloat64", c.refs("time"), n(1), value, n(1)) == ERROR
    assert "time, the independent variable" in c.log[-1][1]
    assert c.call("fmi3EnterEventMode") == ERROR and "hasEventMode" in c.log[-1][1]
    assert c.call("fmi3ExitInitializationMode") == ERROR
    assert "call fmi3EnterInitializationMode first" in c.log[-1][1]
    c.fmu.enterInitializationMode(startTime=0.25)
    assert c.call("fmi3EnterInitializationMode", False, 0.0, 0.0, False, 0.0) == ERROR
    c.fmu.exitInitializationMode()
    outs = [ctypes.c_bool(), ctypes.c_bool(), ctypes.c_bool(), ctypes.c_double()]
    assert c.call("fmi3DoStep", 0.25, 1e-3, True, *map(ctypes.byref, outs)) == OK
    assert [o.value for o in outs] == [False, False, False, 0.251]
    # the same time-jump refusal as FMI 2.0's, word for word
    assert c.call("fmi3DoStep", 0.3, 1e-3, True, *map(ctypes.byref, outs)) == ERROR
    assert c.log[-1][1] == ("doStep(t = 0.3, h = 0.001): the communication point must be where the last step "
                            "ended, t = 0.251 (within 1e-09 relative); restore a saved FMU state to go elsewhere")
    assert outs[3].value == 0.251  # lastSuccessfulTime: where the refused step left it
    assert c.call("fmi3DoStep", 0.251, 1e-3, True, None, None, None, None) == ERROR
    assert "one is NULL" in c.log[-1][1]
    assert c.call("fmi3SetFloat64", c.refs("Ts"), n(1), value, n(1)) == ERROR
    assert "it cannot change after fmi3ExitInitializationMode" in c.log[-1][1]
    assert c.call("fmi3Terminate") == OK
    assert c.call("fmi3DoStep", 0.251, 1e-3, True, *map(ctypes.byref, outs)) == ERROR
    assert "no step can follow fmi3Terminate (fmi3Reset starts again)" in c.log[-1][1]


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "cosim", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=900)


def test_run_parking_fmu_all_fmi3_writes_the_same_result_csv_as_fmi2(native_fmu_paths, native3_fmu_paths, tmp_path):
    for version in ("2", "3"):
        done = _cli("run", "parking", "--native", "--fmu-all", "--fmi", version, "--stop-time", "1", "--no-plot",
                    "--quiet", "--out", f"out{version}", cwd=tmp_path)
        assert done.returncode == 0, done.stderr
    two, three = (tmp_path / "out2" / "result.csv").read_bytes(), (tmp_path / "out3" / "result.csv").read_bytes()
    assert two == three and len(two.splitlines()) == 10002


def test_fmi3_is_for_the_native_fmus_only(tmp_path):
    for args in (["run", "parking", "--fmi", "3"], ["build", "--fmi", "3"],
                 ["export-ssp", "parking", "--fmi", "3", "--out", "x.ssp"]):
        done = _cli(*args, cwd=tmp_path)
        assert done.returncode == 2, (args, done.stderr)
        assert done.stderr.count("\n") == 1 and "FMI 3.0 is for the native FMUs" in done.stderr, done.stderr
    done = _cli("run", "parking", "--native", "--fmi", "4", cwd=tmp_path)
    assert done.returncode == 2 and "invalid choice: 4" in done.stderr


def test_a_scenario_file_with_fmi_3_runs_its_native_instances_as_fmi3_fmus(native_fmu_paths, native3_fmu_paths,
                                                                          tmp_path):
    from cosim.scenarios import scenario_file

    text = """stop_time = 0.3
step = 1e-4
speed = 0.0
{fmi}
[manoeuvre]
kind = "sine"
angle_unit = "rad"
amplitude = 2.0
frequency = 0.5
[instances.plant]
kind = "native"
[instances.controller]
kind = "native"
[instances.driver]
kind = "native"
"""
    two = scenario_file.loads(text.format(fmi=""))
    three = scenario_file.loads(text.format(fmi="fmi = 3"))
    assert (two.fmi_version, three.fmi_version) == (2, 3)
    assert three.all_fmu_paths()["plant"] == native3_fmu_paths["plant"]
    assert "fmi = 3" in scenario_file.dumps(three) and "fmi" not in scenario_file.dumps(two)
    results = [scenario_file.run(found, plot=False).run.data for found in (two, three)]
    assert results[0].tobytes() == results[1].tobytes()
    with pytest.raises(scenario_file.ScenarioFileError, match=r"fmi: is 3, but instances.controller.kind is "
                                                              "'pythonfmu'"):
        scenario_file.loads(text.format(fmi="fmi = 3").replace('[instances.controller]\nkind = "native"\n', ""))
    with pytest.raises(scenario_file.ScenarioFileError, match="fmi: is the string '3'; it is 2 or 3"):
        scenario_file.loads(text.format(fmi='fmi = "3"'))


def test_export_ssp_fmi3_holds_fmi3_fmus_and_runs_as_the_fmi2_ssp(native_fmu_paths, native3_fmu_paths, tmp_path):
    for version in ("2", "3"):
        done = _cli("export-ssp", "parking", "--native", "--fmi", version, "--out", f"p{version}.ssp", cwd=tmp_path)
        assert done.returncode == 0, done.stderr
        with zipfile.ZipFile(tmp_path / f"p{version}.ssp") as ssp:
            for name in ssp.namelist():
                if name.endswith(".fmu"):
                    with zipfile.ZipFile(ssp.open(name)) as fmu:
                        assert f'fmiVersion="{version}.0"' in fmu.read("modelDescription.xml").decode()
        done = _cli("run", "--ssp", f"p{version}.ssp", "--stop-time", "0.3", "--quiet", "--out", f"s{version}",
                    cwd=tmp_path)
        assert done.returncode == 0, done.stderr
    assert (tmp_path / "s2" / "result.csv").read_bytes() == (tmp_path / "s3" / "result.csv").read_bytes()


def test_sweep_cosim_native_fmi3_gives_the_fmi2_samples(native_fmu_paths, native3_fmu_paths, tmp_path):
    for version in ("2", "3"):
        done = _cli("sweep", "--controller", "4", "--spread", "plant.J1=10%", "--samples", "2", "--cosim", "--native",
                    "--fmi", version, "--stop-time", "0.2", "--workers", "1", "--no-plot", "--quiet", "--out",
                    f"sweep{version}", cwd=tmp_path)
        assert done.returncode == 0, done.stderr
    two, three = ((tmp_path / f"sweep{v}" / "samples.csv").read_text() for v in ("2", "3"))
    assert two == three and "vibration" in two.splitlines()[0]
    done = _cli("sweep", "--controller", "4", "--spread", "plant.J1=10%", "--cosim", "--fmi", "3", "--out", "x",
                cwd=tmp_path)
    assert done.returncode == 2 and "FMI 3.0 is for the native FMUs" in done.stderr


def test_fmi_does_not_apply_to_an_ssp_run(tmp_path):
    done = _cli("run", "--ssp", "x.ssp", "--fmi", "3", cwd=tmp_path)
    assert done.returncode == 2 and "--fmi does not apply to --ssp" in done.stderr
