"""The C helper that makes an FMU's calls of a step (cosim/hosting/fmi_stage.c), and the ctypes way without it.

The master makes FMU calls through the helper when it can be compiled, else
through ctypes; both must give the same results bit for bit, fail alike, and
the helper must refuse arguments that would make it read or write out of
bounds.
"""

import math
from array import array

import numpy as np
import pytest

from cosim.hosting import fmi_stage
from cosim.hosting.fmu import FmuComponent
from cosim.scenarios.runner import SCENARIOS, build_master, resolve_parameters


@pytest.fixture
def helper():
    module = fmi_stage.load()
    # CI installs a C compiler; the Python headers come with the interpreter.
    assert module is not None, fmi_stage.status()
    return module


@pytest.fixture
def ctypes_way(monkeypatch):
    """``use_ctypes()`` makes the helper unavailable, as without a compiler; ``made`` lists the
    Stages the runs made (None: the ctypes way)."""
    made = []
    c_stage = FmuComponent.c_stage
    monkeypatch.setattr(FmuComponent, "c_stage", lambda *args, **kwargs: made.append(c_stage(*args, **kwargs))
                        or made[-1])

    def use_ctypes():
        monkeypatch.setattr(fmi_stage, "load", lambda: None)
    use_ctypes.made = made
    return use_ctypes


def _parking(fmu_paths, algorithm="gauss-seidel", sections=None, stop_time=0.3, nan_driver_at=None):
    scenario = SCENARIOS["parking"]
    master = build_master(scenario, resolve_parameters(scenario, sections=sections), fmu_paths=fmu_paths,
                          algorithm=algorithm)
    if nan_driver_at is not None:
        driver = master.components["driver"].core

        def step_to_nan(t, h):
            driver.tau_h = math.nan if t >= nan_driver_at else 0.0
        driver.step = step_to_nan
    result = master.run(stop_time, 1e-4, record=["plant.tau_s", "plant.theta_1", "controller.tau_a_ref"],
                        limits={"plant.tau_s": 50.0})
    return master, result


def _same(first, second):
    assert first.status == second.status
    assert first.reason == second.reason
    assert first.steps == second.steps
    assert first.data.tobytes() == second.data.tobytes()
    for name, (time, values) in first.traces.items():
        assert second.traces[name][0].tobytes() == time.tobytes()
        assert second.traces[name][1].tobytes() == values.tobytes()


@pytest.mark.parametrize("algorithm", ["gauss-seidel", "jacobi"])
def test_the_helper_and_ctypes_give_the_same_run(helper, ctypes_way, fmu_paths, algorithm):
    fast_master, fast = _parking(fmu_paths, algorithm)
    ctypes_way()
    slow_master, slow = _parking(fmu_paths, algorithm)
    # The two runs took different ways, or this test would compare a way with itself.
    made = ctypes_way.made
    assert len(made) == 4 and all(stage is not None for stage in made[:2]) and made[2:] == [None, None]
    assert fast.completed
    _same(fast, slow)


def test_the_helper_and_ctypes_diverge_and_refuse_alike(helper, ctypes_way, fmu_paths):
    runs = {}
    for way in ("helper", "ctypes"):
        if way == "ctypes":
            ctypes_way()
        runs[way] = (_parking(fmu_paths, sections=[(150.0, 100.0)], stop_time=2.0)[1],
                     _parking(fmu_paths, nan_driver_at=4.5e-4, stop_time=0.01)[1])
    (fast_limit, fast_nan), (slow_limit, slow_nan) = runs["helper"], runs["ctypes"]
    assert fast_limit.diverged and "exceeds 50" in fast_limit.reason
    _same(fast_limit, slow_limit)
    # The plant FMU refuses the NaN input (fmi2Error); the master calls it divergence.
    assert fast_nan.diverged and "driver.tau_h" in fast_nan.reason and "fmi2Error" in fast_nan.reason
    _same(fast_nan, slow_nan)


def _plant(fmu_paths):
    plant = FmuComponent("plant", fmu_paths["plant"])
    plant.initialize(0.0, 1.0)
    return plant


def test_a_refused_step_names_the_call_and_makes_no_call_after_it(helper, fmu_paths):
    plant = _plant(fmu_paths)
    try:
        values = array("d", [math.nan, 0.0, 0.0, -7.0, -7.0])
        stage = plant.c_stage(values, ["tau_h", "tau_l", "tau_a_ref"], [0, 1, 2], ["theta_1", "tau_s"], 3)
        assert stage.advance(0.0, 1e-4) == 3  # fmi2Error from the entry library
        assert stage.failed_call == "fmi2DoStep"
        assert list(values[3:]) == [-7.0, -7.0]  # fmi2GetReal was not called
        values[0] = 1.0
        assert stage.advance(0.0, 1e-4) == 0 and stage.failed_call == ""
        assert values[3] != -7.0 and values[4] != -7.0  # the outputs landed in place
    finally:
        plant.terminate()


