/*
 * The FMI-independent part of an eps-cosim native FMU (see eps_instance.h): one file for every
 * model and both FMI versions.  The model it serves comes from eps_model.h, generated from the
 * model's variable declarations (the cores in cosim/models) together with its modelDescription.xml;
 * the physics is in the model's core file (eps_plant.c, ...), plain C with no FMI in it; the FMI
 * functions are in eps_fmi2.c or eps_fmi3.c.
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

#include "eps_format.h"
#include "eps_instance.h"

/* A doStep that would need more internal steps than this (RK4 sub-steps of
 * h_max, controller samples of Ts) is refused instead of running for hours. */
#define EPS_MAX_INTERNAL_STEPS 10000000.0

/* How far (relative, absolute below 1 s) a communication point may be from where the last step
 * ended: rounding (the master's start + i*step against this FMU's t + h). */
#define EPS_TIME_TOLERANCE 1e-9

typedef EpsInstance Instance;

static const char *const phase_names[] = {
    "", "instantiated", "initialization mode", "step mode", "terminated", "failed"};

static const char *const category_names[] = {
    "logStatusWarning", "logStatusDiscard", "logStatusError", "logStatusFatal", "logAll"};
#define N_CATEGORIES 5
#define CATEGORY_ERROR 2
#define ALL_CATEGORIES 0x1fu

/* The instance's phase in words (the failed one says what may follow). */
static const char *phase_name(const Instance *inst)
{
    return inst->phase == EPS_PHASE_FAILED ? inst->api->failed : phase_names[inst->phase];
}

/* ---- live instances ------------------------------------------------------------ */

/* Every instance an instantiation returned and that is not freed, in blocks of slots
 * that are never moved or freed: a call on any other pointer (a freed instance, freed twice) is
 * an error, quietly (it has no logger).  Looking up takes no lock (a live instance's slot does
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

EpsInstance *eps_live(void *c)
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
 * only with logging on and their category enabled. */
static void log_text(const Instance *inst, int status, int category, const char *fmt, va_list args)
{
    char text[EPS_MESSAGE_SIZE];
    if (inst == NULL || inst->logger == NULL)
        return;
    if (status < EPS_WARNING && !(inst->logging_on && (inst->categories & (1u << category))))
        return;
    vsnprintf(text, sizeof text, fmt, args);
    inst->logger(inst, status, category_names[category], text);
}

void eps_info(const Instance *inst, const char *fmt, ...)
{
    va_list args;
    va_start(args, fmt);
    log_text(inst, EPS_OK, N_CATEGORIES - 1, fmt, args);
    va_end(args);
}

