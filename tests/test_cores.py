"""The plain-Python cores against independent expectations.

Every expectation here comes from outside the code under test: transfer
functions written from the spec's equations and simulated with python-control
and scipy, closed forms derived by hand (in the comments), or values worked by
hand and written into the test.  No test compares a core with its own output
(except to check a symmetry or a hold, where the property is the point).
"""

import functools
import math
import re
from fractions import Fraction

import numpy as np
import pytest
import scipy.signal as signal
from scipy.optimize import brentq

from cosim.models import (
    ControllerCore,
    DriverCore,
    ParameterError,
    PlantCore,
    TireCore,
)
from cosim.models.controller import DEFAULT_SECTIONS

# Paper eq. 14 and Table III, restated here (not read from the declarations)
# so that a changed default is noticed.
J1, C1, J2, C2, K = 0.044, 0.25, 0.11, 1.35, 143.24
OMEGA_M = 2 * math.pi * 100


# --------------------------------------------------------------------------
# Plant, friction off, against the spec's transfer functions
# --------------------------------------------------------------------------

def _plant_transfer_functions():
    """Transfer functions of the linear plant (F_c = 0), (paper eqs. 24-28).

    dom(s) = (J1 s^2 + C1 s + K)(J2 s^2 + C2 s + K) - K^2, written out as in the
    spec.  Eliminating theta_1 from the two mass equations gives, for a torque
    T acting on the column (tau_a - tau_l) and tau_h on the wheel:

        theta_2 = [(J1 s^2 + C1 s + K) T + K tau_h] / dom
        tau_s   = K (theta_1 - theta_2) = [-K (J1 s^2 + C1 s) T + K (J2 s^2 + C2 s) tau_h] / dom
                = -G1 T + G2 tau_h

    and tau_a = G_m tau_a_ref with G_m = omega_m / (s + omega_m).  So a step of
    tau_a_ref gives tau_s through -G1*G_m, the loop of the analysis.
    Returns {input: {output: (num, den)}} for the inputs tau_a_ref, tau_h, tau_l.
    """
    dom = np.array([J1 * J2, J1 * C2 + J2 * C1, C1 * C2 + J1 * K + J2 * K, C1 * K + C2 * K, 0.0])
    dom_over_s = dom[:-1]  # G1 and G2 have a factor s above and below; cancel it
    G1 = (K * np.array([J1, C1]), dom_over_s)
    G2 = (K * np.array([J2, C2]), dom_over_s)
    column = (np.array([J1, C1, K]), dom)  # theta_2 / T
    wheel = (np.array([K]), dom)  # theta_2 / tau_h
    Gm = (np.array([OMEGA_M]), np.array([1.0, OMEGA_M]))

    def times(a, b, sign=1.0):
        return sign * np.polymul(a[0], b[0]), np.polymul(a[1], b[1])

    one = (np.array([1.0]), np.array([1.0]))
    zero = None  # no path from this input
    return {
        "tau_a_ref": {"theta_2": times(column, Gm), "tau_s": times(G1, Gm, -1.0), "tau_a": Gm},
        "tau_h": {"theta_2": wheel, "tau_s": G2, "tau_a": zero},
        "tau_l": {"theta_2": times(column, one, -1.0), "tau_s": G1, "tau_a": zero},
    }


def _run_plant(inputs, h, stop, **params):
    plant = PlantCore(F_c=0.0, **params)
    plant.initialize()
    for name, value in inputs.items():
        plant.set(name, value)
    n = int(round(stop / h))
    out = np.empty((n + 1, 3))
    out[0] = plant.theta_2, plant.tau_s, plant.tau_a
    for k in range(n):
        plant.step(k * h, h)
        out[k + 1] = plant.theta_2, plant.tau_s, plant.tau_a
    return np.arange(n + 1) * h, out


_STOP = 0.5
_FINE = np.arange(int(round(_STOP / 1e-4)) + 1) * 1e-4


@functools.lru_cache(maxsize=None)
def _step_reference(source, amplitude):
    """Step responses of theta_2, tau_s, tau_a to ``source`` on the 1e-4 s grid."""
    tfs = _plant_transfer_functions()[source]
    # lsim holds the input linearly between grid points: exact for a step.
    return {output: (signal.lsim(tfs[output], np.full(_FINE.size, amplitude), _FINE)[1]
                     if tfs[output] is not None else np.zeros(_FINE.size))
            for output in ("theta_2", "tau_s", "tau_a")}


