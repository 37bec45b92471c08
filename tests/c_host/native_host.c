/*
 * An FMI 2.0 co-simulation master in C for FMUs that need no Python: it runs
 * several FMUs in one Gauss-Seidel loop, as a vehicle tool would.
 *
 * Each FMU is given by its shared library (binaries/<platform>/<id>.so or .dll of an
 * unzipped FMU), resource URI and GUID.  The host instantiates every FMU,
 * sets the given parameters and constant inputs in initialization mode,
 * reads every connected output, then takes the steps: per step, in the
 * order the FMUs were given, the FMU's connected inputs are set from the
 * latest outputs, it steps, and its outputs are read (the loop of the
 * eps-cosim master).  After every step it prints the recorded outputs:
 *
 *     <time after the step> <value> ...        (%.17g: a double prints exactly)
 *
 * Usage:
 *     native_host [--fmu NAME LIBRARY URI GUID]... [--real NAME VR VALUE]...
 *                 [--integer NAME VR VALUE]... [--connect NAME VR NAME VR]...
 *                 [--record NAME VR]... --stop T --step H
 *     native_host --cycles N LIBRARY URI GUID      (instantiate/initialise/step/free N times,
 *                                                   then print the resident memory in kB)
 *
 * --connect FROM VR_OUT TO VR_IN: the output VR_OUT of FROM feeds the input VR_IN of TO.
 * On stderr it says whether any Python C-API symbol is reachable in the process (not on Windows:
 * "python symbols: not checked").
 * Exit status 0 on success; otherwise a message on stderr naming the failed call.
 *
 * One source for every platform: POSIX dlopen/dlsym, on Windows (_WIN32) LoadLibraryA and
 * GetProcAddress. Built with cc, with mingw-w64 (run under wine) and with aarch64-linux-gnu-gcc
 * (run under qemu-aarch64):
 *     cc -std=c99 -O2 -I<fmi2 headers> -o native_host native_host.c -ldl -lm
 *     x86_64-w64-mingw32-gcc -std=c99 -O2 -static-libgcc -I<fmi2 headers> -o native_host.exe native_host.c
 * Only the official FMI 2.0 headers (fmi2FunctionTypes.h) are used for the types.
 */
#ifndef _WIN32
#define _GNU_SOURCE /* dlopen, dlsym, RTLD_DEFAULT */
#endif

#ifdef _WIN32
#include <windows.h>
#else
#include <dlfcn.h>
#endif
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2FunctionTypes.h"

#define MAX_FMUS 8
#define MAX_LINKS 64

typedef struct {
    const char *name;
    void *library;
    fmi2Component c;
    fmi2InstantiateTYPE *instantiate;
    fmi2FreeInstanceTYPE *free_instance;
    fmi2SetupExperimentTYPE *setup;
    fmi2EnterInitializationModeTYPE *enter;
    fmi2ExitInitializationModeTYPE *exit_init;
    fmi2TerminateTYPE *terminate;
    fmi2SetRealTYPE *set_real;
    fmi2SetIntegerTYPE *set_integer;
    fmi2GetRealTYPE *get_real;
    fmi2DoStepTYPE *do_step;
} Fmu;

typedef struct {
    int from, to;
    fmi2ValueReference out, in;
    double value;
} Link;

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status, fmi2String category,
                   fmi2String message, ...)
{
    (void)env;
    fprintf(stderr, "[%s %d %s] %s\n", name ? name : "?", (int)status, category ? category : "", message);
}

static const fmi2CallbackFunctions callbacks = {logger, calloc, free, NULL, NULL};

static void die(const char *fmt, ...)
{
    va_list args;
    va_start(args, fmt);
    vfprintf(stderr, fmt, args);
    va_end(args);
    fputc('\n', stderr);
    exit(1);
}

#ifdef _WIN32
static void *symbol(void *library, const char *name)
{
    FARPROC found = GetProcAddress((HMODULE)library, name);
    void *address;
    if (found == NULL)
        die("GetProcAddress(%s): Windows error %lu", name, (unsigned long)GetLastError());
    memcpy(&address, &found, sizeof address);
    return address;
}

static void *open_library(const char *path)
{
    void *library = (void *)LoadLibraryA(path);
    if (library == NULL)
        die("LoadLibraryA(%s): Windows error %lu", path, (unsigned long)GetLastError());
    return library;
}

static const char *python_symbols(void)
{
    return "not checked";
}
#else
static void *symbol(void *library, const char *name)
{
    void *address = dlsym(library, name);
    if (address == NULL)
        die("dlsym(%s): %s", name, dlerror());
    return address;
}

static void *open_library(const char *path)
{
    void *library = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (library == NULL)
        die("dlopen(%s): %s", path, dlerror());
    return library;
}

