"""The FMI 3.0 native FMUs' binaries for x86_64-linux, x86_64-windows and aarch64-linux run the
parking loop bit for bit alike (issue 32, item 2).

One FMI 3.0 C host source (tests/c_host/fmi3_host.c: Driver, TireLoad, EpsController and EpsPlant,
Gauss-Seidel) is built with cc, with mingw-w64 (run under wine, over the FMUs'
``binaries/x86_64-windows`` DLLs) and with Debian's aarch64 gcc (run under qemu-aarch64, over
``binaries/aarch64-linux``, which FMI 3.0 names a folder for); each prints tau_s after every
step, and the three print the same, which is also what the same loop through fmpy's FMU3Slave
gives.
"""

import os
import shutil
import subprocess
import zipfile
from pathlib import Path

import pytest
from fmpy import read_model_description
from fmpy.fmi3 import FMU3Slave

from cosim.building.compile import compile_c, fmi_headers, host_target
from cosim.building.native import build_all

HOST_SOURCE = Path(__file__).parent / "c_host" / "fmi3_host.c"
ORDER = ("driver", "tire", "controller", "plant")
#: The value references the host takes, by instance, in its order.
REFERENCES = {"driver": ("theta_1", "omega_1", "tau_h"), "tire": ("theta_2", "tau_l"),
              "controller": ("tau_s", "tau_a_ref"),
              "plant": ("tau_h", "tau_a_ref", "tau_l", "theta_1", "omega_1", "theta_2", "tau_s")}
STEPS, STEP = 3000, 1e-4
PLATFORMS = ("x86_64-linux", "x86_64-windows", "aarch64-linux")

pytestmark = [pytest.mark.skipif(host_target() != "x86_64-linux", reason="compares with x86_64 Linux binaries"),
              pytest.mark.needs_cc]


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    """The four FMI 3.0 FMUs of the loop, with the binaries of each platform whose compiler is here, unzipped."""
    built = build_all(tmp_path_factory.mktemp("fmus"), check=True, fmi_version=3,
                      models=("EpsPlant", "EpsController", "TireLoad", "Driver"))
    found = {}
    for instance in ORDER:
        folder = tmp_path_factory.mktemp(instance)
        with zipfile.ZipFile(built[instance]) as archive:
            archive.extractall(folder)
        found[instance] = (folder, read_model_description(str(built[instance])))
    return found


def _arguments(fmus, platform, windows=False):
    arguments = [str(STEPS), repr(STEP)]
    for instance in ORDER:
        folder, md = fmus[instance]
        suffix = ".dll" if platform == "x86_64-windows" else ".so"
        library = folder / "binaries" / platform / f"{md.coSimulation.modelIdentifier}{suffix}"
        assert library.is_file(), library
        arguments += ["Z:" + str(library).replace("/", "\\") if windows else str(library), md.guid]
    for instance in ORDER:
        vr = {v.name: v.valueReference for v in fmus[instance][1].modelVariables}
        arguments += [str(vr[name]) for name in REFERENCES[instance]]
    return arguments


def _host(tmp_path_factory, platform, name):
    output = tmp_path_factory.mktemp(f"fmi3-host-{platform}") / name
    libraries = [] if platform == "x86_64-windows" else ["-ldl"]
    flags = ["-std=c99", "-O2", "-Wall", "-Werror", *(["-static-libgcc"] if platform == "x86_64-windows" else [])]
    return compile_c([HOST_SOURCE], output, flags=flags, include_dirs=[fmi_headers()], libraries=libraries,
                     shared=False, target=platform)


def _tau_s(result):
    assert result.returncode == 0, result.stderr[-3000:]
    values = [float(line) for line in result.stdout.split()]
    assert len(values) == STEPS
    return values


@pytest.fixture(scope="module")
def linux_tau_s(fmus, tmp_path_factory):
    host = _host(tmp_path_factory, "x86_64-linux", "fmi3_host")
    values = _tau_s(subprocess.run(["env", "-i", str(host), *_arguments(fmus, "x86_64-linux")], capture_output=True,
                                   text=True, timeout=300))
    assert max(map(abs, values)) > 0.5  # the wheel is steered: not trivially zero
    return values


def test_the_linux_host_runs_as_fmpy_runs_the_same_fmi3_fmus(fmus, linux_tau_s):
    slaves, vr = {}, {}
    for instance in ORDER:
        folder, md = fmus[instance]
        slave = FMU3Slave(guid=md.guid, unzipDirectory=str(folder), modelIdentifier=md.coSimulation.modelIdentifier,
                          instanceName=instance)
        slave.instantiate()
        slave.enterInitializationMode()
        slave.exitInitializationMode()
        slaves[instance] = slave
        vr[instance] = {v.name: v.valueReference for v in md.modelVariables}
    signal = dict.fromkeys(("theta_1", "omega_1", "theta_2", "tau_s", "tau_h", "tau_l", "tau_a_ref"), 0.0)
    values = []

    def advance(instance, inputs, outputs):
        slave = slaves[instance]
        slave.setFloat64([vr[instance][n] for n in inputs], [signal[n] for n in inputs])
        slave.doStep(t, STEP)
        signal.update(zip(outputs, slave.getFloat64([vr[instance][n] for n in outputs])))

    for k in range(STEPS):
        t = k * STEP
        advance("driver", ("theta_1", "omega_1"), ("tau_h",))
        advance("tire", ("theta_2",), ("tau_l",))
        advance("controller", ("tau_s",), ("tau_a_ref",))
        advance("plant", ("tau_h", "tau_a_ref", "tau_l"), ("theta_1", "omega_1", "theta_2", "tau_s"))
        values.append(signal["tau_s"])
    for slave in slaves.values():
        slave.freeInstance()
    assert values == linux_tau_s


@pytest.mark.needs_wine
def test_the_windows_host_runs_the_x86_64_windows_dlls_under_wine_bit_for_bit_as_linux(fmus, linux_tau_s,
                                                                                      tmp_path_factory):
    host = _host(tmp_path_factory, "x86_64-windows", "fmi3_host.exe")
    prefix = tmp_path_factory.mktemp("wineprefix")
    environment = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "HOME": str(prefix), "WINEPREFIX": str(prefix),
                   "WINEDEBUG": "-all", "WINEDLLOVERRIDES": "mscoree,mshtml=", "LANG": "C.UTF-8"}
    try:
        result = subprocess.run(["wine", str(host), *_arguments(fmus, "x86_64-windows", windows=True)],
                                capture_output=True, text=True, timeout=600, env=environment)
    finally:
        subprocess.run(["wineserver", "-k"], env=environment, capture_output=True, timeout=60)
    assert _tau_s(result) == linux_tau_s


@pytest.mark.needs_qemu_aarch64
@pytest.mark.skipif(shutil.which("readelf") is None, reason="needs binutils")
def test_the_aarch64_host_runs_the_aarch64_linux_binaries_under_qemu_bit_for_bit_as_x86_64(fmus, linux_tau_s,
                                                                                          tmp_path_factory):
    host = _host(tmp_path_factory, "aarch64-linux", "fmi3_host")
    arguments = _arguments(fmus, "aarch64-linux")
    for path in (host, arguments[2]):
        header = subprocess.run(["readelf", "-h", str(path)], capture_output=True, text=True, check=True).stdout
        assert "AArch64" in header, path
    result = subprocess.run(["env", "-i", "qemu-aarch64", "-L", "/usr/aarch64-linux-gnu", str(host), *arguments],
                            capture_output=True, text=True, timeout=600)
    assert _tau_s(result) == linux_tau_s
