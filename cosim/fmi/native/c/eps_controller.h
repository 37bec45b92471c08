/*
 * The EPS controller as plain C: deadband torque map with a speed-dependent
 * gain, Tustin-discretised lead-lag cascade, sampled at Ts, output limit.
 *
 * The same floating-point operations, in the same order, as the Python core
 * cosim/core/controller.py, so that its results are equal bit for bit.
 * Compile with -ffp-contract=off and without -ffast-math.
 */
#ifndef EPS_CONTROLLER_H
#define EPS_CONTROLLER_H

#define EPS_CONTROLLER_MAX_SECTIONS 4
#define EPS_CONTROLLER_KV_TABLE_SIZE 6

typedef struct EpsController {
    /* parameters */
    double tau_s0;
    int n_sections;
    double p_1, z_1, p_2, z_2, p_3, z_3, p_4, z_4;
    int kv_points;
    double kv_speed_1, kv_gain_1, kv_speed_2, kv_gain_2, kv_speed_3, kv_gain_3;
    double kv_speed_4, kv_gain_4, kv_speed_5, kv_gain_5, kv_speed_6, kv_gain_6;
    double Ts, tau_a_max;
    /* inputs */
    double tau_s, v_car;
    /* outputs */
    double tau_a_ref, tau_a_map, K_v;
    /* internal state */
    double start_time;
    double coefficients[3 * EPS_CONTROLLER_MAX_SECTIONS];
    double memory[EPS_CONTROLLER_MAX_SECTIONS];
    double speeds[EPS_CONTROLLER_KV_TABLE_SIZE];
    double gains[EPS_CONTROLLER_KV_TABLE_SIZE];
    double sample_count; /* an integer; a double counts exactly to 2^53 */
    double next_sample;
    double tolerance;
} EpsController;

/* The first speed-table problem as a message into buf (size n); 0 if none. */
int eps_controller_check(const EpsController *c, char *buf, unsigned long n);

/* Whether a restored state is one this controller can have reached (into buf; 0 if it is): what
 * setup derives from the parameters, as setup derives it; the memories finite; the sample count a
 * whole number from 0 and the next sample where it puts it. */
int eps_controller_state_check(const EpsController *c, char *buf, unsigned long n);

void eps_controller_setup(EpsController *c, double start_time);

/* Take every sample in [t, t + h).  Returns 0, or 1 if a result would be
 * non-finite; then nothing is changed. */
int eps_controller_step(EpsController *c, double t, double h);

#endif
