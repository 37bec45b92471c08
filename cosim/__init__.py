"""eps-cosim: design and co-simulation of a column-type EPS controller.

After Lee, Kim, Kim, "Controller Design of an Electric Power Steering
System", IEEE TCST 2017.  One topic per module (``docs/architecture.md``
has the full table):

core
    Plain-Python time-domain cores (plant, controller, tire, driver) and the
    declarations of their variables: the single source of truth.
build, binary_patch
    Building, validating and caching the four FMI 2.0 co-simulation FMUs;
    the mend of pythonfmu 0.7.0's Linux library that the build applies.
fmi
    Hosting FMUs: :class:`~cosim.fmi.FmuComponent`, the C helper that makes
    an FMU's calls of a step, and the one routine that compiles C.
components, master
    The component interface, cores and signal sources as components; the
    fixed-step co-simulation master (Gauss-Seidel or Jacobi).
scenarios, scenario_file, metrics, monolithic, plots
    The parking and driving scenarios and scenario files (TOML), the
    vibration index, the one-loop reference simulation, the figures.
analysis, design
    Transfer functions, margins, ||T_zw||, Conditions 1 and 2; the optimised
    lead-lag design.
sysid
    System identification from sine tests (model, experiment, fit, files, plots).
ssp
    SSP 1.0 files: the SSD model, export, running with our master and with libcosim.
sweep
    Monte Carlo sweeps on Dask (specification, evaluation, result store, execution, summary).
bench, reproduce
    The benchmark; the one-command reproduction report.
paper
    The paper's published numbers, for comparison only.
cli, cliargs, commands, docs
    The ``eps-cosim`` command line; the reference pages generated from the declarations.
"""

__version__ = "0.1.0"

# The Python API: the names a notebook needs, imported on first use (PEP 562),
# so that ``import cosim`` and ``eps-cosim --help`` do not load numpy, scipy or
# matplotlib.  docs/api.md documents each one.
_EXPORTS = {
    # scenarios and co-simulation
    "run_scenario": ("cosim.scenarios", "run_scenario"),
    "ScenarioResult": ("cosim.scenarios", "ScenarioResult"),
    "SCENARIOS": ("cosim.scenarios", "SCENARIOS"),
    "load_scenario_file": ("cosim.scenario_file", "load"),
    "run_scenario_file": ("cosim.scenario_file", "run"),
    "TABLE_IV": ("cosim.paper", "TABLE_IV"),
    # linear analysis and design
    "analyze": ("cosim.analysis", "analyze"),
    "margins": ("cosim.analysis", "margins"),
    "hinf_tzw": ("cosim.analysis", "hinf_tzw"),
    "hinf_tzw_with_delay": ("cosim.analysis", "hinf_tzw_with_delay"),
    "bode_data": ("cosim.analysis", "bode_data"),
    "plot_bode": ("cosim.analysis", "plot_bode"),
    "analysis_table": ("cosim.analysis", "analysis_table"),
    "design_controller": ("cosim.design", "design"),
    # identification
    "identify": ("cosim.sysid", "identify"),
    "identify_synthetic": ("cosim.sysid", "identify_synthetic"),
    "read_frf_csv": ("cosim.sysid", "read_frf_csv"),
    # sweeps
    "SweepSpec": ("cosim.sweep", "SweepSpec"),
    "run_sweep": ("cosim.sweep", "run_sweep"),
    # FMUs
    "build_fmus": ("cosim.build", "build_all"),
    "ensure_fmus": ("cosim.build", "ensure_fmus"),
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
