"""Compensator design (paper eqs. 29-30): constraints, determinism, the optimum, the CLI.

The designs here use a reduced budget of the global search (the SLSQP polish
still runs); the full design with the default budget is
``benchmarks/bench_design.py``.
"""

import csv
import json
import math

import numpy as np
import pytest
from helpers import usage_error
from hypothesis import given, settings
from hypothesis import strategies as st

from cosim.base.paper import TABLE_III, TABLE_IV, TABLE_IV_MARGINS
from cosim.cli.main import main
from cosim.control import analysis
from cosim.models import ControllerCore
from cosim.studies import design

#: A reduced budget that still runs the whole pipeline.
SMALL = {"maxiter": 25, "popsize": 8}

STRUCTURES = [("lag", "lead", "lead"), ("lead", "lead"), ("lag",), ("lead", "lag", "lead"),
              ("lag", "lag", "lead", "lead"), ("lead", "lead", "lead")]


@pytest.fixture(scope="module")
def small_design():
    return design.design(seed=3, **SMALL)


def test_defaults_are_the_papers_settings():
    assert (design.A_WEIGHT, design.B_WEIGHT, design.P_MIN, design.P_MAX) == (
        TABLE_III["a"], TABLE_III["b"], TABLE_III["p_min"], TABLE_III["p_max"])
    assert design.DEFAULT_STRUCTURE == ("lag", "lead", "lead")
    assert 0.99 <= design.HINF_MAX < 1.0


# ----------------------------------------------------------------------------- constraint handling

@settings(max_examples=150, deadline=None)
@given(data=st.data(), structure=st.sampled_from(STRUCTURES))
def test_every_point_of_the_cube_decodes_to_an_ordered_cascade(data, structure):
    u = data.draw(st.lists(st.floats(0.0, 1.0), min_size=2 * len(structure), max_size=2 * len(structure)))
    sections = design.decode(u, structure)
    assert design.ordering_problems(sections, structure, separation=design.SEPARATION * 0.999) == []
    # and back
    np.testing.assert_allclose(design.decode(design.encode(sections, structure), structure), sections, rtol=1e-9)


@settings(max_examples=60, deadline=None)
@given(data=st.data(), structure=st.sampled_from(STRUCTURES))
def test_every_ordered_cascade_is_reachable(data, structure):
    """encode() of an ordered cascade lands in the cube and decodes back to it: the map is onto
    (with several lags, up to their order: the first lag holds the largest lag zero)."""
    lo, hi = math.log(design.P_MIN), math.log(design.P_MAX)
    size = 2 * len(structure) + 1
    xs = sorted(data.draw(st.lists(st.floats(lo, hi), min_size=size, max_size=size)))
    if np.min(np.diff(xs)) < 2 * math.log1p(design.SEPARATION):
        return
    # lag poles lowest, then lag zeros, then lead zeros, then lead poles, as the ordering wants
    xs = [math.exp(x) for x in xs]
    lags = [i for i, k in enumerate(structure) if k == "lag"]
    leads = [i for i, k in enumerate(structure) if k == "lead"]
    sections = [None] * len(structure)
    n = len(lags)
    for j, i in enumerate(lags):
        sections[i] = (xs[j], xs[2 * n - 1 - j])  # the first lag gets the largest lag zero
    for j, i in enumerate(leads):
        sections[i] = (xs[-1 - j], xs[2 * n + j])
    assert design.ordering_problems(sections, structure, separation=design.SEPARATION) == []
    u = design.encode(sections, structure)
    assert np.all((u >= 0.0) & (u <= 1.0))
    np.testing.assert_allclose(design.decode(u, structure), sections, rtol=1e-9)


@pytest.mark.parametrize("sections, message", [
    (((5.0, 50.0), (1000.0, 60.0), (900.0, 70.0)), "below p_min"),
    (((6.0, 50.0), (1001.0, 60.0), (900.0, 70.0)), "above p_max"),
    (((60.0, 50.0), (1000.0, 70.0), (900.0, 80.0)), "(lag): needs p < z"),
    (((6.0, 50.0), (40.0, 60.0), (900.0, 70.0)), "(lead): needs z < p"),
    (((6.0, 80.0), (1000.0, 60.0), (900.0, 90.0)), "every lag zero must be below every lead zero"),
])
def test_ordering_problems_names_each_violation(sections, message):
    problems = design.ordering_problems(sections, design.DEFAULT_STRUCTURE)
    assert any(message in p for p in problems), problems


