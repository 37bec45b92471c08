/*
 * The co-simulation master's step loop in C, for runs in which every
 * component is an FMU whose calls need no Python (the native FMUs).
 *
 * It does what the master's Python loop (cosim/master/fixed_step.py, python_loop) does, in
 * the same order with the same arguments: per step i, t = start + i*step,
 * h = step (the last: stop - t); per component, in Gauss-Seidel order
 * fmi2SetReal of its inputs from the signal array, fmi2DoStep(t, h),
 * fmi2GetReal of its outputs into the array (Jacobi: all sets, all steps,
 * all gets, the inputs the Python loop takes from its copy of the signals
 * at t); the traced signals appended; a plain sum of the signals tested
 * for NaN/inf and the watched ones against their limits; the recorded row
 * appended.  So its results are those of the Python loop bit for bit.
 *
 * It is called through ctypes once per block of steps, and uses only
 * standard C and the FMI 2.0 function types (fmi2FunctionTypes.h).
 */
#include <stddef.h>
#include <string.h>

#include "fmi2FunctionTypes.h"

#if defined(_WIN32)
#define EPS_LOOP_EXPORT __declspec(dllexport)
#else
#define EPS_LOOP_EXPORT __attribute__((visibility("default")))
#endif

typedef struct EpsLoopComponent {
    fmi2SetRealTYPE *set_real;
    fmi2DoStepTYPE *do_step;
    fmi2GetRealTYPE *get_real;
    fmi2Component component;
    size_t n_inputs, n_outputs;
    const fmi2ValueReference *input_refs;
    const long *input_slots;
    const fmi2ValueReference *output_refs;
    long output_offset;
    double *inputs, *outputs; /* scratch, n_inputs and n_outputs each */
} EpsLoopComponent;

typedef struct EpsLoop {
    size_t n_components;
    EpsLoopComponent *components;
    int jacobi;
    double *values;
    size_t n_values;
    double start_time, stop_time, step;
    long n_steps, every;
    size_t n_record; /* recorded slots; whole = 1: the whole array instead */
    const long *record_slots;
    int whole;
    size_t n_watched;
    const long *watched_slots;
    const double *limits;
    size_t n_traced; /* signals appended to traced after every step */
    const long *traced_slots;
} EpsLoop;

/* What stopped the block (the return value of eps_loop_advance). */
enum { EVENT_NONE = 0, EVENT_NONFINITE = 1, EVENT_LIMIT = 2, EVENT_FAILED = 3 };
enum { CALL_SET_REAL = 1, CALL_DO_STEP = 2, CALL_GET_REAL = 3 };

typedef struct EpsLoopResult {
    long step;      /* the step index of the event */
    long watch;     /* EVENT_LIMIT: which watched signal */
    long component; /* EVENT_FAILED: which component, */
    int call;       /* which call, */
    int status;     /* and its status */
    size_t n_rows;  /* rows written */
    size_t n_traced;
} EpsLoopResult;

static int set_inputs(const EpsLoop *loop, EpsLoopComponent *c)
{
    size_t j;
    if (c->n_inputs == 0)
        return fmi2OK;
    for (j = 0; j < c->n_inputs; j++)
        c->inputs[j] = loop->values[c->input_slots[j]];
    return c->set_real(c->component, c->input_refs, c->n_inputs, c->inputs);
}

static int get_outputs(const EpsLoop *loop, EpsLoopComponent *c)
{
    int status;
    if (c->n_outputs == 0)
        return fmi2OK;
    status = c->get_real(c->component, c->output_refs, c->n_outputs, c->outputs);
    if (status <= fmi2Warning)
        memcpy(loop->values + c->output_offset, c->outputs, c->n_outputs * sizeof(double));
    return status;
}

#define FAIL(k, which, s)                      \
    do {                                       \
        result->component = (long)(k);         \
        result->call = (which);                \
        result->status = (s);                  \
        result->step = i;                      \
        return EVENT_FAILED;                   \
    } while (0)

/* Steps first..last-1; rows and traced get the recorded rows and watched values. */
EPS_LOOP_EXPORT int eps_loop_advance(const EpsLoop *loop, long first, long last, double *rows, double *traced,
                     EpsLoopResult *result)
{
    long i, final = loop->n_steps - 1;
    size_t k, j, width = loop->whole ? 1 + loop->n_values : 1 + loop->n_record;
    double *values = loop->values;
    int status;
    result->n_rows = 0;
    result->n_traced = 0;
    for (i = first; i < last; i++) {
        double t = loop->start_time + (double)i * loop->step;
        double h = i < final ? loop->step : loop->stop_time - t;
        double total;
        if (!loop->jacobi) {
            for (k = 0; k < loop->n_components; k++) {
                EpsLoopComponent *c = &loop->components[k];
                if ((status = set_inputs(loop, c)) > fmi2Warning)
                    FAIL(k, CALL_SET_REAL, status);
                if ((status = c->do_step(c->component, t, h, fmi2True)) > fmi2Warning)
                    FAIL(k, CALL_DO_STEP, status);
                if ((status = get_outputs(loop, c)) > fmi2Warning)
                    FAIL(k, CALL_GET_REAL, status);
            }
        } else {
            for (k = 0; k < loop->n_components; k++)
                if ((status = set_inputs(loop, &loop->components[k])) > fmi2Warning)
                    FAIL(k, CALL_SET_REAL, status);
            for (k = 0; k < loop->n_components; k++) {
                EpsLoopComponent *c = &loop->components[k];
                if ((status = c->do_step(c->component, t, h, fmi2True)) > fmi2Warning)
                    FAIL(k, CALL_DO_STEP, status);
            }
            for (k = 0; k < loop->n_components; k++)
                if ((status = get_outputs(loop, &loop->components[k])) > fmi2Warning)
                    FAIL(k, CALL_GET_REAL, status);
        }
        for (j = 0; j < loop->n_traced; j++)
            traced[result->n_traced++] = values[loop->traced_slots[j]];
        total = 0.0;
        for (j = 0; j < loop->n_values; j++)
            total += values[j];
        if (total - total != 0.0) {
            result->step = i;
            return EVENT_NONFINITE;
        }
        for (j = 0; j < loop->n_watched; j++) {
            double x = values[loop->watched_slots[j]];
            if ((x < 0.0 ? -x : x) > loop->limits[j]) {
                result->step = i;
                result->watch = (long)j;
                return EVENT_LIMIT;
            }
        }
        if (loop->every == 1 || (i + 1) % loop->every == 0 || i == final) {
            double *row = rows + result->n_rows * width;
            row[0] = t + h;
            if (loop->whole)
                memcpy(row + 1, values, loop->n_values * sizeof(double));
            else
                for (j = 0; j < loop->n_record; j++)
                    row[1 + j] = values[loop->record_slots[j]];
            result->n_rows++;
        }
    }
    return EVENT_NONE;
}
