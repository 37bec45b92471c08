"""The native FMUs' binaries for other platforms run the parking loop bit for bit as on x86_64 Linux.

One C host source (tests/c_host/native_host.c) is built three times: with cc, with mingw-w64 (run
under wine, over the FMUs' ``binaries/win64`` DLLs) and with Debian's aarch64 gcc (run under
qemu-aarch64, over the FMUs' sources compiled for aarch64-linux, as an FMI 2.0 host there does:
FMI 2.0 names no folder for them). Each prints tau_s after every step as %.17g; the three runs
print the same values. The sources are compiled without FP contraction (C_FLAGS has
-ffp-contract=off), which aarch64's fused multiply-add would otherwise change.

Two loops: parking (the four FMUs at 0.1 ms: the plant's tanh, the driver's sin and cos), and
EpsSystem, the Vehicle and the Driver at 1 ms (driving-vehicle: EpsSystem's filter design with
tan, sqrt and pow, the vehicle's atan), so that every libm function the cores call is run.
"""

import os
import shutil
import subprocess
import zipfile
from pathlib import Path

import pytest
from helpers import host_arguments

from cosim.building.compile import compile_c, fmi_headers, host_target, target_compiler
from cosim.building.native import build_all, compile_library

HOST_SOURCE = Path(__file__).parent / "c_host" / "native_host.c"
#: The loops run: (scenario, EpsSystem in place of the controller and plant, recorded output, stop, step).
LOOPS = {"parking": ("parking", False, ("plant", "tau_s"), 0.5, 1e-4),
         "driving-vehicle-system": ("driving-vehicle", True, ("system", "tau_s"), 2.0, 1e-3)}

pytestmark = [pytest.mark.skipif(host_target() != "x86_64-linux", reason="compares with x86_64 Linux binaries"),
              pytest.mark.needs_cc]


def _host(tmp_path_factory, platform, name):
    """native_host compiled for ``platform`` (with -Wall -Werror, as the Linux one)."""
    output = tmp_path_factory.mktemp(f"host-{platform}") / name
    libraries = [] if platform == "x86_64-windows" else ["-ldl", "-lm"]
    flags = ["-std=c99", "-O2", "-Wall", "-Werror", *(["-static-libgcc"] if platform == "x86_64-windows" else [])]
    return compile_c([HOST_SOURCE], output, flags=flags, include_dirs=[fmi_headers()], libraries=libraries,
                     shared=False, target=platform)


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    """The six native FMUs, with linux64 and, when mingw-w64 is here, win64 binaries."""
    platforms = ["x86_64-linux"] + (["x86_64-windows"] if shutil.which("x86_64-w64-mingw32-gcc") else [])
    return build_all(tmp_path_factory.mktemp("fmus"), check=False, platforms=platforms)


def _arguments(loop, fmus, folder, **options):
    scenario, system, record, stop, step = LOOPS[loop]
    return host_arguments(fmus, folder, stop, step, record=record, scenario=scenario, system=system, **options)


def _libraries(arguments):
    """The libraries named by the --fmu arguments."""
    return [arguments[k + 2] for k, argument in enumerate(arguments) if argument == "--fmu"]


def _tau_s(result, loop):
    assert result.returncode == 0, result.stderr[-3000:]
    rows = [line.split() for line in result.stdout.splitlines()]
    _, _, _, stop, step = LOOPS[loop]
    assert len(rows) == round(stop / step)
    return [(float(time), float(value)) for time, value in rows]


@pytest.fixture(scope="module")
def linux_tau_s(fmus, tmp_path_factory):
    """``{loop: [(time, tau_s)]}`` of each loop in the Linux host over the linux64 binaries."""
    host = _host(tmp_path_factory, "x86_64-linux", "native_host")
    found = {}
    for loop in LOOPS:
        folder = tmp_path_factory.mktemp(f"linux-{loop}")
        result = subprocess.run(["env", "-i", str(host), *_arguments(loop, fmus, folder)],
                                capture_output=True, text=True, timeout=300)
        found[loop] = _tau_s(result, loop)
        assert "python symbols: absent" in result.stderr
        assert max(abs(value) for _, value in found[loop]) > 0.5  # the wheel is steered: not trivially zero
    return found


