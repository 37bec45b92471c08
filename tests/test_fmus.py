"""The four FMUs under fmpy: interface contract, modelDescription, and agreement with the cores.

The FMUs are driven through fmpy's ``FMU2Slave`` (the raw FMI 2.0 calls).
Their expectation is the plain-Python core of the same component (itself
tested against independent references in ``test_cores.py``), the interface
interface table of the contract, and the FMI 2.0 rules for the modelDescription.

Whatever could crash the process (several instances, exit, a fatal error)
runs in a subprocess whose return code is checked.
"""

import json
import math
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
import zipfile

import numpy as np
import pytest
from helpers import Slave, extract_each

from cosim.building.pythonfmu import validate
from cosim.models import CORES

INSTANCES = ("plant", "controller", "tire", "driver")

# The interface contract, written out here: the names are the contract with third-party models.
CONTRACT = {
    "plant": {
        "model": "EpsPlant",
        "input": ["tau_h", "tau_a_ref", "tau_l"],
        "output": ["theta_1", "omega_1", "theta_2", "omega_2", "tau_s", "tau_a"],
        "parameter": ["J1", "C1", "J2", "C2", "K", "omega_m", "F_c", "omega_eps",
                      "theta_1_start", "theta_2_start"],
    },
    "controller": {
        "model": "EpsController",
        "input": ["tau_s", "v_car"],
        "output": ["tau_a_ref"],
        "parameter": ["tau_s0", "n_sections", "p_1", "z_1", "p_2", "z_2", "p_3", "z_3", "Ts", "tau_a_max",
                      "kv_speed_1", "kv_gain_1"],
    },
    "tire": {
        "model": "TireLoad",
        "input": ["theta_2", "v_car"],
        "output": ["tau_l"],
        "parameter": ["mode", "K_tire_park", "theta_max", "K_tire_drive"],
    },
    "driver": {
        "model": "Driver",
        "input": ["theta_1", "omega_1"],
        "output": ["tau_h"],
        "parameter": ["Kp", "Kd", "amplitude", "frequency", "angle_table"],
    },
}

# Defaults from the paper and the spec (sections 1, 2, 4, 5), written out by hand.
PAPER_DEFAULTS = {
    "plant": {"J1": 0.044, "C1": 0.25, "J2": 0.11, "C2": 1.35, "K": 143.24,
              "omega_m": 2 * math.pi * 100, "F_c": 2.0, "omega_eps": 0.01, "h_max": 1e-4},
    "controller": {"tau_s0": 2.0, "kv_speed_1": 0.0, "kv_gain_1": 35.0, "Ts": 1e-4, "n_sections": 3,
                   "p_1": 1000.0, "z_1": 55.3, "p_2": 6.0, "z_2": 32.7, "p_3": 713.0, "z_3": 80.2},
    "tire": {"K_tire_park": 100.0, "theta_max": 0.5, "K_tire_drive": 15.0},
    "driver": {"Kp": 20.0, "Kd": 1.0, "amplitude": math.radians(120.0), "frequency": 0.5},
}

# SI exponents of every unit the FMUs may use, by hand.
SI = {
    "1": {}, "rad": {"rad": 1}, "rad/s": {"rad": 1, "s": -1}, "s": {"s": 1}, "Hz": {"s": -1},
    "m/s": {"m": 1, "s": -1}, "N.m": {"kg": 1, "m": 2, "s": -2},
    "N.m/rad": {"kg": 1, "m": 2, "s": -2, "rad": -1}, "N.m.s/rad": {"kg": 1, "m": 2, "s": -1, "rad": -1},
    "kg.m2": {"kg": 1, "m": 2}, "A": {"A": 1}, "N.m/A": {"kg": 1, "m": 2, "s": -2, "A": -1},
}


@pytest.fixture(scope="module")
def extracted(fmu_paths, tmp_path_factory):
    """(unzip directory, model description) of each FMU, extracted once."""
    return extract_each(fmu_paths, INSTANCES, tmp_path_factory)


# Parameter overrides that make every part of each core matter, and an input sequence.
PARAMS = {
    "plant": {"F_c": 1.0, "omega_m": 400.0, "theta_1_start": 0.02, "h_max": 2.5e-4, "J2": 0.09},
    "controller": {"n_sections": 4, "p_4": 300.0, "z_4": 40.0, "Ts": 4e-4, "tau_a_max": 60.0, "kv_points": 4},
    "tire": {"mode": 0, "theta_max": 0.3, "v_park_max": 1.0, "K_tire_drive": 20.0},
    "driver": {"angle_table": "0,0; 0.05,0.4; 0.12,-0.3; 0.2,0.6", "Kd": 2.0, "Kp": 15.0},
}


