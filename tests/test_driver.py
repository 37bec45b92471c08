"""The Driver: its manoeuvres, the timing of its outputs, its bounds and its table search.

Expected values are written out from the manoeuvres' definitions (the module
docstring of ``cosim.models.driver``), not computed by the core's own code.
"""

import math
import random

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

from cosim.models import DriverCore, ParameterError
from cosim.models.driver import (
    MANOEUVRE_RAMP,
    MANOEUVRE_SINE,
    MANOEUVRE_SINE_DWELL,
    MANOEUVRE_STEP,
    MANOEUVRE_TABLE,
    MAX_TABLE_ENTRIES,
    parse_angle_table,
)


def commands(params, times, h=1e-3):
    """theta_ref after step(t - h, h) for each t, with theta_1 = omega_1 = 0: the command at t."""
    driver = DriverCore(**params)
    driver.initialize(0.0)
    found = []
    for t in times:
        driver.step(t - h, h)
        found.append(driver.theta_ref)
    return found


def law_at(params, t, theta_1=0.0, omega_1=0.0):
    """tau_h after step(t, h): the PD law at t."""
    driver = DriverCore(theta_1=theta_1, omega_1=omega_1, **params)
    driver.initialize(0.0)
    driver.step(t, 1e-3)
    return driver.tau_h


# --- timing: theta_ref at t + h, tau_h the law at t ------------------------------------------------

def test_theta_ref_after_a_step_is_the_command_at_its_end():
    driver = DriverCore(amplitude=1.0, frequency=0.5)
    driver.initialize(0.0)
    assert driver.theta_ref == 0.0
    driver.step(0.0, 0.1)
    assert driver.theta_ref == pytest.approx(math.sin(math.pi * 0.1), abs=1e-15)  # not sin(0)
    driver.step(0.1, 0.4)
    assert driver.theta_ref == pytest.approx(1.0, abs=1e-15)


def test_tau_h_is_the_law_at_the_start_of_the_step():
    """tau_h has direct feedthrough: it answers the inputs set for t, with the command at t."""
    driver = DriverCore(amplitude=1.0, frequency=0.5, Kp=10.0, Kd=2.0, theta_1=0.2, omega_1=0.5)
    driver.initialize(0.0)
    driver.step(0.5, 0.1)  # command at 0.5: sin(pi/2) = 1, rate pi*cos(pi/2) = 0
    assert driver.tau_h == pytest.approx(10.0 * (1.0 - 0.2) + 2.0 * (0.0 - 0.5), abs=1e-12)


def test_default_sine_is_unchanged_bit_for_bit():
    """The default command is today's offset + A*sin(2*pi*f*t), as the same floating-point operations."""
    driver = DriverCore(theta_1=0.01, omega_1=-0.2)
    driver.initialize(0.0)
    amplitude, omega = math.radians(120.0), 2.0 * math.pi * 0.5
    for i in range(2000):
        t = i * 1e-4
        driver.step(t, 1e-4)
        phase = omega * t
        ref, rate = 0.0 + amplitude * math.sin(phase), amplitude * omega * math.cos(phase)
        assert driver.tau_h == 20.0 * (ref - 0.01) + 1.0 * (rate - -0.2)
        assert driver.theta_ref == 0.0 + amplitude * math.sin(omega * (t + 1e-4))


# --- the manoeuvres ----------------------------------------------------------------------------------

def test_step_steer_rises_linearly_then_holds():
    params = dict(manoeuvre=MANOEUVRE_STEP, amplitude=0.8, offset=0.1, t_start=1.0, rise_time=0.2)
    found = commands(params, [0.5, 1.0, 1.05, 1.1, 1.2, 3.0])
    assert found == pytest.approx([0.1, 0.1, 0.1 + 0.2, 0.1 + 0.4, 0.9, 0.9], abs=1e-12)
    # the rate of the rise reaches the D term: 0.8 / 0.2 = 4 rad/s
    assert law_at({**params, "Kp": 0.0, "Kd": 1.0}, 1.1) == pytest.approx(4.0, abs=1e-12)
    assert law_at({**params, "Kp": 0.0, "Kd": 1.0}, 1.3) == 0.0


