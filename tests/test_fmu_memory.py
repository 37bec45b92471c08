"""Memory per pythonfmu instance (issue 31 item 7): instantiate/free cycles in a process of their own.

pythonfmu 0.7.0's findClass leaks, on every fmi2Instantiate, a list of the MRO and the repr and
UTF-8 bytes of each MRO entry of every class in the slave script's namespace (about 2.2 kB a cycle
here, docs/performance.md); the adapter's own share is one pointer a cycle (the module dict it
pins against pythonfmu's extra Py_DECREF).  Both are measured: the adapter's allocations exactly
(tracemalloc, by file), the process's RSS with a bound that allows for pythonfmu's.
"""

import json
import subprocess
import sys

SCRIPT = r"""
import gc, json, sys, tempfile, tracemalloc
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
path, n = sys.argv[1], int(sys.argv[2])
folder = extract(path, tempfile.mkdtemp())
md = read_model_description(folder)
fmu = FMU2Slave(guid=md.guid, unzipDirectory=folder, modelIdentifier=md.coSimulation.modelIdentifier,
                instanceName="cycles")
def cycle():
    fmu.instantiate()
    fmu.fmi2FreeInstance(fmu.component)  # not fmpy's freeInstance, which unloads the library
def rss():
    with open("/proc/self/status") as status:
        return next(int(line.split()[1]) * 1024 for line in status if line.startswith("VmRSS"))
for _ in range(200):
    cycle()
gc.collect()
before = rss()
for _ in range(n):
    cycle()
gc.collect()
grown = rss() - before
tracemalloc.start()
first = tracemalloc.take_snapshot()
for _ in range(n):
    cycle()
gc.collect()
ours = sum(stat.size_diff for stat in tracemalloc.take_snapshot().compare_to(first, "filename")
           if "eps_fmu_" in stat.traceback[0].filename)
print(json.dumps({"rss": grown, "ours": ours}))
"""


def test_instantiate_free_cycles_keep_memory_bounded(fmu_paths):
    n = 3000
    found = subprocess.run([sys.executable, "-c", SCRIPT, str(fmu_paths["plant"]), str(n)], capture_output=True,
                           text=True, timeout=600)
    assert found.returncode == 0, found.stderr[-2000:]
    grown = json.loads(found.stdout.strip().splitlines()[-1])
    # The adapter: a pointer a cycle in a growing list (about 18 B with its spare room), far below 1 MB.
    assert grown["ours"] < 32 * n, grown
    # The process: pythonfmu's ~2.2 kB a cycle in Python objects and its C++ allocations, and 1 MB more.
    assert grown["rss"] < n * 3000 + (1 << 20), grown
