/* The EPS controller: see eps_controller.h.  Required flags: -ffp-contract=off, no -ffast-math. */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "eps_controller.h"
#include "eps_format.h"

static const double *speed_field(const EpsController *c, int i)
{
    const double *speeds[EPS_CONTROLLER_KV_TABLE_SIZE] = {
        &c->kv_speed_1, &c->kv_speed_2, &c->kv_speed_3, &c->kv_speed_4, &c->kv_speed_5, &c->kv_speed_6};
    return speeds[i];
}

static const double *gain_field(const EpsController *c, int i)
{
    const double *gains[EPS_CONTROLLER_KV_TABLE_SIZE] = {
        &c->kv_gain_1, &c->kv_gain_2, &c->kv_gain_3, &c->kv_gain_4, &c->kv_gain_5, &c->kv_gain_6};
    return gains[i];
}

int eps_controller_check(const EpsController *c, char *buf, unsigned long n)
{
    int i;
    for (i = 1; i < c->kv_points; i++) {
        double a = *speed_field(c, i - 1), b = *speed_field(c, i);
        if (!(b > a)) {
            char at[40], before[40];
            eps_repr(b, at, sizeof at);
            eps_repr(a, before, sizeof before);
            snprintf(buf, n, "kv_speed_%d = %s must be > kv_speed_%d = %s: "
                     "the K_v speed table must increase strictly", i + 1, at, i, before);
            return 1;
        }
    }
    return 0;
}

static void tustin_section(double p, double z, double ts, double *out)
{
    double cz = 2.0 / (ts * z);
    double cp = 2.0 / (ts * p);
    double a0 = 1.0 + cp;
    out[0] = (1.0 + cz) / a0;
    out[1] = (1.0 - cz) / a0;
    out[2] = (1.0 - cp) / a0;
}

static double gain_at(const EpsController *c, double v)
{
    const double *speeds = c->speeds;
    const double *gains = c->gains;
    int last = c->kv_points - 1, i;
    double v0;
    if (v <= speeds[0])
        return gains[0];
    if (v >= speeds[last])
        return gains[last];
    i = 1;
    while (speeds[i] < v)
        i++;
    v0 = speeds[i - 1];
    return gains[i - 1] + (gains[i] - gains[i - 1]) * (v - v0) / (speeds[i] - v0);
}

void eps_controller_setup(EpsController *c, double start_time)
{
    const double poles[EPS_CONTROLLER_MAX_SECTIONS] = {c->p_1, c->p_2, c->p_3, c->p_4};
    const double zeros[EPS_CONTROLLER_MAX_SECTIONS] = {c->z_1, c->z_2, c->z_3, c->z_4};
    int i;
    c->start_time = start_time;
    for (i = 0; i < EPS_CONTROLLER_MAX_SECTIONS; i++) {
        c->memory[i] = 0.0;
        c->coefficients[3 * i] = c->coefficients[3 * i + 1] = c->coefficients[3 * i + 2] = 0.0;
        if (i < c->n_sections)
            tustin_section(poles[i], zeros[i], c->Ts, c->coefficients + 3 * i);
    }
    for (i = 0; i < EPS_CONTROLLER_KV_TABLE_SIZE; i++) {
        c->speeds[i] = *speed_field(c, i);
        c->gains[i] = *gain_field(c, i);
    }
    c->sample_count = 0.0;
    c->next_sample = start_time;
    c->tolerance = 1e-6 * c->Ts;
    c->K_v = gain_at(c, fabs(c->v_car));
    c->tau_a_map = 0.0;
    c->tau_a_ref = 0.0;
}

int eps_controller_step(EpsController *c, double t, double h)
{
    double end = t + h - c->tolerance;
    double tau_s, kv, excess, u, y, ts, start, k, next_sample, limit, check;
    double memory[EPS_CONTROLLER_MAX_SECTIONS];
    const double *coefficients = c->coefficients;
    int n = c->n_sections, i, j;
    if (c->next_sample > end)
        return 0;
    tau_s = c->tau_s;
    kv = gain_at(c, fabs(c->v_car));
    excess = fabs(tau_s) - c->tau_s0;
    if (excess > 0.0)
        u = tau_s > 0.0 ? kv * excess : -kv * excess;
    else
        u = 0.0;
    for (i = 0; i < n; i++)
        memory[i] = c->memory[i];
    ts = c->Ts;
    start = c->start_time;
    k = c->sample_count;
    y = u;
    for (;;) {
        y = u;
        j = 0;
        for (i = 0; i < n; i++) {
            double b0 = coefficients[j];
            double b1 = coefficients[j + 1];
            double a1 = coefficients[j + 2];
            double out = b0 * y + memory[i];
            memory[i] = b1 * y - a1 * out;
            y = out;
            j += 3;
        }
        k += 1.0;
        next_sample = start + k * ts;
        if (next_sample > end)
            break;
    }
    check = (y - y) + (u - u) + (kv - kv);
    for (i = 0; i < n; i++)
        check += memory[i] - memory[i];
    if (check != 0.0)
        return 1;
    for (i = 0; i < n; i++)
        c->memory[i] = memory[i];
    c->sample_count = k;
    c->next_sample = next_sample;
    limit = c->tau_a_max;
    if (y > limit)
        y = limit;
    else if (y < -limit)
        y = -limit;
    c->K_v = kv;
    c->tau_a_map = u;
    c->tau_a_ref = y;
    return 0;
}

/* A whole number from 0 to 2^53, as a sample count is. */
static int whole_count(double k)
{
    return k >= 0.0 && k <= 9007199254740992.0 && floor(k) == k;
}

int eps_controller_state_check(const EpsController *c, char *buf, unsigned long n)
{
    EpsController fresh = *c;
    int i;
    eps_controller_setup(&fresh, c->start_time);
    if (memcmp(fresh.coefficients, c->coefficients, sizeof c->coefficients) != 0
        || memcmp(fresh.speeds, c->speeds, sizeof c->speeds) != 0
        || memcmp(fresh.gains, c->gains, sizeof c->gains) != 0 || fresh.tolerance != c->tolerance) {
        snprintf(buf, n, "its filter coefficients, K_v table or tolerance are not those its parameters give");
        return 1;
    }
    for (i = 0; i < EPS_CONTROLLER_MAX_SECTIONS; i++)
        if (c->memory[i] - c->memory[i] != 0.0 || (i >= c->n_sections && c->memory[i] != 0.0)) {
            snprintf(buf, n, "its filter memory %d is not finite or not in use", i + 1);
            return 1;
        }
    if (!whole_count(c->sample_count) || c->next_sample != c->start_time + c->sample_count * c->Ts) {
        snprintf(buf, n, "its sample count is not a whole number from 0, or its next sample is not where "
                 "that count puts it");
        return 1;
    }
    return 0;
}