static const char *python_symbols(void)
{
    return dlsym(RTLD_DEFAULT, "Py_IsInitialized") ? "present" : "absent";
}
#endif

static void load(Fmu *fmu, const char *path)
{
    fmu->library = open_library(path);
    *(void **)&fmu->instantiate = symbol(fmu->library, "fmi2Instantiate");
    *(void **)&fmu->free_instance = symbol(fmu->library, "fmi2FreeInstance");
    *(void **)&fmu->setup = symbol(fmu->library, "fmi2SetupExperiment");
    *(void **)&fmu->enter = symbol(fmu->library, "fmi2EnterInitializationMode");
    *(void **)&fmu->exit_init = symbol(fmu->library, "fmi2ExitInitializationMode");
    *(void **)&fmu->terminate = symbol(fmu->library, "fmi2Terminate");
    *(void **)&fmu->set_real = symbol(fmu->library, "fmi2SetReal");
    *(void **)&fmu->set_integer = symbol(fmu->library, "fmi2SetInteger");
    *(void **)&fmu->get_real = symbol(fmu->library, "fmi2GetReal");
    *(void **)&fmu->do_step = symbol(fmu->library, "fmi2DoStep");
}

static void check(fmi2Status status, const char *call, const char *name)
{
    if (status > fmi2Warning)
        die("%s(%s) returned %d", call, name, (int)status);
}

/* The resident memory in kB (Linux's /proc; -1 elsewhere). */
static long resident_kb(void)
{
    long pages = 0, resident = 0;
    FILE *file = fopen("/proc/self/statm", "r");
    if (file == NULL)
        return -1;
    if (fscanf(file, "%ld %ld", &pages, &resident) != 2)
        resident = -1;
    fclose(file);
    return resident * 4;
}

static int cycles(long n, const char *path, const char *uri, const char *guid)
{
    Fmu fmu;
    long i;
    memset(&fmu, 0, sizeof fmu);
    fmu.name = "cycle";
    load(&fmu, path);
    for (i = 0; i < n; i++) {
        fmi2Component c = fmu.instantiate("cycle", fmi2CoSimulation, guid, uri, &callbacks, fmi2False, fmi2False);
        if (c == NULL)
            die("fmi2Instantiate failed in cycle %ld", i);
        check(fmu.setup(c, fmi2False, 0.0, 0.0, fmi2False, 0.0), "fmi2SetupExperiment", "cycle");
        check(fmu.enter(c), "fmi2EnterInitializationMode", "cycle");
        check(fmu.exit_init(c), "fmi2ExitInitializationMode", "cycle");
        check(fmu.do_step(c, 0.0, 1e-4, fmi2True), "fmi2DoStep", "cycle");
        check(fmu.terminate(c), "fmi2Terminate", "cycle");
        fmu.free_instance(c);
        if (i == n / 10)
            printf("after %ld: %ld\n", i + 1, resident_kb());
    }
    printf("after %ld: %ld\n", n, resident_kb());
    return 0;
}

static int find(Fmu *fmus, int n, const char *name)
{
    int i;
    for (i = 0; i < n; i++)
        if (strcmp(fmus[i].name, name) == 0)
            return i;
    die("no --fmu named %s", name);
    return -1;
}

