"""The master's loop in C (cosim/fmi/fmi_stage.c's Loop) against its Python loop: the same runs, bit for bit.

A Gauss-Seidel run whose components are plain cores and FMUs with a C Stage
takes the C loop unless ``EPS_COSIM_C_LOOP=0``; each case runs both ways and
compares everything a run gives.
"""

import math
from array import array

import numpy as np
import pytest

from cosim.fmi import fmi_stage
from cosim.scenarios import DEFAULT_RECORD, SCENARIOS, build_master, resolve_parameters

ALL = ("plant", "controller", "tire", "driver")


@pytest.fixture(autouse=True)
def _helper():
    # CI installs a C compiler; the Python headers come with the interpreter.
    assert fmi_stage.load() is not None, fmi_stage.status()


def _run(monkeypatch, way, fmu_paths=None, fmus=("plant", "controller"), sections=None, stop_time=0.3,
         record=None, output_interval=None, change=None, scenario="parking"):
    monkeypatch.setenv("EPS_COSIM_C_LOOP", "1" if way == "c" else "0")
    preset = SCENARIOS[scenario]
    master = build_master(preset, resolve_parameters(preset, sections=sections), fmus=fmus, fmu_paths=fmu_paths)
    if change is not None:
        change(master)
    result = master.run(stop_time, 1e-4, record=DEFAULT_RECORD if record is None else record,
                        limits={"plant.tau_s": 50.0}, output_interval=output_interval)
    in_c = "fmi_stage.c's Loop" in master.loop_source
    assert in_c == (way == "c"), master.loop_source[:80]
    return result


def _same(first, second):
    assert (first.status, first.reason, first.steps, first.diverged_at) == (
        second.status, second.reason, second.steps, second.diverged_at)
    assert first.data.dtype == second.data.dtype
    assert first.data.tobytes() == second.data.tobytes()
    assert first.traces.keys() == second.traces.keys()
    for name, (time, values) in first.traces.items():
        assert second.traces[name][0].tobytes() == time.tobytes()
        assert second.traces[name][1].tobytes() == values.tobytes()


def _both(monkeypatch, **options):
    c, python = _run(monkeypatch, "c", **options), _run(monkeypatch, "python", **options)
    _same(c, python)
    return c


def test_the_parking_run_with_its_fmus_is_the_same_in_c(monkeypatch, fmu_paths):
    result = _both(monkeypatch, fmu_paths=fmu_paths)
    assert result.completed and len(result.data) == 3001 and np.all(np.isfinite(result.data["plant.tau_s"]))


def test_every_component_a_pythonfmu_fmu_is_the_same_in_c(monkeypatch, fmu_paths):
    assert _both(monkeypatch, fmu_paths=fmu_paths, fmus=ALL, stop_time=0.2).completed


@pytest.mark.parametrize("record, interval", [(["plant.tau_s", "driver.tau_h"], 7e-4), (None, 3e-4),
                                              (["plant.tau_s"], None)])
def test_cores_with_an_output_interval_or_some_signals_are_the_same_in_c(monkeypatch, record, interval):
    result = _both(monkeypatch, fmus=(), record=record, output_interval=interval, stop_time=0.2013)
    assert result.completed and result.data["time"][-1] == pytest.approx(0.2013)


def test_a_run_over_the_limit_diverges_at_the_same_step_in_c(monkeypatch, fmu_paths):
    result = _both(monkeypatch, fmu_paths=fmu_paths, sections=[(150.0, 100.0)], stop_time=2.0)
    assert result.diverged and "exceeds 50" in result.reason


def test_a_non_finite_core_output_and_the_fmus_refusal_are_the_same_in_c(monkeypatch, fmu_paths):
    def nan_driver(master):
        driver = master.components["driver"].core

        def step(t, h):
            driver.tau_h = math.nan if t >= 4.5e-4 else 0.0
        driver.step = step

    result = _both(monkeypatch, fmu_paths=fmu_paths, change=nan_driver, stop_time=0.01)
    assert result.diverged and "driver.tau_h" in result.reason
    # a core alone: the master's check of the values finds it
    cores = _both(monkeypatch, fmus=(), change=nan_driver, stop_time=0.01)
    assert cores.diverged and cores.reason.startswith("driver.tau_h, plant.theta_1")


def test_a_core_with_its_own_setattr_gets_its_inputs_through_it_in_c(monkeypatch):
    """The C loop stores a core's inputs straight into it (PyObject_GenericSetAttr) only when the
    core's class has no __setattr__ of its own: one that has gets every input through it, as in
    the Python loop."""
    seen = []

    def watched_tire(master):
        tire = master.components["tire"].core
        base = type(tire)

        def watched_setattr(core, name, value):
            seen.append(name)
            base.__setattr__(core, name, value)
        tire.__class__ = type("WatchedTire", (base,), {"__setattr__": watched_setattr})

    counts, watched = [], {}
    for way in ("c", "python"):
        del seen[:]
        watched[way] = _run(monkeypatch, way, fmus=(), change=watched_tire, stop_time=0.05)
        counts.append(seen.count("theta_2"))
        assert watched[way].completed
    assert counts == [500, 500]
    _same(watched["c"], _run(monkeypatch, "c", fmus=(), stop_time=0.05))


