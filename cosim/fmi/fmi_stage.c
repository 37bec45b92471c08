/* cosim.fmi._fmi_stage: one FMU's part of a communication step in one call
 * (and, at the end of this file, the CSV text of recorded rows).
 *
 * The master's compiled loop (cosim/master.py) calls, per FMU and step,
 * fmi2SetReal, fmi2DoStep and fmi2GetReal.  Through ctypes each call costs
 * about 0.6 us (arguments converted, a libffi call interface prepared);
 * here a Stage holds the function pointers, value references and slots, and
 * makes the three calls from C: the inputs are read from the master's array
 * of signal values, the outputs copied into it when fmi2GetReal succeeded
 * (after a failure FMI leaves them undefined).  Nothing is allocated per
 * call.  The FMI calls are the same, with the same arguments, in the same
 * order: the results are bit for bit those of the ctypes way.
 *
 * Compiled and loaded by cosim/fmi/fmi_stage.py, with fmpy's FMI 2.0 headers; without
 * a C compiler the master keeps to ctypes.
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
                               "input_slots", "output_refs", "output_offset", "release_gil", NULL};
    unsigned long long set_real, do_step, get_real, component;
    PyObject *values, *input_refs, *input_slots, *output_refs;
    Py_ssize_t output_offset;
    int release_gil;
    if (self->values.obj != NULL) {
        PyErr_SetString(PyExc_TypeError, "a Stage is initialised once");
        return -1;
    }
    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "KKKKOOOOnp", keywords, &set_real, &do_step, &get_real,
                                     &component, &values, &input_refs, &input_slots, &output_refs,
                                     &output_offset, &release_gil))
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

/* The calls themselves; `part` selects them: 1 set, 2 step, 4 get. Returns 0 or the failing status. */
static fmi2Status run(Stage *self, int part, double t, double h)
{
    const double *values = self->values.buf;
    fmi2Status status = fmi2OK;
    self->failed_call = CALL_NONE;
    if ((part & 1) && self->n_inputs > 0)
        for (size_t i = 0; i < self->n_inputs; ++i)
            self->inputs[i] = values[self->input_slots[i]];
    PyThreadState *saved = self->release_gil ? PyEval_SaveThread() : NULL;
    if ((part & 1) && self->n_inputs > 0) {
        status = self->set_real(self->component, self->input_refs, self->n_inputs, self->inputs);
        if (status > 1)
            self->failed_call = CALL_SET_REAL;
    }
    if ((part & 2) && self->failed_call == CALL_NONE) {
        status = self->do_step(self->component, t, h, fmi2True);
        if (status > 1)
            self->failed_call = CALL_DO_STEP;
    }
    if ((part & 4) && self->failed_call == CALL_NONE && self->n_outputs > 0) {
        status = self->get_real(self->component, self->output_refs, self->n_outputs, self->outputs);
        if (status > 1)
            self->failed_call = CALL_GET_REAL;
    }
    if (saved != NULL)
        PyEval_RestoreThread(saved);
    if ((part & 4) && self->failed_call == CALL_NONE && self->n_outputs > 0)
        memcpy((double *)self->values.buf + self->output_offset, self->outputs,
               self->n_outputs * sizeof *self->outputs);
    return self->failed_call == CALL_NONE ? fmi2OK : status;
}

static PyObject *Stage_advance(Stage *self, PyObject *const *args, Py_ssize_t nargs)
{
    double t, h;
    if (two_times(self, args, nargs, &t, &h) < 0)
        return NULL;
    return PyLong_FromLong(run(self, 7, t, h));
}

static PyObject *Stage_do_step(Stage *self, PyObject *const *args, Py_ssize_t nargs)
{
    double t, h;
    if (two_times(self, args, nargs, &t, &h) < 0)
        return NULL;
    return PyLong_FromLong(run(self, 2, t, h));
}

static PyObject *Stage_set_inputs(Stage *self, PyObject *unused)
{
    return usable(self) ? PyLong_FromLong(run(self, 1, 0.0, 0.0)) : NULL;
}

