"""libcosim as a third-party master on the exported file (cosim/ssp/libcosim.py).

What is compared with libcosim: the parking scenario (Table IV controller 4,
the FMUs' defaults) exported with a stop time of 1 s instead of 4 s to keep
the test short; libcosim runs it with the file's own step (it reads the OSP
annotation itself) and our master runs it with ``algorithm="jacobi"`` and
the same step.  tau_s is compared at every one of the 10001 time points, and
the vibration index of both traces (RMS of the 15-100 Hz band, over
t >= stop_time/3 = 0.33 s) to 1 %.
"""

import signal
import subprocess
import sys

import numpy as np
import pytest
from ssp_helpers import RECORD, STEP, STOP, _edit, _jacobi

import cosim.ssp.libcosim
from cosim.base.errors import ConfigurationError
from cosim.scenarios.metrics import vibration_index
from cosim.ssp import LibcosimError, build_ssp_master, read_ssp, run_ssp_with_libcosim


@pytest.mark.needs_libcosim
def test_libcosim_matches_our_jacobi_master_to_floating_point_noise(libcosim_run, jacobi_run, parking_ssp):
    lib, ours = libcosim_run, jacobi_run.data
    assert jacobi_run.completed and len(lib) == len(ours) == round(STOP / STEP) + 1
    # libcosim took the file's step: its clock counts nanoseconds, t_k = k * 100000 ns
    np.testing.assert_array_equal(lib["time"], np.arange(len(lib)) * 100000 / 1e9)
    assert np.max(np.abs(lib["time"] - ours["time"])) <= 4 * np.finfo(float).eps * STOP
    tau_lib, tau_ours = lib["plant.tau_s"], ours["plant.tau_s"]
    scale = np.max(np.abs(tau_ours))
    assert scale > 1.0  # a real steering run, not zeros
    noise = np.max(np.abs(tau_lib - tau_ours))
    assert noise <= 1e-9 * scale, noise
    vi_lib = vibration_index(lib["time"], tau_lib, STOP)
    vi_ours = vibration_index(ours["time"], tau_ours, STOP)
    assert vi_ours > 0.0 and abs(vi_lib / vi_ours - 1.0) < 0.01

    # The tolerance tells couplings apart: Gauss-Seidel on the same file is far outside it.
    system = read_ssp(parking_ssp)
    gauss_seidel = build_ssp_master(system, algorithm="gauss-seidel").run(0.3, STEP, record=["plant.tau_s"])
    n = len(gauss_seidel.data)
    assert np.max(np.abs(gauss_seidel.data["plant.tau_s"] - tau_lib[:n])) > 1e4 * 1e-9 * scale


@pytest.mark.needs_libcosim
def test_libcosim_equals_our_jacobi_master_bit_for_bit_on_its_time_grid(libcosim_run, parking_ssp):
    """The only difference is time: fed libcosim's t and h, our Jacobi master gives the same doubles."""
    run = _jacobi(parking_ssp, time_grid_ns=100000)
    for name in RECORD:
        np.testing.assert_array_equal(run.data[name], libcosim_run[name])


@pytest.mark.needs_libcosim
def test_libcosim_errors_are_exceptions(parking_ssp, tmp_path, monkeypatch):
    # an FMU whose slave class fails: libcosim reports it, the child exits, we raise
    failing = _edit(parking_ssp, tmp_path / "failing.ssp",
                    fmu_edit=lambda name, data, module: data + b"\nraise RuntimeError('boom in the driver')\n"
                    if name == f"resources/{module}.py" else data)
    with pytest.raises(LibcosimError, match="boom in the driver"):
        run_ssp_with_libcosim(failing, stop_time=0.01, timeout=300)
    # our master says so too; in a child process, because a pythonfmu FMU that fails to instantiate
    # can crash a process that has already loaded another build of the same model
    done = subprocess.run([sys.executable, "-m", "cosim", "run", "--ssp", str(failing), "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and "could not instantiate" in done.stderr and "boom in the driver" in done.stderr
    with pytest.raises(ConfigurationError, match="not a Real output"):
        run_ssp_with_libcosim(parking_ssp, record=["plant.J1"])
    with pytest.raises(ConfigurationError, match="whole number of"):
        run_ssp_with_libcosim(parking_ssp, stop_time=0.00015)
    # a crash of the child (libcosim segfaults on some FMU failures) is an error, not a dead caller
    monkeypatch.setattr(cosim.ssp.libcosim, "_child_command", lambda *args: [
        sys.executable, "-c", f"import os; os.kill(os.getpid(), {int(signal.SIGSEGV)})"])
    with pytest.raises(LibcosimError, match=r"crashed \(SIGSEGV\)"):
        run_ssp_with_libcosim(parking_ssp, stop_time=0.01)


def test_libcosimpy_missing_is_a_clear_error(parking_ssp, monkeypatch):
    monkeypatch.setitem(sys.modules, "libcosimpy", None)
    monkeypatch.setitem(sys.modules, "libcosimpy.CosimExecution", None)
    with pytest.raises(LibcosimError, match="pip install libcosimpy"):
        run_ssp_with_libcosim(parking_ssp)


@pytest.mark.needs_libcosim
def test_libcosim_runs_the_native_ssp_as_our_jacobi_master_bit_for_bit_on_its_time_grid(native_fmu_paths, tmp_path):
    """The native FMUs in libcosim: no Python in the FMUs, no LD_PRELOAD; the same doubles as our
    Jacobi master fed libcosim's clock (the wrapped steps run in the master's Python loop)."""
    from cosim.ssp import export_ssp

    ssp = export_ssp(tmp_path / "native.ssp", "parking", stop_time=0.3, fmu_paths=native_fmu_paths)
    lib = run_ssp_with_libcosim(ssp, record=RECORD, timeout=600)
    run = _jacobi(ssp, time_grid_ns=100000)
    assert run.completed and len(lib) == len(run.data) == 3001
    for name in RECORD:
        np.testing.assert_array_equal(run.data[name], lib[name])
