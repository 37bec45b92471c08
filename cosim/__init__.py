"""eps-cosim: design and co-simulation of a column-type EPS controller.

Modules
-------
core
    Plain-Python time-domain cores (plant, controller, tire, driver) and the
    declarations of their variables.
build
    Building and validating the four FMI 2.0 co-simulation FMUs.
paper
    The reference paper's published numbers, for comparison.
"""

__version__ = "0.1.0"