def _input_sequence(instance, n, seed=3):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 1e-3
    if instance == "plant":
        return {"tau_h": 3 * np.sin(20 * t) + rng.normal(0, 0.2, n), "tau_a_ref": rng.uniform(-10, 10, n),
                "tau_l": 5 * np.sign(np.sin(7 * t))}
    if instance == "controller":
        return {"tau_s": 6 * np.sin(2 * np.pi * 5 * t) + rng.normal(0, 0.3, n), "v_car": np.linspace(-3, 25, n)}
    if instance == "tire":
        return {"theta_2": 0.8 * np.sin(2 * np.pi * 4 * t), "v_car": np.where(np.sin(9 * t) > 0, 0.0, 5.0)}
    return {"theta_1": rng.uniform(-0.5, 0.5, n), "omega_1": rng.uniform(-3, 3, n)}


def _steps(n):
    """Variable communication steps (the FMUs declare they handle them): 1 ms and 0.5 ms."""
    return [1e-3 if k % 3 else 5e-4 for k in range(n)]


@pytest.mark.parametrize("instance", INSTANCES)
def test_fmu_matches_its_core(extracted, instance):
    unzipdir, md = extracted[instance]
    outputs = [v.name for v in md.modelVariables if v.causality == "output"]
    n = 250
    inputs = _input_sequence(instance, n)
    slave = Slave(unzipdir, md, f"{instance}_vs_core", PARAMS[instance], start_time=0.1)
    core = CORES[instance](**PARAMS[instance])
    core.initialize(0.1)
    try:
        np.testing.assert_allclose(slave.get(outputs), [core.get(o) for o in outputs], rtol=0, atol=1e-12,
                                   err_msg="outputs after initialisation")
        t = 0.1
        for k, h in enumerate(_steps(n)):
            for name, values in inputs.items():
                slave.set(name, float(values[k]))
                core.set(name, float(values[k]))
            slave.fmu.doStep(currentCommunicationPoint=t, communicationStepSize=h)
            core.step(t, h)
            t += h
            got = slave.get(outputs)
            expected = [core.get(o) for o in outputs]
            np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12, err_msg=f"step {k}")
    finally:
        slave.free()


@pytest.mark.parametrize("instance", INSTANCES)
def test_interface_names_and_causalities_follow_the_contract(extracted, instance):
    _, md = extracted[instance]
    contract = CONTRACT[instance]
    assert md.modelName == contract["model"]
    assert md.coSimulation.modelIdentifier == contract["model"]
    causality = {v.name: v.causality for v in md.modelVariables}
    for kind in ("input", "output", "parameter"):
        for name in contract[kind]:
            assert causality.get(name) == kind, f"{contract['model']}.{name} should be an {kind}"
    assert sorted(v for v, c in causality.items() if c == "input") == sorted(contract["input"])


@pytest.mark.parametrize("instance", INSTANCES)
def test_start_values_are_the_paper_defaults(extracted, instance):
    _, md = extracted[instance]
    start = {v.name: v.start for v in md.modelVariables}
    for name, value in PAPER_DEFAULTS[instance].items():
        assert float(start[name]) == pytest.approx(value, rel=1e-12), name


@pytest.mark.parametrize("instance", INSTANCES)
def test_model_description_rules(extracted, instance):
    """Every variable described; every Real with a unit declared in UnitDefinitions, whose SI
    base units are right; parameters fixed or tunable; outputs valid at initialisation.

    For the outputs FMI 2.0 allows initial="exact" (the start value is the value after
    initialisation) or "calculated" (the FMU computes it during initialisation, and the
    output must then be listed under ModelStructure/InitialUnknowns).  Ours depend on
    parameters (theta_1 = theta_1_start, K_v = K_v(v_car)), so "calculated" is the honest one;
    test_fmu_matches_its_core checks the values after exitInitializationMode."""
    _, md = extracted[instance]
    units = {u.name: u for u in md.unitDefinitions}
    initial_unknowns = {u.variable.name for u in md.initialUnknowns}
    for var in md.modelVariables:
        assert var.description and var.description.strip(), var.name
        if var.type == "Real":
            assert var.unit in units, f"{var.name}: unit {var.unit!r} not in UnitDefinitions"
        if var.causality == "output":
            assert var.initial in ("exact", "calculated"), var.name
            if var.initial == "calculated":
                assert var.name in initial_unknowns, f"{var.name} is calculated but no InitialUnknown"
            else:
                assert var.start is not None, var.name
        if var.causality == "parameter":
            assert var.variability in ("fixed", "tunable"), var.name
    for name, unit in units.items():
        assert name in SI, f"unexpected unit {name}"
        assert unit.baseUnit is not None, f"unit {name} has no BaseUnit"
        got = {key: getattr(unit.baseUnit, key) for key in ("kg", "m", "s", "A", "K", "mol", "cd", "rad")
               if getattr(unit.baseUnit, key)}
        assert got == SI[name], name
        assert unit.baseUnit.factor == 1.0 and unit.baseUnit.offset == 0.0


