"""SSP 1.0 files of the EPS loop: export, import, and running them with our master or libcosim.

ssd
    The SSD model (:class:`SspSystem`, :class:`SspComponent`), writing and
    reading ``SystemStructure.ssd``.
export
    A scenario as an ``.ssp`` archive.
simulation
    Running an SSP with our master.
libcosim
    Running an SSP with libcosim, in a child process by default.
"""

from cosim.ssp.export import export_ssp
from cosim.ssp.libcosim import LibcosimError, run_ssp_with_libcosim
from cosim.ssp.simulation import SspResult, build_ssp_master, run_ssp
from cosim.ssp.ssd import (
    FMU_TYPE,
    NAMESPACES,
    OSP_ANNOTATION_TYPE,
    SSD_NAME,
    SspComponent,
    SspSystem,
    read_ssp,
    write_ssd,
)

__all__ = [
    "NAMESPACES",
    "FMU_TYPE",
    "OSP_ANNOTATION_TYPE",
    "SSD_NAME",
    "LibcosimError",
    "SspComponent",
    "SspSystem",
    "SspResult",
    "export_ssp",
    "write_ssd",
    "read_ssp",
    "build_ssp_master",
    "run_ssp",
    "run_ssp_with_libcosim",
]