def test_a_core_that_raises_fails_the_run_at_the_same_step_with_the_rows_before_it_in_c(monkeypatch):
    def failing_tire(master):
        tire = master.components["tire"].core
        original = tire.step

        def step(t, h):
            if t >= 0.0123 - 1e-12:
                raise ZeroDivisionError("a bad tire")
            original(t, h)
        tire.step = step

    result = _both(monkeypatch, fmus=(), change=failing_tire, stop_time=0.05)
    assert result.status == "failed" and "a bad tire" in result.reason, result.reason
    assert result.steps == 123 and len(result.data) == 124  # the initial row and the 123 steps before


@pytest.mark.parametrize("record, interval", [(None, None), (["plant.tau_s"], 5e-4)], ids=["every-step", "some"])
def test_an_interruption_after_a_steps_row_went_in_leaves_the_rows_and_traces_of_the_steps_before(
        monkeypatch, record, interval):
    # In the Python loop a second Ctrl-C could land after a step appended its trace or its row: the
    # run counted the steps before it but kept that step's row too (one row more than the steps).
    import cosim.master

    class Rows(array):
        rows = 0

        def extend(self, values):
            super().extend(values)
            Rows.rows += 1
            if Rows.rows == 25:  # just after the 24th step's row went in (the first is the initial row)
                raise KeyboardInterrupt

    init = cosim.master.Recorder.__init__

    def with_rows(self, *args, **kwargs):
        init(self, *args, **kwargs)
        self.rows = Rows("d")

    monkeypatch.setattr(cosim.master.Recorder, "__init__", with_rows)
    result = _run(monkeypatch, "python", fmus=(), stop_time=0.05, record=record, output_interval=interval)
    every = 1 if interval is None else 5
    assert result.status == "interrupted"
    assert result.steps == 24 * every - 1 and len(result.data) == 24  # the initial row and the steps before
    assert all(len(values) == result.steps + 1 for _, values in result.traces.values())


@pytest.mark.parametrize("way", ["c", "python"])
def test_a_second_ctrl_c_as_a_block_of_steps_returns_counts_that_block(monkeypatch, way):
    # The handler raised as advance returned, its rows handed over: the run counted one block
    # of steps fewer than its rows (4801 rows for 4700 steps in a CI run).
    from cosim.master import Master

    compile_loop = Master._compile_loop

    def interrupted_after_the_seventh(self, *args, **kwargs):
        advance, source = compile_loop(self, *args, **kwargs)
        calls = []

        def returned_then_interrupted(first, last):
            event = advance(first, last)
            calls.append(last)
            if len(calls) == 7:
                raise KeyboardInterrupt
            return event
        return returned_then_interrupted, source

    monkeypatch.setattr(Master, "_compile_loop", interrupted_after_the_seventh)
    result = _run(monkeypatch, way, fmus=(), stop_time=0.2)
    assert result.status == "interrupted"
    assert result.steps == 700 and len(result.data) == 701
    assert all(len(values) == 701 for _, values in result.traces.values())


def test_the_c_loop_takes_no_jacobi_run(monkeypatch, fmu_paths):
    monkeypatch.setenv("EPS_COSIM_C_LOOP", "1")
    preset = SCENARIOS["parking"]
    master = build_master(preset, resolve_parameters(preset), fmu_paths=fmu_paths, algorithm="jacobi")
    master.run(0.01, 1e-4)
    assert master.loop_source.startswith("def advance(")


@pytest.mark.parametrize("ops, words", [
    ([("nothing",)], "('core', ...) or ('stage', ...)"),
    ([("core", object(), print, ["x"], [7], [], 0)], "input slots[0] must be an integer from 0 to 2"),
    ([("core", object(), print, ["x", "y"], [0], [], 0)], "as many names as slots"),
    ([("core", object(), print, [], [], ["x"], 3)], "the outputs go beyond values"),
    ([("stage", object(), print)], "must be cosim.fmi._fmi_stage.Stage"),
])
def test_the_loop_refuses_ops_that_would_reach_out_of_its_values(ops, words):
    loop_type = fmi_stage.load().Loop
    with pytest.raises((TypeError, ValueError)) as raised:
        loop_type(values=array("d", [0.0] * 3), ops=ops, start_time=0.0, stop_time=1.0, step=0.1, n_steps=10,
                  every=1, record_slots=None, watched_slots=[], limits=[], traced_slots=[], rows=array("d"),
                  traced=array("d"), failed_at=[None])
    assert words in str(raised.value)