@pytest.mark.parametrize("source, amplitude", [("tau_a_ref", 3.0), ("tau_h", 2.0), ("tau_l", 5.0)])
@pytest.mark.parametrize("h", [1e-4, 1e-2])
def test_plant_step_matches_transfer_functions(source, amplitude, h):
    """Step of one input from rest, friction off: theta_2, tau_s and tau_a.

    The reference is the step response of the transfer functions above
    (scipy.signal.lsim, exact for a step input).  RK4 with internal step
    h_max = 1e-4 s: its global error on the fastest mode, the motor lag at
    omega_m = 628 rad/s, is of relative order (omega_m h_max)^4 / 120 ~ 1e-7;
    the torsion mode (~67 rad/s) is far better resolved.  So 1e-6 of each
    signal's range is a safe bound, and anything wrong in the model (a sign,
    a missing term, a 1 % parameter error) is orders of magnitude above it.
    With h = 1e-2 the core must sub-step: the same accuracy at the coarse
    instants (RK4 at 1e-2 itself would be unstable, see the next test).
    """
    t, out = _run_plant({source: amplitude}, h, _STOP)
    for column, output in enumerate(("theta_2", "tau_s", "tau_a")):
        expected = np.interp(t, _FINE, _step_reference(source, amplitude)[output])  # t is on the grid
        scale = max(np.abs(expected).max(), 1e-3)
        np.testing.assert_allclose(out[:, column], expected, rtol=0, atol=1e-6 * scale,
                                   err_msg=f"{output} after a step of {source}, h = {h}")


def test_plant_long_run_slopes_match_hand_values():
    """Free column, friction off: after a step T of tau_a_ref both masses end up turning at
    omega = T/(C1 + C2), and tau_s settles where the wheel's damping C1*omega is balanced by
    the torsion bar: tau_s = -C1*T/(C1 + C2) (the wheel is dragged along)."""
    T = 2.0
    plant = PlantCore(F_c=0.0)
    plant.initialize()
    plant.tau_a_ref = T
    # One long step, sub-stepped.  The slowest decaying mode is the torsion mode, whose poles
    # (roots of dom(s)/s) have real part ~ -3.9 rad/s: after 5 s it is down by e^-19.
    plant.step(0.0, 5.0)
    assert plant.omega_2 == pytest.approx(T / (C1 + C2), rel=1e-6)
    assert plant.omega_1 == pytest.approx(T / (C1 + C2), rel=1e-6)
    assert plant.tau_s == pytest.approx(-C1 * T / (C1 + C2), rel=1e-6)
    assert plant.tau_a == pytest.approx(T, rel=1e-9)


def test_plant_without_substepping_would_be_wrong():
    """The check above can fail: with h_max = h = 1e-2, RK4 is outside its stability region
    for the motor lag (omega_m*h = 6.3 > 2.79) and the result is useless."""
    plant = PlantCore(F_c=0.0, h_max=1e-2)
    plant.initialize()
    plant.tau_a_ref = 3.0
    for k in range(50):
        plant.step(k * 1e-2, 1e-2)
    assert not abs(plant.tau_a - 3.0) < 1.0


def test_plant_initial_outputs_follow_start_angles():
    plant = PlantCore(theta_1_start=0.02, theta_2_start=-0.01)
    plant.initialize()
    assert (plant.theta_1, plant.theta_2, plant.omega_1, plant.omega_2, plant.tau_a) == (0.02, -0.01, 0.0, 0.0, 0.0)
    assert plant.tau_s == pytest.approx(K * 0.03, rel=1e-12)


# --------------------------------------------------------------------------
# Friction
# --------------------------------------------------------------------------

def _creep_rate(plant, start=1.0, stop=3.0, h=1e-3):
    """Mean column velocity over [start, stop]: the steady creep, once the start-up transient
    (and the lightly damped wheel's ring, zeta ~ 0.05 at 57 rad/s) has averaged out."""
    theta = {}
    for k in range(int(round(stop / h))):
        plant.step(k * h, h)
        if k + 1 in (int(round(start / h)), int(round(stop / h))):
            theta[k + 1] = plant.theta_2
    first, last = sorted(theta)
    return (theta[last] - theta[first]) / ((last - first) * h)


