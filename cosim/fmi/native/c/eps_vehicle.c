/* The single-track vehicle: see eps_vehicle.h.  Required flags: -ffp-contract=off, no -ffast-math. */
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

/* The outputs from the states at speed v; 1 if one is non-finite (nothing changed then). */
static int outputs(EpsVehicle *c, double v_y, double r, double v)
{
    double c_f = c->C_f, c_r = c->C_r, a = c->a, b = c->b, i_s = c->i_s;
    double delta = c->theta_2 / i_s;
    double f_f = c_f * (delta - (v_y + a * r) / v);
    double f_r = -c_r * (v_y - b * r) / v;
    double tau_l = c->trail * f_f / i_s;
    double a_y = (f_f + f_r) / c->m;
    double beta = atan(v_y / v);
    if ((delta - delta) + (tau_l - tau_l) + (a_y - a_y) + (beta - beta) + (v_y - v_y) + (r - r) != 0.0)
        return 1;
    c->v_y = v_y;
    c->yaw_rate = r;
    c->delta = delta;
    c->tau_l = tau_l;
    c->a_y = a_y;
    c->beta = beta;
    return 0;
}

int eps_vehicle_setup(EpsVehicle *c)
{
    return outputs(c, 0.0, 0.0, c->v_car) ? 2 : 0;
}

int eps_vehicle_step(EpsVehicle *c, double h)
{
    double v = c->v_car;
    double nd = ceil(h / c->h_max - 1e-9);
    long long n, i;
    double dt, half, sixth, inv_m, inv_iz, a, b, c_f, c_r, inv_v, delta, vy, r;
    if (nd < 1.0)
        nd = 1.0;
    n = (long long)nd;
    dt = h / nd;
    half = 0.5 * dt;
    sixth = dt / 6.0;
    inv_m = 1.0 / c->m;
    inv_iz = 1.0 / c->I_z;
    a = c->a;
    b = c->b;
    c_f = c->C_f;
    c_r = c->C_r;
    inv_v = 1.0 / v;
    delta = c->theta_2 / c->i_s;
    vy = c->v_y;
    r = c->yaw_rate;
    for (i = 0; i < n; i++) {
        double f_f, f_r, k1, l1, k2, l2, k3, l3, k4, l4, y, s;
        f_f = c_f * (delta - (vy + a * r) * inv_v);
        f_r = -c_r * (vy - b * r) * inv_v;
        k1 = (f_f + f_r) * inv_m - v * r;
        l1 = (a * f_f - b * f_r) * inv_iz;

        y = vy + half * k1;
        s = r + half * l1;
        f_f = c_f * (delta - (y + a * s) * inv_v);
        f_r = -c_r * (y - b * s) * inv_v;
        k2 = (f_f + f_r) * inv_m - v * s;
        l2 = (a * f_f - b * f_r) * inv_iz;

        y = vy + half * k2;
        s = r + half * l2;
        f_f = c_f * (delta - (y + a * s) * inv_v);
        f_r = -c_r * (y - b * s) * inv_v;
        k3 = (f_f + f_r) * inv_m - v * s;
        l3 = (a * f_f - b * f_r) * inv_iz;

        y = vy + dt * k3;
        s = r + dt * l3;
        f_f = c_f * (delta - (y + a * s) * inv_v);
        f_r = -c_r * (y - b * s) * inv_v;
        k4 = (f_f + f_r) * inv_m - v * s;
        l4 = (a * f_f - b * f_r) * inv_iz;

        vy += sixth * (k1 + 2.0 * (k2 + k3) + k4);
        r += sixth * (l1 + 2.0 * (l2 + l3) + l4);
    }
    return outputs(c, vy, r, v);
}
