/*
 * FMI 2.0 co-simulation interface of an eps-cosim native FMU.
 *
 * One file for every model: the model it serves comes from eps_model.h,
 * generated from the model's variable declarations (the cores in cosim/models) together
 * with its modelDescription.xml.  The physics is in the model's core file
 * (eps_plant.c, ...), plain C with no FMI in it.
 *
 * Build (any C99 compiler; the FMI 2.0 headers of the standard on the include
 * path):
 *     cc -std=c99 -O2 -fPIC -shared -ffp-contract=off -I<fmi2 headers> -Isources
 *        sources/eps_fmi2.c sources/eps_<model>.c -o <modelIdentifier>.so -lm
 * -ffp-contract=off is required (GCC fuses a*b + c into one rounding on targets
 * with FMA, and ignores #pragma STDC FP_CONTRACT), and -ffast-math must not be
 * used: the results are meant to equal the Python cores' bit for bit.
 *
 * Only standard C is used: no operating-system calls; the one global is the registry of live
 * instances (a call on a freed one is refused), under a spin lock: instances may run in
 * different threads.
 */
#include <float.h>
#include <math.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

#include "eps_format.h"
#include "eps_model.h"

/* A doStep that would need more internal steps than this (RK4 sub-steps of
 * h_max, controller samples of Ts) is refused instead of running for hours. */
#define EPS_MAX_INTERNAL_STEPS 10000000.0

#define EPS_MESSAGE_SIZE 2048

/* How far (relative, absolute below 1 s) a communication point may be from where the last step
 * ended: rounding (the master's start + i*step against this FMU's t + h). */
#define EPS_TIME_TOLERANCE 1e-9

enum { PHASE_INSTANTIATED = 1, PHASE_INITIALIZATION, PHASE_STEP, PHASE_TERMINATED, PHASE_FAILED };

static const char *const phase_names[] = {
    "", "instantiated", "initialization mode", "step mode", "terminated",
    "failed (exitInitializationMode refused the parameters; fmi2Reset or fmi2FreeInstance)"};

static const char *const category_names[] = {
    "logStatusWarning", "logStatusDiscard", "logStatusError", "logStatusFatal", "logAll"};
#define N_CATEGORIES 5
#define CATEGORY_ERROR 2
#define ALL_CATEGORIES 0x1fu

typedef struct Instance {
    fmi2CallbackFunctions functions;
    char *instance_name;
    char *resource_path; /* decoded from the resource URI, or NULL */
    int phase;
    int logging_on;
    unsigned categories;
    double start_time;
    int have_last;
    double last_t, last_h;
    EpsCore core;
    EpsCore backup;
} Instance;

/* ---- live instances ------------------------------------------------------------ */

/* Every instance fmi2Instantiate returned and fmi2FreeInstance has not freed, in blocks of slots
 * that are never moved or freed: a call on any other pointer (a freed instance, freed twice) is
 * fmi2Error, quietly (it has no logger).  Looking up takes no lock (a live instance's slot does
 * not change while it lives); adding and removing take a spin lock made of the compiler's atomic
 * built-ins (C99 has none: a compiler with neither must not instantiate or free in several
 * threads at once). */
#define LIVE_BLOCK 64
typedef struct LiveBlock {
    Instance *volatile slot[LIVE_BLOCK];
    struct LiveBlock *volatile next;
} LiveBlock;
static LiveBlock live_first;
static volatile size_t live_top; /* slots ever used: a lookup looks at these */
#if defined(__GNUC__) || defined(__clang__)
static volatile int live_lock;
#define LIVE_LOCK() while (__sync_lock_test_and_set(&live_lock, 1)) {}
#define LIVE_UNLOCK() __sync_lock_release(&live_lock)
#elif defined(_MSC_VER)
long _InterlockedExchange(long volatile *target, long value);
#pragma intrinsic(_InterlockedExchange)
static volatile long live_lock;
#define LIVE_LOCK() while (_InterlockedExchange(&live_lock, 1)) {}
#define LIVE_UNLOCK() _InterlockedExchange(&live_lock, 0)
#else
#define LIVE_LOCK()
#define LIVE_UNLOCK()
#endif

static Instance *live(fmi2Component c)
{
    const LiveBlock *block = &live_first;
    size_t i, top = live_top;
    if (c == NULL)
        return NULL;
    for (i = 0; i < top; i++) {
        if (i > 0 && i % LIVE_BLOCK == 0 && (block = block->next) == NULL)
            return NULL;
        if (block->slot[i % LIVE_BLOCK] == (Instance *)c)
            return (Instance *)c;
    }
    return NULL;
}

/* Add (add = 1: the slot of `from`, NULL, takes inst) or remove (the slot of inst becomes NULL):
 * 0 if done, 1 if not (adding: out of memory; removing: inst is not live). */
static int register_instance(Instance *inst, int add)
{
    LiveBlock *block = &live_first;
    Instance *from = add ? NULL : inst;
    size_t i;
    int failed = 1;
    LIVE_LOCK();
    for (i = 0; i < live_top; i++) {
        if (i > 0 && i % LIVE_BLOCK == 0)
            block = block->next;
        if (block->slot[i % LIVE_BLOCK] == from)
            break;
    }
    if (i < live_top) {
        block->slot[i % LIVE_BLOCK] = add ? inst : NULL;
        failed = 0;
    } else if (add) {
        if (i > 0 && i % LIVE_BLOCK == 0) {
            block->next = (LiveBlock *)calloc(1, sizeof(LiveBlock));
            block = block->next;
        }
        if (block != NULL) {
            block->slot[i % LIVE_BLOCK] = inst;
            live_top = i + 1;
            failed = 0;
        }
    }
    LIVE_UNLOCK();
    return failed;
}

/* ---- messages ---------------------------------------------------------------- */

#define real_text eps_repr

/* Pass a message to the logger: errors (and warnings) always, other messages
 * only with logging on and their category enabled.  '%' is escaped: the FMI
 * logger takes the message as a format. */