@pytest.mark.parametrize("inputs", [{"tau_a_ref": 1.0}, {"tau_a_ref": 5.0, "tau_l": 4.0}, {"tau_h": -1.5}])
def test_friction_holds_a_column_below_breakaway(inputs):
    """Net torque T with |T| < F_c = 2 Nm: the column stays put, apart from the creep that the
    regularisation tanh(omega/omega_eps) allows.  At the steady creep both masses turn at the
    same omega and the torques balance: T = (C1 + C2)*omega + F_c*tanh(omega/omega_eps).
    Without damping that is omega = omega_eps*atanh(T/F_c) (~5.5 mrad/s for T = 1 Nm).
    Without friction the column would turn at T/(C1 + C2), ~0.6 rad/s."""
    T = inputs.get("tau_a_ref", 0.0) - inputs.get("tau_l", 0.0) + inputs.get("tau_h", 0.0)
    F_c, eps = 2.0, 0.01
    expected = brentq(lambda w: (C1 + C2) * w + F_c * math.tanh(w / eps) - T, -eps * 10, eps * 10)
    assert abs(expected) < eps * math.atanh(abs(T) / F_c)  # damping only slows the creep
    plant = PlantCore(**inputs)
    plant.initialize()
    assert _creep_rate(plant) == pytest.approx(expected, rel=1e-3)
    assert plant.omega_2 == pytest.approx(expected, rel=1e-3)
    assert plant.omega_1 == pytest.approx(expected, rel=2e-2)
    frictionless = abs(T) / (C1 + C2) * 3.0
    assert abs(plant.theta_2) < 0.02 * frictionless  # it stays put


@pytest.mark.parametrize("T", [0.5, 1.0, 1.9])
def test_friction_creep_closed_form_without_damping(T):
    """C1 = C2 = 0: the creep is exactly omega = omega_eps * atanh(T / F_c)."""
    plant = PlantCore(C1=0.0, C2=0.0, tau_a_ref=T)
    plant.initialize()
    assert _creep_rate(plant) == pytest.approx(0.01 * math.atanh(T / 2.0), rel=1e-3)


def test_friction_breaks_away_above_breakaway():
    """T = 3 Nm > F_c: the column accelerates, to the velocity where viscous damping takes up
    the excess: omega = (T - F_c)/(C1 + C2) = 0.625 rad/s (tanh = 1 to 1e-27 there)."""
    plant = PlantCore(tau_a_ref=3.0)
    plant.initialize()
    speeds = []
    for k in range(400):  # 4 s: the torsion mode (decay rate ~3.9 1/s) has died out
        plant.step(k * 1e-2, 1e-2)
        speeds.append(plant.omega_2)
    assert speeds[9] > 0.5 * (3.0 - 2.0) / (C1 + C2)  # well under way after 0.1 s
    assert plant.omega_2 == pytest.approx((3.0 - 2.0) / (C1 + C2), rel=1e-4)
    assert plant.theta_2 > 0.4


# --------------------------------------------------------------------------
# Controller against a continuous-time simulation of map plus cascade
# --------------------------------------------------------------------------

def _continuous_cascade(sections, kv, tau_s0, amplitude, frequency, stop, dt):
    """scipy.signal.lsim of prod (s/z+1)/(s/p+1) driven by the map of a sine tau_s."""
    num, den = np.array([1.0]), np.array([1.0])
    for p, z in sections:
        num = np.polymul(num, [1.0 / z, 1.0])
        den = np.polymul(den, [1.0 / p, 1.0])
    t = np.arange(int(round(stop / dt)) + 1) * dt
    tau_s = amplitude * np.sin(2 * np.pi * frequency * t)
    u = np.sign(tau_s) * kv * np.maximum(np.abs(tau_s) - tau_s0, 0.0)
    _, y, _ = signal.lsim((num, den), u, t)
    return t, y


def _tustin_error_bound(sections, slope_jump, ts):
    """Bound on the Tustin error caused by a jump S of the input's slope (a kink).

    Write each section as p/z + (1 - p/z) * p/(s + p).  Tustin is the
    trapezoidal rule on x' = -p x + p u; across a kink of u inside one sample
    interval, the chord misses the area by at most S*Ts^2/8, so the state is
    off by p*S*Ts^2/8 and the output by |1 - p/z| times that, then carried
    through the high-frequency gains p/z of the later sections.  A kink passes
    into later sections amplified by the high-frequency gains of the earlier
    ones.  The error of the smooth parts is O(Ts^2) and, for these
    parameters, smaller than this (the start from rest is a kink at a sample
    instant, which costs less than one inside an interval).
    """
    gains = [p / z for p, z in sections]
    bound = 0.0
    for i, (p, z) in enumerate(sections):
        jump = slope_jump * math.prod(gains[:i])
        bound += abs(1.0 - p / z) * p * jump * ts ** 2 / 8.0 * math.prod(gains[i + 1:])
    return bound


