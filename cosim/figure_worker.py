"""Figures drawn by a child Python process that imports matplotlib while the run goes on.

Importing matplotlib costs a command about a quarter of a second, and drawing
its first figure another tenth; a 4 s parking run takes about half a second
without its figure.  A :class:`FigureWorker` starts a child interpreter at
once, which imports matplotlib and makes the figure to come with stand-in
data (axes, ticks, labels, fonts: :func:`cosim.plots.prepare_run`), or a
small one, on the machine's other core while this process loads the FMUs and
runs; when the results are in, :meth:`FigureWorker.draw` hands it the data,
and what is left on the way is putting them in and writing the PNG.

The figures are the same: the child calls the same plotting function
(:func:`cosim.plots.plot_run`, ...) with the same arguments, pickled over a
pipe.  If the child cannot start, dies or fails for any reason other than
writing the file, the figure is drawn in this process instead, so nothing is
lost; an ``OSError`` writing the file (a full disk) is raised here as it
would be in-process.  The child runs in a session of its own and ignores
Ctrl-C (this process decides), and exits when its input closes, so it never
outlives its parent's run.
``EPS_COSIM_FIGURE_PROCESS=0`` draws every figure in-process.
"""

import json
import os
import pickle
import struct
import subprocess
import sys
import threading
from pathlib import Path

__all__ = ["FigureWorker", "start"]

#: Seconds a figure may take in the child before it is stopped and drawn in-process instead.
DRAW_TIMEOUT = 120.0

_HEADER = struct.Struct("<Q")

# The child: ignore Ctrl-C, import matplotlib and warm it up, then draw what it is sent.
_CHILD = r"""
import os, pickle, signal, struct, sys
signal.signal(signal.SIGINT, signal.SIG_IGN)
header = struct.Struct("<Q")
source, sink = sys.stdin.buffer, os.fdopen(os.dup(sys.stdout.fileno()), "wb")
sys.stdout = sys.stderr  # nothing a library prints may enter the replies
try:
    if len(sys.argv) > 1:  # the figure to come, made ahead with stand-in data
        import importlib, json
        module, name, args = json.loads(sys.argv[1])
        getattr(importlib.import_module(module), name)(*args)
    else:  # some figure: fonts and text layout
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        figure = Figure(figsize=(2, 1))
        axis = figure.add_subplot()
        axis.plot([0.0, 1.0], [0.0, 1.0], label="warm")
        axis.set_title("warm")
        axis.legend()
        FigureCanvasAgg(figure).draw()
        del figure, axis
except Exception:
    pass  # the first job reports the problem
def read(n):
    data = source.read(n)
    if len(data) < n:  # closed by the parent: done, with nothing of this process to tidy away
        sink.close()
        os._exit(0)
    return data
while True:
    (size,) = header.unpack(read(header.size))
    module, name, args = pickle.loads(read(size))
    try:
        import importlib
        reply = (True, getattr(importlib.import_module(module), name)(*args))
    except OSError as error:
        reply = (False, ("OSError", error.errno, error.strerror, str(error)))
    except BaseException as error:
        reply = (False, (type(error).__name__, None, None, str(error)))
    data = pickle.dumps(reply)
    sink.write(header.pack(len(data)) + data)
    sink.flush()
"""


class FigureWorker:
    """A child Python process that draws figures (see the module's description).

    ``prepare``, ``(module, name, args)`` of JSON values, is what the child
    calls first, while this process goes on: e.g. ``("cosim.plots",
    "prepare_run", ["plant"])`` makes the figure a run will draw ahead
    (:func:`cosim.plots.prepare_run`).  Without it the child warms up on a
    small figure of its own.  Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, prepare=None):
        package_root = str(Path(__file__).resolve().parent.parent)
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([package_root] + [p for p in [env.get("PYTHONPATH")] if p])
        # A session of its own: a Ctrl-C in the terminal reaches this process, which decides.
        detached = ({"creationflags": subprocess.CREATE_NEW_PROCESS_GROUP} if sys.platform == "win32"
                    else {"start_new_session": True})
        argv = [sys.executable, "-c", _CHILD] + ([json.dumps(list(prepare))] if prepare else [])
        self.process = subprocess.Popen(argv, stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, env=env, close_fds=True, **detached)
        self.broken = False

    def draw(self, module, name, *args):
        """``module.name(*args)`` in the child; its return value (drawn here if the child cannot)."""
        if not self.broken:
            try:
                done, value = self._ask(module, name, args)
            except (OSError, EOFError, pickle.PickleError, struct.error):
                self.broken = True
            else:
                if done:
                    return value
                kind, errno, strerror, text = value
                if kind == "OSError":
                    raise OSError(errno, strerror) if errno is not None else OSError(text)
                self.broken = True  # anything else: draw here, where its error shows as it is
        import importlib

        return getattr(importlib.import_module(module), name)(*args)

    def _ask(self, module, name, args):
        data = pickle.dumps((module, name, args), protocol=pickle.HIGHEST_PROTOCOL)
        # A child that hangs is stopped (and the figure drawn here), never waited for forever.
        watchdog = threading.Timer(DRAW_TIMEOUT, self.process.kill)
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
            process.kill()
            process.wait()

    def discard(self):
        """End the child at once, when no figure will be drawn."""
        if self.process.returncode is None:
            self.process.kill()
        self.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def start(prepare=None):
    """A :class:`FigureWorker` (given ``prepare``), or None: no matplotlib,
    ``EPS_COSIM_FIGURE_PROCESS=0``, or no child could start."""
    if os.environ.get("EPS_COSIM_FIGURE_PROCESS", "1").strip() == "0":
        return None
    import importlib.util

    if importlib.util.find_spec("matplotlib") is None:
        return None
    try:
        return FigureWorker(prepare)
    except OSError:
        return None
