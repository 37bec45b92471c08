"""ModelStructure: the output dependencies in each modelDescription tell the truth.

What a dependency means for these sampled co-simulation slaves
---------------------------------------------------------------
The FMUs compute their outputs in fmi2DoStep (and fmi2ExitInitializationMode)
only; fmi2SetReal stores an input and never recomputes an output.  So an
fmi2GetReal right after fmi2SetReal, at the same communication point, returns
the outputs of the last step, for every FMU (tested below).

A declared dependency ``y <- u`` therefore means: the ``y`` that
fmi2DoStep(t, h) produces is a function of the ``u`` set before that call
(the value at ``t``), directly, without passing through a state: its effect
does not shrink with the step size.  An output with ``dependencies=""``
reaches the inputs only through states, so the effect of an input on it over
one step vanishes as ``h -> 0``.  The behavioural test checks exactly that,
for every output/input pair of every FMU: the change of ``y`` caused by a
change of ``u`` over a step of ``h`` and of ``h/100``, from the same saved
state.

The plant's outputs are states (``dependencies=""``), so the loops of the
EPS system (plant -> controller/tire/driver -> plant) contain no algebraic
loop, which the last test checks on the declared graph.
"""

import math
import xml.etree.ElementTree as ET
import zipfile

import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

from cosim.models import SPECS

INSTANCES = ["plant", "controller", "tire", "driver", "system", "vehicle"]

# The declared truth, written out: output -> inputs it depends on.
EXPECTED = {
    "plant": {"theta_1": set(), "omega_1": set(), "theta_2": set(), "omega_2": set(),
              "tau_s": set(), "tau_a": set()},
    "controller": {"tau_a_ref": {"tau_s", "v_car"}, "tau_a_map": {"tau_s", "v_car"},
                   "K_v": {"v_car"}},
    "tire": {"tau_l": {"theta_2", "v_car"}, "theta_t": {"theta_2", "v_car"}},
    "driver": {"tau_h": {"theta_1", "omega_1"}, "theta_ref": set()},
    # EpsSystem: the plant's states; the reference takes K_v from v_car at the step's first sample.
    "system": {"theta_1": set(), "omega_1": set(), "theta_2": set(), "omega_2": set(), "tau_s": set(),
               "tau_a": set(), "tau_a_ref": {"v_car"}, "tau_s_vib": set()},
    "vehicle": {"tau_l": {"theta_2", "v_car"}, "yaw_rate": set(), "a_y": {"theta_2", "v_car"},
                "beta": {"v_car"}, "delta": {"theta_2"}},
}

# Where the outputs right after initialisation depend on other inputs than after a step:
# the controller takes its first sample in the first step.
EXPECTED_INITIAL = {"controller": {"tau_a_ref": set(), "tau_a_map": set()}, "system": {"tau_a_ref": set()},
                    "vehicle": {"beta": set()}}

# The EPS system's connections (from instance.output to instance.input).
CONNECTIONS = [
    ("plant.tau_s", "controller.tau_s"),
    ("controller.tau_a_ref", "plant.tau_a_ref"),
    ("plant.theta_2", "tire.theta_2"),
    ("tire.tau_l", "plant.tau_l"),
    ("plant.theta_1", "driver.theta_1"),
    ("plant.omega_1", "driver.omega_1"),
    ("driver.tau_h", "plant.tau_h"),
]


def _read_structure(path):
    """(variables as (name, causality) in index order, {output: dependencies attribute or None})."""
    with zipfile.ZipFile(path) as archive:
        root = ET.fromstring(archive.read("modelDescription.xml"))
    variables = [(v.get("name"), v.get("causality", "local"))
                 for v in root.find("ModelVariables").findall("ScalarVariable")]
    outputs = {}
    for unknown in root.find("ModelStructure/Outputs").findall("Unknown"):
        name = variables[int(unknown.get("index")) - 1][0]
        outputs[name] = unknown.get("dependencies")
    return variables, outputs


def _declared(path):
    """{output: set of input names}, from the modelDescription."""
    variables, outputs = _read_structure(path)
    declared = {}
    for name, attribute in outputs.items():
        assert attribute is not None, f"{name}: no dependencies attribute means 'depends on all'"
        declared[name] = {variables[int(i) - 1][0] for i in attribute.split()}
    return declared


@pytest.mark.parametrize("instance", INSTANCES)
def test_declared_dependencies(fmu_paths, instance):
    variables, outputs = _read_structure(fmu_paths[instance])
    causality = dict(variables)
    # Every output is listed, in index order, and nothing else.
    assert list(outputs) == [name for name, c in variables if c == "output"]
    declared = _declared(fmu_paths[instance])
    assert declared == EXPECTED[instance]
    for output, inputs in declared.items():
        assert all(causality[name] == "input" for name in inputs), (output, inputs)
        # ... and it is what the core declares.
        assert inputs == set(SPECS[instance][output].depends_on)
    if instance == "plant":
        assert all(attribute == "" for attribute in outputs.values())


