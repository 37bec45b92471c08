"""Progress displays on stderr: tqdm on a terminal, else a plain line every few seconds.

Every display of the project (a run's bar, a sweep's bar, the sines of an
identification, the steps of a reproduction or a design) goes through :func:`bar`
or :func:`note`; ``quiet`` silences both.  On a terminal a bar is redrawn in
place and closed with a newline when the work ends *or is interrupted*; off a
terminal (a pipe, a log file) a bar prints ``DESC: N/TOTAL UNIT`` at most every
:data:`PERIOD` seconds, and a note is printed at once.
"""

import sys
import time

__all__ = ["enabled", "shown", "bar", "note", "PERIOD"]

#: Seconds between two progress lines off a terminal (the first comes this long after the start).
PERIOD = 5.0


def shown(quiet=False):
    """Whether any progress is printed: not ``quiet`` and stderr is open."""
    if quiet or sys.stderr is None:
        return False
    try:
        return not sys.stderr.closed
    except (AttributeError, ValueError):
        return False


def enabled(quiet=False):
    """Whether progress is shown: not ``quiet`` and stderr is a terminal (not closed)."""
    if quiet or sys.stderr is None:
        return False
    try:
        return sys.stderr.isatty()
    except (OSError, ValueError):  # a closed or broken stream
        return False


def bar(total, desc, unit="it", initial=0, quiet=False, delay=0.0, **options):
    """A ``tqdm`` bar on stderr (disabled off a terminal or when ``quiet``); use it as a context manager.

    ``delay`` seconds pass before it is first drawn (a short run shows nothing).
    Disabled, it is a stand-in that does what a disabled tqdm bar does (nothing; ``n`` stays
    ``initial``), so that a quiet command does not import tqdm.
    """
    if not enabled(quiet):
        return _Lines(total, desc, unit, initial) if shown(quiet) else _Hidden(initial)
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, initial=initial, file=sys.stderr, delay=delay,
                dynamic_ncols=True, leave=True, **options)


def note(text, quiet=False):
    """One line on stderr, written above any bar being drawn on a terminal."""
    if enabled(quiet):
        from tqdm import tqdm

        tqdm.write(text, file=sys.stderr)
    elif shown(quiet):
        _write(text)


def _write(text):
    try:
        print(text, file=sys.stderr, flush=True)
    except (OSError, ValueError):  # a reader gone, a closed stream: progress is not worth an error
        pass


class _Hidden:
    """A disabled bar: what :func:`bar` gives off a terminal or when quiet."""

    def __init__(self, initial=0):
        self.n = initial

    def update(self, n=1):
        pass

    def close(self):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


class _Lines(_Hidden):
    """A bar off a terminal: ``DESC: N/TOTAL UNIT`` on stderr, at most every :data:`PERIOD` seconds."""

    def __init__(self, total, desc, unit, initial=0):
        super().__init__(initial)
        self.total, self.desc, self.unit = total, desc, unit
        self._next = time.monotonic() + PERIOD

    def update(self, n=1):
        self.n += n
        now = time.monotonic()
        if now >= self._next:
            self._next = now + PERIOD
            if self.total and self.unit == "it":  # a fraction of the work (a run's steps): a percentage
                done = f"{100.0 * self.n / self.total:.0f} %"
            else:
                done = f"{self.n:g}" + (f"/{self.total}" if self.total else "") + f" {self.unit}"
            _write(f"eps-cosim: {self.desc}: {done}")
