"""The platforms the native FMUs are compiled for: the targets of cosim.building.compile, the choice of
cosim.building.native.choose_platforms, ``build --native --platforms`` and the Windows DLLs as products.

Running the binaries (the parking loop under wine and qemu-aarch64) is tests/test_cross_platform.py.
"""

import shutil
import subprocess
import zipfile

import pytest
from helpers import usage_error

import cosim.building.compile as compile_module
from cosim.building.compile import (
    TARGETS,
    CompileError,
    available_targets,
    compile_c,
    host_target,
    target,
    target_compiler,
    target_problem,
)
from cosim.building.native import (
    NATIVE_MODELS,
    PLATFORMS,
    NativeBuildError,
    binaries_folder,
    build_all,
    build_fmu,
    choose_platforms,
)
from cosim.building.pythonfmu import validate
from cosim.cli.main import main

HOST = host_target()
needs_x86_64_linux = pytest.mark.skipif(HOST != "x86_64-linux", reason="the build machine here is x86_64 Linux")


def _without(monkeypatch, *commands):
    """As if ``commands`` (compilers) were not installed."""
    which = shutil.which
    monkeypatch.setattr(compile_module.shutil, "which", lambda name: None if name in commands else which(name))


def test_targets_are_named_by_fmi3_platform_tuples_and_fmi2_folders():
    assert {"x86_64-linux", "x86_64-windows", "aarch64-linux"} <= set(TARGETS)
    assert target("win64") is target("x86_64-windows") is TARGETS["x86_64-windows"]
    assert target("linux64").name == "x86_64-linux"
    assert (target("x86_64-windows").suffix, target("x86_64-windows").fmi2_folder) == (".dll", "win64")
    assert (target("aarch64-linux").suffix, target("aarch64-linux").fmi2_folder) == (".so", None)
    assert target("x86_64-windows").cross_compiler == "x86_64-w64-mingw32-gcc"
    assert target("aarch64-linux").cross_compiler == "aarch64-linux-gnu-gcc"
    with pytest.raises(ValueError, match="unknown platform 'linux32'; known: x86_64-linux, x86_64-windows"):
        target("linux32")


@needs_x86_64_linux
def test_this_machine_compiles_with_cc_and_the_others_with_their_cross_compiler(monkeypatch):
    monkeypatch.setenv("CC", "gcc -m64")
    assert target_compiler() == target_compiler("x86_64-linux") == target_compiler("linux64") == ["gcc", "-m64"]
    assert target_compiler("x86_64-windows") == ["x86_64-w64-mingw32-gcc"]
    assert target_compiler("x86_64-darwin") is None
    assert "only on x86_64-darwin" in target_problem("x86_64-darwin")


def test_a_missing_cross_compiler_is_named_with_its_package(monkeypatch):
    _without(monkeypatch, "x86_64-w64-mingw32-gcc", "aarch64-linux-gnu-gcc")
    assert target_problem("win64") == ("its cross compiler x86_64-w64-mingw32-gcc was not found "
                                       "(install gcc-mingw-w64-x86-64)")
    assert "aarch64-linux-gnu-gcc was not found (install gcc-aarch64-linux-gnu" in target_problem("aarch64-linux")
    found = available_targets(["x86_64-windows", "aarch64-linux"])
    assert list(found) == ["x86_64-windows", "aarch64-linux"] and all(found.values())


def test_compile_c_for_an_unknown_or_uncompilable_target_is_a_compile_error(tmp_path, monkeypatch):
    source = tmp_path / "x.c"
    source.write_text("int f(void) { return 1; }\n")
    with pytest.raises(CompileError, match="unknown platform 'sparc-solaris'"):
        compile_c([source], tmp_path / "x.so", target="sparc-solaris")
    _without(monkeypatch, "x86_64-w64-mingw32-gcc")
    monkeypatch.setattr(compile_module.subprocess, "run", _no_such_program)
    with pytest.raises(CompileError, match="no C compiler for x86_64-windows: its cross compiler "
                                           "x86_64-w64-mingw32-gcc was not found"):
        compile_c([source], tmp_path / "x.dll", target="x86_64-windows")


def _no_such_program(arguments, **_):
    raise FileNotFoundError(arguments[0])


