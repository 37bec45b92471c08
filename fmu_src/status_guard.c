/*
 * status_guard.c: the FMI 2.0 entry points of an eps-cosim FMU on Linux.
 *
 * The FMU's model runs in pythonfmu 0.7.0's library, shipped beside this one as
 * binaries/linux64/<model>.pythonfmu.so. That library can tell a host only
 * fmi2Discard when a step is refused (a non-finite input, a bad step size, a
 * call out of order) and fmi2Fatal for any Python exception, after which it has
 * released the instance's Python side, so that fmi2FreeInstance would free it a
 * second time. This library stands in front of it and makes the statuses say
 * what FMI 2.0 means by them:
 *
 *   - a refused step is fmi2Error: this instance cannot go on from here, but a
 *     saved state may be restored (the refusal left the state unchanged);
 *   - a failure of the Python side (e.g. invalid parameters at
 *     fmi2ExitInitializationMode) is fmi2Error too, not fmi2Fatal: other
 *     instances are unaffected. Every later call on that instance answers
 *     fmi2Error with a message, and fmi2FreeInstance releases only what is left;
 *   - the FMU never asks to terminate, so fmi2GetBooleanStatus(fmi2Terminated)
 *     is fmi2False (pythonfmu answers fmi2True forever after one discard).
 *
 * The calls a master makes on every communication step, fmi2GetReal,
 * fmi2SetReal and fmi2DoStep, take a shorter way when it is open: straight to
 * the Python objects of the instance (the adapter's core attributes and its
 * _step, called with PyObject_Vectorcall, or PyObject_CallFunctionObjArgs
 * where the Python library has no such function, before 3.9), with names
 * looked up once, instead of through pythonfmu's C++ wrapper, which builds
 * Python lists and looks methods up on every call. The adapter's _entry_step
 * takes the step and returns the numbers of its snapshot (outputs first), and
 * this library makes the adapter's check of them, that their sum is finite, in
 * C; what it cannot accept (a sum not finite, a number of another type) goes to
 * the adapter's _entry_settle, which checks again and refuses the step, its
 * state put back. fmi2GetReal reads the outputs from those numbers until a call
 * that changes the state otherwise
 * (fmi2ExitInitializationMode, fmi2SetFMUstate, fmi2Reset), without taking the
 * GIL: the tuple and its floats never change. fmi2SetReal stores the inputs
 * with PyObject_GenericSetAttr when the core's class has no __setattr__ of its
 * own, and doStep passes one float for the steps of one size. The
 * results are the same (tests/test_status_guard.py); anything unusual (an
 * unknown value reference, a Python error) takes pythonfmu's way, so errors
 * are reported as before. Messages the model logs during a step are passed on
 * at once. The Python C API is found at run time in the process, like
 * pythonfmu's library needs it, so this library needs no Python headers.
 *
 * It also refuses what pythonfmu would crash on or accept wrongly (docs/faults.md):
 * a resource URI that is not a local file URI (decoded per RFC 8089 here), a
 * missing slave script, fmi2ModelExchange, a NULL debug-logging category, a
 * state that is not one of this model, doStep or a set after fmi2Terminate, a
 * communication point that goes back. On the short way it checks each doStep
 * call itself, from a mirror of the slave's state it refreshes after
 * fmi2ExitInitializationMode, fmi2SetFMUstate and fmi2Reset, and calls the
 * adapter's _step; when a check fails, the adapter's do_step says why. The
 * adapter's error messages go to a list that is passed to the host's logger
 * after each call, whatever loggingOn says.
 *
 * Every other call is passed through unchanged. The FMI 2.0 types come from
 * the standard's own headers, fmi2Functions.h, as fmpy ships them.
 */

#define _GNU_SOURCE /* dladdr, O_DIRECTORY, O_CLOEXEC */

#include <dlfcn.h>
#include <errno.h>
#include <fcntl.h>
#include <locale.h>
#include <unistd.h>
#include <math.h>
#include <sys/stat.h>
#include <pthread.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define EXPORT __attribute__((visibility("default")))

/* The official FMI 2.0 headers (fmpy ships them; the build passes their folder with -I). */
#include "fmi2Functions.h"

/* The functions that take an instance and return a status, passed through:
 * X(name, parameter list, argument list), where the model's instance is `inner`. */
#define WRAPPED_FUNCTIONS(X)                                                                               \
    X(fmi2SetDebugLogging, (fmi2Component c, fmi2Boolean on, size_t n, const fmi2String categories[]),     \
      (inner, on, n, categories))                                                                          \
    X(fmi2Terminate, (fmi2Component c), (inner))                                                           \
    X(fmi2EnterInitializationMode, (fmi2Component c), (inner))                                             \
    X(fmi2GetFMUstate, (fmi2Component c, fmi2FMUstate *s), (inner, s))                                     \
    X(fmi2SetFMUstate, (fmi2Component c, fmi2FMUstate s), (inner, s))                                      \
    X(fmi2DeSerializeFMUstate, (fmi2Component c, const fmi2Byte bytes[], size_t size, fmi2FMUstate *s),    \
      (inner, bytes, size, s))                                                                             \
    X(fmi2FreeFMUstate, (fmi2Component c, fmi2FMUstate *s), (inner, s))                                    \
    X(fmi2SerializedFMUstateSize, (fmi2Component c, fmi2FMUstate s, size_t *size), (inner, s, size))       \
    X(fmi2SerializeFMUstate, (fmi2Component c, fmi2FMUstate s, fmi2Byte bytes[], size_t size),             \
      (inner, s, bytes, size))

#define GUARDED_FUNCTIONS(X)                                                                               \
    X(fmi2GetInteger, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]),         \
      (inner, vr, n, v))                                                                                   \
    X(fmi2GetBoolean, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]),         \
      (inner, vr, n, v))                                                                                   \
    X(fmi2GetString, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]), (inner, vr, n, v)) \
    X(fmi2GetIntegerStatus, (fmi2Component c, const fmi2StatusKind s, fmi2Integer *v), (inner, s, v))      \
    X(fmi2GetStringStatus, (fmi2Component c, const fmi2StatusKind s, fmi2String *v), (inner, s, v))

/* What these FMUs do not offer, as their modelDescription.xml says: refused with a message (pythonfmu
 * refuses them with none). */
#define UNSUPPORTED_FUNCTIONS(X)                                                                           \
    X(fmi2GetDirectionalDerivative, (fmi2Component c, const fmi2ValueReference u[], size_t nu,             \
                                     const fmi2ValueReference z[], size_t nz, const fmi2Real du[],         \
                                     fmi2Real dz[]),                                                       \
      "it gives no directional derivatives (providesDirectionalDerivative is false)")                      \
    X(fmi2SetRealInputDerivatives, (fmi2Component c, const fmi2ValueReference vr[], size_t n,              \
                                    const fmi2Integer order[], const fmi2Real v[]),                        \
      "it takes no input derivatives (canInterpolateInputs is false)")                                     \
    X(fmi2GetRealOutputDerivatives, (fmi2Component c, const fmi2ValueReference vr[], size_t n,             \
                                     const fmi2Integer order[], fmi2Real v[]),                             \
      "it gives no output derivatives (maxOutputDerivativeOrder is 0)")                                    \
    X(fmi2CancelStep, (fmi2Component c),                                                                   \
      "its steps are not asynchronous (canRunAsynchronuously is false): no step is pending")               \
    X(fmi2GetStatus, (fmi2Component c, const fmi2StatusKind s, fmi2Status *v),                             \
      "its steps are not asynchronous (canRunAsynchronuously is false): no step is pending")

/* The model's library, loaded once per process. */
static struct {
#define MEMBER(name, params, args) fmi2Status(*name) params;
    GUARDED_FUNCTIONS(MEMBER)
    WRAPPED_FUNCTIONS(MEMBER)
#undef MEMBER
    fmi2Component (*fmi2Instantiate)(fmi2String, fmi2Type, fmi2String, fmi2String,
                                     const fmi2CallbackFunctions *, fmi2Boolean, fmi2Boolean);
    void (*fmi2FreeInstance)(fmi2Component);
    fmi2Status (*fmi2DoStep)(fmi2Component, fmi2Real, fmi2Real, fmi2Boolean);
    fmi2Status (*fmi2GetBooleanStatus)(fmi2Component, const fmi2StatusKind, fmi2Boolean *);
    fmi2Status (*fmi2SetupExperiment)(fmi2Component, fmi2Boolean, fmi2Real, fmi2Real, fmi2Boolean, fmi2Real);
    fmi2Status (*fmi2Reset)(fmi2Component);
    fmi2Status (*fmi2GetReal)(fmi2Component, const fmi2ValueReference[], size_t, fmi2Real[]);
    fmi2Status (*fmi2SetReal)(fmi2Component, const fmi2ValueReference[], size_t, const fmi2Real[]);
    fmi2Status (*fmi2GetRealStatus)(fmi2Component, const fmi2StatusKind, fmi2Real *);
    fmi2Status (*fmi2ExitInitializationMode)(fmi2Component);
    fmi2Status (*fmi2SetInteger)(fmi2Component, const fmi2ValueReference[], size_t, const fmi2Integer[]);
    fmi2Status (*fmi2SetBoolean)(fmi2Component, const fmi2ValueReference[], size_t, const fmi2Boolean[]);
    fmi2Status (*fmi2SetString)(fmi2Component, const fmi2ValueReference[], size_t, const fmi2String[]);
} model;

