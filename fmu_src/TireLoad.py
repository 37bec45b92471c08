"""FMI 2.0 co-simulation FMU of the tire/road load torque.

A thin adapter: the physics is `cosim.models.tire.TireCore`, the interface its `SPEC`.
"""

from eps_fmu import CoreSlave

from cosim.models.tire import TireCore


class TireLoad(CoreSlave):
    core_class = TireCore
