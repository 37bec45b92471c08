/* The driver: see eps_driver.h.  Required flags: -ffp-contract=off, no -ffast-math. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "eps_driver.h"

#define EPS_PI 3.141592653589793

/* The fields of one "time,angle" entry [begin, end): what float() accepts for
 * decimal numbers (no hexadecimal, no inf/nan). */
static int parse_number(const char *begin, const char *end, double *out)
{
    char text[64], *stop;
    const char *p;
    size_t n;
    while (begin < end && (*begin == ' ' || *begin == '\t' || *begin == '\n' || *begin == '\r'))
        begin++;
    while (end > begin && (end[-1] == ' ' || end[-1] == '\t' || end[-1] == '\n' || end[-1] == '\r'))
        end--;
    n = (size_t)(end - begin);
    if (n == 0 || n >= sizeof text)
        return 1;
    for (p = begin; p < end; p++)
        if (!((*p >= '0' && *p <= '9') || *p == '.' || *p == 'e' || *p == 'E' || *p == '+' || *p == '-'))
            return 1;
    memcpy(text, begin, n);
    text[n] = '\0';
    *out = strtod(text, &stop);
    return *stop != '\0';
}

static int is_blank(const char *begin, const char *end)
{
    for (; begin < end; begin++)
        if (!(*begin == ' ' || *begin == '\t' || *begin == '\n' || *begin == '\r'))
            return 0;
    return 1;
}

/* Parse text into times/angles (may be NULL: count only).  0 on success, else a message in buf. */
static int parse_table(const char *text, double *times, double *angles, int *count, char *buf, unsigned long n)
{
    const char *entry = text, *stop, *comma, *p;
    int number = 0;
    double t, angle, last = 0.0;
    for (;;) {
        stop = strchr(entry, ';');
        if (stop == NULL)
            stop = entry + strlen(entry);
        if (!is_blank(entry, stop)) {
            const char *b = entry, *e = stop;
            int commas = 0;
            while (b < e && (*b == ' ' || *b == '\t' || *b == '\n' || *b == '\r'))
                b++;
            while (e > b && (e[-1] == ' ' || e[-1] == '\t' || e[-1] == '\n' || e[-1] == '\r'))
                e--;
            number++;
            comma = NULL;
            for (p = entry; p < stop; p++)
                if (*p == ',') {
                    commas++;
                    if (comma == NULL)
                        comma = p;
                }
            if (commas != 1) {
                snprintf(buf, n, "angle_table entry %d '%.*s' is not 'time,angle'", number, (int)(e - b), b);
                return 1;
            }
            if (parse_number(entry, comma, &t) || parse_number(comma + 1, stop, &angle)) {
                snprintf(buf, n, "angle_table entry %d '%.*s' is not numeric", number, (int)(e - b), b);
                return 1;
            }
            if (t - t != 0.0 || angle - angle != 0.0) {
                snprintf(buf, n, "angle_table entry %d '%.*s' is not finite", number, (int)(e - b), b);
                return 1;
            }
            if (number > 1 && !(t > last)) {
                snprintf(buf, n, "angle_table times must increase: entry %d has %.17g after %.17g", number, t, last);
                return 1;
            }
            if (times != NULL) {
                times[number - 1] = t;
                angles[number - 1] = angle;
            }
            last = t;
        }
        if (*stop == '\0')
            break;
        entry = stop + 1;
    }
    if (number == 0) {
        snprintf(buf, n, "angle_table has no 'time,angle' entries");
        return 1;
    }
    *count = number;
    return 0;
}

int eps_driver_check(const EpsDriver *c, char *buf, unsigned long n)
{
    int count;
    if (c->angle_table == NULL || is_blank(c->angle_table, c->angle_table + strlen(c->angle_table)))
        return 0;
    return parse_table(c->angle_table, NULL, NULL, &count, buf, n);
}

/* The command and its derivative at t. */
static void command(const EpsDriver *c, double t, double *ref, double *rate)
{
    const double *times = c->times, *angles = c->angles;
    int last, i;
    double slope;
    if (c->n_points == 0) {
        double phase = c->omega * t;
        *ref = c->offset + c->amplitude * sin(phase);
        *rate = c->amplitude * c->omega * cos(phase);
        return;
    }
    if (t <= times[0]) {
        *ref = angles[0];
        *rate = 0.0;
        return;
    }
    last = c->n_points - 1;
    if (t >= times[last]) {
        *ref = angles[last];
        *rate = 0.0;
        return;
    }
    i = 1;
    while (times[i] < t)
        i++;
    slope = (angles[i] - angles[i - 1]) / (times[i] - times[i - 1]);
    *ref = angles[i - 1] + slope * (t - times[i - 1]);
    *rate = slope;
}

int eps_driver_step(EpsDriver *c, double t)
{
    double ref, rate, tau_h;
    command(c, t, &ref, &rate);
    tau_h = c->Kp * (ref - c->theta_1) + c->Kd * (rate - c->omega_1);
    if ((ref - ref) + (tau_h - tau_h) != 0.0)
        return 1;
    c->theta_ref = ref;
    c->tau_h = tau_h;
    return 0;
}

static int load_table(EpsDriver *c)
{
    char message[256];
    int count = 0;
    c->n_points = 0;
    c->times = c->angles = NULL;
    if (eps_driver_check(c, message, sizeof message) != 0 || c->angle_table == NULL ||
        is_blank(c->angle_table, c->angle_table + strlen(c->angle_table)))
        return 0;
    parse_table(c->angle_table, NULL, NULL, &count, message, sizeof message);
    c->times = (double *)malloc(sizeof(double) * (size_t)count);
    c->angles = (double *)malloc(sizeof(double) * (size_t)count);
    if (c->times == NULL || c->angles == NULL) {
        free(c->times);
        free(c->angles);
        c->times = c->angles = NULL;
        return 1;
    }
    parse_table(c->angle_table, c->times, c->angles, &count, message, sizeof message);
    c->n_points = count;
    return 0;
}

int eps_driver_setup(EpsDriver *c, double start_time)
{
    c->start_time = start_time;
    if (load_table(c))
        return 1;
    c->omega = 2.0 * EPS_PI * c->frequency;
    c->ready = 1;
    return eps_driver_step(c, start_time) ? 2 : 0;
}

void eps_driver_release(EpsDriver *c)
{
    free(c->times);
    free(c->angles);
    c->times = c->angles = NULL;
    c->n_points = 0;
    c->ready = 0;
}

int eps_driver_rederive(EpsDriver *c)
{
    c->times = c->angles = NULL;
    c->n_points = 0;
    return c->ready ? load_table(c) : 0;
}
