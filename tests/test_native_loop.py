"""The master's C loop over native FMUs gives what its Python loop gives, bit for bit, event for event."""

import numpy as np
import pytest

from cosim.scenarios.runner import SCENARIOS, build_master, resolve_parameters, run_scenario

ALL = ("plant", "controller", "tire", "driver")


def _both(monkeypatch, run):
    """The run in C, then with the C loop unavailable (as without a compiler): the Python loop."""
    import cosim.hosting.native_loop

    native_loop, taken = cosim.hosting.native_loop.native_loop, []
    monkeypatch.setattr(cosim.hosting.native_loop, "native_loop", lambda plan: taken.append(native_loop(plan)) or taken[-1])
    fast = run()
    assert taken and all(advance is not None for advance in taken)
    monkeypatch.setattr(cosim.hosting.native_loop, "native_loop", lambda plan: None)
    slow = run()
    return fast, slow


def _assert_same(fast, slow):
    assert fast.status == slow.status
    assert fast.reason == slow.reason
    assert fast.steps == slow.steps
    assert fast.diverged_at == slow.diverged_at
    assert fast.data.dtype.names == slow.data.dtype.names
    for name in fast.data.dtype.names:
        assert np.array_equal(fast.data[name], slow.data[name]), name
    assert fast.traces.keys() == slow.traces.keys()
    for key in fast.traces:
        assert np.array_equal(fast.traces[key][1], slow.traces[key][1])


def test_master_uses_the_c_loop_only_when_every_component_is_native(native_fmu_paths):
    scenario = SCENARIOS["parking"]
    parameters = resolve_parameters(scenario)
    master = build_master(scenario, parameters, fmus=ALL, fmu_paths=native_fmu_paths)
    master.run(0.01, 1e-4)
    assert master.loop == "c"
    mixed = build_master(scenario, parameters, fmus=("plant",), fmu_paths=native_fmu_paths)
    mixed.run(0.01, 1e-4)
    assert mixed.loop == "python"


def test_a_wrapped_step_of_a_native_fmu_is_called_in_the_python_loop(native_fmu_paths):
    """A wrapper set on a component (Component.bind_step's contract) is called at every step: the
    C loop, which calls the FMUs' functions itself, is not taken then."""
    scenario = SCENARIOS["parking"]
    master = build_master(scenario, resolve_parameters(scenario), fmus=ALL, fmu_paths=native_fmu_paths)
    plant, calls = master.components["plant"], []
    bound = plant.bind_step()

    def counted():
        def step(t, h):
            calls.append(t)
            return bound(t, h)
        return step

    plant.bind_step = counted
    result = master.run(0.01, 1e-4)
    assert master.loop == "python" and result.status == "completed" and len(calls) == 100


@pytest.mark.parametrize("controller, algorithm, interval", [(4, "gauss-seidel", None), (2, "jacobi", None),
                                                             (3, "gauss-seidel", 7e-4)])
def test_c_loop_equals_the_python_loop(native_fmu_paths, monkeypatch, controller, algorithm, interval):
    fast, slow = _both(monkeypatch, lambda: run_scenario(
        "parking", controller=controller, fmus=ALL, fmu_paths=native_fmu_paths, stop_time=0.8,
        algorithm=algorithm, output_interval=interval).run)
    _assert_same(fast, slow)
    assert fast.status == "completed"


def test_c_loop_stops_at_the_divergence_limit_as_the_python_loop(native_fmu_paths, monkeypatch):
    fast, slow = _both(monkeypatch, lambda: run_scenario(
        "parking", controller=1, fmus=ALL, fmu_paths=native_fmu_paths, stop_time=1.5).run)
    _assert_same(fast, slow)
    assert fast.status == "diverged" and "exceeds 50" in fast.reason


def test_c_loop_reports_a_refused_step_as_the_python_loop(native_fmu_paths, monkeypatch):
    """Unwatched, an unstable RK4 step (a tiny inertia) grows until the plant refuses to overflow."""
    scenario = SCENARIOS["parking"]
    parameters = resolve_parameters(scenario, params={"plant": {"J1": 1e-6, "h_max": 5e-4}})

    def run():
        master = build_master(scenario, parameters, fmus=ALL, fmu_paths=native_fmu_paths)
        return master.run(2.0, 5e-4, record=("plant.tau_s",))

    fast, slow = _both(monkeypatch, run)
    _assert_same(fast, slow)
    assert fast.status == "failed"
    assert "plant: fmi2DoStep(t=0.0195, h=0.0005) returned fmi2Error" in fast.reason
    assert "would make the state or an output non-finite" in fast.reason
    assert np.all(np.isfinite(fast.data["plant.tau_s"]))
