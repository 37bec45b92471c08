/*
 * The single-track (bicycle) vehicle as plain C: lateral velocity and yaw rate
 * by fixed-step RK4, the aligning torque at the column.  The same operations,
 * in the same order, as the Python core cosim/core/vehicle.py.
 * Compile with -ffp-contract=off and without -ffast-math.
 */
#ifndef EPS_VEHICLE_H
#define EPS_VEHICLE_H

#define EPS_VEHICLE_MIN_SPEED 1.0

typedef struct EpsVehicle {
    /* parameters */
    double m, I_z, a, b, C_f, C_r, trail, i_s, h_max;
    /* inputs */
    double theta_2, v_car;
    /* outputs */
    double tau_l, yaw_rate, a_y, beta, delta;
    /* internal state */
    double v_y;
} EpsVehicle;

/* The speed problem at initialisation, into buf; 0 if none. */
int eps_vehicle_check(const EpsVehicle *c, char *buf, unsigned long n);

/* Why a step at t cannot be taken (the speed), into buf; 0 if it can. */
int eps_vehicle_refusal(const EpsVehicle *c, double t, char *buf, unsigned long n);

/* The initial outputs; 2 if they would be non-finite. */
int eps_vehicle_setup(EpsVehicle *c);

/* Advance by h.  Returns 0, or 1 if a result would be non-finite (then nothing is changed). */
int eps_vehicle_step(EpsVehicle *c, double h);

#endif