/* The few functions of the Python C API (stable ABI) the short way uses. */
typedef struct PyObject PyObject;
static struct {
    int (*GILState_Ensure)(void);
    void (*GILState_Release)(int);
    PyObject *(*Import_ImportModule)(const char *);
    PyObject *(*Object_GetAttrString)(PyObject *, const char *);
    PyObject *(*Object_GetAttr)(PyObject *, PyObject *);
    int (*Object_SetAttr)(PyObject *, PyObject *, PyObject *);
    int (*Object_GenericSetAttr)(PyObject *, PyObject *, PyObject *);
    void (*Unicode_InternInPlace)(PyObject **);
    int (*Object_SetAttrString)(PyObject *, const char *, PyObject *);
    PyObject *(*Bytes_FromStringAndSize)(const char *, ptrdiff_t);
    PyObject *(*List_New)(ptrdiff_t);
    int (*List_SetSlice)(PyObject *, ptrdiff_t, ptrdiff_t, PyObject *);
    PyObject *(*Object_CallObject)(PyObject *, PyObject *);
    PyObject *(*Object_CallFunctionObjArgs)(PyObject *, ...);
    /* PyObject_Vectorcall (exported by Python >= 3.9): NULL where missing, then CallFunctionObjArgs. */
    PyObject *(*Object_Vectorcall)(PyObject *, PyObject *const *, size_t, PyObject *);
    PyObject *(*Object_CallMethodObjArgs)(PyObject *, PyObject *, ...);
    PyObject *(*Unicode_FromString)(const char *);
    int (*Object_IsTrue)(PyObject *);
    PyObject *(*Object_Str)(PyObject *);
    double (*Float_AsDouble)(PyObject *);
    PyObject *(*Float_FromDouble)(double);
    PyObject *(*Err_Occurred)(void);
    void (*Err_Clear)(void);
    void (*Err_Fetch)(PyObject **, PyObject **, PyObject **);
    void (*IncRef)(PyObject *);
    void (*DecRef)(PyObject *);
    ptrdiff_t (*List_Size)(PyObject *);
    PyObject *(*List_GetItem)(PyObject *, ptrdiff_t);
    ptrdiff_t (*Tuple_Size)(PyObject *);
    PyObject *(*Tuple_GetItem)(PyObject *, ptrdiff_t);
    long (*Long_AsLong)(PyObject *);
    double (*Long_AsDouble)(PyObject *);
    PyObject *(*Tuple_Pack)(ptrdiff_t, ...);
    int (*List_Append)(PyObject *, PyObject *);
    void *Float_Type, *Long_Type, *Tuple_Type, *List_Type;
    const char *(*Unicode_AsUTF8AndSize)(PyObject *, ptrdiff_t *);
    PyObject *None, *True;
    int found;
} py;

#ifndef EPS_FLOAT_TYPE_SYMBOL
#define EPS_FLOAT_TYPE_SYMBOL "PyFloat_Type" /* the tests name another type, for a layout not known */
#endif

#ifndef EPS_VECTORCALL_SYMBOL
#define EPS_VECTORCALL_SYMBOL "PyObject_Vectorcall" /* the tests name a missing one, for the fallback */
#endif

static pthread_once_t model_loaded = PTHREAD_ONCE_INIT;
static char load_problem[1536];

typedef struct {
    fmi2Component inner;
    fmi2CallbackFunctions host;  /* the host's callbacks */
    fmi2CallbackFunctions model; /* the model's: the host's, but the logger is relay */
    char *name;
    char *guid, *folder;    /* as the model was instantiated with them, for fmi2Reset after a failure */
    fmi2Boolean visible, logging_on;
    const char *failed_in;  /* set when the instance failed */
    int model_released;     /* the model reported fmi2Fatal: it has released its side */
    unsigned long relayed;  /* messages of the model passed on */
    double last_successful; /* fmi2LastSuccessfulTime */
    double end;             /* where the last step ended: the next may not start before it */
    int initialized;        /* past fmi2ExitInitializationMode (until fmi2Reset), as the model's state says */
    int terminated;         /* after fmi2Terminate (until fmi2Reset) */
    int entered;            /* in initialization mode: from fmi2EnterInitializationMode to its Exit */
    double span;            /* the longest step the model takes (its checks), 0 when not known */
    int sampled;            /* the model has samples: a step may not skip ahead by more than span */
    char **parameter_names; /* by value reference; NULL where not a parameter */
    size_t n_parameters;
    /* The short way (all NULL when it is closed): strong references. */
    PyObject *core, *do_step, *log_queue;
    int generic_store; /* the core has no __setattr__ of its own: fmi2SetReal stores with PyObject_GenericSetAttr */
    PyObject *size;    /* the last step size doStep passed, as a float (steps mostly have one size) */
    double size_value; /* its value */
    PyObject *slave, *step, *errors; /* the slave, its _entry_step (or _step), its error sink (a list) */
    PyObject *settle; /* its _entry_settle; NULL when step is _step, which checks its result itself */
    int pair;         /* _entry_step returns (numbers, list), not the numbers alone */
    PyObject **real_names, **settable_names; /* by value reference; NULL where not Real / not settable */
    size_t n_names;
    /* The numbers of the snapshot the adapter's step returned for the last step taken (its outputs
     * first), while nothing else has changed the state: fmi2GetReal reads outputs from it. */
    PyObject *last_numbers;
    ptrdiff_t n_last_numbers;
    long *output_slots; /* by value reference: the output's place in that tuple, or -1; NULL if not known */
} Instance;

static void *symbol(void *library, const char *path, const char *name)
{
    void *address = dlsym(library, name);
    if (address == NULL && load_problem[0] == '\0')
        snprintf(load_problem, sizeof load_problem, "%s has no function %s", path, name);
    return address;
}

static void load_model(void)
{
    Dl_info self;
    if (dladdr((void *)&load_model, &self) == 0 || self.dli_fname == NULL) {
        snprintf(load_problem, sizeof load_problem, "cannot find the path of the FMU's own library");
        return;
    }
    char path[1024];
    size_t length = strlen(self.dli_fname);
    if (length < 3 || strcmp(self.dli_fname + length - 3, ".so") != 0 || length + 16 > sizeof path) {
        snprintf(load_problem, sizeof load_problem, "unexpected library path %s", self.dli_fname);
        return;
    }
    snprintf(path, sizeof path, "%.*s.pythonfmu.so", (int)(length - 3), self.dli_fname);
    void *library = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (library == NULL) {
        snprintf(load_problem, sizeof load_problem, "cannot load the model library: %s", dlerror());
        return;
    }
#define RESOLVE(name, params, args) *(void **)&model.name = symbol(library, path, #name);
    GUARDED_FUNCTIONS(RESOLVE)
    WRAPPED_FUNCTIONS(RESOLVE)
#undef RESOLVE
    *(void **)&model.fmi2Instantiate = symbol(library, path, "fmi2Instantiate");
    *(void **)&model.fmi2FreeInstance = symbol(library, path, "fmi2FreeInstance");
    *(void **)&model.fmi2DoStep = symbol(library, path, "fmi2DoStep");
    *(void **)&model.fmi2GetBooleanStatus = symbol(library, path, "fmi2GetBooleanStatus");
    *(void **)&model.fmi2SetupExperiment = symbol(library, path, "fmi2SetupExperiment");
    *(void **)&model.fmi2Reset = symbol(library, path, "fmi2Reset");
    *(void **)&model.fmi2GetReal = symbol(library, path, "fmi2GetReal");
    *(void **)&model.fmi2SetReal = symbol(library, path, "fmi2SetReal");
    *(void **)&model.fmi2GetRealStatus = symbol(library, path, "fmi2GetRealStatus");
    *(void **)&model.fmi2ExitInitializationMode = symbol(library, path, "fmi2ExitInitializationMode");
    *(void **)&model.fmi2SetInteger = symbol(library, path, "fmi2SetInteger");
    *(void **)&model.fmi2SetBoolean = symbol(library, path, "fmi2SetBoolean");
    *(void **)&model.fmi2SetString = symbol(library, path, "fmi2SetString");
    if (load_problem[0] != '\0')
        return;

    /* The model's library resolved the Python C API in the process: so can we. */
    int found = 1;
#define PY(member, name) found &= (*(void **)&py.member = dlsym(RTLD_DEFAULT, name)) != NULL;
    PY(GILState_Ensure, "PyGILState_Ensure")
    PY(GILState_Release, "PyGILState_Release")
    PY(Import_ImportModule, "PyImport_ImportModule")
    PY(Object_GetAttrString, "PyObject_GetAttrString")
    PY(Object_GetAttr, "PyObject_GetAttr")
    PY(Object_SetAttr, "PyObject_SetAttr")
    PY(Object_GenericSetAttr, "PyObject_GenericSetAttr")
    PY(Unicode_InternInPlace, "PyUnicode_InternInPlace")
    PY(Object_SetAttrString, "PyObject_SetAttrString")
    PY(Bytes_FromStringAndSize, "PyBytes_FromStringAndSize")
    PY(List_New, "PyList_New")
    PY(List_SetSlice, "PyList_SetSlice")
    PY(Object_CallObject, "PyObject_CallObject")
    PY(Object_CallFunctionObjArgs, "PyObject_CallFunctionObjArgs")
    PY(Object_CallMethodObjArgs, "PyObject_CallMethodObjArgs")
    PY(Unicode_FromString, "PyUnicode_FromString")
    PY(Object_IsTrue, "PyObject_IsTrue")
    PY(Object_Str, "PyObject_Str")
    PY(Float_AsDouble, "PyFloat_AsDouble")
    PY(Float_FromDouble, "PyFloat_FromDouble")
    PY(Err_Occurred, "PyErr_Occurred")
    PY(Err_Clear, "PyErr_Clear")
    PY(Err_Fetch, "PyErr_Fetch")
    PY(IncRef, "Py_IncRef")
    PY(DecRef, "Py_DecRef")
    PY(List_Size, "PyList_Size")
    PY(List_GetItem, "PyList_GetItem")
    PY(Tuple_Size, "PyTuple_Size")
    PY(Tuple_GetItem, "PyTuple_GetItem")
    PY(Long_AsLong, "PyLong_AsLong")
    PY(Long_AsDouble, "PyLong_AsDouble")
    PY(Tuple_Pack, "PyTuple_Pack")
    PY(List_Append, "PyList_Append")
    PY(Float_Type, EPS_FLOAT_TYPE_SYMBOL)
    PY(Long_Type, "PyLong_Type")
    PY(Tuple_Type, "PyTuple_Type")
    PY(List_Type, "PyList_Type")
    PY(Unicode_AsUTF8AndSize, "PyUnicode_AsUTF8AndSize")
    PY(None, "_Py_NoneStruct")
    PY(True, "_Py_TrueStruct")
#undef PY
    *(void **)&py.Object_Vectorcall = dlsym(RTLD_DEFAULT, EPS_VECTORCALL_SYMBOL);
    py.found = found;
}

