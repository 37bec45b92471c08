"""The figure process: the same figures as in-process, drawn here when the child cannot, no child left."""

import json
import os
import signal
import sys
from pathlib import Path

import numpy as np
import pytest

import cosim.scenarios.figure_worker as figure_worker
from cosim.cli.main import main
from cosim.scenarios.figure_worker import FigureWorker
from cosim.scenarios.plots import plot_run

pytest.importorskip("matplotlib")


def _preview(n=500):
    data = np.zeros(n, dtype=[("time", "f8"), ("plant.tau_s", "f8"), ("plant.theta_1", "f8"),
                              ("driver.theta_ref", "f8")])
    data["time"] = np.linspace(0.0, 1.0, n)
    data["plant.tau_s"] = np.sin(40.0 * data["time"])
    data["plant.theta_1"] = data["driver.theta_ref"] = 0.3 * data["time"]
    return data


@pytest.fixture(params=["forked", "spawned"])
def child(request, monkeypatch):
    """The figure process forked from this one, or a new interpreter: each test runs with both."""
    forked = request.param == "forked"
    if forked and not sys.platform.startswith("linux"):
        pytest.skip("the figure process is forked on Linux only")
    monkeypatch.setattr(figure_worker, "_can_fork", lambda: forked)
    return request.param


def test_the_figure_process_draws_the_same_png_as_this_process(child, tmp_path):
    here, there = tmp_path / "here.png", tmp_path / "there.png"
    plot_run(_preview(), here, "a title")
    with FigureWorker() as worker:
        assert worker.draw("cosim.scenarios.plots", "plot_run", _preview(), there, "a title") == there
        assert not worker.broken
        assert worker.draw("cosim.scenarios.plots", "plot_run", _preview(), there, "a title") == there  # and again
    assert worker.process.returncode == 0
    assert there.read_bytes() == here.read_bytes()


def _shaped(instance="plant", command=True, wheel=True, scale=1.0, n=500, last=None):
    fields = [("time", "f8"), (f"{instance}.tau_s", "f8")]
    fields += [(f"{instance}.theta_1", "f8")] if wheel else []
    fields += [("driver.theta_ref", "f8")] if command else []
    data = np.zeros(n, dtype=fields)
    data["time"] = np.linspace(0.0, 1.0, n)
    data[f"{instance}.tau_s"] = scale * np.sin(40.0 * data["time"])
    if wheel:
        data[f"{instance}.theta_1"] = 0.3 * scale * data["time"]
    if command:
        data["driver.theta_ref"] = 0.3 * data["time"]
    if last is not None:  # a diverged run's last row
        data[f"{instance}.tau_s"][-1] = last
    return data


@pytest.mark.parametrize("instance, data", [
    ("plant", _shaped()), ("system", _shaped("system")), ("plant", _shaped(scale=1e7)),  # an offset text
    ("plant", _shaped(scale=1e-6)), ("plant", _shaped(n=2)), ("plant", _shaped(command=False)),
    ("plant", _shaped(wheel=False, command=False)), ("plant", _shaped(last=float("nan"))),
    ("plant", _shaped(last=float("-inf")))], ids=["plant", "system", "huge", "tiny", "two-points", "no-command",
                                                  "torque-only", "nan", "infinite"])
def test_a_figure_made_ahead_draws_the_same_png_as_one_made_from_scratch(tmp_path, instance, data):
    import cosim.scenarios.plots as plots

    plot_run(data, tmp_path / "scratch.png", "a title", instance)
    plots.prepare_run(instance)
    plot_run(data, tmp_path / "ahead.png", "a title", instance)
    shape = (instance, "driver.theta_ref" in data.dtype.names, f"{instance}.theta_1" in data.dtype.names)
    assert ((instance, True, True) in plots._PREPARED) == (shape != (instance, True, True))  # used once, if it fits
    plots._PREPARED.clear()
    assert (tmp_path / "ahead.png").read_bytes() == (tmp_path / "scratch.png").read_bytes()


