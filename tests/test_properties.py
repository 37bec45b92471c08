"""Property-based tests (hypothesis): random valid parameters and inputs.

Mostly the plain-Python cores (cheap), and a few examples through the FMUs.
What must hold for every valid draw:

* no exception, and every output finite;
* the plant without inputs, with friction, comes to rest, and its
  mechanical energy ``J1*w1^2/2 + J2*w2^2/2 + K*(th1 - th2)^2/2`` never
  grows from one communication step to the next;
* the controller's output is odd in ``tau_s`` (exactly: IEEE arithmetic
  is sign-symmetric), zero while ``|tau_s|`` stays inside the deadband,
  and never beyond ``tau_a_max``;
* the parking tire load never exceeds ``K_tire_park*theta_max`` (up to the
  rounding of ``theta_2``), and the driving load is the spring;
* each of the four FMUs gives, bit for bit, what its core gives (the tire
  in all three modes, the driver with and without an angle table).

Parameter ranges: the valid range of each declaration where the physics
allows any value (controller, tire, driver), and a band around the
identified i30 values for the plant, where the fixed-step RK4 must also be
stable: ``h_max*F_c/(omega_eps*J2)`` (the stiffness of the regularised
friction near zero speed, times the step) is kept <= 2, inside RK4's
real-axis stability limit of about 2.8.  Beyond it the friction term
chatters at ``|omega_2| ~ omega_eps`` instead of holding the column (still
finite); the defaults give 0.18.

Examples are bounded (``max_examples``) so that the file runs in well under
40 s; there are no deadlines, and nothing is written to a database.
"""

import math

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
from hypothesis import HealthCheck, Phase, assume, given, settings
from hypothesis import strategies as st

from cosim.models import ControllerCore, DriverCore, PlantCore, TireCore
from cosim.models.controller import KV_TABLE_SIZE, MAX_SECTIONS