def test_ideal_step_steer():
    params = dict(manoeuvre=MANOEUVRE_STEP, amplitude=-0.5, t_start=0.3, rise_time=0.0)
    assert commands(params, [0.2, 0.3, 0.301, 5.0]) == [0.0, -0.5, -0.5, -0.5]
    assert law_at({**params, "Kd": 3.0}, 0.3) == 20.0 * -0.5  # the step's rate is taken as 0


def test_ramp_with_and_without_a_hold():
    held = dict(manoeuvre=MANOEUVRE_RAMP, rate=0.5, amplitude=1.0, t_start=1.0, offset=-0.2)
    assert commands(held, [0.5, 1.0, 2.0, 2.9, 3.0, 10.0]) == pytest.approx(
        [-0.2, -0.2, 0.3, 0.75, 0.8, 0.8], abs=1e-12)
    free = dict(manoeuvre=MANOEUVRE_RAMP, rate=-0.25, amplitude=0.0)
    assert commands(free, [0.0, 4.0, 40.0]) == pytest.approx([0.0, -1.0, -10.0], abs=1e-12)
    assert law_at({**free, "Kp": 0.0}, 2.0) == pytest.approx(-0.25, abs=1e-15)


def test_sine_with_dwell_has_the_fmvss_126_shape():
    """0.7 Hz: up to A at 1/(4f), down to -A at 3/(4f), held for the dwell, back to 0 a quarter period later."""
    f, dwell, a, start = 0.7, 0.5, 2.0, 0.25
    params = dict(manoeuvre=MANOEUVRE_SINE_DWELL, amplitude=a, frequency=f, dwell_time=dwell, t_start=start)
    q, period = 0.25 / f, 1.0 / f
    times = [0.1, start + q, start + 2 * q, start + 3 * q - 1e-9, start + 3 * q + 0.2, start + 3 * q + dwell,
             start + 3 * q + dwell + q / 2, start + period + dwell, start + period + dwell + 1.0]
    expected = [0.0, a, 0.0, -a, -a, -a, -a * math.cos(math.pi / 4), 0.0, 0.0]
    assert commands(params, times) == pytest.approx(expected, abs=1e-7)
    # continuous: no jump anywhere along a fine grid
    grid = np.arange(0.0, start + period + dwell + 0.5, 1e-4)
    values = np.array(commands(params, grid.tolist(), h=1e-4))
    assert np.max(np.abs(np.diff(values))) < a * 2 * math.pi * f * 1e-4 * 1.01
    assert values.min() == pytest.approx(-a, abs=1e-12) and values.max() == pytest.approx(a, abs=1e-6)
    # the dwell holds the level for dwell_time
    held = grid[np.abs(values + a) < 1e-9]
    assert held[-1] - held[0] == pytest.approx(dwell, abs=2e-3)


def test_sine_waits_for_its_start_time():
    params = dict(manoeuvre=MANOEUVRE_SINE, amplitude=1.0, frequency=1.0, offset=0.3, t_start=2.0)
    assert commands(params, [1.0, 2.0, 2.25]) == pytest.approx([0.3, 0.3, 1.3], abs=1e-12)


def test_manoeuvre_0_is_the_table_when_given_else_the_sine():
    table = "0,0; 1,1"
    assert commands({"angle_table": table}, [0.5]) == commands({"manoeuvre": MANOEUVRE_TABLE,
                                                                 "angle_table": table}, [0.5])
    assert commands({}, [0.3]) == commands({"manoeuvre": MANOEUVRE_SINE}, [0.3])


# --- bounds and parameter checks ---------------------------------------------------------------------

@pytest.mark.parametrize("params, named", [
    ({"amplitude": 1e308}, "amplitude = 1e+308 is out of range"),
    ({"amplitude": -13.0}, "amplitude"),
    ({"offset": 20.0}, "offset"),
    ({"frequency": 1e308}, "frequency = 1e+308 is out of range"),
    ({"Kp": 1e308}, "Kp"),
    ({"Kd": 1e300}, "Kd"),
    ({"rate": 1e308}, "rate"),
    ({"manoeuvre": 6}, "manoeuvre"),
    ({"t_start": -1.0}, "t_start"),
    ({"rise_time": math.inf}, "rise_time"),
    ({"angle_table": "0,0; 5e-324,1e308"}, "beyond +-12.5664 rad"),
    ({"angle_table": "0,0; 5e-324,1"}, "faster than 100 rad/s"),
    ({"angle_table": "0,0; 1,0", "manoeuvre": MANOEUVRE_SINE}, "does not use it"),
    ({"manoeuvre": MANOEUVRE_TABLE}, "needs an angle_table"),
    ({"manoeuvre": MANOEUVRE_STEP, "amplitude": 2.0, "rise_time": 1e-300}, "make rise_time >= 0.02 s"),
    ({"manoeuvre": MANOEUVRE_RAMP, "rate": 0.0}, "rate must not be 0"),
    ({"manoeuvre": MANOEUVRE_RAMP, "rate": -1.0, "amplitude": 1.0}, "give them the same sign"),
    ({"manoeuvre": MANOEUVRE_SINE_DWELL, "frequency": 0.0}, "frequency must be > 0"),
])
def test_unphysical_parameters_are_refused(params, named):
    driver = DriverCore(**params)
    with pytest.raises(ParameterError) as raised:
        driver.initialize(0.0)
    assert named in str(raised.value)