@pytest.mark.parametrize("instance, data", [("plant", _shaped()), ("system", _shaped("system")),
                                            ("plant", _shaped(wheel=False, command=False))],
                         ids=["plant", "system", "torque-only"])
def test_the_run_png_has_the_pixels_text_and_resolution_savefig_writes_without_its_opaque_alpha(tmp_path, instance,
                                                                                                  data):
    from PIL import Image

    import cosim.scenarios.plots as plots

    plot_run(data, tmp_path / "run.png", "a title", instance)
    names = data.dtype.names
    figure, axes, lines = plots._run_figure(instance, "driver.theta_ref" in names, f"{instance}.theta_1" in names)
    plots._fill(axes, lines, data, "a title", instance)
    figure.savefig(tmp_path / "savefig.png", dpi=plots._DPI)
    ours, theirs = Image.open(tmp_path / "run.png"), Image.open(tmp_path / "savefig.png")
    assert ours.mode == "RGB" and theirs.mode == "RGBA" and ours.info == theirs.info
    theirs = np.asarray(theirs)
    assert (theirs[..., 3] == 255).all()
    np.testing.assert_array_equal(np.asarray(ours), theirs[..., :3])


def test_the_figure_process_imports_matplotlib_without_its_property_lists_and_puts_kwdoc_back():
    from helpers import words_printed_by

    # A new interpreter: in this one matplotlib is imported already. The spawned child's PNGs,
    # compared with this process's above, are those of this import.
    program = ("import inspect, cosim.scenarios.figure_worker as w; w._import_matplotlib(); "
               "import matplotlib.artist as a, matplotlib.lines as l; "
               "print(a.kwdoc is w._no_property_list, 'antialiased' in l.Line2D.set.__doc__, "
               "'linewidth' in inspect.signature(l.Line2D.set).parameters, 'antialiased' in a.kwdoc(l.Line2D))")
    # kwdoc is matplotlib's again and works; the docstrings made during the import have no list;
    # the signatures of the set methods (which matplotlib makes at the same time) are whole.
    assert words_printed_by(program) == ["False", "False", "True", "True"]


def test_the_figure_process_makes_the_run_figure_ahead_and_draws_the_same_png(child, tmp_path):
    here, there = tmp_path / "here.png", tmp_path / "there.png"
    plot_run(_preview(), here, "a title")
    with FigureWorker(("cosim.scenarios.plots", "prepare_run", ["plant"])) as worker:
        assert worker.draw("cosim.scenarios.plots", "plot_run", _preview(), there, "a title") == there
        assert not worker.broken
    assert there.read_bytes() == here.read_bytes()


def test_a_file_the_child_cannot_write_is_an_oserror_here(child, tmp_path):
    with FigureWorker() as worker:
        with pytest.raises(OSError) as raised:
            worker.draw("cosim.scenarios.plots", "plot_run", _preview(), tmp_path / "missing" / "x.png", "t")
        assert raised.value.errno is not None and "No such file" in str(raised.value)
        assert not worker.broken


def test_a_child_that_died_or_failed_leaves_the_figure_to_this_process(child, tmp_path):
    worker = FigureWorker()
    worker.process.kill()
    worker.process.wait()
    path = worker.draw("cosim.scenarios.plots", "plot_run", _preview(), tmp_path / "a.png", "t")
    assert worker.broken and path.stat().st_size > 1000
    worker.close()
    with FigureWorker() as worker:  # an error that is not about the file: drawn here, where it shows as it is
        with pytest.raises(ValueError, match="no field"):
            worker.draw("cosim.scenarios.plots", "plot_run", np.zeros(3, dtype=[("time", "f8")]), tmp_path / "b.png", "t")
        assert worker.broken