@needs_x86_64_linux
def test_fmi2_fmus_carry_linux64_and_win64_by_default_and_fmi3_aarch64_linux_too():
    assert PLATFORMS[2] == ("x86_64-linux", "x86_64-windows")
    assert PLATFORMS[3] == ("x86_64-linux", "x86_64-windows", "aarch64-linux")
    assert [binaries_folder(name) for name in PLATFORMS[2]] == ["linux64", "win64"]
    assert binaries_folder("aarch64-linux") is None
    assert [binaries_folder(name, 3) for name in PLATFORMS[3]] == list(PLATFORMS[3])


@needs_x86_64_linux
def test_the_default_platforms_are_those_whose_compiler_is_here(monkeypatch):
    _without(monkeypatch, "x86_64-w64-mingw32-gcc")
    chosen, missing = choose_platforms()
    assert chosen == ("x86_64-linux",)
    assert missing == {"x86_64-windows": "its cross compiler x86_64-w64-mingw32-gcc was not found "
                                         "(install gcc-mingw-w64-x86-64)"}
    _without(monkeypatch, "x86_64-w64-mingw32-gcc", "cc")
    with pytest.raises(NativeBuildError, match="no platform to build the native FMUs for: x86_64-linux: no C "
                                               "compiler: 'cc' was not found"):
        choose_platforms()


@needs_x86_64_linux
def test_requested_platforms_are_checked_one_by_one(monkeypatch):
    assert choose_platforms(["linux64", "x86_64-linux"]) == (("x86_64-linux",), {})
    with pytest.raises(NativeBuildError, match="unknown platform 'win32'"):
        choose_platforms(["win32"])
    with pytest.raises(NativeBuildError, match="cannot build for platform aarch64-linux: FMI 2.0 names no "
                                               "binaries folder for it"):
        choose_platforms(["x86_64-linux", "aarch64-linux"])
    with pytest.raises(NativeBuildError, match="no platform given"):
        choose_platforms([])
    _without(monkeypatch, "x86_64-w64-mingw32-gcc")
    with pytest.raises(NativeBuildError, match="cannot build for platform x86_64-windows: its cross compiler "
                                               "x86_64-w64-mingw32-gcc was not found"):
        choose_platforms(["win64"])


@pytest.mark.parametrize("argv, expected", [
    (["--native", "--platforms", "linux32"], "--platforms 'linux32': unknown platform 'linux32'; known: x86_64-linux"),
    (["--native", "--platforms", ","], "--platforms ',': give platforms such as x86_64-linux,x86_64-windows"),
    (["--native", "--platforms", "linux64,aarch64-linux"],
     "cannot build for platform aarch64-linux: FMI 2.0 names no binaries folder for it"),
    (["--platforms", "linux64"], "--platforms needs --native"),
])
def test_build_with_bad_platforms_is_a_usage_error(tmp_path, capsys, argv, expected):
    line = usage_error(capsys, ["build", "--out", tmp_path / "out", *argv])
    assert expected in line
    assert not (tmp_path / "out").exists()


@needs_x86_64_linux
@pytest.mark.needs_cc
def test_build_names_a_platform_it_cannot_make_and_why(tmp_path, capsys, monkeypatch):
    _without(monkeypatch, "x86_64-w64-mingw32-gcc")
    assert main(["build", "--native", "--out", str(tmp_path)]) == 0
    out, err = capsys.readouterr()
    assert out.splitlines()[0] == "binaries for x86_64-linux (binaries/linux64)"
    assert err.splitlines() == ["eps-cosim: note: no x86_64-windows binaries: its cross compiler "
                                "x86_64-w64-mingw32-gcc was not found (install gcc-mingw-w64-x86-64)"]
    names = zipfile.ZipFile(tmp_path / "EpsPlant.fmu").namelist()
    assert [name for name in names if name.startswith("binaries/")] == ["binaries/linux64/EpsPlant.so"]
    assert usage_error(capsys, ["build", "--native", "--out", tmp_path / "w", "--platforms", "win64"]) == (
        "eps-cosim: error: --platforms 'win64': cannot build for platform x86_64-windows: its cross compiler "
        "x86_64-w64-mingw32-gcc was not found (install gcc-mingw-w64-x86-64)")


