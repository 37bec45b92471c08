/* Numbers in messages written as Python's repr writes them, so that the native FMUs'
 * messages are the Python cores' word for word. */
#ifndef EPS_FORMAT_H
#define EPS_FORMAT_H

#include <stddef.h>

#include "eps_prefix.h"

#define eps_repr EPS_NAME(eps_repr)
#define eps_g EPS_NAME(eps_g)
#define eps_read_c_number EPS_NAME(eps_read_c_number)

/* The shortest text of x that reads back as x; ".0" on an integer; inf, -inf, nan. Written
 * with '.' whatever the host's locale (LC_NUMERIC) says. */
void eps_repr(double x, char *buf, size_t n);

/* x as printf's "%.<digits>g" writes it, with '.' whatever the locale says; returns buf. */
const char *eps_g(double x, int digits, char *buf, size_t n);

/* The number that text writes with a '.' decimal point (what strtod reads in the C locale),
 * whatever the host's locale says; 0 when all of text is that number, else 1. */
int eps_read_c_number(const char *text, double *out);

#endif
