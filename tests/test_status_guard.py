"""The FMUs' Linux entry library (fmu_src/status_guard.c) in front of pythonfmu's.

test_robustness.py checks the statuses a host sees for each bad input; here:
the library's own contract (every FMI 2.0 function, the model library found
beside it, one instance's failure isolated from the others, text relayed
as a format).
"""

import json
import math
import subprocess
import sys
import textwrap
import zipfile

import pytest

from cosim.master import ConfigurationError
from cosim.scenarios import SCENARIOS, build_master, resolve_parameters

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
    from cosim.components import fmi2_callbacks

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
    report["bad_reset"] = bad_dll.fmi2Reset(b)
    report["bad_log"] = bad_log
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


def test_a_failed_instance_refuses_every_call_with_a_reason(guarded):
    assert guarded["bad_init"] == 3
    assert guarded["bad_get"] == guarded["bad_step"] == guarded["bad_reset"] == 3
    statuses = {status for status, _ in guarded["bad_log"]}
    assert statuses == {3}  # pythonfmu's fatal line arrives as an error too
    messages = [message for _, message in guarded["bad_log"]]
    assert "J1 = -2.0 is out of range: must be > 0" in messages[0]
    refusals = [m for m in messages if " refused: " in m]
    assert [m.split(" refused")[0] for m in refusals] == ["fmi2GetReal", "fmi2DoStep", "fmi2Reset"]
    assert all("failed in fmi2ExitInitializationMode; only fmi2FreeInstance may follow" in m for m in refusals)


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