/* Pass `text` to the host's logger as it is: it becomes the logger's format,
 * so a literal % is doubled (many hosts print the format as it is, the way
 * pythonfmu passes its messages; those show a doubled %). */
static void pass_on(const fmi2CallbackFunctions *callbacks, fmi2String name, fmi2Status status,
                    fmi2String category, const char *text)
{
    char escaped[4096];
    size_t out = 0;
    for (const char *in = text; *in != '\0' && out + 2 < sizeof escaped; ++in) {
        if (*in == '%')
            escaped[out++] = '%';
        escaped[out++] = *in;
    }
    escaped[out] = '\0';
    callbacks->logger(callbacks->componentEnvironment, name, status, category, escaped);
}

static void report(const fmi2CallbackFunctions *callbacks, fmi2String name, const char *format, ...)
{
    if (callbacks == NULL || callbacks->logger == NULL)
        return;
    char message[2048];
    va_list args;
    va_start(args, format);
    vsnprintf(message, sizeof message, format, args);
    va_end(args);
    /* Errors are reported whatever loggingOn says: they are not debug logging. */
    pass_on(callbacks, name, fmi2Error, "logStatusError", message);
}

static void pass_on_errors(Instance *instance);

/* The model's logger: its messages go to the host's with the status the host
 * sees for the call (fmi2Fatal becomes fmi2Error, see settle). pythonfmu
 * passes finished text, never a format with arguments. */
static void relay(fmi2ComponentEnvironment environment, fmi2String name, fmi2Status status, fmi2String category,
                  fmi2String message, ...)
{
    Instance *instance = (Instance *)environment;
    if (instance == NULL || instance->host.logger == NULL || message == NULL)
        return;
    pass_on_errors(instance); /* the adapter's reasons come before pythonfmu's lines */
    instance->relayed += 1;
    pass_on(&instance->host, name, status == fmi2Fatal ? fmi2Error : status,
            category != NULL ? category : "", message);
}

/* Pass the model's error messages on (the GIL held): FMI 2.0 leaves debug
 * logging to loggingOn and fmi2SetDebugLogging, not errors, but pythonfmu drops
 * every message when logging is off. The adapter puts its error messages in
 * this list instead of pythonfmu's queue once the short way is open. */
static void pass_on_errors_locked(Instance *instance)
{
    ptrdiff_t n = instance->errors != NULL ? py.List_Size(instance->errors) : 0;
    for (ptrdiff_t i = 0; i < n; ++i) {
        PyObject *item = py.List_GetItem(instance->errors, i);
        const char *text = item != NULL ? py.Unicode_AsUTF8AndSize(item, NULL) : NULL;
        if (text != NULL && instance->host.logger != NULL)
            pass_on(&instance->host, instance->name, fmi2Error, "logStatusError", text);
    }
    if (n > 0)
        py.List_SetSlice(instance->errors, 0, n, NULL);
    py.Err_Clear();
}

static void pass_on_errors(Instance *instance)
{
    if (instance->errors == NULL)
        return;
    int gil = py.GILState_Ensure();
    pass_on_errors_locked(instance);
    py.GILState_Release(gil);
}

/* The status a host sees for the model's status of one call. */
static fmi2Status settle(Instance *instance, const char *function, fmi2Status status)
{
    pass_on_errors(instance);
    if (status == fmi2Fatal) {
        instance->failed_in = function;
        instance->model_released = 1;
        report(&instance->host, instance->name,
               "%s failed (see the messages before); this instance cannot go on: "
               "reset it (fmi2Reset) or free it (fmi2FreeInstance)", function);
        return fmi2Error;
    }
    return status;
}

static fmi2Status refuse(Instance *instance, const char *function)
{
    report(&instance->host, instance->name,
           "%s refused: this instance failed in %s; only fmi2Reset or fmi2FreeInstance may follow", function,
           instance->failed_in);
    return fmi2Error;
}


#ifndef EPS_ADAPTER_MODULE
#define EPS_ADAPTER_MODULE NULL /* no short way: every call goes through pythonfmu */
#endif

/* Release the references among objects[0 .. n - 1] (NULL where none); GIL held. */
static void release_all(PyObject *const *objects, size_t n)
{
    for (size_t i = 0; i < n; ++i)
        if (objects[i] != NULL)
            py.DecRef(objects[i]);
}
#define RELEASE_ALL(array) release_all(array, sizeof array / sizeof array[0])

/* Release the references *places[0 .. n - 1] hold and set them to NULL; GIL held. */
static void clear_all(PyObject **const *places, size_t n)
{
    for (size_t i = 0; i < n; ++i) {
        if (*places[i] != NULL)
            py.DecRef(*places[i]);
        *places[i] = NULL;
    }
}
#define CLEAR_ALL(array) clear_all(array, sizeof array / sizeof array[0])

static void drop_names(PyObject **names, size_t n)
{
    if (names == NULL)
        return;
    for (size_t i = 0; i < n; ++i)
        if (names[i] != NULL)
            py.DecRef(names[i]);
    free(names);
}

/* The state changed otherwise than by a step taken: outputs are read from the core again (GIL held). */
static void forget_last_numbers_locked(Instance *instance)
{
    if (instance->last_numbers != NULL)
        py.DecRef(instance->last_numbers);
    instance->last_numbers = NULL;
    instance->n_last_numbers = 0;
}

/* A list of ints or None as a new array (-1 for None or a bad item). */
static long *slots_of(PyObject *list, size_t n)
{
    long *slots = malloc((n ? n : 1) * sizeof *slots);
    if (slots == NULL)
        return NULL;
    for (size_t i = 0; i < n; ++i) {
        PyObject *item = py.List_GetItem(list, (ptrdiff_t)i);
        long slot = item != NULL && item != py.None ? py.Long_AsLong(item) : -1;
        slots[i] = slot >= 0 ? slot : -1;
    }
    py.Err_Clear();
    return slots;
}

/* Close the short way; the caller holds the GIL. */
static void close_short_way(Instance *instance)
{
    PyObject **references[] = {&instance->core, &instance->do_step, &instance->log_queue, &instance->slave,
                               &instance->step, &instance->errors, &instance->settle, &instance->size};
    CLEAR_ALL(references);
    instance->generic_store = 0;
    forget_last_numbers_locked(instance);
    drop_names(instance->real_names, instance->n_names);
    drop_names(instance->settable_names, instance->n_names);
    instance->real_names = instance->settable_names = NULL;
    free(instance->output_slots);
    instance->output_slots = NULL;
    instance->n_names = 0;
    if (instance->parameter_names != NULL) {
        for (size_t i = 0; i < instance->n_parameters; ++i)
            free(instance->parameter_names[i]);
        free(instance->parameter_names);
    }
    instance->parameter_names = NULL;
    instance->n_parameters = 0;
}

/* A list of names or None as a new array of C strings (NULL for None). */
static char **strings_of(PyObject *list, size_t n)
{
    char **strings = calloc(n ? n : 1, sizeof *strings);
    if (strings == NULL)
        return NULL;
    for (size_t i = 0; i < n; ++i) {
        PyObject *item = py.List_GetItem(list, (ptrdiff_t)i);
        const char *text = item != NULL && item != py.None ? py.Unicode_AsUTF8AndSize(item, NULL) : NULL;
        if (text != NULL)
            strings[i] = strdup(text);
    }
    return strings;
}

/* A list of names or None by value reference, as a new array of strong references. */
static PyObject **names_of(PyObject *list, size_t n)
{
    PyObject **names = calloc(n ? n : 1, sizeof *names);
    if (names == NULL)
        return NULL;
    for (size_t i = 0; i < n; ++i) {
        PyObject *item = py.List_GetItem(list, (ptrdiff_t)i);
        if (item != NULL && item != py.None) {
            py.IncRef(item);
            py.Unicode_InternInPlace(&item); /* as PyObject_SetAttr would on every call */
            names[i] = item;
        }
    }
    return names;
}

/* How CPython lays out the objects the step's check reads (the object header, a tuple's and a
 * list's items, a float's value): the same in every CPython 3 build but the free-threaded one. The
 * check reads them directly only after seeing, on objects made here, that this Python agrees. */
typedef struct {
    ptrdiff_t references;
    void *type;
} ObjectHead;
typedef struct {
    ObjectHead head;
    ptrdiff_t size;
    PyObject *items[1];
} TupleView;
typedef struct {
    ObjectHead head;
    ptrdiff_t size;
    PyObject **items;
} ListView;
typedef struct {
    ObjectHead head;
    double value;
} FloatView;
#define TYPE_OF(object) (((const ObjectHead *)(object))->type)

/* 1 when the layout above is this Python's, 0 when not, -1 before it is known; GIL held. */
static int layout_known = -1;