def test_the_child_ignores_ctrl_c_and_ends_when_its_parent_closes_it(child, tmp_path):
    worker = FigureWorker()
    assert os.getsid(worker.process.pid) != os.getsid(0)  # a terminal's Ctrl-C does not reach it
    assert worker.draw("cosim.scenarios.plots", "plot_run", _preview(), tmp_path / "a.png", "t")
    worker.process.send_signal(signal.SIGINT)  # nor does one sent to it
    assert worker.draw("cosim.scenarios.plots", "plot_run", _preview(), tmp_path / "a.png", "t") and not worker.broken
    worker.close()
    assert worker.process.returncode == 0
    unused = FigureWorker()
    unused.discard()
    assert unused.process.returncode is not None


@pytest.fixture()
def started(monkeypatch):
    """Figure processes on (EPS_COSIM_FIGURE_PROCESS=1); the list of what each figure_worker.start gave."""
    monkeypatch.setenv("EPS_COSIM_FIGURE_PROCESS", "1")
    workers = []
    original = figure_worker.start

    def start(*prepare):
        workers.append(original(*prepare))
        return workers[-1]

    monkeypatch.setattr(figure_worker, "start", start)
    return workers


def test_a_run_draws_its_figure_in_the_child_and_leaves_no_process(child, started, tmp_path, monkeypatch, capsys):
    here, original_plot = os.getpid(), plot_run

    def not_here(*args):  # the child may be forked from this process, with this patch
        if os.getpid() == here:
            raise AssertionError("the figure was drawn in this process")
        return original_plot(*args)

    with monkeypatch.context() as patched:
        patched.setattr("cosim.scenarios.plots.plot_run", not_here)
        out = tmp_path / "child"
        assert main(["run", "parking", "--cores", "--stop-time", "0.3", "--quiet", "--out", str(out)]) == 0
    (worker,) = started
    assert worker is not None and not worker.broken and worker.process.returncode is not None
    monkeypatch.setenv("EPS_COSIM_FIGURE_PROCESS", "0")
    here = tmp_path / "here"
    assert main(["run", "parking", "--cores", "--stop-time", "0.3", "--quiet", "--out", str(here)]) == 0
    assert started[1] is None
    assert (out / "tau_s.png").read_bytes() == (here / "tau_s.png").read_bytes()
    capsys.readouterr()


def test_no_figure_process_for_a_run_without_a_figure_or_a_usage_error(started, tmp_path, capsys):
    assert main(["run", "parking", "--cores", "--stop-time", "0.1", "--no-plot", "--quiet",
                 "--out", str(tmp_path / "o")]) == 0
    assert started == []
    assert main(["run", "parking", "--cores", "--step", "-1", "--out", str(tmp_path / "p")]) == 2
    assert len(started) == 1 and started[0].process.returncode is not None  # started, then stopped
    capsys.readouterr()


def test_a_sweep_draws_its_plots_in_the_child_the_same_as_here(child, tmp_path, monkeypatch, capsys):
    arguments = ["sweep", "--controller", "4", "--spread", "plant.J1=10%", "--samples", "6", "--seed", "1",
                 "--workers", "1", "--quiet"]
    monkeypatch.setenv("EPS_COSIM_FIGURE_PROCESS", "1")

    def not_here(*args):
        raise AssertionError("the plots were drawn in this process")

    with monkeypatch.context() as patched:
        patched.setattr("cosim.studies.sweep.execution.plot_sweep", not_here)
        assert main(arguments + ["--out", str(tmp_path / "child")]) == 0
    monkeypatch.setenv("EPS_COSIM_FIGURE_PROCESS", "0")
    assert main(arguments + ["--out", str(tmp_path / "here")]) == 0
    for name in ("hist_pm", "hist_gm", "hist_hinf"):
        assert (tmp_path / "child" / f"{name}.png").read_bytes() == (tmp_path / "here" / f"{name}.png").read_bytes()
    assert "hist_pm.png" in capsys.readouterr().out


