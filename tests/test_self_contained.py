"""The FMUs are self-contained.

Each FMU must run in a host Python that has only fmpy and numpy installed,
without this project installed or on the path, started from another
directory.  A fresh virtual environment is made for that once per session
(``python -m venv``, then ``pip install`` of fmpy and numpy from the index,
at the versions the project's own environment has, with ``--no-deps``: of
fmpy's declared requirements only attrs and lxml are needed to load and step
an FMU; the others serve compiling C sources, notebooks, remoting and the
GUI, so the host is barer still without them, and the install is quicker).
The FMUs are then run from a scratch working directory with a scrubbed
environment (no PYTHON* variables, no user site), and the run first proves
that ``cosim`` (and pythonfmu, and scipy) cannot be imported there.

A second check runs in the project's own environment: a host that has
``cosim`` imported, and broken, must not leak into the FMUs, which ship their
cores under build-specific module names.
"""

import atexit
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import textwrap
from importlib.metadata import version
from pathlib import Path

import pytest

INSTANCES = ("plant", "controller", "tire", "driver")


def _scrubbed_env():
    env = {key: value for key, value in os.environ.items()
           if not key.startswith("PYTHON") and key not in ("VIRTUAL_ENV", "__PYVENV_LAUNCHER__")}
    env["PYTHONNOUSERSITE"] = "1"  # no user site-packages either
    return env


def _venv_python(venv_dir):
    return venv_dir / ("Scripts" if os.name == "nt" else "bin") / ("python.exe" if os.name == "nt" else "python")


# What fmpy needs at run time besides numpy (fmpy.model_description imports attrs and lxml).
_FMPY_RUNTIME = ("attrs", "lxml")

# Creates the venv and installs into it; runs in the background (see _BareVenv).
_MAKE_VENV = textwrap.dedent('''
    import subprocess, sys
    venv_dir, python, use_outer_pip, *packages = sys.argv[1:]
    if use_outer_pip == "1":
        # Fast: no pip inside the new venv; this environment's pip installs into it.
        subprocess.run([sys.executable, "-m", "venv", "--without-pip", venv_dir], check=True)
        pip = [sys.executable, "-m", "pip", "--python", python]
    else:
        subprocess.run([sys.executable, "-m", "venv", venv_dir], check=True)
        pip = [python, "-m", "pip"]
    sys.exit(subprocess.run(pip + ["install", "--quiet", "--no-compile", "--no-deps",
                                   "--disable-pip-version-check", *packages]).returncode)
''')


class _BareVenv:
    """A venv with only fmpy and numpy (and the two packages fmpy imports), being made.

    Making it is mostly waiting for PyPI, so it starts in the background when
    this module is imported (at collection) and overlaps the CPU-bound tests
    that run before this module's; the fixture then waits for it.  Whatever
    happens, the install is stopped and the directory removed at exit.
    """

    def __init__(self):
        self.root = tempfile.mkdtemp(prefix="eps_cosim_bare_venv_")
        venv_dir = os.path.join(self.root, "venv")
        self.python = _venv_python(Path(venv_dir))
        self.packages = [f"{name}=={version(name)}" for name in ("fmpy", "numpy", *_FMPY_RUNTIME)]
        pip_version = tuple(int(part) for part in version("pip").split(".")[:2])
        self.process = subprocess.Popen(
            [sys.executable, "-c", _MAKE_VENV, venv_dir, str(self.python), "1" if pip_version >= (22, 3) else "0",
             *self.packages],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=_scrubbed_env(), cwd=self.root)
        self.result = None
        atexit.register(self.close)

    def wait(self):
        if self.result is None:
            output, _ = self.process.communicate(timeout=900)
            self.result = self.process.returncode, output
        return self.result

    def close(self):
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()
        shutil.rmtree(self.root, ignore_errors=True)


_BARE_VENV = _BareVenv()


@pytest.fixture(scope="session")
def bare_python():
    """Path of the bare venv's Python (see _BareVenv)."""
    returncode, output = _BARE_VENV.wait()
    assert returncode == 0, f"making a venv with {_BARE_VENV.packages} failed:\n{output[-5000:]}"
    return _BARE_VENV.python