def test_releasing_the_gil_around_the_calls_changes_nothing(helper, fmu_paths):
    """The way taken for FMUs that are not eps-cosim's (they may call back from their own threads)."""
    traces = []
    for release in (False, True):
        plant = _plant(fmu_paths)
        try:
            values = array("d", [0.5, 0.0, 0.2, 0.0, 0.0])
            stage = helper.Stage(**_stage_arguments(plant, values), release_gil=release)
            trace = []
            for k in range(200):
                assert stage.advance(k * 1e-4, 1e-4) == 0
                trace.append(values[4])
            traces.append(trace)
        finally:
            plant.terminate()
    assert traces[0] == traces[1] and traces[0][-1] != 0.0


def _stage_arguments(plant, values, **changes):
    import ctypes

    def address(name):
        return ctypes.cast(plant._hot[name], ctypes.c_void_p).value

    refs = {name: var.value_reference for name, var in plant.variables.items()}
    arguments = dict(set_real=address("fmi2SetReal"), do_step=address("fmi2DoStep"),
                     get_real=address("fmi2GetReal"), component=plant._handle.value, values=values,
                     input_refs=[refs["tau_h"], refs["tau_l"], refs["tau_a_ref"]], input_slots=[0, 1, 2],
                     output_refs=[refs["tau_s"]], output_offset=4)
    arguments.update(changes)
    return arguments


@pytest.mark.parametrize("changes, error, words", [
    (dict(input_slots=[0, 1, 5]), ValueError, "input_slots[2] must be an integer from 0 to 4"),
    (dict(input_slots=[0, 1, -1]), ValueError, "input_slots[2]"),
    (dict(input_slots=[0, 1]), ValueError, "3 input_refs but 2 input_slots"),
    (dict(output_offset=4, output_refs=[0, 1]), ValueError, "do not fit in 5 values"),
    (dict(output_offset=-1), ValueError, "do not fit"),
    (dict(values=array("f", [0.0] * 5)), TypeError, "buffer of doubles"),
    (dict(values=b"\0" * 40), BufferError, ""),
    (dict(do_step=0), ValueError, "must not be NULL"),
    (dict(input_refs=[0, 1, 2 ** 40]), ValueError, "input_refs[2]"),
    (dict(inputs=array("d", [0.0] * 4)), TypeError, "inputs must be a buffer of doubles as long as values"),
    (dict(inputs=array("f", [0.0] * 10)), TypeError, "inputs must be a buffer of doubles"),
])
def test_the_helper_refuses_arguments_out_of_bounds(helper, fmu_paths, changes, error, words):
    plant = _plant(fmu_paths)
    try:
        arguments = _stage_arguments(plant, changes.pop("values", array("d", [0.0] * 5)), **changes)
        with pytest.raises(error) as raised:
            helper.Stage(**arguments, release_gil=False)
        assert words in str(raised.value)
    finally:
        plant.terminate()


def test_without_a_compiler_the_master_keeps_to_ctypes(monkeypatch, tmp_path, fmu_paths):
    monkeypatch.setattr(fmi_stage, "_state", {})
    monkeypatch.setenv("EPS_COSIM_CACHE", str(tmp_path))  # nothing compiled there yet
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    assert fmi_stage.load() is None
    assert "no C compiler" in fmi_stage.status() and "ctypes" in fmi_stage.status()
    made = []
    c_stage = FmuComponent.c_stage
    monkeypatch.setattr(FmuComponent, "c_stage", lambda *args: made.append(c_stage(*args)) or made[-1])
    master, result = _parking(fmu_paths, stop_time=0.05)
    assert result.completed and made == [None, None]
    assert np.all(np.isfinite(result.data["plant.tau_s"]))


def test_a_stage_kept_after_terminate_refuses_calls_instead_of_crashing(helper, fmu_paths):
    plant = _plant(fmu_paths)
    values = array("d", [0.0] * 5)
    stage = plant.c_stage(values, ["tau_h", "tau_l", "tau_a_ref"], [0, 1, 2], ["tau_s"], 4)
    assert stage.advance(0.0, 1e-4) == 0
    plant.terminate()
    with pytest.raises(RuntimeError, match="closed: its FMU instance was freed"):
        stage.advance(1e-4, 1e-4)
    with pytest.raises(Exception, match="was freed"):
        plant.c_stage(values, [], [], ["tau_s"], 4)


