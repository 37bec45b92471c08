"""The build mends pythonfmu 0.7.0's double release at exit (cosim.building.binary_patch)."""

import shutil
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest
import pythonfmu

from cosim.building.binary_patch import (
    UNLOAD_SYMBOL,
    BinaryPatchError,
    _symbol_file_offset,
    is_mended,
    mend_exit_double_release,
)

PYTHONFMU_LINUX_LIBRARY = (Path(pythonfmu.__file__).parent / "resources" / "binaries" / "linux64"
                           / "libpythonfmu-export.so")

needs_linux_library = pytest.mark.skipif(not PYTHONFMU_LINUX_LIBRARY.is_file(),
                                         reason="pythonfmu ships no linux64 library here")


@needs_linux_library
def test_the_mend_changes_only_the_forwarding_jump():
    original = PYTHONFMU_LINUX_LIBRARY.read_bytes()
    assert not is_mended(original)
    mended = mend_exit_double_release(original)
    changed = [i for i, (a, b) in enumerate(zip(original, mended)) if a != b]
    start = _symbol_file_offset(original, UNLOAD_SYMBOL)
    assert len(mended) == len(original)
    assert changed and min(changed) >= start and max(changed) < start + 9
    assert mended[changed[0]] == 0xC3  # ret
    assert is_mended(mended)
    assert mend_exit_double_release(mended) is mended  # idempotent


@needs_linux_library
def test_an_unknown_layout_is_refused_not_guessed():
    original = bytearray(PYTHONFMU_LINUX_LIBRARY.read_bytes())
    start = _symbol_file_offset(bytes(original), UNLOAD_SYMBOL)
    original[start + 4] = 0x55  # no longer the jmp to finalizePythonInterpreter
    with pytest.raises(BinaryPatchError, match="not known to the mend"):
        mend_exit_double_release(bytes(original))


def test_a_file_that_is_not_an_elf_library_is_refused():
    with pytest.raises(BinaryPatchError, match="ELF"):
        mend_exit_double_release(b"MZ\x90\x00" + bytes(200))
    with pytest.raises(BinaryPatchError, match="truncated"):
        mend_exit_double_release(b"\x7fELF\x02\x01" + bytes(58) + b"\xff" * 10)


def test_a_library_without_the_function_needs_no_mend():
    import _ctypes

    if not getattr(_ctypes, "__file__", "").endswith(".so"):
        pytest.skip("_ctypes is built into this interpreter")
    data = Path(_ctypes.__file__).read_bytes()
    assert is_mended(data)
    assert mend_exit_double_release(data) is data


def test_every_built_fmu_ships_the_mended_library(fmu_paths):
    for path in fmu_paths.values():
        with zipfile.ZipFile(path) as archive:
            binary = archive.read(f"binaries/linux64/{path.stem}.pythonfmu.so")
            windows = archive.read(f"binaries/win64/{path.stem}.dll")
        assert is_mended(binary), path.name
        assert windows == (PYTHONFMU_LINUX_LIBRARY.parents[1] / "win64" / "pythonfmu-export.dll").read_bytes()


# A bare host: load the library, instantiate once, exit.  Exit runs the C++
# static destructors, then the library destructors.
_HOST = textwrap.dedent('''
    import ctypes, sys, pathlib
    Logger = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p,
                              ctypes.c_char_p)
    class Callbacks(ctypes.Structure):
        _fields_ = [("logger", Logger), ("allocate", ctypes.c_void_p), ("free", ctypes.c_void_p),
                    ("step_finished", ctypes.c_void_p), ("environment", ctypes.c_void_p)]
    libc = ctypes.CDLL(None)
    logger = Logger(lambda *args: None)
    callbacks = Callbacks(logger, ctypes.cast(libc.calloc, ctypes.c_void_p),
                          ctypes.cast(libc.free, ctypes.c_void_p), None, None)
    guid, model = sys.argv[1].encode(), sys.argv[2]
    for folder in sys.argv[3:]:
        root = pathlib.Path(folder)
        library = ctypes.CDLL(str(root / "binaries" / "linux64" / f"{model}.so"))
        library.fmi2Instantiate.restype = ctypes.c_void_p
        instance = library.fmi2Instantiate(root.name.encode(), 1, guid, (root / "resources").as_uri().encode(),
                                           ctypes.byref(callbacks), 0, 0)
        assert instance, folder
''')


@pytest.mark.needs_valgrind
@needs_linux_library
def test_exit_releases_the_interpreter_guard_once(fmu_paths, tmp_path):
    """valgrind sees pythonfmu's own library touch freed memory at exit, and the mended one not."""
    fmu = fmu_paths["plant"]
    with zipfile.ZipFile(fmu) as archive:
        archive.extractall(tmp_path / "mended")
        guid = archive.read("modelDescription.xml").decode().split('guid="', 1)[1].split('"', 1)[0]
    shutil.copytree(tmp_path / "mended", tmp_path / "original")
    shutil.copy(PYTHONFMU_LINUX_LIBRARY, tmp_path / "original" / "binaries" / "linux64" / f"{fmu.stem}.pythonfmu.so")
    result = subprocess.run(["valgrind", "--num-callers=8", sys.executable, "-c", _HOST, guid, fmu.stem,
                             str(tmp_path / "original"), str(tmp_path / "mended")],
                            capture_output=True, text=True, timeout=300,
                            env={"PYTHONMALLOC": "malloc", "PATH": "/usr/bin:/bin"})
    assert result.returncode == 0, result.stderr[-3000:]
    # valgrind names each frame's function and library on one line.
    freed = [line for line in result.stderr.splitlines()
             if "finalizePythonInterpreter" in line or "onLibraryUnload" in line]
    # The control: the unmended library does release freed memory, so the check can see it.
    assert any(str(tmp_path / "original") in r for r in freed), result.stderr[-3000:]
    assert not any(str(tmp_path / "mended") in r for r in freed), result.stderr[-3000:]
