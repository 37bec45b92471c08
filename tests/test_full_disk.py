"""Issue 31.1: a run that fills the disk keeps the last good result (a 1 MB tmpfs, mounted as root).

In a folder holding a good earlier run, a second run that cannot write all of its files leaves
the earlier result and summary.json as they were, says so in one line naming how far its partial
file goes (the last time really in it), and leaves that file readable beside the earlier result,
or none; what it prints lists no file that was not written. Each run is a process of its own.
"""

import json
import os
import re
import subprocess
import sys

import pytest

from cosim.master.recording import read_result


@pytest.fixture
def small_disk(tmp_path):
    """A 1 MB tmpfs at tmp_path/disk, unmounted afterwards; skipped where mounting is not allowed."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(disk)], capture_output=True,
                          text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()[:200]}")
    try:
        yield disk
    finally:
        subprocess.run(["umount", str(disk)], check=False)


def _run(out, output_format, stop_time):
    return subprocess.run([sys.executable, "-m", "cosim", "run", "parking", "--stop-time", str(stop_time),
                           "--format", output_format, "--out", str(out)], capture_output=True, text=True,
                          timeout=300)


def _fill(disk, room_kb):
    """Fill the disk but for about room_kb kB."""
    free = os.statvfs(disk).f_bavail * os.statvfs(disk).f_frsize
    with open(disk / "filler", "wb") as handle:
        handle.write(b"\0" * max(0, free - room_kb * 1024))


def _files(out):
    return {path.name: path.read_bytes() for path in out.iterdir()}


def _check_failed_run(done, out, earlier):
    assert done.returncode == 1, done.stderr
    errors = [line for line in done.stderr.splitlines() if line.startswith("eps-cosim: error:")]
    assert len(errors) == 1, done.stderr  # one line
    (error,) = errors
    assert "No space left on device" in error and "the earlier results there are kept" in error
    now = _files(out)
    for name, data in earlier.items():  # the earlier result and its summary, byte for byte
        assert now[name] == data, name
    partial = [name for name in now if name.startswith("result.partial.") and not name.endswith(".units.csv")]
    assert ("result.partial.units.csv" in now) == (partial == ["result.partial.csv"])  # its units beside it
    if partial:
        (name,) = partial
        rows = read_result(out / name)
        assert len(rows)
        said = re.search(r"holds the rows up to t = (\S+) s", error)
        assert said is not None and float(said.group(1)) == rows["time"][-1], (error, rows["time"][-1])
    else:
        assert "nothing of its result was kept" in error
    # Printed: no file that is not there.
    listed = re.search(r"results: (.*)", done.stdout).group(1)
    for path in re.findall(r"\S+\.(?:csv|mat|parquet|png|json)", listed):
        assert os.path.exists(path.rstrip(",")), (path, listed)
    return partial


@pytest.mark.parametrize("output_format", ["csv", "mat", "parquet"])
def test_a_run_that_fills_the_disk_keeps_the_earlier_result(small_disk, output_format):
    if output_format == "parquet":
        pytest.importorskip("pyarrow")
    out = small_disk / "out"
    assert _run(out, output_format, 0.1).returncode == 0
    earlier = _files(out)
    assert {"summary.json", f"result.{output_format}"} <= set(earlier)
    done = _run(out, output_format, 4)  # some MB: the disk fills
    partial = _check_failed_run(done, out, earlier)
    if output_format == "csv":
        assert partial  # a CSV cut after a whole row reads back
    # The next run that fits (room made) replaces everything, the partial file too.
    for name in earlier:
        (out / name).unlink()
    again = _run(out, output_format, 0.02)
    assert again.returncode == 0, again.stderr
    assert json.loads((out / "summary.json").read_text())["stop_time"] == 0.02
    assert not any(name.startswith("result.partial.") for name in os.listdir(out))


@pytest.mark.parametrize("room_kb", [215, 240])
def test_a_summary_or_figure_that_does_not_fit_keeps_the_earlier_result(small_disk, room_kb):
    # The result file fits (about 200 kB), the figure or the summary does not.
    out = small_disk / "out"
    assert _run(out, "csv", 0.1).returncode == 0
    earlier = _files(out)
    _fill(small_disk, room_kb)
    done = _run(out, "csv", 0.1)
    partial = _check_failed_run(done, out, earlier)
    assert partial == ["result.partial.csv"]
    assert "tau_s.png" not in done.stdout.split("results:")[-1]
