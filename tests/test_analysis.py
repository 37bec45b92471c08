"""The linear analysis: Table IV, independent cross-checks, the time-domain cores, the CLI.

Tolerances for Table IV.  The paper prints its poles and zeros rounded (150,
55.3, 6, 713.0, ...), so its margins are those of *some* cascade within half a
unit of the last printed digit of each value.  The tests evaluate every corner
of that box (2^n cascades; the margins are monotonic over such small ranges)
and require the paper's value, widened by its own printed rounding, to lie in
the range found.  For ||T_zw|| the published values are all *below* the exact
peak gain at the nominal cascade (by 0.08 % to 0.7 %), as a lower bound computed
to 1 % relative accuracy is (MATLAB's default for ``norm(sys, inf)``); the test
therefore allows the paper's norm to fall up to 1 % below the range found, never
above it.  Controller 2's 4.083 needs that allowance (0.11 % below the box);
the other three do not.
"""

import itertools
import json
import math

import numpy as np
import pytest
from helpers import usage_error

from cosim.base.paper import PM_WITHOUT_COMPENSATOR_DEG, TABLE_III, TABLE_IV, TABLE_IV_MARGINS
from cosim.cli.main import main
from cosim.control import analysis
from cosim.models import CONTROLLER, PLANT, ControllerCore, PlantCore

#: Table IV poles and zeros as printed (p, z per section); the p = z = 1 padding is left out.
PRINTED = {
    1: (("150", "100"),),
    2: (("300", "100"),),
    3: (("300", "100"), ("5", "25")),
    4: (("1000", "55.3"), ("6", "32.7"), ("713.0", "80.2")),
}
#: Table IV margins as printed.
PRINTED_MARGINS = {
    1: ("-9.74", "-7.09", "44.308"),
    2: ("2.05", "0.89", "4.083"),
    3: ("15.0", "13.1", "3.478"),
    4: ("56.4", "11.2", "0.998"),
}
#: Relative accuracy allowed to the paper's ||T_zw|| (a lower bound at 1 %); see the module docstring.
PAPER_NORM_RTOL = 0.01


def half_unit(text):
    """Half a unit of the last printed digit: "55.3" -> 0.05, "150" -> 0.5."""
    decimals = len(text.split(".")[1]) if "." in text else 0
    return 0.5 * 10.0 ** -decimals


def corner_range(number):
    """Min and max of (PM, GM, ||T_zw||) over the rounding box of controller ``number``."""
    texts = [t for section in PRINTED[number] for t in section]
    nominal = [float(t) for t in texts]
    deltas = [half_unit(t) for t in texts]
    found = []
    for signs in itertools.product((-1.0, 1.0), repeat=len(texts)):
        values = [v + s * d for v, s, d in zip(nominal, signs, deltas)]
        result = analysis.analyze(list(zip(values[::2], values[1::2])))
        found.append((result.pm_deg, result.gm_db, result.hinf_tzw))
    found = np.array(found)
    return found.min(axis=0), found.max(axis=0)


def test_printed_values_are_the_paper_module_values():
    for number, sections in PRINTED.items():
        assert tuple((float(p), float(z)) for p, z in sections) == TABLE_IV[number]
        pm, gm, norm = (float(t) for t in PRINTED_MARGINS[number])
        assert TABLE_IV_MARGINS[number] == {"pm_deg": pm, "gm_db": gm, "hinf_tzw": norm}


@pytest.mark.parametrize("number", sorted(TABLE_IV))
def test_table_iv_within_rounding(number):
    low, high = corner_range(number)
    pm_text, gm_text, norm_text = PRINTED_MARGINS[number]
    for k, text in ((0, pm_text), (1, gm_text)):
        value, slack = float(text), half_unit(text)
        assert low[k] - slack <= value <= high[k] + slack, (number, text, low[k], high[k])
    norm, slack = float(norm_text), half_unit(norm_text)
    assert low[2] * (1.0 - PAPER_NORM_RTOL) - slack <= norm <= high[2] + slack, (number, norm, low[2], high[2])


