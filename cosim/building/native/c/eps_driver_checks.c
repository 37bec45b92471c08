/* The driver's C that is no equation (generated: eps_driver.c): the angle table parsed as Python's
 * parse_angle_table parses it, the parameter messages, the table's memory. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "eps_driver.h"
#include "eps_format.h"

#define EPS_PI 3.141592653589793
#define MAX_ANGLE (4.0 * EPS_PI)
#define MAX_RATE 100.0
#define MAX_TABLE_ENTRIES 100000

static int is_space(char ch)
{
    return ch == ' ' || ch == '\t' || ch == '\n' || ch == '\r' || ch == '\v' || ch == '\f';
}

static int is_blank(const char *begin, const char *end)
{
    for (; begin < end; begin++)
        if (!is_space(*begin))
            return 0;
    return 1;
}

static int blank_text(const char *text)
{
    return text == NULL || is_blank(text, text + strlen(text));
}

static int lower(char ch)
{
    return ch >= 'A' && ch <= 'Z' ? ch - 'A' + 'a' : ch;
}

/* Whether [p, p + n) is word, ignoring case. */
static int is_word(const char *p, size_t n, const char *word)
{
    size_t i;
    if (strlen(word) != n)
        return 0;
    for (i = 0; i < n; i++)
        if (lower(p[i]) != word[i])
            return 0;
    return 1;
}

static int is_digit(char ch)
{
    return ch >= '0' && ch <= '9';
}

/* A number in [begin, end), surrounding spaces allowed, as Python's float() reads it:
 * decimal, with '_' between digits, or inf, infinity, nan (any case, signed). */
static int parse_number(const char *begin, const char *end, double *out)
{
    char text[128];
    const char *p, *body;
    size_t n, used = 0;
    while (begin < end && is_space(*begin))
        begin++;
    while (end > begin && is_space(end[-1]))
        end--;
    n = (size_t)(end - begin);
    if (n == 0 || n >= sizeof text)
        return 1;
    body = begin + (*begin == '+' || *begin == '-');
    if (is_word(body, (size_t)(end - body), "inf") || is_word(body, (size_t)(end - body), "infinity")) {
        *out = *begin == '-' ? -HUGE_VAL : HUGE_VAL;
        return 0;
    }
    if (is_word(body, (size_t)(end - body), "nan")) {
        *out = HUGE_VAL - HUGE_VAL;
        return 0;
    }
    for (p = begin; p < end; p++) {
        if (*p == '_') {
            if (p == begin || p + 1 == end || !is_digit(p[-1]) || !is_digit(p[1]))
                return 1;
            continue;
        }
        if (!(is_digit(*p) || *p == '.' || *p == 'e' || *p == 'E' || *p == '+' || *p == '-'))
            return 1;
        text[used++] = *p;
    }
    text[used] = '\0';
    return eps_read_c_number(text, out);
}

/* The next non-blank entry of a table from *cursor: [*begin, *end) trimmed; 0 at the end. */
static int next_entry(const char **cursor, const char **begin, const char **end)
{
    for (;;) {
        const char *entry = *cursor, *stop;
        if (entry == NULL)
            return 0;
        stop = strchr(entry, ';');
        if (stop == NULL)
            stop = entry + strlen(entry);
        *cursor = *stop == '\0' ? NULL : stop + 1;
        if (!is_blank(entry, stop)) {
            while (entry < stop && is_space(*entry))
                entry++;
            while (stop > entry && is_space(stop[-1]))
                stop--;
            *begin = entry;
            *end = stop;
            return 1;
        }
    }
}

/* Parse text into times/angles (NULL: check only), as parse_angle_table: first every entry's
 * form, then the table's rules (table_problem).  0 on success, else a message in buf. */
