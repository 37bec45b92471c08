"""``eps-cosim identify`` (cosim/cli/commands/identify.py) on synthetic plants, files and the FMU."""

import json
import signal

import numpy as np
import pytest
from sysid_helpers import relative_errors, run_cli, write_csv

from cosim.base.errors import UsageError
from cosim.base.paper import EQ14
from cosim.studies import sysid


def test_cli_synthetic_plant_that_differs_and_plots(tmp_path, capsys):
    status, out, err = run_cli(capsys, "--synthetic", "--count", 6, "--amplitudes", "7",
                               "--param", "plant.J2=0.15", "--param", "plant.C1=0.2", "--settle", "1.5",
                               "--step", "5e-4",
                               "--json", "--plot", tmp_path / "figs")
    assert status == 0, err
    found = json.loads(out)
    for key in ("J1", "C1", "J2", "C2", "K", "residual", "uncertainty"):
        assert key in found
    assert found["true"]["J2"] == 0.15 and found["true"]["C1"] == 0.2
    truth = dict(EQ14, J2=0.15, C1=0.2)
    for name, error in relative_errors(found, truth).items():
        assert abs(error) < 0.02, (name, error)
        assert found["relative_error"][name] == pytest.approx(error)
    names = sorted(p.name for p in (tmp_path / "figs").iterdir())
    assert names == ["fig3_theta2_per_tau_s.png", "fig4_tau_s_per_iq.png", "theta2_per_iq.png"]
    for path in (tmp_path / "figs").iterdir():
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("argv, problem", [
    (["--frf", "x.csv", "--param", "controller.Ts=1e-3"], "only plant parameters"),
    (["--frf", "x.csv", "--param", "plant.J1=0.05"], "only plant.K"),
    (["--frf", "x.csv", "--noise", "0.05"], "only to --synthetic"),
    (["--frf", "x.csv", "--runner", "core"], "--runner applies only to --synthetic"),
    (["--synthetic", "--noise", "-1"], "--noise"),
    (["--synthetic", "--count", "3"], "--count"),
    (["--synthetic", "--amplitudes", "5,x"], "amplitude"),
    (["--synthetic", "--step", "0.01"], "too coarse"),
    (["--synthetic", "--km", "0"], "--km"),
    (["--synthetic", "--param", "plant.K=-3"], "K"),
    (["--synthetic", "--param", "plant.tau_h=1"], "--param: plant 'tau_h' is an input, not a parameter"),
    (["--frf", "x.csv", "--synthetic"], "not allowed"),
])
def test_cli_usage_errors(capsys, argv, problem):
    status, out, err = run_cli(capsys, *argv)
    assert status == 2
    assert problem in err and out == ""


def test_usage_error_is_what_readers_raise(tmp_path):
    path = write_csv(tmp_path / "bad.csv", ("freq_hz",), [(1.0,)])
    with pytest.raises(UsageError):
        sysid.read_frf_csv(path)


def test_the_master_sysid_scenario_equals_the_core_runner(fmu_paths):
    """The sysid experiment as a co-simulation (signal source 'rig' -> plant FMU) gives the core's series."""
    from cosim.studies.sysid import CoreSineRunner, MasterSineRunner

    reference = CoreSineRunner()(4.0, 7.0, 1.0, 2e-4)
    for runner in (MasterSineRunner(), MasterSineRunner(fmu_paths["plant"])):
        series = runner(4.0, 7.0, 1.0, 2e-4)
        for expected, found in zip(reference, series):
            assert len(found) == len(expected) == 5001
            np.testing.assert_allclose(found, expected, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("runner", [None, "fmu", "core"])
def test_identify_cli_recovers_eq14_with_1_percent_noise(fmu_paths, capsys, runner):
    """By default the master's sysid scenario on the plant FMU, with 1 % noise (6.4)."""
    from cosim.cli.main import main

    extra = [] if runner is None else ["--runner", runner]
    assert main(["identify", "--synthetic", "--count", "8", "--noise", "0.01", "--json", *extra]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["input"]["runner"] == (runner or "master")
    for name, truth in (("J1", 0.044), ("C1", 0.25), ("J2", 0.11), ("C2", 1.35)):
        assert abs(result[name] / truth - 1) < 0.02, (name, result[name])


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_an_interrupted_identification_exits_130_not_as_a_failed_sine_test(signum, tmp_path):
    # It said "error: RuntimeError: sine test at 7.17 Hz stopped: interrupted ..." with status 1.
    import subprocess
    import sys
    import time

    program = ("import sys, time\nfrom cosim.master import fixed_step as master\n_take = master.Master._take_steps\n"
               "def slower(*a, **k):\n    time.sleep(0.2)\n    return _take(*a, **k)\n"
               "master.Master._take_steps = slower\nfrom cosim.cli.main import main\n"
               "sys.exit(main(['identify', '--synthetic']))\n")
    process = subprocess.Popen([sys.executable, "-c", program], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, cwd=tmp_path)
    try:
        time.sleep(2.0)
        process.send_signal(signum)
        _, err = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 130, err
    assert err.strip().splitlines()[-1] == "eps-cosim: interrupted"


@pytest.mark.parametrize("option, value, text", [
    ("--settle", "1e308", "--settle '1e308' must be <= 1000 s"),  # an OverflowError
    ("--step", "1e-300", "--step '1e-300' must be >= 1e-06 s"),  # "Maximum allowed size exceeded"
    ("--amplitudes", "1e308", "amplitude '1e308' must be <= 1000 N.m"),  # "no response at 1 Hz (i_q nan A)"
])
def test_identify_options_beyond_any_sine_test_are_usage_errors(capsys, option, value, text):
    from helpers import usage_error

    line = usage_error(capsys, ["identify", "--synthetic", "--runner", "core", "--count", "5", option, value])
    assert text in line, line
