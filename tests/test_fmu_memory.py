"""Memory per pythonfmu instance (issue 31 item 7): instantiate/free cycles, each probe in a process of its own.

pythonfmu 0.7.0's findClass leaks, at each of its instantiations, about 2.7 kB of Python objects
(docs/faults.md); 3000 cycles grew the process by 7.4 MB. The FMUs' entry library keeps a freed
instance with its model and answers a later fmi2Instantiate like it (same GUID, folder and
visibility, any name) with fmi2Reset, which pythonfmu serves without findClass. These tests bound the growth
(an RSS bound, after warm-up cycles: no speed figure) and check that a reused instance is a fresh
one, that the host's new callbacks are the ones used, and that the kept instances are bounded.
"""

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the entry library is Linux's")

PRELUDE = r"""
import gc, json, sys, tempfile
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
from cosim.hosting.fmu import fmi2_callbacks
folder = extract(sys.argv[1], tempfile.mkdtemp())
md = read_model_description(folder)
vr = {v.name: v.valueReference for v in md.modelVariables}
fmu = FMU2Slave(guid=md.guid, unzipDirectory=folder, modelIdentifier=md.coSimulation.modelIdentifier,
                instanceName="cycles")
fmu.instantiate()
def cycle(name="cycles"):
    fmu.fmi2FreeInstance(fmu.component)  # not fmpy's freeInstance, which unloads the library
    fmu.instanceName = name
    fmu.instantiate()
"""

CYCLES = PRELUDE + r"""
import tracemalloc
n, named = int(sys.argv[2]), sys.argv[3] == "named"
names = iter(f"car{k}.plant" if named else "cycles" for k in range(10 ** 9))
def rss():
    with open("/proc/self/status") as status:
        return next(int(line.split()[1]) * 1024 for line in status if line.startswith("VmRSS"))
for _ in range(200):  # warm-up: the allocator's arenas and Python's caches settle
    cycle(next(names))
gc.collect()
before = rss()
for _ in range(n):
    cycle(next(names))
gc.collect()
grown = rss() - before
tracemalloc.start()
first = tracemalloc.take_snapshot()
for _ in range(n):
    cycle(next(names))
gc.collect()
traced = sum(stat.size_diff for stat in tracemalloc.take_snapshot().compare_to(first, "filename"))
print(json.dumps({"rss": grown, "traced": traced, "path_entries": sys.path.count(sys.path[0])}))
"""

FRESH = PRELUDE + r"""
def run(k_p):
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    start = fmu.getReal([vr["J1"]])[0]
    fmu.setReal([vr["J1"]], [k_p])
    fmu.exitInitializationMode()
    fmu.setReal([vr["tau_a_ref"]], [5.0])
    for k in range(10):
        fmu.doStep(k * 1e-3, 1e-3)
    return start, fmu.getReal([vr["theta_2"]])[0]
first = run(0.06)
cycle()  # the same name, GUID and folder: the kept instance, reset
again = run(0.06)
cycle("other")  # another name: the same kept instance
other = run(0.06)
print(json.dumps({"first": first, "again": again, "other": other}))
"""

LOGGERS = PRELUDE + r"""
from fmpy.fmi2 import fmi2CallbackLoggerTYPE
old_log, new_log = [], []
def callbacks(log):
    made = fmi2_callbacks([])
    made.logger = fmi2CallbackLoggerTYPE(lambda env, name, status, category, message:
                                         log.append((name.decode(), status, message.decode())))
    return made
fmu.fmi2FreeInstance(fmu.component)
old = callbacks(old_log)
fmu.instantiate(callbacks=old, loggingOn=True)
fmu.fmi2FreeInstance(fmu.component)
new = callbacks(new_log)
fmu.instanceName = "renamed"
fmu.instantiate(callbacks=new, loggingOn=True)
try:
    fmu.doStep(0.0, 1e-3)  # before initialisation: refused with an error-level message
    refused = False
except Exception:
    refused = True
print(json.dumps({"refused": refused, "old": old_log, "new": new_log}))
"""

AFTER_FAILURE = PRELUDE + r"""
fmu.setupExperiment(startTime=0.0)
fmu.enterInitializationMode()
fmu.setReal([vr["J1"]], [-2.0])
try:
    fmu.exitInitializationMode()  # refused: the adapter raises, pythonfmu released its side
    failed = False
except Exception:
    failed = True
cycle()  # that instance is freed for good, not kept: a new one
fmu.setupExperiment(startTime=0.0)
fmu.enterInitializationMode()
start = fmu.getReal([vr["J1"]])[0]
fmu.exitInitializationMode()
fmu.doStep(0.0, 1e-3)
print(json.dumps({"failed": failed, "start": start}))
"""

BOUNDED = PRELUDE + r"""
fmu.fmi2FreeInstance(fmu.component)
components = []
for k in range(12):
    fmu.instanceName = f"n{k}"
    fmu.instantiate()
    components.append(fmu.component)
for component in components:
    fmu.fmi2FreeInstance(component)
gc.collect()
name = md.coSimulation.modelIdentifier
slaves = sum(1 for o in gc.get_objects() if type(o).__name__ == name)
fmu.instanceName = "again"  # a kept one, reset
fmu.instantiate()
fmu.setupExperiment(startTime=0.0)
fmu.enterInitializationMode()
fmu.exitInitializationMode()
fmu.doStep(0.0, 1e-3)
print(json.dumps({"slaves": slaves}))
"""


def _probe(script, fmu, *arguments):
    found = subprocess.run([sys.executable, "-c", script, str(fmu), *map(str, arguments)], capture_output=True,
                           text=True, timeout=600)
    assert found.returncode == 0, found.stderr[-2000:]
    return json.loads(found.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("names", ["same", "named"])
def test_instantiate_free_cycles_keep_memory_bounded(fmu_paths, names):
    """One name for every instance, or a name of its own for each (car17.plant, ...)."""
    n = 3000
    grown = _probe(CYCLES, fmu_paths["plant"], n, names)
    assert grown["rss"] < 1 << 20, grown  # issue 31: 3000 cycles grow the process by less than 1 MB
    # Python's allocations: one slave object alive at the end (about 36 kB), nothing a cycle
    # (pythonfmu's findClass left about 2.7 kB a cycle, 8 MB here).
    assert grown["traced"] < 100_000, grown
    assert grown["path_entries"] == 1, grown  # findClass put the folder on sys.path at every instantiation


def test_a_reused_instance_starts_as_instantiated(fmu_paths):
    runs = _probe(FRESH, fmu_paths["plant"])
    start, theta_2 = runs["first"]
    assert start == 0.044 and theta_2 > 0.0  # J1's start value; pushed by 5 N m for 10 ms
    assert runs["again"] == runs["first"]  # J1 back at its start value, time at 0, the same steps
    assert runs["other"] == runs["first"]


def test_a_reused_instance_logs_to_its_new_host_only(fmu_paths):
    found = _probe(LOGGERS, fmu_paths["plant"])
    assert found["refused"]
    assert found["old"] == []
    ((name, status, message),) = found["new"]
    assert name == "renamed" and status == 3  # the host's name now, not the first instantiation's
    assert "doStep called before exitInitializationMode" in message


def test_an_instance_that_failed_is_not_kept(fmu_paths):
    assert _probe(AFTER_FAILURE, fmu_paths["plant"]) == {"failed": True, "start": 0.044}


def test_the_freed_instances_kept_are_few(fmu_paths):
    """12 instances freed: at most 8 are kept (with their slave objects), the others freed."""
    assert _probe(BOUNDED, fmu_paths["plant"])["slaves"] <= 8
