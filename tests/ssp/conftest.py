"""Fixtures of the SSP tests: the parking scenario exported once per module, and its runs."""


import pytest
from ssp_helpers import RECORD, STOP, _jacobi

from cosim.ssp import export_ssp, run_ssp_with_libcosim


@pytest.fixture(scope="module")
def parking_ssp(fmu_paths, tmp_path_factory):
    return export_ssp(tmp_path_factory.mktemp("ssp") / "parking.ssp", "parking", stop_time=STOP,
                      fmu_paths=fmu_paths)


@pytest.fixture(scope="module")
def libcosim_run(parking_ssp):
    """libcosim on the file, in a child process; step and stop time from the file."""
    return run_ssp_with_libcosim(parking_ssp, record=RECORD, timeout=600)


@pytest.fixture(scope="module")
def jacobi_run(parking_ssp):
    return _jacobi(parking_ssp)
