"""FMI 2.0 co-simulation FMU of the EPS controller (torque map and lead-lag cascade).

A thin adapter: the physics is `cosim.models.controller.ControllerCore`, the interface its `SPEC`.
"""

from eps_fmu import CoreSlave

from cosim.models.controller import ControllerCore


class EpsController(CoreSlave):
    core_class = ControllerCore
