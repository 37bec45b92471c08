"""The command line for native FMUs: build --native, run --native."""

import csv
import zipfile

from fmpy import read_model_description

from cosim.cli import main


def _tau_s(folder):
    with open(folder / "result.csv") as file:
        return [float(row["plant.tau_s"]) for row in csv.DictReader(file)]


def test_build_native_writes_four_valid_source_code_fmus(tmp_path, capsys):
    assert main(["build", "--native", "--out", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 4 and all(line.endswith("No problems found") for line in lines)
    for model in ("EpsPlant", "EpsController", "TireLoad", "Driver"):
        path = tmp_path / f"{model}.fmu"
        assert read_model_description(str(path)).coSimulation.needsExecutionTool is False
        assert any(name.startswith("sources/") for name in zipfile.ZipFile(path).namelist())


def test_run_native_fmu_all_equals_the_cores_run(tmp_path, capsys):
    native, cores = tmp_path / "native", tmp_path / "cores"
    common = ["parking", "--stop-time", "0.3", "--quiet", "--controller", "2"]
    assert main(["run", *common, "--native", "--fmu-all", "--out", str(native)]) == 0
    assert main(["run", *common, "--cores", "--out", str(cores)]) == 0
    assert _tau_s(native) == _tau_s(cores)


def test_run_native_uses_the_native_fmus_for_the_fmu_instances(tmp_path, capsys, monkeypatch):
    import cosim.scenarios

    seen = []
    original = cosim.scenarios.FmuComponent

    def spy(name, path):
        seen.append((name, path))
        return original(name, path)

    monkeypatch.setattr(cosim.scenarios, "FmuComponent", spy)
    assert main(["run", "driving", "--stop-time", "0.05", "--quiet", "--native", "--out", str(tmp_path)]) == 0
    assert sorted(name for name, _ in seen) == ["controller", "plant"]
    for _, path in seen:
        assert read_model_description(str(path)).generationTool == "eps-cosim native C"


def test_run_native_with_cores_or_ssp_is_a_usage_error(tmp_path, capsys):
    assert main(["run", "parking", "--native", "--cores", "--out", str(tmp_path)]) == 2
    assert "give --native or --cores, not both" in capsys.readouterr().err
    assert main(["run", "--ssp", str(tmp_path / "x.ssp"), "--native", "--out", str(tmp_path)]) == 2
    assert "--native does not apply to --ssp" in capsys.readouterr().err
