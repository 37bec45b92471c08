"""The FMUs' Linux entry library (fmu_src/status_guard.c) in front of pythonfmu's.

test_robustness.py checks the statuses a host sees for each bad input; here:
the library's own contract (every FMI 2.0 function, the model library found
beside it, one instance's failure isolated from the others, text relayed
as a format).
"""

import json
import math
import shutil
import subprocess
import sys
import textwrap
import zipfile

import numpy as np
import pytest

from cosim.base.errors import ConfigurationError
from cosim.scenarios.runner import SCENARIOS, build_master, resolve_parameters

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the guard is built on Linux only")


def _exported(path):
    result = subprocess.run(["nm", "-D", "--defined-only", str(path)], capture_output=True, text=True, check=True)
    return {line.split()[-1] for line in result.stdout.splitlines() if line.split()[-1].startswith("fmi2")}


def test_the_guard_exports_what_pythonfmu_exports(fmu_paths, tmp_path):
    with zipfile.ZipFile(fmu_paths["plant"]) as archive:
        archive.extractall(tmp_path)
    guard = _exported(tmp_path / "binaries" / "linux64" / "EpsPlant.so")
    model = _exported(tmp_path / "binaries" / "linux64" / "EpsPlant.pythonfmu.so")
    assert len(model) == 34 and guard == model  # the common and co-simulation functions of FMI 2.0
    # ... and nothing else: the guard's own helpers stay hidden.
    everything = subprocess.run(["nm", "-D", "--defined-only", str(tmp_path / "binaries/linux64/EpsPlant.so")],
                                capture_output=True, text=True, check=True).stdout
    assert all(line.split()[-1].startswith("fmi2") for line in everything.splitlines() if " T " in line)


_HOST = textwrap.dedent(r'''
    import json, shutil, sys
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave
    from cosim.hosting.fmu import fmi2_callbacks

    path, lonely = sys.argv[1], sys.argv[2]
    md = read_model_description(path)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    folder = extract(path)
    report, keep = {}, []

    def instance(name, folder=folder):
        log = []
        callbacks = fmi2_callbacks(log)
        keep.append(callbacks)
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=folder, modelIdentifier="EpsPlant", instanceName=name)
        fmu.instantiate(callbacks=callbacks, loggingOn=True)
        return fmu, fmu.dll, fmu.component, log

    def start(dll, c, J1=None):
        dll.fmi2SetupExperiment(c, 0, 0.0, 0.0, 0, 0.0)
        dll.fmi2EnterInitializationMode(c)
        return dll.fmi2ExitInitializationMode(c)

    import ctypes
    good, good_dll, g, good_log = instance("good")
    bad, bad_dll, b, bad_log = instance("bad")
    assert start(good_dll, g) == 0
    bad.setReal([vr["J1"]], [-2.0])
    report["bad_init"] = start(bad_dll, b)
    # The failed instance answers every call with fmi2Error and a reason ...
    value = (ctypes.c_double * 1)()
    ref = (ctypes.c_uint * 1)(vr["theta_2"])
    report["bad_get"] = bad_dll.fmi2GetReal(b, ref, 1, value)
    report["bad_step"] = bad_dll.fmi2DoStep(b, 0.0, 1e-3, 1)
    report["bad_log"] = list(bad_log)
    # ... until fmi2Reset (FMI 2.0.5: allowed after fmi2Error) starts it again, as instantiated:
    # the start values back, the parameter set again, and it runs as the good one does.
    report["bad_reset"] = bad_dll.fmi2Reset(b)
    report["reset_J1"] = bad.getReal([vr["J1"]])[0]
    bad.setReal([vr["J1"]], [0.05])
    report["reset_init"] = start(bad_dll, b)
    bad.setReal([vr["tau_a_ref"]], [5.0])
    report["reset_steps"] = [bad_dll.fmi2DoStep(b, k * 1e-3, 1e-3, 1) for k in range(10)]
    report["reset_theta_2"] = bad.getReal([vr["theta_2"]])[0]
    report["reset_log"] = bad_log[len(report["bad_log"]):]
    bad_dll.fmi2Terminate(b)
    bad_dll.fmi2FreeInstance(b)  # ... and is freed without a double free
    # The other instance is untouched by all this.
    good.setReal([vr["tau_a_ref"]], [5.0])
    report["good_steps"] = [good_dll.fmi2DoStep(g, k * 1e-3, 1e-3, 1) for k in range(10)]
    report["good_theta_2"] = good.getReal([vr["theta_2"]])[0]
    report["good_log"] = good_log
    # A new instance after the failure works too.
    again, again_dll, a, _ = instance("again")
    report["again_init"] = start(again_dll, a)
    for dll, c in ((good_dll, g), (again_dll, a)):
        dll.fmi2Terminate(c)
        dll.fmi2FreeInstance(c)

    # The guard alone, without the model library beside it: instantiation fails with the reason.
    shutil.copytree(folder, lonely)
    import os
    os.remove(f"{lonely}/binaries/linux64/EpsPlant.pythonfmu.so")
    log = []
    callbacks = fmi2_callbacks(log)
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=lonely, modelIdentifier="EpsPlant", instanceName="lonely")
    try:
        fmu.instantiate(callbacks=callbacks, loggingOn=True)
        report["lonely"] = "instantiated"
    except Exception as error:
        report["lonely"] = str(error)
    report["lonely_log"] = log
    print(json.dumps(report))
''')