static int parse_table(const char *text, double *times, double *angles, int *count, char *buf, unsigned long n)
{
    const char *cursor = text, *b, *e, *p, *comma;
    long number = 0, i;
    double t, angle, last_t = 0.0, last_angle = 0.0;
    char x[40], y[40], u[40], v[40];
    int problem;
    while (next_entry(&cursor, &b, &e))
        number++;
    if (number > MAX_TABLE_ENTRIES) {
        snprintf(buf, n, "angle_table has more than %d entries", MAX_TABLE_ENTRIES);
        return 1;
    }
    if (number == 0) {
        snprintf(buf, n, "angle_table has no 'time,angle' entries");
        return 1;
    }
    /* The form of every entry. */
    cursor = text;
    for (i = 1; next_entry(&cursor, &b, &e); i++) {
        int commas = 0;
        comma = NULL;
        for (p = b; p < e; p++)
            if (*p == ',') {
                commas++;
                if (comma == NULL)
                    comma = p;
            }
        if (commas != 1) {
            snprintf(buf, n, "angle_table entry %ld '%.*s' is not 'time,angle'", i, (int)(e - b), b);
            return 1;
        }
        if (parse_number(b, comma, &t) || parse_number(comma + 1, e, &angle)) {
            snprintf(buf, n, "angle_table entry %ld '%.*s' is not numeric", i, (int)(e - b), b);
            return 1;
        }
    }
    /* The rules of the table. */
    cursor = text;
    for (i = 1; next_entry(&cursor, &b, &e); i++) {
        comma = strchr(b, ',');
        parse_number(b, comma, &t);
        parse_number(comma + 1, e, &angle);
        /* Which rule the entry breaks, if any: then its numbers are written, for the message. */
        problem = t - t != 0.0 || angle - angle != 0.0 ? 1
                  : fabs(angle) > MAX_ANGLE ? 2
                  : i > 1 && !(t > last_t) ? 3
                  : i > 1 && fabs(angle - last_angle) > MAX_RATE * (t - last_t) ? 4 : 0;
        if (problem != 0) {
            char bound[40];
            eps_repr(t, x, sizeof x);
            eps_repr(angle, y, sizeof y);
            eps_repr(last_t, u, sizeof u);
            eps_repr(last_angle, v, sizeof v);
            if (problem == 1)
                snprintf(buf, n, "angle_table entry %ld (%s, %s) is not finite", i, x, y);
            else if (problem == 2)
                snprintf(buf, n, "angle_table entry %ld: the angle %s rad is beyond +-%s rad (720 deg)", i, y,
                         eps_g(MAX_ANGLE, 6, bound, sizeof bound));
            else if (problem == 3)
                snprintf(buf, n, "angle_table times must increase: entry %ld has %s after %s", i, x, u);
            else
                snprintf(buf, n, "angle_table entry %ld: the angle changes faster than %s rad/s since the entry "
                         "before (%s rad at %s s, %s rad at %s s)", i, eps_g(MAX_RATE, 6, bound, sizeof bound),
                         v, u, y, x);
            return 1;
        }
        if (times != NULL) {
            times[i - 1] = t;
            angles[i - 1] = angle;
        }
        last_t = t;
        last_angle = angle;
    }
    *count = (int)number;
    return 0;
}

static int chosen(const EpsDriver *c)
{
    if (c->manoeuvre != EPS_DRIVER_AUTO)
        return c->manoeuvre;
    return blank_text(c->angle_table) ? EPS_DRIVER_SINE : EPS_DRIVER_TABLE;
}

int eps_driver_check(const EpsDriver *c, char *buf, unsigned long n)
{
    int kind = chosen(c), count;
    int has_table = !blank_text(c->angle_table);
    if (kind == EPS_DRIVER_TABLE || has_table) {
        if (kind == EPS_DRIVER_TABLE && !has_table) {
            snprintf(buf, n, "manoeuvre 5 (table) needs an angle_table");
            return 1;
        }
        if (kind != EPS_DRIVER_TABLE) {
            snprintf(buf, n, "angle_table is given but manoeuvre %d does not use it; use manoeuvre 5 (or 0) "
                     "for the table, or leave angle_table empty", c->manoeuvre);
            return 1;
        }
        if (parse_table(c->angle_table, NULL, NULL, &count, buf, n))
            return 1;
    }
    if (kind == EPS_DRIVER_STEP && c->rise_time > 0.0 && fabs(c->amplitude) > MAX_RATE * c->rise_time) {
        char amplitude[40], rise[40], rate[40], shortest[40];
        eps_repr(c->amplitude, amplitude, sizeof amplitude);
        eps_repr(c->rise_time, rise, sizeof rise);
        snprintf(buf, n, "step steer: amplitude %s rad over rise_time %s s rises faster than %s rad/s; "
                 "make rise_time >= %s s (or 0 for an ideal step)", amplitude, rise,
                 eps_g(MAX_RATE, 6, rate, sizeof rate),
                 eps_g(fabs(c->amplitude) / MAX_RATE, 3, shortest, sizeof shortest));
        return 1;
    }
    if (kind == EPS_DRIVER_RAMP) {
        if (c->rate == 0.0) {
            snprintf(buf, n, "ramp: rate must not be 0");
            return 1;
        }
        if (c->amplitude != 0.0 && (c->amplitude > 0.0) != (c->rate > 0.0)) {
            char rate[40], amplitude[40];
            eps_repr(c->rate, rate, sizeof rate);
            eps_repr(c->amplitude, amplitude, sizeof amplitude);
            snprintf(buf, n, "ramp: rate %s rad/s moves away from the hold at amplitude %s rad; give them "
                     "the same sign (or amplitude 0 for no hold)", rate, amplitude);
            return 1;
        }
    }
    if (kind == EPS_DRIVER_SINE_DWELL && !(c->frequency > 0.0)) {
        snprintf(buf, n, "sine with dwell: frequency must be > 0 Hz");
        return 1;
    }
    return 0;
}

static int load_table(EpsDriver *c)
{
    char message[256];
    int count = 0;
    c->n_points = 0;
    c->times = c->angles = NULL;
    if (c->kind != EPS_DRIVER_TABLE || parse_table(c->angle_table, NULL, NULL, &count, message, sizeof message))
        return 0;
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

/* DriverCore._load: the manoeuvre that runs and its table parsed from angle_table; 1 if out of memory. */
int eps_driver_load(EpsDriver *c)
{
    c->kind = chosen(c);
    if (load_table(c))
        return 1;
    c->ready = 1;
    return 0;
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