@needs_x86_64_linux
@pytest.mark.needs_cc
def test_build_platforms_linux64_makes_the_linux_binaries_only(tmp_path, capsys):
    path = build_fmu("Driver", tmp_path, platforms=["linux64"])
    assert [name for name in zipfile.ZipFile(path).namelist() if name.startswith("binaries/")] == [
        "binaries/linux64/Driver.so"]


@pytest.fixture(scope="module")
def windows_fmus(tmp_path_factory):
    """The six native FMUs with linux64 and win64 binaries, unvalidated (the tests are marked needs_mingw)."""
    if HOST != "x86_64-linux":
        pytest.skip("the build machine here is not x86_64 Linux")
    return build_all(tmp_path_factory.mktemp("windows"), check=False, platforms=["x86_64-linux", "x86_64-windows"])


@pytest.mark.needs_cc
@pytest.mark.needs_mingw
@pytest.mark.parametrize("instance", NATIVE_MODELS)
def test_fmus_with_windows_binaries_pass_fmpy_validation(windows_fmus, instance):
    model = NATIVE_MODELS[instance]
    names = zipfile.ZipFile(windows_fmus[instance]).namelist()
    assert [name for name in names if name.startswith("binaries/")] == [
        f"binaries/linux64/{model}.so", f"binaries/win64/{model}.dll"]
    assert any(name.startswith("sources/") for name in names)
    assert validate(windows_fmus[instance]) == []


def _objdump(library):
    """``(exported names, imported DLLs)`` of a DLL, from mingw's objdump."""
    text = subprocess.run(["x86_64-w64-mingw32-objdump", "-p", str(library)], capture_output=True, text=True,
                          check=True).stdout
    names = text.split("[Ordinal/Name Pointer] Table", 1)[1].split("\n\n", 1)[0]
    exported = [line.split("]", 1)[1].strip() for line in names.strip().splitlines()]
    imported = [line.split(":", 1)[1].strip() for line in text.splitlines() if "DLL Name:" in line]
    return exported, imported


@pytest.mark.needs_cc
@pytest.mark.needs_mingw
@pytest.mark.skipif(shutil.which("nm") is None, reason="needs binutils")
@pytest.mark.parametrize("instance", NATIVE_MODELS)
def test_each_dll_exports_the_fmi2_functions_of_the_linux_library_and_imports_only_kernel32_and_msvcrt(
        windows_fmus, tmp_path, instance):
    model = NATIVE_MODELS[instance]
    with zipfile.ZipFile(windows_fmus[instance]) as archive:
        archive.extractall(tmp_path)
    exported, imported = _objdump(tmp_path / "binaries" / "win64" / f"{model}.dll")
    linux = subprocess.run(["nm", "-D", "--defined-only", str(tmp_path / "binaries" / "linux64" / f"{model}.so")],
                           capture_output=True, text=True, check=True).stdout
    linux_exported = sorted(line.split()[-1] for line in linux.splitlines() if line.split()[-2] in "TtWw")
    assert sorted(exported) == linux_exported
    assert len(exported) == 34 and all(name.startswith("fmi2") for name in exported)  # FMI 2.0's co-simulation set
    assert sorted(imported) == ["KERNEL32.dll", "msvcrt.dll"]


def test_on_an_aarch64_machine_fmi2_linux64_holds_its_own_binaries_as_fmpy_there_expects(monkeypatch):
    """fmpy on aarch64 Linux loads FMI 2.0 binaries from linux64: the machine's own go there, and the
    x86_64 ones, which would need the same folder, are left out with the reason."""
    monkeypatch.setattr(compile_module, "host_target", lambda: "aarch64-linux")
    monkeypatch.setattr("cosim.building.native.platform_folder", lambda: ("linux64", ".so"))
    assert target_compiler("aarch64-linux") == compile_module.compiler()
    assert binaries_folder("aarch64-linux") == "linux64"
    chosen, missing = choose_platforms()
    assert chosen[0] == "aarch64-linux"
    assert missing["x86_64-linux"] == "its FMI 2.0 folder linux64 holds the aarch64-linux binaries"
    with pytest.raises(NativeBuildError, match="cannot build for platform x86_64-linux: its FMI 2.0 folder linux64"):
        choose_platforms(["aarch64-linux", "linux64"])