static void log_text(const Instance *inst, fmi2Status status, int category, const char *fmt, va_list args)
{
    char text[EPS_MESSAGE_SIZE], escaped[2 * EPS_MESSAGE_SIZE];
    size_t i, j;
    if (inst == NULL || inst->functions.logger == NULL)
        return;
    if (status < fmi2Warning && !(inst->logging_on && (inst->categories & (1u << category))))
        return;
    vsnprintf(text, sizeof text, fmt, args);
    for (i = 0, j = 0; text[i] != '\0' && j + 2 < sizeof escaped; i++) {
        if (text[i] == '%')
            escaped[j++] = '%';
        escaped[j++] = text[i];
    }
    escaped[j] = '\0';
    inst->functions.logger(inst->functions.componentEnvironment, inst->instance_name, status,
                           category_names[category], escaped);
}

/* Log an informative message (logging on, category logAll enabled). */
static void log_info(const Instance *inst, const char *fmt, ...)
{
    va_list args;
    va_start(args, fmt);
    log_text(inst, fmi2OK, N_CATEGORIES - 1, fmt, args);
    va_end(args);
}

/* Log an error message (whatever loggingOn says) and return fmi2Error. */
static fmi2Status LOG_ERROR(const Instance *inst, const char *fmt, ...)
{
    va_list args;
    va_start(args, fmt);
    log_text(inst, fmi2Error, CATEGORY_ERROR, fmt, args);
    va_end(args);
    return fmi2Error;
}

/* ---- variables --------------------------------------------------------------- */

#define REAL_AT(inst, var) ((double *)((char *)&(inst)->core + (var)->offset))
#define INT_AT(inst, var) ((int *)((char *)&(inst)->core + (var)->offset))
#define CORE_REAL(core, var) (*(const double *)((const char *)(core) + (var)->offset))
#define CORE_INT(core, var) (*(const int *)((const char *)(core) + (var)->offset))
#define STRING_AT(inst, var) ((char **)((char *)&(inst)->core + (var)->offset))

static char *copy_text(const char *text)
{
    size_t n = strlen(text) + 1;
    char *copy = (char *)malloc(n);
    if (copy != NULL)
        memcpy(copy, text, n);
    return copy;
}

static void release_core(Instance *inst)
{
    int i;
    EPS_CORE_RELEASE(&inst->core);
    for (i = 0; i < EPS_N_VARIABLES; i++)
        if (eps_variables[i].type == EPS_STRING) {
            free(*STRING_AT(inst, &eps_variables[i]));
            *STRING_AT(inst, &eps_variables[i]) = NULL;
        }
}

/* Every variable at its start value; 1 if out of memory. */
static int reset_core(Instance *inst)
{
    int i, failed = 0;
    memset(&inst->core, 0, sizeof inst->core);
    for (i = 0; i < EPS_N_VARIABLES; i++) {
        const EpsVariable *var = &eps_variables[i];
        if (var->type == EPS_REAL)
            *REAL_AT(inst, var) = var->start_real;
        else if (var->type == EPS_INTEGER)
            *INT_AT(inst, var) = var->start_integer;
        else if ((*STRING_AT(inst, var) = copy_text(var->start_string)) == NULL)
            failed = 1;
    }
    return failed;
}

static const EpsVariable *variable(Instance *inst, const char *call, fmi2ValueReference vr, int type)
{
    static const char *const type_names[] = {"Real", "Integer", "Boolean", "String"};
    if (vr >= EPS_N_VARIABLES) {
        LOG_ERROR(inst, "%s: no variable has value reference %u (this FMU has 0 to %d)", call, vr,
              EPS_N_VARIABLES - 1);
        return NULL;
    }
    if (eps_variables[vr].type != type) {
        LOG_ERROR(inst, "%s: value reference %u is %s, a %s, not a %s", call, vr, eps_variables[vr].name,
              type_names[eps_variables[vr].type], type_names[type]);
        return NULL;
    }
    return &eps_variables[vr];
}

/* Whether var may be set now; logs why not. */
static int settable(Instance *inst, const char *call, const EpsVariable *var)
{
    if (var->causality == EPS_OUTPUT) {
        LOG_ERROR(inst, "%s: %s is an output: it cannot be set", call, var->name);
        return 0;
    }
    if (inst->phase == PHASE_FAILED || inst->phase == PHASE_TERMINATED) {
        LOG_ERROR(inst, "%s: %s cannot be set: the instance is %s", call, var->name, phase_names[inst->phase]);
        return 0;
    }
    if (var->causality == EPS_PARAMETER && inst->phase != PHASE_INSTANTIATED && inst->phase != PHASE_INITIALIZATION) {
        LOG_ERROR(inst, "%s: %s is a parameter (variability fixed): it cannot change after "
              "fmi2ExitInitializationMode", call, var->name);
        return 0;
    }
    return 1;
}

/* ---- resource URI (RFC 8089) -------------------------------------------------- */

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

/* The local path of a file: URI (file:///p, file:/p, file://localhost/p;
 * percent-encoding decoded, so non-ASCII names work as UTF-8), or NULL with
 * *why set. */
static char *decode_file_uri(const char *uri, const char **why)
{
    const char *p;
    char *path, *out;
    if (strncmp(uri, "file:", 5) != 0) {
        *why = "it is not a file: URI";
        return NULL;
    }
    p = uri + 5;
    if (strncmp(p, "//", 2) == 0) {
        p += 2;
        if (strncmp(p, "localhost/", 10) == 0)
            p += 9;
        else if (*p != '/') {
            *why = "it names a host other than localhost (file://HOST/...): only local files can be read";
            return NULL;
        }
    } else if (*p != '/') {
        *why = "its path is not absolute (file:/path, file:///path or file://localhost/path)";
        return NULL;
    }
    path = out = (char *)malloc(strlen(p) + 1);
    if (path == NULL) {
        *why = "out of memory";
        return NULL;
    }
    for (; *p != '\0' && *p != '?' && *p != '#'; p++) {
        if (*p == '%') {
            int hi = hex_value(p[1]), lo = hi < 0 ? -1 : hex_value(p[2]);
            if (hi < 0 || lo < 0) {
                *why = "it has a '%' not followed by two hexadecimal digits";
                free(path);
                return NULL;
            }
            if (hi == 0 && lo == 0) {
                *why = "it encodes a NUL character (%00)";
                free(path);
                return NULL;
            }
            *out++ = (char)(hi * 16 + lo);
            p += 2;
        } else {
            *out++ = *p;
        }
    }
    *out = '\0';
    /* file:///C:/dir on Windows: the path is C:/dir. */
    if (path[0] == '/' && path[1] != '\0' && path[2] == ':' &&
        ((path[1] >= 'A' && path[1] <= 'Z') || (path[1] >= 'a' && path[1] <= 'z')))
        memmove(path, path + 1, strlen(path));
    return path;
}

