"""FMI 2.0 co-simulation FMU of the two-mass EPS steering plant.

A thin adapter: the physics is `cosim.models.plant.PlantCore`, the interface its `SPEC`.
"""

from eps_fmu import CoreSlave

from cosim.models.plant import PlantCore


class EpsPlant(CoreSlave):
    core_class = PlantCore
