"""The FMU adapter's checked step (``fmu_src/eps_fmu.py``), on the cores themselves.

The adapter makes the function the entry library calls on every communication step from source,
for each core class: it reads the attributes of ``Core.snapshot`` itself.  Here, for each of the
six cores, what it keeps after an accepted step, and hands back when a step is refused, must be
exactly what ``Core.snapshot`` gives; a refused step must reach the adapter's refusal with the
reason (a non-finite result, an exception, a Ctrl-C).  The same for the pair the entry library's
short way calls instead (``entry_step``, which keeps the snapshot at once and leaves the check to
the library, and ``settle``, the check for what the library cannot accept).
test_refused_steps.py checks the same through the built FMUs, bit for bit, and
test_status_guard.py that the library makes the check.
"""

import importlib.util
import math

import pytest
from test_refused_steps import BEFORE, CASES, CORES, H

from cosim.build import _FMU_SRC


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


def _steppers(adapter, core):
    """``(checked_step, retake, entry_step, settle), refusals``: the adapter's functions for
    ``core``, with a refusal that keeps what it is given."""
    refusals = []

    def refuse(t, h, saved, error):
        refusals.append((t, h, saved, error))
        return False

    return adapter._step_factory(type(core))(core, refuse), refusals


def _stepper(adapter, core):
    (step, retake, _, _), refusals = _steppers(adapter, core)
    return step, retake, refusals


def _entry_stepper(adapter, core):
    (_, retake, entry_step, settle), refusals = _steppers(adapter, core)
    return entry_step, settle, retake, refusals


def _entry_result(core):
    """What entry_step and settle return for a step taken: the snapshot's numbers, with its list
    when it has one."""
    numbers, items = core.snapshot()
    return numbers if type(core)._step_list is None else (numbers, items)


@pytest.mark.parametrize("instance", list(CASES))
def test_the_checked_step_keeps_and_hands_back_what_core_snapshot_gives(adapter, instance):
    _, inputs, huge = CASES[instance]
    core = _core(instance)
    step, retake, refusals = _stepper(adapter, core)
    retake()
    for k in range(BEFORE):
        for name, value in inputs(k).items():
            setattr(core, name, value)
        assert step(k * H, H) == core.snapshot()[0]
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


@pytest.mark.parametrize("instance", list(CASES))
def test_the_entry_step_keeps_what_core_snapshot_gives_and_settle_puts_back_the_one_before(adapter, instance):
    _, inputs, huge = CASES[instance]
    core = _core(instance)
    entry_step, settle, retake, refusals = _entry_stepper(adapter, core)
    retake()
    for k in range(BEFORE):
        for name, value in inputs(k).items():
            setattr(core, name, value)
        assert entry_step(k * H, H) == _entry_result(core)
    # settle on a step that passes the check: kept, the same numbers handed back.
    assert settle((BEFORE - 1) * H, H) == _entry_result(core)
    numbers, items = core.snapshot()
    for name, value in huge.items():
        setattr(core, name, value)
    taken = entry_step(BEFORE * H, H)  # taken unchecked: the numbers of the overflowed step
    assert not math.isfinite(core.snapshot_total(core.snapshot()))
    assert taken == _entry_result(core)
    assert settle(BEFORE * H, H) is False
    _check_put_back(core, refusals, numbers, items)
    # The refused step is forgotten: the next one refused again puts back the same snapshot.
    entry_step(BEFORE * H, H)
    assert settle(BEFORE * H, H) is False
    assert all(kept is held for kept, held in zip(refusals[-1][2][0], numbers))


@pytest.mark.parametrize("raised", [ZeroDivisionError("inside"), KeyboardInterrupt()])
def test_an_exception_in_the_entry_step_reaches_the_refusal_with_the_last_snapshot(adapter, raised):
    core = _core("controller")
    entry_step, _, retake, refusals = _entry_stepper(adapter, core)
    retake()
    assert entry_step(0.0, H) == _entry_result(core)
    numbers, _ = core.snapshot()

    def broken(t, h):
        raise raised
    core.step = broken
    assert entry_step(H, H) is False
    ((t, h, saved, error),) = refusals
    assert (t, h) == (H, H) and error is raised
    assert all(kept is held for kept, held in zip(saved[0], numbers))


def test_settle_refuses_a_step_whose_numbers_cannot_be_added_with_the_error(adapter):
    # The entry library hands settle what it cannot add (a number of another type): there the
    # sum itself fails, as in the checked step, and the step is refused with that error.
    core = _core("plant")
    entry_step, settle, retake, refusals = _entry_stepper(adapter, core)
    retake()
    assert entry_step(0.0, H)
    numbers, _ = core.snapshot()
    core.step = lambda t, h: setattr(core, "theta_1", "not a number")
    entry_step(H, H)
    assert settle(H, H) is False
    ((t, h, saved, error),) = refusals
    assert (t, h) == (H, H) and isinstance(error, TypeError)
    assert all(kept is held for kept, held in zip(saved[0], numbers))


def test_settle_before_any_snapshot_has_nothing_to_put_back(adapter):
    core = _core("plant")
    entry_step, settle, _, refusals = _entry_stepper(adapter, core)
    core.tau_h = math.inf
    assert entry_step(0.0, H) == _entry_result(core)  # taken unchecked
    assert settle(0.0, H) is False
    ((_, _, saved, error),) = refusals
    assert saved is None and error is None