@pytest.fixture(scope="module")
def wine(tmp_path_factory):
    """The environment of a 64-bit wine with a prefix of its own, its wineserver ended afterwards."""
    prefix = tmp_path_factory.mktemp("wineprefix")
    environment = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "HOME": str(prefix), "WINEPREFIX": str(prefix),
                   "WINEDEBUG": "-all", "WINEDLLOVERRIDES": "mscoree,mshtml=", "LANG": "C.UTF-8"}
    yield environment
    subprocess.run(["wineserver", "-k"], env=environment, capture_output=True, timeout=60)


@pytest.fixture(scope="module")
def windows_host(tmp_path_factory):
    return _host(tmp_path_factory, "x86_64-windows", "native_host.exe")


@pytest.mark.needs_wine
@pytest.mark.parametrize("loop", LOOPS)
def test_the_windows_build_of_the_host_runs_the_win64_dlls_under_wine_bit_for_bit_as_linux(
        fmus, linux_tau_s, wine, windows_host, tmp_path, loop):
    arguments = _arguments(loop, fmus, tmp_path, binaries="win64", windows=True)
    assert all(library.startswith("Z:\\") and library.endswith(".dll") for library in _libraries(arguments))
    result = subprocess.run(["wine", str(windows_host), *arguments], capture_output=True, text=True, timeout=600,
                            env=wine)
    assert "python symbols: not checked" in result.stderr
    assert _tau_s(result, loop) == linux_tau_s[loop]


def _with_aarch64_binaries(path, folder):
    """A copy of the FMU ``path`` in ``folder`` with ``binaries/aarch64-linux/<id>.so`` compiled from its
    ``sources/`` (the build's own flags, for aarch64-linux)."""
    unzipped = folder / "unzipped"
    with zipfile.ZipFile(path) as archive:
        archive.extractall(unzipped)
        names = archive.namelist()
    model = path.stem
    library = folder / f"{model}.so"
    sources = unzipped / "sources"
    compile_library(sorted(sources.glob("*.c")), library, include_dirs=(sources, fmi_headers()),
                    target="aarch64-linux")
    copy = folder / path.name
    with zipfile.ZipFile(path) as archive, zipfile.ZipFile(copy, "w") as out:
        for name in names:
            out.writestr(name, archive.read(name))
        out.write(library, f"binaries/aarch64-linux/{model}.so")
    return copy


def _elf_machine(path):
    header = subprocess.run(["readelf", "-h", str(path)], capture_output=True, text=True, check=True).stdout
    return next(line.split(":", 1)[1].strip() for line in header.splitlines() if "Machine:" in line)


@pytest.fixture(scope="module")
def aarch64(fmus, tmp_path_factory):
    """``(host, {instance: FMU})``: the host built for aarch64-linux, and copies of the FMUs with
    aarch64-linux binaries compiled from their sources (the tests are marked needs_qemu_aarch64)."""
    host = _host(tmp_path_factory, "aarch64-linux", "native_host")
    return host, {instance: _with_aarch64_binaries(path, tmp_path_factory.mktemp(f"aarch64-{instance}"))
                  for instance, path in fmus.items()}


@pytest.mark.needs_qemu_aarch64
@pytest.mark.skipif(shutil.which("readelf") is None, reason="needs binutils")
@pytest.mark.parametrize("loop", LOOPS)
def test_the_aarch64_build_of_the_host_runs_aarch64_binaries_under_qemu_bit_for_bit_as_x86_64(
        aarch64, linux_tau_s, tmp_path, loop):
    host, fmus = aarch64
    arguments = _arguments(loop, fmus, tmp_path, binaries="aarch64-linux")
    assert {_elf_machine(library) for library in [host, *_libraries(arguments)]} == {"AArch64"}
    sysroot = Path("/usr/aarch64-linux-gnu")
    result = subprocess.run(["env", "-i", "qemu-aarch64", "-L", str(sysroot), str(host), *arguments],
                            capture_output=True, text=True, timeout=600)
    assert "python symbols: absent" in result.stderr
    assert _tau_s(result, loop) == linux_tau_s[loop]


def test_the_cross_compilers_are_the_debian_ones():
    """What .ci/run installs is what the targets call."""
    ci = (Path(__file__).parents[1] / ".ci" / "run").read_text()
    assert target_compiler("x86_64-windows") == ["x86_64-w64-mingw32-gcc"]
    assert target_compiler("aarch64-linux") == ["aarch64-linux-gnu-gcc"]
    for package in ("gcc-mingw-w64-x86-64", "wine wine64", "gcc-aarch64-linux-gnu", "libc6-dev-arm64-cross",
                    "qemu-user"):
        assert package in ci, package
