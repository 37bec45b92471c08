"""eps-cosim: design and co-simulation of a column-type EPS controller.

After Lee, Kim, Kim, "Controller Design of an Electric Power Steering
System", IEEE TCST 2017.  One topic per module:

core
    Plain-Python time-domain cores (plant, controller, tire, driver) and the
    declarations of their variables: the single source of truth.
build, binary_patch
    Building, validating and caching the four FMI 2.0 co-simulation FMUs;
    the mend of pythonfmu 0.7.0's Linux library that the build applies.
components, master
    FMUs (through fmpy) and cores behind one interface; the fixed-step
    co-simulation master (Gauss-Seidel or Jacobi).
scenarios, metrics, monolithic, plots
    The parking and driving scenarios, the vibration index, the one-loop
    reference simulation, the figures.
analysis, design
    Transfer functions, margins, ||T_zw||, Conditions 1 and 2; the optimised
    lead-lag design.
sysid
    System identification from sine sweeps.
ssp, sweep, bench, reproduce
    SSP export and libcosim; Monte Carlo sweeps on Dask; the benchmark; the
    one-command reproduction report.
paper
    The paper's published numbers, for comparison only.
cli, cliargs, commands
    The ``eps-cosim`` command line.
"""

__version__ = "0.1.0"
