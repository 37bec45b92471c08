/* cosim.hosting.fmu._fmi_stage: one FMU's part of a communication step in one call, the CSV text of rows, and
 * the vibration index's band-pass recursion (sosfilt).
 *
 * The master's loop (cosim/master/fixed_step.py) makes, per FMU and step, fmi2SetReal, fmi2DoStep and
 * fmi2GetReal.  Through ctypes each call costs its argument conversion (docs/performance.md);
 * a Stage holds the function pointers, value references and slots and makes the three calls
 * from C: the inputs read from the master's array of signals (or, for a Jacobi step, from its
 * copy of them at t), the outputs copied into it when fmi2GetReal succeeded.  The same calls with
 * the same arguments in the same order: the results are bit for bit those of the ctypes way.
 * Compiled and loaded by cosim/hosting/fmi_stage.py with fmpy's FMI 2.0 headers.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <locale.h>
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* The FMI 2.0 standard's types and function types, from the headers fmpy ships (fmpy/c-code, on -I). */
#include "fmi2FunctionTypes.h"

/* Which call a failure came from (Stage.failed_call). */
enum { CALL_NONE, CALL_SET_REAL, CALL_DO_STEP, CALL_GET_REAL };
static const char *const CALL_NAMES[] = {"", "fmi2SetReal", "fmi2DoStep", "fmi2GetReal"};

typedef struct {
    PyObject_HEAD
    fmi2SetRealTYPE *set_real;
    fmi2DoStepTYPE *do_step;
    fmi2GetRealTYPE *get_real;
    fmi2Component component;
    int release_gil; /* for FMUs that may call back from threads of their own */
    Py_buffer values; /* the master's array of doubles, held for the Stage's life */
    Py_buffer source; /* where the inputs are read: values, or another array of as many doubles */
    size_t n_inputs, n_outputs;
    fmi2ValueReference *input_refs, *output_refs;
    Py_ssize_t *input_slots;
    double *inputs, *outputs;
    Py_ssize_t output_offset;
    int failed_call;
    int closed; /* the instance was freed: no more calls */
    PyObject *weak_references; /* the FMU component keeps a weak set of its Stages */
} Stage;

static int unsigned_array(PyObject *sequence, const char *what, size_t *n, unsigned long long limit,
                          unsigned long long **out)
{
    PyObject *fast = PySequence_Fast(sequence, what);
    if (fast == NULL)
        return -1;
    Py_ssize_t size = PySequence_Fast_GET_SIZE(fast);
    unsigned long long *items = PyMem_Calloc(size > 0 ? (size_t)size : 1, sizeof *items);
    if (items == NULL) {
        Py_DECREF(fast);
        PyErr_NoMemory();
        return -1;
    }
    for (Py_ssize_t i = 0; i < size; ++i) {
        unsigned long long value = PyLong_AsUnsignedLongLong(PySequence_Fast_GET_ITEM(fast, i));
        if (PyErr_Occurred() || value > limit) {
            PyErr_Clear();
            PyErr_Format(PyExc_ValueError, "%s[%zd] must be an integer from 0 to %llu", what, i, limit);
            PyMem_Free(items);
            Py_DECREF(fast);
            return -1;
        }
        items[i] = value;
    }
    Py_DECREF(fast);
    *n = (size_t)size;
    *out = items;
    return 0;
}

