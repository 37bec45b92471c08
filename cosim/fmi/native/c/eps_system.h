/*
 * EpsSystem as plain C: the controller and the plant in one component, their
 * torque loop closed inside at the controller's sample time, with the
 * vibration measure tau_s_vib.  The controller and plant are the C cores of
 * eps_controller.c and eps_plant.c; the event walk, the band-pass design and
 * the filter make the same operations in the same order as the Python core
 * cosim/core/system.py.  Compile with -ffp-contract=off, without -ffast-math.
 */
#ifndef EPS_SYSTEM_H
#define EPS_SYSTEM_H

#include "eps_controller.h"
#include "eps_plant.h"

#define EPS_SYSTEM_VIB_SECTIONS 8

typedef struct EpsSystem {
    /* parameters: the plant's, the controller's, vib_start */
    double J1, C1, J2, C2, K, omega_m, F_c, omega_eps, h_max, theta_1_start, theta_2_start;
    double tau_s0;
    int n_sections;
    double p_1, z_1, p_2, z_2, p_3, z_3, p_4, z_4;
    int kv_points;
    double kv_speed_1, kv_gain_1, kv_speed_2, kv_gain_2, kv_speed_3, kv_gain_3;
    double kv_speed_4, kv_gain_4, kv_speed_5, kv_gain_5, kv_speed_6, kv_gain_6;
    double Ts, tau_a_max, vib_start;
    /* inputs */
    double tau_h, tau_l, v_car;
    /* outputs */
    double theta_1, omega_1, theta_2, omega_2, tau_s, tau_a, tau_a_ref, tau_s_vib;
    /* internal state */
    EpsPlant plant;
    EpsController controller;
    double tolerance;
    double vib_coefficients[3 * EPS_SYSTEM_VIB_SECTIONS];
    double vib_memory[2 * EPS_SYSTEM_VIB_SECTIONS];
    double vib_sum, vib_count;
} EpsSystem;

/* The first problem spanning several parameters, into buf; 0 if none. */
int eps_system_check(const EpsSystem *c, char *buf, unsigned long n);

/* Set up the inner cores and the filter; 2 if the filter has no pole pairs (never, once checked). */
int eps_system_setup(EpsSystem *c, double start_time);

/* Whether a restored state is one this EpsSystem can have reached (into buf; 0 if it is): the inner
 * cores' parameters and what setup derives as setup gives them, the controller's state as
 * eps_controller_state_check wants it, the filter's memory finite and its sums sane. */
int eps_system_state_check(const EpsSystem *c, char *buf, unsigned long n);

/* Advance by h from t.  Returns 0, or 1 if a result would be non-finite (then nothing is changed). */
int eps_system_step(EpsSystem *c, double t, double h);

#endif