def test_table_iv_conditions_and_stability():
    expected = {1: (False, False), 2: (True, False), 3: (True, False), 4: (True, True)}
    for number, sections in TABLE_IV.items():
        result = analysis.analyze(sections)
        assert (result.condition_1, result.condition_2) == expected[number]
        # Nyquist: L is stable, so with one crossing of each kind Condition 1 <=> closed loop stable
        assert result.closed_loop_stable == result.condition_1
        assert result.tzw_stable == (number != 1)


def test_phase_margin_without_compensator():
    result = analysis.analyze(())
    assert abs(result.pm_deg - PM_WITHOUT_COMPENSATOR_DEG) <= 0.05
    assert result.sections == ()


def test_defaults_come_from_the_declarations():
    params = analysis.plant_parameters()
    for name in analysis.LINEAR_PLANT_PARAMETERS:
        assert params[name] == PLANT[name].start
    assert analysis.default_kv() == CONTROLLER["kv_gain_1"].start == TABLE_III["K_v"]
    assert analysis.default_sections() == TABLE_IV[4]
    assert math.isclose(params["omega_m"], 2 * math.pi * TABLE_III["omega_m_hz"])


def test_plant_override_changes_the_analysis_like_a_hand_built_model():
    import control

    j1 = 0.06
    changed = analysis.analyze(TABLE_IV[4], plant={"J1": j1})
    assert abs(changed.pm_deg - analysis.analyze(TABLE_IV[4]).pm_deg) > 0.01
    # the same loop built by hand from the paper's Appendix formulas, with the uncancelled s
    p = dict(PLANT.defaults(), J1=j1)
    s = control.tf("s")
    dom = (p["J1"] * p["J2"] * s ** 4 + (p["J1"] * p["C2"] + p["J2"] * p["C1"]) * s ** 3
           + (p["C1"] * p["C2"] + p["J1"] * p["K"] + p["J2"] * p["K"]) * s ** 2
           + (p["C1"] * p["K"] + p["C2"] * p["K"]) * s)
    peq = p["K"] * (p["J1"] * s ** 2 + p["C1"] * s) / dom
    h = 35.0
    for pole, zero in TABLE_IV[4]:
        h = h * (s / zero + 1) / (s / pole + 1)
    loop = control.minreal(peq * h * p["omega_m"] / (s + p["omega_m"]), verbose=False)
    gm, pm, _, _ = control.margin(loop)
    assert math.isclose(changed.pm_deg, pm, abs_tol=1e-6)
    assert math.isclose(changed.gm_db, 20 * math.log10(gm), abs_tol=1e-6)


def test_bad_inputs_raise_value_error():
    for bad in ([(0.0, 1.0)], [(1.0, -2.0)], [(float("nan"), 1.0)], [(1.0,)]):
        with pytest.raises(ValueError):
            analysis.analyze(bad)
    with pytest.raises(ValueError):
        analysis.analyze(kv=0.0)
    with pytest.raises(ValueError, match="does not enter"):
        analysis.analyze(plant={"F_c": 1.0})
    with pytest.raises(ValueError, match="no parameter"):
        analysis.analyze(plant={"J3": 1.0})
    with pytest.raises(ValueError, match="out of range"):
        analysis.analyze(plant={"J1": -1.0})
    with pytest.raises(ValueError, match="C1 \\+ plant.C2 must be > 0"):
        analysis.analyze(plant={"C1": 0.0, "C2": 0.0})
    assert analysis.analyze(plant={"C1": 0.0}).condition_1  # one damper is enough


# ----------------------------------------------------------------------------- the transfer functions

RANDOM_CASCADES = [
    tuple((float(p), float(z)) for p, z in zip(row[::2], row[1::2]))
    for row in np.exp(np.random.default_rng(7).uniform(math.log(3.0), math.log(3000.0), size=(12, 6)))
]


@pytest.mark.parametrize("sections", [TABLE_IV[n] for n in TABLE_IV] + RANDOM_CASCADES[:4])
def test_python_control_objects_match_the_fast_loop(sections):
    tfs = analysis.transfer_functions(sections)
    loop = analysis.Loop(sections)
    w = np.array([0.3, 7.0, 67.0, 150.0, 900.0, 5e3])
    for name in ("P_eq", "G1", "G2", "G_m", "H", "L", "T_zw"):
        expected = getattr(tfs, name)(1j * w)
        np.testing.assert_allclose(getattr(loop, name)(w), expected, rtol=1e-9)
    np.testing.assert_allclose(tfs.T_zw(1j * w), (tfs.L(1j * w) / 2) / (1 + tfs.L(1j * w) / 2), rtol=1e-9)
    a, b, c, d = loop.state_space()
    ss = np.array([c @ np.linalg.solve(1j * x * np.eye(len(a)) - a, b) + d for x in w])
    np.testing.assert_allclose(ss, loop.L(w), rtol=1e-9)


