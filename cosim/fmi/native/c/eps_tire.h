/*
 * Tire and road load torque at the column, as plain C: saturation with
 * hysteresis when parking, a linear spring when driving.  The same operations
 * as the Python core cosim/core/tire.py.  Compile with -ffp-contract=off.
 */
#ifndef EPS_TIRE_H
#define EPS_TIRE_H

#define EPS_TIRE_MODE_AUTO 0
#define EPS_TIRE_MODE_PARK 1
#define EPS_TIRE_MODE_DRIVE 2

typedef struct EpsTire {
    /* parameters */
    int mode;
    double K_tire_park, theta_max, K_tire_drive, v_park_max;
    /* inputs */
    double theta_2, v_car;
    /* outputs */
    double tau_l, theta_t;
} EpsTire;

/* The first update; 2 if it would be non-finite. */
int eps_tire_setup(EpsTire *c);

/* One update from the inputs.  Returns 0, or 1 if a result would be non-finite
 * (then nothing is changed). */
int eps_tire_step(EpsTire *c);

#endif
