/*
 * The EPS parking/driving loop in plain C, no FMI: the four cores' step
 * functions called in the master's Gauss-Seidel order (driver, tire,
 * controller, plant; each reading the plant's latest outputs, the plant the
 * others'), with the master's time grid.  It is the physical floor of this
 * model for the benchmark, and, being compiled from the same step functions
 * as the native FMUs (translated from the Python cores), gives the cores'
 * tau_s bit for bit.
 *
 * Parameters are set by name through the generated variable tables
 * (eps_tables.h).  Compile with -ffp-contract=off.
 */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "eps_tables.h"

#if defined(_WIN32)
#define EPS_PLAIN_EXPORT __declspec(dllexport)
#else
#define EPS_PLAIN_EXPORT __attribute__((visibility("default")))
#endif

typedef struct EpsPlain {
    EpsPlant plant;
    EpsController controller;
    EpsTire tire;
    EpsDriver driver;
} EpsPlain;

static void defaults(void *core, const EpsVariable *table, int n)
{
    int i;
    for (i = 0; i < n; i++) {
        char *at = (char *)core + table[i].offset;
        if (table[i].type == EPS_REAL)
            *(double *)at = table[i].start_real;
        else if (table[i].type == EPS_INTEGER)
            *(int *)at = table[i].start_integer;
        else
            *(char **)at = NULL;
    }
}

EPS_PLAIN_EXPORT EpsPlain *eps_plain_new(void)
{
    EpsPlain *p = (EpsPlain *)calloc(1, sizeof *p);
    if (p == NULL)
        return NULL;
    defaults(&p->plant, eps_plant_variables, EPS_PLANT_VARIABLES_COUNT);
    defaults(&p->controller, eps_controller_variables, EPS_CONTROLLER_VARIABLES_COUNT);
    defaults(&p->tire, eps_tire_variables, EPS_TIRE_VARIABLES_COUNT);
    defaults(&p->driver, eps_driver_variables, EPS_DRIVER_VARIABLES_COUNT);
    return p;
}

EPS_PLAIN_EXPORT void eps_plain_free(EpsPlain *p)
{
    if (p == NULL)
        return;
    eps_driver_release(&p->driver);
    free(p->driver.angle_table);
    free(p);
}

/* Set instance.name (Real, Integer or String: number or text); 0 on success, 1 if unknown. */
EPS_PLAIN_EXPORT int eps_plain_set(EpsPlain *p, const char *instance, const char *name, double number,
                                   const char *text)
{
    const EpsVariable *table;
    void *core;
    int n, i;
    if (strcmp(instance, "plant") == 0)
        table = eps_plant_variables, n = EPS_PLANT_VARIABLES_COUNT, core = &p->plant;
    else if (strcmp(instance, "controller") == 0)
        table = eps_controller_variables, n = EPS_CONTROLLER_VARIABLES_COUNT, core = &p->controller;
    else if (strcmp(instance, "tire") == 0)
        table = eps_tire_variables, n = EPS_TIRE_VARIABLES_COUNT, core = &p->tire;
    else if (strcmp(instance, "driver") == 0)
        table = eps_driver_variables, n = EPS_DRIVER_VARIABLES_COUNT, core = &p->driver;
    else
        return 1;
    for (i = 0; i < n; i++)
        if (strcmp(table[i].name, name) == 0) {
            char *at = (char *)core + table[i].offset;
            if (table[i].type == EPS_REAL) {
                *(double *)at = number;
            } else if (table[i].type == EPS_INTEGER) {
                *(int *)at = (int)number;
            } else {
                char *copy = (char *)malloc(strlen(text) + 1);
                if (copy == NULL)
                    return 1;
                strcpy(copy, text);
                free(*(char **)at);
                *(char **)at = copy;
            }
            return 0;
        }
    return 1;
}

/* Run from start to stop by step; tau_s gets the plant's tau_s after each step (n_steps values).
 * Returns the number of steps taken (fewer if a step function refused to overflow), -1 on setup failure. */
EPS_PLAIN_EXPORT long eps_plain_run(EpsPlain *p, double start, double stop, double step, double *tau_s)
{
    EpsPlant *plant = &p->plant;
    EpsController *controller = &p->controller;
    EpsTire *tire = &p->tire;
    EpsDriver *driver = &p->driver;
    long n_steps = (long)ceil((stop - start) / step - 1e-9), i;
    if (n_steps < 1)
        n_steps = 1;
    if (p->driver.angle_table == NULL && eps_plain_set(p, "driver", "angle_table", 0.0, ""))
        return -1;
    if (eps_driver_setup(driver, start) || eps_tire_setup(tire, start) || eps_controller_setup(controller, start)
        || eps_plant_setup(plant, start))
        return -1;
    for (i = 0; i < n_steps; i++) {
        double t = start + (double)i * step;
        double h = i < n_steps - 1 ? step : stop - t;
        driver->theta_1 = plant->theta_1;
        driver->omega_1 = plant->omega_1;
        if (eps_driver_step(driver, t, h))
            return i;
        tire->theta_2 = plant->theta_2;
        if (eps_tire_step(tire, t, h))
            return i;
        controller->tau_s = plant->tau_s;
        if (eps_controller_step(controller, t, h))
            return i;
        plant->tau_h = driver->tau_h;
        plant->tau_l = tire->tau_l;
        plant->tau_a_ref = controller->tau_a_ref;
        if (eps_plant_step(plant, t, h))
            return i;
        tau_s[i] = plant->tau_s;
    }
    return n_steps;
}