static PyObject *Stage_get_outputs(Stage *self, PyObject *unused)
{
    return usable(self) ? PyLong_FromLong(run(self, 4, 0.0, 0.0)) : NULL;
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
    {"do_step", (PyCFunction)(void (*)(void))Stage_do_step, METH_FASTCALL, "do_step(t, h): fmi2DoStep only."},
    {"set_inputs", (PyCFunction)Stage_set_inputs, METH_NOARGS, "set_inputs(): fmi2SetReal of the inputs only."},
    {"get_outputs", (PyCFunction)Stage_get_outputs, METH_NOARGS, "get_outputs(): fmi2GetReal of the outputs only."},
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
    .tp_name = "cosim.fmi._fmi_stage.Stage",
    .tp_doc = "Stage(set_real, do_step, get_real, component, values, input_refs, input_slots, output_refs, "
              "output_offset, release_gil): one FMU's FMI calls of a communication step. The first four "
              "are addresses; values is the master's array('d'), input_slots index it, and the outputs "
              "go to values[output_offset:output_offset + len(output_refs)].",
    .tp_basicsize = sizeof(Stage),
    .tp_weaklistoffset = offsetof(Stage, weak_references),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Stage_init,
    .tp_dealloc = (destructor)Stage_dealloc,
    .tp_methods = Stage_methods,
    .tp_getset = Stage_getset,
};

/* ------------------------------------------------------------------------------------------------
 * Loop: the master's compiled loop (cosim/master.py, Master._compile_loop) in C, for a
 * Gauss-Seidel run whose components are plain-Python cores and FMUs with a Stage.
 *
 * Step for step it does what the Python loop's source says, in the same order and with the same
 * arithmetic: t = start_time + i step, h = step (the last step: stop_time - t); for each
 * component in order, a core gets its inputs (float attributes set from values[slot]), its
 * step(t, h) is called and its outputs read back (as float(), into values[offset + j]); a Stage
 * makes its FMU's three calls (a failure calls failed(status, t, h), which raises); then the
 * traced values are kept, the step is refused when the sum of values is not finite (return
 * (i, None)) or a watched value exceeds its limit (return (i, k)), and the row is recorded. The
 * rows and the traced values go to the master's arrays in one frombytes each per call. When a
 * step raises, failed_at[0] is its index and the exception goes on. What the cores compute is
 * the cores' business: they run as Python, as before; the loop saves the interpreter's work
 * between them.
 */
enum { OP_CORE, OP_STAGE };

typedef struct {
    int kind;
    PyObject *target;     /* the core, or the Stage */
    PyObject *step;       /* the core's bound step, or failed(status, t, h) */
    PyObject *function;   /* a bound method's function (borrowed from step), called with its self */
    Py_ssize_t n_inputs, n_outputs, output_offset;
    PyObject **input_names, **output_names;
    Py_ssize_t *input_slots;
} Op;

typedef struct {
    PyObject_HEAD
    Py_buffer values;
    Py_ssize_t n_ops;
    Op *ops;
    double start_time, stop_time, step;
    long long n_steps, every;
    int whole; /* a row is the time and every value; else the time and record_slots */
    Py_ssize_t n_record, n_watched, n_traced;
    Py_ssize_t *record_slots, *watched_slots, *traced_slots;
    double *limits;
    PyObject *rows_frombytes, *traced_frombytes, *failed_at;
    PyObject *step_object; /* step as a float, passed as h to every step but the last */
    double *row_buffer, *trace_buffer;
    size_t row_capacity, trace_capacity;
} Loop;

static void Loop_clear_ops(Loop *self)
{
    for (Py_ssize_t k = 0; k < self->n_ops; ++k) {
        Op *op = &self->ops[k];
        Py_XDECREF(op->target);
        Py_XDECREF(op->step);
        for (Py_ssize_t j = 0; j < op->n_inputs && op->input_names != NULL; ++j)
            Py_XDECREF(op->input_names[j]);
        for (Py_ssize_t j = 0; j < op->n_outputs && op->output_names != NULL; ++j)
            Py_XDECREF(op->output_names[j]);
        PyMem_Free(op->input_names);
        PyMem_Free(op->output_names);
        PyMem_Free(op->input_slots);
    }
    PyMem_Free(self->ops);
    self->ops = NULL;
    self->n_ops = 0;
}