/* ---- creation and destruction -------------------------------------------------- */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn)
{
    Instance probe, *inst;
    const char *why = NULL;
    char *resources = NULL;
    (void)visible;
    if (functions == NULL)
        return NULL;
    memset(&probe, 0, sizeof probe);
    probe.functions = *functions;
    probe.instance_name = (char *)(instanceName != NULL ? instanceName : "");
    if (fmuType != fmi2CoSimulation) {
        LOG_ERROR(&probe, "fmi2Instantiate: %s is a co-simulation FMU only; it cannot be instantiated for "
              "model exchange", EPS_MODEL_NAME);
        return NULL;
    }
    if (fmuGUID == NULL || strcmp(fmuGUID, EPS_GUID) != 0) {
        LOG_ERROR(&probe, "fmi2Instantiate: GUID %s does not match this FMU's %s: the modelDescription.xml and "
              "the binary are from different builds", fmuGUID != NULL ? fmuGUID : "(NULL)", EPS_GUID);
        return NULL;
    }
    if (fmuResourceLocation != NULL && fmuResourceLocation[0] != '\0') {
        resources = decode_file_uri(fmuResourceLocation, &why);
        if (resources == NULL) {
            LOG_ERROR(&probe, "fmi2Instantiate: the resource location '%s' cannot be used: %s", fmuResourceLocation,
                  why);
            return NULL;
        }
    }
    inst = (Instance *)calloc(1, sizeof *inst);
    if (inst == NULL || (inst->instance_name = copy_text(probe.instance_name)) == NULL) {
        free(inst);
        free(resources);
        LOG_ERROR(&probe, "fmi2Instantiate: out of memory");
        return NULL;
    }
    inst->functions = *functions;
    inst->resource_path = resources;
    inst->logging_on = loggingOn ? 1 : 0;
    inst->categories = ALL_CATEGORIES;
    inst->phase = PHASE_INSTANTIATED;
    if (resources != NULL)
        log_info(inst, "fmi2Instantiate: resources at '%s' (this FMU reads none)", resources);
    if (reset_core(inst)) {
        release_core(inst);
        free(inst->resource_path);
        free(inst->instance_name);
        free(inst);
        LOG_ERROR(&probe, "fmi2Instantiate: out of memory");
        return NULL;
    }
    if (register_instance(inst, 1)) {
        release_core(inst);
        free(inst->resource_path);
        free(inst->instance_name);
        free(inst);
        LOG_ERROR(&probe, "fmi2Instantiate: out of memory");
        return NULL;
    }
    return inst;
}

void fmi2FreeInstance(fmi2Component c)
{
    Instance *inst = (Instance *)c;
    if (inst == NULL || register_instance(inst, 0))
        return; /* NULL, or freed already: nothing to free */
    release_core(inst);
    free(inst->resource_path);
    free(inst->instance_name);
    free(inst);
}

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[])
{
    Instance *inst = live(c);
    unsigned chosen = 0;
    size_t i;
    int j;
    if (inst == NULL)
        return fmi2Error;
    if (nCategories > 0 && categories == NULL)
        return LOG_ERROR(inst, "fmi2SetDebugLogging: %u categories but categories is NULL", (unsigned)nCategories);
    for (i = 0; i < nCategories; i++) {
        for (j = 0; j < N_CATEGORIES; j++)
            if (categories[i] != NULL && strcmp(categories[i], category_names[j]) == 0)
                break;
        if (j == N_CATEGORIES)
            return LOG_ERROR(inst, "fmi2SetDebugLogging: unknown log category '%s'; the categories are "
                         "logStatusWarning, logStatusDiscard, logStatusError, logStatusFatal, logAll",
                         categories[i] != NULL ? categories[i] : "(NULL)");
        chosen |= j == N_CATEGORIES - 1 ? ALL_CATEGORIES : 1u << j;
    }
    inst->logging_on = loggingOn ? 1 : 0;
    inst->categories = nCategories > 0 ? chosen : ALL_CATEGORIES;
    return fmi2OK;
}

/* ---- initialisation ---------------------------------------------------------- */

static fmi2Status wrong_phase(Instance *inst, const char *call, const char *needed)
{
    return LOG_ERROR(inst, "%s: the instance is %s; %s", call, phase_names[inst->phase], needed);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime)
{
    Instance *inst = live(c);
    (void)toleranceDefined, (void)tolerance, (void)stopTimeDefined, (void)stopTime;
    if (inst == NULL)
        return fmi2Error;
    if (inst->phase != PHASE_INSTANTIATED)
        return wrong_phase(inst, "fmi2SetupExperiment", "it must be called right after fmi2Instantiate or fmi2Reset");
    inst->start_time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c)
{
    Instance *inst = live(c);
    if (inst == NULL)
        return fmi2Error;
    if (inst->phase != PHASE_INSTANTIATED)
        return wrong_phase(inst, "fmi2EnterInitializationMode", "it must follow fmi2Instantiate or fmi2Reset");
    inst->phase = PHASE_INITIALIZATION;
    return fmi2OK;
}

/* Append "; " and a message to the problems text. */
static void add_problem(char *buf, size_t n, const char *text)
{
    size_t used = strlen(buf);
    if (used > 0 && used + 2 < n) {
        strcat(buf, "; ");
        used += 2;
    }
    if (used < n)
        snprintf(buf + used, n - used, "%s", text);
}

