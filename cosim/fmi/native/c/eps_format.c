/* See eps_format.h. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "eps_format.h"

void eps_repr(double x, char *buf, size_t n)
{
    int digits, exponent;
    char *e;
    if (x != x) {
        snprintf(buf, n, "nan");
        return;
    }
    if (x - x != 0.0) {
        snprintf(buf, n, x > 0 ? "inf" : "-inf");
        return;
    }
    /* The fewest significant digits that read back as x, and the decimal exponent. */
    for (digits = 1; digits < 17; digits++) {
        snprintf(buf, n, "%.*e", digits - 1, x);
        if (strtod(buf, NULL) == x)
            break;
    }
    snprintf(buf, n, "%.*e", digits - 1, x);
    e = strchr(buf, 'e');
    exponent = e != NULL ? atoi(e + 1) : 0;
    if (exponent < -4 || exponent >= 16)
        return; /* 1e-05, 1.5e+16: as repr writes them */
    snprintf(buf, n, "%.*f", digits - 1 - exponent > 0 ? digits - 1 - exponent : 0, x);
    if (strchr(buf, '.') == NULL && strlen(buf) + 3 < n)
        strcat(buf, ".0");
}
