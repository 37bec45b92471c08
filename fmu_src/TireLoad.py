"""FMI 2.0 co-simulation FMU of the tire/road load torque.

A thin adapter: the physics is `cosim.core.tire.TireCore`, the interface its `SPEC`.
"""

from eps_fmu import CoreSlave

from cosim.core.tire import TireCore


class TireLoad(CoreSlave):
    core_class = TireCore