static void Loop_dealloc(Loop *self)
{
    Loop_clear_ops(self);
    if (self->values.obj != NULL)
        PyBuffer_Release(&self->values);
    Py_XDECREF(self->rows_frombytes);
    Py_XDECREF(self->traced_frombytes);
    Py_XDECREF(self->failed_at);
    Py_XDECREF(self->step_object);
    PyMem_Free(self->record_slots);
    PyMem_Free(self->watched_slots);
    PyMem_Free(self->traced_slots);
    PyMem_Free(self->limits);
    PyMem_Free(self->row_buffer);
    PyMem_Free(self->trace_buffer);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* A list of slots (non-negative, below n_values) as a C array; *n its length. */
static int slot_array(PyObject *sequence, const char *what, Py_ssize_t n_values, Py_ssize_t *n, Py_ssize_t **out)
{
    size_t count;
    unsigned long long *items;
    if (unsigned_array(sequence, what, &count, (unsigned long long)(n_values > 0 ? n_values - 1 : 0), &items) < 0)
        return -1;
    *out = PyMem_Calloc(count > 0 ? count : 1, sizeof **out);
    if (*out == NULL) {
        PyMem_Free(items);
        PyErr_NoMemory();
        return -1;
    }
    for (size_t i = 0; i < count; ++i)
        (*out)[i] = (Py_ssize_t)items[i];
    PyMem_Free(items);
    *n = (Py_ssize_t)count;
    return 0;
}

static int name_array(PyObject *sequence, Py_ssize_t n, PyObject ***out)
{
    PyObject *fast = PySequence_Fast(sequence, "names must be a sequence of str");
    if (fast == NULL)
        return -1;
    if (PySequence_Fast_GET_SIZE(fast) != n) {
        Py_DECREF(fast);
        PyErr_SetString(PyExc_ValueError, "as many names as slots are needed");
        return -1;
    }
    *out = PyMem_Calloc(n > 0 ? (size_t)n : 1, sizeof **out);
    if (*out == NULL) {
        Py_DECREF(fast);
        PyErr_NoMemory();
        return -1;
    }
    for (Py_ssize_t j = 0; j < n; ++j) {
        PyObject *name = PySequence_Fast_GET_ITEM(fast, j);
        if (!PyUnicode_Check(name)) {
            Py_DECREF(fast);
            PyErr_SetString(PyExc_TypeError, "names must be str");
            return -1;
        }
        Py_INCREF(name);
        PyUnicode_InternInPlace(&name);
        (*out)[j] = name;
    }
    Py_DECREF(fast);
    return 0;
}

static int Loop_init(Loop *self, PyObject *args, PyObject *kwargs)
{
    static char *keywords[] = {"values", "ops", "start_time", "stop_time", "step", "n_steps", "every",
                               "record_slots", "watched_slots", "limits", "traced_slots", "rows", "traced",
                               "failed_at", NULL};
    PyObject *values, *ops, *record_slots, *watched_slots, *limits, *traced_slots, *rows, *traced, *failed_at;
    double start_time, stop_time, step;
    long long n_steps, every;
    if (self->values.obj != NULL) {
        PyErr_SetString(PyExc_TypeError, "a Loop is initialised once");
        return -1;
    }
    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "OOdddLLOOOOOOO", keywords, &values, &ops, &start_time,
                                     &stop_time, &step, &n_steps, &every, &record_slots, &watched_slots, &limits,
                                     &traced_slots, &rows, &traced, &failed_at))
        return -1;
    if (n_steps < 1 || every < 1) {
        PyErr_SetString(PyExc_ValueError, "n_steps and every must be >= 1");
        return -1;
    }
    if (PyObject_GetBuffer(values, &self->values, PyBUF_WRITABLE | PyBUF_FORMAT | PyBUF_C_CONTIGUOUS) < 0)
        return -1;
    Py_ssize_t n_values = self->values.len / (Py_ssize_t)sizeof(double);
    if (self->values.format == NULL || strcmp(self->values.format, "d") != 0) {
        PyErr_SetString(PyExc_TypeError, "values must be an array of doubles");
        return -1;
    }
    self->start_time = start_time;
    self->stop_time = stop_time;
    self->step = step;
    Py_XSETREF(self->step_object, PyFloat_FromDouble(step));
    if (self->step_object == NULL)
        return -1;
    self->n_steps = n_steps;
    self->every = every;
    self->whole = record_slots == Py_None;
    if (!self->whole && slot_array(record_slots, "record_slots", n_values, &self->n_record, &self->record_slots) < 0)
        return -1;
    if (slot_array(watched_slots, "watched_slots", n_values, &self->n_watched, &self->watched_slots) < 0
        || slot_array(traced_slots, "traced_slots", n_values, &self->n_traced, &self->traced_slots) < 0)
        return -1;
    PyObject *fast = PySequence_Fast(limits, "limits must be a sequence");
    if (fast == NULL)
        return -1;
    if (PySequence_Fast_GET_SIZE(fast) != self->n_watched) {
        Py_DECREF(fast);
        PyErr_SetString(PyExc_ValueError, "a limit per watched slot is needed");
        return -1;
    }
    self->limits = PyMem_Calloc(self->n_watched > 0 ? (size_t)self->n_watched : 1, sizeof(double));
    for (Py_ssize_t k = 0; self->limits != NULL && k < self->n_watched; ++k)
        self->limits[k] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(fast, k));
    Py_DECREF(fast);
    if (self->limits == NULL)
        return PyErr_NoMemory(), -1;
    if (PyErr_Occurred())
        return -1;
    self->rows_frombytes = PyObject_GetAttrString(rows, "frombytes");
    self->traced_frombytes = PyObject_GetAttrString(traced, "frombytes");
    if (self->rows_frombytes == NULL || self->traced_frombytes == NULL)
        return -1;
    if (!PyList_Check(failed_at) || PyList_GET_SIZE(failed_at) < 1) {
        PyErr_SetString(PyExc_TypeError, "failed_at must be a list of one item");
        return -1;
    }
    Py_INCREF(failed_at);
    self->failed_at = failed_at;
    PyObject *ops_fast = PySequence_Fast(ops, "ops must be a sequence");
    if (ops_fast == NULL)
        return -1;
    Py_ssize_t n_ops = PySequence_Fast_GET_SIZE(ops_fast);
    self->ops = PyMem_Calloc(n_ops > 0 ? (size_t)n_ops : 1, sizeof *self->ops);
    if (self->ops == NULL) {
        Py_DECREF(ops_fast);
        return PyErr_NoMemory(), -1;
    }
    for (Py_ssize_t k = 0; k < n_ops; ++k) {
        PyObject *item = PySequence_Fast_GET_ITEM(ops_fast, k);
        Op *op = &self->ops[k];
        self->n_ops = k + 1;
        const char *kind;
        PyObject *target, *step_function, *input_names = NULL, *input_slots = NULL, *output_names = NULL;
        Py_ssize_t output_offset = 0;
        if (!PyTuple_Check(item) || PyTuple_GET_SIZE(item) < 1 || !PyUnicode_Check(PyTuple_GET_ITEM(item, 0))) {
            PyErr_SetString(PyExc_TypeError, "an op is a tuple ('core', ...) or ('stage', ...)");
            goto fail;
        }
        kind = PyUnicode_AsUTF8(PyTuple_GET_ITEM(item, 0));
        if (kind != NULL && strcmp(kind, "stage") == 0) {
            if (!PyArg_ParseTuple(item, "sO!O:stage op", &kind, &StageType, &target, &step_function))
                goto fail;
            op->kind = OP_STAGE;
        } else if (kind != NULL && strcmp(kind, "core") == 0) {
            if (!PyArg_ParseTuple(item, "sOOOOOn:core op", &kind, &target, &step_function, &input_names,
                                  &input_slots, &output_names, &output_offset))
                goto fail;
            op->kind = OP_CORE;
        } else {
            PyErr_SetString(PyExc_ValueError, "an op is ('core', ...) or ('stage', ...)");
            goto fail;
        }
        Py_INCREF(target);
        Py_INCREF(step_function);
        op->target = target;
        op->step = step_function;
        if (op->kind == OP_CORE && PyMethod_Check(step_function))
            op->function = PyMethod_GET_FUNCTION(step_function);
        if (op->kind == OP_STAGE) {
            if (((Stage *)target)->values.buf != self->values.buf) {
                PyErr_SetString(PyExc_ValueError, "a Stage of another values array");
                goto fail;
            }
            continue;
        }
        PyObject *names_fast = PySequence_Fast(output_names, "output names must be a sequence");
        if (names_fast == NULL)
            goto fail;
        op->n_outputs = PySequence_Fast_GET_SIZE(names_fast);
        Py_DECREF(names_fast);
        if (output_offset < 0 || output_offset + op->n_outputs > n_values) {
            PyErr_SetString(PyExc_ValueError, "the outputs go beyond values");
            goto fail;
        }
        op->output_offset = output_offset;
        if (slot_array(input_slots, "input slots", n_values, &op->n_inputs, &op->input_slots) < 0
            || name_array(input_names, op->n_inputs, &op->input_names) < 0
            || name_array(output_names, op->n_outputs, &op->output_names) < 0)
            goto fail;
    }
    Py_DECREF(ops_fast);
    return 0;
