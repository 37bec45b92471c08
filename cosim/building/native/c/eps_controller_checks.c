/* The EPS controller's C that is no equation (generated: eps_controller.c): the speed-table message
 * and the check of a restored state. */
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
