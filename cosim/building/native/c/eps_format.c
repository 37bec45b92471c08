/* See eps_format.h. */
#include <locale.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "eps_format.h"

/* The host's decimal point (a host may have called setlocale: a German one writes 0,5). */
static const char *decimal_point(void)
{
    const struct lconv *conventions = localeconv();
    const char *point = conventions != NULL ? conventions->decimal_point : NULL;
    return point != NULL && point[0] != '\0' ? point : ".";
}

/* The locale's decimal point in buf, if there, made '.'. */
static void c_point(char *buf)
{
    const char *point = decimal_point();
    size_t m = strlen(point);
    char *at;
    if (strcmp(point, ".") == 0 || (at = strstr(buf, point)) == NULL)
        return;
    *at = '.';
    memmove(at + 1, at + m, strlen(at + m) + 1);
}

const char *eps_g(double x, int digits, char *buf, size_t n)
{
    snprintf(buf, n, "%.*g", digits, x);
    c_point(buf);
    return buf;
}

int eps_read_c_number(const char *text, double *out)
{
    char local[160], *stop;
    const char *point, *p;
    size_t m, used = 0;
    /* The C locale's reading, when the host's takes the whole text (it does unless the text has a
     * '.' that the host's locale does not take for its point); localeconv only otherwise. */
    *out = strtod(text, &stop);
    if (text[0] != '\0' && *stop == '\0')
        return 0;
    point = decimal_point();
    m = strlen(point);
    for (p = text; *p != '\0'; p++) {
        const char *piece = *p == '.' ? point : p;
        size_t k = *p == '.' ? m : 1;
        if (used + k >= sizeof local)
            return 1;
        memcpy(local + used, piece, k);
        used += k;
    }
    local[used] = '\0';
    *out = strtod(local, &stop);
    return used == 0 || *stop != '\0';
}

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
    c_point(buf);
    e = strchr(buf, 'e');
    exponent = e != NULL ? atoi(e + 1) : 0;
    if (exponent < -4 || exponent >= 16)
        return; /* 1e-05, 1.5e+16: as repr writes them */
    snprintf(buf, n, "%.*f", digits - 1 - exponent > 0 ? digits - 1 - exponent : 0, x);
    c_point(buf);
    if (strchr(buf, '.') == NULL && strlen(buf) + 3 < n)
        strcat(buf, ".0");
}