int eps_error(const Instance *inst, const char *fmt, ...)
{
    va_list args;
    va_start(args, fmt);
    log_text(inst, EPS_ERROR, CATEGORY_ERROR, fmt, args);
    va_end(args);
    return EPS_ERROR;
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

/* The variable of value reference vr, or NULL with why not logged for `call`: none has it, or it is
 * not of `type` (named `type_name`, a type of the standard that this FMU may have no variable of). */
static const EpsVariable *typed_variable(Instance *inst, const char *call, unsigned int vr, int type,
                                         const char *type_name)
{
    if (vr == EPS_N_VARIABLES && inst->api->has_time) {
        eps_error(inst, "%s: value reference %u is time, the independent variable, a %s: it can only be got, "
                  "with %sGet%s", call, vr, inst->api->type_names[EPS_REAL], inst->api->prefix,
                  inst->api->type_names[EPS_REAL]);
        return NULL;
    }
    if (vr >= EPS_N_VARIABLES) {
        eps_error(inst, "%s: no variable has value reference %u (this FMU has 0 to %d)", call, vr,
              EPS_N_VARIABLES - 1);
        return NULL;
    }
    if (eps_variables[vr].type != type) {
        eps_error(inst, "%s: value reference %u is %s, a %s, not a %s", call, vr, eps_variables[vr].name,
              inst->api->type_names[eps_variables[vr].type], type_name);
        return NULL;
    }
    return &eps_variables[vr];
}

static const EpsVariable *variable(Instance *inst, const char *call, unsigned int vr, int type)
{
    return typed_variable(inst, call, vr, type, inst->api->type_names[type]);
}

/* Whether var may be set now; logs why not. */
static int settable(Instance *inst, const char *call, const EpsVariable *var)
{
    if (var->causality == EPS_OUTPUT) {
        eps_error(inst, "%s: %s is an output: it cannot be set", call, var->name);
        return 0;
    }
    if (inst->phase == EPS_PHASE_FAILED || inst->phase == EPS_PHASE_TERMINATED) {
        eps_error(inst, "%s: %s cannot be set: the instance is %s", call, var->name, phase_name(inst));
        return 0;
    }
    if (var->causality == EPS_PARAMETER && inst->phase != EPS_PHASE_INSTANTIATED &&
        inst->phase != EPS_PHASE_INITIALIZATION) {
        eps_error(inst, "%s: %s is a parameter (variability fixed): it cannot change after "
              "%sExitInitializationMode", call, var->name, inst->api->prefix);
        return 0;
    }
    return 1;
}

/* ---- creation and destruction -------------------------------------------------- */

Instance *eps_instance_new(const EpsApi *api, EpsLogger logger, void (*host_logger)(void), void *environment,
                           const char *name, char *resource_path, int logging_on, const char *call)
{
    Instance probe, *inst;
    memset(&probe, 0, sizeof probe);
    probe.api = api;
    probe.logger = logger;
    probe.host_logger = host_logger;
    probe.host_environment = environment;
    probe.instance_name = (char *)(name != NULL ? name : "");
    inst = (Instance *)calloc(1, sizeof *inst);
    if (inst == NULL || (inst->instance_name = copy_text(probe.instance_name)) == NULL) {
        free(inst);
        free(resource_path);
        eps_error(&probe, "%s: out of memory", call);
        return NULL;
    }
    inst->api = api;
    inst->logger = logger;
    inst->host_logger = host_logger;
    inst->host_environment = environment;
    inst->resource_path = resource_path;
    inst->logging_on = logging_on ? 1 : 0;
    inst->categories = ALL_CATEGORIES;
    inst->phase = EPS_PHASE_INSTANTIATED;
    if (resource_path != NULL)
        eps_info(inst, "%s: resources at '%s' (this FMU reads none)", call, resource_path);
    if (reset_core(inst) || register_instance(inst, 1)) {
        release_core(inst);
        free(inst->resource_path);
        free(inst->instance_name);
        free(inst);
        eps_error(&probe, "%s: out of memory", call);
        return NULL;
    }
    return inst;
}

void eps_instance_free(void *c)
{
    Instance *inst = (Instance *)c;
    if (inst == NULL || register_instance(inst, 0))
        return; /* NULL, or freed already: nothing to free */
    release_core(inst);
    free(inst->resource_path);
    free(inst->instance_name);
    free(inst);
}

int eps_set_debug_logging(void *c, const char *call, int logging_on, size_t n, const char *const categories[])
{
    Instance *inst = eps_live(c);
    unsigned chosen = 0;
    size_t i;
    int j;
    if (inst == NULL)
        return EPS_ERROR;
    if (n > 0 && categories == NULL)
        return eps_error(inst, "%s: %u categories but categories is NULL", call, (unsigned)n);
    for (i = 0; i < n; i++) {
        for (j = 0; j < N_CATEGORIES; j++)
            if (categories[i] != NULL && strcmp(categories[i], category_names[j]) == 0)
                break;
        if (j == N_CATEGORIES)
            return eps_error(inst, "%s: unknown log category '%s'; the categories are "
                         "logStatusWarning, logStatusDiscard, logStatusError, logStatusFatal, logAll",
                         call, categories[i] != NULL ? categories[i] : "(NULL)");
        chosen |= j == N_CATEGORIES - 1 ? ALL_CATEGORIES : 1u << j;
    }
    inst->logging_on = logging_on ? 1 : 0;
    inst->categories = n > 0 ? chosen : ALL_CATEGORIES;
    return EPS_OK;
}

/* ---- initialisation ---------------------------------------------------------- */

static int wrong_phase(Instance *inst, const char *call, const char *needed)
{
    return eps_error(inst, "%s: the instance is %s; %s", call, phase_name(inst), needed);
}

int eps_set_start_time(void *c, const char *call, double start_time)
{
    Instance *inst = eps_live(c);
    if (inst == NULL)
        return EPS_ERROR;
    if (inst->phase != EPS_PHASE_INSTANTIATED) {
        char needed[120];
        snprintf(needed, sizeof needed, "it must be called right after %s or %sReset", inst->api->instantiate,
                 inst->api->prefix);
        return wrong_phase(inst, call, needed);
    }
    inst->start_time = start_time;
    return EPS_OK;
}

int eps_enter_initialization(void *c, const char *call)
{
    Instance *inst = eps_live(c);
    if (inst == NULL)
        return EPS_ERROR;
    if (inst->phase != EPS_PHASE_INSTANTIATED) {
        char needed[120];
        snprintf(needed, sizeof needed, "it must follow %s or %sReset", inst->api->instantiate, inst->api->prefix);
        return wrong_phase(inst, call, needed);
    }
    inst->phase = EPS_PHASE_INITIALIZATION;
    return EPS_OK;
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

int eps_exit_initialization(void *c, const char *call)
{
    Instance *inst = eps_live(c);
    char found[EPS_MESSAGE_SIZE], value[40];
    int i, failed;
    if (inst == NULL)
        return EPS_ERROR;
    if (inst->phase != EPS_PHASE_INITIALIZATION) {
        char needed[80];
        snprintf(needed, sizeof needed, "call %sEnterInitializationMode first", inst->api->prefix);
        return wrong_phase(inst, call, needed);
    }
    if (inst->start_time - inst->start_time != 0.0) {
        real_text(inst->start_time, value, sizeof value);
        inst->phase = EPS_PHASE_FAILED;
        return eps_error(inst, "start time %s (%s) is not finite", value, inst->api->start_call);
    }
    problems(&inst->core, found, sizeof found);
    if (found[0] != '\0') {
        inst->phase = EPS_PHASE_FAILED;
        return eps_error(inst, "%s: %s", EPS_MODEL_NAME, found);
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
            inst->phase = EPS_PHASE_FAILED;
            return eps_error(inst, "%s: the start time %s s is too far from zero for the sample time Ts = %s s: "
                             "doubles there are %s s apart, so its samples cannot be told apart",
                             EPS_MODEL_NAME, value, period, apart);
        }
    }
    memcpy(&inst->backup, &inst->core, sizeof inst->core);
    failed = EPS_CORE_SETUP(&inst->core, inst->start_time);
    if (failed == 1) {
        EPS_CORE_RELEASE(&inst->core);
        memcpy(&inst->core, &inst->backup, sizeof inst->core);
        inst->phase = EPS_PHASE_FAILED;
        return eps_error(inst, "%s: out of memory in %s", EPS_MODEL_NAME, call);
    }
    if (failed) {
        EPS_CORE_RELEASE(&inst->core);
        memcpy(&inst->core, &inst->backup, sizeof inst->core);
        inst->phase = EPS_PHASE_FAILED;
        return eps_error(inst, "%s: the parameters and start inputs, all finite, give a non-finite initial "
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
                inst->phase = EPS_PHASE_FAILED;
                return eps_error(inst, "%s: the parameters and start inputs, all finite, give the initial output "
                             "%s = %s: they are out of the range the model can compute", EPS_MODEL_NAME,
                             var->name, value);
            }
        }
    }
    inst->phase = EPS_PHASE_STEP;
    inst->have_last = 0;
    return EPS_OK;
}