/* Every parameter problem and non-finite input, as the Python core's Core.problems. */
static void problems(const EpsCore *core, char *buf, size_t n)
{
    char text[EPS_MESSAGE_SIZE], value[40];
    int i;
    buf[0] = '\0';
    for (i = 0; i < EPS_N_VARIABLES; i++) {
        const EpsVariable *var = &eps_variables[i];
        double x;
        if (var->type == EPS_STRING || (var->causality != EPS_PARAMETER &&
                                        !(var->causality == EPS_INPUT && var->type == EPS_REAL)))
            continue;
        if (var->type == EPS_REAL) {
            x = CORE_REAL(core, var);
            real_text(x, value, sizeof value);
            if (x - x != 0.0) {
                snprintf(text, sizeof text, var->causality == EPS_INPUT ? "input %s = %s is not finite"
                                                                         : "%s = %s is not finite",
                         var->name, value);
                add_problem(buf, n, text);
                continue;
            }
        } else {
            x = (double)CORE_INT(core, var);
            snprintf(value, sizeof value, "%d", CORE_INT(core, var));
        }
        if (var->causality != EPS_PARAMETER)
            continue;
        if ((var->has_min && (var->min_exclusive ? x <= var->min : x < var->min)) ||
            (var->has_max && x > var->max)) {
            snprintf(text, sizeof text, "%s = %s is out of range: %s", var->name, value, var->range_text);
            add_problem(buf, n, text);
        }
    }
    if (buf[0] == '\0' && EPS_CORE_CHECK(core, text, sizeof text))
        add_problem(buf, n, text);
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    Instance *inst = live(c);
    char found[EPS_MESSAGE_SIZE], value[40];
    int i, failed;
    if (inst == NULL)
        return fmi2Error;
    if (inst->phase != PHASE_INITIALIZATION)
        return wrong_phase(inst, "fmi2ExitInitializationMode", "call fmi2EnterInitializationMode first");
    if (inst->start_time - inst->start_time != 0.0) {
        real_text(inst->start_time, value, sizeof value);
        inst->phase = PHASE_FAILED;
        return LOG_ERROR(inst, "start time %s (fmi2SetupExperiment) is not finite", value);
    }
    problems(&inst->core, found, sizeof found);
    if (found[0] != '\0') {
        inst->phase = PHASE_FAILED;
        return LOG_ERROR(inst, "%s: %s", EPS_MODEL_NAME, found);
    }
    {
        /* Far from zero doubles are far apart: where they are more than half a sample apart, the
         * times of the samples (start + k Ts) cannot be told apart and a step never reaches its next
         * one (the Python core's Core._start_time_problem). */
        double sample = EPS_CORE_SAMPLE_TIME(&inst->core), at = fabs(inst->start_time);
        if (sample > 0.0 && (at + sample) - at < 0.5 * sample) {
            char period[40], apart[40];
            real_text(inst->start_time, value, sizeof value);
            real_text(sample, period, sizeof period);
            eps_g(nextafter(at, INFINITY) - at, 3, apart, sizeof apart);
            inst->phase = PHASE_FAILED;
            return LOG_ERROR(inst, "%s: the start time %s s is too far from zero for the sample time Ts = %s s: "
                             "doubles there are %s s apart, so its samples cannot be told apart",
                             EPS_MODEL_NAME, value, period, apart);
        }
    }
    memcpy(&inst->backup, &inst->core, sizeof inst->core);
    failed = EPS_CORE_SETUP(&inst->core, inst->start_time);
    if (failed == 1) {
        EPS_CORE_RELEASE(&inst->core);
        memcpy(&inst->core, &inst->backup, sizeof inst->core);
        inst->phase = PHASE_FAILED;
        return LOG_ERROR(inst, "%s: out of memory in fmi2ExitInitializationMode", EPS_MODEL_NAME);
    }
    if (failed) {
        EPS_CORE_RELEASE(&inst->core);
        memcpy(&inst->core, &inst->backup, sizeof inst->core);
        inst->phase = PHASE_FAILED;
        return LOG_ERROR(inst, "%s: the parameters and start inputs, all finite, give a non-finite initial "
                         "output: they are out of the range the model can compute", EPS_MODEL_NAME);
    }
    for (i = 0; i < EPS_N_VARIABLES; i++) {
        const EpsVariable *var = &eps_variables[i];
        if (var->type == EPS_REAL && var->causality == EPS_OUTPUT) {
            double x = *REAL_AT(inst, var);
            if (x - x != 0.0) {
                real_text(x, value, sizeof value);
                EPS_CORE_RELEASE(&inst->core);
                memcpy(&inst->core, &inst->backup, sizeof inst->core);
                inst->phase = PHASE_FAILED;
                return LOG_ERROR(inst, "%s: the parameters and start inputs, all finite, give the initial output "
                             "%s = %s: they are out of the range the model can compute", EPS_MODEL_NAME,
                             var->name, value);
            }
        }
    }
    inst->phase = PHASE_STEP;
    inst->have_last = 0;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c)
{
    Instance *inst = live(c);
    if (inst == NULL)
        return fmi2Error;
    if (inst->phase != PHASE_STEP && inst->phase != PHASE_INITIALIZATION)
        return wrong_phase(inst, "fmi2Terminate", "only an initialised instance can be terminated");
    inst->phase = PHASE_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c)
{
    Instance *inst = live(c);
    if (inst == NULL)
        return fmi2Error;
    release_core(inst);
    inst->phase = PHASE_INSTANTIATED;
    inst->start_time = 0.0;
    inst->have_last = 0;
    if (reset_core(inst)) {
        inst->phase = PHASE_FAILED;
        return LOG_ERROR(inst, "fmi2Reset: out of memory");
    }
    return fmi2OK;
}

/* ---- getting and setting values ---------------------------------------------- */