@pytest.mark.parametrize("instance", INSTANCES)
def test_fmpy_validation_finds_no_problem(fmu_paths, instance):
    assert validate(fmu_paths[instance]) == []


def _dependencies(fmu_path):
    """{output: None (attribute absent: depends on everything) or the names it depends on}."""
    with zipfile.ZipFile(fmu_path) as archive:
        root = ET.fromstring(archive.read("modelDescription.xml"))
    names = [sv.get("name") for sv in root.find("ModelVariables")]
    found = {}
    for unknown in root.find("ModelStructure/Outputs"):
        output = names[int(unknown.get("index")) - 1]
        text = unknown.get("dependencies")
        found[output] = None if text is None else sorted(names[int(i) - 1] for i in text.split())
    return found


def test_output_dependencies(fmu_paths, extracted):
    """Direct feedthrough as the spec's timing says: the controller, the tire and the driver
    answer the inputs of the same instant, the plant's outputs are states."""
    plant = _dependencies(fmu_paths["plant"])
    assert plant == {name: [] for name in CONTRACT["plant"]["output"]}  # dependencies="" present
    controller = _dependencies(fmu_paths["controller"])
    assert controller["tau_a_ref"] == ["tau_s", "v_car"]
    tire = _dependencies(fmu_paths["tire"])
    assert tire["tau_l"] == ["theta_2", "v_car"]
    driver = _dependencies(fmu_paths["driver"])
    assert driver["tau_h"] == ["omega_1", "theta_1"]
    for instance in INSTANCES:  # every output is listed in ModelStructure, and only outputs
        _, md = extracted[instance]
        listed = sorted(u.variable.name for u in md.outputs)
        assert listed == sorted(v.name for v in md.modelVariables if v.causality == "output")


def test_fmu_refuses_a_bad_step_and_nonfinite_input(extracted):
    """doStep with a NaN input is refused (fmi2Error) and leaves the state as it was."""
    unzipdir, md = extracted["plant"]
    slave = Slave(unzipdir, md, "refuses")
    try:
        slave.set("tau_a_ref", 1.0)
        slave.fmu.doStep(0.0, 1e-3)
        before = slave.get(["theta_2", "omega_2", "tau_a"])
        slave.set("tau_h", float("nan"))
        with pytest.raises(Exception, match=r"fmi2DoStep failed with status 3"):
            slave.fmu.doStep(1e-3, 1e-3)
        assert slave.get(["theta_2", "omega_2", "tau_a"]) == before
    finally:
        slave.fmu.freeInstance()


# --------------------------------------------------------------------------
# In a subprocess: several instances, all four FMUs, exit, fatal errors
# --------------------------------------------------------------------------