# ----------------------------------------------------------------------------- margins, independently

def _poly_crossings(sections):
    """Every gain and phase crossing from polynomial roots, with no frequency grid.

    ``L = N/D``: gain crossings solve ``|N(jw)|^2 - |D(jw)|^2 = 0`` and phase
    crossings ``Im(N(jw) conj(D(jw))) = 0`` with ``Re < 0``; both are real
    polynomials in w.  Frequencies are scaled by 100 rad/s for conditioning.
    """
    tfs = analysis.transfer_functions(sections)
    scale = 100.0
    num = np.poly1d(np.atleast_1d(np.squeeze(tfs.L.num[0][0])))
    den = np.poly1d(np.atleast_1d(np.squeeze(tfs.L.den[0][0])))

    def at_jw(poly):
        # poly(j*scale*x) = re(x) + j*im(x), as real polynomials in x
        re, im = np.poly1d([0.0]), np.poly1d([0.0])
        for power, coef in enumerate(poly.coeffs[::-1]):
            term = coef * scale ** power * np.poly1d([1.0] + [0.0] * power)
            unit = 1j ** power
            re = re + term * unit.real
            im = im + term * unit.imag
        return re, im

    nr, ni = at_jw(num)
    dr, di = at_jw(den)

    def real_positive_roots(poly):
        roots = np.roots(poly.coeffs / np.max(np.abs(poly.coeffs)))
        keep = roots[(np.abs(roots.imag) <= 1e-7 * np.abs(roots)) & (roots.real > 0)].real
        return np.sort(keep) * scale

    gain_w = real_positive_roots(nr * nr + ni * ni - dr * dr - di * di)
    phase_w = [w for w in real_positive_roots(ni * dr - nr * di) if tfs.L(1j * w).real < 0]
    return tfs, gain_w, np.array(phase_w)


@pytest.mark.parametrize("sections", [TABLE_IV[n] for n in TABLE_IV] + RANDOM_CASCADES)
def test_all_crossings_found_against_polynomial_roots(sections):
    tfs, gain_w, phase_w = _poly_crossings(sections)
    m = analysis.margins(sections)
    np.testing.assert_allclose([c.w for c in m.gain_crossings], gain_w, rtol=1e-6)
    np.testing.assert_allclose([c.w for c in m.phase_crossings], phase_w, rtol=1e-6)
    for crossing in m.phase_crossings:
        assert math.isclose(crossing.margin, -20 * math.log10(abs(tfs.L(1j * crossing.w))), abs_tol=1e-6)
    for crossing in m.gain_crossings:
        angle = math.degrees(np.angle(tfs.L(1j * crossing.w)))
        assert math.isclose(math.cos(math.radians(crossing.margin)), -math.cos(math.radians(angle)), abs_tol=1e-9)


@pytest.mark.parametrize("sections", [TABLE_IV[n] for n in TABLE_IV] + RANDOM_CASCADES[:6])
def test_margins_agree_with_python_control(sections):
    import control

    result = analysis.analyze(sections)
    gm, pm, wpc, wgc = control.margin(analysis.transfer_functions(sections).L)
    assert math.isclose(result.pm_deg, pm, abs_tol=1e-6)
    assert math.isclose(result.gm_db, 20 * math.log10(gm), abs_tol=1e-6)


def _unstable(sections, k):
    """Closed-loop poles of 1 + k L = 0 from the polynomial den + k num (no state space, no margins)."""
    tf = analysis.transfer_functions(sections).L
    num = np.atleast_1d(np.squeeze(tf.num[0][0]))
    den = np.atleast_1d(np.squeeze(tf.den[0][0]))
    return bool(np.max(np.roots(np.polyadd(den, k * num)).real) >= 0.0)


