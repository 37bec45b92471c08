/* EpsSystem's C that is no step (generated: eps_system.c): the parameter messages, the inner cores
 * set up from the parameters by name, the band-pass design (butterworth_band_pass of
 * cosim/core/system.py, by hand: it is written with Python lists), the check of a restored state.
 * Required flags: -ffp-contract=off, no -ffast-math. */
#include <math.h>
#include <stddef.h>
#include <stdio.h>
#include <string.h>

#include "eps_format.h"
#include "eps_system.h"

#define EPS_PI 3.141592653589793
#define BAND_LOW 15.0
#define BAND_HIGH 100.0
#define BAND_ORDER 4

static void inner_cores(const EpsSystem *c, EpsPlant *plant, EpsController *controller)
{
    memset(plant, 0, sizeof *plant);
    memset(controller, 0, sizeof *controller);
    plant->J1 = c->J1, plant->C1 = c->C1, plant->J2 = c->J2, plant->C2 = c->C2, plant->K = c->K;
    plant->omega_m = c->omega_m, plant->F_c = c->F_c, plant->omega_eps = c->omega_eps, plant->h_max = c->h_max;
    plant->theta_1_start = c->theta_1_start, plant->theta_2_start = c->theta_2_start;
    controller->tau_s0 = c->tau_s0, controller->n_sections = c->n_sections;
    controller->p_1 = c->p_1, controller->z_1 = c->z_1, controller->p_2 = c->p_2, controller->z_2 = c->z_2;
    controller->p_3 = c->p_3, controller->z_3 = c->z_3, controller->p_4 = c->p_4, controller->z_4 = c->z_4;
    controller->kv_points = c->kv_points;
    controller->kv_speed_1 = c->kv_speed_1, controller->kv_gain_1 = c->kv_gain_1;
    controller->kv_speed_2 = c->kv_speed_2, controller->kv_gain_2 = c->kv_gain_2;
    controller->kv_speed_3 = c->kv_speed_3, controller->kv_gain_3 = c->kv_gain_3;
    controller->kv_speed_4 = c->kv_speed_4, controller->kv_gain_4 = c->kv_gain_4;
    controller->kv_speed_5 = c->kv_speed_5, controller->kv_gain_5 = c->kv_gain_5;
    controller->kv_speed_6 = c->kv_speed_6, controller->kv_gain_6 = c->kv_gain_6;
    controller->Ts = c->Ts, controller->tau_a_max = c->tau_a_max;
    plant->tau_h = c->tau_h;
    plant->tau_l = c->tau_l;
    controller->v_car = c->v_car;
}

int eps_system_check(const EpsSystem *c, char *buf, unsigned long n)
{
    EpsPlant plant;
    EpsController controller;
    char ts[40];
    size_t used = 0;
    inner_cores(c, &plant, &controller);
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

/* butterworth_band_pass(4, (15, 100), Ts) of cosim/core/system.py, (b0, a1, a2) per section; 0 if it has
 * the 4 pole pairs. */
static int band_pass(double sample_time, double *b0, double *a1, double *a2)
{
    double fs2 = 2.0 / sample_time;
    double low = fs2 * tan(EPS_PI * BAND_LOW * sample_time);
    double high = fs2 * tan(EPS_PI * BAND_HIGH * sample_time);
    double width = high - low;
    double centre2 = low * high;
    double den_re = 1.0, den_im = 0.0, gain, scale;
    int m, found = 0, i, k;
    for (m = -BAND_ORDER + 1; m < BAND_ORDER; m += 2) {
        double angle = EPS_PI * (double)m / (double)(2 * BAND_ORDER);
        double half_re = -cos(angle) * width / 2.0;
        double half_im = -sin(angle) * width / 2.0;
        double arg_re = half_re * half_re - half_im * half_im - centre2;
        double arg_im = 2.0 * half_re * half_im;
        double modulus = sqrt(arg_re * arg_re + arg_im * arg_im);
        double root_re = sqrt((modulus + arg_re) / 2.0);
        double root_im = sqrt((modulus - arg_re) / 2.0);
        double xs[2], ys[2];
        if (arg_im < 0.0)
            root_im = -root_im;
        xs[0] = half_re + root_re, ys[0] = half_im + root_im;
        xs[1] = half_re - root_re, ys[1] = half_im - root_im;
        for (k = 0; k < 2; k++) {
            double x = xs[k], y = ys[k];
            double d_re = fs2 - x;
            double product_re = den_re * d_re + den_im * y;
            den_im = den_im * d_re - den_re * y;
            den_re = product_re;
            if (y > 0.0) {
                double q = d_re * d_re + y * y;
                double z_re = ((fs2 + x) * d_re - y * y) / q;
                double z_abs2 = ((fs2 + x) * (fs2 + x) + y * y) / q;
                if (found == BAND_ORDER)
                    return 1;
                a1[found] = -2.0 * z_re;
                a2[found] = z_abs2;
                found++;
            }
        }
    }
    if (found != BAND_ORDER)
        return 1;
    gain = pow(width * fs2, (double)BAND_ORDER) / den_re;
    scale = pow(fabs(gain), 1.0 / (double)BAND_ORDER);
    for (i = 0; i < BAND_ORDER; i++)
        b0[i] = (i || gain > 0.0) ? scale : -scale;
    return 0;
}

/* SystemCore._inner_setup: the inner cores from the parameters, set up, and the band-pass twice
 * (eight sections); 1 if the band-pass has no pole pairs (never, once checked). */
int eps_system_inner_setup(EpsSystem *c)
{
    double b0[BAND_ORDER], a1[BAND_ORDER], a2[BAND_ORDER];
    int i, j;
    inner_cores(c, &c->plant, &c->controller);
    if (eps_plant_setup(&c->plant, c->start_time) || eps_controller_setup(&c->controller, c->start_time)
        || band_pass(c->Ts, b0, a1, a2))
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