int eps_terminate(void *c, const char *call)
{
    Instance *inst = eps_live(c);
    if (inst == NULL)
        return EPS_ERROR;
    if (inst->phase != EPS_PHASE_STEP && inst->phase != EPS_PHASE_INITIALIZATION)
        return wrong_phase(inst, call, "only an initialised instance can be terminated");
    inst->phase = EPS_PHASE_TERMINATED;
    return EPS_OK;
}

int eps_reset(void *c, const char *call)
{
    Instance *inst = eps_live(c);
    if (inst == NULL)
        return EPS_ERROR;
    release_core(inst);
    inst->phase = EPS_PHASE_INSTANTIATED;
    inst->start_time = 0.0;
    inst->have_last = 0;
    if (reset_core(inst)) {
        inst->phase = EPS_PHASE_FAILED;
        return eps_error(inst, "%s: out of memory", call);
    }
    return EPS_OK;
}
/* ---- getting and setting values ---------------------------------------------- */

#define CHECK_ARRAYS(inst, call, nvr, vr, values)                                                  \
    do {                                                                                           \
        if ((inst) == NULL)                                                                        \
            return EPS_ERROR;                                                                      \
        if ((nvr) > 0 && ((vr) == NULL || (values) == NULL))                                       \
            return eps_error((inst), "%s: %u value references but a NULL array", (call), (unsigned)(nvr)); \
    } while (0)