@pytest.mark.parametrize("argv, ahead", [
    (["run", "parking", "--controller", "4"], ("run", False)),
    (["run", "parking", "--system", "--out=o"], ("run", True)),
    (["sweep", "--samples", "3"], ("sweep", False)),
    (["run", "parking", "--no-plot"], None),
    (["run", "--ssp=x.ssp"], None),
    (["sweep", "-h"], None),
    (["run", "--help"], None),
    (["analyze", "--controller", "4"], None),
    ([], None),
    (["run", "parking", "--", "--no-plot"], ("run", False)),
])
def test_the_program_starts_the_figure_process_ahead_only_for_a_run_or_sweep_with_figures(argv, ahead):
    from cosim.cli.main import _figures_ahead

    assert _figures_ahead(argv) == ahead


def test_a_figure_process_started_ahead_is_the_one_the_run_takes_or_is_ended(child, started, tmp_path, monkeypatch,
                                                                              capsys):
    arguments = ["run", "parking", "--cores", "--stop-time", "0.2", "--quiet"]
    figure_worker.start_ahead("run")
    assert main([*arguments, "--out", str(tmp_path / "ahead")]) == 0
    (worker,) = started  # the run started none of its own
    assert worker.process.returncode is not None and figure_worker._AHEAD is None
    # A figure of another shape than the one made ahead (EpsSystem's) is drawn by it all the same.
    figure_worker.start_ahead("run", system=False)
    assert main([*arguments, "--system", "--out", str(tmp_path / "system")]) == 0
    assert len(started) == 2 and (tmp_path / "system" / "tau_s.png").is_file()
    # A command that takes none leaves it to discard_ahead.
    figure_worker.start_ahead("run")
    assert main([*arguments, "--no-plot", "--out", str(tmp_path / "none")]) == 0
    assert figure_worker._AHEAD is not None and started[2].process.returncode is None
    figure_worker.discard_ahead()
    assert figure_worker._AHEAD is None and started[2].process.returncode is not None
    monkeypatch.setenv("EPS_COSIM_FIGURE_PROCESS", "0")
    assert main([*arguments, "--out", str(tmp_path / "here")]) == 0
    assert (tmp_path / "ahead" / "tau_s.png").read_bytes() == (tmp_path / "here" / "tau_s.png").read_bytes()
    capsys.readouterr()


_AHEAD_PROGRAM = r"""
import os, sys
import cosim.scenarios.figure_worker as figure_worker
from cosim.cli.main import entry

original = figure_worker.start

def start(prepare=None):
    worker = original(prepare)
    print("started", "numpy" in sys.modules, "cosim.scenarios.runner" in sys.modules or "fmpy" in sys.modules,
          worker.process.pid, file=sys.stderr, flush=True)
    return worker

discard = figure_worker.FigureWorker.discard

def discarded(self):
    print("discarded", self.process.pid, file=sys.stderr, flush=True)
    discard(self)

figure_worker.start = start
figure_worker.FigureWorker.discard = discarded
import atexit
atexit.register(lambda: print("matplotlib here", "matplotlib" in sys.modules, file=sys.stderr, flush=True))
sys.argv = ["eps-cosim", *sys.argv[1:]]
entry()
"""