static int layout_is_known_locked(void)
{
    if (layout_known >= 0)
        return layout_known;
    layout_known = 0;
    PyObject *number = py.Float_FromDouble(0.375), *tuple = NULL, *list = NULL;
    if (number != NULL)
        tuple = py.Tuple_Pack(2, number, py.None);
    if (tuple != NULL)
        list = py.List_New(0);
    if (list != NULL && py.List_Append(list, number) == 0 && py.List_Append(list, tuple) == 0) {
        const TupleView *t = (const TupleView *)tuple;
        const ListView *l = (const ListView *)list;
        layout_known = TYPE_OF(number) == py.Float_Type && ((const FloatView *)number)->value == 0.375
                       && TYPE_OF(tuple) == py.Tuple_Type && t->size == 2 && t->items[0] == number
                       && t->items[1] == py.None && TYPE_OF(list) == py.List_Type && l->size == 2
                       && l->items[0] == number && l->items[1] == tuple
                       && py.Tuple_GetItem(tuple, 1) == py.None && py.List_GetItem(list, 1) == tuple;
    }
    PyObject *made[] = {list, tuple, number};
    RELEASE_ALL(made);
    py.Err_Clear();
    return layout_known;
}

/* The step the short way calls: the adapter's _entry_step, whose result this library checks
 * (with _entry_settle for what it cannot accept), where the layout is known; else its _step. */
static void open_entry_step(Instance *instance, PyObject *slave)
{
    if (layout_is_known_locked()) {
        PyObject *pair = py.Object_GetAttrString(slave, "_entry_pair");
        instance->step = py.Object_GetAttrString(slave, "_entry_step");
        instance->settle = py.Object_GetAttrString(slave, "_entry_settle");
        instance->pair = pair != NULL && py.Object_IsTrue(pair) == 1;
        if (pair != NULL)
            py.DecRef(pair);
        if (pair != NULL && instance->step != NULL && instance->settle != NULL)
            return;
        PyObject **references[] = {&instance->step, &instance->settle};
        CLEAR_ALL(references);
        py.Err_Clear();
    }
    instance->pair = 0;
    instance->step = py.Object_GetAttrString(slave, "_step");
}

/* An int as a double in *x: 1, or 0 when it is not an int or is beyond the doubles. */
static __attribute__((noinline)) int int_as_double(PyObject *number, double *x)
{
    if (TYPE_OF(number) != py.Long_Type)
        return 0;
    *x = py.Long_AsDouble(number);
    if (*x == -1.0 && py.Err_Occurred() != NULL) {
        py.Err_Clear();
        return 0;
    }
    return 1;
}

/* Add n numbers to *total as Python's sum(numbers, 0.0) adds floats and ints (in order, in
 * doubles); 0 when one is of another type or an int beyond the doubles: the adapter decides. */
static int add_numbers(PyObject *const *numbers, ptrdiff_t n, double *total)
{
    /* The float type read once, and the rare int added out of line: the sum stays in a register. */
    const void *float_type = py.Float_Type;
    double sum = 0.0;
    for (ptrdiff_t i = 0; i < n; ++i) {
        double x;
        if (TYPE_OF(numbers[i]) == float_type)
            x = ((const FloatView *)numbers[i])->value;
        else if (!int_as_double(numbers[i], &x))
            return 0;
        sum += x;
    }
    *total = sum;
    return 1;
}

/* The numbers of a step _entry_step took (the tuple fmi2GetReal reads the outputs from) when
 * they pass the adapter's check, the sum of every number (and of the list's) finite; else NULL,
 * and the adapter's _entry_settle decides. The layout is known; GIL held. */
static PyObject *accepted_numbers(const Instance *instance, PyObject *result)
{
    PyObject *numbers = result, *list = NULL;
    if (instance->pair) {
        const TupleView *both = (const TupleView *)result;
        if (both->size != 2)
            return NULL;
        numbers = both->items[0];
        list = both->items[1];
        if (TYPE_OF(numbers) != py.Tuple_Type || TYPE_OF(list) != py.List_Type)
            return NULL;
    }
    const TupleView *tuple = (const TupleView *)numbers;
    double total, more = 0.0;
    if (tuple->size == 0 || !add_numbers(tuple->items, tuple->size, &total))
        return NULL;
    if (list != NULL) {
        const ListView *items = (const ListView *)list;
        if (!add_numbers(items->items, items->size, &more))
            return NULL;
        total += more; /* sum(numbers, 0.0) + sum(list, 0.0) */
    }
    return total - total == 0.0 ? numbers : NULL;
}

/* Find the Python slave pythonfmu has just made for this instance (in this
 * thread: the adapter keeps the last one made per thread) and open the short
 * way to it. Whatever is missing leaves it closed. */
static void open_short_way(Instance *instance)
{
    const char *adapter = EPS_ADAPTER_MODULE;
    if (!py.found || adapter == NULL)
        return;
    int gil = py.GILState_Ensure();
    close_short_way(instance);
    PyObject *module = py.Import_ImportModule(adapter);
    PyObject *claim = module != NULL ? py.Object_GetAttrString(module, "claim_latest_slave") : NULL;
    PyObject *slave = claim != NULL ? py.Object_CallObject(claim, NULL) : NULL;
    PyObject *real = NULL, *settable = NULL, *parameters = NULL, *slots = NULL;
    if (slave != NULL && slave != py.None) {
        parameters = py.Object_GetAttrString(slave, "_parameter_names");
        instance->core = py.Object_GetAttrString(slave, "core");
        instance->do_step = py.Object_GetAttrString(slave, "do_step");
        instance->log_queue = py.Object_GetAttrString(slave, "log_queue");
        real = py.Object_GetAttrString(slave, "_real_names");
        settable = py.Object_GetAttrString(slave, "_settable_real_names");
        slots = py.Object_GetAttrString(slave, "_output_slots");
        PyObject *store = py.Object_GetAttrString(slave, "_generic_store");
        instance->generic_store = store != NULL && store == py.True;
        if (store != NULL)
            py.DecRef(store);
        else
            py.Err_Clear(); /* an adapter without it: PyObject_SetAttr */
        open_entry_step(instance, slave);
        instance->errors = py.List_New(0);
        if (instance->step != NULL && instance->errors != NULL
            && py.Object_SetAttrString(slave, "_error_sink", instance->errors) == 0) {
            py.IncRef(slave);
            instance->slave = slave;
        }
    }
    ptrdiff_t n = real != NULL ? py.List_Size(real) : -1;
    if (instance->core != NULL && instance->do_step != NULL && instance->log_queue != NULL
        && py.List_Size(instance->log_queue) >= 0 && n >= 0 && settable != NULL && py.List_Size(settable) == n) {
        instance->n_names = (size_t)n;
        instance->real_names = names_of(real, (size_t)n);
        instance->settable_names = names_of(settable, (size_t)n);
        if (slots != NULL && py.List_Size(slots) == n)
            instance->output_slots = slots_of(slots, (size_t)n);
    }
    ptrdiff_t n_parameters = parameters != NULL ? py.List_Size(parameters) : -1;
    if (instance->real_names != NULL && n_parameters >= 0) {
        instance->parameter_names = strings_of(parameters, (size_t)n_parameters);
        instance->n_parameters = instance->parameter_names != NULL ? (size_t)n_parameters : 0;
    }
    if (instance->real_names == NULL || instance->settable_names == NULL || instance->slave == NULL)
        close_short_way(instance);
    PyObject *temporaries[] = {module, claim, slave, real, settable, parameters, slots};
    RELEASE_ALL(temporaries);
    py.Err_Clear();
    py.GILState_Release(gil);
}

static void release_short_way(Instance *instance)
{
    if (instance->core == NULL && instance->real_names == NULL && instance->do_step == NULL
        && instance->log_queue == NULL && instance->parameter_names == NULL && instance->slave == NULL)
        return;
    int gil = py.GILState_Ensure();
    close_short_way(instance);
    py.GILState_Release(gil);
}

/* What the entry library mirrors of the Python slave (its _entry_view), after a
 * call that may change it: initialised, where the last step ended, the longest
 * step, whether it has samples, terminated. The GIL is taken here. */
static void mirror(Instance *instance)
{
    if (instance->slave == NULL)
        return;
    int gil = py.GILState_Ensure();
    forget_last_numbers_locked(instance);
    PyObject *method = py.Object_GetAttrString(instance->slave, "_entry_view");
    PyObject *view = method != NULL ? py.Object_CallObject(method, NULL) : NULL;
    if (method != NULL)
        py.DecRef(method);
    if (view != NULL && py.List_Size(view) == 5) {
        double values[5];
        int ok = 1;
        for (ptrdiff_t i = 0; i < 5; ++i) {
            values[i] = py.Float_AsDouble(py.List_GetItem(view, i));
            ok &= !(values[i] == -1.0 && py.Err_Occurred() != NULL);
        }
        if (ok) {
            instance->initialized = values[0] != 0.0;
            instance->end = instance->last_successful = values[1];
            instance->span = values[2];
            instance->sampled = values[3] != 0.0;
            instance->terminated = values[4] != 0.0;
        }
    }
    if (view != NULL)
        py.DecRef(view);
    py.Err_Clear();
    py.GILState_Release(gil);
}

/* Tell the slave where the last step ended (it reads it for a state or a refusal); GIL held. */
static void push_time_locked(Instance *instance)
{
    PyObject *time = instance->slave != NULL ? py.Float_FromDouble(instance->end) : NULL;
    if (time != NULL) {
        py.Object_SetAttrString(instance->slave, "_time", time);
        py.DecRef(time);
    }
    py.Err_Clear();
}

/* x as "%.17g" writes it (every double exactly), with '.' whatever the host's locale says. */
static const char *c_number(double x, char *buf, size_t n)
{
    const struct lconv *conventions = localeconv();
    const char *point = conventions != NULL ? conventions->decimal_point : NULL;
    char *at;
    snprintf(buf, n, "%.17g", x);
    if (point != NULL && point[0] != '\0' && strcmp(point, ".") != 0 && (at = strstr(buf, point)) != NULL) {
        size_t m = strlen(point);
        *at = '.';
        memmove(at + 1, at + m, strlen(at + m) + 1);
    }
    return buf;
}

