/* Numbers in messages written as Python's repr writes them, so that the native FMUs'
 * messages are the Python cores' word for word. */
#ifndef EPS_FORMAT_H
#define EPS_FORMAT_H

#include <stddef.h>

/* The shortest text of x that reads back as x; ".0" on an integer; inf, -inf, nan. */
void eps_repr(double x, char *buf, size_t n);

#endif
