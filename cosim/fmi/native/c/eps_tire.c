/* Tire and road load: see eps_tire.h.  Required flags: -ffp-contract=off, no -ffast-math. */
#include <math.h>

#include "eps_tire.h"

int eps_tire_step(EpsTire *c)
{
    double th2 = c->theta_2, tht, tau_l;
    int mode = c->mode;
    if (mode == EPS_TIRE_MODE_PARK || (mode == EPS_TIRE_MODE_AUTO && fabs(c->v_car) < c->v_park_max)) {
        double width = c->theta_max;
        tht = c->theta_t;
        if (th2 - tht > width)
            tht = th2 - width;
        else if (th2 - tht < -width)
            tht = th2 + width;
        tau_l = c->K_tire_park * (th2 - tht);
    } else {
        tht = th2;
        tau_l = c->K_tire_drive * th2;
    }
    if ((tht - tht) + (tau_l - tau_l) != 0.0)
        return 1;
    c->theta_t = tht;
    c->tau_l = tau_l;
    return 0;
}

int eps_tire_setup(EpsTire *c)
{
    c->theta_t = c->theta_2;
    c->tau_l = 0.0;
    return eps_tire_step(c) ? 2 : 0;
}