static void Stage_dealloc(Stage *self)
{
    if (self->weak_references != NULL)
        PyObject_ClearWeakRefs((PyObject *)self);
    if (self->values.obj != NULL)
        PyBuffer_Release(&self->values);
    if (self->source.obj != NULL)
        PyBuffer_Release(&self->source);
    PyMem_Free(self->input_refs);
    PyMem_Free(self->output_refs);
    PyMem_Free(self->input_slots);
    PyMem_Free(self->inputs);
    PyMem_Free(self->outputs);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int Stage_init(Stage *self, PyObject *args, PyObject *kwargs)
{
    static char *keywords[] = {"set_real", "do_step", "get_real", "component", "values", "input_refs",
                               "input_slots", "output_refs", "output_offset", "release_gil", "inputs", NULL};
    unsigned long long set_real, do_step, get_real, component;
    PyObject *values, *input_refs, *input_slots, *output_refs, *inputs = Py_None;
    Py_ssize_t output_offset;
    int release_gil;
    if (self->values.obj != NULL) {
        PyErr_SetString(PyExc_TypeError, "a Stage is initialised once");
        return -1;
    }
    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "KKKKOOOOnp|O", keywords, &set_real, &do_step, &get_real,
                                     &component, &values, &input_refs, &input_slots, &output_refs,
                                     &output_offset, &release_gil, &inputs))
        return -1;
    if (do_step == 0 || component == 0 || set_real == 0 || get_real == 0) {
        PyErr_SetString(PyExc_ValueError, "the FMI functions and the component must not be NULL");
        return -1;
    }
    if (PyObject_GetBuffer(values, &self->values, PyBUF_WRITABLE | PyBUF_FORMAT | PyBUF_C_CONTIGUOUS) < 0)
        return -1;
    Py_ssize_t n_values = self->values.len / (Py_ssize_t)sizeof(double);
    if (self->values.itemsize != sizeof(double) || self->values.format == NULL
        || strcmp(self->values.format, "d") != 0) {
        PyErr_SetString(PyExc_TypeError, "values must be a writable buffer of doubles (array('d'))");
        PyBuffer_Release(&self->values);
        self->values.obj = NULL;
        return -1;
    }
    unsigned long long *refs = NULL, *slots = NULL, *out_refs = NULL;
    if (PyObject_GetBuffer(inputs == Py_None ? values : inputs, &self->source, PyBUF_FORMAT | PyBUF_C_CONTIGUOUS) < 0)
        goto fail;
    if (self->source.len != self->values.len || self->source.format == NULL || strcmp(self->source.format, "d") != 0) {
        PyErr_SetString(PyExc_TypeError, "inputs must be a buffer of doubles as long as values");
        goto fail;
    }
    size_t n_slots = 0;
    if (unsigned_array(input_refs, "input_refs", &self->n_inputs, 0xFFFFFFFFull, &refs) < 0
        || unsigned_array(input_slots, "input_slots", &n_slots, n_values > 0 ? (unsigned long long)n_values - 1 : 0,
                          &slots) < 0
        || unsigned_array(output_refs, "output_refs", &self->n_outputs, 0xFFFFFFFFull, &out_refs) < 0)
        goto fail;
    if (n_slots != self->n_inputs) {
        PyErr_Format(PyExc_ValueError, "%zu input_refs but %zu input_slots", self->n_inputs, n_slots);
        goto fail;
    }
    if ((self->n_inputs > 0 && n_values == 0) || output_offset < 0
        || (size_t)output_offset + self->n_outputs > (size_t)n_values) {
        PyErr_Format(PyExc_ValueError, "%zu outputs at offset %zd do not fit in %zd values", self->n_outputs,
                     output_offset, n_values);
        goto fail;
    }
    size_t n_in = self->n_inputs ? self->n_inputs : 1, n_out = self->n_outputs ? self->n_outputs : 1;
    self->input_refs = PyMem_Calloc(n_in, sizeof *self->input_refs);
    self->input_slots = PyMem_Calloc(n_in, sizeof *self->input_slots);
    self->inputs = PyMem_Calloc(n_in, sizeof *self->inputs);
    self->output_refs = PyMem_Calloc(n_out, sizeof *self->output_refs);
    self->outputs = PyMem_Calloc(n_out, sizeof *self->outputs);
    if (self->input_refs == NULL || self->input_slots == NULL || self->inputs == NULL || self->output_refs == NULL
        || self->outputs == NULL) {
        PyErr_NoMemory();
        goto fail;
    }
    for (size_t i = 0; i < self->n_inputs; ++i) {
        self->input_refs[i] = (fmi2ValueReference)refs[i];
        self->input_slots[i] = (Py_ssize_t)slots[i];
    }
    for (size_t i = 0; i < self->n_outputs; ++i)
        self->output_refs[i] = (fmi2ValueReference)out_refs[i];
    PyMem_Free(refs);
    PyMem_Free(slots);
    PyMem_Free(out_refs);
    self->set_real = (fmi2SetRealTYPE *)(uintptr_t)set_real;
    self->do_step = (fmi2DoStepTYPE *)(uintptr_t)do_step;
    self->get_real = (fmi2GetRealTYPE *)(uintptr_t)get_real;
    self->component = (fmi2Component)(uintptr_t)component;
    self->output_offset = output_offset;
    self->release_gil = release_gil;
    return 0;
