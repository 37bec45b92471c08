/* The single-track vehicle's C that is no equation (generated: eps_vehicle.c): the speed messages. */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "eps_format.h"
#include "eps_vehicle.h"

static int speed_problem(double v, char *buf, unsigned long n)
{
    char text[40], lowest[40];
    eps_repr(v, text, sizeof text);
    snprintf(buf, n, "v_car = %s m/s is below %s m/s: the single-track Vehicle's slip angles are undefined at "
             "standstill; use the tire load (TireLoad) for parking", text,
             eps_g(EPS_VEHICLE_MIN_SPEED, 6, lowest, sizeof lowest));
    return 1;
}

int eps_vehicle_check(const EpsVehicle *c, char *buf, unsigned long n)
{
    return c->v_car >= EPS_VEHICLE_MIN_SPEED ? 0 : speed_problem(c->v_car, buf, n);
}

int eps_vehicle_refusal(const EpsVehicle *c, double t, char *buf, unsigned long n)
{
    char text[40];
    size_t used;
    if (c->v_car >= EPS_VEHICLE_MIN_SPEED)
        return 0;
    speed_problem(c->v_car, buf, n);
    used = strlen(buf);
    eps_repr(t, text, sizeof text);
    if (used < n)
        snprintf(buf + used, n - used, " (at t = %s s)", text);
    return 1;
}