@pytest.mark.parametrize("instance", INSTANCES)
def test_initial_unknowns_depend_on_the_parameters_and_the_same_inputs(fmu_paths, instance):
    """At initialisation: the parameters, and only the inputs a step depends on (plant: none)."""
    with zipfile.ZipFile(fmu_paths[instance]) as archive:
        root = ET.fromstring(archive.read("modelDescription.xml"))
    variables = [(v.get("name"), v.get("causality", "local"))
                 for v in root.find("ModelVariables").findall("ScalarVariable")]
    parameters = {name for name, causality in variables if causality == "parameter"}
    initial = {variables[int(u.get("index")) - 1][0]: u.get("dependencies")
               for u in root.find("ModelStructure/InitialUnknowns").findall("Unknown")}
    assert list(initial) == [name for name, c in variables if c == "output"]
    for output, attribute in initial.items():
        assert attribute is not None, output
        names = {variables[int(i) - 1][0] for i in attribute.split()}
        assert names == parameters | EXPECTED_INITIAL.get(instance, {}).get(output, EXPECTED[instance][output]), output


def _initial_outputs(fmu_paths, instance, inputs):
    """The outputs right after fmi2ExitInitializationMode, with ``inputs`` as start values."""
    path = fmu_paths[instance]
    md = read_model_description(str(path))
    refs = {v.name: v.valueReference for v in md.modelVariables}
    outputs = [v.name for v in md.modelVariables if v.causality == "output"]
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(path)),
                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName="initial")
    fmu.instantiate()
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.setReal([refs[name] for name in inputs], list(inputs.values()))
    fmu.exitInitializationMode()
    values = dict(zip(outputs, fmu.getReal([refs[name] for name in outputs])))
    fmu.terminate()
    fmu.fmi2FreeInstance(fmu.component)
    return values


def test_initial_outputs_behave_as_declared(fmu_paths):
    # The plant's initial outputs ignore its inputs ...
    assert (_initial_outputs(fmu_paths, "plant", {"tau_h": 0.0, "tau_a_ref": 0.0, "tau_l": 0.0})
            == _initial_outputs(fmu_paths, "plant", {"tau_h": 5.0, "tau_a_ref": -20.0, "tau_l": 3.0}))
    # ... the controller's torques ignore tau_s until the first step samples it, its K_v follows v_car ...
    low = _initial_outputs(fmu_paths, "controller", {"tau_s": 0.0, "v_car": 0.0})
    high = _initial_outputs(fmu_paths, "controller", {"tau_s": 4.0, "v_car": 30.0})
    assert low["tau_a_map"] == high["tau_a_map"] == low["tau_a_ref"] == high["tau_a_ref"] == 0.0
    assert low["K_v"] == 35.0 and high["K_v"] < 35.0
    # ... and the tire's follow theta_2 (theta_t starts at theta_2).
    assert _initial_outputs(fmu_paths, "tire", {"theta_2": 0.3, "v_car": 0.0})["theta_t"] == 0.3


def test_no_algebraic_loop_in_the_eps_system(fmu_paths):
    """Connections plus declared feedthrough form no cycle: masters see no algebraic loop."""
    edges = {}
    for source, target in CONNECTIONS:
        edges.setdefault(source, set()).add(target)
    for instance in INSTANCES:
        for output, inputs in _declared(fmu_paths[instance]).items():
            for name in inputs:
                edges.setdefault(f"{instance}.{name}", set()).add(f"{instance}.{output}")
    done, active = set(), []

    def visit(node):
        if node in active:
            pytest.fail("algebraic loop: " + " -> ".join(active[active.index(node):] + [node]))
        if node in done:
            return
        active.append(node)
        for successor in sorted(edges.get(node, ())):
            visit(successor)
        active.pop()
        done.add(node)

    for node in sorted(edges):
        visit(node)
    # The check can see a loop: were plant.tau_s to depend on tau_a_ref, there would be one.
    edges.setdefault("plant.tau_a_ref", set()).add("plant.tau_s")
    edges.setdefault("controller.tau_s", set()).add("controller.tau_a_ref")
    done.clear()
    with pytest.raises(pytest.fail.Exception, match="algebraic loop"):
        for node in sorted(edges):
            visit(node)


# --- behaviour -----------------------------------------------------------------------------

H = 1e-3
H_SMALL = H / 100
FLOOR = 1e-10  # changes below this are rounding, not dependence

