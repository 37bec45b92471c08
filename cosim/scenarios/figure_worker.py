"""Figures drawn by a child Python process that imports matplotlib while the run goes on.

The child is forked where it can be, else a new interpreter; it draws with the same plotting
functions and arguments, and if it cannot, the figure is drawn in this process, so nothing is
lost.  It ignores Ctrl-C and exits when its input closes.  Why and how fast:
``docs/performance.md``, "The figure in a child process"; ``EPS_COSIM_FIGURE_PROCESS=0`` draws
every figure in-process.
"""

import contextlib
import json
import os
import pickle
import signal
import struct
import subprocess
import sys
import threading
from pathlib import Path

__all__ = ["SWEEP_PREPARE", "FigureWorker", "discard_ahead", "run_prepare", "start", "start_ahead", "started",
           "usable_cores"]

#: Seconds a figure may take in the child before it is stopped and drawn in-process instead.
DRAW_TIMEOUT = 120.0

_HEADER = struct.Struct("<Q")

# The spawned child's program: cosim.scenarios.figure_worker._serve, with nothing else imported first.
_CHILD = "from cosim.scenarios.figure_worker import _serve; _serve()"


class FigureWorker:
    """A child Python process that draws figures (see the module's description).

    ``prepare``, ``(module, name, args)`` of JSON values, is what the child
    calls first, while this process goes on: e.g. ``("cosim.scenarios.plots",
    "prepare_run", ["plant"])`` makes the figure a run will draw ahead
    (:func:`cosim.scenarios.plots.prepare_run`).  Without it the child imports
    matplotlib's Figure and Agg canvas.  Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, prepare=None):
        try:
            self.process = _Forked(prepare) if _can_fork() else None
        except OSError:  # no fork now (too many processes): a new interpreter, or none at all
            self.process = None
        if self.process is None:
            self.process = _spawn(prepare)
        self.broken = False

    def draw(self, module, name, *args):
        """``module.name(*args)`` in the child; its return value (drawn here if the child cannot)."""
        return self._call("one", module, name, args,
                          lambda function: function(*args))

    def draw_each(self, module, name, common, each):
        """``[module.name(*common, item) for item in each]``, drawn side by side in the child.

        The child draws the items on several processes when the machine has
        more than one core (forked from it, matplotlib already imported); the
        results, in the order of ``each``, are the same as one by one.
        """
        common, each = tuple(common), list(each)
        return self._call("each", module, name, (common, each),
                          lambda function: [function(*common, item) for item in each])

    def _call(self, kind, module, name, args, here):
        if not self.broken:
            try:
                done, value = self._ask((kind, module, name, args))
            except (OSError, EOFError, pickle.PickleError, struct.error):
                self.broken = True
            else:
                if done:
                    return value
                error_kind, errno, strerror, text = value
                if error_kind == "OSError":
                    raise OSError(errno, strerror) if errno is not None else OSError(text)
                self.broken = True  # anything else: draw here, where its error shows as it is
        import importlib

        return here(getattr(importlib.import_module(module), name))

    def _ask(self, job):
        data = pickle.dumps(job, protocol=pickle.HIGHEST_PROTOCOL)
        # A child that hangs is stopped (and the figure drawn here), never waited for forever.
        watchdog = threading.Timer(DRAW_TIMEOUT, self._kill)
        watchdog.daemon = True
        watchdog.start()
        try:
            self.process.stdin.write(_HEADER.pack(len(data)) + data)
            self.process.stdin.flush()
            (size,) = _HEADER.unpack(self._read(_HEADER.size))
            return pickle.loads(self._read(size))
        finally:
            watchdog.cancel()

    def _read(self, n):
        data = self.process.stdout.read(n)
        if len(data) < n:
            raise EOFError("the figure process ended")
        return data

    def close(self):
        """End the child: its input closed, it exits (killed if it does not within a few seconds)."""
        process = self.process
        if process.returncode is not None:
            return
        for stream in (process.stdin, process.stdout):
            try:
                stream.close()
            except OSError:
                pass
        try:
            process.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            self._kill()
            process.wait()

    def discard(self):
        """End the child at once, when no figure will be drawn, and the processes it forked to draw."""
        self._kill()
        self.close()

    def _kill(self):
        # The child leads a process group of its own (its session): the processes it forked for
        # draw_each are in it, and go with it rather than write their figures after this one ends.
        if self.process.poll() is not None:
            return
        if hasattr(os, "killpg"):
            try:
                os.killpg(self.process.pid, signal.SIGKILL)
                return
            except OSError:
                pass
        self.process.kill()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


@contextlib.contextmanager
def started(prepare=None):
    """:func:`start` as a context: the child (if any) is discarded at the end.

    For a command: its figures' process is started first, so that it imports
    matplotlib while the command works, and ended however the command ends.
    A run's figure process that :func:`start_ahead` started is taken instead.
    """
    figures = _claim_ahead(prepare) or start(prepare)
    try:
        yield figures
    finally:
        if figures is not None:
            figures.discard()


# The figure process started by start_ahead before the command is known for sure, until the
# command takes it (started) or it is discarded (discard_ahead): (prepare, FigureWorker).
_AHEAD = None

#: What a sweep's figure process prepares (the command passes the same to started; a run's: run_prepare).
SWEEP_PREPARE = ("cosim.studies.sweep.summary", "prepare_plots", [])


def run_prepare(system):
    """The ``prepare`` of a run's figure process: its figure made ahead for EpsSystem or the plant."""
    return ("cosim.scenarios.plots", "prepare_run", ["system" if system else "plant"])


