/*
 * status_guard.c: the FMI 2.0 entry points of an eps-cosim pythonfmu FMU on Linux.
 *
 * The model runs in pythonfmu's own library, shipped beside this one as
 * binaries/linux64/<model>.pythonfmu.so; every call is passed to it, so the FMU
 * steps pythonfmu's way. This library only (docs/pythonfmu-fmus.md):
 *   - translates statuses: a refused step (fmi2Discard) and a call the model
 *     refused with an error-level message are fmi2Error; a Python failure
 *     (fmi2Fatal, after which pythonfmu has released its side) is fmi2Error too,
 *     every later call is refused until fmi2Reset starts the model again;
 *   - refuses what pythonfmu would crash on: a resource URI that is not a local
 *     file URI, a missing slave script, another FMU's GUID, model exchange, NULL
 *     pointers;
 *   - passes the model's error messages to the host's logger whatever loggingOn
 *     says (pythonfmu drops every message when it is off);
 *   - keeps one Python thread state per host thread (PyGILState_Ensure, then
 *     PyEval_SaveThread, once), so that pythonfmu's Ensure/Release pairs do not
 *     make and free one on every call in a host with no Python of its own;
 *   - keeps freed instances with their model and resets one for a later
 *     fmi2Instantiate of the same FMU (pythonfmu leaks at each instantiation of
 *     its own, not at a reset: docs/faults.md);
 *   - tells a host without a suitable Python which one to load and how, before
 *     pythonfmu's library (which needs it) is loaded.
 * It uses only the public Python C API, found in the process at run time as
 * pythonfmu's library finds it. FMI types come from the standard's headers.
 */

#define _GNU_SOURCE /* dladdr, O_DIRECTORY, O_CLOEXEC */

#include <dlfcn.h>
#include <errno.h>
#include <fcntl.h>
#include <pthread.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <unistd.h>

#include "fmi2Functions.h"

#define EXPORT __attribute__((visibility("default")))

/* The functions passed through unchanged but for the statuses: X(name, parameters, arguments). */
#define PASSED_FUNCTIONS(X)                                                                                \
    X(fmi2Terminate, (fmi2Component c), (inner))                                                           \
    X(fmi2EnterInitializationMode, (fmi2Component c), (inner))                                             \
    X(fmi2ExitInitializationMode, (fmi2Component c), (inner))                                              \
    X(fmi2GetInteger, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]),         \
      (inner, vr, n, v))                                                                                   \
    X(fmi2GetBoolean, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]),         \
      (inner, vr, n, v))                                                                                   \
    X(fmi2GetString, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]),           \
      (inner, vr, n, v))                                                                                   \
    X(fmi2GetIntegerStatus, (fmi2Component c, const fmi2StatusKind s, fmi2Integer *v), (inner, s, v))      \
    X(fmi2GetStringStatus, (fmi2Component c, const fmi2StatusKind s, fmi2String *v), (inner, s, v))

/* The others this library calls in the model. */
#define CALLED_FUNCTIONS(X)                                                                                \
    X(fmi2SetDebugLogging, (fmi2Component, fmi2Boolean, size_t, const fmi2String[]))                       \
    X(fmi2SetupExperiment, (fmi2Component, fmi2Boolean, fmi2Real, fmi2Real, fmi2Boolean, fmi2Real))        \
    X(fmi2GetReal, (fmi2Component, const fmi2ValueReference[], size_t, fmi2Real[]))                        \
    X(fmi2SetReal, (fmi2Component, const fmi2ValueReference[], size_t, const fmi2Real[]))                  \
    X(fmi2SetInteger, (fmi2Component, const fmi2ValueReference[], size_t, const fmi2Integer[]))            \
    X(fmi2SetBoolean, (fmi2Component, const fmi2ValueReference[], size_t, const fmi2Boolean[]))            \
    X(fmi2SetString, (fmi2Component, const fmi2ValueReference[], size_t, const fmi2String[]))              \
    X(fmi2DoStep, (fmi2Component, fmi2Real, fmi2Real, fmi2Boolean))                                        \
    X(fmi2Reset, (fmi2Component))                                                                          \
    X(fmi2GetFMUstate, (fmi2Component, fmi2FMUstate *))                                                    \
    X(fmi2SetFMUstate, (fmi2Component, fmi2FMUstate))                                                      \
    X(fmi2FreeFMUstate, (fmi2Component, fmi2FMUstate *))                                                   \
    X(fmi2SerializedFMUstateSize, (fmi2Component, fmi2FMUstate, size_t *))                                 \
    X(fmi2SerializeFMUstate, (fmi2Component, fmi2FMUstate, fmi2Byte[], size_t))                            \
    X(fmi2DeSerializeFMUstate, (fmi2Component, const fmi2Byte[], size_t, fmi2FMUstate *))                  \
    X(fmi2GetRealStatus, (fmi2Component, const fmi2StatusKind, fmi2Real *))                                \
    X(fmi2GetBooleanStatus, (fmi2Component, const fmi2StatusKind, fmi2Boolean *))