@pytest.fixture(scope="module")
def guarded(fmu_paths, tmp_path_factory):
    lonely = tmp_path_factory.mktemp("lonely") / "fmu"
    result = subprocess.run([sys.executable, "-c", _HOST, str(fmu_paths["plant"]), str(lonely)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


def test_a_failed_instance_refuses_every_call_with_a_reason_until_it_is_reset(guarded):
    assert guarded["bad_init"] == 3
    assert guarded["bad_get"] == guarded["bad_step"] == 3
    statuses = {status for status, _ in guarded["bad_log"]}
    assert statuses == {3}  # pythonfmu's fatal line arrives as an error too
    messages = [message for _, message in guarded["bad_log"]]
    assert "J1 = -2.0 is out of range: must be >= 1e-06" in messages[0]
    refusals = [m for m in messages if " refused: " in m]
    assert [m.split(" refused")[0] for m in refusals] == ["fmi2GetReal", "fmi2DoStep"]
    assert all("failed in fmi2ExitInitializationMode; only fmi2Reset or fmi2FreeInstance may follow" in m
               for m in refusals)


def test_fmi2_reset_starts_a_failed_instance_again_as_instantiated(guarded):
    # It was refused: a host that resets after fmi2Error (FMI 2.0.5 allows it, the native FMUs take
    # it) had to free the instance and make another.
    assert guarded["bad_reset"] == 0
    assert guarded["reset_J1"] == 0.044  # the start value again, not the -2 that failed
    assert guarded["reset_init"] == 0
    assert guarded["reset_steps"] == guarded["good_steps"] == [0] * 10
    assert guarded["reset_log"] == []
    assert guarded["reset_theta_2"] > 0.0


def test_one_failed_instance_leaves_the_others_alone(guarded):
    assert guarded["good_steps"] == [0] * 10
    assert guarded["good_theta_2"] > 0.0  # pushed by 5 N m of assist for 10 ms
    assert guarded["good_log"] == []
    assert guarded["again_init"] == 0


def test_without_the_model_library_instantiation_fails_with_the_reason(guarded):
    assert guarded["lonely"] == "Failed to instantiate model"  # fmpy's exception for the NULL instance
    ((status, message),) = guarded["lonely_log"]
    assert status == 3
    assert message.startswith("fmi2Instantiate: cannot load the model library:")
    assert "EpsPlant.pythonfmu.so" in message and "No such file" in message


def test_a_percent_sign_in_a_message_reaches_the_user_once(fmu_paths):
    """The guard passes text as the logger's format, so it doubles a %; the master reads it back."""
    scenario = SCENARIOS["parking"]
    parameters = resolve_parameters(scenario, params={"driver": {"angle_table": "0,0; 50%"}})
    master = build_master(scenario, parameters, fmus=("driver",), fmu_paths=fmu_paths)
    with pytest.raises(ConfigurationError) as error:
        master.run(0.01, 1e-4)
    text = str(error.value)
    assert "angle_table entry 2 '50%' is not 'time,angle'" in text and "%%" not in text, text


_RELOAD = textwrap.dedent(r'''
    import json, sys
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    path = sys.argv[1]
    md = read_model_description(path)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    folder = extract(path)
    results = []
    for k in range(3):
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=folder, modelIdentifier="EpsPlant", instanceName=f"p{k}")
        fmu.instantiate()
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        fmu.setReal([vr["tau_a_ref"]], [3.0])
        fmu.doStep(0.0, 1e-3)
        results.append(fmu.getReal([vr["tau_a"]])[0])
        fmu.terminate()
        fmu.freeInstance()  # fmpy's: fmi2FreeInstance, then dlclose of the FMU's library
    print(json.dumps(results))
''')


def test_the_fmu_library_can_be_unloaded_and_loaded_again(fmu_paths):
    """The entry library keeps pythonfmu's loaded, so a host may unload the FMU and load it again."""
    result = subprocess.run([sys.executable, "-c", _RELOAD, str(fmu_paths["plant"])],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    first, *again = json.loads(result.stdout.strip().splitlines()[-1])
    assert first == pytest.approx(3.0 * (1 - math.exp(-2 * math.pi * 100 * 1e-3)), rel=1e-6)
    assert again == [first, first]


_SUBCLASS_SCRIPT = """\
from eps_fmu import CoreSlave

from cosim.models.plant import PlantCore


class EpsPlantOverridden(CoreSlave):
    core_class = PlantCore

    def do_step(self, current_time, step_size):
        return super().do_step(current_time, step_size)

    def get_real(self, vrs):
        return super().get_real(vrs)

    def set_real(self, vrs, values):
        super().set_real(vrs, values)
"""


def test_a_slave_class_that_overrides_the_step_calls_runs_the_same(fmu_paths, tmp_path, monkeypatch):
    """A slave class overriding do_step, get_real and set_real (calling super()) runs as the plant
    FMU does, bit for bit: it crashed at fmi2Instantiate while the entry library reached into the
    adapter's private methods. Run by the CLI in a process of its own (a crash is an exit status)."""
    import cosim.building.pythonfmu as build

    sources = tmp_path / "fmu_src"
    shutil.copytree(build._FMU_SRC, sources)
    (sources / "EpsPlantOverridden.py").write_text(_SUBCLASS_SCRIPT)
    monkeypatch.setattr(build, "_FMU_SRC", sources)
    overridden = build.build_fmu("EpsPlantOverridden", tmp_path / "built")
    outputs = {}
    for name, path in (("plain", fmu_paths["plant"]), ("overridden", overridden)):
        out = tmp_path / name
        result = subprocess.run([sys.executable, "-m", "cosim", "run", "parking", "--stop-time", "0.5",
                                 "--fmu", f"plant={path}", "--no-plot", "--quiet", "--out", str(out)],
                                capture_output=True, text=True, timeout=300)
        assert result.returncode == 0, (name, result.returncode, result.stderr[-3000:])
        outputs[name] = (out / "result.csv").read_bytes()
    assert outputs["overridden"] == outputs["plain"]  # bit for bit
    assert outputs["plain"].count(b"\n") > 100


_ESCAPE = textwrap.dedent(r"""
    import json, sys
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave
    from cosim.hosting.fmu import fmi2_callbacks

    path = sys.argv[1]
    md = read_model_description(path)
    folder = extract(path)
    log = []
    callbacks = fmi2_callbacks(log)
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=folder, modelIdentifier="EpsPlant", instanceName="fresh")
    fmu.instantiate(callbacks=callbacks, loggingOn=True)
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    adapter = next(m for name, m in sys.modules.items() if name.startswith("eps_fmu_"))

    def escape(self, t, h):  # not an Exception: those the adapter reports itself
        raise SystemExit("left the step")
    adapter.CoreSlave.do_step = escape
    report = {"escaped": fmu.dll.fmi2DoStep(fmu.component, 0.0, 1e-3, 1),
              "after_escape": fmu.dll.fmi2DoStep(fmu.component, 0.0, 1e-3, 1),
              "reset": fmu.dll.fmi2Reset(fmu.component), "log": log}
    fmu.dll.fmi2FreeInstance(fmu.component)
    print(json.dumps(report))
""")


def test_an_exception_escaping_the_step_fails_only_that_instance(fmu_paths):
    result = subprocess.run([sys.executable, "-c", _ESCAPE, str(fmu_paths["plant"])],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["escaped"] == report["after_escape"] == 3 and report["reset"] == 0
    messages = [m for s, m in report["log"] if s == 3]
    assert "left the step" in messages[0]  # pythonfmu's own message, fmi2Fatal told as fmi2Error
    assert messages[1] == ("fmi2DoStep failed (see the messages before); this instance cannot go on: "
                           "reset it (fmi2Reset) or free it (fmi2FreeInstance)")
    assert messages[2].startswith("fmi2DoStep refused: this instance failed in fmi2DoStep")


def test_an_fmu_without_the_entry_library_runs_the_same(fmu_paths, tmp_path):
    """A plain pythonfmu FMU (another vendor's, say) takes the master's other calling way."""
    from cosim.building.binary_patch import mend_exit_double_release
    from cosim.scenarios.runner import run_scenario

    plain = tmp_path / "EpsPlant.fmu"
    with zipfile.ZipFile(fmu_paths["plant"]) as source, zipfile.ZipFile(plain, "w") as target:
        for info in source.infolist():
            if info.filename == "binaries/linux64/EpsPlant.so":
                continue
            data = source.read(info)
            if info.filename == "binaries/linux64/EpsPlant.pythonfmu.so":
                info.filename, data = "binaries/linux64/EpsPlant.so", mend_exit_double_release(data)
            target.writestr(info, data)
    ours = run_scenario("parking", stop_time=0.3, fmu_paths=fmu_paths)
    theirs = run_scenario("parking", stop_time=0.3, fmu_paths={**fmu_paths, "plant": plain})
    assert theirs.run.completed
    np.testing.assert_array_equal(theirs.run.data["plant.tau_s"], ours.run.data["plant.tau_s"])


@pytest.mark.parametrize("instance", ["plant", "controller"])
def test_outputs_read_right_after_a_restored_state_or_a_reset_are_the_cores(fmu_paths, tmp_path, instance):
    """fmi2GetReal reads a step's outputs from what the step's check read; a restored state, a
    reset, and a refused step must show the core's outputs again, not the last step's."""
    from test_robustness import ERROR, OK, Extracted, H, make

    fmus = {instance: Extracted(fmu_paths[instance], tmp_path)}
    fmu, fresh = make(fmus, instance, "restored"), make(fmus, instance, "fresh")
    assert fmu.init() == OK and fresh.init() == OK
    initial = fresh.reals()
    fmu.drive(0, 10)
    at_ten, state = fmu.reals(), fmu.fmu.getFMUstate()
    fmu.drive(10, 20)
    assert fmu.reals().tobytes() != at_ten.tobytes()
    fmu.fmu.setFMUstate(state)
    assert fmu.reals().tobytes() == at_ten.tobytes()  # no step in between
    fmu.fmu.freeFMUstate(state)
    fmu.drive(10, 12)
    after = fmu.reals()
    huge = {"plant": {"tau_h": 1e308}, "controller": {"tau_s": 1e308}}[instance]
    assert fmu.set_real(huge) == OK and fmu.step(12 * H, H) == ERROR
    outputs = [i for i, name in enumerate(fmus[instance].reals)
               if next(v for v in fmus[instance].md.modelVariables if v.name == name).causality == "output"]
    assert fmu.reals()[outputs].tobytes() == after[outputs].tobytes()
    assert fmu.dll.fmi2Reset(fmu.c) == OK
    assert fmu.init() == OK
    assert fmu.reals().tobytes() == initial.tobytes()
    fmu.free()
    fresh.free()