def test_table_iv_controller_4_respects_the_ordering_in_its_own_order():
    assert design.ordering_problems(TABLE_IV[4], ("lead", "lag", "lead")) == []
    assert design.ordering_problems(TABLE_IV[4], design.DEFAULT_STRUCTURE) != []


@pytest.mark.parametrize("text", ["lag,lad", "", "lag,lead,lead,lead,lead", "lead;lead"])
def test_bad_structures(text):
    with pytest.raises(ValueError):
        design.parse_structure(text)


def test_parse_structure():
    assert design.parse_structure(" Lag, lead ,LEAD") == ("lag", "lead", "lead")


# ----------------------------------------------------------------------------- the fast evaluator

RANDOM_U = np.random.default_rng(11).random((60, 6))


def test_batch_state_space_matches_the_analysis_realisation():
    poles, zeros = design.decode_batch(RANDOM_U[:8], design.DEFAULT_STRUCTURE)
    a, b, c = design._tzw_state_space_batch(analysis.plant_parameters(), poles, zeros, 35.0)
    w = np.array([3.0, 70.0, 400.0])
    for j in range(len(poles)):
        loop = analysis.Loop(list(zip(poles[j], zeros[j])))
        resp = [c[j] @ np.linalg.solve(1j * x * np.eye(len(a[j])) - a[j], b[j]) for x in w]
        np.testing.assert_allclose(resp, loop.T_zw(w), rtol=1e-9)


@pytest.mark.parametrize("hinf_max", [1.0, design.HINF_MAX, 0.9])
def test_evaluator_agrees_with_the_full_analysis(hinf_max):
    candidates = [tuple(zip(p, z)) for p, z in zip(*design.decode_batch(RANDOM_U, design.DEFAULT_STRUCTURE))]
    candidates += [TABLE_IV[n] for n in (3, 4)]
    evaluator = design.Evaluator(hinf_max=hinf_max)
    for sections in candidates:
        poles = np.array([[p for p, _ in sections]])
        zeros = np.array([[z for _, z in sections]])
        fast = {k: v[0] for k, v in evaluator.evaluate(poles, zeros).items()}
        full = analysis.analyze(sections)
        assert math.isclose(fast["gm_db"], full.gm_db, abs_tol=1e-6)
        assert math.isclose(fast["pm_deg"], full.pm_deg, abs_tol=1e-6)
        assert math.isclose(fast["cost"], 0.1 * full.gm_db + full.pm_deg, abs_tol=1e-6)
        if abs(full.hinf_tzw - hinf_max) > 1e-6:
            expected = full.condition_1 and full.tzw_stable and full.hinf_tzw < hinf_max
            assert fast["feasible"] == expected, (sections, full.hinf_tzw)
            penalised = evaluator.penalised(poles, zeros)[0]
            assert (penalised == -fast["cost"]) if expected else (penalised >= 100.0)


def test_controller_4_is_feasible_only_without_the_safety_margin():
    poles = np.array([[p for p, _ in TABLE_IV[4]]])
    zeros = np.array([[z for _, z in TABLE_IV[4]]])
    assert design.Evaluator(hinf_max=1.0).evaluate(poles, zeros)["feasible"][0]
    assert not design.Evaluator(hinf_max=design.HINF_MAX).evaluate(poles, zeros)["feasible"][0]


# ----------------------------------------------------------------------------- the design

def _independent_check(sections, hinf_max):
    """Conditions 1 and 2 with python-control and a dense sweep, not with cosim's margin or norm code."""
    import control

    tfs = analysis.transfer_functions(sections)
    gm, pm, _, _ = control.margin(tfs.L)
    gm_db = 20 * math.log10(gm)
    w = np.logspace(-1, 5, 200001)
    sweep = float(np.max(np.abs(tfs.T_zw(1j * w))))
    norm = control.norm(tfs.T_zw, "inf", tol=1e-10, method="scipy")
    stable = bool(np.all(control.feedback(tfs.L / 2, 1).poles().real < 0))
    return gm_db, pm, sweep, norm, stable


