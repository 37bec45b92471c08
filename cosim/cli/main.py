"""The ``eps-cosim`` command line.

Each subcommand lives in its own module under :mod:`cosim.cli.commands` with
``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``.  Heavy imports
(scipy, control, fmpy) happen inside ``run``, so ``eps-cosim --help`` is quick.

Exit status: 0 success, 2 usage error (one line, no traceback), 1 any other
failure (one line; set ``EPS_COSIM_DEBUG=1`` for the traceback).
"""

import argparse
import importlib
import importlib.util
import os
import sys

from cosim.base.errors import UsageError

__all__ = ["main", "entry", "COMMANDS", "ENVIRONMENT"]

#: Subcommand -> module under cosim.cli.commands, in the order --help lists them.
COMMANDS = {
    "reproduce": "reproduce",
    "run": "run",
    "scenarios": "scenarios",
    "analyze": "analyze",
    "design": "design",
    "identify": "identify",
    "sweep": "sweep",
    "export-ssp": "export_ssp",
    "bench": "bench",
    "build": "build",
}


#: The environment variables eps-cosim reads -> what they do (docs/cli.md lists them; a test
#: checks that every ``EPS_COSIM_*`` name in the sources is here).
ENVIRONMENT = {
    "EPS_COSIM_DEBUG": "set to anything: a failure prints its Python traceback instead of one line",
    "EPS_COSIM_CACHE": "the folder for the built FMUs and the compiled C helper (default "
                       "`$XDG_CACHE_HOME/eps-cosim`, else `~/.cache/eps-cosim`)",
    "EPS_COSIM_FIGURE_PROCESS": "`0`: figures are drawn in the command's own process, not in a child process",
    "OPENBLAS_NUM_THREADS": "the `eps-cosim` program sets it to `1` (numpy's OpenBLAS on one thread, for it and "
                            "the processes it starts) unless it, `GOTO_NUM_THREADS` or `OMP_NUM_THREADS` is set",
}


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(f"{self.prog}: {message}")


