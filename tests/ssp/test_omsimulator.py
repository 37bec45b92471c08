"""OpenModelica's OMSimulator on the exported SSPs, as exported: its command line and its Python API.

OMSimulator has no offline install (PyPI's ``omsimulator`` sdist downloads a binary), so it is
built from its sources: docs/interop.md, "OMSimulator", has the recipe.  These tests find it by
``EPS_COSIM_OMSIMULATOR`` (its install prefix, e.g. /opt/omsimulator) or by ``OMSimulator`` on
``PATH``, and are skipped without it (CI does not build it).

Four files, each exported by ``export_ssp`` and handed to OMSimulator unedited: the native FMUs
(parking, Table IV controller 2), the pythonfmu FMUs (driving: a speed and a tire mode bound away
from the FMUs' defaults), and EpsSystem in place of controller and plant, pythonfmu (parking) and
native (driving-vehicle, with the Vehicle load).  OMSimulator's master (``oms-ma``) is a Jacobi
master, so ``tau_s`` is compared with our master under ``algorithm="jacobi"`` on the same file:
to 1e-9 of its peak, and bit for bit when our master is handed OMSimulator's time grid
(OMSimulator adds the step to its clock, and ends with a sliver of a step, about 1e-13 s, up to
the stop time).
"""

import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from importlib.util import find_spec
from pathlib import Path

import numpy as np
import pytest
from ssp_helpers import _edit

import cosim.hosting.native_loop
from cosim.ssp import build_ssp_master, export_ssp, read_ssp

HERE = Path(__file__).parent
HOW = ("OMSimulator is not installed: build it from its sources (docs/interop.md, 'OMSimulator': OpenModelica/"
       "OMSimulator with OMSimulator-3rdParty, cmake, about 10 minutes on 2 cores) and set "
       "EPS_COSIM_OMSIMULATOR=/its/install/prefix or put its bin/ on PATH")

#: name -> (scenario, export options, which FMUs, stop time, recorded torque)
VARIANTS = {
    "native": ("parking", {"controller": 2}, "native", 1.0, "plant.tau_s"),
    "pythonfmu": ("driving", {}, "pythonfmu", 1.0, "plant.tau_s"),
    "system": ("parking", {"system": True}, "pythonfmu", 2.0, "system.tau_s"),
    "system-native": ("driving-vehicle", {"system": True}, "native", 2.0, "system.tau_s"),
}


def find_omsimulator():
    """``(program, directory holding the OMSimulator Python package)``, or a reason why not."""
    prefix = os.environ.get("EPS_COSIM_OMSIMULATOR")
    if prefix:
        root = Path(prefix)
    else:
        program = shutil.which("OMSimulator")
        if program is None:
            return None, HOW
        root = Path(program).resolve().parent.parent
    program = root / "bin" / "OMSimulator"
    packages = sorted(root.glob("lib/**/OMSimulator/capi.py"))
    if not program.is_file() or not packages:
        return None, f"{root} holds no OMSimulator install (bin/OMSimulator and lib/.../OMSimulator/): {HOW}"
    return program, packages[0].parent.parent


@pytest.fixture(scope="module")
def omsimulator():
    program, found = find_omsimulator()
    if program is None:
        if os.environ.get("EPS_COSIM_OMSIMULATOR"):
            pytest.fail(found)  # asked for, and not there
        pytest.skip(found)
    return program, found


def _libpython():
    """The shared libpython of this interpreter: what a host of the pythonfmu FMUs preloads."""
    path = Path(sysconfig.get_config_var("LIBDIR") or "") / (sysconfig.get_config_var("INSTSONAME") or "")
    if not sysconfig.get_config_var("Py_ENABLE_SHARED") or not path.is_file():
        pytest.skip("this Python has no shared libpython for OMSimulator's command line to preload")
    return path


