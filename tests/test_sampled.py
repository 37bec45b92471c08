"""The loop as co-simulated: the one-step map, its spectral radius and the step limit.

Checked against co-simulation (the cores, as the master runs them), not against itself.
"""

import json

import numpy as np
import pytest

from cosim.base.paper import TABLE_IV
from cosim.cli.main import main
from cosim.control.sampled import LoopSettings, loop_settings, max_step, sample_counts, spectral_radius
from cosim.models import ControllerCore
from cosim.scenarios.runner import run_scenario
from cosim.studies.boundary import run_is_clean

#: The parking loop made linear: no deadband, no friction, an elastic tire, no command.
LINEAR_PARKING = {"controller": {"tau_s0": 0.0}, "plant": {"F_c": 0.0, "theta_1_start": 0.01},
                  "driver": {"amplitude": 0.0}, "tire": {"mode": 2, "K_tire_drive": 100.0}}


def growth_per_step(h, algorithm):
    """The measured decay (or growth) factor per step of |tau_s| in the linear co-simulation."""
    run = run_scenario("parking", controller=4, step=h, stop_time=3.0, fmus=(), params=LINEAR_PARKING,
                       algorithm=algorithm)
    tau_s = np.abs(run.data["plant.tau_s"])
    n = len(tau_s)
    first, last = tau_s[n // 3:2 * n // 3].max(), tau_s[2 * n // 3:].max()
    return (last / first) ** (1.0 / (n // 3))


@pytest.mark.parametrize("h, algorithm", [(5e-4, "gauss-seidel"), (5.6e-4, "gauss-seidel"),
                                          (6e-4, "gauss-seidel"), (5.5e-4, "jacobi"), (6e-4, "jacobi")])
def test_spectral_radius_is_the_growth_per_step_of_the_linear_cosimulation(h, algorithm):
    settings = LoopSettings(ts=1e-4, kp=20.0, kd=1.0, tire_slopes=(100.0,))
    predicted = spectral_radius(h, TABLE_IV[4], settings=settings, algorithm=algorithm)
    measured = growth_per_step(h, algorithm)
    # a second, faster-decaying mode blurs the estimate a little when the loop is well damped
    assert measured == pytest.approx(predicted, abs=1.5e-4)
    assert (measured < 1.0) == (predicted < 1.0)


@pytest.mark.parametrize("ratio", [1.0, 0.5, 2.0, 5.5, 5.6, 0.25, 3.0 + 1.0 / 3.0])
def test_sample_counts_are_those_the_controller_core_takes(ratio):
    ts = 1e-4
    h = ratio * ts
    counts = sample_counts(h, ts)
    core = ControllerCore(Ts=ts)
    core.initialize(0.0)
    taken = []
    for i in range(3 * len(counts)):
        before = core._sample_count
        core.step(i * h, h)
        taken.append(core._sample_count - before)
    assert taken == counts * 3


def test_controller_4_parking_limit_lies_between_the_clean_and_the_vibrating_run():
    # measured: clean up to 5e-4 s, vibrating strongly at 6e-4 s, with both couplings
    for algorithm in ("gauss-seidel", "jacobi"):
        limit = max_step(TABLE_IV[4], algorithm=algorithm)
        assert 5e-4 < limit < 6e-4
        assert spectral_radius(0.999 * limit, TABLE_IV[4], algorithm=algorithm) < 1.0
        assert spectral_radius(1.01 * limit, TABLE_IV[4], algorithm=algorithm) > 1.0


def test_controller_1_is_unstable_at_every_step_and_jacobi_costs_controller_2_its_nominal_step():
    assert max_step(TABLE_IV[1]) is None
    assert max_step(TABLE_IV[2], algorithm="jacobi") < 1e-4 < max_step(TABLE_IV[2])


def test_parking_checks_both_branches_of_the_tire_hysteresis():
    both = loop_settings()
    assert both.tire_slopes == (100.0, 0.0)
    radius = spectral_radius(6e-4, TABLE_IV[4], settings=both)
    each = [spectral_radius(6e-4, TABLE_IV[4], settings=LoopSettings(1e-4, 20.0, 1.0, (s,))) for s in (100.0, 0.0)]
    assert radius == max(each) and each[0] != each[1]
    assert loop_settings(v_car=16.7).tire_slopes == (15.0,)


# A few compensators and plants drawn at random (seed 3) around the paper's controllers 2-4, with
# Condition 1 met and ||T_zw|| at most 4 like the paper's controllers 2 and 3.
RANDOM_LOOPS = [
    ([(851.1, 71.1), (4.3, 35.4), (856.1, 62.5)], {"J1": 0.0368, "J2": 0.1005, "C2": 1.4377, "K": 146.8524},
     "gauss-seidel"),
    ([(730.3, 40.3), (4.7, 44.5), (823.3, 106.1)], {"J1": 0.0466, "J2": 0.106, "C2": 1.359, "K": 148.6953},
     "jacobi"),
    ([(236.6, 82.7), (6.1, 21.0)], {"J1": 0.0437, "J2": 0.1333, "C2": 1.6238, "K": 156.7164}, "gauss-seidel"),
]


@pytest.mark.parametrize("sections, plant, algorithm", [
    (TABLE_IV[2], None, "gauss-seidel"),
    (TABLE_IV[3], None, "gauss-seidel"),
    (TABLE_IV[3], None, "jacobi"),
    (TABLE_IV[4], None, "gauss-seidel"),
    (TABLE_IV[4], None, "jacobi"),
    *RANDOM_LOOPS,
])
def test_parking_run_is_clean_15_percent_below_the_predicted_limit_and_not_15_percent_above(
        sections, plant, algorithm):
    limit = max_step(sections, plant=plant, algorithm=algorithm)
    reference = run_scenario("parking", sections=list(sections), fmus=(),
                             params={"plant": plant} if plant else None).vibration_index
    below, record_below = run_is_clean(limit / 1.15, sections, plant, algorithm, reference)
    above, record_above = run_is_clean(limit * 1.15, sections, plant, algorithm, reference)
    assert below, record_below
    assert not above, record_above


def test_analyze_json_rows_keep_their_keys_and_add_the_sampled_loop(capsys):
    assert main(["analyze", "--controller", "4", "--json"]) == 0
    plain = json.loads(capsys.readouterr().out)[0]
    assert main(["analyze", "--controller", "4", "--step", "6e-4", "--algorithm", "jacobi", "--step-limit",
                 "--json"]) == 0
    row = json.loads(capsys.readouterr().out)[0]
    assert {k: row[k] for k in plain} == plain
    assert row["step"] == 6e-4 and row["algorithm"] == "jacobi"
    assert row["stable"] is False and row["spectral_radius"] > 1.0
    assert row["max_step_s"] == pytest.approx(max_step(TABLE_IV[4], algorithm="jacobi"))


def test_analyze_text_names_the_limit_and_the_parameters_of_the_sampled_loop_change_it(capsys):
    assert main(["analyze", "--controller", "4", "--step", "5e-4", "--step-limit"]) == 0
    out = capsys.readouterr().out
    assert "radius 0.99" in out and "stable" in out and "limit 0.000582 s" in out
    assert main(["analyze", "--controller", "4", "--max-step", "--json", "--param", "driver.Kd=0"]) == 0
    row = json.loads(capsys.readouterr().out)[0]
    assert row["max_step_s"] < 5.75e-4 and "spectral_radius" not in row


@pytest.mark.parametrize("args", [
    ["--step", "0"], ["--step", "x"], ["--step", "1e-7"], ["--param", "driver.Kp=3"],
    ["--step", "1e-3", "--param", "driver.amplitude=3"], ["--step", "1e-3", "--algorithm", "x"],
])
def test_analyze_bad_step_options_are_usage_errors(args, capsys):
    assert main(["analyze", "--controller", "4", *args]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.strip()


def test_run_warns_beyond_the_step_limit_in_the_result_summary_json_and_stderr(tmp_path, capsys):
    quiet = run_scenario("parking", step=5e-4, fmus=())
    assert quiet.warnings == [] and quiet.summary()["warnings"] == []
    loud = run_scenario("parking", step=1e-3, fmus=(), out_dir=tmp_path / "a")
    assert len(loud.warnings) == 1 and "step limit 0.000582 s" in loud.warnings[0]
    assert json.loads((tmp_path / "a" / "summary.json").read_text())["warnings"] == loud.warnings
    # Jacobi costs controller 2 its nominal step: the warning follows the coupling
    assert run_scenario("parking", controller=2, fmus=(), stop_time=0.2).warnings == []
    assert run_scenario("parking", controller=2, fmus=(), stop_time=0.2, algorithm="jacobi").warnings
    assert main(["run", "parking", "--cores", "--step", "1e-3", "--json", "--quiet",
                 "--out", str(tmp_path / "b")]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["warnings"] == loud.warnings
    assert "warning: the step 0.001 s exceeds the step limit" in captured.err


def test_run_warning_uses_the_runs_parameters():
    # a heavier steering wheel lowers the limit from 5.82e-4 to 5.70e-4 s
    params = {"plant": {"J1": 0.06}}
    assert max_step(TABLE_IV[4], plant=params["plant"]) < 5.75e-4 < max_step(TABLE_IV[4])
    assert run_scenario("parking", step=5.75e-4, fmus=(), stop_time=0.2, params=params).warnings
    assert not run_scenario("parking", step=5.75e-4, fmus=(), stop_time=0.2).warnings


def test_design_with_max_step_is_stable_there_and_its_parking_run_is_clean_where_controller_4_diverges():
    from cosim.scenarios.runner import VIBRATION_THRESHOLD
    from cosim.studies.design import STEP_MARGIN, design

    nominal = design(maxiter=30)
    assert nominal.max_step_s < 5e-4  # today's nominal optimum is limited to ~4.3e-4 s
    robust = design(max_step=1e-3, maxiter=30)
    # a margin below the edge of stability: at a radius of 0.9999999 the 1 ms run vibrated (0.073 N.m)
    assert robust.feasible and robust.step_radius < 1.0 and robust.max_step_s >= STEP_MARGIN * 1e-3 * (1 - 1e-6)
    assert STEP_MARGIN == 1.2
    assert robust.cost < nominal.cost  # the constraint is active and costs J
    clean, record = run_is_clean(1e-3, robust.sections)
    assert clean, record
    assert record["vibration_index"] < VIBRATION_THRESHOLD  # not only clean: it does not vibrate
    assert run_scenario("parking", controller=4, step=1e-3, fmus=()).diverged


def test_design_cli_max_step_reports_the_limit(capsys):
    assert main(["design", "--max-step", "1e-3", "--maxiter", "30", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["max_step"] == 1e-3 and out["step_radius"] < 1.0 and out["max_step_s"] >= 1.2e-3 * (1 - 1e-6)
    assert main(["design", "--max-step", "-1"]) == 2
    assert main(["design", "--max-step", "1e-9"]) == 2


def test_controller_fmu_description_states_the_step_limit_of_its_default_compensator(fmu_paths):
    from fmpy import read_model_description

    md = read_model_description(str(fmu_paths["controller"]))
    assert f"{max_step(TABLE_IV[4]):.3g} s with Gauss-Seidel" in md.description
    assert f"{max_step(TABLE_IV[4], algorithm='jacobi'):.3g} s with Jacobi" in md.description
    assert float(md.defaultExperiment.stepSize) == 1e-4


def test_export_ssp_states_the_step_limit_of_its_compensator(tmp_path, capsys):
    import zipfile

    path = tmp_path / "c3.ssp"
    assert main(["export-ssp", "--out", str(path), "--controller", "3"]) == 0
    printed = capsys.readouterr().out
    with zipfile.ZipFile(path) as archive:
        ssd = archive.read("SystemStructure.ssd").decode()
    stated = f"{max_step(TABLE_IV[3]):.3g} s with Gauss-Seidel"
    assert stated in printed and stated in ssd


def test_design_verify_with_max_step_co_simulates_at_that_step(capsys):
    main(["design", "--max-step", "1e-3", "--maxiter", "30", "--verify", "--json"])
    out = json.loads(capsys.readouterr().out)
    at = out["verify"]["at_max_step"]
    assert at["step"] == 1e-3 and at["clean"] and not at["diverged"]


def test_max_step_takes_the_first_loss_of_stability_when_the_radius_is_not_monotone(monkeypatch):
    import cosim.control.sampled as sampled

    def radius(h, plant, poles, zeros, kv, settings, algorithm="gauss-seidel", plant_map=None):
        # unstable only in a window: a bisection over the whole range could land beyond it
        return np.full(np.atleast_2d(poles).shape[0], 1.1 if 2e-4 < h < 3e-4 else 0.9)

    monkeypatch.setattr(sampled, "spectral_radius_batch", radius)
    assert max_step(TABLE_IV[4]) == pytest.approx(2e-4, rel=1e-6)


def test_no_step_limit_warning_for_eps_system_which_closes_its_torque_loop_inside():
    # the separate FMUs diverge at 1 ms; EpsSystem runs its torque loop at Ts whatever the step
    result = run_scenario("parking", system=True, step=1e-3, stop_time=0.5, fmus=())
    assert result.warnings == [] and not result.diverged


@pytest.mark.parametrize("scale", [1e-3, 0.3, 3.0, 50.0])
def test_the_numpy_matrix_exponential_equals_scipys_to_rounding(scale):
    from scipy.linalg import expm

    from cosim.control.sampled import _expm

    a = np.random.default_rng(1).normal(size=(20, 8, 8)) * scale
    assert np.allclose(_expm(a), expm(a), rtol=1e-12, atol=1e-12 * np.abs(expm(a)).max())
    assert np.array_equal(_expm(np.zeros((2, 3, 3))), np.broadcast_to(np.eye(3), (2, 3, 3)))


def test_a_runs_step_check_imports_no_scipy_linalg():
    from helpers import words_printed_by

    code = ("import sys; from cosim.control.sampled import step_warnings; "
            "from cosim.scenarios.runner import SCENARIOS, resolve_parameters; "
            "print(len(step_warnings(resolve_parameters(SCENARIOS['parking']), 1e-3)), "
            "'scipy.linalg' in sys.modules)")
    assert words_printed_by(code) == ["1", "False"]  # controller 4 at 1 ms: past its limit, warned


def test_a_step_so_long_that_the_step_map_overflows_is_warned_about_as_unstable(recwarn):
    # At 1e100 s the step map overflowed: no warning, and numpy's overflow warnings printed instead.
    from cosim.control.sampled import step_warnings
    from cosim.scenarios.runner import SCENARIOS, resolve_parameters

    (warning,) = step_warnings(resolve_parameters(SCENARIOS["parking"]), 1e100)
    assert "the step 1e+100 s exceeds the step limit" in warning and "its step map overflows" in warning
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]