fail:
    PyMem_Free(refs);
    PyMem_Free(slots);
    PyMem_Free(out_refs);
    PyBuffer_Release(&self->values);
    self->values.obj = NULL;
    if (self->source.obj != NULL)
        PyBuffer_Release(&self->source);
    self->source.obj = NULL;
    return -1;
}

static int usable(Stage *self)
{
    if (self->values.obj == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "the Stage was not initialised");
        return 0;
    }
    if (self->closed) {
        PyErr_SetString(PyExc_RuntimeError, "the Stage is closed: its FMU instance was freed (fmi2FreeInstance)");
        return 0;
    }
    return 1;
}

static int two_times(Stage *self, PyObject *const *args, Py_ssize_t nargs, double *t, double *h)
{
    if (!usable(self))
        return -1;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "expected (t, h)");
        return -1;
    }
    *t = PyFloat_AsDouble(args[0]);
    if (*t == -1.0 && PyErr_Occurred())
        return -1;
    *h = PyFloat_AsDouble(args[1]);
    return *h == -1.0 && PyErr_Occurred() ? -1 : 0;
}

/* The three calls; 0 or the status of the one that failed (the calls after it are not made). */
static fmi2Status run(Stage *self, double t, double h)
{
    const double *values = self->source.buf;
    fmi2Status status = fmi2OK;
    self->failed_call = CALL_NONE;
    for (size_t i = 0; i < self->n_inputs; ++i)
        self->inputs[i] = values[self->input_slots[i]];
    PyThreadState *saved = self->release_gil ? PyEval_SaveThread() : NULL;
    if (self->n_inputs > 0) {
        status = self->set_real(self->component, self->input_refs, self->n_inputs, self->inputs);
        if (status > 1)
            self->failed_call = CALL_SET_REAL;
    }
    if (self->failed_call == CALL_NONE) {
        status = self->do_step(self->component, t, h, fmi2True);
        if (status > 1)
            self->failed_call = CALL_DO_STEP;
    }
    if (self->failed_call == CALL_NONE && self->n_outputs > 0) {
        status = self->get_real(self->component, self->output_refs, self->n_outputs, self->outputs);
        if (status > 1)
            self->failed_call = CALL_GET_REAL;
    }
    if (saved != NULL)
        PyEval_RestoreThread(saved);
    if (self->failed_call == CALL_NONE && self->n_outputs > 0)
        memcpy((double *)self->values.buf + self->output_offset, self->outputs,
               self->n_outputs * sizeof *self->outputs);
    return self->failed_call == CALL_NONE ? fmi2OK : status;
}

static PyObject *Stage_advance(Stage *self, PyObject *const *args, Py_ssize_t nargs)
{
    double t, h;
    if (two_times(self, args, nargs, &t, &h) < 0)
        return NULL;
    return PyLong_FromLong(run(self, t, h));
}

static PyObject *Stage_close(Stage *self, PyObject *unused)
{
    self->closed = 1;
    Py_RETURN_NONE;
}

static PyObject *Stage_failed_call(Stage *self, void *unused)
{
    return PyUnicode_FromString(CALL_NAMES[self->failed_call]);
}

