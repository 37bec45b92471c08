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

import numpy as np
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
    from cosim.fmi import fmi2_callbacks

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


_SHORT_WAY = textwrap.dedent(r'''
    import ctypes, json, sys
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave
    from cosim.fmi import fmi2_callbacks

    path, closed_library = sys.argv[1], sys.argv[2]
    md = read_model_description(path)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    open_folder = extract(path)
    closed_folder = extract(path)
    # The same FMU with the entry library compiled without the short way.
    import shutil
    shutil.copy(closed_library, f"{closed_folder}/binaries/linux64/EpsPlant.so")
    report, keep = {}, []

    def instance(folder, name):
        log = []
        callbacks = fmi2_callbacks(log)
        keep.append(callbacks)
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=folder, modelIdentifier="EpsPlant", instanceName=name)
        fmu.instantiate(callbacks=callbacks, loggingOn=True)
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        return fmu, log

    outputs = [vr[n] for n in ("theta_1", "omega_1", "theta_2", "omega_2", "tau_s", "tau_a")]
    inputs = (ctypes.c_uint * 3)(vr["tau_h"], vr["tau_a_ref"], vr["tau_l"])
    out = (ctypes.c_uint * 6)(*outputs)

    def drive(fmu, steps, bad_at=None, start=0):
        rows, statuses = [], []
        values = (ctypes.c_double * 6)()
        for k in range(steps):
            u = (ctypes.c_double * 3)(2.0, 30.0 * ((k // 50) % 2) - 10.0, float("nan") if k == bad_at else -1.0)
            statuses.append(fmu.dll.fmi2SetReal(fmu.component, inputs, 3, u))
            statuses.append(fmu.dll.fmi2DoStep(fmu.component, (start + k) * 1e-3, 1e-3, 1))
            statuses.append(fmu.dll.fmi2GetReal(fmu.component, out, 6, values))
            rows.append(list(values))
        last = ctypes.c_double()
        fmu.dll.fmi2GetRealStatus(fmu.component, 2, ctypes.byref(last))
        return rows, statuses, last.value

    fast, fast_log = instance(open_folder, "open")
    slow, slow_log = instance(closed_folder, "closed")
    report["open"] = drive(fast, 300, bad_at=120)
    report["closed"] = drive(slow, 300, bad_at=120)
    report["open_log"], report["closed_log"] = list(fast_log), list(slow_log)

    # The short way does not go through the adapter's get_real/set_real at all ...
    adapter = next(m for name, m in sys.modules.items() if name.startswith("eps_fmu_"))
    def broken(self, *args):
        raise RuntimeError("pythonfmu's way was taken")
    adapter.CoreSlave.get_real = adapter.CoreSlave.set_real = broken
    report["bypass"] = drive(fast, 3, start=300)[1]
    # ... nor for an unknown value reference, which the entry library refuses itself.
    bogus = (ctypes.c_uint * 1)(9999)
    value = (ctypes.c_double * 1)()
    del fast_log[:]
    report["unknown_vr"] = fast.dll.fmi2GetReal(fast.component, bogus, 1, value)
    report["unknown_vr_log"] = list(fast_log)

    # The check of an accepted step is made in C: neither the adapter's checked step nor its
    # settle runs, but for the step with the NaN input, which settle refuses.
    calls = {"step": 0, "settle": 0}
    made = adapter.CoreSlave._checked_step

    def counting(self):
        step, settle = made(self), self._entry_settle

        def counted_settle(t, h):
            calls["settle"] += 1
            return settle(t, h)

        def counted_step(t, h):
            calls["step"] += 1
            return step(t, h)
        self._entry_settle = counted_settle
        return counted_step
    adapter.CoreSlave._checked_step = counting
    counted, _ = instance(open_folder, "counted")
    report["counted_rows"] = drive(counted, 300, bad_at=120)[0]
    report["calls"] = calls
    adapter.CoreSlave._checked_step = made

    # A step size is passed on as it was given: -0.0 after 0.0 (equal, but another float) is told as such.
    del fast_log[:]
    report["zero_steps"] = [fast.dll.fmi2DoStep(fast.component, ctypes.c_double(0.303), ctypes.c_double(h), 1)
                            for h in (0.0, -0.0, 1e-3, -0.0)]
    report["zero_step_log"] = [message for _, message in fast_log]

    # A core with a __setattr__ of its own: fmi2SetReal stores the inputs through it (the generic
    # store, at once, is only for cores without one), with the same results.
    stored = []
    slave_classes = [c for c in adapter.CoreSlave.__subclasses__() if getattr(c, "core_class", None)]
    plain = {c: c.core_class for c in slave_classes}
    for c in slave_classes:
        def watched_setattr(core, name, value, base=plain[c]):
            stored.append(name)
            base.__setattr__(core, name, value)
        c.core_class = type("Watched" + plain[c].__name__, (plain[c],), {"__setattr__": watched_setattr})
    watched, _ = instance(open_folder, "watched")
    del stored[:]
    report["watched_rows"] = drive(watched, 300, bad_at=120)[0]
    report["watched_inputs"] = [stored.count(name) for name in ("tau_h", "tau_a_ref", "tau_l")]
    for c in slave_classes:
        c.core_class = plain[c]

    # An exception that escapes do_step (not an Exception: those it reports itself).
    def escape(self, t, h):
        raise SystemExit("left the step")
    adapter.CoreSlave.do_step = escape
    checked_step = adapter.CoreSlave._checked_step

    def escaping_step(self):
        checked_step(self)
        self._entry_step = lambda t, h: escape(self, t, h)  # the step the short way calls
        return lambda t, h: escape(self, t, h)
    adapter.CoreSlave._checked_step = escaping_step
    fresh, fresh_log = instance(open_folder, "fresh")
    report["escaped"] = fresh.dll.fmi2DoStep(fresh.component, 0.0, 1e-3, 1)
    report["after_escape"] = fresh.dll.fmi2DoStep(fresh.component, 0.0, 1e-3, 1)
    report["escape_log"] = fresh_log
    fresh.dll.fmi2FreeInstance(fresh.component)
    print(json.dumps(report))
''')