_MULTI = textwrap.dedent('''
    import json, sys
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave
    from cosim.models import CORES

    paths, free_at_end = json.loads(sys.argv[1]), sys.argv[2] == "free"
    report = {}

    def slave(instance, name, params, same_dir=None):
        md = read_model_description(paths[instance])
        unzipdir = same_dir or extract(paths[instance])
        vars_ = {v.name: v for v in md.modelVariables}
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir,
                        modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        fmu.instantiate()
        fmu.setupExperiment(startTime=0.0)
        for key, value in params.items():
            var = vars_[key]
            {"Real": fmu.setReal, "Integer": fmu.setInteger, "String": fmu.setString}[var.type](
                [var.valueReference], [value])
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        def set_(key, value):
            fmu.setReal([vars_[key].valueReference], [value])
        def get(key):
            return fmu.getReal([vars_[key].valueReference])[0]
        return fmu, set_, get, unzipdir

    def core(instance, params):
        c = CORES[instance](**params)
        c.initialize(0.0)
        return c

    # Two instances of each FMU (the second from the same unzip directory, then a third from
    # its own), different parameters, stepped interleaved; each against its own core.
    SETUPS = {
        "plant": ({"J1": 0.044}, {"J1": 0.08, "F_c": 0.5}, "tau_a_ref", 4.0, "theta_2"),
        "controller": ({"tau_s0": 2.0}, {"tau_s0": 1.0, "Ts": 5e-4}, "tau_s", 3.0, "tau_a_ref"),
        "tire": ({"mode": 1}, {"mode": 2}, "theta_2", 0.7, "tau_l"),
        "driver": ({"amplitude": 1.0}, {"amplitude": 2.0, "Kp": 5.0}, "theta_1", 0.1, "tau_h"),
    }
    alive = []
    for instance, (pa, pb, inp, value, out) in SETUPS.items():
        a = slave(instance, instance + "_a", pa)
        b = slave(instance, instance + "_b", pb, same_dir=a[3])
        c = slave(instance, instance + "_c", pb)
        cores = [core(instance, pa), core(instance, pb), core(instance, pb)]
        worst, final = 0.0, []
        for k in range(200):
            t, h = k * 1e-3, 1e-3
            u = value * (1 + 0.5 * (k % 7) / 7)
            for (fmu, set_, get, _), c_ in zip((a, b, c), cores):
                set_(inp, u)
                setattr(c_, inp, u)
            for (fmu, set_, get, _), c_ in zip((a, b, c), cores):
                fmu.doStep(t, h)
                c_.step(t, h)
            for (fmu, set_, get, _), c_ in zip((a, b, c), cores):
                worst = max(worst, abs(get(out) - getattr(c_, out)))
        report[instance] = {"worst": worst, "a": a[2](out), "b": b[2](out), "c": c[2](out)}
        alive += [a, b, c]

    # All four FMUs in a closed loop (Gauss-Seidel), against the cores.
    loop = {i: slave(i, i + "_loop", {}) for i in ("plant", "controller", "tire", "driver")}
    cores = {i: core(i, {}) for i in loop}
    worst = 0.0
    for k in range(1000):
        t, h = k * 1e-3, 1e-3
        for side in ("fmu", "core"):
            if side == "fmu":
                P = {n: loop["plant"][2](n) for n in ("theta_1", "omega_1", "theta_2", "tau_s")}
                loop["driver"][1]("theta_1", P["theta_1"]); loop["driver"][1]("omega_1", P["omega_1"])
                loop["tire"][1]("theta_2", P["theta_2"]); loop["controller"][1]("tau_s", P["tau_s"])
                for i in ("driver", "tire", "controller"):
                    loop[i][0].doStep(t, h)
                loop["plant"][1]("tau_h", loop["driver"][2]("tau_h"))
                loop["plant"][1]("tau_l", loop["tire"][2]("tau_l"))
                loop["plant"][1]("tau_a_ref", loop["controller"][2]("tau_a_ref"))
                loop["plant"][0].doStep(t, h)
            else:
                p = cores["plant"]
                cores["driver"].theta_1, cores["driver"].omega_1 = p.theta_1, p.omega_1
                cores["tire"].theta_2, cores["controller"].tau_s = p.theta_2, p.tau_s
                for i in ("driver", "tire", "controller"):
                    cores[i].step(t, h)
                p.tau_h, p.tau_l, p.tau_a_ref = cores["driver"].tau_h, cores["tire"].tau_l, cores["controller"].tau_a_ref
                p.step(t, h)
        worst = max(worst, abs(loop["plant"][2]("tau_s") - cores["plant"].tau_s),
                    abs(loop["plant"][2]("theta_2") - cores["plant"].theta_2))
    report["loop"] = {"worst": worst, "theta_2": loop["plant"][2]("theta_2"), "tau_s": loop["plant"][2]("tau_s")}
    alive += list(loop.values())

    if free_at_end:
        for fmu, *_ in alive:
            fmu.terminate()
            fmu.freeInstance()
        # and the same FMU again after its library was unloaded
        fmu, set_, get, _ = slave("plant", "after_free", {})
        set_("tau_a_ref", 1.0)
        fmu.doStep(0.0, 1e-2)
        report["after_free"] = get("tau_a")
        fmu.terminate()
        fmu.freeInstance()
    print(json.dumps(report))
''')


