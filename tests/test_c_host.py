"""A host that is not Python: tests/c_host/fmu_host.c loads the controller FMU with dlopen.

The test compiles the C host with the system compiler, unzips the controller
FMU (into a folder whose name has a space, so the resource URI carries a
``%20``), reads the value references from the modelDescription, and runs the
host in a process that has no Python of its own.  What the host needs, and
what these tests show:

* libpython in the process with global symbols: pythonfmu's library leaves the
  Python C API undefined (no DT_NEEDED, no dlopen of its own); the FMU's entry
  library, which the host loads, needs none of it at load time, so without it
  fmi2Instantiate returns NULL with a message on the logger naming the Python
  the FMU needs and how to load it; ``LD_PRELOAD`` or the host's own
  ``dlopen(libpython, RTLD_GLOBAL)`` (also after that message) both work;
* ``PYTHONHOME`` naming that libpython's installation (sys.prefix is otherwise
  guessed from the first ``python3`` on ``PATH``);
* neither numpy nor an installed pythonfmu: both are blocked on the host's
  ``PYTHONPATH`` here, and the FMU runs from its own ``resources/``.

The printed ``tau_a_ref`` must equal, bit for bit, ``ControllerCore`` fed the
same inputs.
"""

import math
import os
import shutil
import subprocess
import sys
import sysconfig
import urllib.parse
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import pytest

from cosim.building.compile import compile_c, compiler, fmi_headers
from cosim.models import ControllerCore

HOST_SOURCE = Path(__file__).parent / "c_host" / "fmu_host.c"
OLD_PYTHON_SOURCE = Path(__file__).parent / "c_host" / "old_python.c"
COMPILER = shutil.which(compiler()[0])

pytestmark = [
    pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the FMUs ship linux64 binaries"),
    pytest.mark.needs_cc,
]

STEP = 1e-3
V_CAR = 5.0
TS = 4e-4  # a parameter set by the host: 2 or 3 samples per step
TAU_S = [6.0 * math.sin(2 * math.pi * 5 * k * STEP) + 0.5 for k in range(80)]


def _libpython():
    """The shared libpython of the interpreter running the tests."""
    if not sysconfig.get_config_var("Py_ENABLE_SHARED"):
        pytest.skip("this Python is not built with --enable-shared: there is no libpython to load")
    path = Path(sysconfig.get_config_var("LIBDIR")) / sysconfig.get_config_var("INSTSONAME")
    if not path.is_file():
        pytest.skip(f"libpython not found at {path}")
    return path


@pytest.fixture(scope="module")
def host(tmp_path_factory):
    exe = tmp_path_factory.mktemp("c_host") / "fmu_host"
    compile_c([HOST_SOURCE], exe, flags=["-std=c99", "-Wall", "-Wextra", "-Werror", "-O1"],
              include_dirs=[fmi_headers()], libraries=["-ldl"], shared=False)
    return exe


@pytest.fixture(scope="module")
def controller(fmu_paths, tmp_path_factory):
    """The unzipped controller FMU: binary, resource URI, GUID, value references."""
    target = tmp_path_factory.mktemp("c_host_fmu") / "unzipped controller"
    with zipfile.ZipFile(fmu_paths["controller"]) as archive:
        archive.extractall(target)
    root = ET.parse(target / "modelDescription.xml").getroot()
    identifier = root.find("CoSimulation").get("modelIdentifier")
    vr = {v.get("name"): v.get("valueReference")
          for v in root.find("ModelVariables").findall("ScalarVariable")}
    return {
        "binary": target / "binaries" / "linux64" / f"{identifier}.so",
        # file:// + absolute path, percent-encoded (pythonfmu decodes %20 only).
        "uri": "file://" + urllib.parse.quote(str(target / "resources")),
        "guid": root.get("guid"),
        "vr": vr,
    }


@pytest.fixture(scope="module")
def blocker(tmp_path_factory):
    """A PYTHONPATH entry on which ``import numpy`` and ``import pythonfmu`` fail."""
    folder = tmp_path_factory.mktemp("blocked")
    for name in ("numpy", "pythonfmu"):
        (folder / name).mkdir()
        (folder / name / "__init__.py").write_text(f"raise ImportError('{name} is blocked for this test')\n")
    return folder


def _env(blocker, **extra):
    env = {key: value for key, value in os.environ.items()
           if key not in ("LD_PRELOAD", "PYTHONHOME", "PYTHONPATH", "PYTHONSTARTUP")}
    home = sys.base_prefix if sys.base_prefix == sys.base_exec_prefix else \
        f"{sys.base_prefix}:{sys.base_exec_prefix}"
    env.update(PYTHONHOME=home, PYTHONPATH=str(blocker), PYTHONNOUSERSITE="1")
    env.update(extra)
    return env


def _command(host, controller, *options):
    vr = controller["vr"]
    return [str(host), *options, "--real", f"{vr['v_car']}={V_CAR!r}", "--real", f"{vr['Ts']}={TS!r}",
            str(controller["binary"]), controller["uri"], controller["guid"],
            vr["tau_s"], vr["tau_a_ref"], repr(STEP), *(repr(x) for x in TAU_S)]


def _run(command, env):
    return subprocess.run(command, env=env, capture_output=True, text=True, timeout=60)


def _expected():
    core = ControllerCore(Ts=TS, v_car=V_CAR)  # as the host sets them, in initialization mode
    core.initialize(0.0)
    rows = []
    for k, tau_s in enumerate(TAU_S):
        t = k * STEP
        core.tau_s = tau_s
        core.step(t, STEP)
        rows.append((t + STEP, core.tau_a_ref))
    return rows