def start_ahead(command, system=False):
    """For the ``eps-cosim`` program, before the command is imported: the figure process of
    the ``run`` (for EpsSystem when ``system``) or ``sweep`` about to start, which will draw
    figures (:func:`cosim.cli.main.entry` decides).

    Forked from a process that has imported numpy and next to nothing else, it
    imports matplotlib on the machine's other core while this one imports the
    command, fmpy and the rest, and there are fewer pages to copy on write.
    The command takes it (:func:`started`); if none does,
    :func:`discard_ahead` ends it.
    """
    global _AHEAD
    prepare = run_prepare(system) if command == "run" else SWEEP_PREPARE
    if _AHEAD is None:
        worker = start(prepare)
        if worker is not None:
            _AHEAD = prepare, worker


def _claim_ahead(prepare):
    """The figure process started ahead for the same kind of figures as ``prepare`` (a run's
    of any shape), or None."""
    global _AHEAD
    if _AHEAD is None or prepare is None or tuple(_AHEAD[0][:2]) != tuple(prepare[:2]):
        return None
    (_, worker), _AHEAD = _AHEAD, None
    return worker


def discard_ahead():
    """End the figure process started ahead if no command took it (none will)."""
    global _AHEAD
    if _AHEAD is not None:
        (_, worker), _AHEAD = _AHEAD, None
        worker.discard()


def _can_fork():
    """Whether the child can be forked from this process: Linux, and no other thread running."""
    return sys.platform.startswith("linux") and threading.active_count() == 1


def _spawn(prepare):
    """The child as a new interpreter (``subprocess.Popen``)."""
    package_root = str(Path(__file__).resolve().parents[2])
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([package_root] + [p for p in [env.get("PYTHONPATH")] if p])
    # A session of its own: a Ctrl-C in the terminal reaches this process, which decides.
    detached = ({"creationflags": subprocess.CREATE_NEW_PROCESS_GROUP} if sys.platform == "win32"
                else {"start_new_session": True})
    argv = [sys.executable, "-c", _CHILD] + ([json.dumps(list(prepare))] if prepare else [])
    return subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, close_fds=True,
                            **detached)