fail:
    Py_DECREF(ops_fast);
    return -1;
}

/* Room for n rows and n traced steps. */
static int Loop_room(Loop *self, size_t n)
{
    size_t width = 1 + (self->whole ? (size_t)(self->values.len / (Py_ssize_t)sizeof(double)) : (size_t)self->n_record);
    if (n * width > self->row_capacity) {
        double *grown = PyMem_Realloc(self->row_buffer, n * width * sizeof(double));
        if (grown == NULL)
            return PyErr_NoMemory(), -1;
        self->row_buffer = grown;
        self->row_capacity = n * width;
    }
    size_t traced = n * (size_t)self->n_traced;
    if (traced > self->trace_capacity) {
        double *grown = PyMem_Realloc(self->trace_buffer, (traced > 0 ? traced : 1) * sizeof(double));
        if (grown == NULL)
            return PyErr_NoMemory(), -1;
        self->trace_buffer = grown;
        self->trace_capacity = traced;
    }
    return 0;
}

/* Hand the rows and traced values kept so far to the master's arrays; -1 with an exception set. */
static int Loop_hand_over(Loop *self, double *row_end, double *trace_end)
{
    PyObject *targets[2] = {self->rows_frombytes, self->traced_frombytes};
    double *starts[2] = {self->row_buffer, self->trace_buffer}, *ends[2] = {row_end, trace_end};
    for (int k = 0; k < 2; ++k) {
        if (ends[k] == starts[k])
            continue;
        PyObject *view = PyMemoryView_FromMemory((char *)starts[k], (char *)ends[k] - (char *)starts[k], PyBUF_READ);
        PyObject *done = view != NULL ? PyObject_CallOneArg(targets[k], view) : NULL;
        Py_XDECREF(view);
        if (done == NULL)
            return -1;
        Py_DECREF(done);
    }
    return 0;
}