def test_the_program_forks_a_runs_figure_process_before_importing_the_command_leaves_matplotlib_to_it_and_ends_an_unused_one(tmp_path):
    import subprocess
    import time

    env = {**os.environ, "EPS_COSIM_FIGURE_PROCESS": "1"}
    out = tmp_path / "o"
    done = subprocess.run([sys.executable, "-c", _AHEAD_PROGRAM, "run", "parking", "--cores", "--stop-time", "0.1",
                           "--quiet", "--out", str(out)], capture_output=True, text=True, timeout=120, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    (line,) = [text for text in done.stderr.splitlines() if text.startswith("started")]
    # Forked with numpy, before the command and fmpy were imported here: one process, taken by the run.
    assert line.split()[1:3] == ["True", "False"]
    assert (out / "tau_s.png").is_file()
    # The figure process imports matplotlib; this one only finds it (importing it too cost 0.1 s).
    assert "matplotlib here False" in done.stderr.splitlines()
    # A usage error: the run never takes it, and the program ends it.
    done = subprocess.run([sys.executable, "-c", _AHEAD_PROGRAM, "run", "parking", "--cores", "--step", "-1",
                           "--out", str(tmp_path / "p")], capture_output=True, text=True, timeout=120, env=env)
    assert done.returncode == 2, done.stderr[-2000:]
    (line,) = [text for text in done.stderr.splitlines() if text.startswith("started")]
    pid = int(line.split()[3])
    assert f"discarded {pid}" in done.stderr  # ended by the program, not left to end by itself
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        raise AssertionError(f"the figure process {pid} outlived the program")


def test_a_ctrl_c_while_the_figure_is_drawn_keeps_the_other_results_in_place(tmp_path, monkeypatch, capsys):
    class Interrupted:
        def __init__(self, prepare=None):
            pass

        def draw(self, module, name, preview, path, *rest):
            Path(path).write_bytes(b"\x89PNG begun")  # nothing of it may stay
            raise KeyboardInterrupt

        def discard(self):
            pass

    monkeypatch.setattr(figure_worker, "start", Interrupted)
    out = tmp_path / "o"
    assert main(["run", "parking", "--cores", "--stop-time", "0.05", "--quiet", "--out", str(out)]) == 130
    assert "interrupted" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["result.csv", "result.units.csv", "summary.json"]  # no half PNG, no .partial-*
    assert json.loads((out / "summary.json").read_text())["plot"] is None


def test_a_ctrl_c_while_a_sweeps_plots_are_drawn_ends_the_drawing_and_leaves_no_part_of_a_png(tmp_path, monkeypatch,
                                                                                             capsys):
    from cosim.studies.sweep.summary import part_path

    discarded = []

    class Interrupted:
        def __init__(self, prepare=None):
            pass

        def draw_each(self, module, name, common, each):
            out = Path(common[2])
            (out / "hist_pm.png").write_bytes(b"\x89PNG whole")  # one plot done: it stays
            part_path(out / "hist_gm.png").write_bytes(b"\x89PNG begun")  # one under way: it goes
            raise KeyboardInterrupt

        def discard(self):
            discarded.append(True)

    monkeypatch.setattr(figure_worker, "start", Interrupted)
    out = tmp_path / "o"
    assert main(["sweep", "--controller", "4", "--spread", "plant.J1=10%", "--samples", "3", "--quiet",
                 "--out", str(out)]) == 130
    assert "interrupted" in capsys.readouterr().err
    assert discarded  # the drawing processes ended before the parts were removed
    assert not [p.name for p in out.iterdir() if p.name.endswith(".part")]
    assert (out / "hist_pm.png").is_file() and not (out / "hist_gm.png").exists()
    assert "hist_pm" not in json.loads((out / "summary.json").read_text())["files"]


_JOBS = '''
import os, time
def where(pause, item):
    time.sleep(pause)
    return item, os.getpid()
def nap_unless_in(pid, pause, item):
    if os.getpid() != pid:  # the drawing processes nap; the test's own process does not
        time.sleep(pause)
    return item
def fail_on(bad, item):
    if item == bad:
        raise ValueError(f"bad item {item}")
    return item
def shout(item):
    print("printed", item)
    os.write(1, b"written to descriptor 1")
    return item
def unwritable_on(bad, folder, item):
    if item == bad:
        open(os.path.join(folder, "missing", "x.png"), "wb")
    return item
'''


@pytest.fixture()
def jobs(tmp_path, monkeypatch):
    (tmp_path / "figure_jobs.py").write_text(_JOBS)
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))  # the child finds it there
    monkeypatch.syspath_prepend(str(tmp_path))  # and so does this process
    return tmp_path


def test_draw_each_gives_every_result_in_order_from_several_processes(child, jobs):
    with FigureWorker() as worker:
        found = worker.draw_each("figure_jobs", "where", (0.2,), list(range(7)))
        assert not worker.broken
        pids = {pid for _, pid in found}
        assert [item for item, _ in found] == list(range(7))
        assert worker.process.pid in pids
        cores = len(os.sched_getaffinity(0))
        # one share here, the others in processes forked from the child: up to two a core
        assert len(pids) == (1 if cores < 2 else min(7, 2 * cores))
        assert worker.draw_each("figure_jobs", "where", (0.0,), []) == []
    assert worker.process.returncode == 0


