"""Every co-simulated car 0.1 s slower, its results unchanged: run in a sweep's child process and
as the preload of its Dask workers (sweep_children.py), so that a signal lands mid-sweep.

Patched once per process (a preload may run twice in one: the patch of the patch recursed)."""

import time

from cosim.studies.sweep import evaluate

if not hasattr(evaluate, "_unslowed_cosim_row"):
    evaluate._unslowed_cosim_row = evaluate._cosim_row

    def _slower(*args):
        time.sleep(0.1)
        return evaluate._unslowed_cosim_row(*args)

    evaluate._cosim_row = _slower