@pytest.fixture(scope="module")
def short_way(fmu_paths, tmp_path_factory):
    from cosim.build import _FMU_SRC
    from cosim.fmi.compile import fmi_headers

    closed = tmp_path_factory.mktemp("closed") / "EpsPlant.so"
    subprocess.run(["cc", "-std=c99", "-O2", "-fPIC", "-shared", "-fvisibility=hidden", f"-I{fmi_headers()}",
                    "-o", str(closed),
                    str(_FMU_SRC / "status_guard.c"), "-ldl", "-pthread"], check=True, timeout=120)
    result = subprocess.run([sys.executable, "-c", _SHORT_WAY, str(fmu_paths["plant"]), str(closed)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


def test_the_short_way_gives_what_pythonfmus_way_gives(short_way):
    open_rows, open_statuses, open_last = short_way["open"]
    closed_rows, closed_statuses, closed_last = short_way["closed"]
    assert open_rows == closed_rows  # bit for bit, refused step included
    assert open_statuses == closed_statuses
    assert open_statuses.count(3) == 1 and open_statuses[120 * 3 + 1] == 3  # the NaN step, refused
    assert open_last == closed_last == pytest.approx(0.3)
    # The refusal's message reached the logger at once, the same on both ways.
    assert short_way["open_log"] == short_way["closed_log"]
    ((status, message),) = short_way["open_log"]
    assert status == 3 and "input tau_l = nan at t = 0.12" in message


def test_the_short_way_is_taken(short_way):
    assert short_way["bypass"] == [0] * 9
    # The check of each step is made by the entry library; the adapter's only for the NaN step.
    assert short_way["calls"] == {"step": 0, "settle": 1}
    assert short_way["counted_rows"] == short_way["open"][0]
    # An unknown value reference is refused by the entry library, not by pythonfmu's (here broken) way.
    assert short_way["unknown_vr"] == 3
    assert [m for _, m in short_way["unknown_vr_log"]] == [
        "fmi2GetReal: no Real variable has value reference 9999 (this FMU's value references are 0 to 19); "
        "nothing was read"]


def test_a_step_size_reaches_the_model_as_it_was_given(short_way):
    """doStep passes one float for steps of one size; a size equal to the last but another float
    (-0.0 after 0.0) is passed as itself."""
    assert short_way["zero_steps"] == [3, 3, 0, 3]
    refused = [m for m in short_way["zero_step_log"] if "step size" in m]
    assert [m.split(":")[0] for m in refused] == [
        "doStep(t = 0.303, h = 0.0)", "doStep(t = 0.303, h = -0.0)", "doStep(t = 0.303, h = -0.0)"]


def test_a_core_with_its_own_setattr_gets_its_inputs_through_it(short_way):
    """fmi2SetReal stores straight into a core's attributes (PyObject_GenericSetAttr) only when
    the core's class has no __setattr__ of its own; one that has gets every input through it."""
    assert short_way["watched_inputs"] == [300, 300, 300]
    assert short_way["watched_rows"] == short_way["open"][0]  # bit for bit, refused step included


def test_an_exception_escaping_the_step_fails_only_that_instance(short_way):
    assert short_way["escaped"] == short_way["after_escape"] == 3
    messages = [m for s, m in short_way["escape_log"] if s == 3]
    assert messages[0] == ("fmi2DoStep(t = 0, h = 0.001) failed: left the step; this instance cannot go on: "
                           "reset it (fmi2Reset) or free it (fmi2FreeInstance)")
    assert messages[1].startswith("fmi2DoStep refused: this instance failed in fmi2DoStep")


def test_an_fmu_without_the_entry_library_runs_the_same(fmu_paths, tmp_path):
    """A plain pythonfmu FMU (another vendor's, say) takes the master's other calling way."""
    from cosim.binary_patch import mend_exit_double_release
    from cosim.scenarios import run_scenario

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


_FALLBACK = textwrap.dedent(r'''
    import ctypes, json, shutil, sys
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave
    from cosim.fmi import fmi2_callbacks

    path, fallback_library = sys.argv[1], sys.argv[2]
    md = read_model_description(path)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    folders = {"vectorcall": extract(path), "fallback": extract(path)}
    shutil.copy(fallback_library, f"{folders['fallback']}/binaries/linux64/EpsPlant.so")
    inputs = (ctypes.c_uint * 3)(vr["tau_h"], vr["tau_a_ref"], vr["tau_l"])
    out = (ctypes.c_uint * 2)(vr["theta_1"], vr["tau_s"])
    keep = []

    def run(name, steps, bad_at=None):
        log = []
        callbacks = fmi2_callbacks(log)
        keep.append(callbacks)
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=folders[name], modelIdentifier="EpsPlant", instanceName=name)
        fmu.instantiate(callbacks=callbacks, loggingOn=False)
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        rows, statuses, values = [], [], (ctypes.c_double * 2)()
        for k in range(steps):
            u = (ctypes.c_double * 3)(2.0, 20.0 * ((k // 20) % 2) - 5.0, float("nan") if k == bad_at else -1.0)
            statuses.append(fmu.dll.fmi2SetReal(fmu.component, inputs, 3, u))
            statuses.append(fmu.dll.fmi2DoStep(fmu.component, k * 1e-3, 1e-3, 1))
            statuses.append(fmu.dll.fmi2GetReal(fmu.component, out, 2, values))
            rows.append(list(values))
        fmu.dll.fmi2FreeInstance(fmu.component)
        return rows, statuses, [message for _, message in log]

    report = {name: run(name, 80, bad_at=40) for name in folders}
    # With the adapter's do_step (pythonfmu's way, and the short way's way to a message) broken,
    # plain steps still go: both libraries call the adapter's step directly.
    adapter = next(m for name, m in sys.modules.items() if name.startswith("eps_fmu_"))
    def broken(self, *args):
        raise RuntimeError("the adapter's do_step was called")
    adapter.CoreSlave.do_step = broken
    report["bypass"] = {name: run(name, 3)[1] for name in folders}
    # Which step each library calls: with the adapter's _entry_step broken, a library that
    # calls it fails the step (3, and every call after it), one that calls _step does not.
    made = adapter.CoreSlave._checked_step

    def without_entry_step(self):
        step = made(self)

        def failing(t, h):
            raise SystemExit("_entry_step was called")
        self._entry_step = failing
        return step
    adapter.CoreSlave._checked_step = without_entry_step
    report["entry_step_broken"] = {name: run(name, 1)[1] for name in folders}
    print(json.dumps(report))
''')


def _variant(fmu_paths, tmp_path, define):
    """The plant's entry library compiled with ``define``, run beside the one the build made."""
    from cosim.build import _ADAPTER, _FMU_SRC, sources_hash
    from cosim.fmi.compile import fmi_headers

    library = tmp_path / "EpsPlant.so"
    subprocess.run(["cc", "-std=c99", "-O2", "-fPIC", "-shared", "-fvisibility=hidden", f"-I{fmi_headers()}",
                    f'-DEPS_ADAPTER_MODULE="{_ADAPTER}_{sources_hash()}"', define, "-o", str(library),
                    str(_FMU_SRC / "status_guard.c"), "-ldl", "-pthread"], check=True, timeout=120)
    result = subprocess.run([sys.executable, "-c", _FALLBACK, str(fmu_paths["plant"]), str(library)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads(result.stdout.strip().splitlines()[-1])
    rows, statuses, messages = report["fallback"]
    assert [rows, statuses, messages] == report["vectorcall"]  # bit for bit
    assert statuses.count(3) == 1 and statuses[40 * 3 + 1] == 3  # the NaN step, refused
    assert len(messages) == 1 and "input tau_l = nan at t = 0.04" in messages[0]
    assert report["bypass"] == {"vectorcall": [0] * 9, "fallback": [0] * 9}
    return report


def test_without_pyobject_vectorcall_the_short_way_calls_the_step_the_older_way(fmu_paths, tmp_path):
    """Python < 3.9 exports no PyObject_Vectorcall: the short way's doStep then uses
    PyObject_CallFunctionObjArgs, with the same results, refusals and messages."""
    report = _variant(fmu_paths, tmp_path, '-DEPS_VECTORCALL_SYMBOL="PyObject_NoSuchVectorcall"')
    assert report["entry_step_broken"] == {"vectorcall": [0, 3, 3], "fallback": [0, 3, 3]}


def test_where_the_object_layout_is_not_known_the_short_way_calls_the_checked_step(fmu_paths, tmp_path):
    """The library adds a step's numbers itself only where it has seen that it reads Python's
    objects right (a float's type named wrongly here): elsewhere it calls the adapter's _step,
    which checks them in Python, with the same results, refusals and messages."""
    report = _variant(fmu_paths, tmp_path, '-DEPS_FLOAT_TYPE_SYMBOL="PyLong_Type"')
    assert report["entry_step_broken"] == {"vectorcall": [0, 3, 3], "fallback": [0, 0, 0]}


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