/* The start of every function on an instance `c`: a failed instance refuses the call. */
#define ENTER(function)                                                                                    \
    Instance *instance = (Instance *)c;                                                                    \
    if (instance == NULL)                                                                                  \
        return fmi2Error;                                                                                  \
    if (instance->failed_in != NULL)                                                                       \
        return refuse(instance, function);

#define DEFINE_GUARDED(name, params, args)                                                                 \
    EXPORT fmi2Status name params                                                                          \
    {                                                                                                      \
        ENTER(#name)                                                                                       \
        fmi2Component inner = instance->inner;                                                             \
        return settle(instance, #name, model.name args);                                                   \
    }
GUARDED_FUNCTIONS(DEFINE_GUARDED)

#define DEFINE_UNSUPPORTED(function, params, why)                                                          \
    EXPORT fmi2Status function params                                                                      \
    {                                                                                                      \
        ENTER(#function)                                                                                   \
        report(&instance->host, instance->name, "%s: this FMU does not offer it: %s", #function, why);     \
        return fmi2Error;                                                                                  \
    }
UNSUPPORTED_FUNCTIONS(DEFINE_UNSUPPORTED)

EXPORT const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

EXPORT const char *fmi2GetVersion(void) { return fmi2Version; }

static int hex_value(char c)
{
    if (c >= '0' && c <= '9')
        return c - '0';
    if (c >= 'a' && c <= 'f')
        return c - 'a' + 10;
    if (c >= 'A' && c <= 'F')
        return c - 'A' + 10;
    return -1;
}

/* The local folder of a file URI (RFC 8089: file:///path, file:/path,
 * file://localhost/path; %XX decoded, bytes kept as they are, so a UTF-8 path
 * stays UTF-8 whatever the locale), or NULL with the reason in `problem`. */
static char *resource_folder(const char *uri, char *problem, size_t size)
{
    if (uri == NULL || uri[0] == '\0') {
        snprintf(problem, size, "no resource location was given (fmuResourceLocation is %s)",
                 uri == NULL ? "NULL" : "empty");
        return NULL;
    }
    const char *path = NULL;
    if (strncmp(uri, "file:", 5) == 0) {
        const char *rest = uri + 5;
        if (strncmp(rest, "//", 2) == 0) {
            const char *authority = rest + 2, *slash = strchr(authority, '/');
            size_t length = slash != NULL ? (size_t)(slash - authority) : strlen(authority);
            if (slash == NULL || !(length == 0 || (length == 9 && strncmp(authority, "localhost", 9) == 0))) {
                snprintf(problem, size, "the resource location %.300s names the host %.*s: only local files "
                         "(file:///path or file://localhost/path) can be read", uri, (int)(length < 200 ? length : 200),
                         authority);
                return NULL;
            }
            path = slash;
        } else if (rest[0] == '/') {
            path = rest;
        }
    }
    if (path == NULL) {
        snprintf(problem, size, "the resource location %.300s is not a file URI (file:///path)", uri);
        return NULL;
    }
    char *folder = malloc(strlen(path) + 1);
    if (folder == NULL) {
        snprintf(problem, size, "out of memory");
        return NULL;
    }
    size_t out = 0;
    for (const char *in = path; *in != '\0'; ++in) {
        if (*in == '%') {
            int high = hex_value(in[1]), low = high >= 0 ? hex_value(in[2]) : -1;
            if (low < 0 || (high == 0 && low == 0)) {
                snprintf(problem, size, "the resource location %.300s has a bad percent-encoding at \"%.3s\"", uri, in);
                free(folder);
                return NULL;
            }
            folder[out++] = (char)(high * 16 + low);
            in += 2;
        } else if (*in == '?' || *in == '#') {
            break; /* a query or fragment is not part of the path */
        } else {
            folder[out++] = *in;
        }
    }
    while (out > 1 && folder[out - 1] == '/')
        --out;
    folder[out] = '\0';
    return folder;
}

/* Why pythonfmu could not start the model from `folder`, which would crash it, or 0. */
static int resources_problem(const char *folder, char *problem, size_t size)
{
    struct stat info;
    if (stat(folder, &info) != 0 || !S_ISDIR(info.st_mode)) {
        snprintf(problem, size, "the resource folder %.600s %s", folder,
                 errno == ENOENT ? "does not exist" : "is not a readable folder");
        return 1;
    }
    char path[4200];
    snprintf(path, sizeof path, "%s/slavemodule.txt", folder);
    FILE *file = fopen(path, "r");
    if (file == NULL) {
        snprintf(problem, size, "the resource folder %.600s has no slavemodule.txt (the model's script name)", folder);
        return 1;
    }
    char module[256] = "";
    char *line = fgets(module, sizeof module, file);
    fclose(file);
    size_t length = line != NULL ? strcspn(module, "\r\n") : 0;
    module[length] = '\0';
    if (length == 0) {
        snprintf(problem, size, "%.600s is empty: it must name the model's script", path);
        return 1;
    }
    snprintf(path, sizeof path, "%s/%s.py", folder, module);
    if (stat(path, &info) != 0 || !S_ISREG(info.st_mode)) {
        snprintf(problem, size, "the model's script %.600s (named by slavemodule.txt) is missing", path);
        return 1;
    }
    return 0;
}

/* The folder as pythonfmu should see it. pythonfmu hands the path to Python as
 * UTF-8 text, which Python encodes with the locale's encoding to open files:
 * under a C locale (a C host that embeds Python) a non-ASCII path then cannot
 * be opened. Such a folder is passed as /proc/self/fd/N instead, a descriptor of
 * it kept open for the rest of the process (Python keeps the path in sys.path),
 * one per folder. */
static const char *ascii_folder(const char *folder, char *alias, size_t size)
{
    const unsigned char *at = (const unsigned char *)folder;
    while (*at != '\0' && *at < 0x80)
        ++at;
    if (*at == '\0')
        return folder;
    static pthread_mutex_t lock = PTHREAD_MUTEX_INITIALIZER;
    static struct {
        char *folder;
        int fd;
    } kept[64];
    static size_t n_kept;
    int fd = -1;
    pthread_mutex_lock(&lock);
    for (size_t i = 0; i < n_kept && fd < 0; ++i)
        if (strcmp(kept[i].folder, folder) == 0)
            fd = kept[i].fd;
    if (fd < 0 && n_kept < sizeof kept / sizeof kept[0]) {
        fd = open(folder, O_RDONLY | O_DIRECTORY | O_CLOEXEC);
        char *copy = fd >= 0 ? strdup(folder) : NULL;
        if (copy != NULL) {
            kept[n_kept].folder = copy;
            kept[n_kept++].fd = fd;
        } else if (fd >= 0) {
            close(fd);
            fd = -1;
        }
    }
    pthread_mutex_unlock(&lock);
    if (fd < 0)
        return folder;
    snprintf(alias, size, "/proc/self/fd/%d", fd);
    return alias;
}

/* Why `guid` is not the GUID of the FMU whose resources are in `folder` (its modelDescription.xml,
 * beside the folder, says), or 0; a description that cannot be read is no reason. */
static int guid_problem(const char *folder, const char *guid, char *problem, size_t size)
{
    char path[4200], text[8192];
    snprintf(path, sizeof path, "%s/../modelDescription.xml", folder);
    FILE *file = fopen(path, "rb");
    if (file == NULL)
        return 0;
    size_t n = fread(text, 1, sizeof text - 1, file);
    fclose(file);
    text[n] = '\0';
    const char *root = strstr(text, "<fmiModelDescription");
    const char *at = root != NULL ? strstr(root, " guid=\"") : NULL;
    const char *end = at != NULL ? strchr(at + 7, '"') : NULL;
    if (end == NULL)
        return 0;
    at += 7;
    if (guid != NULL && strlen(guid) == (size_t)(end - at) && strncmp(guid, at, (size_t)(end - at)) == 0)
        return 0;
    snprintf(problem, size, "the GUID %.100s%s%s is not this FMU's, %.*s (from its modelDescription.xml): the "
             "host read another FMU's description, or the FMU was rebuilt since", guid != NULL ? "\"" : "",
             guid != NULL ? guid : "(NULL)", guid != NULL ? "\"" : "", (int)(end - at < 100 ? end - at : 100), at);
    return 1;
}

EXPORT fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String resources,
                                     const fmi2CallbackFunctions *callbacks, fmi2Boolean visible,
                                     fmi2Boolean logging_on)
{
    pthread_once(&model_loaded, load_model);
    if (load_problem[0] != '\0') {
        report(callbacks, name, "fmi2Instantiate: %s", load_problem);
        return NULL;
    }
    if (type != fmi2CoSimulation) {
        report(callbacks, name, "fmi2Instantiate: this FMU is for co-simulation only (fmi2CoSimulation); "
               "it has no model-exchange interface");
        return NULL;
    }
    char problem[1200];
    char *folder = resource_folder(resources, problem, sizeof problem);
    if (folder == NULL || resources_problem(folder, problem, sizeof problem)
        || guid_problem(folder, guid, problem, sizeof problem)) {
        report(callbacks, name, "fmi2Instantiate: %s", problem);
        free(folder);
        return NULL;
    }
    Instance *instance = calloc(1, sizeof *instance);
    if (instance == NULL) {
        free(folder);
        return NULL;
    }
    if (callbacks != NULL)
        memcpy(&instance->host, callbacks, sizeof *callbacks);
    /* The model's callbacks: the host's, but the logger is relay (the members are const). */
    fmi2CallbackFunctions inner_callbacks = {relay, instance->host.allocateMemory, instance->host.freeMemory,
                                             instance->host.stepFinished, instance};
    memcpy(&instance->model, &inner_callbacks, sizeof inner_callbacks);
    instance->name = strdup(name != NULL ? name : "");
    if (instance->name == NULL) {
        free(folder);
        free(instance);
        return NULL;
    }
    /* A plain path: pythonfmu takes what follows "file://" as it is (it decodes only %20). It
     * makes C++ strings of the name and GUID, which a NULL would abort: "" instead. */
    char alias[64];
    instance->guid = strdup(guid != NULL ? guid : "");
    instance->folder = strdup(ascii_folder(folder, alias, sizeof alias)); /* the alias is kept open */
    instance->visible = visible;
    instance->logging_on = logging_on;
    if (instance->guid != NULL && instance->folder != NULL)
        instance->inner = model.fmi2Instantiate(instance->name, type, instance->guid, instance->folder,
                                                &instance->model, visible, logging_on);
    if (instance->inner == NULL && instance->relayed == 0) /* else pythonfmu's message says why */
        report(callbacks, name, "fmi2Instantiate: the model could not be started from %.600s "
               "(pythonfmu's messages, when loggingOn is fmi2True, say why)", folder);
    free(folder);
    if (instance->inner == NULL || instance->name == NULL) {
        if (instance->inner != NULL)
            model.fmi2FreeInstance(instance->inner);
        free(instance->guid);
        free(instance->folder);
        free(instance->name);
        free(instance);
        return NULL;
    }
    open_short_way(instance);
    return instance;
}

EXPORT void fmi2FreeInstance(fmi2Component c)
{
    Instance *instance = (Instance *)c;
    if (instance == NULL)
        return;
    release_short_way(instance);
    /* After fmi2Fatal the model has released its side already: a second
     * release would be a double free, so what is left is leaked instead. */
    if (!instance->model_released && instance->inner != NULL)
        model.fmi2FreeInstance(instance->inner);
    free(instance->guid);
    free(instance->folder);
    free(instance->name);
    free(instance);
}

EXPORT fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String categories[])
{
    ENTER("fmi2SetDebugLogging")
    for (size_t i = 0; i < n; ++i)
        if (categories == NULL || categories[i] == NULL) {
            report(&instance->host, instance->name,
                   "fmi2SetDebugLogging: category %zu of %zu is NULL; nothing was changed", i + 1, n);
            return fmi2Error;
        }
    return settle(instance, "fmi2SetDebugLogging", model.fmi2SetDebugLogging(instance->inner, on, n, categories));
}

/* A call out of the order FMI 2.0 gives them, refused with `why` (1), or 0: pythonfmu would take
 * it, and start the model again mid-run or let the time go back. */
static int out_of_order(Instance *instance, const char *function, int allowed, const char *why)
{
    if (allowed)
        return 0;
    report(&instance->host, instance->name, "%s: %s; nothing was done", function, why);
    return 1;
}

#define NOT_AGAIN " (fmi2Reset starts it again)"

EXPORT fmi2Status fmi2Terminate(fmi2Component c)
{
    ENTER("fmi2Terminate")
    if (out_of_order(instance, "fmi2Terminate", instance->initialized && !instance->terminated,
                     instance->terminated ? "the instance is terminated already"
                                          : "the instance is not initialised: call fmi2ExitInitializationMode first"))
        return fmi2Error;
    fmi2Status status = settle(instance, "fmi2Terminate", model.fmi2Terminate(instance->inner));
    if (status <= fmi2Warning)
        instance->terminated = 1;
    return status;
}

/* The text of the pending Python exception, which is cleared; GIL held. */
static void describe_exception(char *text, size_t size)
{
    PyObject *type = NULL, *value = NULL, *traceback = NULL;
    py.Err_Fetch(&type, &value, &traceback);
    PyObject *string = value != NULL ? py.Object_Str(value) : NULL;
    const char *utf8 = string != NULL ? py.Unicode_AsUTF8AndSize(string, NULL) : NULL;
    snprintf(text, size, "%s", utf8 != NULL ? utf8 : "an exception without a message");
    PyObject *references[] = {type, value, traceback, string};
    RELEASE_ALL(references);
    py.Err_Clear();
}

static int refuses_after_terminate(Instance *instance, const char *function)
{
    if (!instance->terminated)
        return 0;
    report(&instance->host, instance->name,
           "%s after fmi2Terminate: only fmi2Reset or fmi2FreeInstance may follow", function);
    return 1;
}

/* function(t, h), arguments being {t, h} as Python floats: a new reference, or NULL with an exception set. */
static PyObject *call_step(PyObject *function, PyObject *const *arguments)
{
    return py.Object_Vectorcall != NULL ? py.Object_Vectorcall(function, arguments, 2, NULL)
                                        : py.Object_CallFunctionObjArgs(function, arguments[0], arguments[1], NULL);
}

/* h as a new reference to a float: the one of the last call when h is that size (bit for bit: a
 * step of -0.0 is told as such), as most steps are; NULL with an exception set. GIL held. */
static PyObject *step_size_locked(Instance *instance, double h)
{
    PyObject *size = instance->size;
    if (size == NULL || memcmp(&instance->size_value, &h, sizeof h) != 0) {
        size = py.Float_FromDouble(h);
        if (size == NULL)
            return NULL;
        if (instance->size != NULL)
            py.DecRef(instance->size);
        instance->size = size; /* floats are immutable: every step of this size may take it */
        instance->size_value = h;
    }
    py.IncRef(size);
    return size;
}

/* Whether the short way may take doStep(t, h) without the model's checks of the call. */
static int step_is_plain(const Instance *instance, double t, double h)
{
    double end = instance->end, tolerance = 1e-9 * (fabs(end) > 1.0 ? fabs(end) : 1.0);
    return instance->initialized && instance->span > 0.0 && h > 0.0 && h <= instance->span && t - t == 0.0
           && t >= end - tolerance && !(instance->sampled && t + h - end > instance->span);
}

EXPORT fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean no_set_prior)
{
    ENTER("fmi2DoStep")
    if (refuses_after_terminate(instance, "fmi2DoStep"))
        return fmi2Error;
    if (instance->do_step == NULL) {
        double end = instance->end, tolerance = 1e-9 * (fabs(end) > 1.0 ? fabs(end) : 1.0);
        if (instance->initialized && t < end - tolerance) {
            char at[40], size[40], last[40];
            report(&instance->host, instance->name,
                   "fmi2DoStep(t = %s, h = %s): the communication point goes back from t = %s, where "
                   "the last step ended; restore a saved FMU state (fmi2SetFMUstate) to go back",
                   c_number(t, at, sizeof at), c_number(h, size, sizeof size), c_number(end, last, sizeof last));
            return fmi2Error;
        }
        fmi2Status status = model.fmi2DoStep(instance->inner, t, h, no_set_prior);
        if (status == fmi2OK || status == fmi2Discard)
            instance->last_successful = status == fmi2OK ? t + h : t;
        if (status == fmi2OK)
            instance->end = t + h;
        /* The model discards only steps it refused (its message says why). */
        return status == fmi2Discard ? fmi2Error : settle(instance, "fmi2DoStep", status);
    }
    int gil = py.GILState_Ensure();
    PyObject *function = instance->step;
    if (!step_is_plain(instance, t, h)) {
        /* The model's own doStep checks the call again and says what is wrong. */
        push_time_locked(instance);
        function = instance->do_step;
    }
    PyObject *time = py.Float_FromDouble(t), *size = step_size_locked(instance, h);
    PyObject *arguments[] = {time, size};
    PyObject *result = time == NULL || size == NULL ? NULL : call_step(function, arguments);
    forget_last_numbers_locked(instance);
    /* For a step taken the adapter's step returns the numbers of its snapshot, a tuple (_entry_step:
     * with its list when pair, unchecked until here); for a step refused, False. */
    PyObject *snapshot = result;
    if (result != NULL && function == instance->step && instance->settle != NULL && TYPE_OF(result) == py.Tuple_Type) {
        snapshot = accepted_numbers(instance, result);
        if (snapshot == NULL) {
            /* Not finite, or not for this library to tell: the adapter checks and refuses it. */
            py.DecRef(result);
            result = call_step(instance->settle, arguments);
            snapshot = result != NULL && instance->pair && TYPE_OF(result) == py.Tuple_Type
                           ? py.Tuple_GetItem(result, 0) : result;
            if (snapshot == NULL)
                py.Err_Clear(); /* not a pair: the result says what happened */
        }
    }
    ptrdiff_t numbers = snapshot != NULL && snapshot != py.True && function == instance->step
                                && instance->output_slots != NULL
                            ? py.Tuple_Size(snapshot) : 0;
    if (numbers > 0) {
        py.IncRef(snapshot);
        instance->last_numbers = snapshot;
        instance->n_last_numbers = numbers;
    } else if (numbers < 0) {
        py.Err_Clear(); /* not a tuple */
    }
    int taken = result == NULL ? -1 : numbers > 0 || result == py.True ? 1 : py.Object_IsTrue(result);
    char problem[1024];
    problem[0] = '\0';
    if (taken < 0)
        describe_exception(problem, sizeof problem);
    PyObject *references[] = {time, size, result};
    RELEASE_ALL(references);
    if (taken != 1)
        pass_on_errors_locked(instance);
    int messages = py.List_Size(instance->log_queue) > 0;
    py.GILState_Release(gil);
    /* pythonfmu passes the log on after each of its calls: an empty fmi2SetReal does it now. */
    if (messages)
        model.fmi2SetReal(instance->inner, NULL, 0, NULL);
    if (taken < 0) {
        char at[40], size[40];
        instance->failed_in = "fmi2DoStep";
        report(&instance->host, instance->name,
               "fmi2DoStep(t = %s, h = %s) failed: %s; this instance cannot go on: "
               "reset it (fmi2Reset) or free it (fmi2FreeInstance)", c_number(t, at, sizeof at),
               c_number(h, size, sizeof size), problem);
        return fmi2Error;
    }
    if (taken)
        instance->end = t + h;
    instance->last_successful = taken ? t + h : t;
    return taken ? fmi2OK : fmi2Error;
}

/* A call that gives n > 0 values with no vector of references or of values: refused, nothing set. */
static int report_null_arrays(Instance *instance, const char *function, const fmi2ValueReference vr[], size_t n)
{
    report(&instance->host, instance->name, "%s: n = %zu but the %s is NULL; nothing was %s", function, n,
           vr == NULL ? "vector of value references" : "vector of values",
           strncmp(function, "fmi2Get", 7) == 0 ? "read" : "set");
    return 1;
}

/* The check itself, inline in the calls of every step. */
static inline int refuses_null_arrays(Instance *instance, const char *function, const fmi2ValueReference vr[],
                                      size_t n, const void *values)
{
    return n != 0 && (vr == NULL || values == NULL) && report_null_arrays(instance, function, vr, n);
}

static int refuses_null_values(Instance *instance, const char *function, const fmi2ValueReference vr[], size_t n,
                                  const void *values, const fmi2String *strings)
{
    if (refuses_null_arrays(instance, function, vr, n, values))
        return 1;
    for (size_t i = 0; strings != NULL && i < n; ++i)
        if (strings[i] == NULL) {
            report(&instance->host, instance->name, "%s: the value for value reference %u is NULL; nothing was set",
                   function, (unsigned)vr[i]);
            return 1;
        }
    return 0;
}

/* A value reference of no Real variable (or, to set, of an output), named with a message before
 * anything is read or set: pythonfmu would raise, which makes the instance unusable. 1 if so. */
static int refuses_real_references(Instance *instance, const char *function, const fmi2ValueReference vr[],
                                   size_t n, int setting)
{
    /* First the plain check, with nothing in the loop that could change what it reads (every
     * settable name is a Real's). */
    PyObject *const *names = setting ? instance->settable_names : instance->real_names;
    size_t known = instance->n_names, i = 0;
    while (i < n && vr[i] < known && names[vr[i]] != NULL)
        ++i;
    if (i == n)
        return 0;
    for (size_t i = 0; i < n; ++i) {
        const char *verb = setting ? "set" : "read";
        if (vr[i] >= instance->n_names || instance->real_names[vr[i]] == NULL) {
            report(&instance->host, instance->name, "%s: no Real variable has value reference %u (this FMU's "
                   "value references are 0 to %zu); nothing was %s", function, (unsigned)vr[i],
                   instance->n_names - 1, verb);
            return 1;
        }
        if (setting && instance->settable_names[vr[i]] == NULL) {
            const char *name = py.Unicode_AsUTF8AndSize(instance->real_names[vr[i]], NULL);
            report(&instance->host, instance->name, "%s: %s (value reference %u) is an output: it cannot be set; "
                   "nothing was set", function, name != NULL ? name : "the variable", (unsigned)vr[i]);
            py.Err_Clear();
            return 1;
        }
    }
    return 0;
}

/* fmi2GetReal the way most calls go: every vr[i] an output of the step just taken, a float in its
 * snapshot, where the layout is known. Read without the GIL: the tuple is this instance's (a strong
 * reference, changed only by calls on this instance, which a host makes one at a time), and neither
 * it nor its floats ever change. 1 when all n values are read, else 0 (the caller's way reads them
 * all again, or reports what is wrong). */
static int snapshot_outputs(const Instance *instance, const fmi2ValueReference vr[], size_t n, fmi2Real value[])
{
    if (layout_known != 1 || instance->last_numbers == NULL)
        return 0;
    const TupleView *numbers = (const TupleView *)instance->last_numbers;
    const long *slots = instance->output_slots;
    PyObject *const *names = instance->real_names;
    size_t known = instance->n_names;
    ptrdiff_t count = instance->n_last_numbers;
    const void *float_type = py.Float_Type;
    for (size_t i = 0; i < n; ++i) {
        if (vr[i] >= known || names[vr[i]] == NULL)
            return 0;
        long slot = slots[vr[i]];
        if (slot < 0 || slot >= count || TYPE_OF(numbers->items[slot]) != float_type)
            return 0;
        value[i] = ((const FloatView *)numbers->items[slot])->value;
    }
    return 1;
}

EXPORT fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real value[])
{
    ENTER("fmi2GetReal")
    if (refuses_null_arrays(instance, "fmi2GetReal", vr, n, value))
        return fmi2Error;
    if (instance->real_names != NULL) {
        if (snapshot_outputs(instance, vr, n, value))
            return fmi2OK;
        int gil = py.GILState_Ensure();
        if (refuses_real_references(instance, "fmi2GetReal", vr, n, 0)) {
            py.GILState_Release(gil);
            return fmi2Error;
        }
        size_t i = 0;
        for (; i < n; ++i) {
            /* Every vr[i] names a Real (refuses_real_references): no bounds to check again here. */
            long slot = instance->last_numbers != NULL ? instance->output_slots[vr[i]] : -1;
            if (slot >= 0 && slot < instance->n_last_numbers) {
                /* An output of the step just taken: what the core holds, as the adapter read it. */
                PyObject *number = layout_known == 1 ? ((const TupleView *)instance->last_numbers)->items[slot]
                                                     : py.Tuple_GetItem(instance->last_numbers, slot);
                double x = number != NULL && layout_known == 1 && TYPE_OF(number) == py.Float_Type
                               ? ((const FloatView *)number)->value : py.Float_AsDouble(number);
                if (x == -1.0 && py.Err_Occurred() != NULL)
                    break;
                value[i] = x;
                continue;
            }
            PyObject *item = py.Object_GetAttr(instance->core, instance->real_names[vr[i]]);
            if (item == NULL)
                break;
            double x = py.Float_AsDouble(item);
            py.DecRef(item);
            if (x == -1.0 && py.Err_Occurred() != NULL)
                break;
            value[i] = x;
        }
        if (i < n)
            py.Err_Clear(); /* pythonfmu's way below reports the problem */
        py.GILState_Release(gil);
        if (i == n)
            return fmi2OK;
    }
    return settle(instance, "fmi2GetReal", model.fmi2GetReal(instance->inner, vr, n, value));
}