@pytest.mark.parametrize("number", sorted(TABLE_IV))
def test_gain_margin_is_where_closed_loop_poles_cross_the_axis(number):
    sections = TABLE_IV[number]
    result = analysis.analyze(sections)
    assert _unstable(sections, 1.0) == (not result.closed_loop_stable)
    assert _unstable(sections, 1.0) == (result.gm_db < 0)
    # every k at which stability changes, by scanning then bisecting in log k
    ks = np.logspace(-2, 2, 161)
    flags = [_unstable(sections, k) for k in ks]
    changes = []
    for i in range(len(ks) - 1):
        if flags[i] != flags[i + 1]:
            lo, hi = math.log(ks[i]), math.log(ks[i + 1])
            for _ in range(50):
                mid = 0.5 * (lo + hi)
                if _unstable(sections, math.exp(mid)) == flags[i]:
                    lo = mid
                else:
                    hi = mid
            changes.append(math.exp(0.5 * (lo + hi)))
    expected = sorted(10 ** (c.margin / 20) for c in result.margins.phase_crossings)
    expected = [k for k in expected if 1e-2 < k < 1e2]
    np.testing.assert_allclose(changes, expected, rtol=1e-7)
    assert math.isclose(changes[0] if len(changes) == 1 else min(changes, key=lambda k: abs(math.log(k))),
                        10 ** (result.gm_db / 20), rel_tol=1e-7)


@pytest.mark.parametrize("number", [2, 3, 4])
def test_phase_margin_is_the_delay_margin(number):
    """A delay PM/w_gc (Pade order 10) brings the closed loop to the stability limit."""
    import control

    sections = TABLE_IV[number]
    result = analysis.analyze(sections)
    tau = math.radians(result.pm_deg) / result.w_gc
    loop = analysis.transfer_functions(sections).L
    for factor, unstable in ((0.97, False), (1.03, True)):
        num, den = control.pade(factor * tau, 10)
        closed = control.feedback(loop * control.tf(num, den), 1)
        assert bool(np.max(closed.poles().real) >= 0.0) == unstable, (number, factor)


# ----------------------------------------------------------------------------- the norm

def test_linf_norm_of_a_sharp_resonance():
    for zeta in (0.3, 1e-2, 1e-4):
        wn = 150.0
        a = np.array([[0.0, 1.0], [-wn ** 2, -2 * zeta * wn]])
        b = np.array([0.0, 1.0])
        c = np.array([wn ** 2, 0.0])
        norm, w_peak = analysis.linf_norm(a, b, c)
        exact = 1.0 / (2 * zeta * math.sqrt(1 - zeta ** 2))
        assert math.isclose(norm, exact, rel_tol=3e-10)
        # the peak is flat (quadratic): its frequency is accurate to about sqrt(rtol) only
        assert math.isclose(w_peak, wn * math.sqrt(1 - 2 * zeta ** 2), rel_tol=1e-4)


@pytest.mark.parametrize("number", sorted(TABLE_IV))
def test_hinf_against_a_dense_python_control_sweep(number):
    import control

    result = analysis.analyze(TABLE_IV[number])
    tzw = analysis.transfer_functions(TABLE_IV[number]).T_zw
    coarse = np.logspace(-1, 5, 20001)
    fine = result.w_peak_tzw * (1 + np.linspace(-1e-3, 1e-3, 20001))
    sweep = max(np.max(np.abs(tzw(1j * coarse))), np.max(np.abs(tzw(1j * fine))))
    # a sweep is a lower bound; ours is the peak to 2e-10, and the sweep gets within 1e-8 of it near the peak
    assert sweep <= result.hinf_tzw * (1 + 1e-9)
    assert sweep >= result.hinf_tzw * (1 - 1e-8)
    # python-control's own L-infinity norm (Hamiltonian bisection on the tf realisation) agrees to 0.1 %
    assert math.isclose(control.norm(tzw, "inf", tol=1e-10, method="scipy"), result.hinf_tzw, rel_tol=1e-3)