_BARE_RUN = textwrap.dedent('''
    import importlib.metadata, importlib.util, json, math, sys, tempfile
    report = {
        "cosim": importlib.util.find_spec("cosim") is not None,
        "pythonfmu": importlib.util.find_spec("pythonfmu") is not None,
        "scipy": importlib.util.find_spec("scipy") is not None,
        "distributions": sorted(d.metadata["Name"].lower() for d in importlib.metadata.distributions()),
        "sys_path": sys.path,
    }
    try:
        import cosim  # noqa: F401
        report["import_cosim"] = "imported"
    except ImportError as error:
        report["import_cosim"] = type(error).__name__

    from fmpy import extract, read_model_description, simulate_fmu
    from fmpy.fmi2 import FMU2Slave

    paths = json.loads(sys.argv[1])

    def run(instance, params, inputs, steps, h=1e-3):
        path = paths[instance]
        md = read_model_description(path)
        vars_ = {v.name: v for v in md.modelVariables}
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(path, unzipdir=tempfile.mkdtemp()),
                        modelIdentifier=md.coSimulation.modelIdentifier, instanceName=instance)
        fmu.instantiate()
        fmu.setupExperiment(startTime=0.0)
        for name, value in params.items():
            fmu.setReal([vars_[name].valueReference], [value])
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        outputs = [v.name for v in md.modelVariables if v.causality == "output"]
        rows = []
        for k in range(steps):
            for name, values in inputs.items():
                fmu.setReal([vars_[name].valueReference], [values[k] if isinstance(values, list) else values])
            fmu.doStep(k * h, h)
            rows.append(dict(zip(outputs, fmu.getReal([vars_[n].valueReference for n in outputs]))))
        fmu.terminate()
        fmu.freeInstance()
        return rows

    report["plant"] = run("plant", {}, {"tau_a_ref": 5.0}, 100)
    report["controller"] = run("controller", {}, {"tau_s": 3.0}, 20, h=1e-4)
    report["tire"] = run("tire", {}, {"theta_2": [0.3, 0.7, 0.4]}, 3)
    report["driver"] = run("driver", {}, {"theta_1": 0.0, "omega_1": 0.0}, 501)
    # fmpy's own simulation loop, too
    result = simulate_fmu(paths["plant"], start_values={"tau_a_ref": 5.0}, stop_time=0.2, step_size=1e-3,
                          output=["tau_a", "theta_2"])
    report["simulate_fmu"] = {"tau_a": float(result["tau_a"][-1]), "theta_2": float(result["theta_2"][-1])}
    report["modules"] = sorted(name for name in sys.modules if name.split(".")[0] in ("cosim", "pythonfmu"))
    print(json.dumps(report))
''')