/* After initialisation a parameter cannot change (FMI 2.0: variability fixed). The
 * model refuses it too, but by an exception, which pythonfmu makes fmi2Fatal: refused
 * here, the call is an fmi2Error that leaves the instance as it was. */
static int refuses_parameter(Instance *instance, const char *function, const fmi2ValueReference vr[], size_t n)
{
    if (!instance->initialized || instance->parameter_names == NULL)
        return 0;
    /* A plain pass first, as in refuses_real_references. */
    char *const *parameters = instance->parameter_names;
    size_t count = instance->n_parameters, plain = 0;
    while (plain < n && (vr[plain] >= count || parameters[vr[plain]] == NULL))
        ++plain;
    if (plain == n)
        return 0;
    for (size_t i = 0; i < n; ++i) {
        const char *name = vr[i] < instance->n_parameters ? instance->parameter_names[vr[i]] : NULL;
        if (name != NULL) {
            report(&instance->host, instance->name,
                   "%s: %s is a parameter (variability fixed): it cannot change after "
                   "fmi2ExitInitializationMode; nothing was set", function, name);
            return 1;
        }
    }
    return 0;
}

EXPORT fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real value[])
{
    ENTER("fmi2SetReal")
    if (refuses_after_terminate(instance, "fmi2SetReal") || refuses_null_arrays(instance, "fmi2SetReal", vr, n, value)
        || refuses_parameter(instance, "fmi2SetReal", vr, n))
        return fmi2Error;
    if (instance->settable_names != NULL) {
        int gil = py.GILState_Ensure();
        if (refuses_real_references(instance, "fmi2SetReal", vr, n, 1)) {
            py.GILState_Release(gil);
            return fmi2Error;
        }
        size_t i = 0;
        /* The names are interned str (names_of): a core without a __setattr__ of its own takes the
         * generic store at once, as PyObject_SetAttr would after checking the name again. */
        int (*store)(PyObject *, PyObject *, PyObject *) = instance->generic_store ? py.Object_GenericSetAttr
                                                                                   : py.Object_SetAttr;
        PyObject *core = instance->core, *const *names = instance->settable_names;
        for (; i < n; ++i) {
            /* Every vr[i] names a settable Real (refuses_real_references). */
            PyObject *item = py.Float_FromDouble(value[i]);
            int failed = item == NULL || store(core, names[vr[i]], item) != 0;
            if (item != NULL)
                py.DecRef(item);
            if (failed)
                break;
        }
        if (i < n)
            py.Err_Clear(); /* pythonfmu's way below sets them all again, or reports the problem */
        py.GILState_Release(gil);
        if (i == n)
            return fmi2OK;
    }
    return settle(instance, "fmi2SetReal", model.fmi2SetReal(instance->inner, vr, n, value));
}

