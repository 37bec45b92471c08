"""FmuComponent (cosim/hosting/fmu.py): reusing an instance with reset()."""

import pytest

from cosim.hosting.components import ComponentError
from cosim.hosting.fmu import FmuComponent

STEP = 1e-4


def _run(plant, steps=50, J1=None):
    """Initialise, drive the plant with a constant motor torque, and return its tau_s after each step."""
    if J1 is not None:
        plant.set("J1", J1)
    plant.initialize(0.0, 1.0)
    values = [0.3, 0.0, 1.5, 0.0]
    advance = plant.stage(["tau_h", "tau_l", "tau_a_ref"], [0, 1, 2], values, ["tau_s"], 3)
    trace = []
    for k in range(steps):
        assert advance(k * STEP, STEP) == 0
        trace.append(values[3])
    return trace


def test_a_reset_instance_runs_as_a_fresh_one_bit_for_bit(fmu_paths):
    fresh = FmuComponent("plant", fmu_paths["plant"])
    reused = FmuComponent("plant", fmu_paths["plant"])
    try:
        expected = _run(fresh, J1=0.06)
        first = _run(reused, J1=0.03)  # another parameter, so a leak would show
        assert reused.reset() is True
        assert reused.log == []
        again = _run(reused, J1=0.06)
        assert again == expected and again != first
    finally:
        fresh.terminate()
        reused.terminate()


def test_reset_before_initialize_drops_the_pending_values_and_makes_no_fmi_call(fmu_paths):
    plant = FmuComponent("plant", fmu_paths["plant"])
    default = FmuComponent("plant", fmu_paths["plant"])
    try:
        plant.set("J1", 0.03)
        assert plant.reset() is False  # nothing to reset: the value was not yet applied
        assert _run(plant) == _run(default)
    finally:
        plant.terminate()
        default.terminate()


def test_a_freed_instance_cannot_be_reset(fmu_paths):
    plant = FmuComponent("plant", fmu_paths["plant"])
    _run(plant, steps=2)
    plant.terminate()
    with pytest.raises(ComponentError, match="was freed"):
        plant.reset()


def test_an_instance_that_reported_fatal_cannot_be_reset(fmu_paths):
    plant = FmuComponent("plant", fmu_paths["plant"])
    try:
        _run(plant, steps=2)
        plant._fatal = True  # as after an fmi2Fatal status: FMI 2.0 allows no further call
        with pytest.raises(ComponentError, match="fmi2Fatal"):
            plant.reset()
    finally:
        plant.terminate()


def test_a_process_that_ran_fmus_in_python_leaves_no_extracted_fmu_in_tmpdir(fmu_paths, tmp_path):
    import os
    import subprocess
    import sys

    tmpdir = tmp_path / "tmp"
    tmpdir.mkdir()
    script = ("from cosim.scenarios.runner import run_scenario\n"
              "r = run_scenario('parking', stop_time=0.01, fmus=('plant', 'controller', 'tire', 'driver'),\n"
              f"                 fmu_paths={ {k: str(v) for k, v in fmu_paths.items()}!r})\n"
              "import os, sys; sys.stdout.write(str(sorted(os.listdir(os.environ['TMPDIR']))))\n")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
                            env={**os.environ, "TMPDIR": str(tmpdir)})
    assert result.returncode == 0, result.stderr
    assert "eps_EpsPlant_" in result.stdout  # extracted while the process ran ...
    assert not [name for name in os.listdir(tmpdir) if name.startswith("eps_")]  # ... and removed at its exit


def test_a_model_description_is_read_once_per_file_version(fmu_paths, tmp_path):
    import os
    import shutil

    from cosim.hosting import fmu as component_module

    copy = tmp_path / "EpsPlant.fmu"
    shutil.copy(fmu_paths["plant"], copy)
    first = component_module._read_description("plant", copy)
    assert component_module._read_description("plant", copy) is first  # parsed once
    stat = copy.stat()
    os.utime(copy, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000))  # a new version of the file
    again = component_module._read_description("plant", copy)
    assert again is not first and again.guid == first.guid
    copy.write_bytes(b"not a zip")  # a file replaced by a broken one is checked again, not served from memory
    with pytest.raises(ComponentError, match="not a zip archive"):
        component_module._read_description("plant", copy)