@pytest.mark.parametrize("sections", [DEFAULT_SECTIONS, ((300.0, 100.0), (5.0, 25.0))],
                         ids=["ctrl4", "ctrl3"])
@pytest.mark.parametrize("tau_s0", [2.0, 0.0], ids=["deadband", "linear"])
def test_controller_matches_continuous_cascade(sections, tau_s0):
    """A sine tau_s through ControllerCore at Ts = 1e-4 s against lsim of the continuous
    map plus cascade, compared at the sample instants.

    Tolerance: twice the kink bound above (once for the kinks, once for the
    smooth O(Ts^2) error).  For ctrl 4 with the deadband that is ~0.3 Nm on a
    ~75 Nm signal.  It is still far below what one sample of extra delay
    would cost (max |y(t) - y(t - Ts)|, several Nm), which the test asserts,
    so a controller that answered a sample late would fail.
    """
    ts, amplitude, frequency, kv, stop = 1e-4, 6.0, 2.0, 35.0, 0.3
    controller = ControllerCore(Ts=ts, tau_s0=tau_s0, n_sections=len(sections))
    for i, (p, z) in enumerate(sections, 1):
        controller.set(f"p_{i}", p)
        controller.set(f"z_{i}", z)
    controller.initialize()
    n = int(round(stop / ts))
    t = np.arange(n) * ts
    out = np.empty(n)
    for k in range(n):
        controller.tau_s = amplitude * math.sin(2 * math.pi * frequency * t[k])
        controller.step(t[k], ts)
        out[k] = controller.tau_a_ref

    dt = 1e-5  # lsim is exact for piecewise-linear input; the map output is smooth between kinks
    fine, y = _continuous_cascade(sections, kv, tau_s0, amplitude, frequency, stop, dt)
    expected = y[::int(round(ts / dt))][:n]
    omega = 2 * math.pi * frequency
    if tau_s0 > 0.0:  # slope jump where |tau_s| crosses the deadband
        jump = kv * amplitude * omega * math.cos(math.asin(tau_s0 / amplitude))
    else:  # the start from rest
        jump = kv * amplitude * omega
    tolerance = 2.0 * _tustin_error_bound(sections, jump, ts)
    one_sample_late = np.abs(np.diff(expected)).max()
    assert tolerance < one_sample_late / 5
    assert np.abs(expected).max() > 50.0  # the comparison is not trivial
    np.testing.assert_allclose(out, expected, rtol=0, atol=tolerance)


def _map(tau_s, kv=35.0, tau_s0=2.0):
    """The spec's odd-symmetric deadband map, written independently of the core."""
    return math.copysign(kv * max(abs(tau_s) - tau_s0, 0.0), tau_s)


@pytest.mark.parametrize("tau_s, expected", [
    (0.0, 0.0), (1.0, 0.0), (-2.0, 0.0), (2.0, 0.0), (3.0, 35.0), (-3.0, -35.0),
    (2.5, 17.5), (-10.0, -280.0),
])
def test_controller_map_hand_values(tau_s, expected):
    controller = ControllerCore(n_sections=0)
    controller.initialize()
    controller.tau_s = tau_s
    controller.step(0.0, 1e-4)
    assert controller.tau_a_map == pytest.approx(expected, abs=1e-12)
    assert controller.tau_a_ref == pytest.approx(expected, abs=1e-12)
    assert controller.K_v == 35.0


def test_controller_deadband_gives_no_assist_through_the_cascade():
    controller = ControllerCore()
    controller.initialize()
    for k in range(2000):
        controller.tau_s = 1.99 * math.sin(2 * math.pi * 3.0 * k * 1e-4)
        controller.step(k * 1e-4, 1e-4)
        assert controller.tau_a_ref == 0.0 and controller.tau_a_map == 0.0


def test_controller_is_odd_symmetric_through_the_cascade():
    rng = np.random.default_rng(7)
    sequence = rng.uniform(-8.0, 8.0, 500)
    outputs = []
    for sign in (1.0, -1.0):
        controller = ControllerCore(n_sections=4, p_4=300.0, z_4=40.0)
        controller.initialize()
        run = []
        for k, value in enumerate(sequence):
            controller.tau_s = sign * value
            controller.step(k * 1e-4, 1e-4)
            run.append(controller.tau_a_ref)
        outputs.append(np.array(run))
    assert np.abs(outputs[0]).max() > 10.0
    np.testing.assert_array_equal(outputs[1], -outputs[0])


