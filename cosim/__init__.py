"""eps-cosim: design and co-simulation of a column-type EPS controller.

After Lee, Kim, Kim, "Controller Design of an Electric Power Steering
System", IEEE TCST 2017.  One subpackage per layer, from the top (``docs/architecture.md`` has the
full table):

cli
    The ``eps-cosim`` command: parsers, one module per subcommand, the generated reference pages.
studies
    What uses the whole: design, identification, sweeps, the reproduction, the benchmark.
ssp
    SSP files: the SSD model, export, running with our master and with libcosim.
scenarios
    Named scenarios and scenario files, the vibration index, the one-loop references, figures.
master
    The fixed-step master, its recording, the signals during a run.
hosting
    Components: cores, signals and FMUs (through fmpy), the C helper, the native loop.
building
    Building FMUs: pythonfmu and native (generated and translated C), compiling C.
control
    The linear analysis and the sampled-data step limits.
models
    The cores and their declarations (standard library only).
base
    Errors, the paper's numbers, optional dependencies, scratch folders, progress displays.
"""

__version__ = "0.1.0"

# The Python API: the names a notebook needs, imported on first use (PEP 562),
# so that ``import cosim`` and ``eps-cosim --help`` do not load numpy, scipy or
# matplotlib.  docs/api.md documents each one.
_EXPORTS = {
    # scenarios and co-simulation
    "run_scenario": ("cosim.scenarios.runner", "run_scenario"),
    "RunOptions": ("cosim.scenarios.runner", "RunOptions"),
    "ScenarioResult": ("cosim.scenarios.runner", "ScenarioResult"),
    "SCENARIOS": ("cosim.scenarios.runner", "SCENARIOS"),
    "load_scenario_file": ("cosim.scenarios.scenario_file", "load"),
    "run_scenario_file": ("cosim.scenarios.scenario_file", "run"),
    "TABLE_IV": ("cosim.base.paper", "TABLE_IV"),
    # linear analysis and design
    "analyze": ("cosim.control.analysis", "analyze"),
    "margins": ("cosim.control.analysis", "margins"),
    "hinf_tzw": ("cosim.control.analysis", "hinf_tzw"),
    "hinf_tzw_with_delay": ("cosim.control.analysis", "hinf_tzw_with_delay"),
    "bode_data": ("cosim.control.analysis", "bode_data"),
    "plot_bode": ("cosim.control.analysis", "plot_bode"),
    "analysis_table": ("cosim.control.analysis", "analysis_table"),
    "design_controller": ("cosim.studies.design", "design"),
    # identification
    "identify": ("cosim.studies.sysid", "identify"),
    "identify_synthetic": ("cosim.studies.sysid", "identify_synthetic"),
    "read_frf_csv": ("cosim.studies.sysid", "read_frf_csv"),
    # sweeps
    "SweepSpec": ("cosim.studies.sweep", "SweepSpec"),
    "run_sweep": ("cosim.studies.sweep", "run_sweep"),
    # FMUs
    "build_fmus": ("cosim.building.pythonfmu", "build_all"),
    "ensure_fmus": ("cosim.building.pythonfmu", "ensure_fmus"),
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name):
    try:
        module, attribute = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'cosim' has no attribute {name!r}") from None
    import importlib

    value = getattr(importlib.import_module(module), attribute)
    globals()[name] = value  # later look-ups do not come here again
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