#define CHECK_ARRAYS(inst, call, nvr, vr, values)                                                  \
    do {                                                                                           \
        if ((inst) == NULL)                                                                        \
            return fmi2Error;                                                                      \
        if ((nvr) > 0 && ((vr) == NULL || (values) == NULL))                                       \
            return LOG_ERROR((inst), "%s: %u value references but a NULL array", (call), (unsigned)(nvr)); \
    } while (0)

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[])
{
    Instance *inst = live(c);
    size_t i;
    CHECK_ARRAYS(inst, "fmi2GetReal", nvr, vr, value);
    for (i = 0; i < nvr; i++) {
        const EpsVariable *var = vr[i] < EPS_N_VARIABLES && eps_variables[vr[i]].type == EPS_REAL
                                     ? &eps_variables[vr[i]]
                                     : variable(inst, "fmi2GetReal", vr[i], EPS_REAL);
        if (var == NULL)
            return fmi2Error;
        value[i] = *REAL_AT(inst, var);
    }
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[])
{
    Instance *inst = live(c);
    size_t i;
    CHECK_ARRAYS(inst, "fmi2GetInteger", nvr, vr, value);
    for (i = 0; i < nvr; i++) {
        const EpsVariable *var = variable(inst, "fmi2GetInteger", vr[i], EPS_INTEGER);
        if (var == NULL)
            return fmi2Error;
        value[i] = *INT_AT(inst, var);
    }
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[])
{
    Instance *inst = live(c);
    CHECK_ARRAYS(inst, "fmi2GetBoolean", nvr, vr, value);
    return nvr == 0 || variable(inst, "fmi2GetBoolean", vr[0], EPS_BOOLEAN) != NULL ? fmi2OK : fmi2Error;
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[])
{
    Instance *inst = live(c);
    size_t i;
    CHECK_ARRAYS(inst, "fmi2GetString", nvr, vr, value);
    for (i = 0; i < nvr; i++) {
        const EpsVariable *var = variable(inst, "fmi2GetString", vr[i], EPS_STRING);
        if (var == NULL)
            return fmi2Error;
        value[i] = *STRING_AT(inst, var);
    }
    return fmi2OK;
}

/* The variable vr of `type` that may be set now, or NULL with the reason logged for `call`. */
static const EpsVariable *settable_variable(Instance *inst, const char *call, fmi2ValueReference vr, int type)
{
    const EpsVariable *var = variable(inst, call, vr, type);
    return var != NULL && settable(inst, call, var) ? var : NULL;
}

/* A set is all or nothing: every value reference is checked before anything is set, as the
 * pythonfmu FMUs do ("nothing was set"). */
fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[])
{
    Instance *inst = live(c);
    size_t i;
    CHECK_ARRAYS(inst, "fmi2SetReal", nvr, vr, value);
    for (i = 0; i < nvr; i++) /* an input, as on every step, passes at once */
        if (!(vr[i] < EPS_N_VARIABLES && eps_variables[vr[i]].type == EPS_REAL &&
              eps_variables[vr[i]].causality == EPS_INPUT && inst->phase != PHASE_FAILED &&
              inst->phase != PHASE_TERMINATED) &&
            settable_variable(inst, "fmi2SetReal", vr[i], EPS_REAL) == NULL)
            return fmi2Error;
    for (i = 0; i < nvr; i++)
        *REAL_AT(inst, &eps_variables[vr[i]]) = value[i];
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[])
{
    Instance *inst = live(c);
    size_t i;
    CHECK_ARRAYS(inst, "fmi2SetInteger", nvr, vr, value);
    for (i = 0; i < nvr; i++) /* all or nothing, as fmi2SetReal */
        if (settable_variable(inst, "fmi2SetInteger", vr[i], EPS_INTEGER) == NULL)
            return fmi2Error;
    for (i = 0; i < nvr; i++)
        *INT_AT(inst, &eps_variables[vr[i]]) = value[i];
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[])
{
    Instance *inst = live(c);
    CHECK_ARRAYS(inst, "fmi2SetBoolean", nvr, vr, value);
    return nvr == 0 || variable(inst, "fmi2SetBoolean", vr[0], EPS_BOOLEAN) != NULL ? fmi2OK : fmi2Error;
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[])
{
    Instance *inst = live(c);
    size_t i;
    char **copies;
    CHECK_ARRAYS(inst, "fmi2SetString", nvr, vr, value);
    for (i = 0; i < nvr; i++) { /* all or nothing, as fmi2SetReal: the copies made first too */
        const EpsVariable *var = settable_variable(inst, "fmi2SetString", vr[i], EPS_STRING);
        if (var == NULL)
            return fmi2Error;
        if (value[i] == NULL)
            return LOG_ERROR(inst, "fmi2SetString: the value of %s is NULL; nothing was set", var->name);
    }
    if (nvr == 0)
        return fmi2OK;
    if ((copies = calloc(nvr, sizeof *copies)) == NULL)
        return LOG_ERROR(inst, "fmi2SetString: out of memory; nothing was set");
    for (i = 0; i < nvr; i++)
        if ((copies[i] = copy_text(value[i])) == NULL) {
            while (i > 0)
                free(copies[--i]);
            free(copies);
            return LOG_ERROR(inst, "fmi2SetString: out of memory; nothing was set");
        }
    for (i = 0; i < nvr; i++) {
        free(*STRING_AT(inst, &eps_variables[vr[i]]));
        *STRING_AT(inst, &eps_variables[vr[i]]) = copies[i];
    }
    free(copies);
    return fmi2OK;
}