class _Forked:
    """The child forked from this process, with what :class:`FigureWorker` uses of a ``Popen``.

    Forked, it starts with this process's modules (numpy among them) instead
    of a new interpreter importing them again.  It runs in a session of its
    own, serves as the spawned child does, and leaves by ``os._exit``, so
    nothing of this process (its ``atexit`` handlers, its open files) runs
    or is flushed twice.
    """

    def __init__(self, prepare):
        to_child, from_parent = os.pipe()[::-1]
        from_child, to_parent = os.pipe()
        try:
            pid = os.fork()
        except OSError:
            for end in (to_child, from_parent, from_child, to_parent):
                os.close(end)
            raise
        if pid == 0:  # the child
            try:
                os.setsid()
                os.close(to_child)
                os.close(from_child)
                signal.signal(signal.SIGTERM, signal.SIG_DFL)  # not this process's handler
                if 0 not in (from_parent, to_parent):  # it reads nothing of this process's input
                    nothing = os.open(os.devnull, os.O_RDONLY)
                    os.dup2(nothing, 0)
                    if nothing != 0:
                        os.close(nothing)
                sink = os.fdopen(to_parent, "wb")
                sink.write(b"\0")  # in its own session now: no Ctrl-C of the terminal reaches it
                sink.flush()
                _serve(os.fdopen(from_parent, "rb"), sink, prepare)
            finally:
                os._exit(0)
        os.close(from_parent)
        os.close(to_parent)
        self.pid, self.returncode = pid, None
        self.stdin, self.stdout = os.fdopen(to_child, "wb"), os.fdopen(from_child, "rb")
        if self.stdout.read(1) != b"\0":
            self.kill()
            self.wait()
            self.stdin.close()
            self.stdout.close()
            raise OSError("the figure process did not start")

    def poll(self):
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout=None):
        import time

        end = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if end is not None and time.monotonic() > end:
                raise subprocess.TimeoutExpired("figure process", timeout)
            time.sleep(0.002)
        return self.returncode

    def send_signal(self, signal_number):
        if self.poll() is None:
            os.kill(self.pid, signal_number)

    def kill(self):
        self.send_signal(signal.SIGKILL)


def start(prepare=None):
    """A :class:`FigureWorker` (given ``prepare``), or None: no matplotlib,
    ``EPS_COSIM_FIGURE_PROCESS=0``, or no child could start."""
    if os.environ.get("EPS_COSIM_FIGURE_PROCESS", "1").strip() == "0":
        return None
    from cosim.base.extras import installed

    if not installed("matplotlib"):
        return None
    try:
        return FigureWorker(prepare)
    except OSError:
        return None


# ----------------------------------------------------------------------------- the child