@pytest.fixture(scope="module")
def ssps(omsimulator, request, tmp_path_factory):
    # The FMUs are asked for after OMSimulator: without it, nothing is built.
    fmu_paths, native_fmu_paths = request.getfixturevalue("fmu_paths"), request.getfixturevalue("native_fmu_paths")
    folder = tmp_path_factory.mktemp("omsimulator_ssp")
    return {name: export_ssp(folder / f"{name}.ssp", scenario, stop_time=stop,
                             fmu_paths=native_fmu_paths if kind == "native" else fmu_paths, **options)
            for name, (scenario, options, kind, stop, _) in VARIANTS.items()}


def run_cli(omsimulator, ssp, workdir, pythonfmu):
    """OMSimulator's command line on the file; the result file is the one its annotation names."""
    program, _ = omsimulator
    system = read_ssp(ssp)
    system.close()
    env = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", "PYTHONHOME", "PYTHONPATH")}
    if pythonfmu:  # the FMUs need a libpython with global symbols (docs/pythonfmu-fmus.md)
        env.update(LD_PRELOAD=str(_libpython()), PYTHONHOME=sys.base_prefix)
    workdir.mkdir(parents=True, exist_ok=True)
    # The command line takes its stop time from --stopTime (default 1 s), never from the file.
    done = subprocess.run([str(program), str(ssp), f"--stopTime={system.stop_time!r}"], cwd=workdir,
                          capture_output=True, text=True, timeout=900, env=env)
    assert done.returncode == 0 and "info:    0 errors" in done.stdout, done.stdout + done.stderr
    result = workdir / f"{system.name}_res.mat"
    assert result.is_file(), done.stdout
    return result


def run_api(omsimulator, ssp, workdir):
    """OMSimulator's Python API on the file, in a child process (tests/ssp/omsimulator_api_run.py)."""
    _, package = omsimulator
    if find_spec("lxml") is None:
        pytest.skip("OMSimulator's Python API needs lxml")
    workdir.mkdir(parents=True, exist_ok=True)
    result = workdir / "api_res.mat"
    env = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", "PYTHONHOME")}
    env["PYTHONPATH"] = str(package)
    env["TMPDIR"] = str(workdir)  # OMSimulator's Python API leaves an empty folder of tempfile.mkdtemp behind
    done = subprocess.run([sys.executable, str(HERE / "omsimulator_api_run.py"), str(ssp), str(result)],
                          cwd=workdir, capture_output=True, text=True, timeout=900, env=env)
    assert done.returncode == 0 and result.is_file(), done.stdout + done.stderr
    return result


def read_mat(path, variable):
    """Time and ``variable`` (``instance.name``; OMSimulator prefixes model and system) from its .mat result."""
    from scipy.io import loadmat

    mat = loadmat(path, chars_as_strings=False)
    names = ["".join(mat["name"][:, j]).rstrip("\x00 ") for j in range(mat["name"].shape[1])]

    def column(j):
        matrix, index = int(mat["dataInfo"][0, j]), int(mat["dataInfo"][1, j])
        return np.sign(index) * mat[f"data_{matrix or 2}"][abs(index) - 1]

    (j,) = [i for i, name in enumerate(names) if name.endswith("." + variable)]
    return column(0), column(j)


def communication_points(time, values, step):
    """One row per communication point: the last at each time (OMSimulator writes one before and one after
    it updates the inputs), without the sliver step that OMSimulator's added-up clock takes to the stop time."""
    last = np.r_[time[1:] != time[:-1], True]
    time, values = time[last], values[last]
    sliver = np.r_[False, np.diff(time) < step / 2]
    return time[~sliver], values[~sliver], int(sliver.sum())


def oms_time_grid(stop_time, step):
    """OMSimulator's clock: t_(k+1) = t_k + h, added up, the last clipped to the stop time."""
    grid = [0.0]
    for _ in range(round(stop_time / step)):
        grid.append(min(grid[-1] + step, stop_time))
    return grid


