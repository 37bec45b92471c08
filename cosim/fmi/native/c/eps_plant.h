/*
 * The two-mass steering plant with motor lag and Coulomb friction, as plain C.
 *
 * The same floating-point operations, in the same order, with the same libm
 * functions as the Python core cosim/core/plant.py, so that its results are
 * equal bit for bit.  Compile with floating-point contraction off
 * (GCC/Clang: -ffp-contract=off) and without -ffast-math.
 *
 * The field names are the declared variable names: the generated variable
 * table of each FMU refers to them (offsetof), so a renamed declaration that
 * is not renamed here fails to compile.
 */
#ifndef EPS_PLANT_H
#define EPS_PLANT_H

typedef struct EpsPlant {
    /* parameters */
    double J1, C1, J2, C2, K, omega_m, F_c, omega_eps, h_max, theta_1_start, theta_2_start;
    /* inputs */
    double tau_h, tau_a_ref, tau_l;
    /* outputs (the states) */
    double theta_1, omega_1, theta_2, omega_2, tau_s, tau_a;
} EpsPlant;

/* Initial outputs from the parameters. */
void eps_plant_setup(EpsPlant *p);

/* The number of RK4 sub-steps of a communication step h, as the core computes it. */
double eps_plant_substeps(const EpsPlant *p, double h);

/* Advance by h with the inputs held.  Returns 0, or 1 if a state would become
 * non-finite; then nothing is changed. */
int eps_plant_step(EpsPlant *p, double h);

#endif
