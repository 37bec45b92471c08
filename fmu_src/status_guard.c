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
 * Every other call is passed through unchanged. The FMI 2.0 types are written
 * out here from the standard (fmi2TypesPlatform.h, fmi2FunctionTypes.h).
 */

#define _GNU_SOURCE /* dladdr */

#include <dlfcn.h>
#include <pthread.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define EXPORT __attribute__((visibility("default")))

typedef void *fmi2Component;
typedef void *fmi2ComponentEnvironment;
typedef void *fmi2FMUstate;
typedef unsigned int fmi2ValueReference;
typedef double fmi2Real;
typedef int fmi2Integer;
typedef int fmi2Boolean;
typedef char fmi2Char;
typedef const fmi2Char *fmi2String;
typedef char fmi2Byte;

typedef enum { fmi2OK, fmi2Warning, fmi2Discard, fmi2Error, fmi2Fatal, fmi2Pending } fmi2Status;
typedef enum { fmi2ModelExchange, fmi2CoSimulation } fmi2Type;
typedef enum { fmi2DoStepStatus, fmi2PendingStatus, fmi2LastSuccessfulTime, fmi2Terminated } fmi2StatusKind;

typedef void (*fmi2CallbackLogger)(fmi2ComponentEnvironment, fmi2String, fmi2Status, fmi2String, fmi2String, ...);
typedef struct {
    fmi2CallbackLogger logger;
    void *(*allocateMemory)(size_t, size_t);
    void (*freeMemory)(void *);
    void (*stepFinished)(fmi2ComponentEnvironment, fmi2Status);
    fmi2ComponentEnvironment componentEnvironment;
} fmi2CallbackFunctions;

/* The functions that take an instance and return a status, passed through:
 * X(name, parameter list, argument list), where the model's instance is `inner`. */
#define GUARDED_FUNCTIONS(X)                                                                               \
    X(fmi2SetDebugLogging, (fmi2Component c, fmi2Boolean on, size_t n, const fmi2String categories[]),     \
      (inner, on, n, categories))                                                                          \
    X(fmi2SetupExperiment, (fmi2Component c, fmi2Boolean tol_on, fmi2Real tol, fmi2Real start,             \
                            fmi2Boolean stop_on, fmi2Real stop), (inner, tol_on, tol, start, stop_on, stop)) \
    X(fmi2EnterInitializationMode, (fmi2Component c), (inner))                                             \
    X(fmi2ExitInitializationMode, (fmi2Component c), (inner))                                              \
    X(fmi2Terminate, (fmi2Component c), (inner))                                                           \
    X(fmi2Reset, (fmi2Component c), (inner))                                                               \
    X(fmi2GetReal, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]), (inner, vr, n, v)) \
    X(fmi2GetInteger, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]),         \
      (inner, vr, n, v))                                                                                   \
    X(fmi2GetBoolean, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]),         \
      (inner, vr, n, v))                                                                                   \
    X(fmi2GetString, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]), (inner, vr, n, v)) \
    X(fmi2SetReal, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]),         \
      (inner, vr, n, v))                                                                                   \
    X(fmi2SetInteger, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]),   \
      (inner, vr, n, v))                                                                                   \
    X(fmi2SetBoolean, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]),   \
      (inner, vr, n, v))                                                                                   \
    X(fmi2SetString, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[]),     \
      (inner, vr, n, v))                                                                                   \
    X(fmi2GetFMUstate, (fmi2Component c, fmi2FMUstate *s), (inner, s))                                     \
    X(fmi2SetFMUstate, (fmi2Component c, fmi2FMUstate s), (inner, s))                                      \
    X(fmi2FreeFMUstate, (fmi2Component c, fmi2FMUstate *s), (inner, s))                                    \
    X(fmi2SerializedFMUstateSize, (fmi2Component c, fmi2FMUstate s, size_t *size), (inner, s, size))       \
    X(fmi2SerializeFMUstate, (fmi2Component c, fmi2FMUstate s, fmi2Byte bytes[], size_t size),             \
      (inner, s, bytes, size))                                                                             \
    X(fmi2DeSerializeFMUstate, (fmi2Component c, const fmi2Byte bytes[], size_t size, fmi2FMUstate *s),    \
      (inner, bytes, size, s))                                                                             \
    X(fmi2GetDirectionalDerivative, (fmi2Component c, const fmi2ValueReference u[], size_t nu,             \
                                     const fmi2ValueReference z[], size_t nz, const fmi2Real du[],         \
                                     fmi2Real dz[]), (inner, u, nu, z, nz, du, dz))                        \
    X(fmi2SetRealInputDerivatives, (fmi2Component c, const fmi2ValueReference vr[], size_t n,              \
                                    const fmi2Integer order[], const fmi2Real v[]), (inner, vr, n, order, v)) \
    X(fmi2GetRealOutputDerivatives, (fmi2Component c, const fmi2ValueReference vr[], size_t n,             \
                                     const fmi2Integer order[], fmi2Real v[]), (inner, vr, n, order, v))   \
    X(fmi2CancelStep, (fmi2Component c), (inner))                                                          \
    X(fmi2GetStatus, (fmi2Component c, const fmi2StatusKind s, fmi2Status *v), (inner, s, v))              \
    X(fmi2GetRealStatus, (fmi2Component c, const fmi2StatusKind s, fmi2Real *v), (inner, s, v))            \
    X(fmi2GetIntegerStatus, (fmi2Component c, const fmi2StatusKind s, fmi2Integer *v), (inner, s, v))      \
    X(fmi2GetStringStatus, (fmi2Component c, const fmi2StatusKind s, fmi2String *v), (inner, s, v))

