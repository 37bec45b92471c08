"""FMI 2.0 co-simulation FMU of the linear single-track vehicle that gives the steering load.

A thin adapter: the physics is `cosim.models.vehicle.VehicleCore`, the interface its `SPEC`.
"""

from eps_fmu import CoreSlave
from pythonfmu.default_experiment import DefaultExperiment

from cosim.models.vehicle import VehicleCore


class Vehicle(CoreSlave):
    core_class = VehicleCore
    # Made for coarse communication steps: the default experiment is the vehicle's 1 ms sub-step.
    default_experiment = DefaultExperiment(start_time=0.0, stop_time=4.0, step_size=1e-3)