/* ---- stepping ---------------------------------------------------------------- */

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    Instance *inst = live(c);
    char a[40], b[40], d[40], count[40], size[40];
    double resolution, limit;
    int i;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (inst == NULL)
        return fmi2Error;
    if (inst->phase != PHASE_STEP) {
        if (inst->phase == PHASE_TERMINATED)
            return LOG_ERROR(inst, "fmi2DoStep: the instance is terminated: no step can follow fmi2Terminate "
                         "(fmi2Reset starts again)");
        return LOG_ERROR(inst, "fmi2DoStep called before exitInitializationMode (the instance is %s): call "
                     "fmi2SetupExperiment, fmi2EnterInitializationMode and fmi2ExitInitializationMode first",
                     phase_names[inst->phase]);
    }
    resolution = EPS_CORE_RESOLUTION(&inst->core);
    limit = resolution > 0.0 ? EPS_MAX_INTERNAL_STEPS * resolution : DBL_MAX;
    if (!(h > 0.0 && h <= limit) || t - t != 0.0 ||
        (EPS_CORE_SAMPLED && t + h - EPS_CORE_NEXT_SAMPLE(&inst->core) > limit)) {
        real_text(t, a, sizeof a);
        real_text(h, b, sizeof b);
        if (!(h > 0.0 && h - h == 0.0))
            return LOG_ERROR(inst, "doStep(t = %s, h = %s): the step size must be finite and > 0 s", a, b);
        if (t - t != 0.0)
            return LOG_ERROR(inst, "doStep(t = %s, h = %s): the current time must be finite", a, b);
        if (EPS_CORE_SAMPLED && h <= limit) {
            real_text(EPS_CORE_NEXT_SAMPLE(&inst->core), d, sizeof d);
            return LOG_ERROR(inst, "doStep(t = %s, h = %s): the next sample is due at t = %s, so this step would "
                         "take %s samples of %s s, more than %.0f; the current time must continue from the "
                         "previous step (or from a restored state)", a, b, d,
                         eps_g((t + h - EPS_CORE_NEXT_SAMPLE(&inst->core)) / resolution, 3, count, sizeof count),
                         eps_g(resolution, 6, size, sizeof size), EPS_MAX_INTERNAL_STEPS);
        }
        return LOG_ERROR(inst, "doStep(t = %s, h = %s): the step would take %s internal steps of %s s, more than "
                     "%.0f; take shorter communication steps", a, b, eps_g(h / resolution, 3, count, sizeof count),
                     eps_g(resolution, 6, size, sizeof size), EPS_MAX_INTERNAL_STEPS);
    }
    {
        /* The communication point is where the last step ended (the start time before the first),
         * within EPS_TIME_TOLERANCE relative (absolute below 1 s): the Python adapter's check. */
        double expected = inst->have_last ? inst->last_t + inst->last_h : inst->start_time;
        if (fabs(t - expected) > EPS_TIME_TOLERANCE * (fabs(expected) > 1.0 ? fabs(expected) : 1.0)) {
            real_text(t, a, sizeof a);
            real_text(h, b, sizeof b);
            real_text(expected, d, sizeof d);
            return LOG_ERROR(inst, "doStep(t = %s, h = %s): the communication point must be where the last step "
                         "ended, t = %s (within 1e-09 relative); restore a saved FMU state to go elsewhere",
                         a, b, d);
        }
    }
    for (i = 0; i < EPS_N_REAL_INPUTS; i++) {
        const EpsVariable *var = &eps_variables[eps_real_inputs[i]];
        double x = *REAL_AT(inst, var);
        if (x - x != 0.0) {
            real_text(x, a, sizeof a);
            real_text(t, b, sizeof b);
            return LOG_ERROR(inst, "input %s = %s at t = %s is not finite; the step was not taken and the "
                             "state is unchanged", var->name, a, b);
        }
    }
    {
        char why[EPS_MESSAGE_SIZE / 2];
        if (EPS_CORE_REFUSAL(&inst->core, t, why, sizeof why))
            return LOG_ERROR(inst, "%s; the step was not taken and the state is unchanged", why);
    }
    if (EPS_CORE_STEP(&inst->core, t, h)) {
        real_text(t, a, sizeof a);
        real_text(h, b, sizeof b);
        return LOG_ERROR(inst, "doStep(t = %s, h = %s): the inputs, all finite, would make the state or an output "
                     "non-finite (they are out of the range the model can compute); the step was not taken "
                     "and the state is unchanged", a, b);
    }
    inst->have_last = 1;
    inst->last_t = t;
    inst->last_h = h;
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c)
{
    return LOG_ERROR(live(c), "fmi2CancelStep: this FMU does not step asynchronously");
}

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[])
{
    (void)vr, (void)nvr, (void)order, (void)value;
    return LOG_ERROR(live(c), "fmi2SetRealInputDerivatives: not supported (canInterpolateInputs=\"false\")");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[])
{
    (void)vr, (void)nvr, (void)order, (void)value;
    return LOG_ERROR(live(c), "fmi2GetRealOutputDerivatives: not supported (maxOutputDerivativeOrder=0)");
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[])
{
    (void)vUnknown_ref, (void)nUnknown, (void)vKnown_ref, (void)nKnown, (void)dvKnown, (void)dvUnknown;
    return LOG_ERROR(live(c), "fmi2GetDirectionalDerivative: not supported "
                 "(providesDirectionalDerivative=\"false\")");
}

static fmi2Status no_status(fmi2Component c, const char *call)
{
    return LOG_ERROR(live(c), "%s: this FMU steps synchronously: there is no pending status to ask for", call);
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value)
{
    (void)s, (void)value;
    return no_status(c, "fmi2GetStatus");
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value)
{
    Instance *inst = live(c);
    if (inst != NULL && s == fmi2LastSuccessfulTime && value != NULL) {
        *value = inst->have_last ? inst->last_t + inst->last_h : inst->start_time;
        return fmi2OK;
    }
    return no_status(c, "fmi2GetRealStatus");
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value)
{
    (void)s, (void)value;
    return no_status(c, "fmi2GetIntegerStatus");
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value)
{
    if (live(c) != NULL && s == fmi2Terminated && value != NULL) {
        *value = fmi2False; /* the FMU never asks to end the simulation */
        return fmi2OK;
    }
    return no_status(c, "fmi2GetBooleanStatus");
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value)
{
    (void)s, (void)value;
    return no_status(c, "fmi2GetStringStatus");
}

/* ---- FMU state --------------------------------------------------------------- */

/* A saved state is its serialised form; the layout (native byte order):
 *   magic "EPSNFMU" + NUL (8) | version (uint32) | model-name length (uint32) | total size (uint64)
 *   | GUID (EPS_GUID_SIZE bytes, NUL padded) | core size (uint64) | phase, have_last (int32 each)
 *   | start_time, last_t, last_h (double each) | core bytes | per String variable: length (uint64), bytes
 *   | checksum (uint64): FNV-1a 64 of every byte before it, so that a damaged state is refused
 */
#define STATE_MAGIC "EPSNFMU"
#define STATE_VERSION 2u
#define STATE_CHECKSUM 8
#define EPS_GUID_SIZE 64
#define STATE_HEADER (8 + 4 + 4 + 8 + EPS_GUID_SIZE + 8 + 4 + 4 + 3 * 8)

typedef struct SavedState {
    size_t size;
    unsigned char *bytes;
} SavedState;

static size_t state_size(const Instance *inst)
{
    size_t n = STATE_HEADER + sizeof(EpsCore) + STATE_CHECKSUM;
    int i;
    for (i = 0; i < EPS_N_VARIABLES; i++)
        if (eps_variables[i].type == EPS_STRING)
            n += 8 + strlen(*(char *const *)((const char *)&inst->core + eps_variables[i].offset));
    return n;
}

static void put(unsigned char **p, const void *data, size_t n)
{
    memcpy(*p, data, n);
    *p += n;
}

