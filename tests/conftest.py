"""Shared fixtures: FMUs built once per test session into a private cache."""

import os
import tempfile

import pytest

# Tests never read or write the user's FMU cache.
os.environ.setdefault("EPS_COSIM_CACHE", tempfile.mkdtemp(prefix="eps_cosim_test_cache_"))


@pytest.fixture(scope="session")
def fmu_paths():
    """Path of each built and validated FMU, by instance name (plant, controller, tire, driver)."""
    from cosim.build import ensure_fmus

    return ensure_fmus()