/* The model's library, loaded once per process. */
static struct {
#define MEMBER(name, params, args) fmi2Status(*name) params;
    GUARDED_FUNCTIONS(MEMBER)
#undef MEMBER
    fmi2Component (*fmi2Instantiate)(fmi2String, fmi2Type, fmi2String, fmi2String,
                                     const fmi2CallbackFunctions *, fmi2Boolean, fmi2Boolean);
    void (*fmi2FreeInstance)(fmi2Component);
    fmi2Status (*fmi2DoStep)(fmi2Component, fmi2Real, fmi2Real, fmi2Boolean);
    fmi2Status (*fmi2GetBooleanStatus)(fmi2Component, const fmi2StatusKind, fmi2Boolean *);
} model;

static pthread_once_t model_loaded = PTHREAD_ONCE_INIT;
static char load_problem[1536];

typedef struct {
    fmi2Component inner;
    fmi2CallbackFunctions host;  /* the host's callbacks */
    fmi2CallbackFunctions model; /* the model's: the host's, but the logger is relay */
    char *name;
    const char *failed_in; /* set when the model reported fmi2Fatal */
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
#undef RESOLVE
    *(void **)&model.fmi2Instantiate = symbol(library, path, "fmi2Instantiate");
    *(void **)&model.fmi2FreeInstance = symbol(library, path, "fmi2FreeInstance");
    *(void **)&model.fmi2DoStep = symbol(library, path, "fmi2DoStep");
    *(void **)&model.fmi2GetBooleanStatus = symbol(library, path, "fmi2GetBooleanStatus");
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

/* The model's logger: its messages go to the host's with the status the host
 * sees for the call (fmi2Fatal becomes fmi2Error, see settle). pythonfmu
 * passes finished text, never a format with arguments. */
static void relay(fmi2ComponentEnvironment environment, fmi2String name, fmi2Status status, fmi2String category,
                  fmi2String message, ...)
{
    Instance *instance = (Instance *)environment;
    if (instance == NULL || instance->host.logger == NULL || message == NULL)
        return;
    pass_on(&instance->host, name, status == fmi2Fatal ? fmi2Error : status,
            category != NULL ? category : "", message);
}

/* The status a host sees for the model's status of one call. */
static fmi2Status settle(Instance *instance, const char *function, fmi2Status status)
{
    if (status == fmi2Fatal) {
        instance->failed_in = function;
        report(&instance->host, instance->name,
               "%s failed (see the messages before); this instance cannot be used any more: "
               "free it (fmi2FreeInstance) and instantiate a new one", function);
        return fmi2Error;
    }
    return status;
}

static fmi2Status refuse(Instance *instance, const char *function)
{
    report(&instance->host, instance->name,
           "%s refused: this instance failed in %s; only fmi2FreeInstance may follow", function,
           instance->failed_in);
    return fmi2Error;
}

#define DEFINE_GUARDED(name, params, args)                                                                 \
    EXPORT fmi2Status name params                                                                          \
    {                                                                                                      \
        Instance *instance = (Instance *)c;                                                                \
        if (instance == NULL)                                                                              \
            return fmi2Error;                                                                              \
        if (instance->failed_in != NULL)                                                                   \
            return refuse(instance, #name);                                                                \
        fmi2Component inner = instance->inner;                                                             \
        return settle(instance, #name, model.name args);                                                   \
    }
GUARDED_FUNCTIONS(DEFINE_GUARDED)

EXPORT const char *fmi2GetTypesPlatform(void) { return "default"; }

EXPORT const char *fmi2GetVersion(void) { return "2.0"; }

EXPORT fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String resources,
                                     const fmi2CallbackFunctions *callbacks, fmi2Boolean visible,
                                     fmi2Boolean logging_on)
{
    pthread_once(&model_loaded, load_model);
    if (load_problem[0] != '\0') {
        report(callbacks, name, "fmi2Instantiate: %s", load_problem);
        return NULL;
    }
    Instance *instance = calloc(1, sizeof *instance);
    if (instance == NULL)
        return NULL;
    if (callbacks != NULL)
        instance->host = *callbacks;
    instance->model = instance->host;
    instance->model.logger = relay;
    instance->model.componentEnvironment = instance;
    instance->name = strdup(name != NULL ? name : "");
    instance->inner = model.fmi2Instantiate(name, type, guid, resources, &instance->model, visible,
                                            logging_on);
    if (instance->inner == NULL || instance->name == NULL) {
        if (instance->inner != NULL)
            model.fmi2FreeInstance(instance->inner);
        free(instance->name);
        free(instance);
        return NULL;
    }
    return instance;
}

EXPORT void fmi2FreeInstance(fmi2Component c)
{
    Instance *instance = (Instance *)c;
    if (instance == NULL)
        return;
    /* After fmi2Fatal the model has released its side already: a second
     * release would be a double free, so what is left is leaked instead. */
    if (instance->failed_in == NULL)
        model.fmi2FreeInstance(instance->inner);
    free(instance->name);
    free(instance);
}

EXPORT fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean no_set_prior)
{
    Instance *instance = (Instance *)c;
    if (instance == NULL)
        return fmi2Error;
    if (instance->failed_in != NULL)
        return refuse(instance, "fmi2DoStep");
    fmi2Status status = model.fmi2DoStep(instance->inner, t, h, no_set_prior);
    /* The model discards only steps it refused (its message says why). */
    return status == fmi2Discard ? fmi2Error : settle(instance, "fmi2DoStep", status);
}

EXPORT fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind kind, fmi2Boolean *value)
{
    Instance *instance = (Instance *)c;
    if (instance == NULL)
        return fmi2Error;
    if (instance->failed_in != NULL)
        return refuse(instance, "fmi2GetBooleanStatus");
    if (kind == fmi2Terminated) {
        *value = 0;
        return fmi2OK;
    }
    return settle(instance, "fmi2GetBooleanStatus", model.fmi2GetBooleanStatus(instance->inner, kind, value));
}
