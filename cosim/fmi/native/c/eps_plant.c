/* The steering plant: see eps_plant.h.  Required flags: -ffp-contract=off, no -ffast-math. */
#include <math.h>

#include "eps_plant.h"

void eps_plant_setup(EpsPlant *p)
{
    p->theta_1 = p->theta_1_start;
    p->theta_2 = p->theta_2_start;
    p->omega_1 = 0.0;
    p->omega_2 = 0.0;
    p->tau_a = 0.0;
    p->tau_s = p->K * (p->theta_1 - p->theta_2);
}

double eps_plant_substeps(const EpsPlant *p, double h)
{
    double n = ceil(h / p->h_max - 1e-9);
    return n < 1.0 ? 1.0 : n;
}

int eps_plant_step(EpsPlant *p, double h)
{
    double nd = eps_plant_substeps(p, h);
    long long n = (long long)nd, i;
    double dt = h / nd;
    double half = 0.5 * dt;
    double sixth = dt / 6.0;

    double inv_j1 = 1.0 / p->J1;
    double inv_j2 = 1.0 / p->J2;
    double c1 = p->C1;
    double c2 = p->C2;
    double k = p->K;
    double wm = p->omega_m;
    double fc = p->F_c;
    double inv_eps = 1.0 / p->omega_eps;
    double tau_h = p->tau_h;
    double ext2 = -p->tau_l;
    double ref = p->tau_a_ref;

    double x1 = p->theta_1;
    double w1 = p->omega_1;
    double x2 = p->theta_2;
    double w2 = p->omega_2;
    double ta = p->tau_a;
    double spring, tau_s;

    for (i = 0; i < n; i++) {
        double a1, a2, d1, y1, v1, y2, v2, tb, b1, b2, e1, z1, u1, z2, u2, tc, c1a, c2a, f1;
        double q1, r1, q2, r2, td, g1, g2, h1;
        spring = k * (x1 - x2);
        a1 = (tau_h - c1 * w1 - spring) * inv_j1;
        a2 = (ta + ext2 - c2 * w2 + spring - fc * tanh(w2 * inv_eps)) * inv_j2;
        d1 = wm * (ref - ta);

        y1 = x1 + half * w1;
        v1 = w1 + half * a1;
        y2 = x2 + half * w2;
        v2 = w2 + half * a2;
        tb = ta + half * d1;
        spring = k * (y1 - y2);
        b1 = (tau_h - c1 * v1 - spring) * inv_j1;
        b2 = (tb + ext2 - c2 * v2 + spring - fc * tanh(v2 * inv_eps)) * inv_j2;
        e1 = wm * (ref - tb);

        z1 = x1 + half * v1;
        u1 = w1 + half * b1;
        z2 = x2 + half * v2;
        u2 = w2 + half * b2;
        tc = ta + half * e1;
        spring = k * (z1 - z2);
        c1a = (tau_h - c1 * u1 - spring) * inv_j1;
        c2a = (tc + ext2 - c2 * u2 + spring - fc * tanh(u2 * inv_eps)) * inv_j2;
        f1 = wm * (ref - tc);

        q1 = x1 + dt * u1;
        r1 = w1 + dt * c1a;
        q2 = x2 + dt * u2;
        r2 = w2 + dt * c2a;
        td = ta + dt * f1;
        spring = k * (q1 - q2);
        g1 = (tau_h - c1 * r1 - spring) * inv_j1;
        g2 = (td + ext2 - c2 * r2 + spring - fc * tanh(r2 * inv_eps)) * inv_j2;
        h1 = wm * (ref - td);

        x1 += sixth * (w1 + 2.0 * (v1 + u1) + r1);
        x2 += sixth * (w2 + 2.0 * (v2 + u2) + r2);
        w1 += sixth * (a1 + 2.0 * (b1 + c1a) + g1);
        w2 += sixth * (a2 + 2.0 * (b2 + c2a) + g2);
        ta += sixth * (d1 + 2.0 * (e1 + f1) + h1);
    }
    tau_s = k * (x1 - x2);
    /* x - x is 0 for a finite x and NaN otherwise: one test for all six. */
    if ((x1 - x1) + (w1 - w1) + (x2 - x2) + (w2 - w2) + (ta - ta) + (tau_s - tau_s) != 0.0)
        return 1;
    p->theta_1 = x1;
    p->omega_1 = w1;
    p->theta_2 = x2;
    p->omega_2 = w2;
    p->tau_a = ta;
    p->tau_s = tau_s;
    return 0;
}