EXPORT fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tolerance_defined, fmi2Real tolerance,
                                      fmi2Real start, fmi2Boolean stop_defined, fmi2Real stop)
{
    ENTER("fmi2SetupExperiment")
    if (out_of_order(instance, "fmi2SetupExperiment", !instance->initialized && !instance->entered,
                     "it must come before fmi2EnterInitializationMode" NOT_AGAIN))
        return fmi2Error;
    instance->last_successful = instance->end = start;
    return settle(instance, "fmi2SetupExperiment",
                  model.fmi2SetupExperiment(instance->inner, tolerance_defined, tolerance, start, stop_defined,
                                            stop));
}

EXPORT fmi2Status fmi2EnterInitializationMode(fmi2Component c)
{
    ENTER("fmi2EnterInitializationMode")
    if (out_of_order(instance, "fmi2EnterInitializationMode", !instance->initialized && !instance->entered,
                     instance->entered ? "the instance is in initialization mode already"
                                       : "the instance is initialised already" NOT_AGAIN))
        return fmi2Error;
    fmi2Status status = settle(instance, "fmi2EnterInitializationMode",
                               model.fmi2EnterInitializationMode(instance->inner));
    instance->entered = status <= fmi2Warning;
    return status;
}

EXPORT fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    ENTER("fmi2ExitInitializationMode")
    if (out_of_order(instance, "fmi2ExitInitializationMode", instance->entered,
                     "call fmi2EnterInitializationMode first"))
        return fmi2Error;
    instance->entered = 0;
    fmi2Status status = settle(instance, "fmi2ExitInitializationMode", model.fmi2ExitInitializationMode(instance->inner));
    instance->initialized = status <= fmi2Warning;
    if (instance->initialized)
        mirror(instance);
    return status;
}