CHEAP = settings(max_examples=60, deadline=None, database=None)
# The plant's examples cost up to 0.3 s: no shrinking, so that a failure is reported in
# seconds (with the example as drawn), not after minutes of shrinking.
_NO_SHRINK = [Phase.explicit, Phase.reuse, Phase.generate]
PLANT = settings(max_examples=20, deadline=None, database=None, phases=_NO_SHRINK)
FMU = settings(max_examples=6, deadline=None, database=None, phases=_NO_SHRINK,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def real(low, high):
    return st.floats(low, high, allow_nan=False, allow_infinity=False, allow_subnormal=False)


# --- the plant --------------------------------------------------------------------------------

plant_parameters = st.fixed_dictionaries({
    "J1": real(0.01, 0.06),
    "C1": real(0.25, 1.0),  # C1/(2*J1) >= 2/s: the wheel's oscillation decays within the run
    "J2": real(0.02, 0.5),
    "C2": real(0.0, 5.0),
    "K": real(50.0, 400.0),
    "omega_m": real(50.0, 3000.0),
    "F_c": real(0.2, 5.0),
    "omega_eps": real(0.002, 0.05),
    "h_max": real(5e-5, 2e-4),
    "theta_1_start": real(-1.5, 1.5),
    "theta_2_start": real(-1.5, 1.5),
})


def energy(plant):
    return (0.5 * plant.J1 * plant.omega_1 ** 2 + 0.5 * plant.J2 * plant.omega_2 ** 2
            + 0.5 * plant.K * (plant.theta_1 - plant.theta_2) ** 2)


def friction_stiffness(params):
    return params["h_max"] * params["F_c"] / (params["omega_eps"] * params["J2"])


@PLANT
@given(params=plant_parameters)
def test_plant_without_input_comes_to_rest_and_never_gains_energy(params):
    assume(friction_stiffness(params) <= 2.0)
    assume(abs(params["theta_1_start"] - params["theta_2_start"]) > 1e-3)
    plant = PlantCore(**params)
    plant.initialize(0.0)
    start = energy(plant)
    previous = start
    h = 0.01
    for k in range(300):  # 3 s
        plant.step(k * h, h)
        now = energy(plant)
        # (1e-12 of the initial energy: the rounding floor once the plant is at rest)
        assert now <= previous + 1e-12 * start, f"energy grew at t = {(k + 1) * h:.2f} s"
        previous = now
    # At rest: nearly all the initial energy dissipated, no motor torque without a reference.
    assert previous <= 1e-4 * start
    # Speeds on the scale of the initial energy (a large twist rings longer in absolute terms).
    assert abs(plant.omega_1) < 0.02 * math.sqrt(2 * start / plant.J1)
    assert abs(plant.omega_2) < 0.02 * math.sqrt(2 * start / plant.J2)
    assert plant.tau_a == 0.0
    assert plant.tau_s == plant.K * (plant.theta_1 - plant.theta_2)


piecewise_inputs = st.lists(st.tuples(real(-30.0, 30.0), real(-200.0, 200.0), real(-60.0, 60.0)),
                            min_size=1, max_size=12)


@PLANT
@given(params=plant_parameters, inputs=piecewise_inputs, h=real(1e-4, 0.05))
def test_plant_with_bounded_inputs_stays_finite(params, inputs, h):
    assume(friction_stiffness(params) <= 2.0)
    plant = PlantCore(**params)
    plant.initialize(0.0)
    for k, (tau_h, tau_a_ref, tau_l) in enumerate(inputs):
        plant.tau_h, plant.tau_a_ref, plant.tau_l = tau_h, tau_a_ref, tau_l
        for j in range(5):
            plant.step((5 * k + j) * h, h)
        values = [plant.theta_1, plant.omega_1, plant.theta_2, plant.omega_2, plant.tau_s, plant.tau_a]
        assert all(math.isfinite(v) for v in values), values
        # The motor lag never overshoots: tau_a stays between 0 and the references so far.
        references = [0.0] + [r for _, r, _ in inputs[:k + 1]]
        assert min(references) - 1e-9 <= plant.tau_a <= max(references) + 1e-9


# --- the controller -----------------------------------------------------------------------------

@st.composite
def controller_parameters(draw):
    n = draw(st.integers(0, MAX_SECTIONS))
    params = {"n_sections": n, "tau_s0": draw(real(0.0, 5.0)), "Ts": draw(real(2e-5, 1e-3)),
              "tau_a_max": draw(real(1.0, 2000.0))}
    for i in range(1, MAX_SECTIONS + 1):
        params[f"p_{i}"] = draw(real(0.5, 5000.0))
        params[f"z_{i}"] = draw(real(0.5, 5000.0))
    points = draw(st.integers(1, KV_TABLE_SIZE))
    speeds = sorted(draw(st.sets(real(0.0, 60.0), min_size=points, max_size=points)))
    params["kv_points"] = points
    for i, speed in enumerate(speeds, 1):
        params[f"kv_speed_{i}"] = speed
        params[f"kv_gain_{i}"] = draw(real(0.0, 50.0))
    return params


def run_controller(params, tau_s, v_car, h):
    core = ControllerCore(**params)
    core.v_car = v_car[0]
    core.initialize(0.0)
    rows = []
    for k, (torque, speed) in enumerate(zip(tau_s, v_car)):
        core.tau_s, core.v_car = torque, speed
        core.step(k * h, h)
        rows.append((core.tau_a_ref, core.tau_a_map, core.K_v))
    return rows


torques = st.lists(real(-40.0, 40.0), min_size=1, max_size=60)


@CHEAP
@given(params=controller_parameters(), tau_s=torques, data=st.data(), h=real(1e-5, 5e-3))
def test_controller_is_odd_finite_and_limited(params, tau_s, data, h):
    v_car = data.draw(st.lists(real(-60.0, 60.0), min_size=len(tau_s), max_size=len(tau_s)))
    plus = run_controller(params, tau_s, v_car, h)
    minus = run_controller(params, [-x for x in tau_s], v_car, h)
    gains = [params[f"kv_gain_{i}"] for i in range(1, params["kv_points"] + 1)]
    slack = 1e-12 * max(gains)  # the interpolation's rounding
    for (ref, pre, kv), (ref_m, pre_m, kv_m) in zip(plus, minus):
        assert math.isfinite(ref) and math.isfinite(pre)
        assert ref_m == -ref and pre_m == -pre and kv_m == kv
        assert abs(ref) <= params["tau_a_max"]
        assert min(gains) - slack <= kv <= max(gains) + slack


@CHEAP
@given(params=controller_parameters(), fractions=st.lists(real(-1.0, 1.0), min_size=1, max_size=60),
       h=real(1e-5, 5e-3))
def test_controller_gives_no_assist_inside_the_deadband(params, fractions, h):
    tau_s = [f * params["tau_s0"] for f in fractions]
    for ref, pre, _ in run_controller(params, tau_s, [0.0] * len(tau_s), h):
        assert ref == 0.0 and pre == 0.0


# --- the tire and the driver --------------------------------------------------------------------

tire_parameters = st.fixed_dictionaries({
    # (no tiny stiffness: K*theta_max would underflow, and the bound with it)
    "K_tire_park": st.one_of(st.just(0.0), real(1e-3, 1000.0)),
    "theta_max": real(1e-4, 3.0),
    "K_tire_drive": real(0.0, 200.0),
})


@CHEAP
@given(params=tire_parameters, angles=st.lists(real(-50.0, 50.0), min_size=1, max_size=80))
def test_parking_load_never_exceeds_its_saturation(params, angles):
    tire = TireCore(mode=1, **params)
    tire.theta_2 = angles[0]
    tire.initialize(0.0)
    assert tire.tau_l == 0.0
    limit = params["K_tire_park"] * params["theta_max"]
    for k, angle in enumerate(angles):
        tire.theta_2 = angle
        tire.step(k * 1e-3, 1e-3)
        rounding = params["K_tire_park"] * 4 * np.finfo(float).eps * (abs(angle) + params["theta_max"])
        assert abs(tire.tau_l) <= limit * (1 + 1e-15) + rounding
        assert abs(angle - tire.theta_t) <= params["theta_max"] * (1 + 1e-15) + 4 * np.finfo(float).eps * abs(angle)


@CHEAP
@given(params=tire_parameters, angles=st.lists(real(-50.0, 50.0), min_size=1, max_size=30))
def test_driving_load_is_the_spring(params, angles):
    tire = TireCore(mode=2, **params)
    tire.initialize(0.0)
    for k, angle in enumerate(angles):
        tire.theta_2 = angle
        tire.step(k * 1e-3, 1e-3)
        assert tire.tau_l == params["K_tire_drive"] * angle


@CHEAP
@given(params=st.fixed_dictionaries({"Kp": real(0.0, 200.0), "Kd": real(0.0, 20.0), "amplitude": real(-5.0, 5.0),
                                     "frequency": real(0.0, 20.0), "offset": real(-3.0, 3.0)}),
       states=st.lists(st.tuples(real(-10.0, 10.0), real(-100.0, 100.0)), min_size=1, max_size=30),
       h=real(1e-5, 0.1))
def test_driver_is_finite_pd_tracking(params, states, h):
    driver = DriverCore(**params)
    driver.initialize(0.0)
    w = 2 * math.pi * params["frequency"]
    for k, (theta_1, omega_1) in enumerate(states):
        driver.theta_1, driver.omega_1 = theta_1, omega_1
        t = k * h
        driver.step(t, h)
        ref = params["offset"] + params["amplitude"] * math.sin(w * t)
        rate = params["amplitude"] * w * math.cos(w * t)
        assert math.isfinite(driver.tau_h)
        assert driver.tau_h == pytest.approx(params["Kp"] * (ref - theta_1) + params["Kd"] * (rate - omega_1),
                                             rel=1e-12, abs=1e-9)


# --- a few examples through the FMUs ------------------------------------------------------------

@pytest.fixture(scope="module")
def extracted(fmu_paths, tmp_path_factory):
    found = {}
    for name in ("plant", "controller", "tire", "driver"):
        md = read_model_description(str(fmu_paths[name]))
        found[name] = (md, extract(str(fmu_paths[name]), unzipdir=str(tmp_path_factory.mktemp(name))))
    return found


def fmu_run(extracted, instance, params, inputs, h):
    """Every Real output after each step, through the FMU; it must never report a problem."""
    md, folder = extracted[instance]
    vr = {v.name: v.valueReference for v in md.modelVariables}
    types = {v.name: v.type for v in md.modelVariables}
    outputs = [v.name for v in md.modelVariables if v.causality == "output" and v.type == "Real"]
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=folder, modelIdentifier=md.coSimulation.modelIdentifier,
                    instanceName="property")
    fmu.instantiate()
    try:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        for name, value in params.items():
            {"Integer": fmu.setInteger, "String": fmu.setString, "Real": fmu.setReal}[types[name]]([vr[name]],
                                                                                                  [value])
        fmu.exitInitializationMode()  # fmpy raises on any status above fmi2Warning
        rows = []
        for k, values in enumerate(inputs):
            fmu.setReal([vr[name] for name in values], list(values.values()))
            fmu.doStep(currentCommunicationPoint=k * h, communicationStepSize=h)
            rows.append(fmu.getReal([vr[name] for name in outputs]))
        fmu.terminate()
    finally:
        fmu.fmi2FreeInstance(fmu.component)  # never unload pythonfmu's library
    return outputs, np.array(rows)