def test_draw_each_raises_a_file_error_from_any_share_and_redraws_others_here(child, jobs):
    with FigureWorker() as worker:
        with pytest.raises(OSError) as raised:
            worker.draw_each("figure_jobs", "unwritable_on", (5, str(jobs)), list(range(7)))
        assert raised.value.errno is not None and not worker.broken
        # another error, in a forked share: the child gives up, and this process shows the error as it is
        with pytest.raises(ValueError, match="bad item 3"):
            worker.draw_each("figure_jobs", "fail_on", (3,), list(range(7)))
        assert worker.broken


_FORKING_PROGRAM = r"""
import atexit, sys
atexit.register(lambda: print("atexit of the parent", flush=True))
from cosim.scenarios.figure_worker import FigureWorker
with FigureWorker(("cosim.scenarios.plots", "prepare_run", ["plant"])) as worker:
    print(type(worker.process).__name__, flush=True)
    import numpy as np
    data = np.zeros(50, dtype=[("time", "f8"), ("plant.tau_s", "f8")])
    data["time"] = np.linspace(0.0, 1.0, 50)
    worker.draw("cosim.scenarios.plots", "plot_run", data, sys.argv[1], "t")
print("broken" if worker.broken else "drawn", worker.process.returncode, flush=True)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the figure process is forked on Linux only")
def test_a_single_threaded_program_forks_its_figure_process_which_runs_none_of_its_exit_work(tmp_path):
    import subprocess

    done = subprocess.run([sys.executable, "-c", _FORKING_PROGRAM, str(tmp_path / "a.png")], capture_output=True,
                          text=True, timeout=120, cwd=Path(__file__).resolve().parent.parent)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines() == ["_Forked", "drawn 0", "atexit of the parent"]  # once: not in the child
    assert (tmp_path / "a.png").stat().st_size > 1000


def test_what_the_child_prints_reaches_neither_the_replies_nor_this_process_output(child, jobs, capfd):
    with FigureWorker() as worker:
        assert worker.draw_each("figure_jobs", "shout", (), [1, 2, 3]) == [1, 2, 3]
        assert worker.draw("figure_jobs", "shout", 4) == 4
        assert not worker.broken
    captured = capfd.readouterr()
    assert "written to descriptor 1" not in captured.out and "printed" not in captured.out
    assert "written to descriptor 1" in captured.err and "printed 4" in captured.err


_CLOSED_PROGRAM = r"""
import os, sys
from cosim.scenarios.figure_worker import FigureWorker
import numpy as np
data = np.zeros(50, dtype=[("time", "f8"), ("plant.tau_s", "f8")])
data["time"] = np.linspace(0.0, 1.0, 50)
with FigureWorker() as worker:  # its pipes may get the closed descriptor
    path = worker.draw("cosim.scenarios.plots", "plot_run", data, sys.argv[2], "t")
with open(sys.argv[1], "w") as report:
    report.write(f"{type(worker.process).__name__} {'broken' if worker.broken else 'drawn'} {path}")