int eps_get_real(void *c, const char *call, const unsigned int vr[], size_t nvr, double value[])
{
    Instance *inst = eps_live(c);
    size_t i;
    CHECK_ARRAYS(inst, call, nvr, vr, value);
    for (i = 0; i < nvr; i++) {
        const EpsVariable *var;
        if (vr[i] == EPS_N_VARIABLES && inst->api->has_time) {
            value[i] = eps_last_time(inst);
            continue;
        }
        var = vr[i] < EPS_N_VARIABLES && eps_variables[vr[i]].type == EPS_REAL ? &eps_variables[vr[i]]
                                                                               : variable(inst, call, vr[i], EPS_REAL);
        if (var == NULL)
            return EPS_ERROR;
        value[i] = *REAL_AT(inst, var);
    }
    return EPS_OK;
}

int eps_get_integer(void *c, const char *call, const unsigned int vr[], size_t nvr, int value[])
{
    Instance *inst = eps_live(c);
    size_t i;
    CHECK_ARRAYS(inst, call, nvr, vr, value);
    for (i = 0; i < nvr; i++) {
        const EpsVariable *var = variable(inst, call, vr[i], EPS_INTEGER);
        if (var == NULL)
            return EPS_ERROR;
        value[i] = *INT_AT(inst, var);
    }
    return EPS_OK;
}

int eps_get_string(void *c, const char *call, const unsigned int vr[], size_t nvr, const char *value[])
{
    Instance *inst = eps_live(c);
    size_t i;
    CHECK_ARRAYS(inst, call, nvr, vr, value);
    for (i = 0; i < nvr; i++) {
        const EpsVariable *var = variable(inst, call, vr[i], EPS_STRING);
        if (var == NULL)
            return EPS_ERROR;
        value[i] = *STRING_AT(inst, var);
    }
    return EPS_OK;
}

int eps_check_type(void *c, const char *call, const unsigned int vr[], size_t nvr, const void *values,
                   const char *type_name)
{
    Instance *inst = eps_live(c);
    CHECK_ARRAYS(inst, call, nvr, vr, values);
    /* No variable has a type this is called for (EPS_N_VARIABLES + 1 matches none). */
    return nvr == 0 || typed_variable(inst, call, vr[0], EPS_N_VARIABLES + 1, type_name) != NULL ? EPS_OK
                                                                                                 : EPS_ERROR;
}