def core_run(core_class, params, inputs, h, outputs):
    core = core_class(**params)
    core.initialize(0.0)
    rows = []
    for k, values in enumerate(inputs):
        for name, value in values.items():
            setattr(core, name, value)
        core.step(k * h, h)
        rows.append([getattr(core, name) for name in outputs])
    return np.array(rows)


@FMU
@given(params=plant_parameters, inputs=piecewise_inputs, h=real(1e-4, 0.02))
def test_plant_fmu_is_finite_and_equals_its_core(extracted, params, inputs, h):
    assume(friction_stiffness(params) <= 2.0)
    steps = [dict(zip(("tau_h", "tau_a_ref", "tau_l"), values)) for values in inputs]
    outputs, rows = fmu_run(extracted, "plant", params, steps, h)
    assert np.all(np.isfinite(rows))
    assert rows.tobytes() == core_run(PlantCore, params, steps, h, outputs).tobytes()


@FMU
@given(params=controller_parameters(), tau_s=torques, h=real(1e-5, 5e-3), v_car=real(-60.0, 60.0))
def test_controller_fmu_is_finite_and_equals_its_core(extracted, params, tau_s, h, v_car):
    steps = [{"tau_s": torque, "v_car": v_car} for torque in tau_s]
    outputs, rows = fmu_run(extracted, "controller", params, steps, h)
    assert np.all(np.isfinite(rows))
    assert rows.tobytes() == core_run(ControllerCore, params, steps, h, outputs).tobytes()