/* FNV-1a, 64 bits, of n bytes. */
static unsigned long long fnv1a(const unsigned char *bytes, size_t n)
{
    unsigned long long hash = 14695981039346656037ull;
    size_t i;
    for (i = 0; i < n; i++)
        hash = (hash ^ bytes[i]) * 1099511628211ull;
    return hash;
}

static void serialise(const Instance *inst, unsigned char *bytes, size_t size)
{
    unsigned long long checksum;
    EpsCore core;
    unsigned char *p = bytes;
    char guid[EPS_GUID_SIZE];
    unsigned int version = STATE_VERSION, name_length = (unsigned int)strlen(EPS_MODEL_NAME);
    unsigned long long total = size, core_size = sizeof(EpsCore);
    int phase = inst->phase, have_last = inst->have_last, i;
    memset(guid, 0, sizeof guid);
    strncpy(guid, EPS_GUID, sizeof guid - 1);
    put(&p, STATE_MAGIC, 8);
    put(&p, &version, 4);
    put(&p, &name_length, 4);
    put(&p, &total, 8);
    put(&p, guid, sizeof guid);
    put(&p, &core_size, 8);
    put(&p, &phase, 4);
    put(&p, &have_last, 4);
    put(&p, &inst->start_time, 8);
    put(&p, &inst->last_t, 8);
    put(&p, &inst->last_h, 8);
    /* The core's bytes without its pointers, which mean nothing outside this instance
     * (the texts follow; what the pointers held is derived again on restore). */
    memcpy(&core, &inst->core, sizeof core);
    for (i = 0; i < EPS_N_VARIABLES; i++)
        if (eps_variables[i].type == EPS_STRING)
            *(char **)((char *)&core + eps_variables[i].offset) = NULL;
    EPS_CORE_SCRUB(&core);
    put(&p, &core, sizeof(EpsCore));
    for (i = 0; i < EPS_N_VARIABLES; i++)
        if (eps_variables[i].type == EPS_STRING) {
            const char *text = *(char *const *)((const char *)&inst->core + eps_variables[i].offset);
            unsigned long long n = strlen(text);
            put(&p, &n, 8);
            put(&p, text, (size_t)n);
        }
    checksum = fnv1a(bytes, size - STATE_CHECKSUM);
    put(&p, &checksum, STATE_CHECKSUM);
}

/* Check a serialised state; NULL if it is usable, else why not. */
static const char *state_problem(const unsigned char *bytes, size_t size)
{
    char guid[EPS_GUID_SIZE];
    unsigned int version;
    unsigned long long total, core_size, n, checksum;
    int phase, i;
    size_t at = STATE_HEADER + sizeof(EpsCore), end;
    if (bytes == NULL)
        return "it is NULL";
    if (size < STATE_HEADER)
        return "it is too short to be an FMU state of this FMU";
    if (memcmp(bytes, STATE_MAGIC, 8) != 0)
        return "it is not a serialised FMU state of an eps-cosim native FMU";
    memcpy(&version, bytes + 8, 4);
    if (version != STATE_VERSION)
        return "it was saved by another version of this FMU's state format";
    memcpy(&total, bytes + 16, 8);
    if (total != size)
        return "its size does not match the size it was saved with (truncated or padded)";
    memcpy(guid, bytes + 24, sizeof guid);
    memset(guid + sizeof guid - 1, 0, 1);
    if (strcmp(guid, EPS_GUID) != 0)
        return "it was saved by another model or another build (the GUID differs)";
    memcpy(&core_size, bytes + 24 + EPS_GUID_SIZE, 8);
    memcpy(&phase, bytes + 32 + EPS_GUID_SIZE, 4);
    if (core_size != sizeof(EpsCore))
        return "it was saved on another platform (the state layout differs)";
    if (size < STATE_HEADER + sizeof(EpsCore) + STATE_CHECKSUM)
        return "it is too short to be an FMU state of this FMU";
    end = size - STATE_CHECKSUM;
    memcpy(&checksum, bytes + end, STATE_CHECKSUM);
    if (checksum != fnv1a(bytes, end))
        return "its checksum (FNV-1a 64 over every byte before it) does not match: the state was damaged";
    if (phase < PHASE_INSTANTIATED || phase > PHASE_TERMINATED)
        return "its life-cycle phase is not valid";
    for (i = 0; i < EPS_N_VARIABLES; i++)
        if (eps_variables[i].type == EPS_STRING) {
            if (end - at < 8)
                return "it is truncated";
            memcpy(&n, bytes + at, 8);
            at += 8;
            if (n > end - at || memchr(bytes + at, '\0', (size_t)n) != NULL)
                return "a text value in it is damaged";
            at += (size_t)n;
        }
    return at == end ? NULL : "it has bytes after its end";
}

/* Why a restored core (of a state in `phase`) is not one this FMU can have reached, into buf, or
 * "": once initialised, every Real finite and every parameter in its range (as at
 * fmi2ExitInitializationMode), and what the model derives from them as it derives it. */
static void restored_problem(const EpsCore *core, int phase, char *buf, size_t n)
{
    char value[40];
    int i;
    buf[0] = '\0';
    if (phase == PHASE_INSTANTIATED || phase == PHASE_INITIALIZATION)
        return; /* checked at fmi2ExitInitializationMode */
    problems(core, buf, n);
    for (i = 0; buf[0] == '\0' && i < EPS_N_VARIABLES; i++) {
        const EpsVariable *var = &eps_variables[i];
        double x;
        if (var->type != EPS_REAL || var->causality != EPS_OUTPUT)
            continue;
        x = CORE_REAL(core, var);
        if (x - x != 0.0) {
            real_text(x, value, sizeof value);
            snprintf(buf, n, "output %s = %s is not finite", var->name, value);
        }
    }
    if (buf[0] == '\0')
        (void)EPS_CORE_STATE_CHECK(core, buf, n);
}

/* Replace the instance's state with a checked serialised one; 1 if out of memory, 2 if what it
 * holds is not a state this FMU can have reached (why in `why`); the state is unchanged then. */
