"""Robustness sweeps: car-to-car parameter variation, in this process, on local worker processes or on Dask.

A sweep draws ``N`` cars from uniform distributions around the nominal plant
and tire parameters and, for each one, computes the linear analysis of
:func:`cosim.control.analysis.analyze` and optionally (``cosim=True``) the parking
co-simulation with the plant and the controller as FMUs.

spec
    The specification (:class:`SweepSpec`), the sampling of the cars, and
    the fingerprint of the code that computes them.
evaluate
    Evaluating cars in one process, with reusable FMU instances.
store
    ``samples.csv`` and ``sweep.json`` in the output folder, and resuming.
execution
    Running a sweep (:func:`run_sweep`): choosing where, and on a Dask cluster.
pool
    The local pool of worker processes.
summary
    ``summary.json`` and the plots.
"""

# The names, each imported from its module on first use (PEP 562): the figure process that
# draws a sweep's plots imports the summary module alone, not the pool, Dask or the FMU code.
_EXPORTS = {
    **dict.fromkeys(["FmuBundle", "evaluate_samples", "worker_stats"], "evaluate"),
    **dict.fromkeys(["SweepResult", "add_plots", "auto_batch_size", "run_sweep"], "execution"),
    **dict.fromkeys(["ANALYSIS_COLUMNS", "COSIM_COLUMNS", "LINEAR_PARAMETERS", "METHODS", "SCENARIO",
                     "SPREADABLE", "Sampler", "Spread", "SweepError", "SweepSpec", "code_fingerprint",
                     "generate_samples", "parse_spread"], "spec"),
    "read_samples": "store",
    **dict.fromkeys(["plot_sweep", "summarize"], "summary"),
}

__all__ = [
    "SPREADABLE",
    "LINEAR_PARAMETERS",
    "METHODS",
    "SCENARIO",
    "ANALYSIS_COLUMNS",
    "COSIM_COLUMNS",
    "SweepError",
    "Spread",
    "SweepSpec",
    "parse_spread",
    "generate_samples",
    "Sampler",
    "evaluate_samples",
    "FmuBundle",
    "SweepResult",
    "run_sweep",
    "add_plots",
    "read_samples",
    "summarize",
    "plot_sweep",
    "auto_batch_size",
    "code_fingerprint",
    "worker_stats",
]


def __getattr__(name):
    try:
        module = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'cosim.studies.sweep' has no attribute {name!r}") from None
    import importlib

    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value  # later look-ups do not come here again
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
