/*
 * A small FMI 3.0 co-simulation master in C: the parking loop of the four native FMI 3.0 FMUs
 * (Driver, TireLoad, EpsController, EpsPlant, Gauss-Seidel in that order, each reading the others'
 * latest outputs), loaded from their binaries with dlopen (LoadLibraryA on Windows).  It prints the
 * plant's tau_s after every step as %.17g (a double exactly), so that runs on several platforms
 * (x86_64 Linux, Windows under wine, aarch64 Linux under qemu) can be compared bit for bit.
 *
 * usage: fmi3_host STEPS STEP  then for the driver, the tire, the controller and the plant:
 *        LIBRARY TOKEN, then the value references: driver theta_1 omega_1 tau_h; tire theta_2 tau_l;
 *        controller tau_s tau_a_ref; plant tau_h tau_a_ref tau_l theta_1 omega_1 theta_2 tau_s
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi3FunctionTypes.h"

#if defined(_WIN32)
#include <windows.h>
static void *load(const char *path) { return (void *)LoadLibraryA(path); }
static void *symbol(void *library, const char *name) { return (void *)GetProcAddress((HMODULE)library, name); }
#else
#include <dlfcn.h>
static void *load(const char *path) { return dlopen(path, RTLD_NOW | RTLD_LOCAL); }
static void *symbol(void *library, const char *name) { return dlsym(library, name); }
#endif

typedef struct Fmu {
    fmi3InstantiateCoSimulationTYPE *instantiate;
    fmi3EnterInitializationModeTYPE *enter;
    fmi3ExitInitializationModeTYPE *exit_;
    fmi3SetFloat64TYPE *set;
    fmi3GetFloat64TYPE *get;
    fmi3DoStepTYPE *step;
    fmi3FreeInstanceTYPE *free_;
    fmi3Instance instance;
} Fmu;

static void say(fmi3InstanceEnvironment env, fmi3Status status, fmi3String category, fmi3String message)
{
    (void)env, (void)category;
    fprintf(stderr, "%d %s\n", (int)status, message);
}

/* A function of the library, through memcpy: ISO C has no cast from an object pointer to a function's. */
#define BIND(fmu, field, library, name)                                                \
    do {                                                                               \
        void *found = symbol(library, name);                                           \
        if (found == NULL) {                                                           \
            fprintf(stderr, "no %s\n", name);                                          \
            return 1;                                                                  \
        }                                                                              \
        memcpy(&(fmu)->field, &found, sizeof found);                                   \
    } while (0)

static int open_fmu(Fmu *fmu, const char *path, const char *token, const char *name)
{
    void *library = load(path);
    if (library == NULL) {
        fprintf(stderr, "cannot load %s\n", path);
        return 1;
    }
    BIND(fmu, instantiate, library, "fmi3InstantiateCoSimulation");
    BIND(fmu, enter, library, "fmi3EnterInitializationMode");
    BIND(fmu, exit_, library, "fmi3ExitInitializationMode");
    BIND(fmu, set, library, "fmi3SetFloat64");
    BIND(fmu, get, library, "fmi3GetFloat64");
    BIND(fmu, step, library, "fmi3DoStep");
    BIND(fmu, free_, library, "fmi3FreeInstance");
    fmu->instance = fmu->instantiate(name, token, NULL, fmi3False, fmi3False, fmi3False, fmi3False, NULL, 0, NULL,
                                     say, NULL);
    if (fmu->instance == NULL || fmu->enter(fmu->instance, fmi3False, 0.0, 0.0, fmi3False, 0.0) != fmi3OK ||
        fmu->exit_(fmu->instance) != fmi3OK)
        return 1;
    return 0;
}

/* One step of an FMU: its inputs set, the step taken, its outputs read; nonzero if a call failed. */
static int advance(Fmu *fmu, double t, double h, const fmi3ValueReference *in, const double *inputs, size_t n_in,
                   const fmi3ValueReference *out, double *outputs, size_t n_out)
{
    fmi3Boolean event, end, early;
    fmi3Float64 last;
    return fmu->set(fmu->instance, in, n_in, inputs, n_in) != fmi3OK ||
           fmu->step(fmu->instance, t, h, fmi3True, &event, &end, &early, &last) != fmi3OK ||
           fmu->get(fmu->instance, out, n_out, outputs, n_out) != fmi3OK;
}

int main(int argc, char **argv)
{
    Fmu driver, tire, controller, plant;
    fmi3ValueReference vr[14];
    double theta_1 = 0.0, omega_1 = 0.0, theta_2 = 0.0, tau_s = 0.0, tau_h = 0.0, tau_l = 0.0, tau_a_ref = 0.0;
    double h;
    long k, steps;
    int i;
    if (argc != 3 + 8 + 14) {
        fprintf(stderr, "usage: see the head of fmi3_host.c\n");
        return 2;
    }
    steps = atol(argv[1]);
    h = atof(argv[2]);
    for (i = 0; i < 14; i++)
        vr[i] = (fmi3ValueReference)atol(argv[11 + i]);
    if (open_fmu(&driver, argv[3], argv[4], "driver") || open_fmu(&tire, argv[5], argv[6], "tire") ||
        open_fmu(&controller, argv[7], argv[8], "controller") || open_fmu(&plant, argv[9], argv[10], "plant"))
        return 3;
    for (k = 0; k < steps; k++) {
        double t = (double)k * h, at_driver[2], at_plant[3], plant_out[4];
        at_driver[0] = theta_1, at_driver[1] = omega_1;
        if (advance(&driver, t, h, vr, at_driver, 2, vr + 2, &tau_h, 1) ||
            advance(&tire, t, h, vr + 3, &theta_2, 1, vr + 4, &tau_l, 1) ||
            advance(&controller, t, h, vr + 5, &tau_s, 1, vr + 6, &tau_a_ref, 1))
            return 4;
        at_plant[0] = tau_h, at_plant[1] = tau_a_ref, at_plant[2] = tau_l;
        if (advance(&plant, t, h, vr + 7, at_plant, 3, vr + 10, plant_out, 4))
            return 4;
        theta_1 = plant_out[0], omega_1 = plant_out[1], theta_2 = plant_out[2], tau_s = plant_out[3];
        printf("%.17g\n", tau_s);
    }
    driver.free_(driver.instance);
    tire.free_(tire.instance);
    controller.free_(controller.instance);
    plant.free_(plant.instance);
    return 0;
}