static int deserialise(Instance *inst, const unsigned char *bytes, char *why, size_t why_size)
{
    int phase;
    EpsCore core;
    char *strings[EPS_N_VARIABLES];
    const unsigned char *p = bytes + STATE_HEADER + sizeof(EpsCore);
    unsigned long long n;
    int i, j;
    memcpy(&core, bytes + STATE_HEADER, sizeof core);
    for (i = 0; i < EPS_N_VARIABLES; i++) {
        strings[i] = NULL;
        if (eps_variables[i].type != EPS_STRING)
            continue;
        memcpy(&n, p, 8);
        p += 8;
        strings[i] = (char *)malloc((size_t)n + 1);
        if (strings[i] == NULL) {
            for (j = 0; j < i; j++)
                free(strings[j]);
            return 1;
        }
        memcpy(strings[i], p, (size_t)n);
        strings[i][n] = '\0';
        p += n;
    }
    for (i = 0; i < EPS_N_VARIABLES; i++)
        if (eps_variables[i].type == EPS_STRING)
            *(char **)((char *)&core + eps_variables[i].offset) = strings[i];
    if (EPS_CORE_REDERIVE(&core)) {
        for (i = 0; i < EPS_N_VARIABLES; i++)
            free(strings[i]);
        return 1;
    }
    memcpy(&phase, bytes + 32 + EPS_GUID_SIZE, 4);
    restored_problem(&core, phase, why, why_size);
    if (why[0] != '\0') {
        EPS_CORE_RELEASE(&core);
        for (i = 0; i < EPS_N_VARIABLES; i++)
            free(strings[i]);
        return 2;
    }
    release_core(inst);
    memcpy(&inst->core, &core, sizeof core);
    memcpy(&inst->phase, bytes + 32 + EPS_GUID_SIZE, 4);
    memcpy(&inst->have_last, bytes + 36 + EPS_GUID_SIZE, 4);
    memcpy(&inst->start_time, bytes + 40 + EPS_GUID_SIZE, 8);
    memcpy(&inst->last_t, bytes + 48 + EPS_GUID_SIZE, 8);
    memcpy(&inst->last_h, bytes + 56 + EPS_GUID_SIZE, 8);
    return 0;
}

static SavedState *save(Instance *inst, SavedState *reuse)
{
    size_t size = state_size(inst);
    SavedState *state = reuse != NULL ? reuse : (SavedState *)calloc(1, sizeof *state);
    unsigned char *bytes;
    if (state == NULL)
        return NULL;
    bytes = (unsigned char *)malloc(size);
    if (bytes == NULL) {
        if (reuse == NULL)
            free(state);
        return NULL;
    }
    serialise(inst, bytes, size);
    free(state->bytes);
    state->bytes = bytes;
    state->size = size;
    return state;
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate)
{
    Instance *inst = live(c);
    SavedState *state;
    if (inst == NULL)
        return fmi2Error;
    if (FMUstate == NULL)
        return LOG_ERROR(inst, "fmi2GetFMUstate: FMUstate is NULL");
    state = save(inst, (SavedState *)*FMUstate);
    if (state == NULL)
        return LOG_ERROR(inst, "fmi2GetFMUstate: out of memory");
    *FMUstate = state;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate)
{
    Instance *inst = live(c);
    const SavedState *state = (const SavedState *)FMUstate;
    const char *why;
    char found[EPS_MESSAGE_SIZE];
    if (inst == NULL)
        return fmi2Error;
    if (state == NULL)
        return LOG_ERROR(inst, "fmi2SetFMUstate: the FMU state is NULL");
    why = state_problem(state->bytes, state->size);
    if (why != NULL)
        return LOG_ERROR(inst, "fmi2SetFMUstate: the FMU state cannot be used: %s", why);
    switch (deserialise(inst, state->bytes, found, sizeof found)) {
    case 1:
        return LOG_ERROR(inst, "fmi2SetFMUstate: out of memory; the state is unchanged");
    case 2:
        return LOG_ERROR(inst, "fmi2SetFMUstate: the FMU state cannot be used: %s; the state is unchanged", found);
    }
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate)
{
    SavedState *state;
    (void)c;
    if (FMUstate == NULL || *FMUstate == NULL)
        return fmi2OK;
    state = (SavedState *)*FMUstate;
    free(state->bytes);
    free(state);
    *FMUstate = NULL;
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size)
{
    Instance *inst = live(c);
    if (inst == NULL)
        return fmi2Error;
    if (FMUstate == NULL || size == NULL)
        return LOG_ERROR(inst, "fmi2SerializedFMUstateSize: NULL FMU state or size");
    *size = ((const SavedState *)FMUstate)->size;
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size)
{
    Instance *inst = live(c);
    const SavedState *state = (const SavedState *)FMUstate;
    if (inst == NULL)
        return fmi2Error;
    if (state == NULL || serializedState == NULL)
        return LOG_ERROR(inst, "fmi2SerializeFMUstate: NULL FMU state or buffer");
    if (size < state->size)
        return LOG_ERROR(inst, "fmi2SerializeFMUstate: the buffer has %lu bytes; the state needs %lu "
                     "(fmi2SerializedFMUstateSize)", (unsigned long)size, (unsigned long)state->size);
    memcpy(serializedState, state->bytes, state->size);
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate)
{
    Instance *inst = live(c);
    SavedState *state;
    unsigned char *bytes;
    const char *why;
    if (inst == NULL)
        return fmi2Error;
    if (FMUstate == NULL)
        return LOG_ERROR(inst, "fmi2DeSerializeFMUstate: FMUstate is NULL");
    why = state_problem((const unsigned char *)serializedState, size);
    if (why != NULL)
        return LOG_ERROR(inst, "fmi2DeSerializeFMUstate: the serialised state cannot be used: %s", why);
    bytes = (unsigned char *)malloc(size);
    if (bytes == NULL)
        return LOG_ERROR(inst, "fmi2DeSerializeFMUstate: out of memory");
    memcpy(bytes, serializedState, size);
    /* A state given back (one this FMU returned before and that was not freed) is reused, as
     * fmi2GetFMUstate reuses it, rather than overwritten and lost. */
    state = (SavedState *)*FMUstate;
    if (state == NULL) {
        state = (SavedState *)calloc(1, sizeof *state);
        if (state == NULL) {
            free(bytes);
            return LOG_ERROR(inst, "fmi2DeSerializeFMUstate: out of memory");
        }
    } else {
        free(state->bytes);
    }
    state->bytes = bytes;
    state->size = size;
    *FMUstate = state;
    return fmi2OK;
}