def _printed(result):
    assert result.returncode == 0, f"exit {result.returncode}\n{result.stderr}"
    rows = [tuple(float(x) for x in line.split()) for line in result.stdout.splitlines()]
    assert len(rows) == len(TAU_S)
    return rows


def test_blocker_blocks(blocker):
    """The environment the host runs in really has neither numpy nor pythonfmu."""
    for name in ("numpy", "pythonfmu"):
        result = subprocess.run([sys.executable, "-c", f"import {name}"], env=_env(blocker),
                                capture_output=True, text=True, timeout=60)
        assert result.returncode != 0 and f"{name} is blocked" in result.stderr


def _logged_error(result):
    """The one error-level line the host's logger printed."""
    (logged,) = [line for line in result.stderr.splitlines() if line.startswith("[c_host] status 3")]
    return logged


def test_without_libpython_instantiation_says_what_the_fmu_needs(host, controller, blocker):
    """The FMU's entry library loads; fmi2Instantiate names the Python needed and how to load it."""
    result = _run(_command(host, controller), _env(blocker))
    assert result.returncode == 4, result.stderr  # the host's code for "fmi2Instantiate failed"
    logged = _logged_error(result)
    assert "fmi2Instantiate: there is no Python in this process" in logged
    version = f"{sys.version_info.major}.{sys.version_info.minor}"
    assert "Python 3.10 or later" in logged and f"built with Python {version}" in logged
    assert f"libpython{version}.so" in logged and "LD_PRELOAD=" in logged and "RTLD_GLOBAL" in logged
    assert "PYTHONHOME" in logged
    assert "the native FMUs (eps-cosim build --native) need no Python" in logged
    assert "undefined symbol" not in result.stderr  # pythonfmu's library was not even tried


def test_the_message_names_the_library_of_the_building_python(host, controller, blocker):
    """On the machine that built the FMU, the LD_PRELOAD it suggests is the one that works."""
    logged = _logged_error(_run(_command(host, controller), _env(blocker)))
    assert f"LD_PRELOAD={_libpython()}" in logged


def test_too_old_a_python_is_refused_by_name(host, controller, blocker, tmp_path):
    old = tmp_path / "libpython3.9.so.1.0"
    compile_c([OLD_PYTHON_SOURCE], old, flags=["-std=c99", "-Wall"])
    result = _run(_command(host, controller), _env(blocker, LD_PRELOAD=str(old)))
    assert result.returncode == 4, result.stderr
    logged = _logged_error(result)
    assert "fmi2Instantiate: the Python in this process is 3.9; this FMU runs its model in Python 3.10 or later" \
        in logged


def test_a_host_that_loads_python_after_the_message_runs_the_fmu(host, controller, blocker):
    """A failed load is not kept: the second fmi2Instantiate, with libpython loaded, works."""
    result = _run(_command(host, controller, "--libpython-on-failure", str(_libpython())), _env(blocker))
    assert "there is no Python in this process" in _logged_error(result)
    assert _printed(result) == _expected()


def test_c_host_with_ld_preload_matches_the_core(host, controller, blocker):
    result = _run(_command(host, controller), _env(blocker, LD_PRELOAD=str(_libpython())))
    expected = _expected()
    assert _printed(result) == expected
    # One Python thread state kept for the host's thread, not one made and freed on every call
    # (pythonfmu runs Python in a thread of its own; OMSimulator's CLI paid a munmap per doStep).
    assert "fmu_host: one thread state: 1" in result.stderr.splitlines()
    # Not a trivial trace: the assist torque follows the sensor torque through the map.
    assert max(abs(y) for _, y in expected) > 10.0


def test_c_host_loading_libpython_itself_matches_the_core(host, controller, blocker):
    result = _run(_command(host, controller, "--libpython", str(_libpython())), _env(blocker))
    assert _printed(result) == _expected()


def test_python_home_decides_where_the_standard_library_is(host, controller, blocker, tmp_path):
    """Without PYTHONHOME, sys.prefix is guessed from the first python3 on PATH.

    A decoy ``python3`` with an empty ``lib/python3.X/`` next to it misleads that
    guess: Py_Initialize cannot find the standard library and ends the whole host
    process inside fmi2Instantiate.  PYTHONHOME overrides the guess.
    """
    decoy = tmp_path / "decoy"
    (decoy / "bin").mkdir(parents=True)
    (decoy / "bin" / "python3").write_text("#!/bin/sh\nexit 1\n")
    (decoy / "bin" / "python3").chmod(0o755)
    stdlib = decoy / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}"
    stdlib.mkdir(parents=True)
    (stdlib / "os.py").write_text("")
    path = f"{decoy / 'bin'}{os.pathsep}{os.environ.get('PATH', '')}"
    command = _command(host, controller, "--libpython", str(_libpython()))

    env = _env(blocker, PATH=path)
    del env["PYTHONHOME"]
    lost = _run(command, env)
    assert lost.returncode != 0 and lost.stdout == ""
    assert "Fatal Python error" in lost.stderr and str(decoy) in lost.stderr

    assert _printed(_run(command, _env(blocker, PATH=path))) == _expected()


def test_instantiate_free_cycles_in_a_c_host_keep_memory_bounded(host, controller, blocker):
    """3000 cycles (after 200 to warm up) grow the host by less than 1 MB (pythonfmu alone: 7.8 MB).

    The run after them is the last reused instance's, and matches the core bit for bit.
    """
    result = _run(_command(host, controller, "--cycles", "3000"), _env(blocker, LD_PRELOAD=str(_libpython())))
    assert _printed(result) == _expected()
    (line,) = [line for line in result.stderr.splitlines() if " cycles grew the resident size by " in line]
    grown = int(line.split(" by ")[1].split()[0])
    assert grown < 1 << 20, line