def test_table_size_is_bounded():
    ok = "; ".join(f"{i},0" for i in range(MAX_TABLE_ENTRIES))
    assert len(parse_angle_table(ok)[0]) == MAX_TABLE_ENTRIES
    with pytest.raises(ValueError, match=f"more than {MAX_TABLE_ENTRIES} entries"):
        parse_angle_table(ok + f"; {MAX_TABLE_ENTRIES},0")
    # empty entries (";;") do not count
    assert len(parse_angle_table(ok + ";;;")[0]) == MAX_TABLE_ENTRIES


def test_every_valid_extreme_stays_finite():
    """The largest angles, rates, gains and frequency with large inputs: a finite torque."""
    for params in (dict(amplitude=4 * math.pi, frequency=100.0, Kp=1e4, Kd=1e3, offset=-4 * math.pi),
                   dict(manoeuvre=MANOEUVRE_STEP, amplitude=4 * math.pi, rise_time=4 * math.pi / 100, Kd=1e3),
                   dict(manoeuvre=MANOEUVRE_RAMP, rate=100.0, amplitude=0.0, Kd=1e3),
                   dict(angle_table=f"0,{-4 * math.pi!r}; 0.2513274122871835,{4 * math.pi!r}", Kd=1e3)):
        driver = DriverCore(theta_1=1e3, omega_1=-1e5, **params)
        driver.initialize(0.0)
        for i in range(100):
            driver.step(i * 0.01, 0.01)
            assert math.isfinite(driver.tau_h) and math.isfinite(driver.theta_ref)


# --- the table search ----------------------------------------------------------------------------------

def _linear_search(times, angles, t):
    """The table lookup as it was before the bisection: a scan from the first interval."""
    if t <= times[0]:
        return angles[0], 0.0
    last = len(times) - 1
    if t >= times[last]:
        return angles[last], 0.0
    i = 1
    while times[i] < t:
        i += 1
    slope = (angles[i] - angles[i - 1]) / (times[i] - times[i - 1])
    return angles[i - 1] + slope * (t - times[i - 1]), slope


def test_table_search_equals_the_linear_scan_bit_for_bit():
    rng = random.Random(7)
    times = [0.0]
    for _ in range(500):
        times.append(times[-1] + rng.choice([1e-3, 0.01, 0.1, 0.5]))
    angles = [0.3]
    for a, b in zip(times, times[1:]):  # a walk at up to 50 rad/s, within the Driver's bounds
        angles.append(max(-12.0, min(12.0, angles[-1] + rng.uniform(-50.0, 50.0) * (b - a))))
    table = "; ".join(f"{t!r},{a!r}" for t, a in zip(times, angles))
    parsed_times, parsed_angles = parse_angle_table(table)
    driver = DriverCore(manoeuvre=MANOEUVRE_TABLE, angle_table=table)
    driver.initialize(0.0)
    # forward at small steps, then jumps back and forth, exact breakpoints and the ends
    queries = [k * 7e-4 for k in range(3000)]
    queries += [rng.uniform(-1.0, times[-1] + 1.0) for _ in range(2000)]
    queries += times + times[::-1] + [times[-1] - 1e-12, times[0] + 1e-12]
    for t in queries:
        assert driver.command(t) == _linear_search(parsed_times, parsed_angles, t), t