/* `strings`: the values when they are strings (each checked for NULL), else NULL. */
#define DEFINE_SETTER(name, type, strings)                                                                 \
    EXPORT fmi2Status name(fmi2Component c, const fmi2ValueReference vr[], size_t n, const type value[])  \
    {                                                                                                      \
        ENTER(#name)                                                                                       \
        if (refuses_after_terminate(instance, #name)                                                      \
            || refuses_null_values(instance, #name, vr, n, value, strings)                                 \
            || refuses_parameter(instance, #name, vr, n))                                                  \
            return fmi2Error;                                                                              \
        return settle(instance, #name, model.name(instance->inner, vr, n, value));                         \
    }
DEFINE_SETTER(fmi2SetInteger, fmi2Integer, NULL)
DEFINE_SETTER(fmi2SetBoolean, fmi2Boolean, NULL)
DEFINE_SETTER(fmi2SetString, fmi2String, value)

/* After fmi2Reset: the instance as instantiated, not initialised, no step taken. */
static void forget_the_run(Instance *instance)
{
    instance->last_successful = instance->end = 0.0;
    instance->initialized = instance->terminated = instance->entered = 0;
    instance->span = 0.0;
}

/* fmi2Reset of an instance that failed (FMI 2.0.5 allows it after fmi2Error, as the native FMUs
 * take it): the model's side, which pythonfmu may have released already, is started again, as
 * fmi2Instantiate started it; what the host sees is an instance as it was instantiated. */
static fmi2Status restart(Instance *instance)
{
    release_short_way(instance);
    if (!instance->model_released && instance->inner != NULL)
        model.fmi2FreeInstance(instance->inner);
    instance->model_released = 1; /* nothing of the model's to free until it is started again */
    instance->inner = model.fmi2Instantiate(instance->name, fmi2CoSimulation, instance->guid, instance->folder,
                                            &instance->model, instance->visible, instance->logging_on);
    if (instance->inner == NULL) {
        report(&instance->host, instance->name, "fmi2Reset: the model could not be started again after it "
               "failed in %s; only fmi2FreeInstance may follow", instance->failed_in);
        return fmi2Error;
    }
    instance->model_released = 0;
    instance->failed_in = NULL;
    open_short_way(instance);
    return fmi2OK;
}

EXPORT fmi2Status fmi2Reset(fmi2Component c)
{
    Instance *instance = (Instance *)c;
    if (instance == NULL)
        return fmi2Error;
    if (instance->failed_in != NULL) {
        fmi2Status status = restart(instance);
        if (status == fmi2OK)
            forget_the_run(instance);
        return status;
    }
    /* pythonfmu makes a new Python slave: the short way leads to it afterwards. */
    release_short_way(instance);
    fmi2Status status = settle(instance, "fmi2Reset", model.fmi2Reset(instance->inner));
    if (status == fmi2OK)
        open_short_way(instance);
    forget_the_run(instance);
    return status;
}

EXPORT fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *state)
{
    ENTER("fmi2GetFMUstate")
    if (state == NULL) {
        report(&instance->host, instance->name, "fmi2GetFMUstate: the state pointer is NULL; nothing was saved");
        return fmi2Error;
    }
    if (instance->slave != NULL) {
        int gil = py.GILState_Ensure();
        push_time_locked(instance);
        py.GILState_Release(gil);
    }
    return settle(instance, "fmi2GetFMUstate", model.fmi2GetFMUstate(instance->inner, state));
}

/* Ask the slave's `method` about `argument` (a new reference, which is released):
 * 1 with the reason in `problem` when it says the state is not one of this model. */
static int state_refused(Instance *instance, const char *method, PyObject *argument, char *problem, size_t size)
{
    PyObject *name = py.Unicode_FromString(method);
    PyObject *answer = name != NULL && argument != NULL
                           ? py.Object_CallMethodObjArgs(instance->slave, name, argument, NULL) : NULL;
    const char *text = answer != NULL && answer != py.None ? py.Unicode_AsUTF8AndSize(answer, NULL) : NULL;
    int refused = answer == NULL || answer != py.None;
    if (answer == NULL)
        describe_exception(problem, size);
    else
        snprintf(problem, size, "%s", text != NULL ? text : "the state is not one of this model");
    PyObject *references[] = {name, answer, argument};
    RELEASE_ALL(references);
    py.Err_Clear();
    return refused;
}

EXPORT fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate state)
{
    ENTER("fmi2SetFMUstate")
    if (state == NULL) {
        report(&instance->host, instance->name, "fmi2SetFMUstate: the state is NULL; nothing was changed");
        return fmi2Error;
    }
    if (instance->slave != NULL) {
        char problem[1200];
        int gil = py.GILState_Ensure();
        py.IncRef((PyObject *)state); /* pythonfmu's state is the Python object itself */
        int refused = state_refused(instance, "_state_problem", (PyObject *)state, problem, sizeof problem);
        py.GILState_Release(gil);
        if (refused) {
            report(&instance->host, instance->name, "fmi2SetFMUstate: %s; nothing was changed", problem);
            return fmi2Error;
        }
    }
    fmi2Status status = settle(instance, "fmi2SetFMUstate", model.fmi2SetFMUstate(instance->inner, state));
    if (status <= fmi2Warning)
        mirror(instance);
    if (instance->initialized)
        instance->entered = 0;
    return status;
}

EXPORT fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte bytes[], size_t size, fmi2FMUstate *state)
{
    ENTER("fmi2DeSerializeFMUstate")
    if (bytes == NULL || state == NULL) {
        report(&instance->host, instance->name, "fmi2DeSerializeFMUstate: %s is NULL",
               bytes == NULL ? "the byte vector" : "the state pointer");
        return fmi2Error;
    }
    if (instance->slave != NULL) {
        char problem[1200];
        int gil = py.GILState_Ensure();
        PyObject *data = py.Bytes_FromStringAndSize(bytes, (ptrdiff_t)size);
        int refused = state_refused(instance, "_serialized_state_problem", data, problem, sizeof problem);
        py.GILState_Release(gil);
        if (refused) {
            report(&instance->host, instance->name, "fmi2DeSerializeFMUstate: %s", problem);
            return fmi2Error;
        }
    }
    return settle(instance, "fmi2DeSerializeFMUstate",
                  model.fmi2DeSerializeFMUstate(instance->inner, bytes, size, state));
}

/* FMI 2.0: a NULL state is ignored, and the state pointer is NULL afterwards. */
EXPORT fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *state)
{
    ENTER("fmi2FreeFMUstate")
    if (state == NULL) {
        report(&instance->host, instance->name, "fmi2FreeFMUstate: the state pointer is NULL; nothing was freed");
        return fmi2Error;
    }
    if (*state == NULL)
        return fmi2OK;
    fmi2Status status = settle(instance, "fmi2FreeFMUstate", model.fmi2FreeFMUstate(instance->inner, state));
    if (status <= fmi2Warning)
        *state = NULL;
    return status;
}

EXPORT fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate state, size_t *size)
{
    ENTER("fmi2SerializedFMUstateSize")
    if (state == NULL || size == NULL) {
        report(&instance->host, instance->name, "fmi2SerializedFMUstateSize: %s is NULL",
               state == NULL ? "the state" : "the size pointer");
        return fmi2Error;
    }
    return settle(instance, "fmi2SerializedFMUstateSize", model.fmi2SerializedFMUstateSize(instance->inner, state, size));
}

EXPORT fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate state, fmi2Byte bytes[], size_t size)
{
    ENTER("fmi2SerializeFMUstate")
    if (state == NULL || bytes == NULL) {
        report(&instance->host, instance->name, "fmi2SerializeFMUstate: %s is NULL; nothing was written",
               state == NULL ? "the state" : "the byte vector");
        return fmi2Error;
    }
    size_t needed = 0;
    fmi2Status status = settle(instance, "fmi2SerializeFMUstate",
                               model.fmi2SerializedFMUstateSize(instance->inner, state, &needed));
    if (status > fmi2Warning)
        return status;
    if (size < needed) {
        report(&instance->host, instance->name, "fmi2SerializeFMUstate: the buffer has %zu bytes; the state "
               "needs %zu (fmi2SerializedFMUstateSize); nothing was written", size, needed);
        return fmi2Error;
    }
    return settle(instance, "fmi2SerializeFMUstate", model.fmi2SerializeFMUstate(instance->inner, state, bytes, size));
}

EXPORT fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind kind, fmi2Real *value)
{
    ENTER("fmi2GetRealStatus")
    if (value == NULL) {
        report(&instance->host, instance->name, "fmi2GetRealStatus: the value pointer is NULL");
        return fmi2Error;
    }
    if (kind == fmi2LastSuccessfulTime) {
        *value = instance->last_successful;
        return fmi2OK;
    }
    return settle(instance, "fmi2GetRealStatus", model.fmi2GetRealStatus(instance->inner, kind, value));
}

EXPORT fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind kind, fmi2Boolean *value)
{
    ENTER("fmi2GetBooleanStatus")
    if (value == NULL) {
        report(&instance->host, instance->name, "fmi2GetBooleanStatus: the value pointer is NULL");
        return fmi2Error;
    }
    if (kind == fmi2Terminated) {
        *value = 0;
        return fmi2OK;
    }
    return settle(instance, "fmi2GetBooleanStatus", model.fmi2GetBooleanStatus(instance->inner, kind, value));
}
