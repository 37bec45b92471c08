"""Progress displays on stderr, drawn by tqdm.

Every display of the project (a run's bar, a sweep's bar, the sines of an
identification, the steps of a reproduction) goes through :func:`bar` or
:func:`note`: shown only when stderr is a terminal and the user did not ask
for quiet, each redraw padded over the previous one, and closed with a
newline when the work ends *or is interrupted*, so the next line starts
clean.
"""

import sys

__all__ = ["enabled", "bar", "note"]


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
        return _Hidden(initial)
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, initial=initial, file=sys.stderr, delay=delay,
                dynamic_ncols=True, leave=True, **options)


def note(text, quiet=False):
    """One line on stderr (only on a terminal), written above any bar being drawn."""
    if enabled(quiet):
        from tqdm import tqdm

        tqdm.write(text, file=sys.stderr)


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
