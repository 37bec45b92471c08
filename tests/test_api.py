"""The Python API of ``import cosim``: lazy, documented, and the examples of docs/api.md."""

import inspect
import subprocess
import sys
import textwrap

import pytest

import cosim
from cosim.models import CONTROLLER
from cosim.studies.sweep.execution import collection_paused

pd = pytest.importorskip("pandas")





def test_import_cosim_loads_no_numerics_or_plotting():
    code = textwrap.dedent("""
        import sys
        import cosim
        assert "run_scenario" in cosim.__all__
        heavy = [m for m in ("numpy", "scipy", "matplotlib", "control", "pandas", "dask", "fmpy") if m in sys.modules]
        print(",".join(heavy))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_every_exported_name_resolves_and_functions_have_numpydoc_sections():
    for name in cosim.__all__:
        value = getattr(cosim, name)
        if inspect.isfunction(value):
            doc = inspect.getdoc(value) or ""
            assert "Returns\n-------" in doc, f"cosim.{name} has no numpydoc Returns section"
    assert "design_controller" in dir(cosim)
    with pytest.raises(AttributeError, match="no attribute 'nonsense'"):
        cosim.nonsense  # noqa: B018


def test_run_scenario_to_pandas_is_indexed_by_time_with_the_recorded_signals():
    result = cosim.run_scenario("parking", controller=4, stop_time=0.05, fmus=())
    frame = result.to_pandas()
    assert frame.index.name == "time"
    assert list(frame.columns) == [n for n in result.data.dtype.names if n != "time"]
    assert len(frame) == len(result.data)
    assert frame["plant.tau_s"].to_numpy().tolist() == result.data["plant.tau_s"].tolist()
    assert result.to_dataframe().equals(frame)


def test_run_scenario_takes_its_options_as_an_object_or_as_keywords_over_it():
    options = cosim.RunOptions(stop_time=0.05, fmus=(), algorithm="jacobi")
    by_object = cosim.run_scenario("parking", controller=2, options=options)
    by_keywords = cosim.run_scenario("parking", controller=2, stop_time=0.05, fmus=(), algorithm="jacobi")
    over = cosim.run_scenario("parking", controller=2, options=options.replace(stop_time=0.01), stop_time=0.02)
    assert by_object.data.tobytes() == by_keywords.data.tobytes()
    assert over.data["time"][-1] == pytest.approx(0.02)
    with pytest.raises(TypeError, match="no run option 'stoptime'; RunOptions has algorithm, "):
        cosim.run_scenario("parking", stoptime=1.0)
    with pytest.raises(TypeError, match="no run option 'nonsense'"):
        options.replace(nonsense=1)


def test_run_scenario_file_runs_the_file_with_its_kinds_and_overrides():
    found = cosim.load_scenario_file("examples/scenarios/step-steer.toml")
    result = cosim.run_scenario_file(found, stop_time=0.02)
    assert result.summary()["status"] == "completed"
    assert result.scenario == "step-steer"
    assert result.run.stop_time == pytest.approx(0.02)
    assert len(result.to_pandas()) == round(0.02 / found.scenario.step) + 1


def test_analysis_table_matches_analyze_and_names_table_iv():
    table = cosim.analysis_table([4, [(1000.0, 55.3)]])
    assert list(table.index) == [4, "custom 1"]
    a = cosim.analyze(cosim.TABLE_IV[4])
    assert table.loc[4, "pm_deg"] == a.pm_deg
    assert table.loc[4, "hinf_tzw"] == a.hinf_tzw
    assert bool(table.loc[4, "condition_2"]) is True
    assert table.loc[4, "hinf_tzw_with_hold"] == cosim.hinf_tzw_with_delay(0.5 * CONTROLLER["Ts"].start, cosim.TABLE_IV[4])[0]
    with pytest.raises(ValueError, match="not in Table IV"):
        cosim.analysis_table([9])


def test_analysis_to_pandas_holds_the_scalar_results():
    series = cosim.analyze(cosim.TABLE_IV[3]).to_pandas()
    assert series["condition_1"] is True and series["condition_2"] is False
    assert "gain_crossings" not in series


def test_identify_synthetic_recovers_the_simulated_plant():
    fit, frf, truth = cosim.identify_synthetic(count=7, amplitudes_nm=(5.0,), noise=0.0, seed=0)
    assert frf.n_frequencies == 7
    found = fit.to_dict()
    for name, value in truth.items():
        assert found[name] == pytest.approx(value, rel=2e-3)


def test_design_controller_short_search_meets_both_conditions():
    result = cosim.design_controller(seed=1, maxiter=15)
    assert result.condition_1 and result.condition_2
    assert cosim.analyze(result.sections).hinf_tzw == pytest.approx(result.hinf_tzw, rel=1e-6)


def test_sweep_result_to_pandas_is_indexed_by_sample(tmp_path):
    from dask.distributed import Client

    spec = cosim.SweepSpec.create(cosim.TABLE_IV[4], {"plant.J1": 0.1}, samples=4, seed=0)
    with collection_paused():  # see docs/faults.md: a collection as a client starts
        client = Client(processes=False, n_workers=1, threads_per_worker=1, dashboard_address=":0")
    with client:
        sweep = cosim.run_sweep(spec, tmp_path, client=client, progress=False, plots=False)
    frame = sweep.to_pandas()
    assert sweep.status == "complete"
    assert list(frame.index) == [0, 1, 2, 3]
    assert frame["pm_deg"].notna().all()


def test_to_pandas_without_pandas_names_pip_install_pandas():
    code = textwrap.dedent("""
        import sys
        sys.modules["pandas"] = None  # import pandas now fails
        import cosim
        try:
            cosim.analyze().to_pandas()
        except ImportError as error:
            print(error)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "results as tables need pandas, which is not installed: pip install pandas"


def test_analysis_table_equals_the_analyze_command_s_json(capsys):
    import json

    from cosim.cli.main import main

    assert main(["analyze", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    table = cosim.analysis_table()
    assert list(table.index) == [row["controller"] for row in rows]
    for row in rows:
        for key in ("pm_deg", "gm_db", "hinf_tzw", "hinf_tzw_with_hold", "condition_1", "condition_2"):
            assert table.loc[row["controller"], key] == row[key], key