def test_table_lookup_keeps_its_place():
    """Stepping forward moves the kept interval by at most one; a jump finds it by bisection."""
    table = "; ".join(f"{i * 0.01!r},{0.001 * (i % 5)!r}" for i in range(10_000))
    driver = DriverCore(angle_table=table)
    driver.initialize(0.0)
    for i in range(1, 2000):
        driver.step(i * 0.004, 0.004)
        t = i * 0.004 + 0.004
        assert driver._times[driver._k - 1] < t <= driver._times[driver._k]
    driver.step(95.555, 1e-3)  # far ahead
    assert driver._times[driver._k - 1] < 95.556 <= driver._times[driver._k]
    driver.step(0.0355, 1e-3)  # back again
    assert driver._times[driver._k - 1] < 0.0365 <= driver._times[driver._k]


def test_state_restores_the_table_place():
    table = "0,0; 1,1; 2,0; 3,1"
    driver = DriverCore(angle_table=table)
    driver.initialize(0.0)
    driver.step(2.5, 0.1)
    saved = driver.get_state()
    driver.step(0.2, 0.1)
    driver.set_state(saved)
    driver.step(2.6, 0.1)
    assert driver.theta_ref == pytest.approx(0.7, abs=1e-12)


# --- through the FMU -------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def driver_fmu(fmu_paths, tmp_path_factory):
    md = read_model_description(str(fmu_paths["driver"]))
    return md, extract(str(fmu_paths["driver"]), unzipdir=str(tmp_path_factory.mktemp("driver")))


def _fmu(driver_fmu, params):
    md, folder = driver_fmu
    variables = {v.name: v for v in md.modelVariables}
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=folder, modelIdentifier=md.coSimulation.modelIdentifier,
                    instanceName="driver_test")
    fmu.instantiate()
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    for name, value in params.items():
        var = variables[name]
        {"Integer": fmu.setInteger, "String": fmu.setString, "Real": fmu.setReal}[var.type]([var.valueReference],
                                                                                          [value])
    return fmu, {name: var.valueReference for name, var in variables.items()}


def test_fmu_theta_ref_after_do_step_is_at_its_end(driver_fmu):
    fmu, vr = _fmu(driver_fmu, {"amplitude": 1.0})
    try:
        fmu.exitInitializationMode()
        fmu.doStep(0.0, 0.1)
        (theta_ref,) = fmu.getReal([vr["theta_ref"]])
        assert theta_ref == pytest.approx(math.sin(math.pi * 0.1), abs=1e-15)
    finally:
        fmu.terminate()
        fmu.fmi2FreeInstance(fmu.component)


@pytest.mark.parametrize("params", [
    {"manoeuvre": MANOEUVRE_STEP, "amplitude": 0.5, "t_start": 0.05, "rise_time": 0.03},
    {"manoeuvre": MANOEUVRE_RAMP, "rate": 2.0, "amplitude": 0.3, "t_start": 0.02},
    {"manoeuvre": MANOEUVRE_SINE_DWELL, "frequency": 7.0, "dwell_time": 0.05, "amplitude": -1.0},
    {"manoeuvre": MANOEUVRE_TABLE, "angle_table": "0,0; 0.05,0.4; 0.12,-0.3; 0.2,0.6"},
])
def test_fmu_manoeuvres_equal_the_core(driver_fmu, params):
    fmu, vr = _fmu(driver_fmu, params)
    core = DriverCore(**params)
    core.initialize(0.0)
    h = 1e-3
    try:
        fmu.exitInitializationMode()
        for k in range(300):
            theta_1, omega_1 = 0.1 * math.sin(k * 0.1), math.cos(k * 0.3)
            fmu.setReal([vr["theta_1"], vr["omega_1"]], [theta_1, omega_1])
            core.theta_1, core.omega_1 = theta_1, omega_1
            fmu.doStep(k * h, h)
            core.step(k * h, h)
            assert fmu.getReal([vr["tau_h"], vr["theta_ref"]]) == [core.tau_h, core.theta_ref]
    finally:
        fmu.terminate()
        fmu.fmi2FreeInstance(fmu.component)


@pytest.mark.parametrize("params", [{"amplitude": 1e308}, {"frequency": 1e308},
                                    {"angle_table": "0,0; 5e-324,1e308"}])
def test_fmu_refuses_unphysical_parameters(driver_fmu, params):
    fmu, _ = _fmu(driver_fmu, params)
    try:
        with pytest.raises(Exception, match="fmi2ExitInitializationMode"):
            fmu.exitInitializationMode()
    finally:
        fmu.fmi2FreeInstance(fmu.component)
