"""Progress displays (cosim/base/progress.py and its users): tqdm on stderr, a clean line after an interruption."""

import io
import sys

import pytest

from cosim.base import progress as progress_module
from cosim.base.paper import TABLE_IV
from cosim.studies import sweep
from cosim.studies.sweep import SweepSpec, run_sweep


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def _terminal(monkeypatch):
    """stderr as a terminal, and bars drawn at once (no delay) so a short test sees them.

    Called in the test itself: pytest sets its own sys.stderr after the fixtures are set up.
    """
    stream = _Terminal()
    monkeypatch.setattr(sys, "stderr", stream)
    real = progress_module.bar
    monkeypatch.setattr(progress_module, "bar", lambda *args, **kwargs: real(
        *args, **{**kwargs, "delay": 0, "mininterval": 0}))
    return stream


def _check_clean(text):
    """The bar's line ends before the next line, and every redraw covers the one before it."""
    assert text.endswith("\nnext line\n"), repr(text[-200:])
    bar_line = text[:-len("next line\n")].rstrip("\n").split("\n")[-1]
    draws = [part for part in bar_line.split("\r") if part]
    assert draws, repr(text)
    for before, after in zip(draws, draws[1:]):
        assert len(after) >= len(before.rstrip()), (before, after)  # no tail of a longer draw is left


def test_an_interrupted_sweep_leaves_its_bar_line_ended(tmp_path, monkeypatch):
    terminal = _terminal(monkeypatch)
    real = sweep.evaluate.evaluate_samples
    calls = {"n": 0}

    def interrupted(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(sweep.execution, "evaluate_samples", interrupted)
    spec = SweepSpec.create(TABLE_IV[4], {"plant.J1": 0.1}, samples=40, seed=1)
    result = run_sweep(spec, tmp_path / "s", plots=False, in_process=True)
    print("next line", file=sys.stderr)
    assert result.status == "interrupted" and result.computed == 3
    text = terminal.getvalue()
    assert "3/40" in text
    _check_clean(text)


def test_an_interrupted_run_leaves_its_bar_line_ended(tmp_path, monkeypatch):
    terminal = _terminal(monkeypatch)
    from cosim.scenarios import runner as scenarios

    real_call = scenarios.ProgressBar.__call__

    def interrupting(self, fraction):
        real_call(self, fraction)
        if fraction > 0.2:
            raise KeyboardInterrupt

    monkeypatch.setattr(scenarios.ProgressBar, "__call__", interrupting)
    with pytest.raises(KeyboardInterrupt):
        scenarios.run_scenario("parking", controller=4, quiet=False, stop_time=0.5)
    print("next line", file=sys.stderr)
    text = terminal.getvalue()
    assert "parking 4" in text
    _check_clean(text)


def test_off_a_terminal_progress_is_a_line_every_few_seconds_and_quiet_silences_it(monkeypatch):
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    with progress_module.bar(10, "x") as shown:  # quicker than PERIOD: no line
        shown.update(5)
    assert sys.stderr.getvalue() == ""
    progress_module.note("stage one")  # a stage's start is said at once
    assert sys.stderr.getvalue() == "stage one\n"
    monkeypatch.setattr(progress_module, "PERIOD", 0.0)
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    with progress_module.bar(10, "x", unit="cars") as shown:
        shown.update(5)
        shown.update(5)
    assert sys.stderr.getvalue() == "eps-cosim: x: 5/10 cars\neps-cosim: x: 10/10 cars\n"
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    with progress_module.bar(1000, "parking 4") as shown:  # a run's bar: a fraction of its steps
        shown.update(250)
    assert sys.stderr.getvalue() == "eps-cosim: parking 4: 25 %\n"
    for stream in (io.StringIO(), _Terminal()):
        monkeypatch.setattr(sys, "stderr", stream)
        with progress_module.bar(10, "x", quiet=True) as shown:
            shown.update(5)
        progress_module.note("hidden", quiet=True)
        assert sys.stderr.getvalue() == ""


_PIPED = "from cosim.base import progress; progress.PERIOD = 0.0\nfrom cosim.cli.main import main\nimport sys\nsys.exit(main(sys.argv[1:]))"


@pytest.mark.parametrize("command", [["design", "--maxiter", "15", "--popsize", "8"],
                                     ["identify", "--synthetic", "--runner", "core", "--count", "5"],
                                     ["sweep", "--controller", "4", "--spread", "plant.J1=10%", "--samples", "3",
                                      "--cosim", "--stop-time", "0.02", "--workers", "1", "--fresh"]],
                         ids=["design", "identify", "sweep"])
def test_long_commands_say_how_far_they_are_on_a_pipe_and_nothing_with_quiet(command, tmp_path):
    import subprocess

    if command[0] == "sweep":
        command = [*command, "--out", str(tmp_path / "sweep"), "--no-plot"]
    said = subprocess.run([sys.executable, "-c", _PIPED, *command], capture_output=True, text=True, timeout=300)
    assert said.returncode == 0, said.stderr
    lines = said.stderr.splitlines()
    unit = {"design": "generations", "identify": "sines", "sweep": "car"}[command[0]]
    assert lines and all(line.startswith(f"eps-cosim: {command[0]}") and line.endswith(unit) for line in lines), lines
    if command[0] == "identify":  # every sine counted (design's search may converge before its last generation)
        assert lines[-1] == "eps-cosim: identify --synthetic: 15/15 sines"
    if command[0] == "sweep":
        assert lines == [f"eps-cosim: sweep: {n}/3 car" for n in (1, 2, 3)]
    quiet = subprocess.run([sys.executable, "-c", _PIPED, *command, "--quiet"], capture_output=True, text=True,
                           timeout=300)
    assert quiet.returncode == 0 and quiet.stderr == "", quiet.stderr


def test_identify_s_sine_counter_ends_its_line_when_closed_early(monkeypatch):
    from cosim.cli.commands.identify import _Progress

    terminal = _terminal(monkeypatch)
    shown = _Progress()
    shown(1, 12)
    shown(2, 12)
    shown.close()  # what the command's finally does on Ctrl-C
    print("next line", file=sys.stderr)
    text = terminal.getvalue()
    assert "2/12" in text
    _check_clean(text)


def test_reproduce_step_lines_go_through_tqdm_above_a_bar(monkeypatch):
    from cosim.studies.reproduce import print_progress

    terminal = _terminal(monkeypatch)
    with progress_module.bar(4, "parking 4") as shown:
        shown.update(1)
        print_progress("Table IV: margins and ||T_zw||")
        shown.update(1)
    lines = terminal.getvalue().split("\n")
    step = [line for line in lines if "Table IV: margins" in line]
    assert len(step) == 1
    *before, shown_text = step[0].split("\r")
    assert shown_text.startswith("[") and " s] Table IV" in shown_text
    assert before[-1].strip() == ""  # the bar was wiped before the line was written, not left under it


def test_a_quiet_command_does_not_import_tqdm():
    import subprocess

    program = ("import sys\nfrom cosim.base.progress import bar\nwith bar(10, 'x', initial=2, quiet=True) as shown:\n"
               "    shown.update(3)\nprint('tqdm' in sys.modules, shown.n)\n")
    done = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, timeout=60)
    assert done.stdout == "False 2\n", done.stderr  # n stays at initial, as a disabled tqdm bar's does
