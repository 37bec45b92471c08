/*
 * A minimal FMI 2.0 co-simulation host in C, the way C/C++ vehicle tools load FMUs.
 *
 * It unzips nothing: it is given the FMU's shared library (binaries/linux64/<id>.so
 * of an unzipped FMU) and the resource URI (file:///.../resources), dlopens the
 * library, resolves the FMI functions it needs, instantiates one co-simulation
 * slave, sets Real parameters in initialization mode, then for each input value
 * sets the input, takes one step and prints the output, one line per step:
 *
 *     <time after the step> <output>        (both %.17g: a double prints exactly)
 *
 * Usage:
 *     fmu_host [--libpython LIB] [--libpython-on-failure LIB] [--cycles N] [--real VR=VALUE]...
 *              LIBRARY RESOURCE_URI GUID VR_IN VR_OUT STEP IN_1 [IN_2 ...]
 *
 * --libpython LIB   dlopen LIB with RTLD_GLOBAL before the FMU: pythonfmu's
 *                   library needs the Python C API but does not link libpython
 *                   (the alternative is LD_PRELOAD=LIB).
 * --libpython-on-failure LIB
 *                   when fmi2Instantiate fails, dlopen LIB with RTLD_GLOBAL and
 *                   instantiate once more (a host that follows the FMU's message).
 * --cycles N        before the run, 200 fmi2Instantiate/fmi2FreeInstance cycles to
 *                   warm up, then N more; prints "fmu_host: N cycles grew the
 *                   resident size by B bytes" (VmRSS, /proc/self/status).
 * --real VR=VALUE   fmi2SetReal(VR, VALUE) in initialization mode (parameters and
 *                   constant inputs, e.g. the controller's v_car).
 *
 * Exit status 0 on success; otherwise a message on stderr naming the failed call.
 * On stderr it also says whether this thread kept one Python thread state through
 * every step ("fmu_host: one thread state: 1"), as the FMU should keep it.
 *
 * The FMI 2.0 types and function types come from the standard's headers, as fmpy
 * ships them: compile with -I <fmpy>/c-code.
 */

#define _POSIX_C_SOURCE 200809L /* dlopen, dlsym */

#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* The FMI 2.0 standard's types and function types, from the headers fmpy ships (fmpy/c-code, on -I). */
#include "fmi2FunctionTypes.h"

/* ---- host --------------------------------------------------------------------- */

static void logger(fmi2ComponentEnvironment env, fmi2String instanceName, fmi2Status status,
                   fmi2String category, fmi2String message, ...)
{
    (void)env;
    /* pythonfmu passes the finished text as `message`: print it, do not format it. */
    fprintf(stderr, "[%s] status %d %s: %s\n", instanceName ? instanceName : "?", (int)status,
            category ? category : "", message ? message : "");
}

static void *resolve(void *library, const char *name)
{
    void *symbol = dlsym(library, name);
    if (symbol == NULL) {
        fprintf(stderr, "fmu_host: %s not found: %s\n", name, dlerror());
        exit(3);
    }
    return symbol;
}

/* The resident size of this process in bytes (VmRSS), or -1. */
static long resident(void)
{
    FILE *status = fopen("/proc/self/status", "r");
    char line[256];
    long kib = -1;
    while (status != NULL && fgets(line, sizeof line, status) != NULL)
        if (strncmp(line, "VmRSS:", 6) == 0)
            kib = strtol(line + 6, NULL, 10);
    if (status != NULL)
        fclose(status);
    return kib < 0 ? -1 : kib * 1024;
}

static void check(fmi2Status status, const char *call)
{
    if (status != fmi2OK) {
        fprintf(stderr, "fmu_host: %s returned status %d\n", call, (int)status);
        exit(4);
    }
}

static int parse_vr(const char *text, fmi2ValueReference *vr)
{
    char *end;
    unsigned long value = strtoul(text, &end, 10);
    if (end == text || *end != '\0')
        return 0;
    *vr = (fmi2ValueReference)value;
    return 1;
}