static int Loop_core(Op *op, double *values, PyObject *const *times)
{
    /* The names are interned str: a core without a __setattr__ of its own takes the generic store
     * at once (PyObject_SetAttr would only check the name and intern it again). */
    int generic = Py_TYPE(op->target)->tp_setattro == PyObject_GenericSetAttr;
    for (Py_ssize_t j = 0; j < op->n_inputs; ++j) {
        PyObject *value = PyFloat_FromDouble(values[op->input_slots[j]]);
        int failed = value == NULL
                     || (generic ? PyObject_GenericSetAttr(op->target, op->input_names[j], value)
                                 : PyObject_SetAttr(op->target, op->input_names[j], value)) < 0;
        Py_XDECREF(value);
        if (failed)
            return -1;
    }
    /* A bound method is called as its function with its self: the same call, without the method's
     * own vectorcall putting self in front of t and h. */
    PyObject *arguments[3] = {op->function != NULL ? PyMethod_GET_SELF(op->step) : NULL, times[0], times[1]};
    PyObject *result = op->function != NULL ? PyObject_Vectorcall(op->function, arguments, 3, NULL)
                                            : PyObject_Vectorcall(op->step, times, 2, NULL);
    if (result == NULL)
        return -1;
    Py_DECREF(result);
    for (Py_ssize_t j = 0; j < op->n_outputs; ++j) {
        PyObject *value = PyObject_GetAttr(op->target, op->output_names[j]);
        if (value == NULL)
            return -1;
        double x = PyFloat_AsDouble(value);
        Py_DECREF(value);
        if (x == -1.0 && PyErr_Occurred())
            return -1;
        values[op->output_offset + j] = x;
    }
    return 0;
}

