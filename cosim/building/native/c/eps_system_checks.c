/* EpsSystem's C that is no equation (generated: eps_system.c): the parameter messages, the inner
 * cores set up (eps_system_inner_cores, generated, gives them their parameters), the band-pass's
 * sections (its design band_pass_design is translated), the check of a restored state.
 * Required flags: -ffp-contract=off, no -ffast-math. */
#include <math.h>
#include <stddef.h>
#include <stdio.h>
#include <string.h>

#include "eps_format.h"
#include "eps_system.h"

#define BAND_LOW EPS_SYSTEM_BAND_LOW
#define BAND_HIGH EPS_SYSTEM_BAND_HIGH
#define BAND_ORDER EPS_SYSTEM_BAND_ORDER

int eps_system_check(const EpsSystem *c, char *buf, unsigned long n)
{
    EpsPlant plant;
    EpsController controller;
    char ts[40];
    size_t used = 0;
    eps_system_inner_cores(c, &plant, &controller);
    buf[0] = '\0';
    if (eps_controller_check(&controller, buf, n))
        used = strlen(buf);
    if (!(BAND_HIGH < 0.5 / c->Ts) && used + 2 < n) {
        eps_repr(c->Ts, ts, sizeof ts);
        char low[40], high[40], longest[40];
        snprintf(buf + used, n - used, "%sTs = %s is too long for tau_s_vib's %s-%s Hz band: it must be < %s s",
                 used ? "; " : "", ts, eps_g(BAND_LOW, 6, low, sizeof low), eps_g(BAND_HIGH, 6, high, sizeof high),
                 eps_g(0.5 / BAND_HIGH, 6, longest, sizeof longest));
    }
    return buf[0] != '\0';
}

/* SystemCore._inner_setup: the inner cores from the parameters, set up, and the band-pass twice
 * (eight sections); 1 if the band-pass has no pole pairs (never, once checked). */
int eps_system_inner_setup(EpsSystem *c)
{
    double b0[BAND_ORDER], a1[BAND_ORDER], a2[BAND_ORDER];
    int i, j;
    eps_system_inner_cores(c, &c->plant, &c->controller);
    if (eps_plant_setup(&c->plant, c->start_time) || eps_controller_setup(&c->controller, c->start_time)
        || eps_system_fn_band_pass_design(BAND_ORDER, BAND_LOW, BAND_HIGH, c->Ts, b0, a1, a2) != BAND_ORDER)
        return 1;
    for (j = 0; j < 2; j++)
        for (i = 0; i < BAND_ORDER; i++) {
            double *s = c->vib_coefficients + 3 * (j * BAND_ORDER + i);
            s[0] = b0[i], s[1] = a1[i], s[2] = a2[i];
        }
    return 0;
}

int eps_system_state_check(const EpsSystem *c, char *buf, unsigned long n)
{
    EpsSystem fresh = *c;
    int i;
    if (eps_system_setup(&fresh, c->start_time) != 0
        || memcmp(&fresh.plant, &c->plant, offsetof(EpsPlant, tau_h)) != 0
        || memcmp(&fresh.controller, &c->controller, offsetof(EpsController, tau_s)) != 0
        || memcmp(fresh.vib_coefficients, c->vib_coefficients, sizeof c->vib_coefficients) != 0
        || fresh.tolerance != c->tolerance) {
        snprintf(buf, n, "its inner cores' parameters, band-pass or tolerance are not those its parameters give");
        return 1;
    }
    if (eps_controller_state_check(&c->controller, buf, n))
        return 1;
    for (i = 0; i < 2 * EPS_SYSTEM_VIB_SECTIONS; i++)
        if (c->vib_memory[i] - c->vib_memory[i] != 0.0) {
            snprintf(buf, n, "its vibration filter memory is not finite");
            return 1;
        }
    if (c->vib_sum - c->vib_sum != 0.0 || c->vib_sum < 0.0 || !(c->vib_count >= 0.0 && floor(c->vib_count) == c->vib_count)) {
        snprintf(buf, n, "its vibration sums are not a finite sum from 0 and a whole count");
        return 1;
    }
    return 0;
}
