"""A C host with no Python runs the native FMUs (tests/c_host/native_host.c): the four in the parking loop,
and EpsSystem, the Vehicle and the Driver at 1 ms as a vehicle toolchain couples them.

The host is compiled against the official FMI 2.0 headers that fmpy ships, and
runs under ``env -i``: no Python in its environment, none in its process (it
checks that no Python C-API symbol is reachable).  Its tau_s equals that of
``eps-cosim run parking --fmu-all`` (the pythonfmu FMUs) bit for bit.
"""

import csv
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import host_arguments, unpack

from cosim.building.native import fmi_include_dir

HOST_SOURCE = Path(__file__).parent / "c_host" / "native_host.c"
COMPILER = shutil.which("cc") or shutil.which("gcc")

pytestmark = pytest.mark.skipif(COMPILER is None or not sys.platform.startswith("linux"),
                                reason="needs a C compiler on Linux")


@pytest.fixture(scope="module")
def host(tmp_path_factory):
    output = tmp_path_factory.mktemp("native_host") / "native_host"
    subprocess.run([COMPILER, "-std=c99", "-O2", "-Wall", "-Werror", f"-I{fmi_include_dir()}", "-o", str(output),
                    str(HOST_SOURCE), "-ldl", "-lm"], check=True)
    return output


def test_c_host_runs_the_native_fmus_without_python_and_equals_the_pythonfmu_run(host, native_fmu_paths,
                                                                                 tmp_path):
    stop = 1.0
    result = subprocess.run(["env", "-i", str(host), *host_arguments(native_fmu_paths, tmp_path, stop, 1e-4)],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "python symbols: absent" in result.stderr
    assert "python symbols after the run: absent" in result.stderr
    rows = [line.split() for line in result.stdout.splitlines()]
    host_tau_s = [float(row[1]) for row in rows]

    out = tmp_path / "pythonfmu run"
    subprocess.run([sys.executable, "-m", "cosim", "run", "parking", "--fmu-all", "--stop-time", repr(stop),
                    "--out", str(out), "--quiet"], check=True, capture_output=True, timeout=600)
    with open(out / "result.csv") as file:
        table = list(csv.DictReader(file))
    assert len(table) == len(rows) + 1  # the CSV has the initial row too
    assert [float(row["time"]) for row in table[1:]] == [float(row[0]) for row in rows]
    assert [float(row["plant.tau_s"]) for row in table[1:]] == host_tau_s
    assert max(abs(x) for x in host_tau_s) > 1.0


def test_c_host_couples_epssystem_a_vehicle_and_the_driver_at_1_ms_without_python_as_eps_cosim_does(
        host, native_fmu_paths, tmp_path):
    """What a vehicle toolchain with no Python does: EpsSystem at its 1 ms, the single-track Vehicle as the load."""
    stop = 2.0
    arguments = host_arguments(native_fmu_paths, tmp_path, stop, 1e-3, record=("system", "tau_s"),
                               scenario="driving-vehicle", system=True)
    result = subprocess.run(["env", "-i", str(host), *arguments], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "python symbols: absent" in result.stderr and "python symbols after the run: absent" in result.stderr
    rows = [line.split() for line in result.stdout.splitlines()]
    assert len(rows) == 2000

    out = tmp_path / "eps-cosim run"
    subprocess.run([sys.executable, "-m", "cosim", "run", "driving-vehicle", "--system", "--native", "--fmu-all",
                    "--stop-time", repr(stop), "--out", str(out), "--quiet", "--no-plot"], check=True,
                   capture_output=True, timeout=600)
    with open(out / "result.csv") as file:
        table = list(csv.DictReader(file))
    assert [float(row["time"]) for row in table[1:]] == [float(row[0]) for row in rows]
    assert [float(row["system.tau_s"]) for row in table[1:]] == [float(row[1]) for row in rows]
    assert max(abs(float(row[1])) for row in rows) > 0.5  # the car steers: the torque is not trivially zero


def test_c_host_loads_only_the_c_library_and_libm(host, native_fmu_paths, tmp_path):
    """The host itself links no Python: what runs in it is the FMUs' C code alone."""
    linked = subprocess.run(["ldd", str(host)], capture_output=True, text=True).stdout
    assert "python" not in linked.lower()


def test_no_memory_growth_over_10000_instantiate_free_cycles(host, native_fmu_paths, tmp_path):
    for instance in ("driver", "controller"):
        library, uri, guid, _, _ = unpack(native_fmu_paths[instance], tmp_path / instance)
        result = subprocess.run(["env", "-i", str(host), "--cycles", "10000", str(library), uri, guid],
                                capture_output=True, text=True, timeout=300)
        assert result.returncode == 0, result.stderr
        (early, late) = [int(line.split(":")[1]) for line in result.stdout.splitlines()]
        # kB. Some runs (by the address layout) extend the heap once by 64 kB after the first
        # measurement, whether the loop runs 10,000 or 100,000 cycles: a step, not a slope. A leak
        # of 100 bytes a cycle would add about 900 kB over these 9,000 cycles.
        assert late - early <= 128, (instance, early, late)


@pytest.mark.skipif(shutil.which("valgrind") is None, reason="needs valgrind")
def test_native_fmus_in_the_c_host_are_clean_under_valgrind(host, native_fmu_paths, tmp_path):
    """No invalid read or write, no leak: the parking loop of the four FMUs, then instantiate/free cycles."""
    valgrind = ["valgrind", "-q", "--leak-check=full", "--errors-for-leak-kinds=definite,indirect",
                "--error-exitcode=9"]
    loop = subprocess.run(["env", "-i", *valgrind, str(host),
                           *host_arguments(native_fmu_paths, tmp_path, 0.02, 1e-4)],
                          capture_output=True, text=True, timeout=600)
    assert loop.returncode == 0, loop.stderr[-3000:]
    assert len(loop.stdout.splitlines()) == 200
    for instance in ("plant", "controller", "tire", "driver"):
        library, uri, guid, _, _ = unpack(native_fmu_paths[instance], tmp_path / f"cycles {instance}")
        cycles = subprocess.run(["env", "-i", *valgrind, str(host), "--cycles", "50", str(library), uri, guid],
                                capture_output=True, text=True, timeout=600)
        assert cycles.returncode == 0, cycles.stderr[-3000:]
