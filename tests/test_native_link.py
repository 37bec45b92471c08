"""Several native FMUs in one binary (issue 32, item 3).

Every symbol of a native FMU's sources but the FMI functions is static or carries the model's
prefix (``eps_prefix.h``: ``<modelIdentifier>_``), so that with ``FMI3_FUNCTION_PREFIX`` two FMI
3.0 FMUs' sources compile and link into one program; fmpy's FMI 2.0 header ignores
``FMI2_FUNCTION_PREFIX``, so two FMI 2.0 FMUs' fmi2 functions still clash, but nothing else does.
"""

import math
import re
import shutil
import subprocess
import zipfile

import pytest
from fmpy import extract, read_model_description
from fmpy.fmi3 import FMU3Slave

from cosim.building.native import C_FLAGS, fmi_include_dir

INSTANCES = ["plant", "controller", "tire", "driver", "system", "vehicle"]
COMPILER = shutil.which("cc") or shutil.which("gcc")
pytestmark = pytest.mark.skipif(COMPILER is None or shutil.which("nm") is None, reason="needs cc and nm")


def _sources(path, folder):
    with zipfile.ZipFile(path) as archive:
        for name in archive.namelist():
            if name.startswith("sources/"):
                archive.extract(name, folder)
    return folder / "sources"


def _objects(sources, out, defines=()):
    out.mkdir(parents=True, exist_ok=True)
    objects = []
    for source in sorted(sources.glob("*.c")):
        target = out / (source.stem + ".o")
        subprocess.run([COMPILER, *C_FLAGS, "-fPIC", "-fvisibility=hidden", "-Wall", *defines, f"-I{sources}",
                        f"-I{fmi_include_dir()}", "-c", str(source), "-o", str(target)], check=True,
                       capture_output=True)
        objects.append(target)
    return objects


def _declared(version):
    """The FMI functions fmpy's header of ``version`` names."""
    text = (fmi_include_dir() / f"fmi{version}Functions.h").read_text()
    return set(re.findall(rf"^\s*#define (fmi{version}\w+)\s+fmi{version}FullName", text, re.MULTILINE))


def _globals(*files, dynamic=False):
    done = subprocess.run(["nm", "-D" if dynamic else "-g", "--defined-only", *map(str, files)], check=True,
                          capture_output=True, text=True)
    return {line.split()[-1] for line in done.stdout.splitlines() if len(line.split()) == 3}


@pytest.mark.parametrize("version", [2, 3])
@pytest.mark.parametrize("instance", INSTANCES)
def test_no_global_symbol_but_the_fmi_functions_and_the_models_prefixed_names(native_fmu_paths, native3_fmu_paths,
                                                                             instance, version, tmp_path):
    path = (native_fmu_paths if version == 2 else native3_fmu_paths)[instance]
    model = read_model_description(str(path)).coSimulation.modelIdentifier
    sources = _sources(path, tmp_path)
    defines = ["-DFMI3_FUNCTION_PREFIX=Host_"] if version == 3 else []
    symbols = _globals(*_objects(sources, tmp_path / "objects", defines))
    fmi = {name for name in symbols if name.startswith("Host_fmi3" if version == 3 else "fmi2")}
    declared = _declared(version)
    if version == 3:  # every function of the standard, prefixed
        assert fmi == {f"Host_{name}" for name in declared}
    else:  # the co-simulation ones and those common to both interfaces
        assert fmi <= declared and len(fmi) == 34
    others = symbols - fmi
    assert others and all(name.startswith(f"{model}_") for name in others), sorted(others)
    # The FMU's binary exports the FMI functions only.
    with zipfile.ZipFile(path) as archive:
        binary = next(n for n in archive.namelist() if n.startswith("binaries/") and n.endswith(".so"))
        archive.extract(binary, tmp_path / "fmu")
    exported = _globals(tmp_path / "fmu" / binary, dynamic=True)
    assert exported and all(name.startswith(f"fmi{version}") for name in exported), sorted(exported)


