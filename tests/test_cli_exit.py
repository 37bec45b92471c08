"""The program's quick exit (cosim.cli.main.entry): all output and atexit work done, the status kept."""

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from cosim.cli.main import main

ROOT = Path(__file__).resolve().parent.parent

# A process as the console script runs it, with an atexit handler and, on request, a late thread.
_PROGRAM = r"""
import atexit, sys, threading, time
atexit.register(lambda: print("atexit handler ran", file=sys.stderr))
if sys.argv[1] == "blas":
    import os
    atexit.register(lambda: print("OPENBLAS_NUM_THREADS", os.environ.get("OPENBLAS_NUM_THREADS"), file=sys.stderr))
if sys.argv[1] == "thread":
    def late():
        time.sleep(0.3)
        print("thread finished", file=sys.stderr)
    threading.Thread(target=late).start()
sys.argv = ["eps-cosim"] + sys.argv[2:]
from cosim.cli.main import entry
entry()
print("never printed")
"""


def _program(*argv, env=None):
    return subprocess.run([sys.executable, "-c", _PROGRAM, *argv], capture_output=True, text=True, cwd=ROOT,
                          timeout=120, env=env)


def test_the_program_prints_everything_and_runs_atexit_handlers_before_its_quick_exit(capsys):
    main(["scenarios"])
    expected = capsys.readouterr().out
    done = _program("-", "scenarios")
    assert done.returncode == 0
    assert done.stdout == expected  # every byte, through a pipe (block-buffered)
    assert done.stderr == "atexit handler ran\n"


def test_the_quick_exit_keeps_the_exit_status_and_the_error_line():
    done = _program("-", "run", "no-such-scenario")
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.startswith("eps-cosim: error:") and "no-such-scenario" in done.stderr
    assert done.stderr.endswith("atexit handler ran\n")


def test_a_thread_still_running_is_waited_for_as_by_a_normal_exit():
    done = _program("thread", "scenarios")
    assert done.returncode == 0
    assert "thread finished" in done.stderr and "atexit handler ran" in done.stderr
    assert "never printed" not in done.stdout


def test_python_m_cosim_exits_the_same_way():
    done = subprocess.run([sys.executable, "-m", "cosim", "run", "no-such-scenario"], capture_output=True,
                          text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 2 and done.stderr.startswith("eps-cosim: error:")


@pytest.mark.parametrize("given, expected", [({}, "1"), ({"OPENBLAS_NUM_THREADS": "4"}, "4"),
                                             ({"OMP_NUM_THREADS": "3"}, "None")])
def test_openblas_runs_on_one_thread_unless_the_user_says_otherwise(given, expected):
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS",
                                                              "OMP_NUM_THREADS")}
    done = _program("blas", "scenarios", env={**env, **given})
    assert done.returncode == 0 and f"OPENBLAS_NUM_THREADS {expected}\n" in done.stderr


def test_the_quick_exit_with_standard_error_closed_still_succeeds(capsys):
    main(["scenarios"])
    expected = capsys.readouterr().out
    # sys.stderr is None in a program started with descriptor 2 closed; its atexit print goes to stdout
    done = subprocess.run(["sh", "-c", 'exec "$0" -c "$1" - scenarios 2>&-', sys.executable, _PROGRAM],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 0
    assert done.stdout == expected + "atexit handler ran\n"


@pytest.mark.parametrize("command", [["run", "parking", "--stop-time", "0.3"],
                                     ["sweep", "--controller", "4", "--samples", "4", "--spread", "plant.J1=10%"]],
                         ids=["run", "sweep"])
@pytest.mark.parametrize("how, status, message", [
    ("| true", 0, ""),  # the reader went away: nothing to report, the results written all the same
    (">/dev/full", 1, "eps-cosim: error: cannot write the summary to standard output: No space left on device"),
    ("2>&-", 0, None),  # no standard error: no progress bar, no crash
], ids=["reader-gone", "disk-full", "stderr-closed"])
def test_the_results_are_written_whatever_became_of_standard_output_or_error(tmp_path, command, how, status,
                                                                             message):
    out = tmp_path / "out"
    line = " ".join([f'"{sys.executable}"', "-m", "cosim", *command, "--out", f'"{out}"'])
    # The status of the command itself, not of `true`: bash's PIPESTATUS.
    script = f"{line} {how}; echo \"status ${{PIPESTATUS[0]}}\" 1>&2" if how != "2>&-" else f"{line} {how}"
    done = subprocess.run(["bash", "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=300)
    if how == "2>&-":
        assert done.returncode == status, done.stdout
    else:
        assert done.stderr.splitlines()[-1] == f"status {status}", done.stderr
        if message:
            assert message in done.stderr
    names = sorted(path.name for path in out.iterdir())
    expected = (["result.csv", "result.units.csv", "summary.json", "tau_s.png"] if command[0] == "run"
                else ["hist_gm.png", "hist_hinf.png", "hist_pm.png", "samples.csv", "summary.json", "sweep.json"])
    assert names == expected


def test_a_ctrl_c_while_the_program_imports_numpy_is_one_line_not_a_traceback():
    # Ctrl-C 0.05 s after the start landed in the import of numpy made for the figure process.
    program = r"""
import sys
class Interrupt:
    def find_spec(self, name, path=None, target=None):
        if name == "numpy":
            raise KeyboardInterrupt
sys.meta_path.insert(0, Interrupt())
sys.argv = ["eps-cosim", "run", "parking"]
from cosim.cli.main import entry
entry()
"""
    done = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 130
    assert done.stderr == "eps-cosim: interrupted\n"


@pytest.mark.parametrize("module", ["cosim.base.errors", "cosim.cli.main", "numpy", "cosim.cli.commands.run", "fmpy", "cosim.hosting.fmi_stage"])
def test_a_ctrl_c_at_any_import_of_the_program_is_one_line_and_exit_130(module):
    # As the console script starts: Ctrl-C in the first 0.3-2.7 s of a run landed in an import and
    # printed a traceback; each import the program makes stands for a moment of that.
    program = r"""
import sys
MODULE = sys.argv[1]
class Interrupt:
    def find_spec(self, name, path=None, target=None):
        if name == MODULE:
            raise KeyboardInterrupt
sys.meta_path.insert(0, Interrupt())
sys.argv = ["eps-cosim", "run", "parking", "--no-plot", "--stop-time", "0.01", "--out", sys.argv[2]]
from cosim.cli.launch import entry
entry()
"""
    with tempfile.TemporaryDirectory() as folder:
        done = subprocess.run([sys.executable, "-c", program, module, os.path.join(folder, "out")],
                              capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert (done.returncode, done.stderr) == (130, "eps-cosim: interrupted\n")


@pytest.mark.parametrize("command", [["run", "parking"], ["sweep", "--controller", "4", "--spread", "plant.J1=10%"],
                                     ["reproduce", "--quick"], ["build"]], ids=["run", "sweep", "reproduce", "build"])
def test_an_empty_out_is_a_usage_error_not_the_current_folder(capsys, command):
    from helpers import usage_error

    assert usage_error(capsys, command + ["--out", ""]) == "eps-cosim: error: --out '' names no folder; give a folder"