/* What these FMUs do not offer, as their modelDescription.xml says: refused with a message. */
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

static struct {
#define MEMBER(name, params, args) fmi2Status(*name) params;
    PASSED_FUNCTIONS(MEMBER)
#undef MEMBER
#define MEMBER(name, params) fmi2Status(*name) params;
    CALLED_FUNCTIONS(MEMBER)
#undef MEMBER
    fmi2Component (*fmi2Instantiate)(fmi2String, fmi2Type, fmi2String, fmi2String,
                                     const fmi2CallbackFunctions *, fmi2Boolean, fmi2Boolean);
    void (*fmi2FreeInstance)(fmi2Component);
} model;

/* The few functions of Python's public C API this library calls. */
typedef struct PyObject PyObject;
static struct {
    int (*IsInitialized)(void);
    void *(*GetThisThreadState)(void);
    int (*Ensure)(void);
    void (*Release)(int);
    void *(*SaveThread)(void);
    const char *(*AsUTF8)(PyObject *, ptrdiff_t *);
    void (*ClearError)(void);
} py;

typedef struct {
    fmi2Component inner;
    fmi2CallbackFunctions host;  /* the host's callbacks */
    fmi2CallbackFunctions model; /* the model's: the host's, but the logger is relay */
    char *name, *guid, *folder;  /* as instantiated, to start the model again at fmi2Reset after a failure */
    fmi2Boolean visible;
    fmi2Boolean logging_on;     /* the host's wish: the model always logs, relay filters */
    const char *failed_in;      /* set when the model failed (fmi2Fatal): it has released its side */
    unsigned long relayed;      /* messages of the model passed on */
    unsigned long errors;       /* of them, error-level ones */
    double last_successful;     /* fmi2LastSuccessfulTime */
} Instance;

/* Every instance fmi2Instantiate returned and fmi2FreeInstance has not freed: a call on any other
 * pointer (freed, freed twice) is fmi2Error, quietly (a freed instance has no logger). */
static pthread_mutex_t live_lock = PTHREAD_MUTEX_INITIALIZER;
static Instance **live_instances;
static size_t n_live, live_capacity;

static Instance *live(fmi2Component c)
{
    Instance *found = NULL;
    if (c == NULL)
        return NULL;
    pthread_mutex_lock(&live_lock);
    for (size_t i = n_live; i-- > 0;)
        if (live_instances[i] == (Instance *)c) {
            found = live_instances[i];
            break;
        }
    pthread_mutex_unlock(&live_lock);
    return found;
}

/* Add (add = 1) or remove `instance`: 0 if done, 1 if out of memory (adding) or not live (removing). */
static int register_instance(Instance *instance, int add)
{
    int failed = 1;
    pthread_mutex_lock(&live_lock);
    if (add && n_live == live_capacity) {
        size_t capacity = live_capacity ? 2 * live_capacity : 16;
        Instance **grown = realloc(live_instances, capacity * sizeof *grown);
        if (grown != NULL) {
            live_instances = grown;
            live_capacity = capacity;
        }
    }
    if (add && n_live < live_capacity) {
        live_instances[n_live++] = instance;
        failed = 0;
    }
    for (size_t i = 0; !add && i < n_live; ++i)
        if (live_instances[i] == instance) {
            live_instances[i] = live_instances[--n_live];
            failed = 0;
            break;
        }
    pthread_mutex_unlock(&live_lock);
    return failed;
}

