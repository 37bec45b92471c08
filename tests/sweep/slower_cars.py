"""Every co-simulated car 0.1 s slower, its results unchanged: run in a sweep's child process and
as the preload of its Dask workers (sweep_children.py), so that a signal lands mid-sweep."""

import time

from cosim.sweep import evaluate

_row = evaluate._cosim_row


def _slower(*args):
    time.sleep(0.1)
    return _row(*args)


evaluate._cosim_row = _slower