def test_small_budget_design_beats_controller_4_and_holds_both_conditions(small_design):
    result = small_design
    assert result.feasible and result.condition_1 and result.condition_2
    assert result.cost >= 70.0
    paper4 = TABLE_IV_MARGINS[4]
    assert result.cost > 0.1 * paper4["gm_db"] + paper4["pm_deg"]
    assert design.ordering_problems(result.sections, result.structure, separation=0.999 * design.SEPARATION) == []
    gm_db, pm, sweep, norm, stable = _independent_check(result.sections, result.settings["hinf_max"])
    assert gm_db > 0 and pm > 0 and stable
    assert math.isclose(0.1 * gm_db + pm, result.cost, abs_tol=1e-6)
    assert sweep <= result.hinf_tzw * (1 + 1e-9) and sweep < 1.0
    assert norm < 1.0
    assert result.hinf_tzw <= result.settings["hinf_max"]
    # the margin covers the ECU's sample-and-hold (a Ts/2 delay)
    assert result.hinf_tzw < result.hinf_tzw_with_hold < 1.0


def test_design_is_deterministic_per_seed(small_design):
    again = design.design(seed=3, **SMALL).to_dict()
    first = small_design.to_dict()
    for d in (again, first):
        d.pop("wall_time_s")
    assert again == first


def test_a_tighter_norm_bound_is_respected_and_costs_j():
    loose = design.design(seed=1, hinf_max=1.0, **SMALL)
    tight = design.design(seed=1, hinf_max=0.98, **SMALL)
    assert loose.hinf_tzw <= 1.0 and tight.hinf_tzw <= 0.98
    assert tight.cost < loose.cost


@pytest.mark.parametrize("structure", [("lead", "lag", "lead"), ("lag", "lag", "lead", "lead")])
def test_other_structures(structure):
    result = design.design(structure=structure, seed=0, **SMALL)
    assert result.structure == structure and len(result.sections) == len(structure)
    assert result.feasible
    assert design.ordering_problems(result.sections, structure, separation=0.999 * design.SEPARATION) == []


def test_impossible_design_raises():
    # the sections have unit DC gain, so |T_zw(0)| = (L(0)/2)/(1 + L(0)/2) = 0.73 for every cascade
    loop0 = analysis.Loop(()).T_zw([0.0])[0]
    assert abs(loop0) > 0.7
    with pytest.raises(RuntimeError, match="no cascade"):
        design.design(hinf_max=0.7, seed=0, maxiter=5, popsize=4)


def test_a_loop_without_crossover_is_no_design_problem_it_names():
    """At K_v = 1e-6 L never reaches 0 dB: both Conditions hold (analysis), but J is not defined."""
    assert analysis.analyze(kv=1e-6).condition_1 and analysis.analyze(kv=1e-6).condition_2
    with pytest.raises(RuntimeError, match="J = a GM \\+ b PM is not defined here: at K_v = 1e-06 .* no gain "
                                           "crossover"):
        design.design(kv=1e-6, seed=0, maxiter=3, popsize=4)


@pytest.mark.parametrize("kwargs", [
    {"p_min": 0.0}, {"p_min": 100.0, "p_max": 50.0}, {"hinf_max": 1.5}, {"hinf_max": 0.0},
    {"a": -1.0}, {"a": 0.0, "b": 0.0}, {"structure": ("lag", "leed")}, {"kv": -1.0}, {"maxiter": 0},
])
def test_bad_settings_raise_value_error(kwargs):
    with pytest.raises(ValueError):
        design.design(**kwargs)


# ----------------------------------------------------------------------------- the CLI