@pytest.fixture(scope="module")
def bare_report(bare_python, fmu_paths, tmp_path_factory):
    """Run the four FMUs in the bare Python, from a scratch directory, and return what it saw."""
    workdir = tmp_path_factory.mktemp("elsewhere")
    script = workdir / "run_fmus.py"
    script.write_text(_BARE_RUN)
    paths = json.dumps({name: str(path) for name, path in fmu_paths.items()})
    result = subprocess.run([str(bare_python), str(script), paths], cwd=workdir, env=_scrubbed_env(),
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, f"rc {result.returncode}\n{result.stdout[-2000:]}\n{result.stderr[-3000:]}"
    return json.loads(result.stdout.strip().splitlines()[-1])


def test_the_host_has_neither_the_project_nor_pythonfmu(bare_report):
    assert bare_report["import_cosim"] == "ModuleNotFoundError"
    assert not bare_report["cosim"] and not bare_report["pythonfmu"] and not bare_report["scipy"]
    installed = set(bare_report["distributions"])
    assert installed == {"fmpy", "numpy", *_FMPY_RUNTIME}
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    # inside the checkout (a folder beside it whose name begins with the checkout's is not)
    assert not any(entry and Path(os.path.abspath(entry)).is_relative_to(here) for entry in bare_report["sys_path"])


def test_the_fmus_did_not_import_a_cosim(bare_report):
    # pythonfmu comes from inside the FMU's resources; no "cosim" package at all.
    assert not [name for name in bare_report["modules"] if name.split(".")[0] == "cosim"]


def _finite(rows):
    return all(math.isfinite(value) for row in rows for value in row.values())


def test_plant_runs_and_is_plausible(bare_report):
    rows = bare_report["plant"]
    assert _finite(rows)
    last = rows[-1]  # t = 0.1 s after a 5 Nm step of tau_a_ref, above the 2 Nm friction
    assert rows[0]["tau_a"] == pytest.approx(5 * (1 - math.exp(-2 * math.pi * 100 * 1e-3)), rel=1e-6)  # G_m
    assert last["tau_a"] == pytest.approx(5 * (1 - math.exp(-2 * math.pi * 100 * 0.1)), rel=1e-6)
    # Pushed the column, at most as fast as without inertia: (T - F_c)/(C1 + C2) = 1.9 rad/s.
    assert 0 < last["omega_2"] < (5 - 2) / (0.25 + 1.35)
    assert 0 < last["theta_2"] < 0.1 * (5 - 2) / (0.25 + 1.35)
    # The wheel is dragged behind (tau_s < 0, heading for -C1 (T - F_c)/(C1 + C2) = -0.47 Nm
    # with the torsion mode ringing on top); the net 3 Nm push cannot twist the bar by 3 Nm.
    assert min(row["tau_s"] for row in rows) < -0.3
    assert max(abs(row["tau_s"]) for row in rows) < 3.0
    # fmpy's simulate_fmu, the same push for 0.2 s: further on.
    assert bare_report["simulate_fmu"]["tau_a"] == pytest.approx(5 * (1 - math.exp(-2 * math.pi * 100 * 0.2)),
                                                                 rel=1e-6)
    assert bare_report["simulate_fmu"]["theta_2"] > last["theta_2"]


def test_controller_runs_and_is_plausible(bare_report):
    rows = bare_report["controller"]
    assert _finite(rows)
    assert all(row["tau_a_map"] == pytest.approx(35.0 * (3.0 - 2.0)) for row in rows)  # K_v*(tau_s - tau_s0)
    # First sample from rest: each Tustin section passes b0 = (1 + 2/(Ts z))/(1 + 2/(Ts p)) of its
    # input (paper Table IV, controller 4, the default).
    b0 = [(1 + 2 / (1e-4 * z)) / (1 + 2 / (1e-4 * p)) for p, z in ((1000, 55.3), (6, 32.7), (713, 80.2))]
    assert rows[0]["tau_a_ref"] == pytest.approx(35.0 * math.prod(b0), rel=1e-9)
    # Lead sections ring (the output undershoots as the first lead decays), but stay below the
    # high-frequency gain prod(p/z) times the map output.
    assert max(abs(row["tau_a_ref"]) for row in rows) <= 35.0 * (1000 / 55.3) * (6 / 32.7) * (713 / 80.2)


def test_tire_runs_and_is_plausible(bare_report):
    assert [row["tau_l"] for row in bare_report["tire"]] == pytest.approx([30.0, 50.0, 20.0])


def test_driver_runs_and_is_plausible(bare_report):
    rows = bare_report["driver"]
    assert _finite(rows)
    # The last step starts at t = 0.5 s: theta_ref = 120 deg, rate 0; tau_h = Kp * theta_ref.
    assert rows[-1]["tau_h"] == pytest.approx(20.0 * math.radians(120.0), rel=1e-9)


_HOST_WITH_BROKEN_COSIM = textwrap.dedent('''
    import json, sys
    import cosim.models.plant, cosim.models.controller

    def broken(self, t, h):
        raise RuntimeError("the host's cosim was used")

    cosim.models.plant.PlantCore.step = broken
    cosim.models.controller.ControllerCore.step = broken

    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    report = {}
    for instance, inp, out in (("plant", "tau_a_ref", "tau_a"), ("controller", "tau_s", "tau_a_map")):
        path = json.loads(sys.argv[1])[instance]
        md = read_model_description(path)
        vars_ = {v.name: v for v in md.modelVariables}
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(path),
                        modelIdentifier=md.coSimulation.modelIdentifier, instanceName=instance)
        fmu.instantiate()
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        fmu.setReal([vars_[inp].valueReference], [3.0])
        fmu.doStep(0.0, 1e-3)
        report[instance] = fmu.getReal([vars_[out].valueReference])[0]
    report["core_modules"] = sorted({name.split(".")[0] for name in sys.modules if name.startswith("eps_core_")})
    print(json.dumps(report))
''')


def test_a_host_with_cosim_does_not_leak_into_the_fmus(fmu_paths, tmp_path):
    paths = json.dumps({name: str(path) for name, path in fmu_paths.items()})
    result = subprocess.run([sys.executable, "-c", _HOST_WITH_BROKEN_COSIM, paths], cwd=tmp_path,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["plant"] == pytest.approx(3.0 * (1 - math.exp(-2 * math.pi * 100 * 1e-3)), rel=1e-6)
    assert report["controller"] == pytest.approx(35.0)
    assert len(report["core_modules"]) == 1  # both FMUs of one build share their hashed cores
