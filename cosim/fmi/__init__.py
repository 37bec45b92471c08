"""Hosting FMI 2.0 co-simulation FMUs.

component
    :class:`FmuComponent`: an FMU as a component of the master, through fmpy.
fmi_stage
    The C helper (``fmi_stage.c``) that makes an FMU's calls of a step.
compile
    Compiling the project's C sources, with the FMI 2.0 headers that fmpy ships.
"""

from .component import FmuComponent, extract_fmu, fmi2_callbacks, missing_slave_script

__all__ = ["FmuComponent", "extract_fmu", "fmi2_callbacks", "missing_slave_script"]
