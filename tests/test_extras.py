"""The core runs without the optional extras; what needs one names the command that installs it."""

import subprocess
import sys
import textwrap

import pytest

from cosim.base.extras import MissingExtra, require

# Run the CLI in a child whose imports of the given packages fail, as if they were not installed.
_BLOCKED_CLI = textwrap.dedent("""
    import sys

    class Blocker:
        def find_spec(self, name, path=None, target=None):
            if name.partition(".")[0] in BLOCKED:
                raise ModuleNotFoundError(f"No module named {name!r}", name=name)
            return None

    BLOCKED = set(sys.argv[1].split(","))
    sys.meta_path.insert(0, Blocker())
    from cosim.cli.main import main
    status = main(sys.argv[2:])
    print("loaded:", ",".join(sorted(m for m in BLOCKED if m in sys.modules)))
    sys.exit(status)
""")


def _cli_without(packages, *argv):
    return subprocess.run([sys.executable, "-c", _BLOCKED_CLI, ",".join(packages), *map(str, argv)],
                          capture_output=True, text=True, timeout=600)


def test_run_works_without_dask_and_distributed(tmp_path):
    done = _cli_without(["dask", "distributed"], "run", "parking", "--cores", "--stop-time", "0.1",
                        "--out", tmp_path / "out", "--quiet")
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr
    assert done.stdout.rstrip().endswith("loaded:")
    assert (tmp_path / "out" / "summary.json").is_file()


def test_a_local_sweep_runs_without_dask_and_distributed(tmp_path):
    done = _cli_without(["dask", "distributed"], "sweep", "--controller", "4", "--samples", "2",
                        "--spread", "plant.J1=10%", "--out", tmp_path / "sweep", "--quiet", "--no-plot",
                        "--workers", "2")
    assert done.returncode == 0, done.stderr
    assert done.stdout.rstrip().endswith("loaded:")
    assert (tmp_path / "sweep" / "samples.csv").read_text().count("\n") == 3


def test_sweep_on_a_scheduler_without_dask_names_the_sweep_extra_in_one_line(tmp_path):
    done = _cli_without(["dask", "distributed"], "sweep", "--controller", "4", "--samples", "2",
                        "--spread", "plant.J1=10%", "--scheduler", "tcp://127.0.0.1:8786", "--out", tmp_path / "sweep", "--quiet")
    assert done.returncode == 1
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert "need dask and distributed, which are not installed: pip install 'eps-cosim[sweep]'" in lines[0]
    assert not (tmp_path / "sweep" / "samples.csv").exists()


def test_run_without_matplotlib_writes_no_figure_and_warns_once(tmp_path):
    import json

    done = _cli_without(["matplotlib"], "run", "parking", "--cores", "--stop-time", "0.1",
                        "--out", tmp_path / "out", "--quiet", "--json")
    assert done.returncode == 0, done.stderr
    assert done.stderr.strip().splitlines() == [
        "eps-cosim: warning: no tau_s.png: figures need matplotlib, which is not installed: "
        "pip install 'eps-cosim[plots]'"]
    summary = json.loads(done.stdout.splitlines()[0])
    assert summary["status"] == "completed" and summary["plot"] is None
    assert summary["vibration_index"] is None or summary["vibration_index"] >= 0
    assert (tmp_path / "out" / "result.csv").is_file() and not (tmp_path / "out" / "tau_s.png").exists()


def test_plotting_commands_without_matplotlib_name_the_plots_extra(tmp_path):
    for argv in (["analyze", "--controller", "4", "--plot", tmp_path / "bode"],
                 ["sweep", "--samples", "2", "--spread", "plant.J1=0.1", "--out", tmp_path / "sweep", "--quiet"]):
        done = _cli_without(["matplotlib"], *argv)
        assert done.returncode == 1, (argv, done.stderr)
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1, done.stderr
        assert "need matplotlib, which is not installed: pip install 'eps-cosim[plots]'" in lines[0], lines


def test_require_names_pip_install_for_a_missing_optional_package(monkeypatch):
    monkeypatch.setitem(sys.modules, "pandas", None)  # import pandas fails
    with pytest.raises(MissingExtra, match=r"^tables need pandas, which is not installed: pip install pandas$"):
        require("pandas", "tables")


def test_require_lets_a_missing_non_optional_module_through():
    with pytest.raises(ModuleNotFoundError) as caught:
        require("no_such_module_of_eps_cosim", "this")
    assert not isinstance(caught.value, MissingExtra)


def test_installed_finds_modules_without_importing_them():
    from cosim.base.extras import installed

    assert installed("json") and installed("json", "csv")
    assert not installed("no_such_module_eps_cosim") and not installed("json", "no_such_module_eps_cosim")
    assert not installed("math.no_such")  # math is no package: find_spec raises, installed says False
    done = subprocess.run([sys.executable, "-c", "import sys; from cosim.base.extras import installed; "
                           "print(installed('wave'), 'wave' in sys.modules)"], capture_output=True, text=True,
                          timeout=60)
    assert done.stdout == "True False\n", done.stderr
