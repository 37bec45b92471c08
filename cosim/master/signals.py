"""Ctrl-C and SIGTERM during a run: noted and acted on between blocks of steps, not inside one.

A KeyboardInterrupt raised inside an FMU's Python code would make pythonfmu report fmi2Fatal,
so the master (:mod:`cosim.master.fixed_step`) takes the signals over for its steps (:func:`catch_signals`)
and reads the flag between blocks; :class:`signals_deferred` and :class:`signals_raising` are
for the work around a run (its results, its figure).
"""

__all__ = ["catch_signals", "restore_signals", "pass_on", "signals_deferred", "signals_raising"]


def catch_signals(flag, holding=(), at_once=False):
    """Make SIGINT and SIGTERM append to ``flag`` instead of stopping the process; return what to restore.

    Only signals left to Python's defaults (Ctrl-C raising KeyboardInterrupt,
    SIGTERM ending the process) or to another handler of this function are
    taken: somebody else's handler is left alone.  A second signal raises
    KeyboardInterrupt at once while ``holding`` is empty (the master empties
    it while it takes a block of steps, so that a step that hangs can be
    stopped), and is only noted while it is not (rows being handed to the
    file between blocks, or after the steps: two quick Ctrl-Cs cut a block of
    rows, or lost them all); with ``at_once`` every signal raises.  Signals
    the handler taken over had noted move to ``flag``: a Ctrl-C held before
    the steps stops them at once.
    """
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return {}

    def handler(signum, frame):
        flag.append(signum)
        if at_once or (len(flag) > 1 and not holding):  # a second Ctrl-C: stop now
            raise KeyboardInterrupt

    handler.eps_cosim_noted = flag
    previous, inherited = {}, []
    for number, defaults in ((signal.SIGINT, (signal.default_int_handler,)),
                             (signal.SIGTERM, (signal.SIG_DFL, signal.default_int_handler))):
        current = signal.getsignal(number)
        noted = getattr(current, "eps_cosim_noted", None)
        if current in defaults or noted is not None:
            previous[number] = current
            signal.signal(number, handler)
            if noted and not any(noted is other for other in inherited):  # taken over: acted on here
                inherited.append(noted)
                flag.extend(noted)
                del noted[:]
    return previous


class signals_deferred:
    """SIGINT and SIGTERM, where Python's defaults handle them, only noted while the block runs.

    For work that must not be cut, e.g. a run's results put together after its steps (two quick
    Ctrl-Cs lost them all). ``with signals_deferred() as noted:``; ``noted`` is not empty when one
    came, for the caller to act on once the work is done.  A master's run inside the block takes
    the signals over for its steps (a Ctrl-C noted before them stops them at once), and
    :class:`signals_raising` for what may be cut.
    """

    def __enter__(self):
        self.noted = []
        self.previous = catch_signals(self.noted, holding=(True,))
        return self.noted

    def __exit__(self, *exc):
        restore_signals(self.previous)
        return False


class signals_raising:
    """Within the block, SIGINT and SIGTERM raise KeyboardInterrupt at once, also inside a
    :class:`signals_deferred` block; one the deferral had noted already raises as the block begins.

    For optional work inside a deferral that a Ctrl-C may cut, e.g. a run's figure.
    """

    def __enter__(self):
        self.noted = []
        self.previous = catch_signals(self.noted, at_once=True)
        if self.noted:  # noted before: the user has asked to stop
            restore_signals(self.previous)
            raise KeyboardInterrupt
        return self

    def __exit__(self, *exc):
        restore_signals(self.previous)
        return False


def pass_on(noted, previous):
    """Signals ``noted`` that did not stop the steps, for the caller's deferral (if the handler
    being put back is one) to act on."""
    outer = next((getattr(handler, "eps_cosim_noted", None) for handler in previous.values()), None)
    if outer is not None and outer is not noted:
        outer.extend(noted)


def restore_signals(previous):
    if previous:
        import signal

        for number, handler in previous.items():
            signal.signal(number, handler)