static PyObject *Loop_advance(Loop *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "advance(first, last)");
        return NULL;
    }
    long long first = PyLong_AsLongLong(args[0]);
    if (first == -1 && PyErr_Occurred())
        return NULL;
    long long last = PyLong_AsLongLong(args[1]);
    if (last == -1 && PyErr_Occurred())
        return NULL;
    if (first < 0 || last > self->n_steps || last < first) {
        PyErr_SetString(PyExc_ValueError, "advance(first, last): steps out of the run");
        return NULL;
    }
    for (Py_ssize_t k = 0; k < self->n_ops; ++k)
        if (self->ops[k].kind == OP_STAGE && !usable((Stage *)self->ops[k].target))
            return NULL;
    if (Loop_room(self, (size_t)(last - first)) < 0)
        return NULL;
    double *values = self->values.buf;
    Py_ssize_t n_values = self->values.len / (Py_ssize_t)sizeof(double);
    double *row = self->row_buffer, *trace = self->trace_buffer;
    long long final = self->n_steps - 1, i = first;
    PyObject *event = Py_None;
    for (; i < last; ++i) {
        double t = self->start_time + (double)i * self->step;
        double h = i < final ? self->step : self->stop_time - t;
        PyObject *size = self->step_object;
        if (h == self->step) /* every step but the last: one float for them all (floats are immutable) */
            Py_INCREF(size);
        else
            size = PyFloat_FromDouble(h);
        PyObject *times[2] = {PyFloat_FromDouble(t), size};
        int failed = times[0] == NULL || times[1] == NULL || PyErr_CheckSignals() < 0;
        for (Py_ssize_t k = 0; !failed && k < self->n_ops; ++k) {
            Op *op = &self->ops[k];
            if (op->kind == OP_CORE) {
                failed = Loop_core(op, values, times) < 0;
                continue;
            }
            fmi2Status status = run((Stage *)op->target, 7, t, h);
            if (status) {
                PyObject *result = PyObject_CallFunction(op->step, "idd", (int)status, t, h);
                failed = result == NULL;
                Py_XDECREF(result);
            }
        }
        Py_XDECREF(times[0]);
        Py_XDECREF(times[1]);
        if (failed)
            goto raised;
        for (Py_ssize_t k = 0; k < self->n_traced; ++k)
            *trace++ = values[self->traced_slots[k]];
        double total = 0.0;
        for (Py_ssize_t k = 0; k < n_values; ++k)
            total += values[k];
        if (total - total != 0.0) { /* NaN or inf somewhere */
            event = Py_BuildValue("(LO)", i, Py_None);
            break;
        }
        Py_ssize_t watch = -1;
        for (Py_ssize_t k = 0; k < self->n_watched && watch < 0; ++k)
            if (fabs(values[self->watched_slots[k]]) > self->limits[k])
                watch = k;
        if (watch >= 0) {
            event = Py_BuildValue("(Ln)", i, watch);
            break;
        }
        if (self->every == 1 || (i + 1) % self->every == 0 || i == final) {
            *row++ = t + h;
            if (self->whole) {
                memcpy(row, values, (size_t)n_values * sizeof(double));
                row += n_values;
            } else {
                for (Py_ssize_t k = 0; k < self->n_record; ++k)
                    *row++ = values[self->record_slots[k]];
            }
        }
    }
    if (event == NULL || Loop_hand_over(self, row, trace) < 0) {
        Py_XDECREF(event == Py_None ? NULL : event);
        goto failed_here;
    }
    if (event == Py_None)
        Py_INCREF(Py_None);
    return event;
raised:
    {
        /* Keep the rows of the steps before, then let the exception go on. */
        PyObject *type, *value, *traceback;
        PyErr_Fetch(&type, &value, &traceback);
        int handed = Loop_hand_over(self, row, trace);
        if (handed < 0)
            PyErr_Clear();
        PyErr_Restore(type, value, traceback);
    }
