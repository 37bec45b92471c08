"""Plain-Python time-domain cores of the EPS components.

They know nothing of FMI and import only the standard library, so that the
same files run inside the FMUs (shipped under a build-specific package name)
and directly in the co-simulation master.
"""

from .base import Core
from .controller import CONTROLLER, ControllerCore
from .driver import DRIVER, DriverCore
from .plant import PLANT, PlantCore
from .tire import TIRE, TireCore
from .variables import UNITS, ComponentSpec, ParameterError, Variable

#: Component specification by default instance name.
SPECS = {spec.instance_name: spec for spec in (PLANT, CONTROLLER, TIRE, DRIVER)}

#: Core class by default instance name.
CORES = {
    "plant": PlantCore,
    "controller": ControllerCore,
    "tire": TireCore,
    "driver": DriverCore,
}

__all__ = [
    "Core", "ComponentSpec", "Variable", "ParameterError", "UNITS", "SPECS", "CORES",
    "PLANT", "CONTROLLER", "TIRE", "DRIVER",
    "PlantCore", "ControllerCore", "TireCore", "DriverCore",
]