static int parse_real(const char *text, fmi2Real *value)
{
    char *end;
    *value = strtod(text, &end);
    return end != text && *end == '\0';
}

#define MAX_PARAMS 64

int main(int argc, char **argv)
{
    fmi2ValueReference param_vr[MAX_PARAMS];
    fmi2Real param_value[MAX_PARAMS];
    size_t n_params = 0;
    const char *libpython_on_failure = NULL;
    long cycles = 0;
    int i = 1;

    for (; i < argc && strncmp(argv[i], "--", 2) == 0; i++) {
        if (strcmp(argv[i], "--libpython") == 0 && i + 1 < argc) {
            /* RTLD_GLOBAL: the Python C API symbols must be visible to the FMU's library. */
            if (dlopen(argv[++i], RTLD_NOW | RTLD_GLOBAL) == NULL) {
                fprintf(stderr, "fmu_host: cannot load %s: %s\n", argv[i], dlerror());
                return 2;
            }
        } else if (strcmp(argv[i], "--libpython-on-failure") == 0 && i + 1 < argc) {
            libpython_on_failure = argv[++i];
        } else if (strcmp(argv[i], "--cycles") == 0 && i + 1 < argc) {
            char *end;
            cycles = strtol(argv[++i], &end, 10);
            if (end == argv[i] || *end != '\0' || cycles < 0) {
                fprintf(stderr, "fmu_host: bad --cycles %s\n", argv[i]);
                return 1;
            }
        } else if (strcmp(argv[i], "--real") == 0 && i + 1 < argc && n_params < MAX_PARAMS) {
            char *assignment = argv[++i];
            char *equals = strchr(assignment, '=');
            if (equals == NULL) {
                fprintf(stderr, "fmu_host: --real wants VR=VALUE, not %s\n", assignment);
                return 1;
            }
            *equals = '\0';
            if (!parse_vr(assignment, &param_vr[n_params]) ||
                !parse_real(equals + 1, &param_value[n_params])) {
                fprintf(stderr, "fmu_host: bad --real %s=%s\n", assignment, equals + 1);
                return 1;
            }
            n_params++;
        } else {
            fprintf(stderr, "fmu_host: unknown option %s\n", argv[i]);
            return 1;
        }
    }
    if (argc - i < 7) {
        fprintf(stderr,
                "usage: fmu_host [--libpython LIB] [--libpython-on-failure LIB] [--cycles N] "
                "[--real VR=VALUE]... LIBRARY RESOURCE_URI GUID VR_IN VR_OUT STEP IN_1 [IN_2 ...]\n");
        return 1;
    }
    const char *library_path = argv[i];
    const char *resource_uri = argv[i + 1];
    const char *guid = argv[i + 2];
    fmi2ValueReference vr_in, vr_out;
    fmi2Real step;
    if (!parse_vr(argv[i + 3], &vr_in) || !parse_vr(argv[i + 4], &vr_out) ||
        !parse_real(argv[i + 5], &step) || !(step > 0.0)) {
        fprintf(stderr, "fmu_host: bad VR_IN, VR_OUT or STEP\n");
        return 1;
    }
    int first_input = i + 6;

    void *library = dlopen(library_path, RTLD_NOW | RTLD_LOCAL);
    if (library == NULL) {
        fprintf(stderr, "fmu_host: cannot load %s: %s\n", library_path, dlerror());
        return 2;
    }
    fmi2InstantiateTYPE *instantiate = (fmi2InstantiateTYPE *)resolve(library, "fmi2Instantiate");
    fmi2SetupExperimentTYPE *setup_experiment =
        (fmi2SetupExperimentTYPE *)resolve(library, "fmi2SetupExperiment");
    fmi2EnterInitializationModeTYPE *enter_initialization =
        (fmi2EnterInitializationModeTYPE *)resolve(library, "fmi2EnterInitializationMode");
    fmi2ExitInitializationModeTYPE *exit_initialization =
        (fmi2ExitInitializationModeTYPE *)resolve(library, "fmi2ExitInitializationMode");
    fmi2SetRealTYPE *set_real = (fmi2SetRealTYPE *)resolve(library, "fmi2SetReal");
    fmi2GetRealTYPE *get_real = (fmi2GetRealTYPE *)resolve(library, "fmi2GetReal");
    fmi2DoStepTYPE *do_step = (fmi2DoStepTYPE *)resolve(library, "fmi2DoStep");
    fmi2TerminateTYPE *terminate = (fmi2TerminateTYPE *)resolve(library, "fmi2Terminate");
    fmi2FreeInstanceTYPE *free_instance = (fmi2FreeInstanceTYPE *)resolve(library, "fmi2FreeInstance");

    fmi2CallbackFunctions callbacks = {logger, calloc, free, NULL, NULL};
    fmi2Component c = instantiate("c_host", fmi2CoSimulation, guid, resource_uri, &callbacks,
                                  fmi2False, fmi2True);
    if (c == NULL && libpython_on_failure != NULL) {
        fprintf(stderr, "fmu_host: fmi2Instantiate failed; loading %s and trying again\n", libpython_on_failure);
        if (dlopen(libpython_on_failure, RTLD_NOW | RTLD_GLOBAL) == NULL) {
            fprintf(stderr, "fmu_host: cannot load %s: %s\n", libpython_on_failure, dlerror());
            return 2;
        }
        c = instantiate("c_host", fmi2CoSimulation, guid, resource_uri, &callbacks, fmi2False, fmi2True);
    }
    if (c == NULL) {
        fprintf(stderr, "fmu_host: fmi2Instantiate failed\n");
        return 4;
    }
    if (cycles > 0) {
        long before = 0;
        for (long k = -200; k < cycles; k++) {
            if (k == 0)
                before = resident();
            free_instance(c);
            c = instantiate("c_host", fmi2CoSimulation, guid, resource_uri, &callbacks, fmi2False, fmi2True);
            if (c == NULL) {
                fprintf(stderr, "fmu_host: fmi2Instantiate failed in cycle %ld\n", k);
                return 4;
            }
        }
        fprintf(stderr, "fmu_host: %ld cycles grew the resident size by %ld bytes\n", cycles, resident() - before);
    }
    check(setup_experiment(c, fmi2False, 0.0, 0.0, fmi2False, 0.0), "fmi2SetupExperiment");
    check(enter_initialization(c), "fmi2EnterInitializationMode");
    if (n_params > 0)
        check(set_real(c, param_vr, n_params, param_value), "fmi2SetReal (parameters)");
    check(exit_initialization(c), "fmi2ExitInitializationMode");

    /* The thread state of this thread after each step (Python's public API, found in the process). */
    void *(*this_thread_state)(void) = (void *(*)(void))dlsym(RTLD_DEFAULT, "PyGILState_GetThisThreadState");
    void *first_state = NULL;
    int one_state = this_thread_state != NULL;
    for (int k = 0; first_input + k < argc; k++) {
        fmi2Real input, output;
        if (!parse_real(argv[first_input + k], &input)) {
            fprintf(stderr, "fmu_host: bad input %s\n", argv[first_input + k]);
            return 1;
        }
        fmi2Real t = k * step;
        check(set_real(c, &vr_in, 1, &input), "fmi2SetReal");
        check(do_step(c, t, step, fmi2True), "fmi2DoStep");
        check(get_real(c, &vr_out, 1, &output), "fmi2GetReal");
        void *state = this_thread_state != NULL ? this_thread_state() : NULL;
        if (k == 0)
            first_state = state;
        one_state &= state != NULL && state == first_state;
        printf("%.17g %.17g\n", t + step, output);
    }

    fprintf(stderr, "fmu_host: one thread state: %d\n", one_state);
    check(terminate(c), "fmi2Terminate");
    free_instance(c);
    fflush(stdout);
    dlclose(library);
    return 0;
}