@pytest.mark.parametrize("number", sorted(TABLE_IV))
def test_hinf_with_delay(number):
    sections = TABLE_IV[number]
    exact, _ = analysis.hinf_tzw(sections)
    assert math.isclose(analysis.hinf_tzw_with_delay(0.0, sections)[0], exact, rel_tol=1e-9)
    delay = 5e-5
    value, w_peak = analysis.hinf_tzw_with_delay(delay, sections)
    loop = analysis.Loop(sections)
    w = np.concatenate([np.logspace(-1, 5, 100001), w_peak * (1 + np.linspace(-1e-3, 1e-3, 2001))])
    half = 0.5 * loop.L(w) * np.exp(-1j * w * delay)
    sweep = np.max(np.abs(half / (1 + half)))
    assert sweep * (1 - 1e-9) <= value <= sweep * (1 + 1e-7)


def test_coarse_sweep_would_miss_controller_1_peak():
    """The reason for the Hamiltonian: 100 points per decade under-estimate ctrl 1 by more than 1 %."""
    result = analysis.analyze(TABLE_IV[1])
    w = np.logspace(0, 4, 401)
    coarse = np.max(np.abs(analysis.Loop(TABLE_IV[1]).T_zw(w)))
    assert coarse < 0.99 * result.hinf_tzw


# ----------------------------------------------------------------------------- the time-domain cores

def _fit(t, y, w):
    """Complex amplitude of the sine at w in y(t) (least squares over whole periods)."""
    m = np.column_stack([np.cos(w * t), np.sin(w * t), np.ones_like(t)])
    coef, *_ = np.linalg.lstsq(m, y, rcond=None)
    return coef[0] - 1j * coef[1]  # y = Re(A e^{jwt})


def _simulate_plant(w, drive="tau_a_ref", h=1e-4, settle=2.5, periods=3):
    # slowest decay: the resonance, zeta*w_n = 3.8 1/s, so 2.5 s leaves ~1e-4 of the transient
    core = PlantCore(F_c=0.0)
    core.initialize(0.0)
    n_settle = int(round(settle / h))
    n = n_settle + int(round(periods * 2 * math.pi / w / h))
    ts, ys = [], []
    for k in range(n):
        t = k * h
        # the input is held over [t, t + h]; sampling it at mid-step is the hold's h/2 delay made explicit
        setattr(core, drive, math.cos(w * (t + 0.5 * h)))
        core.step(t, h)
        if k >= n_settle:
            ts.append(t + h)
            ys.append(core.tau_s)
    return _fit(np.array(ts), np.array(ys), w)


@pytest.mark.parametrize("w", [4.0, 67.3, 250.0, 900.0])
def test_plant_core_sine_response_is_g1_gm(w):
    loop = analysis.Loop(())
    expected = -(loop.P_eq([w]) * loop.G_m([w]))[0]  # tau_a -> tau_s is -G1
    measured = _simulate_plant(w)
    assert abs(measured - expected) <= 2e-3 * abs(expected), (w, measured, expected)


def test_a_change_of_j1_reaches_the_plant_fmu_and_the_analysis_alike(fmu_paths):
    """--param plant.J1: the FMU's measured tau_a_ref -> tau_s response is the analysis' -P_eq G_m."""
    from cosim.hosting.fmu import FmuComponent

    w, h, changed = 67.3, 1e-4, {"J1": 0.08, "F_c": 0.0}
    plant = FmuComponent("plant", fmu_paths["plant"])
    for name, value in changed.items():
        plant.set(name, value)
    for name in ("tau_h", "tau_l", "tau_a_ref"):
        plant.set(name, 0.0)
    plant.initialize(0.0, None)
    values = [0.0, 0.0]
    advance = plant.stage(["tau_a_ref"], [0], values, ["tau_s"], 1)
    n_settle = int(round(2.5 / h))
    ts, ys = [], []
    for k in range(n_settle + int(round(3 * 2 * math.pi / w / h))):
        values[0] = math.cos(w * (k + 0.5) * h)
        assert advance(k * h, h) == 0
        if k >= n_settle:
            ts.append((k + 1) * h)
            ys.append(values[1])
    plant.terminate()
    measured = _fit(np.array(ts), np.array(ys), w)
    loop, default = analysis.Loop((), plant={"J1": changed["J1"]}), analysis.Loop(())
    expected = -(loop.P_eq([w]) * loop.G_m([w]))[0]
    assert abs(measured - expected) <= 2e-3 * abs(expected)
    # ... and J1 matters there: the default plant answers quite differently.
    assert abs(measured - (-(default.P_eq([w]) * default.G_m([w]))[0])) > 0.3 * abs(expected)


