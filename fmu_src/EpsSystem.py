"""FMI 2.0 co-simulation FMU of the EPS controller and plant in one, for coarse communication steps.

A thin adapter: the physics is `cosim.models.system.SystemCore` (which steps the plant's and the
controller's cores at the controller's sample time), the interface its `SPEC`.
"""

from eps_fmu import CoreSlave
from pythonfmu.default_experiment import DefaultExperiment

from cosim.models.system import SystemCore


class EpsSystem(CoreSlave):
    core_class = SystemCore
    # Made for coarse communication steps: the default experiment is a vehicle master's 1 ms.
    default_experiment = DefaultExperiment(start_time=0.0, stop_time=4.0, step_size=1e-3)