def jacobi(ssp, variable, grid=None, monkeypatch=None):
    """Our master on the file with Jacobi coupling, optionally handed OMSimulator's time grid."""
    system = read_ssp(ssp)
    try:
        master = build_ssp_master(system, algorithm="jacobi")
        if grid is not None:
            # The master's C loop over native FMUs does not call a bind_step set on an instance: keep to
            # its Python loop, which does.
            monkeypatch.setattr(cosim.hosting.native_loop, "native_loop", lambda plan: None)
            for component in master.components.values():
                def bind(inner=component.bind_step, h=system.step):
                    step = inner()

                    def on_grid(t, _):
                        k = round(t / h)
                        return step(grid[k], grid[k + 1] - grid[k])
                    return on_grid
                component.bind_step = bind  # the master calls it (Component.stage)
        run = master.run(system.stop_time, system.step, record=[variable])
        assert run.completed
        return run.data, system.stop_time, system.step
    finally:
        system.close()


@pytest.mark.parametrize("variant", VARIANTS)
def test_omsimulator_runs_the_exported_file_as_our_jacobi_master_does(omsimulator, ssps, variant, tmp_path,
                                                                    monkeypatch):
    variable, kind = VARIANTS[variant][4], VARIANTS[variant][2]
    ours, stop_time, step = jacobi(ssps[variant], variable)
    tau_ours = ours[variable]
    scale = np.max(np.abs(tau_ours))
    assert scale > 1.0  # a real steering run
    cli = read_mat(run_cli(omsimulator, ssps[variant], tmp_path / "cli", pythonfmu=kind == "pythonfmu"), variable)
    api = read_mat(run_api(omsimulator, ssps[variant], tmp_path / "api"), variable)
    # The command line and the Python API drive the same library: the same doubles.
    for a, b in zip(cli, api):
        np.testing.assert_array_equal(a, b)
    time, tau, slivers = communication_points(*cli, step)
    # OMSimulator took the file's step and stop time: every communication point of ours, at its time
    # but for the rounding of its added-up clock
    n = round(stop_time / step)
    assert len(time) == len(ours) == n + 1 and slivers <= 1
    assert np.max(np.abs(time - ours["time"])) <= n * np.finfo(float).eps * stop_time
    difference = np.max(np.abs(tau - tau_ours))
    assert difference <= 1e-9 * scale, difference
    # Fed OMSimulator's clock, our Jacobi master gives its doubles: nothing else differs.
    on_grid, _, _ = jacobi(ssps[variant], variable, grid=oms_time_grid(stop_time, step), monkeypatch=monkeypatch)
    np.testing.assert_array_equal(on_grid[variable], tau)
    # The tolerance tells couplings apart: Gauss-Seidel on the same file is far outside it.
    system = read_ssp(ssps[variant])
    try:
        gauss_seidel = build_ssp_master(system, algorithm="gauss-seidel").run(0.3, step, record=[variable])
    finally:
        system.close()
    m = len(gauss_seidel.data)
    assert np.max(np.abs(gauss_seidel.data[variable] - tau[:m])) > 1e3 * 1e-9 * scale


def test_omsimulator_reads_the_simulation_information_where_the_file_puts_it(omsimulator, ssps, tmp_path):
    """OMSimulator reads only the first ssc:Annotation of the DefaultExperiment: ours must be that one."""
    renamed = _edit(ssps["native"], tmp_path / "renamed.ssp", edit=lambda text: text.replace(
        'resultFile="parking_res.mat"', 'resultFile="renamed_res.mat"'))
    program, _ = omsimulator
    done = subprocess.run([str(program), str(renamed), "--stopTime=0.01"], cwd=tmp_path, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0 and "info:    0 errors" in done.stdout, done.stdout + done.stderr
    assert (tmp_path / "renamed_res.mat").is_file() and not (tmp_path / "parking_res.mat").exists()


def test_the_exported_files_are_valid_under_the_ssp_schema_omsimulator_ships(omsimulator, ssps):
    from lxml import etree

    _, package = omsimulator
    schema = etree.XMLSchema(file=str(package / "OMSimulator" / "schema" / "ssp" / "SystemStructureDescription.xsd"))
    for name, ssp in ssps.items():
        with zipfile.ZipFile(ssp) as archive:
            root = etree.fromstring(archive.read("SystemStructure.ssd"))
        assert schema.validate(root), (name, [str(error) for error in schema.error_log])