@pytest.mark.parametrize("w", [10.0, 67.3])
def test_plant_core_driver_torque_response_is_g2(w):
    expected = analysis.Loop(()).G2([w])[0]
    measured = _simulate_plant(w, drive="tau_h")
    assert abs(measured - expected) <= 2e-3 * abs(expected), (w, measured, expected)


@pytest.mark.parametrize("w", [20.0, 80.0, 600.0, 3000.0])
def test_controller_core_is_h_tustin(w):
    sections = TABLE_IV[4]
    ts = CONTROLLER["Ts"].start
    params = {"tau_s0": 0.0, "n_sections": len(sections)}
    for i, (p, z) in enumerate(sections, 1):
        params[f"p_{i}"], params[f"z_{i}"] = p, z
    core = ControllerCore(**params)
    core.initialize(0.0)
    n_settle = int(round(3.0 / ts))  # slowest pole 6 rad/s: e^-18 of the transient left
    n = n_settle + int(round(4 * 2 * math.pi / w / ts))
    times, ys = [], []
    for k in range(n):
        core.tau_s = 1e-3 * math.cos(w * k * ts)  # small, no saturation
        core.step(k * ts, ts)
        if k >= n_settle:
            times.append(k * ts)
            ys.append(core.tau_a_ref)
    measured = _fit(np.array(times), np.array(ys), w) / 1e-3
    warped = 2 / ts * math.tan(w * ts / 2)  # Tustin maps s = j*warped onto z = e^{jw Ts}
    expected = analysis.Loop(sections).H([warped])[0]
    assert abs(measured - expected) <= 1e-6 * abs(expected)
    if w <= 600.0:  # below that the frequency warping of Tustin is < 0.1 %
        assert abs(measured - analysis.Loop(sections).H([w])[0]) <= 1e-3 * abs(expected)


def _closed_loop(sections, w, amplitude=1.0, t_end=1.5):
    """Plant and controller cores in the loop (no deadband, no friction), driven by tau_h."""
    h = CONTROLLER["Ts"].start
    params = {"tau_s0": 0.0, "n_sections": len(sections)}
    for i, (p, z) in enumerate(sections, 1):
        params[f"p_{i}"], params[f"z_{i}"] = p, z
    ctrl = ControllerCore(**params)
    plant = PlantCore(F_c=0.0)
    ctrl.initialize(0.0)
    plant.initialize(0.0)
    n = int(round(t_end / h))
    ts, ys = np.empty(n), np.empty(n)
    for k in range(n):
        t = k * h
        ctrl.tau_s = plant.tau_s
        ctrl.step(t, h)
        plant.tau_a_ref = ctrl.tau_a_ref
        plant.tau_h = amplitude * math.cos(w * (t + 0.5 * h))
        plant.step(t, h)
        ts[k], ys[k] = t + h, plant.tau_s
        if not abs(plant.tau_s) < 1e3:
            return ts[:k + 1], ys[:k + 1]
    return ts, ys


@pytest.mark.parametrize("w", [8.0, 70.0])
def test_closed_loop_cores_follow_g2_over_one_plus_l(w):
    sections = TABLE_IV[4]
    ts, ys = _closed_loop(sections, w, t_end=1.2 + 3 * 2 * math.pi / w)
    keep = ts >= 1.2
    measured = _fit(ts[keep], ys[keep], w)
    loop = analysis.Loop(sections)
    h = CONTROLLER["Ts"].start
    # the sampled controller holds its output: an equivalent delay of Ts/2 in the loop
    expected = (loop.G2([w]) / (1 + loop.L([w]) * np.exp(-0.5j * w * h)))[0]
    assert abs(measured - expected) <= 3e-3 * abs(expected), (w, measured, expected)


def test_closed_loop_cores_diverge_exactly_when_condition_1_fails():
    grows = {}
    for number in (1, 4):
        ts, ys = _closed_loop(TABLE_IV[number], 5.0, amplitude=0.1, t_end=0.6)
        grows[number] = bool(np.max(np.abs(ys)) > 100 * 0.1)
    assert grows == {n: not analysis.analyze(TABLE_IV[n]).condition_1 for n in (1, 4)}
    assert grows == {1: True, 4: False}