/* Instances the host freed, kept with their model for a later fmi2Instantiate of the same GUID, folder
 * and visibility (under any name), which then resets the model (fmi2Reset: the state after
 * fmi2Instantiate, FMI 2.0 says) instead of instantiating pythonfmu's side again. (pythonfmu keeps the
 * name it was instantiated with, for its logger and the slave object's unused instance_name: relay
 * gives the host's logger the instance's current name instead.) pythonfmu 0.7.0 leaks about 2.7 kB at
 * each instantiation of its own (its findClass, docs/faults.md), nothing at a reset. At most
 * MAX_IDLE are kept, the newest: the oldest beyond is freed. This library stays loaded once loaded
 * (linked with -z nodelete, as pythonfmu's library stays), so they stay reachable. Under live_lock. */
#define MAX_IDLE 8
static Instance *idle_instances[MAX_IDLE];
static size_t n_idle;

/* Keep the freed `instance` (its model healthy) idle: the instance it pushes out, to free, or NULL. */
static Instance *keep_idle(Instance *instance)
{
    /* An idle model logs nothing the host should see (a freed instance has no logger). */
    memset(&instance->host, 0, sizeof instance->host);
    Instance *out = NULL;
    pthread_mutex_lock(&live_lock);
    if (n_idle == MAX_IDLE) {
        out = idle_instances[0];
        memmove(idle_instances, idle_instances + 1, (MAX_IDLE - 1) * sizeof *idle_instances);
        --n_idle;
    }
    idle_instances[n_idle++] = instance;
    pthread_mutex_unlock(&live_lock);
    return out;
}

/* The newest idle instance made with these arguments (taken out of the idle ones), or NULL. */
static Instance *take_idle(const char *guid, const char *folder, fmi2Boolean visible)
{
    Instance *found = NULL;
    pthread_mutex_lock(&live_lock);
    for (size_t i = n_idle; i-- > 0;) {
        Instance *idle = idle_instances[i];
        if (idle->visible == visible && strcmp(idle->guid, guid) == 0 && strcmp(idle->folder, folder) == 0) {
            found = idle;
            memmove(idle_instances + i, idle_instances + i + 1, (n_idle - i - 1) * sizeof *idle_instances);
            --n_idle;
            break;
        }
    }
    pthread_mutex_unlock(&live_lock);
    return found;
}

/* What the build's Python was (cosim/building/pythonfmu.py defines them): named when the process
 * has no Python, or too old a one. */
#ifndef EPS_PYTHON_MINIMUM
#define EPS_PYTHON_MINIMUM "3.10"
#endif
#ifndef EPS_PYTHON_BUILT
#define EPS_PYTHON_BUILT EPS_PYTHON_MINIMUM
#endif
#ifndef EPS_PYTHON_LIBRARY
#define EPS_PYTHON_LIBRARY "libpython" EPS_PYTHON_BUILT ".so.1.0"
#endif
#ifndef EPS_PYTHON_PATH /* the library on the build machine, or "" */
#define EPS_PYTHON_PATH ""
#endif

static pthread_mutex_t load_lock = PTHREAD_MUTEX_INITIALIZER;
static int model_loaded; /* under load_lock */

/* What a host without a suitable Python must do, after `what` (the process's Python, or none). */
static void python_problem(char *problem, size_t size, const char *what)
{
    snprintf(problem, size, "%s; this FMU runs its model in Python %s or later (it was built with Python %s, "
             "whose library is %s): load that library with its symbols global before the FMU's, e.g. start the "
             "host with LD_PRELOAD=%s, or dlopen it with RTLD_GLOBAL, and set PYTHONHOME to that Python's "
             "installation (numpy and pythonfmu are not needed, the FMU brings its modules); the native FMUs "
             "(eps-cosim build --native) need no Python", what, EPS_PYTHON_MINIMUM, EPS_PYTHON_BUILT,
             EPS_PYTHON_LIBRARY, EPS_PYTHON_PATH[0] != '\0' ? EPS_PYTHON_PATH : EPS_PYTHON_LIBRARY);
}

/* Find the Python C API in the process, then load pythonfmu's library (it needs that API: without it
 * dlopen would fail on an undefined Py... symbol): 1 when loaded, else 0 with the reason in `problem`. */
