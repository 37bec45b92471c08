"""Child processes of the sweep tests: ``eps-cosim`` in a session (process group) of its own,
the preambles that slow it down, and what is left of its group once it ends.

Apart from the fixtures (``conftest.py``), so that tests import these by a name no other test
folder has: two folders' ``conftest`` modules cannot both be imported by that name.
"""

import os
import signal
import subprocess
import sys
import time

from sweep_helpers import WAIT


def stop_group(process):
    """Stop a subprocess started with ``start_new_session`` and everything it started."""
    if process.poll() is None:
        try:
            os.killpg(process.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        try:
            process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            pass
    try:
        os.killpg(process.pid, signal.SIGKILL)  # leftovers of the group, if any
    except ProcessLookupError:
        pass
    process.wait(timeout=20)


# The command run in a child process, after a preamble (Python code) that sets it up.
# A command still running after WAIT - 20 s prints every thread's stack on its stderr (which
# _interrupt_then_resume shows), so that a hang says where it is.
_CHILD = """
import faulthandler, sys
faulthandler.dump_traceback_later({hang}, exit=False)
{preamble}
from cosim.cli.main import main
sys.exit(main(sys.argv[1:]))
"""

#: Preamble: every co-simulated car takes 0.1 s longer (its results unchanged), so that a Ctrl-C
#: lands in the middle of a sweep on a pool, however slow the machine.  Forked workers inherit
#: the patch; Dask's (spawned) workers run the same file as a preload.
SLOWER_FILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "slower_cars.py")
with open(SLOWER_FILE) as _file:
    SLOWER = _file.read()

#: Preamble: a local sweep on several workers goes to a Dask LocalCluster, whatever its size,
#: whose workers take 0.1 s longer for each car (as SLOWER): 32 cars of 0.05 s on two workers
#: were over before a loaded test machine had sent its Ctrl-C.
ON_DASK = f"""
import dask
dask.config.set({{"distributed.worker.preload": [{SLOWER_FILE!r}]}})
from cosim.studies.sweep import execution; execution.DASK_SECONDS = 0.0
"""


#: Preamble: every co-simulated car's run waits 0.1 s inside the master's run (its results
#: unchanged), so that a signal lands where the master takes it over as a request to stop.
SLOWER_RUN = """
import time
from cosim.master import fixed_step as master
_take_steps = master.Master._take_steps
def _slower(*args, **kwargs):
    time.sleep(0.1)
    return _take_steps(*args, **kwargs)
master.Master._take_steps = _slower
"""


def start_child(preamble, argv, tmp):
    """``eps-cosim ARGV`` in a child process of its own session (group), its TMPDIR ``tmp``."""
    tmp.mkdir(parents=True, exist_ok=True)
    return subprocess.Popen([sys.executable, "-c", _CHILD.format(preamble=preamble, hang=WAIT - 20), *argv],
                            stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            env={**os.environ, "TMPDIR": str(tmp)})


def group_is_gone(process, grace=0.5):
    """Whether no process is left in the (finished) child's process group, ``grace`` seconds on.

    A process the command ended as it exited may still be a zombie at that moment, until init
    (its new parent) reaps it; a process that goes on is still there after the grace.
    """
    deadline = time.monotonic() + grace
    while True:
        try:
            os.killpg(process.pid, 0)
        except ProcessLookupError:
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)


def group_left(process):
    """The ``ps`` lines of the processes left in the child's process group (for a failure's message)."""
    listing = subprocess.run(["ps", "-eo", "pid,ppid,pgid,stat,etimes,args"], capture_output=True, text=True)
    return [line for line in listing.stdout.splitlines()[1:] if line.split()[2:3] == [str(process.pid)]]
