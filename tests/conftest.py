"""Shared fixtures: FMUs built once per test session into a private cache; the markers of tests that need tools."""

import atexit
import importlib.util
import os
import shutil
import tempfile

import pytest

# The session's temporary files (FMUs that fmpy unzips, pytest's tmp_path, the FMU cache) go
# into one folder of its own, removed when the session ends: a run of the suite leaves
# nothing in the user's TMPDIR. Subprocesses inherit it through TMPDIR.
_SESSION_TMP = tempfile.mkdtemp(prefix="eps_cosim_tests_")
os.environ["TMPDIR"] = _SESSION_TMP
tempfile.tempdir = _SESSION_TMP
atexit.register(shutil.rmtree, _SESSION_TMP, True)

# Tests never read or write the user's FMU cache.
os.environ.setdefault("EPS_COSIM_CACHE", os.path.join(_SESSION_TMP, "fmu-cache"))

# A run's figure is drawn in this process unless a test asks for the figure process
# (tests/test_figure_worker.py): a child Python per run would cost the suite's runs a
# matplotlib import each.
os.environ.setdefault("EPS_COSIM_FIGURE_PROCESS", "0")

# In CI the property tests draw the same examples every run, so that a landing
# never depends on luck; on a developer's machine they explore anew each run.
if os.environ.get("CI"):
    from hypothesis import settings

    settings.register_profile("ci", derandomize=True)
    settings.load_profile("ci")


def _tool_missing():
    """``{marker: reason}`` for the markers whose tool is missing here."""
    from cosim.building.compile import compiler

    missing = {}
    if shutil.which(compiler()[0]) is None:
        missing["needs_cc"] = "no C compiler ($CC or cc) on PATH (.ci/run installs one)"
    if shutil.which("valgrind") is None:
        missing["needs_valgrind"] = "valgrind is not installed (.ci/run installs it)"
    if importlib.util.find_spec("libcosimpy") is None:
        missing["needs_libcosim"] = "libcosimpy is not installed (it is in the test extra)"
    missing.update(_cross_tools_missing())
    return missing


def _cross_tools_missing():
    """``{marker: reason}`` for the cross-platform markers whose compiler or runner is missing."""
    from cosim.building.compile import target_problem

    missing = {}
    windows, aarch64 = target_problem("x86_64-windows"), target_problem("aarch64-linux")
    if windows:
        missing["needs_mingw"] = f"cannot compile for x86_64-windows: {windows} (.ci/run installs it)"
    if windows or shutil.which("wine") is None:
        missing["needs_wine"] = (f"cannot compile for x86_64-windows: {windows}" if windows
                                 else "wine is not installed") + " (.ci/run installs it)"
    if aarch64 or shutil.which("qemu-aarch64") is None:
        missing["needs_qemu_aarch64"] = (f"cannot compile for aarch64-linux: {aarch64}" if aarch64
                                         else "qemu-aarch64 is not installed (qemu-user)") + " (.ci/run installs it)"
    return missing


def pytest_collection_modifyitems(config, items):
    """Skip a test marked ``needs_cc``, ``needs_valgrind``, ``needs_libcosim``, ``needs_mingw``, ``needs_wine``
    or ``needs_qemu_aarch64`` without its tool, except in CI.

    CI (``$CI`` set) installs every tool, so there a missing one fails the test instead of skipping it.
    """
    if os.environ.get("CI"):
        return
    missing = _tool_missing()
    for item in items:
        for marker, reason in missing.items():
            if item.get_closest_marker(marker) is not None:
                item.add_marker(pytest.mark.skip(reason=reason))



@pytest.fixture(scope="session")
def fmu_paths():
    """Path of each built and validated FMU, by instance name (plant, controller, tire, driver)."""
    from cosim.building.pythonfmu import ensure_fmus

    return ensure_fmus()


@pytest.fixture(scope="session")
def native_fmu_paths():
    """Path of each built and validated native (C source-code) FMU, by instance name."""
    from cosim.building.native import ensure_native_fmus

    return ensure_native_fmus()


@pytest.fixture(scope="session")
def native3_fmu_paths():
    """Path of each built and validated FMI 3.0 native FMU, by instance name."""
    from cosim.building.native import ensure_native_fmus

    return ensure_native_fmus(3)