@FMU
@given(params=tire_parameters, mode=st.sampled_from([0, 1, 2]), v_park_max=real(0.0, 5.0),
       steps=st.lists(st.tuples(real(-50.0, 50.0), real(-60.0, 60.0)), min_size=1, max_size=40),
       h=real(1e-5, 0.05))
def test_tire_fmu_is_finite_and_equals_its_core(extracted, params, mode, v_park_max, steps, h):
    params = {**params, "mode": mode, "v_park_max": v_park_max}
    inputs = [{"theta_2": angle, "v_car": speed} for angle, speed in steps]
    outputs, rows = fmu_run(extracted, "tire", params, inputs, h)
    assert np.all(np.isfinite(rows))
    assert rows.tobytes() == core_run(TireCore, params, inputs, h, outputs).tobytes()


angle_tables = st.one_of(
    st.just(""),
    # (gaps of 0.25 s or more: the table's slope stays within the Driver's 100 rad/s)
    st.lists(st.tuples(real(0.25, 2.0), real(-10.0, 10.0)), min_size=1, max_size=6).map(
        lambda points: "; ".join(f"{t!r},{a!r}" for t, a in zip(np.cumsum([p[0] for p in points]).tolist(),
                                                                  [p[1] for p in points]))))


@FMU
@given(params=st.fixed_dictionaries({"Kp": real(0.0, 200.0), "Kd": real(0.0, 20.0), "amplitude": real(-5.0, 5.0),
                                     "frequency": real(0.0, 20.0), "offset": real(-3.0, 3.0),
                                     "angle_table": angle_tables}),
       states=st.lists(st.tuples(real(-10.0, 10.0), real(-100.0, 100.0)), min_size=1, max_size=40),
       h=real(1e-5, 0.1))
def test_driver_fmu_is_finite_and_equals_its_core(extracted, params, states, h):
    inputs = [{"theta_1": theta, "omega_1": omega} for theta, omega in states]
    outputs, rows = fmu_run(extracted, "driver", params, inputs, h)
    assert np.all(np.isfinite(rows))
    assert rows.tobytes() == core_run(DriverCore, params, inputs, h, outputs).tobytes()
