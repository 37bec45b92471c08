"""Shared fixtures: FMUs built once per test session into a private cache."""

import os
import tempfile

import pytest

# Tests never read or write the user's FMU cache.
os.environ.setdefault("EPS_COSIM_CACHE", tempfile.mkdtemp(prefix="eps_cosim_test_cache_"))

# In CI the property tests draw the same examples every run, so that a landing
# never depends on luck; on a developer's machine they explore anew each run.
if os.environ.get("CI"):
    from hypothesis import settings

    settings.register_profile("ci", derandomize=True)
    settings.load_profile("ci")


@pytest.fixture(scope="session")
def fmu_paths():
    """Path of each built and validated FMU, by instance name (plant, controller, tire, driver)."""
    from cosim.build import ensure_fmus

    return ensure_fmus()


@pytest.fixture(scope="session")
def native_fmu_paths():
    """Path of each built and validated native (C source-code) FMU, by instance name."""
    from cosim.fmi.native import ensure_native_fmus

    return ensure_native_fmus()