static PyMethodDef Stage_methods[] = {
    {"advance", (PyCFunction)(void (*)(void))Stage_advance, METH_FASTCALL,
     "advance(t, h): fmi2SetReal of the inputs, fmi2DoStep(t, h, fmi2True), fmi2GetReal of the outputs; "
     "0, or the status of the call that returned more than fmi2Warning (then failed_call names it and "
     "the calls after it are not made)."},
    {"close", (PyCFunction)Stage_close, METH_NOARGS,
     "close(): make no more calls (the instance is about to be freed); later calls raise RuntimeError."},
    {NULL, NULL, 0, NULL},
};

static PyGetSetDef Stage_getset[] = {
    {"failed_call", (getter)Stage_failed_call, NULL, "The FMI function that failed last ('' when none).", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyTypeObject StageType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "cosim.hosting.fmu._fmi_stage.Stage",
    .tp_doc = "Stage(set_real, do_step, get_real, component, values, input_refs, input_slots, output_refs, "
              "output_offset, release_gil, inputs=None): one FMU's FMI calls of a communication step. The "
              "first four are addresses; values is the master's array('d'); input_slots index inputs "
              "(default: values), the outputs go to values[output_offset:output_offset + len(output_refs)].",
    .tp_basicsize = sizeof(Stage),
    .tp_weaklistoffset = offsetof(Stage, weak_references),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Stage_init,
    .tp_dealloc = (destructor)Stage_dealloc,
    .tp_methods = Stage_methods,
    .tp_getset = Stage_getset,
};

/* format_rows(block, width): the text of recorded rows, as the Python way (master._CsvWriter) makes it.
 *
 * Each double is printed by the C library's "%.17g" (17 significant digits, correctly rounded: the
 * digits of Python's "%.17g" % x), a NaN of either sign as "nan" as Python prints it, the
 * decimal point '.' whatever the locale says.  cosim/hosting/fmi_stage.py checks on load that this
 * gives Python's text, and keeps to Python's way where it does not.  The GIL is released while
 * the text is made, so a writer thread formats a block while the master's loop goes on. */
static PyObject *format_rows(PyObject *unused, PyObject *args)
{
    Py_buffer block;
    Py_ssize_t width;
    if (!PyArg_ParseTuple(args, "y*n:format_rows", &block, &width))
        return NULL;
    PyObject *result = NULL;
    size_t n = (size_t)block.len / sizeof(double);
    if (width < 1 || block.len % (Py_ssize_t)sizeof(double) != 0 || n % (size_t)width != 0) {
        PyErr_SetString(PyExc_ValueError, "format_rows: the block is not whole rows of doubles");
        PyBuffer_Release(&block);
        return NULL;
    }
    /* At most 24 characters a value ("-2.2250738585072014e-308") and its separator. */
    size_t room = n * 26 + 1;
    char *text = PyMem_RawMalloc(room), *end = text;
    if (text == NULL) {
        PyBuffer_Release(&block);
        return PyErr_NoMemory();
    }
    const char *bytes = block.buf;
    /* The C library writes the locale's decimal point (a host may have set LC_NUMERIC, as
     * locale.setlocale does): a one-character point is put back to '.', a longer one takes
     * Python's own formatting, with the GIL. */
    const char *point = localeconv()->decimal_point;
    char mark = point != NULL && point[0] != '\0' && point[1] == '\0' ? point[0] : '\0';
    if (mark == '\0') {
        for (size_t i = 0; i < n; ++i) {
            double x;
            memcpy(&x, bytes + i * sizeof x, sizeof x);
            char *digits = PyOS_double_to_string(x, 'g', 17, 0, NULL);
            if (digits == NULL) {
                PyMem_RawFree(text);
                PyBuffer_Release(&block);
                return NULL;
            }
            size_t length = strlen(digits);
            memcpy(end, digits, length);
            PyMem_Free(digits);
            end += length;
            *end++ = (i + 1) % (size_t)width == 0 ? '\n' : ',';
        }
    } else {
        Py_BEGIN_ALLOW_THREADS
        for (size_t i = 0; i < n; ++i) {
            double x;
            memcpy(&x, bytes + i * sizeof x, sizeof x);
            if (x != x) {
                memcpy(end, "nan", 3);
                end += 3;
            } else {
                int length = snprintf(end, (size_t)(text + room - end), "%.17g", x);
                if (mark != '.') {
                    char *at = memchr(end, mark, (size_t)length);
                    if (at != NULL)
                        *at = '.';
                }
                end += length;
            }
            *end++ = (i + 1) % (size_t)width == 0 ? '\n' : ',';
        }
        Py_END_ALLOW_THREADS
    }
    result = PyBytes_FromStringAndSize(text, end - text);
    PyMem_RawFree(text);
    PyBuffer_Release(&block);
    return result;
}

/* sosfilt(sos, x, zi, y): the cascade of second-order sections sos (n rows b0 b1 b2 a0 a1 a2, a0 = 1)
 * run over the doubles x into y (as many), from the state zi (n rows of 2), which it leaves at the end:
 * scipy.signal.sosfilt's transposed direct form II, sample by sample, for the vibration index
 * (cosim/scenarios/metrics.py).  The GIL is released while it runs. */
static PyObject *sosfilt(PyObject *unused, PyObject *args)
{
    Py_buffer sos, x, zi, y;
    if (!PyArg_ParseTuple(args, "y*y*w*w*:sosfilt", &sos, &x, &zi, &y))
        return NULL;
    size_t n = (size_t)sos.len / (6 * sizeof(double)), m = (size_t)x.len / sizeof(double);
    PyObject *result = NULL;
    if (n == 0 || (size_t)sos.len != n * 6 * sizeof(double) || (size_t)zi.len != n * 2 * sizeof(double)
        || (size_t)x.len != m * sizeof(double) || y.len != x.len) {
        PyErr_SetString(PyExc_ValueError, "sosfilt: sos must be n x 6 doubles, zi n x 2, x and y as many doubles");
        goto done;
    }
    const double *c = sos.buf, *in = x.buf;
    double *z = zi.buf, *out = y.buf;
    Py_BEGIN_ALLOW_THREADS
    for (size_t i = 0; i < m; ++i) {
        double value = in[i];
        for (size_t s = 0; s < n; ++s) {
            const double *k = c + 6 * s;
            double next = k[0] * value + z[2 * s];
            z[2 * s] = k[1] * value - k[4] * next + z[2 * s + 1];
            z[2 * s + 1] = k[2] * value - k[5] * next;
            value = next;
        }
        out[i] = value;
    }
    Py_END_ALLOW_THREADS
    result = Py_None;
    Py_INCREF(result);
done:
    PyBuffer_Release(&sos);
    PyBuffer_Release(&x);
    PyBuffer_Release(&zi);
    PyBuffer_Release(&y);
    return result;
}

static PyMethodDef module_functions[] = {
    {"sosfilt", sosfilt, METH_VARARGS,
     "sosfilt(sos, x, zi, y): scipy.signal.sosfilt(sos, x, zi=zi) into y, zi left at the final state."},
    {"format_rows", format_rows, METH_VARARGS,
     "format_rows(block, width): the rows of the doubles in block (width a row) as CSV text: "
     "'%.17g' of each, ',' between, a newline after each row."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_fmi_stage",
    "The master's C helper: one FMU's FMI calls of a communication step, the text of recorded rows, "
    "and the band-pass recursion of the vibration index.", -1,
    module_functions,
};

PyMODINIT_FUNC PyInit__fmi_stage(void)
{
    if (PyType_Ready(&StageType) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL)
        return NULL;
    Py_INCREF(&StageType);
    if (PyModule_AddObject(m, "Stage", (PyObject *)&StageType) < 0) {
        Py_DECREF(&StageType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