@pytest.mark.parametrize("v, expected", [
    (0.0, 35.0),
    (-1.0, 35.0 - 10.0 / 2.7778),  # reversing: |v_car|
    (2.7778, 25.0),
    ((2.7778 + 8.3333) / 2, 20.0),  # midway between 25 and 15
    (2.7778 + 0.25 * (8.3333 - 2.7778), 22.5),
    (12.5, 15.0 - 7.0 * (12.5 - 8.3333) / (16.6667 - 8.3333)),
    (41.6667, 4.0),
    (100.0, 4.0),  # held beyond the table
])
def test_controller_kv_speed_table(v, expected):
    controller = ControllerCore(n_sections=0, v_car=v)
    controller.initialize()
    controller.tau_s = 4.0
    controller.step(0.0, 1e-4)
    assert controller.K_v == pytest.approx(expected, rel=1e-12)
    assert controller.tau_a_ref == pytest.approx(expected * 2.0, rel=1e-12)


def test_controller_kv_table_uses_only_the_points_in_use():
    controller = ControllerCore(n_sections=0, kv_points=2, v_car=30.0, kv_speed_3=-5.0)
    controller.initialize()  # the unused, non-monotonic point 3 is ignored
    controller.tau_s = 3.0
    controller.step(0.0, 1e-4)
    assert controller.K_v == 25.0


def test_controller_reverse_speed_uses_the_speed_magnitude():
    """K_v falls with the vehicle's speed whichever way it drives (the tire's automatic mode
    also uses |v_car|): reversing at 2.7778 m/s gets the gain of 2.7778 m/s forward."""
    controller = ControllerCore(n_sections=0, v_car=-2.7778)
    controller.initialize()
    controller.tau_s = 3.0
    controller.step(0.0, 1e-4)
    assert controller.K_v == pytest.approx(25.0, rel=1e-12)


def test_controller_output_limit():
    controller = ControllerCore(n_sections=0, tau_a_max=50.0)
    controller.initialize()
    for k, (tau_s, expected) in enumerate([(10.0, 50.0), (3.0, 35.0), (-10.0, -50.0), (-3.0, -35.0)]):
        controller.tau_s = tau_s
        controller.step(k * 1e-4, 1e-4)
        assert controller.tau_a_ref == expected
        assert controller.tau_a_map == pytest.approx(_map(tau_s), abs=1e-12)  # the map is not limited


def test_controller_limit_does_not_wind_up_the_compensator():
    """The limit clips the output only: the compensator's states are those of the unlimited
    linear cascade, so the limited output is the clipped unlimited one at every sample."""
    limited = ControllerCore(tau_a_max=60.0)
    free = ControllerCore(tau_a_max=1e9)
    limited.initialize()
    free.initialize()
    clipped = 0
    for k in range(3000):
        tau_s = 8.0 * math.sin(2 * math.pi * 2.0 * k * 1e-4)
        for c in (limited, free):
            c.tau_s = tau_s
            c.step(k * 1e-4, 1e-4)
        assert limited.tau_a_ref == min(max(free.tau_a_ref, -60.0), 60.0)
        clipped += abs(free.tau_a_ref) > 60.0
    assert clipped > 100


