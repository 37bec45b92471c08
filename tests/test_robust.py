"""Robust design over a car-to-car spread, the speed points and a communication step."""

import json

import numpy as np
import pytest

from cosim.base.paper import TABLE_IV
from cosim.cli.main import main
from cosim.control.analysis import analyze
from cosim.control.sampled import loop_settings, spectral_radius
from cosim.studies import design as D

SPREADS = [("J1", 0.1), ("C2", 0.1)]


def test_spread_plants_are_the_nominal_car_the_corners_and_a_seeded_draw_in_the_box():
    nominal, corners, drawn = D.spread_plants(SPREADS, samples=50, seed=4)
    assert nominal[0]["J1"] == 0.044 and len(corners) == 4 and len(drawn) == 50
    assert {(c["J1"], c["C2"]) for c in corners} == {(j, c) for j in (0.044 * 0.9, 0.044 * 1.1)
                                                     for c in (1.35 * 0.9, 1.35 * 1.1)}
    j1 = np.array([car["J1"] for car in drawn])
    assert np.all((j1 >= 0.044 * 0.9) & (j1 <= 0.044 * 1.1)) and j1.std() > 0.001
    assert D.spread_plants(SPREADS, samples=50, seed=4)[2] == drawn
    assert D.spread_plants(SPREADS, samples=50, seed=5)[2] != drawn


def test_evaluator_over_cars_equals_one_evaluator_per_car():
    cars = [{"J1": 0.04, "C2": 1.2, "kv": 35.0}, {"J1": 0.05, "C2": 1.5, "kv": 25.0}, {"K": 120.0, "kv": 8.0}]
    rng = np.random.default_rng(1)
    u = np.clip(D.encode(TABLE_IV[4][1:2] + TABLE_IV[4][:1] + TABLE_IV[4][2:], D.DEFAULT_STRUCTURE)
                + 0.1 * rng.standard_normal((30, 6)), 0.0, 1.0)
    poles, zeros = D.decode_batch(u, D.DEFAULT_STRUCTURE)
    car = np.arange(30) % 3
    together = D.Evaluator(cars=cars, max_step=5e-4).evaluate(poles, zeros, car)
    for k, spec in enumerate(cars):
        alone = D.Evaluator(kv=spec["kv"], plant={n: v for n, v in spec.items() if n != "kv"}, max_step=5e-4)
        one = alone.evaluate(poles[car == k], zeros[car == k])
        # the crossing refinement stops when every row of a batch has converged: last digits differ
        for key in ("cost", "gm_db", "pm_deg", "violation"):
            assert np.allclose(together[key][car == k], one[key], rtol=1e-9, atol=1e-9), key
        assert np.array_equal(together["feasible"][car == k], one["feasible"])
    assert 0 < together["feasible"].sum() < 30


def test_car_margins_match_the_exact_analysis_car_by_car():
    _, corners, drawn = D.spread_plants(SPREADS, samples=5, seed=0)
    rows = D._with_speeds(corners + drawn, False, 35.0)
    found = D.car_margins(TABLE_IV[4], rows)
    for i, row in enumerate(rows):
        exact = analyze(TABLE_IV[4], plant={n: row[n] for n in D.ROBUST_PARAMETERS})
        assert found["pm_deg"][i] == pytest.approx(exact.pm_deg, abs=1e-6)
        assert found["gm_db"][i] == pytest.approx(exact.gm_db, abs=1e-6)
        assert found["ok"][i] == (exact.condition_1 and exact.condition_2)
        assert found["peak_tzw"][i] == pytest.approx(exact.hinf_tzw, rel=2e-3)


def test_robust_design_holds_on_a_fresh_sweep_where_controller_4_and_the_nominal_design_fail():
    result = D.robust_design(SPREADS, samples=40, seed=0, maxiter=40)
    assert result.all_feasible and result.worst["hinf_tzw"] < 1.0 and result.worst["pm_deg"] > 0
    assert result.worst["cost"] < result.nominal["cost"]
    verified = D.verify_robust(result, samples=150)
    assert verified["seed"] == 1 and verified["fraction_ok"] == 1.0 and verified["passed"]
    assert all(not run["vibrates"] for run in verified["worst_car_parking"])
    # the same fresh cars reject the designs for the nominal car alone
    _, _, fresh = D.spread_plants(SPREADS, samples=150, seed=1)
    rows = D._with_speeds(fresh, False, 35.0)
    nominal_design = D.design(maxiter=40).sections
    for sections in (TABLE_IV[4], nominal_design):
        assert D.car_margins(sections, rows)["ok"].mean() < 0.9


def test_refinement_adds_the_violating_cars_until_every_sampled_car_holds():
    result = D.robust_design(SPREADS, samples=40, seed=0, maxiter=30, carry_corners=False)
    assert result.rounds > 1 and result.active > 1 and result.all_feasible


def test_robust_design_over_the_speed_points_and_a_step_holds_at_every_speed_and_the_step():
    result = D.robust_design([("J1", 0.05)], samples=10, seed=0, speeds=True, max_step=7e-4, maxiter=30)
    assert result.all_feasible and result.max_step_s >= 7e-4
    _, corners, drawn = D.spread_plants([("J1", 0.05)], samples=10, seed=7)
    for car in corners + drawn:
        for v, kv in D.speed_points():
            exact = analyze(result.sections, kv=kv, plant=car)
            assert exact.condition_1 and exact.condition_2
            assert spectral_radius(7e-4, result.sections, kv, car, loop_settings(v_car=v)) < 1.0
    # controller 4 is not stable at that step
    assert spectral_radius(7e-4, TABLE_IV[4]) > 1.0


def test_design_cli_robust_json_reports_nominal_and_worst_case(capsys):
    assert main(["design", "--robust", "--spread", "plant.J1=5%", "--samples", "10", "--maxiter", "20",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("pm_deg", "gm_db", "hinf_tzw", "cost"):
        assert key in out["nominal"] and key in out["worst"]
    assert set(out["worst"]["car"]) >= {"J1", "C2"} and out["all_feasible"] and out["cars"] == 13


def test_analyze_speeds_reports_every_speed_point(capsys):
    assert main(["analyze", "--controller", "4", "--speeds", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [(r["v_car"], r["kv"]) for r in rows] == D.speed_points()
    assert rows[0]["pm_deg"] == pytest.approx(analyze(TABLE_IV[4]).pm_deg)


@pytest.mark.parametrize("args", [
    ["design", "--robust"], ["design", "--spread", "plant.J1=5%"], ["design", "--speeds"],
    ["design", "--robust", "--spread", "plant.F_c=5%"], ["design", "--robust", "--spread", "plant.J1=5"],
    ["design", "--robust", "--spread", "plant.J1=150%"], ["design", "--robust", "--spread", "plant.J1=5%",
                                                           "--samples", "-1"],
    ["analyze", "--speeds", "--kv", "10"],
])
def test_robust_options_misused_are_usage_errors(args, capsys):
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