static int try_load_model(char *problem, size_t size)
{
    /* pythonfmu's library finds the Python C API in the process: so does this one. */
    const char *(*version)(void) = (const char *(*)(void))dlsym(RTLD_DEFAULT, "Py_GetVersion");
    *(void **)&py.IsInitialized = dlsym(RTLD_DEFAULT, "Py_IsInitialized");
    if (version == NULL || py.IsInitialized == NULL) {
        python_problem(problem, size, "there is no Python in this process (no Py_IsInitialized among its global "
                       "symbols)");
        return 0;
    }
    int major = 0, minor = 0, needed_major = 0, needed_minor = 0;
    sscanf(EPS_PYTHON_MINIMUM, "%d.%d", &needed_major, &needed_minor);
    if (sscanf(version(), "%d.%d", &major, &minor) == 2
        && (major != needed_major || minor < needed_minor)) {
        char what[128];
        snprintf(what, sizeof what, "the Python in this process is %d.%d", major, minor);
        python_problem(problem, size, what);
        return 0;
    }
    *(void **)&py.GetThisThreadState = dlsym(RTLD_DEFAULT, "PyGILState_GetThisThreadState");
    *(void **)&py.Ensure = dlsym(RTLD_DEFAULT, "PyGILState_Ensure");
    *(void **)&py.Release = dlsym(RTLD_DEFAULT, "PyGILState_Release");
    *(void **)&py.SaveThread = dlsym(RTLD_DEFAULT, "PyEval_SaveThread");
    *(void **)&py.AsUTF8 = dlsym(RTLD_DEFAULT, "PyUnicode_AsUTF8AndSize");
    *(void **)&py.ClearError = dlsym(RTLD_DEFAULT, "PyErr_Clear");
    if (!py.GetThisThreadState || !py.Ensure || !py.Release || !py.SaveThread || !py.AsUTF8 || !py.ClearError) {
        snprintf(problem, size, "the Python in this process lacks a function of its C API that this FMU needs");
        return 0;
    }
    Dl_info self;
    if (dladdr((void *)&try_load_model, &self) == 0 || self.dli_fname == NULL) {
        snprintf(problem, size, "cannot find the path of the FMU's own library");
        return 0;
    }
    char path[1024];
    size_t length = strlen(self.dli_fname);
    if (length < 3 || strcmp(self.dli_fname + length - 3, ".so") != 0 || length + 16 > sizeof path) {
        snprintf(problem, size, "unexpected library path %s", self.dli_fname);
        return 0;
    }
    snprintf(path, sizeof path, "%.*s.pythonfmu.so", (int)(length - 3), self.dli_fname);
    void *library = dlopen(path, RTLD_NOW | RTLD_LOCAL); /* kept loaded: the host may load us again */
    if (library == NULL) {
        snprintf(problem, size, "cannot load the model library: %s", dlerror());
        return 0;
    }
    int found = 1;
#define RESOLVE(name, ...)                                                                                 \
    if ((*(void **)&model.name = dlsym(library, #name)) == NULL && found) {                                \
        snprintf(problem, size, "%s has no function %s", path, #name);                                     \
        found = 0;                                                                                         \
    }
    PASSED_FUNCTIONS(RESOLVE)
    CALLED_FUNCTIONS(RESOLVE)
    RESOLVE(fmi2Instantiate)
    RESOLVE(fmi2FreeInstance)
#undef RESOLVE
    return found;
}

/* 1 when the model's library is loaded (now or before), else 0 with the reason in `problem`. A failure
 * is not kept: a host told to load Python may do so and instantiate again. */
static int load_model(char *problem, size_t size)
{
    pthread_mutex_lock(&load_lock);
    if (!model_loaded)
        model_loaded = try_load_model(problem, size);
    int loaded = model_loaded;
    pthread_mutex_unlock(&load_lock);
    return loaded;
}

/* pythonfmu initialises Python in a thread of its own, so a host thread has no Python thread
 * state, and each of pythonfmu's PyGILState_Ensure/Release pairs makes one and frees it. The
 * first call in such a thread makes one and keeps it (its GIL released): later pairs only count. */
static __thread int thread_state_kept;

static void keep_thread_state(void)
{
    if (thread_state_kept || !py.IsInitialized())
        return;
    thread_state_kept = 1;
    if (py.GetThisThreadState() == NULL) {
        py.Ensure();
        py.SaveThread();
    }
}

/* Pass `text` to the host's logger as it is: it becomes the logger's format, so a literal %
 * is doubled (many hosts print the format as it is, as pythonfmu passes its messages). */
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

/* An error of this library's, reported whatever loggingOn says (errors are not debug logging). */
static void report(const fmi2CallbackFunctions *callbacks, fmi2String name, const char *format, ...)
{
    if (callbacks == NULL || callbacks->logger == NULL)
        return;
    char message[2048];
    va_list args;
    va_start(args, format);
    vsnprintf(message, sizeof message, format, args);
    va_end(args);
    pass_on(callbacks, name, fmi2Error, "logStatusError", message);
}

/* The model's logger (it always logs): its error-level messages go to the host's logger
 * whatever loggingOn says, the others with loggingOn; fmi2Fatal is told as fmi2Error (settle). */
static void relay(fmi2ComponentEnvironment environment, fmi2String name, fmi2Status status, fmi2String category,
                  fmi2String message, ...)
{
    Instance *instance = (Instance *)environment;
    if (instance == NULL || message == NULL)
        return;
    instance->relayed += 1;
    instance->errors += status >= fmi2Error;
    (void)name; /* pythonfmu's: the name of the instantiation that made the model (see idle_instances) */
    if (instance->host.logger != NULL && (status >= fmi2Error || instance->logging_on))
        pass_on(&instance->host, instance->name, status == fmi2Fatal ? fmi2Error : status,
                category != NULL ? category : "", message);
}

/* The status a host sees for the model's answer to one call, `errors` error messages before it:
 * a call the model refused with an error message is fmi2Error, and so is a failure. */
static fmi2Status settle(Instance *instance, const char *function, fmi2Status status, unsigned long errors)
{
    if (status == fmi2Fatal) {
        instance->failed_in = function;
        report(&instance->host, instance->name, "%s failed (see the messages before); this instance cannot go "
               "on: reset it (fmi2Reset) or free it (fmi2FreeInstance)", function);
        return fmi2Error;
    }
    return status == fmi2Discard || (status <= fmi2Warning && instance->errors != errors) ? fmi2Error : status;
}

#define PASS(function, call)                                                                               \
    do {                                                                                                   \
        unsigned long errors_before = instance->errors;                                                   \
        fmi2Status status_ = call;                                                                         \
        return settle(instance, function, status_, errors_before);                                         \
    } while (0)

/* The start of every function on an instance `c`: a failed instance refuses the call. */
#define ENTER(function)                                                                                    \
    Instance *instance = live(c);                                                                          \
    if (instance == NULL)                                                                                  \
        return fmi2Error;                                                                                  \
    keep_thread_state();                                                                                   \
    if (instance->failed_in != NULL) {                                                                     \
        report(&instance->host, instance->name, "%s refused: this instance failed in %s; only fmi2Reset "  \
               "or fmi2FreeInstance may follow", function, instance->failed_in);                           \
        return fmi2Error;                                                                                  \
    }                                                                                                      \
    fmi2Component inner = instance->inner;                                                                 \
    (void)inner;

/* A NULL pointer pythonfmu would follow, refused with `what` (1), or 0. */
static int refuses_null(Instance *instance, int is_null, const char *function, const char *what)
{
    if (is_null)
        report(&instance->host, instance->name, "%s: %s", function, what);
    return is_null;
}

#define REFUSE_NULL(condition, function, what)                                                             \
    if (refuses_null(instance, condition, function, what))                                                 \
        return fmi2Error;

#define DEFINE_PASSED(name, params, args)                                                                  \
    EXPORT fmi2Status name params                                                                          \
    {                                                                                                      \
        ENTER(#name)                                                                                       \
        PASS(#name, model.name args);                                                                      \
    }
PASSED_FUNCTIONS(DEFINE_PASSED)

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

/* Start the model of `instance` (again, at fmi2Reset after a failure): 1 if it started. */
static int start_model(Instance *instance)
{
    /* The model always logs (pythonfmu would drop every message, errors too, with loggingOn off):
     * relay decides what the host sees. */
    instance->inner = model.fmi2Instantiate(instance->name, fmi2CoSimulation, instance->guid, instance->folder,
                                            &instance->model, instance->visible, fmi2True);
    keep_thread_state(); /* Python is running now */
    instance->failed_in = NULL;
    instance->last_successful = 0.0;
    return instance->inner != NULL;
}

/* Start the model of an idle instance again, for a new fmi2Instantiate like the one that made it:
 * reset (pythonfmu makes its slave object anew, as at its instantiation), or if that fails,
 * instantiated anew. 1 if it started. */
static int restart_model(Instance *instance)
{
    keep_thread_state();
    fmi2Status status = model.fmi2Reset(instance->inner);
    if (status <= fmi2Warning) {
        instance->failed_in = NULL;
        instance->last_successful = 0.0;
        return 1;
    }
    if (status != fmi2Fatal) /* after fmi2Fatal pythonfmu has released its side */
        model.fmi2FreeInstance(instance->inner);
    return start_model(instance);
}

static void free_instance(Instance *instance)
{
    free(instance->guid);
    free(instance->folder);
    free(instance->name);
    free(instance);
}

EXPORT fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String resources,
                                     const fmi2CallbackFunctions *callbacks, fmi2Boolean visible,
                                     fmi2Boolean logging_on)
{
    char problem[1536];
    if (!load_model(problem, sizeof problem)) {
        report(callbacks, name, "fmi2Instantiate: %s", problem);
        return NULL;
    }
    if (type != fmi2CoSimulation) {
        report(callbacks, name, "fmi2Instantiate: this FMU is for co-simulation only (fmi2CoSimulation); "
               "it has no model-exchange interface");
        return NULL;
    }
    char *folder = resource_folder(resources, problem, sizeof problem);
    if (folder == NULL || resources_problem(folder, problem, sizeof problem)
        || guid_problem(folder, guid, problem, sizeof problem)) {
        report(callbacks, name, "fmi2Instantiate: %s", problem);
        free(folder);
        return NULL;
    }
    /* pythonfmu makes C++ strings of the name and GUID, which a NULL would abort: "" instead. It takes
     * what follows "file://" as a path as it is (it decodes only %20): a plain path. */
    char alias[64];
    const char *seen = ascii_folder(folder, alias, sizeof alias); /* the alias is kept open */
    Instance *instance = take_idle(guid != NULL ? guid : "", seen, visible);
    int reused = instance != NULL;
    if (reused && strcmp(instance->name, name != NULL ? name : "") != 0) {
        char *renamed = strdup(name != NULL ? name : "");
        if (renamed == NULL) {
            report(callbacks, name, "fmi2Instantiate: out of memory");
            keep_thread_state();
            model.fmi2FreeInstance(instance->inner);
            free_instance(instance);
            free(folder);
            return NULL;
        }
        free(instance->name);
        instance->name = renamed;
    }
    if (!reused) {
        instance = calloc(1, sizeof *instance);
        if (instance == NULL) {
            free(folder);
            return NULL;
        }
        instance->name = strdup(name != NULL ? name : "");
        instance->guid = strdup(guid != NULL ? guid : "");
        instance->folder = strdup(seen);
        instance->visible = visible;
    }
    if (callbacks != NULL)
        memcpy(&instance->host, callbacks, sizeof *callbacks);
    /* The model's callbacks: the host's, but the logger is relay (the members are const). */
    fmi2CallbackFunctions inner_callbacks = {relay, instance->host.allocateMemory, instance->host.freeMemory,
                                             instance->host.stepFinished, instance};
    memcpy(&instance->model, &inner_callbacks, sizeof inner_callbacks);
    instance->logging_on = logging_on;
    instance->relayed = instance->errors = 0;
    int started = reused ? restart_model(instance)
                         : instance->name != NULL && instance->guid != NULL && instance->folder != NULL
                               && start_model(instance);
    if (!started) {
        if (instance->relayed == 0) /* else pythonfmu's message says why */
            report(callbacks, name, "fmi2Instantiate: the model could not be started from %.600s", folder);
        free(folder);
        free_instance(instance);
        return NULL;
    }
    free(folder);
    if (register_instance(instance, 1)) {
        report(callbacks, name, "fmi2Instantiate: out of memory");
        model.fmi2FreeInstance(instance->inner);
        free_instance(instance);
        return NULL;
    }
    return instance;
}

EXPORT void fmi2FreeInstance(fmi2Component c)
{
    Instance *instance = (Instance *)c;
    if (instance == NULL || register_instance(instance, 0))
        return; /* NULL, or freed already */
    if (instance->failed_in != NULL) {
        /* After fmi2Fatal the model has released its side already: freeing it again would be a double
         * free, so what is left is leaked instead. */
        free_instance(instance);
        return;
    }
    Instance *out = keep_idle(instance); /* for a later fmi2Instantiate like it */
    if (out != NULL) {
        keep_thread_state();
        model.fmi2FreeInstance(out->inner);
        free_instance(out);
    }
}

EXPORT fmi2Status fmi2Reset(fmi2Component c)
{
    Instance *instance = live(c);
    if (instance == NULL)
        return fmi2Error;
    keep_thread_state();
    if (instance->failed_in != NULL) {
        /* FMI 2.0.5 allows fmi2Reset after fmi2Error: the model is started again, as instantiated. */
        const char *failed_in = instance->failed_in;
        if (start_model(instance))
            return fmi2OK;
        instance->failed_in = failed_in;
        report(&instance->host, instance->name, "fmi2Reset: the model could not be started again after it "
               "failed in %s; only fmi2FreeInstance may follow", failed_in);
        return fmi2Error;
    }
    instance->last_successful = 0.0;
    fmi2Component inner = instance->inner;
    PASS("fmi2Reset", model.fmi2Reset(inner));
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
    instance->logging_on = on; /* the model logs on: relay filters */
    return fmi2OK;
}

EXPORT fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tolerance_defined, fmi2Real tolerance,
                                      fmi2Real start, fmi2Boolean stop_defined, fmi2Real stop)
{
    ENTER("fmi2SetupExperiment")
    unsigned long errors = instance->errors;
    fmi2Status status = settle(instance, "fmi2SetupExperiment",
                               model.fmi2SetupExperiment(inner, tolerance_defined, tolerance, start, stop_defined,
                                                         stop), errors);
    if (status == fmi2OK)
        instance->last_successful = start;
    return status;
}

EXPORT fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean no_set_prior)
{
    ENTER("fmi2DoStep")
    unsigned long errors = instance->errors;
    fmi2Status status = model.fmi2DoStep(inner, t, h, no_set_prior);
    if (status == fmi2OK || status == fmi2Discard)
        instance->last_successful = status == fmi2OK ? t + h : t;
    return settle(instance, "fmi2DoStep", status, errors);
}

/* n > 0 values with no vector of references or of values: refused, nothing read or set. */
#define REFUSE_NULL_ARRAYS(function, verb)                                                                 \
    if (n != 0 && (vr == NULL || value == NULL)) {                                                         \
        report(&instance->host, instance->name, "%s: n = %zu but the %s is NULL; nothing was %s", function, \
               n, vr == NULL ? "vector of value references" : "vector of values", verb);                   \
        return fmi2Error;                                                                                  \
    }

EXPORT fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real value[])
{
    ENTER("fmi2GetReal")
    REFUSE_NULL_ARRAYS("fmi2GetReal", "read")
    PASS("fmi2GetReal", model.fmi2GetReal(inner, vr, n, value));
}

#define DEFINE_SETTER(name, type)                                                                          \
    EXPORT fmi2Status name(fmi2Component c, const fmi2ValueReference vr[], size_t n, const type value[])  \
    {                                                                                                      \
        ENTER(#name)                                                                                       \
        REFUSE_NULL_ARRAYS(#name, "set")                                                                   \
        PASS(#name, model.name(inner, vr, n, value));                                                      \
    }
DEFINE_SETTER(fmi2SetReal, fmi2Real)
DEFINE_SETTER(fmi2SetInteger, fmi2Integer)
DEFINE_SETTER(fmi2SetBoolean, fmi2Boolean)

EXPORT fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String value[])
{
    ENTER("fmi2SetString")
    REFUSE_NULL_ARRAYS("fmi2SetString", "set")
    for (size_t i = 0; i < n; ++i)
        if (value[i] == NULL) {
            report(&instance->host, instance->name, "fmi2SetString: the value for value reference %u is NULL; "
                   "nothing was set", (unsigned)vr[i]);
            return fmi2Error;
        }
    PASS("fmi2SetString", model.fmi2SetString(inner, vr, n, value));
}

EXPORT fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *state)
{
    ENTER("fmi2GetFMUstate")
    REFUSE_NULL(state == NULL, "fmi2GetFMUstate", "the state pointer is NULL; nothing was saved")
    PASS("fmi2GetFMUstate", model.fmi2GetFMUstate(inner, state));
}

EXPORT fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate state)
{
    ENTER("fmi2SetFMUstate")
    REFUSE_NULL(state == NULL, "fmi2SetFMUstate", "the state is NULL; nothing was changed")
    PASS("fmi2SetFMUstate", model.fmi2SetFMUstate(inner, state));
}

/* The adapter deserialises bytes that are no state of this model to the reason, a str
 * (CoreSlave._fmu_state_from_bytes): that state is freed again and the call refused. */
EXPORT fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte bytes[], size_t size, fmi2FMUstate *state)
{
    ENTER("fmi2DeSerializeFMUstate")
    REFUSE_NULL(bytes == NULL || state == NULL, "fmi2DeSerializeFMUstate",
                bytes == NULL ? "the byte vector is NULL" : "the state pointer is NULL")
    unsigned long errors = instance->errors;
    fmi2Status status = settle(instance, "fmi2DeSerializeFMUstate",
                               model.fmi2DeSerializeFMUstate(inner, bytes, size, state), errors);
    if (status > fmi2Warning)
        return status;
    int gil = py.Ensure();
    const char *reason = py.AsUTF8((PyObject *)*state, NULL);
    if (reason != NULL)
        report(&instance->host, instance->name, "fmi2DeSerializeFMUstate: %s", reason);
    py.ClearError(); /* a state, not a str */
    py.Release(gil);
    if (reason == NULL)
        return status;
    model.fmi2FreeFMUstate(inner, state);
    *state = NULL;
    return fmi2Error;
}