def _sample_steps(ts, h, n_steps):
    """Indices of the communication steps [j h, (j+1) h) that contain a sample k Ts (exact)."""
    ts, h = Fraction(ts), Fraction(h)
    found = set()
    k = 0
    while k * ts < n_steps * h:
        found.add(int(k * ts // h))
        k += 1
    return found


@pytest.mark.parametrize("ts", [1e-3, 3e-4, 2.5e-4])
def test_controller_samples_and_holds_when_ts_exceeds_h(ts):
    """Ts > h = 1e-4: the output changes only in the steps that contain a sample instant
    k*Ts, and then it is the map of the input set for that step's start (the ECU samples
    the input it sees, direct feedthrough).  Between samples it holds."""
    h, n = 1e-4, 60
    steps = _sample_steps(Fraction(ts).limit_denominator(10**6), Fraction(h).limit_denominator(10**6), n)
    controller = ControllerCore(n_sections=0, Ts=ts)
    controller.initialize()
    held = 0.0
    for j in range(n):
        tau_s = 2.0 + 0.1 * (j + 1)  # a new input every step
        controller.tau_s = tau_s
        controller.step(j * h, h)
        if j in steps:
            held = _map(tau_s)
        assert controller.tau_a_ref == pytest.approx(held, abs=1e-12), f"step {j}"
    assert len(steps) >= 6


def test_controller_with_sections_changes_only_at_sample_instants():
    h, ts = 1e-4, 5e-4
    controller = ControllerCore(Ts=ts)
    controller.initialize()
    previous = controller.tau_a_ref
    changed = []
    for j in range(100):
        controller.tau_s = 5.0 + math.sin(j)
        controller.step(j * h, h)
        if controller.tau_a_ref != previous:
            changed.append(j)
        previous = controller.tau_a_ref
    assert changed == list(range(0, 100, 5))


def _tustin_section_step(p, z, ts, n):
    """Tustin discretisation of (s/z + 1)/(s/p + 1), step response after n samples, from rest.

    H(w) = (b0 + b1 w^-1)/(1 + a1 w^-1), pole lambda = -a1 = (2 - p Ts)/(2 + p Ts), DC gain 1,
    y_0 = b0 = (1 + 2/(Ts z))/(1 + 2/(Ts p)); so y_k = 1 + (b0 - 1) lambda^k.
    """
    b0 = (1.0 + 2.0 / (ts * z)) / (1.0 + 2.0 / (ts * p))
    lam = (2.0 - p * ts) / (2.0 + p * ts)
    return 1.0 + (b0 - 1.0) * lam ** (n - 1)


@pytest.mark.parametrize("ts", [1e-4, 4e-4])
def test_controller_takes_every_sample_when_h_exceeds_ts(ts):
    """h = 1e-3 > Ts: each step takes every sample k*Ts in [t, t + h), all with the input held
    at its value for t.  One lead section and a constant input from t = 0: after the step
    that ends at t + h the output is the Tustin step response after the number of samples
    k*Ts < t + h."""
    h, p, z, u_map = 1e-3, 300.0, 100.0, 35.0
    controller = ControllerCore(Ts=ts, n_sections=1, p_1=p, z_1=z)
    controller.initialize()
    controller.tau_s = 3.0  # map output 35
    for j in range(8):
        controller.step(j * h, h)
        samples = math.ceil(round((j + 1) * h / ts, 9))  # k = 0 .. ceil((t+h)/Ts) - 1
        expected = u_map * _tustin_section_step(p, z, ts, samples)
        assert controller.tau_a_ref == pytest.approx(expected, rel=1e-12), f"step {j}"
    # Near the continuous response u*(1 + (p/z - 1) exp(-p t)) at the last sample (Tustin's
    # pole is off by ~(p Ts)^3/12 per sample, a few per cent after 20 samples at p Ts = 0.12):
    t_last = (samples - 1) * ts
    assert controller.tau_a_ref == pytest.approx(u_map * (1 + (p / z - 1) * math.exp(-p * t_last)), rel=3e-2)


# --------------------------------------------------------------------------
# Tire
# --------------------------------------------------------------------------

def test_tire_parking_hysteresis_hand_worked():
    """theta_max = 0.5 rad, K_tire_park = 100 Nm/rad; (theta_2, theta_t, tau_l) worked by hand
    with the corrected eq. 31."""
    tire = TireCore(mode=1)
    tire.initialize()
    assert (tire.tau_l, tire.theta_t) == (0.0, 0.0)
    sequence = [
        # theta_2, theta_t, tau_l
        (0.3, 0.0, 30.0),    # inside the band: spring
        (0.6, 0.1, 50.0),    # 0.6 - 0 > 0.5: theta_t follows, saturated
        (0.8, 0.3, 50.0),
        (0.5, 0.3, 20.0),    # back into the band: unloads along the spring
        (0.0, 0.3, -30.0),
        (-0.3, 0.2, -50.0),  # -0.3 - 0.3 < -0.5: theta_t = -0.3 + 0.5
        (-0.5, 0.0, -50.0),
        (0.2, 0.0, 20.0),
        (0.45, 0.0, 45.0),
        (0.6, 0.1, 50.0),
        (0.6, 0.1, 50.0),    # standing still keeps the load
    ]
    for k, (theta_2, theta_t, tau_l) in enumerate(sequence):
        tire.theta_2 = theta_2
        tire.step(k * 1e-3, 1e-3)
        assert tire.theta_t == pytest.approx(theta_t, abs=1e-12), f"step {k}"
        assert tire.tau_l == pytest.approx(tau_l, abs=1e-9), f"step {k}"


def test_tire_initial_load_is_zero_at_any_start_angle():
    tire = TireCore(mode=1, theta_2=0.9)
    tire.initialize()
    assert tire.tau_l == 0.0 and tire.theta_t == 0.9


def test_tire_other_parameters():
    tire = TireCore(mode=1, K_tire_park=40.0, theta_max=0.2)
    tire.initialize()
    for k, (theta_2, tau_l) in enumerate([(0.1, 4.0), (0.5, 8.0), (0.4, 4.0), (0.0, -8.0)]):
        tire.theta_2 = theta_2
        tire.step(k * 1e-3, 1e-3)
        assert tire.tau_l == pytest.approx(tau_l, abs=1e-9)


def test_tire_driving_mode_is_a_spring():
    tire = TireCore(mode=2)
    tire.initialize()
    for k, theta_2 in enumerate([0.3, 2.0, -1.0, 0.0]):
        tire.theta_2 = theta_2
        tire.step(k * 1e-3, 1e-3)
        assert tire.tau_l == pytest.approx(15.0 * theta_2, abs=1e-12)


def test_tire_automatic_mode_by_speed():
    """mode 0: parking law while |v_car| < v_park_max = 0.5 m/s, else driving.  The hysteresis
    state follows the column while driving, so back in parking the load restarts at zero."""
    tire = TireCore(mode=0)
    tire.initialize()
    steps = [
        # v_car, theta_2, tau_l
        (0.0, 0.3, 30.0),
        (0.0, 0.7, 50.0),
        (0.49, 0.8, 50.0),
        (0.5, 0.8, 12.0),    # driving: 15 * 0.8
        (10.0, 1.0, 15.0),
        (-3.0, -0.2, -3.0),  # reversing fast: driving too
        (-0.2, -0.2, 0.0),   # parking again, theta_t = -0.2 from driving
        (0.0, 0.1, 30.0),
    ]
    for k, (v, theta_2, tau_l) in enumerate(steps):
        tire.v_car = v
        tire.theta_2 = theta_2
        tire.step(k * 1e-3, 1e-3)
        assert tire.tau_l == pytest.approx(tau_l, abs=1e-9), f"step {k}"


# --------------------------------------------------------------------------
# Driver
# --------------------------------------------------------------------------

@pytest.mark.parametrize("t, theta_1, omega_1, expected", [
    # amplitude 2 rad, 0.5 Hz: theta_ref = 2 sin(pi t), theta_ref' = 2 pi cos(pi t)
    (0.0, 0.5, 0.1, 20.0 * (0.0 - 0.5) + 1.0 * (2 * math.pi - 0.1)),
    (0.5, 0.5, 0.1, 20.0 * (2.0 - 0.5) + 1.0 * (0.0 - 0.1)),
    (1.0, -0.2, 0.0, 20.0 * 0.2 + 1.0 * (-2 * math.pi)),
    (1.5, 0.0, -3.0, 20.0 * -2.0 + 3.0),
])
def test_driver_pd_on_sine(t, theta_1, omega_1, expected):
    driver = DriverCore(amplitude=2.0, frequency=0.5)
    driver.initialize()
    driver.theta_1, driver.omega_1 = theta_1, omega_1
    driver.step(t, 1e-3)
    assert driver.tau_h == pytest.approx(expected, abs=1e-12)


def test_driver_gains_and_offset():
    driver = DriverCore(Kp=5.0, Kd=0.5, amplitude=1.0, frequency=0.25, offset=0.1, theta_1=0.3, omega_1=1.0)
    driver.initialize()
    driver.step(1.0, 1e-3)  # the law at t = 1: sin(pi/2) = 1, cos = 0
    assert driver.theta_ref == pytest.approx(0.1 + math.sin(0.5 * math.pi * 1.001), abs=1e-12)  # at t + h
    assert driver.tau_h == pytest.approx(5.0 * (1.1 - 0.3) + 0.5 * (0.0 - 1.0), abs=1e-12)


def test_driver_default_command_is_the_parking_sine():
    driver = DriverCore()
    driver.initialize()
    driver.step(0.5, 1e-4)
    assert driver.theta_ref == pytest.approx(math.radians(120.0) * math.sin(math.pi * 0.5001), rel=1e-12)
    assert driver.tau_h == pytest.approx(20.0 * math.radians(120.0), rel=1e-12)


def test_driver_initial_output_is_the_law_at_start_time():
    driver = DriverCore(amplitude=1.0, frequency=1.0, theta_1=0.25)
    driver.initialize(start_time=0.25)  # sin(pi/2) = 1, rate 0
    assert driver.tau_h == pytest.approx(20.0 * 0.75, abs=1e-12)


@pytest.mark.parametrize("t, ref, rate", [
    (-1.0, 0.0, 0.0), (0.5, 0.25, 0.5), (2.0, 0.5, 0.0), (3.5, 0.25, -0.5), (3.9, 0.05, -0.5), (9.0, 0.0, 0.0),
])
def test_driver_angle_table(t, ref, rate):
    driver = DriverCore(angle_table="0,0; 1,0.5; 3,0.5; 4,0", theta_1=0.1, omega_1=0.2)
    driver.initialize()
    driver.step(t, 1e-3)
    assert driver.theta_ref == pytest.approx(ref + rate * 1e-3, abs=1e-12)  # the command at t + h
    assert driver.tau_h == pytest.approx(20.0 * (ref - 0.1) + 1.0 * (rate - 0.2), abs=1e-12)


# --------------------------------------------------------------------------
# Parameter validation
# --------------------------------------------------------------------------

@pytest.mark.parametrize("core_class, params, named", [
    (PlantCore, {"J1": 0.0}, "J1"),
    (PlantCore, {"J1": -0.044}, "J1"),
    (PlantCore, {"J2": float("nan")}, "J2"),
    (PlantCore, {"K": 0.0}, "K"),
    (PlantCore, {"C1": -0.1}, "C1"),
    (PlantCore, {"F_c": -1.0}, "F_c"),
    (PlantCore, {"omega_m": 0.0}, "omega_m"),
    (PlantCore, {"omega_eps": 0.0}, "omega_eps"),
    (PlantCore, {"h_max": 0.0}, "h_max"),
    (PlantCore, {"theta_1_start": float("inf")}, "theta_1_start"),
    (ControllerCore, {"n_sections": 5}, "n_sections"),
    (ControllerCore, {"n_sections": -1}, "n_sections"),
    (ControllerCore, {"kv_speed_3": 1.0}, "kv_speed_3"),
    (ControllerCore, {"kv_speed_2": 0.0}, "kv_speed_2"),
    (ControllerCore, {"kv_points": 0}, "kv_points"),
    (ControllerCore, {"kv_points": 7}, "kv_points"),
    (ControllerCore, {"kv_gain_2": -1.0}, "kv_gain_2"),
    (ControllerCore, {"Ts": 0.0}, "Ts"),
    (ControllerCore, {"tau_a_max": 0.0}, "tau_a_max"),
    (ControllerCore, {"tau_s0": -0.5}, "tau_s0"),
    (ControllerCore, {"p_1": 0.0}, "p_1"),
    (ControllerCore, {"z_2": -3.0}, "z_2"),
    (TireCore, {"mode": 3}, "mode"),
    (TireCore, {"theta_max": 0.0}, "theta_max"),
    (TireCore, {"K_tire_park": -1.0}, "K_tire_park"),
    (DriverCore, {"Kp": -1.0}, "Kp"),
    (DriverCore, {"frequency": -0.5}, "frequency"),
    (DriverCore, {"angle_table": "0,0; 0,1"}, "angle_table"),
    (DriverCore, {"angle_table": "0,0; 1"}, "angle_table"),
    (DriverCore, {"angle_table": "0,0; 1,x"}, "angle_table"),
])
def test_bad_parameter_is_named(core_class, params, named):
    core = core_class(**params)
    with pytest.raises(ParameterError, match=rf"\b{named}\b"):
        core.initialize()
    assert not core.initialized


def test_every_bad_parameter_is_named_at_once():
    core = PlantCore(J1=0.0, K=-1.0)
    with pytest.raises(ParameterError) as info:
        core.initialize()
    assert re.search(r"\bJ1 = ", str(info.value)) and re.search(r"\bK = ", str(info.value))


def test_parameter_error_is_a_value_error():
    assert issubclass(ParameterError, ValueError)


def test_declared_ranges_accept_the_defaults():
    for core_class in (PlantCore, ControllerCore, TireCore, DriverCore):
        core = core_class()
        core.initialize()
        assert core.problems() == []
