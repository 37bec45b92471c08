"""The one routine that compiles the project's C sources (cosim/building/compile.py)."""

import stat
import sys

import pytest

from cosim.building.compile import CompileError, compile_c, compiler, fmi_headers

needs_cc = pytest.mark.needs_cc


def test_fmi_headers_are_fmpy_s_official_ones():
    folder = fmi_headers()
    assert folder.parent.name == "fmpy" and folder.name == "c-code"
    assert {"fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h"} <= {p.name for p in folder.iterdir()}


def test_cc_may_carry_options_and_defaults_to_cc(monkeypatch):
    monkeypatch.setenv("CC", "gcc -m64")
    assert compiler() == ["gcc", "-m64"]
    monkeypatch.setenv("CC", "  ")
    assert compiler() == ["cc"]
    monkeypatch.delenv("CC")
    assert compiler() == ["cc"]


def test_a_missing_compiler_is_a_one_line_error(monkeypatch, tmp_path):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    source = tmp_path / "x.c"
    source.write_text("int x;\n")
    with pytest.raises(CompileError, match=r"^no C compiler: .*no-such-cc' was not found") as raised:
        compile_c([source], tmp_path / "x.so")
    assert "\n" not in str(raised.value)


@pytest.mark.skipif(sys.platform == "win32", reason="a shell script stands in for the compiler")
def test_a_compiler_that_hangs_is_stopped_at_the_timeout(monkeypatch, tmp_path):
    hanging = tmp_path / "slow-cc"
    hanging.write_text("#!/bin/sh\nexec sleep 30\n")
    hanging.chmod(hanging.stat().st_mode | stat.S_IXUSR)
    monkeypatch.setenv("CC", str(hanging))
    source = tmp_path / "x.c"
    source.write_text("int x;\n")
    with pytest.raises(CompileError, match=r"compiling x.c took more than 0.5 s"):
        compile_c([source], tmp_path / "x.so", timeout=0.5)


@needs_cc
def test_a_compile_error_names_the_file_and_carries_the_compiler_s_message(tmp_path):
    source = tmp_path / "broken.c"
    source.write_text("int f(void) { return undeclared_name; }\n")
    with pytest.raises(CompileError, match="compiling broken.c failed") as raised:
        compile_c([source], tmp_path / "broken.so")
    assert "undeclared_name" in str(raised.value)
    assert not (tmp_path / "broken.so").exists()


@needs_cc
def test_a_source_compiles_against_the_fmi_headers(tmp_path):
    source = tmp_path / "host.c"
    source.write_text('#include "fmi2FunctionTypes.h"\n'
                      "fmi2Status call(fmi2DoStepTYPE *do_step, fmi2Component c) { return do_step(c, 0.0, 1.0, fmi2True); }\n")
    output = compile_c([source], tmp_path / "host.so", flags=["-Wall", "-Werror"], include_dirs=[fmi_headers()])
    assert output.is_file() and output.stat().st_size > 0