# Parameters, a warm-up input history (sine inputs), and per input: (value at t1, change).
SETUPS = {
    "plant": ({"F_c": 1.5},
              lambda t: {"tau_h": 3 * math.sin(20 * t), "tau_a_ref": 15 * math.sin(30 * t),
                         "tau_l": 5 * math.cos(25 * t)},
              {"tau_h": (2.0, 5.0), "tau_a_ref": (10.0, 5.0), "tau_l": (4.0, 5.0)}),
    "controller": ({},
                   lambda t: {"tau_s": 6 * math.sin(30 * t), "v_car": 5.0},
                   {"tau_s": (5.0, 1.0), "v_car": (5.0, 3.0)}),
    # Automatic mode; the column swept past theta_max so that the hysteresis is off centre,
    # and a speed change from parking to driving switches the law.
    "tire": ({"mode": 0},
             lambda t: {"theta_2": 1.5 * math.sin(60 * t), "v_car": 0.2},
             {"theta_2": (0.4, 1.0), "v_car": (0.2, 1.0)}),
    "driver": ({},
               lambda t: {"theta_1": 0.3 * math.sin(10 * t), "omega_1": 3 * math.cos(10 * t)},
               {"theta_1": (0.2, 0.1), "omega_1": (1.0, 0.5)}),
    # tau_s beyond the deadband at t1, so that K_v (from v_car) shapes the reference.
    "system": ({},
               lambda t: {"tau_h": 12 * math.sin(40 * t), "tau_l": 2 * math.cos(25 * t), "v_car": 5.0},
               {"tau_h": (8.0, 3.0), "tau_l": (1.0, 3.0), "v_car": (5.0, 3.0)}),
    "vehicle": ({},
                lambda t: {"theta_2": 0.5 * math.sin(10 * t), "v_car": 15.0},
                {"theta_2": (0.3, 0.1), "v_car": (15.0, 3.0)}),
}
N_WARM = 40  # warm-up steps of H; t1 = N_WARM*H is a controller sample instant


@pytest.fixture(scope="module")
def saved(fmu_paths, tmp_path_factory):
    """Per FMU: an initialised instance and its state at t1, after a warm-up."""
    found = {}
    for instance in INSTANCES:
        path = fmu_paths[instance]
        md = read_model_description(str(path))
        directory = extract(str(path), unzipdir=str(tmp_path_factory.mktemp(instance)))
        vr = {v.name: v.valueReference for v in md.modelVariables}
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=directory,
                        modelIdentifier=md.coSimulation.modelIdentifier, instanceName=instance)
        fmu.instantiate()
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        params, history, _ = SETUPS[instance]
        for name, value in params.items():
            if isinstance(value, int):
                fmu.setInteger([vr[name]], [value])
            else:
                fmu.setReal([vr[name]], [value])
        fmu.exitInitializationMode()
        for k in range(N_WARM):
            values = history(k * H)
            fmu.setReal([vr[n] for n in values], list(values.values()))
            fmu.doStep(k * H, H)
        found[instance] = (fmu, vr, fmu.getFMUstate())
    yield found
    for fmu, _, state in found.values():
        fmu.freeFMUstate(state)
        fmu.terminate()
        fmu.freeInstance()


def _outputs(instance):
    return list(EXPECTED[instance])


def _after_step(saved, instance, inputs, h):
    """Outputs after doStep(t1, h) from the saved state with ``inputs`` set before it."""
    fmu, vr, state = saved[instance]
    fmu.setFMUstate(state)
    fmu.setReal([vr[n] for n in inputs], list(inputs.values()))
    fmu.doStep(N_WARM * H, h)
    return dict(zip(_outputs(instance), fmu.getReal([vr[n] for n in _outputs(instance)])))


@pytest.mark.parametrize("instance", INSTANCES)
def test_setting_inputs_without_a_step_changes_no_output(saved, instance):
    """No FMU recomputes an output in fmi2SetReal: the outputs are those of the last step."""
    fmu, vr, state = saved[instance]
    fmu.setFMUstate(state)
    out_vrs = [vr[n] for n in _outputs(instance)]
    before = fmu.getReal(out_vrs)
    for name, (value, change) in SETUPS[instance][2].items():
        fmu.setReal([vr[name]], [value + 10 * change])
        assert fmu.getReal(out_vrs) == before, name


@pytest.mark.parametrize("instance", INSTANCES)
def test_dependencies_match_behaviour_over_a_step(fmu_paths, saved, instance):
    """y depends on u  <=>  u's effect on y over one step does not vanish with the step size."""
    declared = _declared(fmu_paths[instance])
    base = {name: value for name, (value, _) in SETUPS[instance][2].items()}
    reference = {h: _after_step(saved, instance, base, h) for h in (H, H_SMALL)}
    for name, (value, change) in SETUPS[instance][2].items():
        moved = dict(base, **{name: value + change})
        effect = {}
        for h in (H, H_SMALL):
            after = _after_step(saved, instance, moved, h)
            effect[h] = {y: abs(after[y] - reference[h][y]) for y in after}
        reaches = False
        for y in declared:
            big, small = effect[H][y], effect[H_SMALL][y]
            reaches = reaches or big > FLOOR
            if name in declared[y]:
                assert small > FLOOR and small >= 0.1 * big, (
                    f"{y} declares a dependency on {name}, but the effect of {name} over a "
                    f"step of {H_SMALL} ({small:.3g}) vanishes against a step of {H} ({big:.3g})")
            else:
                assert small <= 0.1 * big + FLOOR, (
                    f"{y} declares no dependency on {name}, but {name} changes it by {small:.3g} "
                    f"over a step of {H_SMALL} (by {big:.3g} over {H})")
        assert reaches, f"{name} reaches no output of {instance} within a step"
