"""Temporary folders of killed processes are reclaimed by later ones, never those of live ones (cosim/base/scratch.py)."""

import os
import signal
import subprocess
import sys
import time

from cosim.base import scratch

_HOLD = r"""
import sys, time
from cosim.base import scratch
print(scratch.make_folder(sys.argv[1], sys.argv[2]), flush=True)
time.sleep(60)
"""


def _child_folder(prefix, parent):
    child = subprocess.Popen([sys.executable, "-c", _HOLD, prefix, str(parent)], stdout=subprocess.PIPE, text=True)
    return child, child.stdout.readline().strip()


def test_a_killed_processs_folder_is_reclaimed_and_a_live_ones_is_not(tmp_path):
    dead, dead_folder = _child_folder("eps-cosim-run-", tmp_path)
    live, live_folder = _child_folder("eps-cosim-run-", tmp_path)
    try:
        os.kill(dead.pid, signal.SIGKILL)
        dead.wait()
        assert os.path.isdir(dead_folder) and os.path.isdir(live_folder)
        assert scratch.reclaim("eps-cosim-run-", str(tmp_path)) == []  # both younger than a minute
        assert scratch.reclaim("eps-cosim-run-", str(tmp_path), min_age=0.0) == [dead_folder]
        assert not os.path.exists(dead_folder) and os.path.isdir(live_folder)
    finally:
        live.kill()
        live.wait()


def test_a_folder_without_a_lock_and_other_prefixes_are_left_alone(tmp_path):
    (tmp_path / "eps-cosim-run-foreign").mkdir()
    mine = scratch.make_folder("eps_sweep_pool_", str(tmp_path))
    assert scratch.reclaim("eps-cosim-run-", str(tmp_path), min_age=0.0) == []
    assert scratch.reclaim("eps_sweep_pool_", str(tmp_path), min_age=0.0) == []  # this process holds it
    scratch.release(mine)
    assert not os.path.exists(mine) and (tmp_path / "eps-cosim-run-foreign").is_dir()


def test_a_run_reclaims_the_folder_a_killed_run_left_in_tmpdir(tmp_path):
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    killed = subprocess.Popen([sys.executable, "-m", "cosim", "run", "parking", "--stop-time", "30", "--no-plot",
                               "--quiet", "--out", str(tmp_path / "a")], env=env)
    deadline = time.monotonic() + 120
    while not list(tmp_path.glob("eps-cosim-run-*/*.fmu")) and not list(tmp_path.glob("eps-cosim-run-*/eps_*")):
        assert time.monotonic() < deadline and killed.poll() is None
        time.sleep(0.05)
    killed.kill()
    killed.wait()
    (left,) = tmp_path.glob("eps-cosim-run-*")
    os.utime(left, (time.time() - 120, time.time() - 120))
    subprocess.run([sys.executable, "-m", "cosim", "run", "parking", "--stop-time", "0.01", "--no-plot", "--quiet",
                    "--out", str(tmp_path / "b")], env=env, check=True, timeout=120)
    assert not left.exists()
    assert list(tmp_path.glob("eps-cosim-run-*")) == []


_EXTRACT = r"""
import sys, time
from cosim.hosting.fmu import extract_fmu
print(extract_fmu(sys.argv[1]), flush=True)
time.sleep(60)
"""


def test_an_fmu_extraction_folder_of_a_killed_process_is_reclaimed(tmp_path, fmu_paths):
    # cosim/hosting/fmu.py's extract_fmu: its eps_<model>_* folders go through cosim.base.scratch.
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    killed = subprocess.Popen([sys.executable, "-c", _EXTRACT, str(fmu_paths["plant"])], stdout=subprocess.PIPE,
                              text=True, env=env)
    left = killed.stdout.readline().strip()
    killed.kill()
    killed.wait()
    assert os.path.basename(left).startswith("eps_EpsPlant_") and os.path.isdir(left)
    os.utime(left, (time.time() - 120, time.time() - 120))
    again = subprocess.run([sys.executable, "-c", _EXTRACT.replace("time.sleep(60)", ""), str(fmu_paths["plant"])],
                           capture_output=True, text=True, env=env, timeout=120, check=True)
    assert not os.path.exists(left)
    assert not os.path.exists(again.stdout.strip())  # removed at its exit, as before


_DASK = r"""
import sys, time
from cosim.base import scratch
from cosim.studies.sweep.execution import _start_client
client, close = _start_client(None, 1)
(folder,) = [f for f in scratch._held if "eps-cosim-dask-" in f]
print(folder, flush=True)
time.sleep(120)
"""


def test_a_dask_scratch_folder_of_a_killed_sweep_is_reclaimed(tmp_path):
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    killed = subprocess.Popen([sys.executable, "-c", _DASK], stdout=subprocess.PIPE, text=True, env=env,
                              start_new_session=True)
    try:
        left = killed.stdout.readline().strip()
        assert os.path.basename(left).startswith("eps-cosim-dask-") and os.path.isdir(left)
    finally:
        os.killpg(killed.pid, signal.SIGKILL)  # the sweep and its workers, as a killed terminal would
        killed.wait()
    os.utime(left, (time.time() - 120, time.time() - 120))
    deadline = time.monotonic() + 30
    # this process's first Dask folder reclaims it (a later sweep's); the workers' ends may release
    # the lock a little later, so reclaim is tried again until then
    scratch.release(scratch.make_folder("eps-cosim-dask-", str(tmp_path)))
    while os.path.exists(left) and time.monotonic() < deadline:
        time.sleep(0.5)
        scratch.reclaim("eps-cosim-dask-", str(tmp_path))
    assert not os.path.exists(left)


def test_a_process_reclaims_once_per_prefix_and_folder(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(scratch, "_reclaimed", set())
    monkeypatch.setattr(scratch, "reclaim", lambda prefix, parent=None, min_age=0: calls.append((prefix, parent)))
    made = [scratch.make_folder(prefix, str(tmp_path)) for prefix in ("a-", "a-", "b-", "a-")]
    for folder in made:
        scratch.release(folder)
    assert calls == [("a-", str(tmp_path)), ("b-", str(tmp_path))]
