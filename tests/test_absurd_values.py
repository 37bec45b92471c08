"""Absurd values on the command line and in scenario files are usage errors naming them, before any work."""

import pytest
from helpers import usage_error


@pytest.mark.parametrize("argv, named", [
    (["run", "parking", "--stop-time", "0.01", "--step", "1e308"], "--step 1e+308"),
    (["run", "parking", "--step", "4", "--stop-time", "1"], "--step 4.0"),
    (["design", "--max-step", "1e308"], "--max-step 1e308"),
    (["design", "--max-step", "1e-9"], "--max-step 1e-9"),
    (["identify", "--synthetic", "--km", "1e-308"], "--km '1e-308'"),
    (["identify", "--synthetic", "--km", "1e308"], "--km '1e308'"),
    (["identify", "--synthetic", "--noise", "1e308"], "--noise '1e308'"),
    (["identify", "--synthetic", "--amplitudes", "1e-308"], "--amplitudes '1e-308'"),
])
def test_an_absurd_value_is_refused_naming_its_option(capsys, tmp_path, argv, named):
    line = usage_error(capsys, argv + (["--out", tmp_path / "out", "--no-plot"] if argv[0] == "run" else []))
    assert named in line, line
    assert not (tmp_path / "out").exists()


def test_a_scenario_file_whose_step_is_longer_than_its_run_is_refused(capsys, tmp_path):
    from cosim.scenarios.runner import SCENARIOS
    from cosim.scenarios.scenario_file import ScenarioFileError, dumps, from_scenario, load

    text = dumps(from_scenario(SCENARIOS["parking"])).replace("stop_time = 4.0", "stop_time = 0.5").replace("step = 0.0001", "step = 1.0")
    assert "step = 1.0" in text and "stop_time = 0.5" in text
    path = tmp_path / "long_step.toml"
    path.write_text(text)
    with pytest.raises(ScenarioFileError, match=r"long_step.toml: step: 1.0 s is longer than the run"):
        load(path)
    line = usage_error(capsys, ["run", "--scenario-file", path, "--out", tmp_path / "out", "--no-plot"])
    assert "step: 1.0 s is longer than the run" in line