"""


@pytest.mark.parametrize("closed", ["0", "1", "2"])
def test_the_figure_process_works_when_the_command_started_with_a_standard_stream_closed(tmp_path, closed):
    import subprocess

    report, png = tmp_path / "report.txt", tmp_path / "a.png"
    done = subprocess.run(["sh", "-c", f'exec "$0" -c "$1" "$2" "$3" {closed}>&-', sys.executable, _CLOSED_PROGRAM,
                           str(report), str(png)], cwd=Path(__file__).resolve().parent.parent, timeout=120)
    assert done.returncode == 0
    kind, state, path = report.read_text().split()
    assert state == "drawn" and Path(path) == png and png.stat().st_size > 1000
    assert kind == ("_Forked" if sys.platform.startswith("linux") else "Popen")


def test_a_fork_that_fails_gives_a_new_interpreter_and_leaves_no_descriptor_open(tmp_path, monkeypatch):
    monkeypatch.setattr(figure_worker, "_can_fork", lambda: True)

    def no_fork():
        raise BlockingIOError(11, "Resource temporarily unavailable")

    monkeypatch.setattr(os, "fork", no_fork)
    before = len(os.listdir("/proc/self/fd")) if os.path.isdir("/proc/self/fd") else None
    with FigureWorker() as worker:
        assert type(worker.process).__name__ == "Popen"
        assert worker.draw("cosim.scenarios.plots", "plot_run", _preview(), tmp_path / "a.png", "t") == tmp_path / "a.png"
        assert not worker.broken
    if before is not None:
        assert len(os.listdir("/proc/self/fd")) == before


@pytest.mark.skipif(not hasattr(os, "killpg"), reason="process groups are POSIX")
def test_discarding_the_child_mid_draw_ends_the_processes_it_forked_too(child, jobs):
    import threading
    import time

    worker = FigureWorker()
    group = worker.process.pid
    # the shares nap for longer than the test waits; the child gone, this process draws the
    # figures itself (as when a child dies), without a nap
    drawing = threading.Thread(target=lambda: worker.draw_each("figure_jobs", "nap_unless_in",
                                                               (os.getpid(), 60.0), [1, 2, 3]), daemon=True)
    drawing.start()
    time.sleep(1.0)  # the shares are forked and sleeping
    deadline = time.monotonic() + 10.0
    worker.discard()  # (it waited for the naps before: the shares held the reply pipe open)
    assert time.monotonic() < deadline, "discarding the figure process waited for the processes it forked"
    while True:
        try:
            os.killpg(group, 0)
        except ProcessLookupError:
            break  # no process of the child's group is left
        assert time.monotonic() < deadline, "a process the figure process forked outlived it"
        time.sleep(0.05)
    drawing.join(timeout=30.0)


def test_a_preview_s_envelope_is_drawn_along_the_trace_not_as_a_staircase():
    """Controller 1 diverged at 0.444 s of 4 s: its few wide buckets were drawn as a staircase."""
    import cosim.scenarios.plots as plots

    starts = np.linspace(0.0, 0.44, 50)
    preview = np.zeros(100, dtype=[("time", "f8"), ("plant.tau_s", "f8")])
    preview["time"] = np.repeat(starts, 2)
    falling = -10.0 * np.append(starts, 0.45)  # a bucket's max and min: its first row and the next bucket's
    preview["plant.tau_s"][0::2], preview["plant.tau_s"][1::2] = falling[1:], falling[:-1]
    figure, axes, lines = plots._run_figure("plant", False, False)
    plots._fill(axes, lines, preview, "t", "plant")
    time, values = lines["tau_s"].get_data()
    assert np.all(np.diff(time) > 0)  # no vertical step at a bucket's start
    assert np.all(np.diff(values) <= 0)  # a falling trace drawn falling
    assert sorted(values) == sorted(preview["plant.tau_s"])  # the envelope itself, every min and max


def test_a_run_with_the_vehicle_shows_its_yaw_rate_in_a_third_panel(tmp_path):
    import cosim.scenarios.plots as plots

    data = _shaped()
    names = [(name, "f8") for name in data.dtype.names] + [("vehicle.yaw_rate", "f8")]
    with_vehicle = np.zeros(len(data), dtype=names)
    for name in data.dtype.names:
        with_vehicle[name] = data[name]
    with_vehicle["vehicle.yaw_rate"] = 0.1 * np.sin(data["time"])
    figure, axes, lines = plots._run_figure("plant", True, True, "vehicle")
    plots._fill(axes, lines, with_vehicle, "t", "plant")
    assert len(axes) == 3 and axes[2].get_ylabel() == "vehicle yaw rate [deg/s]"
    np.testing.assert_allclose(lines["yaw_rate"].get_data()[1], np.degrees(with_vehicle["vehicle.yaw_rate"]))
    assert plot_run(with_vehicle, tmp_path / "v.png", "t").is_file()
