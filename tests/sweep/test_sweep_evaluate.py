"""Evaluating cars in one process, with FMUs shipped as bytes (cosim/studies/sweep/evaluate.py)."""

from pathlib import Path

from sweep_helpers import cosim_spec

from cosim.base.paper import TABLE_IV
from cosim.control.analysis import analyze
from cosim.scenarios.runner import VIBRATION_THRESHOLD, run_scenario
from cosim.studies import sweep
from cosim.studies.sweep import FmuBundle, evaluate_samples, generate_samples


def test_a_sample_is_the_analysis_and_the_parking_run_of_that_car(fmu_paths):
    spec = cosim_spec()
    values = generate_samples(spec)[:2]
    rows = evaluate_samples(spec, [0, 1], values, fmu_paths=fmu_paths)
    before = sweep.worker_stats()
    again = evaluate_samples(spec, [0, 1], values, fmu_paths=fmu_paths)  # the FMUs are reset and reused
    after = sweep.worker_stats()
    fresh = evaluate_samples(spec, [0, 1], values, fmu_paths=fmu_paths, reuse=False)
    assert rows == again == fresh
    assert after["fmus_instantiated"] == before["fmus_instantiated"]
    assert after["fmu_resets"] == before["fmu_resets"] + 4  # plant and controller, two runs

    for row, (j1, c2, k_tire) in zip(rows, values):
        assert row["error"] is None
        assert (row["plant.J1"], row["plant.C2"], row["tire.K_tire_park"]) == (j1, c2, k_tire)
        expected = analyze(TABLE_IV[3], plant={"J1": j1, "C2": c2})
        assert row["pm_deg"] == expected.pm_deg and row["gm_db"] == expected.gm_db
        assert row["hinf_tzw"] == expected.hinf_tzw
        assert row["condition_1"] == expected.condition_1 and row["condition_2"] == expected.condition_2
        run = run_scenario("parking", sections=TABLE_IV[3], params={"plant": {"J1": j1, "C2": c2},
                                                                    "tire": {"K_tire_park": k_tire}},
                           stop_time=spec.stop_time, fmu_paths=fmu_paths)
        assert row["status"] == run.run.status and row["diverged"] == run.diverged
        assert row["vibration_index"] == run.vibration_index
        assert row["max_abs_tau_s"] == run.max_abs_tau_s
        assert row["vibrates"] == (run.vibration_index >= VIBRATION_THRESHOLD)
    # a tire parameter changes the run but not the linear analysis
    softer = values[:1].copy()
    softer[0, 2] *= 0.9
    (other,) = evaluate_samples(spec, [0], softer, fmu_paths=fmu_paths)
    assert all(other[key] == rows[0][key] for key in sweep.ANALYSIS_COLUMNS)
    assert other["vibration_index"] != rows[0]["vibration_index"]


def test_a_worker_without_the_clients_files_gets_the_fmu_bytes(fmu_paths, tmp_path):
    bundle = FmuBundle.from_paths(fmu_paths)
    assert {i: Path(p) for i, p in bundle.local_paths().items()} == {i: Path(fmu_paths[i]) for i in bundle.files}
    _, digest, data = bundle.files["plant"]
    elsewhere = FmuBundle({"plant": (str(tmp_path / "not_here" / "EpsPlant.fmu"), digest, data)})
    local = elsewhere.local_paths()["plant"]
    assert local != fmu_paths["plant"] and local.name == "EpsPlant.fmu"
    assert local.read_bytes() == Path(fmu_paths["plant"]).read_bytes()