/* The variable vr of `type` that may be set now, or NULL with the reason logged for `call`. */
static const EpsVariable *settable_variable(Instance *inst, const char *call, unsigned int vr, int type)
{
    const EpsVariable *var = variable(inst, call, vr, type);
    return var != NULL && settable(inst, call, var) ? var : NULL;
}

/* A set is all or nothing: every value reference is checked before anything is set, as the
 * pythonfmu FMUs do ("nothing was set"). */
int eps_set_real(void *c, const char *call, const unsigned int vr[], size_t nvr, const double value[])
{
    Instance *inst = eps_live(c);
    size_t i;
    CHECK_ARRAYS(inst, call, nvr, vr, value);
    for (i = 0; i < nvr; i++) /* an input, as on every step, passes at once */
        if (!(vr[i] < EPS_N_VARIABLES && eps_variables[vr[i]].type == EPS_REAL &&
              eps_variables[vr[i]].causality == EPS_INPUT && inst->phase != EPS_PHASE_FAILED &&
              inst->phase != EPS_PHASE_TERMINATED) &&
            settable_variable(inst, call, vr[i], EPS_REAL) == NULL)
            return EPS_ERROR;
    for (i = 0; i < nvr; i++)
        *REAL_AT(inst, &eps_variables[vr[i]]) = value[i];
    return EPS_OK;
}

int eps_set_integer(void *c, const char *call, const unsigned int vr[], size_t nvr, const int value[])
{
    Instance *inst = eps_live(c);
    size_t i;
    CHECK_ARRAYS(inst, call, nvr, vr, value);
    for (i = 0; i < nvr; i++) /* all or nothing, as eps_set_real */
        if (settable_variable(inst, call, vr[i], EPS_INTEGER) == NULL)
            return EPS_ERROR;
    for (i = 0; i < nvr; i++)
        *INT_AT(inst, &eps_variables[vr[i]]) = value[i];
    return EPS_OK;
}

int eps_set_string(void *c, const char *call, const unsigned int vr[], size_t nvr, const char *const value[])
{
    Instance *inst = eps_live(c);
    size_t i;
    char **copies;
    CHECK_ARRAYS(inst, call, nvr, vr, value);
    for (i = 0; i < nvr; i++) { /* all or nothing, as eps_set_real: the copies made first too */
        const EpsVariable *var = settable_variable(inst, call, vr[i], EPS_STRING);
        if (var == NULL)
            return EPS_ERROR;
        if (value[i] == NULL)
            return eps_error(inst, "%s: the value of %s is NULL; nothing was set", call, var->name);
    }
    if (nvr == 0)
        return EPS_OK;
    if ((copies = calloc(nvr, sizeof *copies)) == NULL)
        return eps_error(inst, "%s: out of memory; nothing was set", call);
    for (i = 0; i < nvr; i++)
        if ((copies[i] = copy_text(value[i])) == NULL) {
            while (i > 0)
                free(copies[--i]);
            free(copies);
            return eps_error(inst, "%s: out of memory; nothing was set", call);
        }
    for (i = 0; i < nvr; i++) {
        free(*STRING_AT(inst, &eps_variables[vr[i]]));
        *STRING_AT(inst, &eps_variables[vr[i]]) = copies[i];
    }
    free(copies);
    return EPS_OK;
}

/* ---- stepping ---------------------------------------------------------------- */