def test_a_damaged_library_in_the_cache_is_built_again(monkeypatch, tmp_path):
    monkeypatch.setattr(fmi_stage, "_state", {})
    monkeypatch.setenv("EPS_COSIM_CACHE", str(tmp_path))
    path = fmi_stage._library_path()
    path.parent.mkdir(parents=True)
    path.write_bytes(b"\x7fELF truncated")
    module = fmi_stage.load()
    assert module is not None, fmi_stage.status()
    assert hasattr(module, "Stage") and path.stat().st_size > 1000


_FAILING_GET_REAL = r"""
#include <math.h>
#include <stddef.h>
static int steps = 0;
int fmi2SetReal(void *c, const unsigned *vr, size_t n, const double *v) { return 0; }
int fmi2DoStep(void *c, double t, double h, int x) { steps++; return 0; }
/* At the 7th step fmi2GetReal fails and leaves garbage: FMI says the outputs are then undefined. */
int fmi2GetReal(void *c, const unsigned *vr, size_t n, double *v) {
    for (size_t i = 0; i < n; ++i) v[i] = steps == 7 ? NAN : steps + 0.5 * i;
    return steps == 7 ? 3 : 0;
}
"""


@pytest.mark.parametrize("way", ["helper", "ctypes"])
def test_a_failed_get_real_leaves_the_signals_as_they_were(way, ctypes_way, fmu_paths, tmp_path):
    """A failure, not a divergence: the garbage of a failed fmi2GetReal never reaches the signals."""
    import ctypes
    import subprocess

    from cosim.hosting.components import SignalComponent
    from cosim.master.fixed_step import Master

    source, library = tmp_path / "fake.c", tmp_path / "libfake.so"
    source.write_text(_FAILING_GET_REAL)
    subprocess.run(["cc", "-shared", "-fPIC", "-o", str(library), str(source)], check=True)
    if way == "ctypes":
        ctypes_way()
    fake = ctypes.PyDLL(str(library))
    plant = FmuComponent("plant", fmu_paths["plant"])
    real_calls = plant._hot
    plant._hot = {name: getattr(fake, name) for name in real_calls}
    signals = SignalComponent("s", {"a": lambda t: 0.1, "b": lambda t: 0.2, "c": lambda t: 0.3})
    master = Master({"s": signals, "plant": plant},
                    ["s.a -> plant.tau_h", "s.b -> plant.tau_l", "s.c -> plant.tau_a_ref"])
    result = master.run(0.002, 1e-4, record=["plant.tau_s", "plant.theta_1"])
    assert result.status == "failed" and result.reason.startswith("plant: fmi2GetReal failed")
    assert result.steps == 6 and len(result.data) == 7
    assert np.all(np.isfinite(result.data.view((float, 3))))
    assert [stage is not None for stage in ctypes_way.made] == [way == "helper"]


def test_a_master_runs_once_and_says_so(fmu_paths):
    from cosim.base.errors import ConfigurationError

    master, first = _parking(fmu_paths, stop_time=0.01)
    assert first.completed
    with pytest.raises(ConfigurationError, match="controller, plant: freed when an earlier run ended"):
        master.run(0.01, 1e-4)


def test_a_run_leaves_no_cycle_holding_its_buffers(helper, fmu_paths):
    import gc

    gc.disable()
    try:
        master, result = _parking(fmu_paths, stop_time=0.01)
        plant = master.components["plant"]
        assert result.completed
        assert len(plant._stages) == 0  # freed at once, not at the next garbage collection
    finally:
        gc.enable()


_LIBRARIES = {
    "c-helper": "from cosim.hosting import fmi_stage; fmi_stage.load(); p = fmi_stage._library_path(); "
                "print(p, fmi_stage.status())",
    "native-loop": "from cosim.hosting import native_loop as loop; print(loop.load_library()._name, 'loaded')",
    "plain-c": "from cosim.scenarios import plain; print(plain.load_plain()._name, 'loaded')",
}


@pytest.mark.needs_cc
@pytest.mark.parametrize("library", sorted(_LIBRARIES))
def test_a_cut_library_in_the_cache_is_built_again_not_loaded(tmp_path, library):
    # A truncated _fmi_stage_*.so crashed every run with SIGBUS when it was loaded.
    import os
    import subprocess
    import sys

    program = _LIBRARIES[library]
    env = {**os.environ, "EPS_COSIM_CACHE": str(tmp_path / "cache")}
    first = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, env=env, timeout=300)
    path, _, said = first.stdout.strip().partition(" ")
    assert first.returncode == 0 and said in ("the C helper (cosim/hosting/fmi_stage.c)", "loaded"), first.stderr
    with open(path, "r+b") as library:
        library.truncate(5000)
    again = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, env=env, timeout=300)
    assert again.returncode == 0, (again.returncode, again.stderr[-2000:])
    assert again.stdout.strip().endswith(said)
    assert os.path.getsize(path) > 5000