def _serve(source=None, sink=None, prepare=None):
    """The child: ignore Ctrl-C, import matplotlib and prepare, then draw what it is sent.

    Spawned, it reads its jobs from its standard input and writes the replies
    to its standard output, ``prepare`` in its first argument; forked, from
    and to the pipes it is given.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if source is None:
        source, sink = sys.stdin.buffer, os.fdopen(os.dup(sys.stdout.fileno()), "wb")
        prepare = json.loads(sys.argv[1]) if len(sys.argv) > 1 else None
    # Nothing a library prints, in Python or in C, may enter the replies or the parent's output:
    # descriptor 1 becomes standard error (unless a pipe of ours got it, its parent's 1 closed).
    if sys.stdout is not None:
        sys.stdout.flush()
    if 1 not in (source.fileno(), sink.fileno()):
        try:
            os.dup2(2, 1)
        except OSError:  # no standard error (closed): descriptor 1 goes nowhere
            nothing = os.open(os.devnull, os.O_WRONLY)
            os.dup2(nothing, 1)
            os.close(nothing)
    sys.stdout = sys.stderr
    try:
        _warm(prepare)
    except Exception:
        pass  # the first job reports the problem

    def read(n):
        data = source.read(n)
        if len(data) < n:  # closed by the parent: done, with nothing of this process to tidy away
            sink.close()
            os._exit(0)
        return data

    while True:
        (size,) = _HEADER.unpack(read(_HEADER.size))
        kind, module, name, args = pickle.loads(read(size))
        reply = _reply(lambda: _run_job(kind, module, name, args))
        data = pickle.dumps(reply)
        sink.write(_HEADER.pack(len(data)) + data)
        sink.flush()


def _warm(prepare):
    import importlib

    _import_matplotlib()
    if prepare is not None:  # what the figures to come need, e.g. one made ahead with stand-in data
        module, name, args = prepare
        getattr(importlib.import_module(module), name)(*args)


def _no_property_list(artist):
    return ""


def _import_matplotlib():
    """Import matplotlib's Figure and Agg canvas without writing its artists' property lists.

    As it defines each artist class (``Line2D``, ``Text``, ...), matplotlib
    writes the list of the class's properties into the docstrings of its
    ``set`` method and of the functions that take them
    (``matplotlib.artist.kwdoc``): a third of its import (docs/performance.md).
    Nobody reads a docstring in the figure process, so while it imports, that
    function returns an empty list; it is put back at once.  What is drawn
    does not depend on docstrings: the tests compare this process's PNGs with
    those of an untouched matplotlib, byte for byte.  Where matplotlib has no
    such function (another version), or was imported already, the import is
    the ordinary one.
    """
    if "matplotlib.figure" not in sys.modules:
        import matplotlib.artist as artist

        compose = getattr(artist, "kwdoc", None)
        if callable(compose):
            artist.kwdoc = _no_property_list
            try:
                import matplotlib.figure  # noqa: F401
            finally:
                artist.kwdoc = compose
    import matplotlib.backends.backend_agg  # noqa: F401
    import matplotlib.figure  # noqa: F401


def _reply(job):
    """``(True, job())``, or ``(False, (kind, errno, strerror, text))`` of what it raised."""
    try:
        return True, job()
    except OSError as error:
        return False, ("OSError", error.errno, error.strerror, str(error))
    except BaseException as error:
        return False, (type(error).__name__, None, None, str(error))


def usable_cores():
    """The cores this process may run on (its affinity, where the system tells it), at least 1."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _run_job(kind, module, name, args):
    import importlib

    function = getattr(importlib.import_module(module), name)
    if kind == "one":
        return function(*args)
    common, each = args

    def draw(share, shares):
        return [function(*common, item) for item in each[share::shares]]

    cores = usable_cores()
    if cores < 2 or not hasattr(os, "fork"):
        return draw(0, 1)
    # One share here, the others in processes forked from this one (matplotlib already imported),
    # each sending its results back through a pipe of its own.  A figure a share, up to twice as
    # many shares as cores: three figures on two cores take the time of one and a half, not two.
    shares = min(len(each), 2 * cores)
    if shares < 2:
        return draw(0, 1)
    children = []
    for share in range(1, shares):
        read_end, write_end = os.pipe()
        pid = os.fork()
        if pid == 0:
            os.close(read_end)
            try:
                data = pickle.dumps(_reply(lambda: draw(share, shares)))
                with os.fdopen(write_end, "wb") as pipe:
                    pipe.write(data)
            finally:
                os._exit(0)
        os.close(write_end)
        children.append((share, pid, read_end))
    results = [None] * len(each)
    replies = [_reply(lambda: draw(0, shares))]
    for share, pid, read_end in children:  # every one read and reaped, whatever happened here
        with os.fdopen(read_end, "rb") as pipe:
            data = pipe.read()
        os.waitpid(pid, 0)
        try:
            replies.append(pickle.loads(data))
        except Exception:  # the forked process died: its share is drawn here
            replies.append(_reply(lambda: draw(share, shares)))
    for share, (done, value) in enumerate(replies):
        if not done:
            error_kind, errno, strerror, text = value
            if error_kind == "OSError" and errno is not None:
                raise OSError(errno, strerror)
            raise RuntimeError(f"{error_kind}: {text}")  # the parent draws them all, where it shows as it is
        results[share::shares] = value
    return results