failed_here:
    {
        PyObject *index = PyLong_FromLongLong(i);
        if (index != NULL) {
            PyObject *type, *value, *traceback;
            PyErr_Fetch(&type, &value, &traceback);
            PyList_SetItem(self->failed_at, 0, index);
            PyErr_Restore(type, value, traceback);
        }
    }
    return NULL;
}

static PyMethodDef Loop_methods[] = {
    {"advance", (PyCFunction)(void (*)(void))Loop_advance, METH_FASTCALL,
     "advance(first, last): take steps first to last - 1; None, (i, None) when step i left a value "
     "non-finite, or (i, k) when it took watched value k over its limit."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject LoopType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "cosim.fmi._fmi_stage.Loop",
    .tp_doc = "Loop(values, ops, start_time, stop_time, step, n_steps, every, record_slots, watched_slots, "
              "limits, traced_slots, rows, traced, failed_at): the master's loop of a Gauss-Seidel run of "
              "cores and Stages, in C (see fmi_stage.c).",
    .tp_basicsize = sizeof(Loop),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Loop_init,
    .tp_dealloc = (destructor)Loop_dealloc,
    .tp_methods = Loop_methods,
};

#if defined(__SIZEOF_INT128__)
/* eps_pow10[q - EPS_POW10_FIRST] = {hi, lo, e2} for EPS_POW10_FIRST <= q <= EPS_POW10_LAST: 10^q is
 * (hi * 2^64 + lo + d) * 2^e2 with 2^127 <= hi * 2^64 + lo < 2^128 and 0 <= d < 1 (d = 0 where
 * 10^q fits).  Generated with Python's exact integers by cosim/fmi/fmi_stage.py as it compiles this. */
#include "eps_pow10.h"

/* The "%.17g" text of a finite non-zero x, written at out: its length, or 0 where this cannot
 * tell the 17th digit's rounding for certain (the C library then prints it).
 *
 * %.17g rounds |x| = f * 2^e (f an integer of 53 bits) to 17 significant digits, D * 10^(X - 16)
 * with 10^16 <= D < 10^17, the exact value's nearest, ties to even.  Here D is the integer part of
 * f * 10^(16 - X) * 2^e, computed with the 128 leading bits of the power of ten: the product is
 * low by less than f * 2^(e + e2) = 2^-66 (in units of D), and its fraction is known to 2^-63, so
 * the rounding is certain unless the fraction is within 2^-63 of one half, an exact tie included;
 * those few are the C library's.  X is floor(log10 |x|), first taken as floor((e + 52) log10 2),
 * which is X or X - 1 (then D comes out >= 10^17 and is made again with X + 1).  The text is then
 * C99's %g with precision 17: fixed notation when -4 <= X < 17, else d.ddd e+XX, trailing zeros
 * of the fraction and a bare point dropped. */
static int format_17g(double x, char *out)
{
    static const char pairs[] = "00010203040506070809101112131415161718192021222324252627282930313233343536373839"
                                "40414243444546474849505152535455565758596061626364656667686970717273747576777879"
                                "8081828384858687888990919293949596979899";
    uint64_t bits;
    memcpy(&bits, &x, sizeof bits);
    int biased = (int)((bits >> 52) & 0x7ff);
    uint64_t f = bits & ((UINT64_C(1) << 52) - 1);
    int e;
    if (biased == 0) { /* subnormal: made a 53-bit f with a lower e */
        int shift = __builtin_clzll(f) - 11;
        f <<= shift;
        e = -1074 - shift;
    } else {
        f |= UINT64_C(1) << 52;
        e = biased - 1075;
    }
    int X = (int)(((int64_t)(e + 52) * 78913) >> 18); /* floor((e + 52) log10 2), exact for |e + 52| < 1650 */
    uint64_t D = 0;
    for (int attempt = 0;; ++attempt) {
        int q = 16 - X;
        if (q < EPS_POW10_FIRST || q > EPS_POW10_LAST || attempt > 1)
            return 0;
        const struct eps_pow10_entry *p = &eps_pow10[q - EPS_POW10_FIRST];
        unsigned __int128 low = (unsigned __int128)f * p->lo, high = (unsigned __int128)f * p->hi;
        unsigned __int128 middle = (low >> 64) + (uint64_t)high;
        unsigned __int128 top = ((high >> 64) + (middle >> 64)) << 64 | (uint64_t)middle; /* the product >> 64 */
        int t = -(e + p->e2) - 64; /* the product's bits below the units of D, less the 64 dropped */
        if (t < 2 || t > 100)
            return 0;
        uint64_t N = (uint64_t)(top >> t);
        unsigned __int128 rest = top & (((unsigned __int128)1 << t) - 1), half = (unsigned __int128)1 << (t - 1);
        if (N >= UINT64_C(100000000000000000)) { /* X was one too low */
            ++X;
            continue;
        }
        if (N < UINT64_C(10000000000000000))
            return 0;
        if (rest > half)
            D = N + 1;
        else if (rest + 1 < half)
            D = N;
        else
            return 0; /* within 2^-t of a half: the C library's */
        if (D == UINT64_C(100000000000000000)) {
            D = UINT64_C(10000000000000000);
            ++X;
        }
        break;
    }
    char digits[17];
    uint64_t upper = D / 100000000, lower = D % 100000000; /* 9 and 8 digits */
    for (int i = 7; i >= 1; i -= 2, lower /= 100)
        memcpy(digits + 9 + i - 1, pairs + 2 * (lower % 100), 2);
    for (int i = 8; i >= 2; i -= 2, upper /= 100)
        memcpy(digits + i - 1, pairs + 2 * (upper % 100), 2);
    digits[0] = (char)('0' + upper);
    int used = 17; /* the digits before the trailing zeros */
    while (used > 1 && digits[used - 1] == '0')
        --used;
    char *at = out;
    if (bits >> 63)
        *at++ = '-';
    if (X >= -4 && X < 17) {
        if (X >= 0) {
            memcpy(at, digits, (size_t)X + 1);
            at += X + 1;
            if (used > X + 1) {
                *at++ = '.';
                memcpy(at, digits + X + 1, (size_t)(used - X - 1));
                at += used - X - 1;
            }
        } else {
            memcpy(at, "0.0000", (size_t)(1 - X));
            at += 1 - X;
            memcpy(at, digits, (size_t)used);
            at += used;
        }
    } else {
        *at++ = digits[0];
        if (used > 1) {
            *at++ = '.';
            memcpy(at, digits + 1, (size_t)used - 1);
            at += used - 1;
        }
        *at++ = 'e';
        *at++ = X < 0 ? '-' : '+';
        int magnitude = X < 0 ? -X : X;
        if (magnitude >= 100)
            *at++ = (char)('0' + magnitude / 100);
        memcpy(at, pairs + 2 * (magnitude % 100), 2);
        at += 2;
    }
    return (int)(at - out);
}
#endif

/* format_rows(block, width): the text of recorded rows, as the Python way (master._CsvWriter) makes it.
 *
 * Each double is printed as "%.17g" prints it (17 significant digits, correctly rounded, ties to
 * even: the digits of Python's "%.17g" % x): by format_17g above where it can tell (in a fraction of the
 * C library's time), else by the C library; a NaN of either sign as "nan" as Python prints it, the
 * decimal point '.' whatever the locale says.  cosim/fmi/fmi_stage.py checks on load that this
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
                int length = 0;
#if defined(__SIZEOF_INT128__)
                if (x != 0.0 && !isinf(x))
                    length = format_17g(x, end);
                if (length > 0) {
                    end += length;
                    *end++ = (i + 1) % (size_t)width == 0 ? '\n' : ',';
                    continue;
                }
#endif
                length = snprintf(end, (size_t)(text + room - end), "%.17g", x);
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

static PyMethodDef module_functions[] = {
    {"format_rows", format_rows, METH_VARARGS,
     "format_rows(block, width): the rows of the doubles in block (width a row) as CSV text: "
     "'%.17g' of each, ',' between, a newline after each row."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_fmi_stage",
    "The master's C helper: one FMU's FMI calls of a communication step, and the text of recorded rows.", -1,
    module_functions,
};

PyMODINIT_FUNC PyInit__fmi_stage(void)
{
    if (PyType_Ready(&StageType) < 0 || PyType_Ready(&LoopType) < 0)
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
    Py_INCREF(&LoopType);
    if (PyModule_AddObject(m, "Loop", (PyObject *)&LoopType) < 0) {
        Py_DECREF(&LoopType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
