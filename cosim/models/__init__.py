"""Plain-Python time-domain cores of the EPS components.

They know nothing of FMI and import only the standard library, so that the
same files run inside the FMUs (shipped under a build-specific package name)
and directly in the co-simulation master.
"""

from .base import Core
from .controller import CONTROLLER, ControllerCore
from .driver import DRIVER, DriverCore
from .plant import PLANT, PlantCore
from .system import SYSTEM, SystemCore
from .tire import TIRE, TireCore
from .variables import UNITS, ComponentSpec, ParameterError, Variable
from .vehicle import VEHICLE, VehicleCore

#: Component specification by default instance name.
SPECS = {spec.instance_name: spec for spec in (PLANT, CONTROLLER, TIRE, DRIVER, SYSTEM, VEHICLE)}

#: Core class by default instance name.
CORES = {
    "plant": PlantCore,
    "controller": ControllerCore,
    "tire": TireCore,
    "driver": DriverCore,
    "system": SystemCore,
    "vehicle": VehicleCore,
}

__all__ = [
    "Core", "ComponentSpec", "Variable", "ParameterError", "UNITS", "SPECS", "CORES",
    "PLANT", "CONTROLLER", "TIRE", "DRIVER", "SYSTEM", "VEHICLE",
    "PlantCore", "ControllerCore", "TireCore", "DriverCore", "SystemCore", "VehicleCore",
]