_MAIN = r"""
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include "fmi3FunctionTypes.h"

#define DECLARE(prefix)                                                                                     \
    fmi3InstantiateCoSimulationTYPE prefix##fmi3InstantiateCoSimulation;                                    \
    fmi3EnterInitializationModeTYPE prefix##fmi3EnterInitializationMode;                                    \
    fmi3ExitInitializationModeTYPE prefix##fmi3ExitInitializationMode;                                      \
    fmi3SetFloat64TYPE prefix##fmi3SetFloat64;                                                              \
    fmi3GetFloat64TYPE prefix##fmi3GetFloat64;                                                              \
    fmi3DoStepTYPE prefix##fmi3DoStep;                                                                      \
    fmi3FreeInstanceTYPE prefix##fmi3FreeInstance;
DECLARE(Plant_)
DECLARE(Controller_)

static void say(fmi3InstanceEnvironment env, fmi3Status status, fmi3String category, fmi3String message)
{
    (void)env, (void)category;
    fprintf(stderr, "%d %s\n", (int)status, message);
}

/* argv: plant token, controller token, the plant's tau_h, tau_a_ref, tau_s and the controller's
 * tau_s, tau_a_ref value references, the number of steps. */
int main(int argc, char **argv)
{
    fmi3Instance p, c;
    fmi3ValueReference h = atoi(argv[3]), ref = atoi(argv[4]), s = atoi(argv[5]), cs = atoi(argv[6]),
                       ca = atoi(argv[7]);
    fmi3Boolean event, end, early;
    fmi3Float64 last, torque = 0.0, assist = 0.0, t;
    int k, n = atoi(argv[8]);
    if (argc != 9)
        return 2;
    p = Plant_fmi3InstantiateCoSimulation("plant", argv[1], NULL, fmi3False, fmi3False, fmi3False, fmi3False,
                                          NULL, 0, NULL, say, NULL);
    c = Controller_fmi3InstantiateCoSimulation("controller", argv[2], NULL, fmi3False, fmi3False, fmi3False,
                                               fmi3False, NULL, 0, NULL, say, NULL);
    if (p == NULL || c == NULL)
        return 3;
    if (Plant_fmi3EnterInitializationMode(p, fmi3False, 0.0, 0.0, fmi3False, 0.0) ||
        Plant_fmi3ExitInitializationMode(p) ||
        Controller_fmi3EnterInitializationMode(c, fmi3False, 0.0, 0.0, fmi3False, 0.0) ||
        Controller_fmi3ExitInitializationMode(c))
        return 4;
    for (k = 0; k < n; k++) {
        double drive = 3.0 * sin(0.002 * k);
        t = k * 1e-4;
        if (Controller_fmi3SetFloat64(c, &cs, 1, &torque, 1) ||
            Controller_fmi3DoStep(c, t, 1e-4, fmi3True, &event, &end, &early, &last) ||
            Controller_fmi3GetFloat64(c, &ca, 1, &assist, 1) ||
            Plant_fmi3SetFloat64(p, &h, 1, &drive, 1) || Plant_fmi3SetFloat64(p, &ref, 1, &assist, 1) ||
            Plant_fmi3DoStep(p, t, 1e-4, fmi3True, &event, &end, &early, &last) ||
            Plant_fmi3GetFloat64(p, &s, 1, &torque, 1))
            return 5;
    }
    printf("%a %a\n", torque, assist);
    Plant_fmi3FreeInstance(p);
    Controller_fmi3FreeInstance(c);
    return 0;
}
"""


def test_two_fmi3_fmus_sources_link_into_one_program_that_runs_them_as_their_binaries_do(native3_fmu_paths,
                                                                                        tmp_path):
    mds = {name: read_model_description(str(native3_fmu_paths[name])) for name in ("plant", "controller")}
    objects = []
    for name, prefix in (("plant", "Plant_"), ("controller", "Controller_")):
        sources = _sources(native3_fmu_paths[name], tmp_path / name)
        objects += _objects(sources, tmp_path / name / "objects", [f"-DFMI3_FUNCTION_PREFIX={prefix}"])
    (tmp_path / "main.c").write_text(_MAIN)
    program = tmp_path / "two_fmus"
    subprocess.run([COMPILER, *C_FLAGS, "-Wall", "-Werror", f"-I{fmi_include_dir()}", str(tmp_path / "main.c"),
                    *map(str, objects), "-o", str(program), "-lm"], check=True, capture_output=True)
    vr = {name: {v.name: v.valueReference for v in md.modelVariables} for name, md in mds.items()}
    steps = 3000
    done = subprocess.run([str(program), mds["plant"].guid, mds["controller"].guid, str(vr["plant"]["tau_h"]),
                           str(vr["plant"]["tau_a_ref"]), str(vr["plant"]["tau_s"]), str(vr["controller"]["tau_s"]),
                           str(vr["controller"]["tau_a_ref"]), str(steps)], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, (done.returncode, done.stderr)
    torque, assist = (float.fromhex(x) for x in done.stdout.split())
    # The same loop through the FMUs' own binaries (fmpy): the same numbers, bit for bit.
    fmus = {}
    for name, md in mds.items():
        fmu = FMU3Slave(guid=md.guid, unzipDirectory=extract(str(native3_fmu_paths[name]),
                                                             unzipdir=str(tmp_path / f"{name}_fmu")),
                        modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        fmu.instantiate()
        fmu.enterInitializationMode(startTime=0.0)
        fmu.exitInitializationMode()
        fmus[name] = fmu
    tau_s = tau_a = 0.0
    for k in range(steps):
        t = k * 1e-4
        fmus["controller"].setFloat64([vr["controller"]["tau_s"]], [tau_s])
        fmus["controller"].doStep(t, 1e-4)
        (tau_a,) = fmus["controller"].getFloat64([vr["controller"]["tau_a_ref"]])
        fmus["plant"].setFloat64([vr["plant"]["tau_h"], vr["plant"]["tau_a_ref"]], [3.0 * math.sin(0.002 * k), tau_a])
        fmus["plant"].doStep(t, 1e-4)
        (tau_s,) = fmus["plant"].getFloat64([vr["plant"]["tau_s"]])
    for fmu in fmus.values():
        fmu.freeInstance()
    assert (torque, assist) == (tau_s, tau_a) and abs(tau_s) > 0.1
