/*
 * The angle-driven driver as plain C: a PD law on the steering-wheel angle
 * tracks an angle command (sine, step steer, ramp, sine with dwell, table).
 * The same operations, and the same table search, as the Python core
 * cosim/core/driver.py (whose docstring defines the manoeuvres).
 * Compile with -ffp-contract=off and without -ffast-math.
 */
#ifndef EPS_DRIVER_H
#define EPS_DRIVER_H

#define EPS_DRIVER_AUTO 0
#define EPS_DRIVER_SINE 1
#define EPS_DRIVER_STEP 2
#define EPS_DRIVER_RAMP 3
#define EPS_DRIVER_SINE_DWELL 4
#define EPS_DRIVER_TABLE 5

typedef struct EpsDriver {
    /* parameters */
    int manoeuvre;
    double Kp, Kd, amplitude, frequency, offset, t_start, rise_time, rate, dwell_time;
    char *angle_table; /* owned by the FMU layer */
    /* inputs */
    double theta_1, omega_1;
    /* outputs */
    double tau_h, theta_ref;
    /* internal state */
    double start_time, omega;
    int kind;           /* the manoeuvre that runs */
    int ready;          /* set up: the table below is parsed from angle_table */
    int k;              /* the table interval of the last lookup */
    int n_points;
    double *times;      /* n_points each (the table manoeuvre), else NULL; derived from angle_table */
    double *angles;
} EpsDriver;

/* Why the parameters cannot make a command (as the core's _extra_problems), into buf; 0 if they can. */
int eps_driver_check(const EpsDriver *c, char *buf, unsigned long n);

/* Parse the table and compute the first outputs; 1 if out of memory, 2 if they would be non-finite. */
int eps_driver_setup(EpsDriver *c, double start_time);

/* The law at t, the command at t + h.  Returns 0, or 1 if a result would be non-finite
 * (then nothing is changed). */
int eps_driver_step(EpsDriver *c, double t, double h);

/* Free what setup allocated (not angle_table). */
void eps_driver_release(EpsDriver *c);

/* After the fields were copied from a saved state: allocate the table again; 1 if out of memory. */
int eps_driver_rederive(EpsDriver *c);

#endif