int main(int argc, char **argv)
{
    Fmu fmus[MAX_FMUS];
    Link links[MAX_LINKS], records[MAX_LINKS];
    int n_fmus = 0, n_links = 0, n_records = 0, a, k, j;
    double stop = -1.0, step = -1.0, start = 0.0;
    long n_steps, i;
    memset(fmus, 0, sizeof fmus);

    fprintf(stderr, "python symbols: %s\n", python_symbols());
    if (argc >= 2 && strcmp(argv[1], "--cycles") == 0) {
        if (argc != 6)
            die("usage: native_host --cycles N LIBRARY URI GUID");
        return cycles(atol(argv[2]), argv[3], argv[4], argv[5]);
    }
    /* First pass: the FMUs, instantiated in the order given. */
    for (a = 1; a < argc; a++) {
        if (strcmp(argv[a], "--fmu") == 0 && a + 4 < argc) {
            Fmu *fmu = &fmus[n_fmus++];
            if (n_fmus > MAX_FMUS)
                die("too many FMUs");
            fmu->name = argv[a + 1];
            load(fmu, argv[a + 2]);
            fmu->c = fmu->instantiate(fmu->name, fmi2CoSimulation, argv[a + 4], argv[a + 3], &callbacks,
                                      fmi2False, fmi2False);
            if (fmu->c == NULL)
                die("fmi2Instantiate(%s) returned NULL", fmu->name);
            a += 4;
        } else if (strcmp(argv[a], "--stop") == 0 && a + 1 < argc) {
            stop = atof(argv[++a]);
        } else if (strcmp(argv[a], "--step") == 0 && a + 1 < argc) {
            step = atof(argv[++a]);
        }
    }
    if (n_fmus == 0 || !(stop > start) || !(step > 0.0))
        die("usage: native_host --fmu NAME LIBRARY URI GUID ... --stop T --step H");
    for (k = 0; k < n_fmus; k++) {
        check(fmus[k].setup(fmus[k].c, fmi2False, 0.0, start, fmi2True, stop), "fmi2SetupExperiment", fmus[k].name);
        check(fmus[k].enter(fmus[k].c), "fmi2EnterInitializationMode", fmus[k].name);
    }
    /* Second pass: values, connections, records. */
    for (a = 1; a < argc; a++) {
        if (strcmp(argv[a], "--fmu") == 0) {
            a += 4;
        } else if ((strcmp(argv[a], "--real") == 0 || strcmp(argv[a], "--integer") == 0) && a + 3 < argc) {
            Fmu *fmu = &fmus[find(fmus, n_fmus, argv[a + 1])];
            fmi2ValueReference vr = (fmi2ValueReference)strtoul(argv[a + 2], NULL, 10);
            if (argv[a][2] == 'r') {
                fmi2Real value = strtod(argv[a + 3], NULL);
                check(fmu->set_real(fmu->c, &vr, 1, &value), "fmi2SetReal", fmu->name);
            } else {
                fmi2Integer value = atoi(argv[a + 3]);
                check(fmu->set_integer(fmu->c, &vr, 1, &value), "fmi2SetInteger", fmu->name);
            }
            a += 3;
        } else if (strcmp(argv[a], "--connect") == 0 && a + 4 < argc) {
            Link *link = &links[n_links++];
            if (n_links > MAX_LINKS)
                die("too many connections");
            link->from = find(fmus, n_fmus, argv[a + 1]);
            link->out = (fmi2ValueReference)strtoul(argv[a + 2], NULL, 10);
            link->to = find(fmus, n_fmus, argv[a + 3]);
            link->in = (fmi2ValueReference)strtoul(argv[a + 4], NULL, 10);
            a += 4;
        } else if (strcmp(argv[a], "--record") == 0 && a + 2 < argc) {
            Link *record = &records[n_records++];
            if (n_records > MAX_LINKS)
                die("too many records");
            record->from = find(fmus, n_fmus, argv[a + 1]);
            record->out = (fmi2ValueReference)strtoul(argv[a + 2], NULL, 10);
            a += 2;
        } else if (strcmp(argv[a], "--stop") == 0 || strcmp(argv[a], "--step") == 0) {
            a += 1;
        } else {
            die("unknown or incomplete argument %s", argv[a]);
        }
    }
    for (k = 0; k < n_fmus; k++)
        check(fmus[k].exit_init(fmus[k].c), "fmi2ExitInitializationMode", fmus[k].name);
    for (j = 0; j < n_links; j++)
        check(fmus[links[j].from].get_real(fmus[links[j].from].c, &links[j].out, 1, &links[j].value),
              "fmi2GetReal", fmus[links[j].from].name);

    n_steps = (long)ceil((stop - start) / step - 1e-9);
    if (n_steps < 1)
        n_steps = 1;
    for (i = 0; i < n_steps; i++) {
        double t = start + (double)i * step;
        double h = i < n_steps - 1 ? step : stop - t;
        for (k = 0; k < n_fmus; k++) {
            Fmu *fmu = &fmus[k];
            for (j = 0; j < n_links; j++)
                if (links[j].to == k)
                    check(fmu->set_real(fmu->c, &links[j].in, 1, &links[j].value), "fmi2SetReal", fmu->name);
            check(fmu->do_step(fmu->c, t, h, fmi2True), "fmi2DoStep", fmu->name);
            for (j = 0; j < n_links; j++)
                if (links[j].from == k)
                    check(fmu->get_real(fmu->c, &links[j].out, 1, &links[j].value), "fmi2GetReal", fmu->name);
        }
        printf("%.17g", t + h);
        for (j = 0; j < n_records; j++) {
            double value;
            check(fmus[records[j].from].get_real(fmus[records[j].from].c, &records[j].out, 1, &value),
                  "fmi2GetReal", fmus[records[j].from].name);
            printf(" %.17g", value);
        }
        putchar('\n');
    }
    for (k = 0; k < n_fmus; k++) {
        check(fmus[k].terminate(fmus[k].c), "fmi2Terminate", fmus[k].name);
        fmus[k].free_instance(fmus[k].c);
    }
    fprintf(stderr, "python symbols after the run: %s\n", python_symbols());
    return 0;
}
