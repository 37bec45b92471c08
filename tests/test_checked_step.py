"""The FMU adapter's checked step (``CoreSlave._step`` in ``fmu_src/eps_fmu.py``), on the cores themselves.

For each of the six cores, what it keeps after an accepted step, and hands back when a step is
refused, must be exactly what ``Core.snapshot`` gives; a refused step must reach the adapter's
refusal with the reason (a non-finite result, an exception, a Ctrl-C).
test_refused_steps.py checks the same through the built FMUs, bit for bit.
"""

import importlib.util
import math
from types import SimpleNamespace

import pytest
from test_refused_steps import BEFORE, CASES, CORES, H

from cosim.building.pythonfmu import _FMU_SRC


@pytest.fixture(scope="module")
def adapter():
    spec = importlib.util.spec_from_file_location("eps_fmu_under_test", _FMU_SRC / "eps_fmu.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _core(instance, k=0):
    params, inputs, _ = CASES[instance]
    core = CORES[instance](**params)
    for name, value in inputs(k).items():
        setattr(core, name, value)
    core.initialize(0.0)
    return core


def _stepper(adapter, core):
    """``(step, retake, refusals)``: the adapter's checked step on ``core``, its snapshot taken
    again (as at initialisation), and the refusals it made, each with what it was given."""
    refusals = []

    def refuse(t, h, saved, error):
        refusals.append((t, h, saved, error))
        return False

    slave = SimpleNamespace(core=core, _snapshot=None, _refuse_step=refuse)

    def retake():
        slave._snapshot = core.snapshot()

    return (lambda t, h: adapter.CoreSlave._step(slave, t, h)), retake, refusals


@pytest.mark.parametrize("instance", list(CASES))
def test_the_checked_step_keeps_and_hands_back_what_core_snapshot_gives(adapter, instance):
    _, inputs, huge = CASES[instance]
    core = _core(instance)
    step, retake, refusals = _stepper(adapter, core)
    retake()
    for k in range(BEFORE):
        for name, value in inputs(k).items():
            setattr(core, name, value)
        assert step(k * H, H) is True
    numbers, items = core.snapshot()
    for name, value in huge.items():
        setattr(core, name, value)
    assert step(BEFORE * H, H) is False
    _check_put_back(core, refusals, numbers, items)


def _check_put_back(core, refusals, numbers, items):
    """The one refusal, of the step at BEFORE * H for its result, hands back the snapshot
    ``(numbers, items)`` of the last step taken, which makes the core finite again."""
    ((t, h, saved, error),) = refusals
    assert (t, h, error) == (BEFORE * H, H, None)
    kept_numbers, kept_items = saved
    # The very objects the core held after the last step taken, in the snapshot's order.
    assert len(kept_numbers) == len(numbers)
    assert all(kept is held for kept, held in zip(kept_numbers, numbers))
    assert kept_items == items
    assert (kept_items is None) == (type(core)._step_list is None)
    # What the adapter puts back gives a finite core again.
    core.restore_step(saved)
    assert math.isfinite(core.snapshot_total(core.snapshot()))


@pytest.mark.parametrize("raised", [ZeroDivisionError("inside"), KeyboardInterrupt()])
def test_an_exception_in_the_core_step_reaches_the_refusal_with_the_last_snapshot(adapter, raised):
    core = _core("controller")
    step, retake, refusals = _stepper(adapter, core)
    assert step(0.0, H)  # a step before the first snapshot (retake) is checked too
    retake()
    assert step(H, H)
    numbers, _ = core.snapshot()

    def broken(t, h):
        raise raised
    core.step = broken  # looked up on each call
    assert step(2 * H, H) is False
    ((t, h, saved, error),) = refusals
    assert (t, h) == (2 * H, H) and error is raised
    assert all(kept is held for kept, held in zip(saved[0], numbers))


def test_a_refusal_before_any_snapshot_has_nothing_to_put_back(adapter):
    core = _core("plant")
    step, _, refusals = _stepper(adapter, core)
    core.tau_h = math.inf
    assert step(0.0, H) is False
    ((_, _, saved, error),) = refusals
    assert saved is None and error is None
