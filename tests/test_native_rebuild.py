"""The native FMUs' sources compile elsewhere: fmpy's compiler rebuilds each binary from ``sources/`` alone.

fmpy.build.build_platform_binary (cmake and the system C compiler, the
official FMI headers of fmpy) compiles the files the modelDescription
lists under <SourceFiles> (FMI 3.0: sources/buildDescription.xml); the rebuilt
FMUs must give the cores' results bit for bit.
"""

import shutil
import zipfile

import numpy as np
import pytest

from cosim.scenarios.runner import run_scenario

pytestmark = pytest.mark.skipif(shutil.which("cmake") is None, reason="fmpy's source-code build needs cmake")

#: What a tool compiling the sources must pass (see docs/native-fmus.md): no contraction into
#: fused multiply-adds; libm for tanh, sin and cos (fmpy's CMakeLists does not link it).
CMAKE_OPTIONS = {"CMAKE_C_FLAGS:STRING": "-ffp-contract=off", "CMAKE_SHARED_LINKER_FLAGS:STRING": "-lm"}


def rebuild(path, folder):
    """Unzip the FMU without its binaries, compile them with fmpy, zip it again."""
    from fmpy.build import build_platform_binary

    unpacked = folder / path.stem
    with zipfile.ZipFile(path) as archive:
        for name in archive.namelist():
            if not name.startswith("binaries/"):
                archive.extract(name, unpacked)
    build_platform_binary(unpacked, build_dir=None, cmake_options=dict(CMAKE_OPTIONS))
    libraries = list((unpacked / "binaries").rglob("*.so"))
    assert [p.name for p in libraries] == [f"{path.stem}.so"]
    target = folder / f"{path.stem}.fmu"
    with zipfile.ZipFile(target, "w", zipfile.ZIP_DEFLATED) as archive:
        for file in sorted(unpacked.rglob("*")):
            if file.is_file():
                archive.write(file, file.relative_to(unpacked).as_posix())
    return target


def test_fmpy_rebuilds_the_loops_native_fmus_from_their_sources_with_the_same_results(native_fmu_paths, tmp_path):
    loop = ("plant", "controller", "tire", "driver")
    rebuilt = {instance: rebuild(native_fmu_paths[instance], tmp_path) for instance in loop}
    all_fmus = loop
    cores = run_scenario("parking", controller=3, fmus=(), stop_time=0.6)
    again = run_scenario("parking", controller=3, fmus=all_fmus, fmu_paths=rebuilt, stop_time=0.6)
    driving = run_scenario("driving", fmus=(), stop_time=0.4, algorithm="jacobi")
    driving_again = run_scenario("driving", fmus=all_fmus, fmu_paths=rebuilt, stop_time=0.4, algorithm="jacobi")
    for expected, got in ((cores, again), (driving, driving_again)):
        for name in expected.data.dtype.names:
            assert np.array_equal(expected.data[name], got.data[name]), name
    system = {"system": rebuild(native_fmu_paths["system"], tmp_path),
              "vehicle": rebuild(native_fmu_paths["vehicle"], tmp_path), "driver": rebuilt["driver"]}
    kw = dict(system=True, stop_time=0.3, step=1e-3)
    expected = run_scenario("driving-vehicle", fmus=(), **kw)
    got = run_scenario("driving-vehicle", fmus=tuple(system), fmu_paths=system, **kw)
    for name in expected.data.dtype.names:
        assert np.array_equal(expected.data[name], got.data[name]), name


def test_fmpy_rebuilds_the_fmi3_fmus_from_their_sources_and_build_description_with_the_same_results(
        native3_fmu_paths, tmp_path):
    """An FMI 3.0 source FMU lists its sources in sources/buildDescription.xml, which fmpy compiles."""
    loop = ("plant", "controller", "tire", "driver")
    rebuilt = {instance: rebuild(native3_fmu_paths[instance], tmp_path) for instance in loop}
    cores = run_scenario("parking", controller=3, fmus=(), stop_time=0.3)
    again = run_scenario("parking", controller=3, fmus=loop, fmu_paths=rebuilt, stop_time=0.3)
    for name in cores.data.dtype.names:
        assert np.array_equal(cores.data[name], again.data[name]), name