int eps_do_step(void *c, const char *call, double t, double h)
{
    Instance *inst = eps_live(c);
    char a[40], b[40], d[40], count[40], size[40];
    double resolution, limit;
    int i;
    if (inst == NULL)
        return EPS_ERROR;
    if (inst->phase != EPS_PHASE_STEP) {
        if (inst->phase == EPS_PHASE_TERMINATED)
            return eps_error(inst, "%s: the instance is terminated: no step can follow %sTerminate "
                         "(%sReset starts again)", call, inst->api->prefix, inst->api->prefix);
        return eps_error(inst, "%s called before exitInitializationMode (the instance is %s): call %s first",
                     call, phase_name(inst), inst->api->before_step);
    }
    resolution = EPS_CORE_RESOLUTION(&inst->core);
    limit = resolution > 0.0 ? EPS_MAX_INTERNAL_STEPS * resolution : DBL_MAX;
    if (!(h > 0.0 && h <= limit) || t - t != 0.0 ||
        (EPS_CORE_SAMPLED && t + h - EPS_CORE_NEXT_SAMPLE(&inst->core) > limit)) {
        real_text(t, a, sizeof a);
        real_text(h, b, sizeof b);
        if (!(h > 0.0 && h - h == 0.0))
            return eps_error(inst, "doStep(t = %s, h = %s): the step size must be finite and > 0 s", a, b);
        if (t - t != 0.0)
            return eps_error(inst, "doStep(t = %s, h = %s): the current time must be finite", a, b);
        if (EPS_CORE_SAMPLED && h <= limit) {
            real_text(EPS_CORE_NEXT_SAMPLE(&inst->core), d, sizeof d);
            return eps_error(inst, "doStep(t = %s, h = %s): the next sample is due at t = %s, so this step would "
                         "take %s samples of %s s, more than %.0f; the current time must continue from the "
                         "previous step (or from a restored state)", a, b, d,
                         eps_g((t + h - EPS_CORE_NEXT_SAMPLE(&inst->core)) / resolution, 3, count, sizeof count),
                         eps_g(resolution, 6, size, sizeof size), EPS_MAX_INTERNAL_STEPS);
        }
        return eps_error(inst, "doStep(t = %s, h = %s): the step would take %s internal steps of %s s, more than "
                     "%.0f; take shorter communication steps", a, b, eps_g(h / resolution, 3, count, sizeof count),
                     eps_g(resolution, 6, size, sizeof size), EPS_MAX_INTERNAL_STEPS);
    }
    {
        /* The communication point is where the last step ended (the start time before the first),
         * within EPS_TIME_TOLERANCE relative (absolute below 1 s): the Python adapter's check. */
        double expected = eps_last_time(inst);
        if (fabs(t - expected) > EPS_TIME_TOLERANCE * (fabs(expected) > 1.0 ? fabs(expected) : 1.0)) {
            real_text(t, a, sizeof a);
            real_text(h, b, sizeof b);
            real_text(expected, d, sizeof d);
            return eps_error(inst, "doStep(t = %s, h = %s): the communication point must be where the last step "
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
            return eps_error(inst, "input %s = %s at t = %s is not finite; the step was not taken and the "
                             "state is unchanged", var->name, a, b);
        }
    }
    {
        char why[EPS_MESSAGE_SIZE / 2];
        if (EPS_CORE_REFUSAL(&inst->core, t, why, sizeof why))
            return eps_error(inst, "%s; the step was not taken and the state is unchanged", why);
    }
    if (EPS_CORE_STEP(&inst->core, t, h)) {
        real_text(t, a, sizeof a);
        real_text(h, b, sizeof b);
        return eps_error(inst, "doStep(t = %s, h = %s): the inputs, all finite, would make the state or an output "
                     "non-finite (they are out of the range the model can compute); the step was not taken "
                     "and the state is unchanged", a, b);
    }
    inst->have_last = 1;
    inst->last_t = t;
    inst->last_h = h;
    return EPS_OK;
}

double eps_last_time(const Instance *inst)
{
    return inst->have_last ? inst->last_t + inst->last_h : inst->start_time;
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
    if (phase < EPS_PHASE_INSTANTIATED || phase > EPS_PHASE_TERMINATED)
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
 * exitInitializationMode), and what the model derives from them as it derives it. */
static void restored_problem(const EpsCore *core, int phase, char *buf, size_t n)
{
    char value[40];
    int i;
    buf[0] = '\0';
    if (phase == EPS_PHASE_INSTANTIATED || phase == EPS_PHASE_INITIALIZATION)
        return; /* checked at exitInitializationMode */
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

int eps_get_state(void *c, const char *call, void **state)
{
    Instance *inst = eps_live(c);
    SavedState *saved;
    if (inst == NULL)
        return EPS_ERROR;
    if (state == NULL)
        return eps_error(inst, "%s: %s is NULL", call, inst->api->state_name);
    saved = save(inst, (SavedState *)*state);
    if (saved == NULL)
        return eps_error(inst, "%s: out of memory", call);
    *state = saved;
    return EPS_OK;
}

int eps_set_state(void *c, const char *call, const void *state)
{
    Instance *inst = eps_live(c);
    const SavedState *saved = (const SavedState *)state;
    const char *why;
    char found[EPS_MESSAGE_SIZE];
    if (inst == NULL)
        return EPS_ERROR;
    if (saved == NULL)
        return eps_error(inst, "%s: the FMU state is NULL", call);
    why = state_problem(saved->bytes, saved->size);
    if (why != NULL)
        return eps_error(inst, "%s: the FMU state cannot be used: %s", call, why);
    switch (deserialise(inst, saved->bytes, found, sizeof found)) {
    case 1:
        return eps_error(inst, "%s: out of memory; the state is unchanged", call);
    case 2:
        return eps_error(inst, "%s: the FMU state cannot be used: %s; the state is unchanged", call, found);
    }
    return EPS_OK;
}

int eps_free_state(void **state)
{
    SavedState *saved;
    if (state == NULL || *state == NULL)
        return EPS_OK;
    saved = (SavedState *)*state;
    free(saved->bytes);
    free(saved);
    *state = NULL;
    return EPS_OK;
}

int eps_state_size(void *c, const char *call, const void *state, size_t *size)
{
    Instance *inst = eps_live(c);
    if (inst == NULL)
        return EPS_ERROR;
    if (state == NULL || size == NULL)
        return eps_error(inst, "%s: NULL FMU state or size", call);
    *size = ((const SavedState *)state)->size;
    return EPS_OK;
}

int eps_serialize_state(void *c, const char *call, const void *state, unsigned char bytes[], size_t size)
{
    Instance *inst = eps_live(c);
    const SavedState *saved = (const SavedState *)state;
    if (inst == NULL)
        return EPS_ERROR;
    if (saved == NULL || bytes == NULL)
        return eps_error(inst, "%s: NULL FMU state or buffer", call);
    if (size < saved->size)
        return eps_error(inst, "%s: the buffer has %lu bytes; the state needs %lu (%s)", call, (unsigned long)size,
                         (unsigned long)saved->size, inst->api->state_size);
    memcpy(bytes, saved->bytes, saved->size);
    return EPS_OK;
}

int eps_deserialize_state(void *c, const char *call, const unsigned char bytes[], size_t size, void **state)
{
    Instance *inst = eps_live(c);
    SavedState *saved;
    unsigned char *copy;
    const char *why;
    if (inst == NULL)
        return EPS_ERROR;
    if (state == NULL)
        return eps_error(inst, "%s: %s is NULL", call, inst->api->state_name);
    why = state_problem(bytes, size);
    if (why != NULL)
        return eps_error(inst, "%s: the serialised state cannot be used: %s", call, why);
    copy = (unsigned char *)malloc(size);
    if (copy == NULL)
        return eps_error(inst, "%s: out of memory", call);
    memcpy(copy, bytes, size);
    /* A state given back (one this FMU returned before and that was not freed) is reused, as
     * eps_get_state reuses it, rather than overwritten and lost. */
    saved = (SavedState *)*state;
    if (saved == NULL) {
        saved = (SavedState *)calloc(1, sizeof *saved);
        if (saved == NULL) {
            free(copy);
            return eps_error(inst, "%s: out of memory", call);
        }
    } else {
        free(saved->bytes);
    }
    saved->bytes = copy;
    saved->size = size;
    *state = saved;
    return EPS_OK;
}