# ----------------------------------------------------------------------------- the CLI

def test_cli_json_default_is_table_iv(capsys):
    assert main(["analyze", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [row["controller"] for row in rows] == [1, 2, 3, 4]
    for row in rows:
        for key in ("controller", "sections", "pm_deg", "gm_db", "hinf_tzw", "condition_1", "condition_2"):
            assert key in row
        direct = analysis.analyze(TABLE_IV[row["controller"]])
        assert row["sections"] == [list(s) for s in TABLE_IV[row["controller"]]]
        assert row["pm_deg"] == direct.pm_deg and row["gm_db"] == direct.gm_db
        assert row["hinf_tzw"] == direct.hinf_tzw
        assert row["condition_1"] == direct.condition_1 and row["condition_2"] == direct.condition_2


def test_cli_custom_sections_kv_and_plant_param(capsys):
    args = ["analyze", "--json", "--controller", "3", "--section", "1000:55.3", "--section", "6:32.7",
            "--kv", "20", "--param", "plant.J1=0.05", "--param", "plant.omega_m=500"]
    assert main(args) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [row["controller"] for row in rows] == [3, "custom"]
    assert rows[1]["sections"] == [[1000.0, 55.3], [6.0, 32.7]]
    direct = analysis.analyze([(1000.0, 55.3), (6.0, 32.7)], kv=20, plant={"J1": 0.05, "omega_m": 500.0})
    assert rows[1]["pm_deg"] == direct.pm_deg and rows[1]["kv"] == 20.0
    assert rows[1]["pm_deg"] != analysis.analyze([(1000.0, 55.3), (6.0, 32.7)]).pm_deg


def test_cli_table(capsys):
    assert main(["analyze", "--controller", "1", "--controller", "4"]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert "Cond. 1" in lines[1] and "||T_zw||" in lines[1]
    assert lines[3].split()[0] == "1" and lines[3].split()[-2:] == ["no", "no"]
    assert lines[4].split()[0] == "4" and lines[4].split()[-2:] == ["yes", "yes"]
    assert f"{analysis.analyze(TABLE_IV[4]).pm_deg:.2f}" in lines[4]
    # A crossover far below 1 rad/s keeps its significant digits.
    assert main(["analyze", "--section", "1e-4:1e8"]) == 0
    row = capsys.readouterr().out.splitlines()[-1].split()
    assert row[3] == f"{analysis.analyze([(1e-4, 1e8)]).w_gc:.3g}" and float(row[3]) > 0


def test_cli_plot(tmp_path, capsys):
    assert main(["analyze", "--controller", "4", "--section", "300:100", "--plot", str(tmp_path)]) == 0
    for name in ("bode_L_4.png", "bode_Tzw_4.png", "bode_L_custom.png", "bode_Tzw_custom.png"):
        path = tmp_path / name
        assert path.exists() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000


@pytest.mark.parametrize("args, message", [
    (["--section", "0:100"], "must be a finite number > 0"),
    (["--section", "100:-5"], "must be a finite number > 0"),
    (["--section", "300"], "is not P:Z"),
    (["--section", "a:b"], "is not a number"),
    (["--kv", "-3"], "must be a finite number > 0"),
    (["--kv", "abc"], "is not a number"),
    (["--section", "1e-300:1e300"], "is outside 0.0001 to 1e+08 rad/s"),
    (["--section", "300:1e9"], "zero 1000000000.0 rad/s is outside"),
    (["--kv", "1e-300"], "K_v 1e-300 is outside 1e-06 to 1e+06"),
    (["--kv", "1e300"], "K_v 1e+300 is outside"),
    (["--controller", "9"], "invalid choice"),
    (["--param", "plant.J9=1"], "no parameter or input"),
    (["--param", "plant.F_c=1"], "does not enter the linear analysis"),
    (["--param", "controller.Ts=1e-3"], "only plant parameters"),
    (["--param", "plant.J1=0"], "out of range"),
    (["--param", "J1=0.1"], "not INSTANCE.NAME"),
])
def test_cli_bad_input_exits_2_with_one_line(args, message, capsys):
    assert message in usage_error(capsys, ["analyze", *args])