/* FMI 2.0: a NULL state is ignored, and the state pointer is NULL afterwards. */
EXPORT fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *state)
{
    ENTER("fmi2FreeFMUstate")
    REFUSE_NULL(state == NULL, "fmi2FreeFMUstate", "the state pointer is NULL; nothing was freed")
    if (*state == NULL)
        return fmi2OK;
    unsigned long errors = instance->errors;
    fmi2Status status = settle(instance, "fmi2FreeFMUstate", model.fmi2FreeFMUstate(inner, state), errors);
    if (status <= fmi2Warning)
        *state = NULL;
    return status;
}

EXPORT fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate state, size_t *size)
{
    ENTER("fmi2SerializedFMUstateSize")
    REFUSE_NULL(state == NULL || size == NULL, "fmi2SerializedFMUstateSize",
                state == NULL ? "the state is NULL" : "the size pointer is NULL")
    PASS("fmi2SerializedFMUstateSize", model.fmi2SerializedFMUstateSize(inner, state, size));
}

EXPORT fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate state, fmi2Byte bytes[], size_t size)
{
    ENTER("fmi2SerializeFMUstate")
    REFUSE_NULL(state == NULL || bytes == NULL, "fmi2SerializeFMUstate",
                state == NULL ? "the state is NULL; nothing was written" : "the byte vector is NULL; nothing was written")
    size_t needed = 0;
    unsigned long errors = instance->errors;
    fmi2Status status = settle(instance, "fmi2SerializeFMUstate",
                               model.fmi2SerializedFMUstateSize(inner, state, &needed), errors);
    if (status > fmi2Warning)
        return status;
    if (size < needed) {
        report(&instance->host, instance->name, "fmi2SerializeFMUstate: the buffer has %zu bytes; the state "
               "needs %zu (fmi2SerializedFMUstateSize); nothing was written", size, needed);
        return fmi2Error;
    }
    PASS("fmi2SerializeFMUstate", model.fmi2SerializeFMUstate(inner, state, bytes, size));
}

EXPORT fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind kind, fmi2Real *value)
{
    ENTER("fmi2GetRealStatus")
    REFUSE_NULL(value == NULL, "fmi2GetRealStatus", "the value pointer is NULL")
    if (kind == fmi2LastSuccessfulTime) {
        *value = instance->last_successful;
        return fmi2OK;
    }
    PASS("fmi2GetRealStatus", model.fmi2GetRealStatus(inner, kind, value));
}

/* The FMU never asks to terminate (pythonfmu answers fmi2True forever after one refused step). */
EXPORT fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind kind, fmi2Boolean *value)
{
    ENTER("fmi2GetBooleanStatus")
    REFUSE_NULL(value == NULL, "fmi2GetBooleanStatus", "the value pointer is NULL")
    if (kind == fmi2Terminated) {
        *value = fmi2False;
        return fmi2OK;
    }
    PASS("fmi2GetBooleanStatus", model.fmi2GetBooleanStatus(inner, kind, value));
}
