"""FMI 2.0 co-simulation FMU of the angle-driven PD driver.

A thin adapter: the physics is `cosim.models.driver.DriverCore`, the interface its `SPEC`.
"""

from eps_fmu import CoreSlave

from cosim.models.driver import DriverCore


class Driver(CoreSlave):
    core_class = DriverCore