def test_cli_json(small_design, capsys):
    assert main(["design", "--json", "--seed", "3", "--maxiter", str(SMALL["maxiter"]),
                 "--popsize", str(SMALL["popsize"])]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("sections", "pm_deg", "gm_db", "hinf_tzw", "cost", "wall_time_s"):
        assert key in out
    direct = small_design
    assert out["sections"] == [list(s) for s in direct.sections]
    assert out["cost"] == direct.cost and out["cost"] >= 70.0
    check = analysis.analyze(out["sections"])
    assert math.isclose(check.pm_deg, out["pm_deg"]) and math.isclose(check.hinf_tzw, out["hinf_tzw"])


def test_cli_text_and_options(capsys):
    args = ["design", "--structure", "lead,lag,lead", "--a", "0.5", "--b", "1", "--p-min", "8", "--p-max", "900",
            "--kv", "30", "--seed", "2", "--maxiter", "15", "--popsize", "6"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "K_v = 30" in out and "(lead, lag, lead)" in out and "J = " in out
    (line,) = [line for line in out.splitlines() if line.strip().startswith("--section")]
    sections = [tuple(float(x) for x in s.split(":")) for s in line.split()[1::2]]
    assert len(sections) == 3 and all(8.0 <= v <= 900.0 for s in sections for v in s)
    assert design.ordering_problems(sections, ("lead", "lag", "lead"), p_min=8.0, p_max=900.0) == []
    # The printed line is the design itself, not a rounding of it.
    assert main([*args, "--json"]) == 0
    assert [tuple(s) for s in json.loads(capsys.readouterr().out)["sections"]] == sections


@pytest.mark.parametrize("args, message", [
    (["--structure", "lag,foo"], "unknown section type"),
    (["--a", "x"], "is not a number"),
    (["--b", "-1"], "must be >= 0"),
    (["--p-min", "0"], "must be > 0"),
    (["--p-min", "100", "--p-max", "50"], "must be above"),
    (["--p-min", "1e-308"], "--p-min 1e-308 and --p-max 1000.0 must lie in"),
    (["--p-max", "1e308"], "must lie in [0.001, 1e6] rad/s"),
    (["--hinf-max", "1.2"], "must be <= 1"),
    (["--seed", "1.5"], "is not an integer"),
    (["--kv", "0"], "must be > 0"),
    (["--a", "0", "--b", "0"], "nothing to maximise"),
])
def test_cli_bad_input_exits_2_with_one_line(args, message, capsys):
    assert message in usage_error(capsys, ["design", *args])


def test_cli_verify_parking(capsys):
    """--verify: the designed controller does not vibrate more than controller 4 in the parking co-simulation."""
    assert main(["design", "--json", "--verify", "--seed", "3", "--maxiter", str(SMALL["maxiter"]),
                 "--popsize", str(SMALL["popsize"])]) == 0
    out = json.loads(capsys.readouterr().out)
    verify = out["verify"]
    assert verify["designed"]["sections"] == out["sections"]
    assert verify["controller_4"]["sections"] == [list(s) for s in TABLE_IV[4]]
    mine, theirs = verify["designed"], verify["controller_4"]
    assert not mine["diverged"] and not theirs["diverged"]
    assert mine["vibration_index"] <= theirs["vibration_index"]
    assert verify["passed"] is True


def test_run_parking_passes_designed_sections_to_the_controller_fmu_unchanged(small_design, tmp_path, capsys):
    """``eps-cosim run parking --section ...``: the FMU's output equals a core replay with exactly those sections."""
    sections = small_design.sections
    args = ["run", "parking", "--stop-time", "0.6", "--out", str(tmp_path), "--json", "--quiet"]
    for p, z in sections:
        args += ["--section", f"{p!r}:{z!r}"]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["sections"] == [list(s) for s in sections]
    with open(tmp_path / "result.csv", newline="") as handle:
        rows = list(csv.reader(handle))
    header, data = rows[0], np.array(rows[1:], dtype=float)
    tau_s = data[:, header.index("plant.tau_s")]
    tau_a_ref = data[:, header.index("controller.tau_a_ref")]
    h = summary["step"]

    def replay(cascade):
        params = {"n_sections": len(cascade)}
        for i, (p, z) in enumerate(cascade, 1):
            params[f"p_{i}"], params[f"z_{i}"] = p, z
        core = ControllerCore(**params)
        core.initialize(0.0)
        out = np.empty(len(tau_s) - 1)
        for k in range(len(tau_s) - 1):  # Gauss-Seidel: reads tau_s at t_k, its output is row k + 1
            core.tau_s = tau_s[k]
            core.step(k * h, h)
            out[k] = core.tau_a_ref
        return out

    assert np.max(np.abs(tau_a_ref)) > 1.0  # the assist is active, beyond the deadband
    assert np.max(np.abs(replay(sections) - tau_a_ref[1:])) <= 1e-9
    nudged = [(p * (1 + 1e-4), z) for p, z in sections]
    assert np.max(np.abs(replay(nudged) - tau_a_ref[1:])) > 1e-6