def _run(script, *args, timeout=120):
    return subprocess.run([sys.executable, "-c", script, *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("free_at_end", ["free", "keep"])
def test_several_instances_and_all_four_fmus_in_one_process(fmu_paths, free_at_end):
    """No interference: each instance gives the results of its own core, with its own
    parameters, while stepped interleaved with others of the same FMU; the four FMUs in one
    closed loop give the cores' loop.  No crash at exit, whether the instances were freed
    ("free", then one more instance after the library was unloaded) or are still alive
    when the interpreter exits ("keep")."""
    paths = json.dumps({k: str(v) for k, v in fmu_paths.items()})
    result = _run(_MULTI, paths, free_at_end)
    assert result.returncode == 0, f"rc {result.returncode}\n{result.stderr[-3000:]}"
    report = json.loads(result.stdout.strip().splitlines()[-1])
    for instance in INSTANCES:
        entry = report[instance]
        assert entry["worst"] <= 1e-12, (instance, entry)
        assert entry["b"] == entry["c"]  # same parameters, same results
        assert abs(entry["a"] - entry["b"]) > 1e-3, (instance, entry)  # different parameters
    assert report["loop"]["worst"] <= 1e-12
    assert abs(report["loop"]["theta_2"]) > 0.1  # the driver really turned the wheel
    if free_at_end == "free":
        assert report["after_free"] == pytest.approx(1 - math.exp(-2 * math.pi * 100 * 1e-2), rel=1e-4)


_FATAL = textwrap.dedent('''
    import json, sys
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, defaultCallbacks

    report, alive = {}, []
    for path, name, value in json.loads(sys.argv[1]):
        messages = []
        def logger(env, instance, status, category, message, messages=messages):
            messages.append([status, message.decode("utf-8", "replace")])
        callbacks = fmi2CallbackFunctions()
        callbacks.logger = fmi2CallbackLoggerTYPE(logger)
        callbacks.allocateMemory = defaultCallbacks.allocateMemory
        callbacks.freeMemory = defaultCallbacks.freeMemory
        md = read_model_description(path)
        var = {v.name: v for v in md.modelVariables}[name]
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(path),
                        modelIdentifier=md.coSimulation.modelIdentifier, instanceName="bad")
        fmu.instantiate(callbacks=callbacks, loggingOn=True)
        fmu.setupExperiment(startTime=0.0)
        {"Real": fmu.setReal, "Integer": fmu.setInteger, "String": fmu.setString}[var.type](
            [var.valueReference], [value])
        fmu.enterInitializationMode()
        try:
            fmu.exitInitializationMode()
            outcome = "accepted"
        except Exception as error:
            outcome = str(error)
        # After fmi2Error/fmi2Fatal nothing more is called on this FMU (FMI 2.0, section 2.1.3):
        # one case per FMU, and the host just exits.
        report[name] = {"outcome": outcome, "messages": messages}
        alive.append((fmu, callbacks))  # the FMU may still call the logger: keep it
    print(json.dumps(report))
''')

BAD = [("plant", "J1", 0.0), ("controller", "kv_speed_2", -1.0), ("tire", "theta_max", -0.1),
       ("driver", "angle_table", "0,0; 0,1")]


def test_fmu_reports_a_bad_parameter_by_name(fmu_paths):
    """A parameter out of range fails exitInitializationMode, and the FMI log names it."""
    cases = json.dumps([(str(fmu_paths[instance]), name, value) for instance, name, value in BAD])
    result = _run(_FATAL, cases)
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads(result.stdout.strip().splitlines()[-1])
    for _, name, _ in BAD:
        assert "fmi2ExitInitializationMode failed" in report[name]["outcome"], report[name]
        logged = " ".join(message for status, message in report[name]["messages"] if status >= 3)
        assert name in logged, report[name]["messages"]


def test_each_fmu_ships_checked_bytecode_of_every_python_module_it_ships(fmu_paths):
    import importlib.util

    for instance, path in fmu_paths.items():
        with zipfile.ZipFile(path) as archive:
            names = set(archive.namelist())
            modules = [n for n in names if n.startswith("resources/") and n.endswith(".py")]
            assert modules, instance
            for module in modules:
                cached = importlib.util.cache_from_source(module)
                assert cached in names, (instance, module)
                header = archive.read(cached)[:16]
                assert header[:4] == importlib.util.MAGIC_NUMBER
                assert int.from_bytes(header[4:8], "little") == 0b11  # hash-based, checked at import
                assert header[8:16] == importlib.util.source_hash(archive.read(module))


def test_loading_an_fmu_compiles_none_of_its_modules(fmu_paths):
    code = f"""
import importlib._bootstrap_external as external
compiled = []
original = external.SourceLoader.source_to_code
def record(self, data, path, *args, **kwargs):
    compiled.append(path)
    return original(self, data, path, *args, **kwargs)
external.SourceLoader.source_to_code = record
from cosim.hosting.fmu import FmuComponent
component = FmuComponent("plant", {str(fmu_paths["plant"])!r})
component.initialize(0.0, 1.0)
component.terminate()
print([path for path in compiled if "resources" in path])
"""
    found = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert found.stdout.strip().splitlines()[-1] == "[]"
