/*
 * The angle-driven driver as plain C: a PD law on the steering-wheel angle
 * tracks a sine or a tabulated angle command.  The same operations as the
 * Python core cosim/core/driver.py.  Compile with -ffp-contract=off.
 */
#ifndef EPS_DRIVER_H
#define EPS_DRIVER_H

typedef struct EpsDriver {
    /* parameters */
    double Kp, Kd, amplitude, frequency, offset;
    char *angle_table; /* owned by the FMU layer */
    /* inputs */
    double theta_1, omega_1;
    /* outputs */
    double tau_h, theta_ref;
    /* internal state */
    double start_time, omega;
    int ready;          /* set up: the table below is parsed from angle_table */
    int n_points;
    double *times;      /* n_points each, or NULL for the sine; derived from angle_table */
    double *angles;
} EpsDriver;

/* Why angle_table cannot be parsed, into buf (size n); 0 if it can. */
int eps_driver_check(const EpsDriver *c, char *buf, unsigned long n);

/* Parse the table and compute the first output; 1 if out of memory, 2 if it would be non-finite. */
int eps_driver_setup(EpsDriver *c, double start_time);

/* Evaluate the law at t.  Returns 0, or 1 if a result would be non-finite. */
int eps_driver_step(EpsDriver *c, double t);

/* Free what setup allocated (not angle_table). */
void eps_driver_release(EpsDriver *c);

/* After the fields were copied from a saved state: allocate the table again; 1 if out of memory. */
int eps_driver_rederive(EpsDriver *c);

#endif
