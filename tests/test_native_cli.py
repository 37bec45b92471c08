"""The command line for native FMUs: build --native, run --native."""

import csv
import zipfile

from fmpy import read_model_description

from cosim.cli.main import main


def _tau_s(folder):
    with open(folder / "result.csv") as file:
        return [float(row["plant.tau_s"]) for row in csv.DictReader(file)]


def test_build_native_writes_six_valid_source_code_fmus(tmp_path, capsys):
    assert main(["build", "--native", "--out", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("binaries for x86_64-linux (binaries/linux64)")
    lines = lines[1:]
    assert len(lines) == 6 and all(line.endswith("No problems found") for line in lines)
    for model in ("EpsPlant", "EpsController", "TireLoad", "Driver", "EpsSystem", "Vehicle"):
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
    import cosim.scenarios.runner

    seen = []
    original = cosim.scenarios.runner.FmuComponent

    def spy(name, path):
        seen.append((name, path))
        return original(name, path)

    monkeypatch.setattr(cosim.scenarios.runner, "FmuComponent", spy)
    assert main(["run", "driving", "--stop-time", "0.05", "--quiet", "--native", "--out", str(tmp_path)]) == 0
    assert sorted(name for name, _ in seen) == ["controller", "plant"]
    for _, path in seen:
        assert read_model_description(str(path)).generationTool == "eps-cosim native C"


def test_run_system_native_equals_the_cores_run(tmp_path, capsys):
    native, cores = tmp_path / "native", tmp_path / "cores"
    common = ["driving-vehicle", "--system", "--stop-time", "0.3", "--quiet"]
    assert main(["run", *common, "--native", "--fmu-all", "--out", str(native)]) == 0
    assert main(["run", *common, "--cores", "--out", str(cores)]) == 0
    with open(native / "result.csv") as a, open(cores / "result.csv") as b:
        assert list(csv.reader(a)) == list(csv.reader(b))


def test_run_native_with_cores_or_ssp_is_a_usage_error(tmp_path, capsys):
    assert main(["run", "parking", "--native", "--cores", "--out", str(tmp_path)]) == 2
    assert "give --native or --cores, not both" in capsys.readouterr().err
    assert main(["run", "--ssp", str(tmp_path / "x.ssp"), "--native", "--out", str(tmp_path)]) == 2
    assert "--native does not apply to --ssp" in capsys.readouterr().err


def test_export_ssp_native_carries_the_native_fmus_and_runs_as_the_pythonfmu_one(tmp_path, capsys):
    native, python = tmp_path / "native.ssp", tmp_path / "python.ssp"
    common = ["--stop-time", "0.2", "--controller", "3"]
    assert main(["export-ssp", "--out", str(native), "--native", *common]) == 0
    assert "native FMUs" in capsys.readouterr().out
    assert main(["export-ssp", "--out", str(python), *common]) == 0
    with zipfile.ZipFile(native) as archive:
        fmus = [name for name in archive.namelist() if name.endswith(".fmu")]
        assert len(fmus) == 4
        for name in fmus:
            (tmp_path / "x.fmu").write_bytes(archive.read(name))
            assert read_model_description(str(tmp_path / "x.fmu")).generationTool == "eps-cosim native C"
    runs = {}
    for path in (native, python):
        out = tmp_path / path.stem
        assert main(["run", "--ssp", str(path), "--quiet", "--out", str(out)]) == 0
        runs[path.stem] = _tau_s(out)
    assert runs["native"] == runs["python"]


def test_identify_fmu_runner_native_equals_the_pythonfmu_plant(capsys):
    import json

    figures = {}
    for extra in ([], ["--native"]):
        assert main(["identify", "--synthetic", "--runner", "fmu", "--count", "5", "--amplitudes", "5",
                     "--settle", "0.2", "--json", *extra]) == 0
        figures[bool(extra)] = json.loads(capsys.readouterr().out)
    assert figures[True]["n_frequencies"] == 5
    assert figures[True]["J1"] == figures[False]["J1"]

    def comparable(value):  # everything but timings
        if isinstance(value, dict):
            return {k: comparable(v) for k, v in value.items() if "time" not in k and "runtime" not in k}
        return value

    assert comparable(figures[True]) == comparable(figures[False])


def test_identify_and_sweep_refuse_native_where_no_fmu_runs(capsys):
    assert main(["identify", "--synthetic", "--runner", "core", "--native"]) == 2
    assert "--native applies to --runner master or fmu" in capsys.readouterr().err
    assert main(["sweep", "--controller", "4", "--spread", "plant.J1=10%", "--native", "--samples", "2"]) == 2
    assert "--native applies to --cosim" in capsys.readouterr().err


def test_sweep_cosim_native_gives_the_pythonfmu_sweeps_samples(tmp_path, capsys):
    rows = {}
    for extra in ([], ["--native"]):
        out = tmp_path / ("native" if extra else "python")
        assert main(["sweep", "--controller", "4", "--spread", "plant.J1=10%", "--cosim", "--samples", "2", "--stop-time", "0.05", "--workers", "1", "--quiet",
                     "--out", str(out), *extra]) == 0
        with open(out / "samples.csv") as file:
            rows[bool(extra)] = sorted(csv.DictReader(file), key=lambda row: row["sample"])
    assert len(rows[True]) == 2 and any("vibration" in key for key in rows[True][0])
    drop = {"seconds", "wall_time_s", "runtime_s"}
    assert [{k: v for k, v in row.items() if k not in drop} for row in rows[True]] == \
        [{k: v for k, v in row.items() if k not in drop} for row in rows[False]]