def _parser(only=None):
    """The parser; with ``only`` (a command), only that command's arguments are declared (its
    add_arguments may import what it needs: the others' imports are not paid for)."""
    parser = _Parser(prog="eps-cosim", description="Design and co-simulate the controller of a column EPS.")
    from cosim import __version__

    parser.add_argument("--version", action="version", version=f"eps-cosim {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, module_name in COMMANDS.items():
        if importlib.util.find_spec(f"cosim.cli.commands.{module_name}") is None:
            continue
        module = importlib.import_module(f"cosim.cli.commands.{module_name}")
        sub = subparsers.add_parser(name, help=module.HELP, description=module.__doc__)
        if only is None or name == only:
            module.add_arguments(sub)
        sub.set_defaults(handler=module.run)
    return parser


def main(argv=None):
    """Run ``eps-cosim`` with ``argv`` (default ``sys.argv[1:]``); return the exit status.

    SIGTERM is taken as Ctrl-C while it runs (where SIGTERM has its default action): a command
    that is told to stop ends as an interrupted one, its results kept and its processes ended.
    """
    previous = _sigterm_as_ctrl_c()
    try:
        return _main(argv)
    finally:
        if previous is not None:
            import signal

            signal.signal(signal.SIGTERM, previous)


def _sigterm_as_ctrl_c():
    """SIGTERM raising KeyboardInterrupt, as Ctrl-C does (a run's master takes both over as a
    request to stop between steps); the handler to put back, or None where it was not the default."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGTERM) != signal.SIG_DFL:
        return None
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    return signal.SIG_DFL


def _main(argv):
    try:
        argv = sys.argv[1:] if argv is None else list(argv)
        # The first word that is a command is the command: options before it take no value.
        parser = _parser(next((word for word in argv if word in COMMANDS), None))
        args, extra = parser.parse_known_args(argv)
        if extra:  # named with the subcommand, whose options they are not
            where = f"eps-cosim {args.command}" if args.command else "eps-cosim"
            raise UsageError(f"{where}: unrecognized arguments: {' '.join(extra)} (see {where} --help)")
        if args.command is None:
            parser.print_help()
            return 2
        out = getattr(args, "out", None)
        if isinstance(out, str) and not out.strip():  # '' is the current folder to the file system
            raise UsageError(f"--out {out!r} names no folder; give a folder")
        return int(args.handler(args) or 0)
    except UsageError as error:
        print(f"eps-cosim: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("eps-cosim: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (e.g. `eps-cosim analyze | head`): nothing to report.
        sys.stderr.close()
        return 0
    except Exception as error:  # the last line of defence: one line, no traceback
        if os.environ.get("EPS_COSIM_DEBUG"):
            raise
        if isinstance(error, OSError):  # the file and what the system said of it
            from cosim.cli.args import os_error_text

            print(f"eps-cosim: error: {os_error_text(error)}", file=sys.stderr)
        else:
            print(f"eps-cosim: error: {type(error).__name__}: {error}", file=sys.stderr)
        return 1


def entry():
    """The ``eps-cosim`` program (and ``python -m cosim``): :func:`main`, then a quick exit.

    When the command is done, its files are written and closed and its
    messages printed; what is left of a normal interpreter exit is freeing
    every object and module one by one, a noticeable part of a short run
    (see docs/performance.md).  So the program flushes its output, runs the
    ``atexit`` handlers (temporary folders, worker pools) and ends with
    ``os._exit``, as mypy does.  A non-daemon thread still running keeps the
    normal exit (which waits for it); ``main`` itself, called from Python, never exits.

    Unless told otherwise (``OPENBLAS_NUM_THREADS``, ``GOTO_NUM_THREADS`` or
    ``OMP_NUM_THREADS`` set), numpy's OpenBLAS runs on one thread here and in
    the processes started from here: every matrix of eps-cosim is a few states
    across, and a pool of BLAS threads only spins beside the work, taking the
    machine's other core from the figure process or a second sweep worker.

    A ``run`` or ``sweep`` that will draw figures gets its figure process
    here, forked once numpy is imported and before the command is
    (:func:`_figures_ahead`, :func:`cosim.scenarios.figure_worker.start_ahead`).
    """
    try:
        _entry()
    except KeyboardInterrupt:  # a Ctrl-C before main() took it over, or after it: nothing half-done to report
        if "cosim.scenarios.figure_worker" in sys.modules:
            sys.modules["cosim.scenarios.figure_worker"].discard_ahead()
        print("eps-cosim: interrupted", file=sys.stderr)
        _exit(130)


def _entry():
    if not any(os.environ.get(name) for name in ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")):
        os.environ["OPENBLAS_NUM_THREADS"] = "1"  # read when numpy is first imported, which is later
    ahead = _figures_ahead(sys.argv[1:])
    if ahead is not None:  # the command's figure process, with numpy, before the command is imported
        import numpy  # noqa: F401  (the child inherits it; importing it there too costs more than it gains)

        from cosim.scenarios import figure_worker

        figure_worker.start_ahead(*ahead)
    try:
        status = main()
    finally:
        if ahead is not None:
            figure_worker.discard_ahead()
    _exit(status)


def _figures_ahead(argv):
    """``(command, system)`` when the command line ``argv`` is a ``run`` or ``sweep`` that will
    draw figures (no ``--no-plot``, ``--ssp`` or ``--help``), whose figure process
    :func:`entry` starts at once (:func:`cosim.scenarios.figure_worker.start_ahead`); else None.

    Only whole option names are read, not argparse's abbreviations: a wrong
    guess costs time, never a result (a figure process that no command takes
    is ended when the command is done; a run's figure of another shape than
    the one made ahead is made when it is drawn).
    """
    if not argv or argv[0] not in ("run", "sweep"):
        return None
    options = set()
    for argument in argv[1:]:
        if argument == "--":
            break
        options.add(argument.split("=", 1)[0])
    if options & {"-h", "--help", "--no-plot", "--ssp"}:
        return None
    return argv[0], "--system" in options


def _exit(status):
    import atexit
    import threading

    running = [t for t in threading.enumerate() if t is not threading.main_thread() and not t.daemon]
    if running or not hasattr(atexit, "_run_exitfuncs"):
        sys.exit(status)
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            if stream is not None:  # None: the descriptor was closed when the program started
                stream.flush()
        except (OSError, ValueError):  # closed, or its reader went away: nothing more can be said
            pass
    os._exit(status)


if __name__ == "__main__":
    entry()
