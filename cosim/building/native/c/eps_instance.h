/*
 * The FMI-independent part of an eps-cosim native FMU: the instance, its life cycle, the checks,
 * the variables, the step and the FMU state with its serialisation, and the messages.
 *
 * The FMI 2.0 and FMI 3.0 entry files (eps_fmi2.c, eps_fmi3.c) are thin layers over it, as in the
 * Modelica Reference FMUs (their fmi2Functions.c and fmi3Functions.c over cosimulation.c): each maps
 * its standard's functions, types and names onto these, and passes the host's logger.  The
 * statuses are those of both standards (fmi2OK ... fmi2Fatal and fmi3OK ... fmi3Fatal are 0 to 4).
 *
 * Every function here is named with EPS_NAME (the model's prefix, eps_model.h), so that several
 * native FMUs' sources link into one program.
 */
#ifndef EPS_INSTANCE_H
#define EPS_INSTANCE_H

#include <stddef.h>

#include "eps_model.h"

enum { EPS_OK = 0, EPS_WARNING, EPS_DISCARD, EPS_ERROR, EPS_FATAL };

enum { EPS_PHASE_INSTANTIATED = 1, EPS_PHASE_INITIALIZATION, EPS_PHASE_STEP, EPS_PHASE_TERMINATED,
       EPS_PHASE_FAILED };

#define EPS_MESSAGE_SIZE 2048

/* What an FMI layer tells the shared part about its standard, for the messages. */
typedef struct EpsApi {
    const char *prefix;         /* "fmi2", "fmi3": the functions' names in messages */
    const char *type_names[4];  /* of EPS_REAL, EPS_INTEGER, EPS_BOOLEAN, EPS_STRING */
    const char *instantiate;    /* "fmi2Instantiate" */
    const char *start_call;     /* the call that gives the start time */
    const char *before_step;    /* the calls a step needs first */
    const char *state_size;     /* the call that tells a serialised state's size */
    const char *state_name;     /* "FMUstate" (FMI 2.0), "FMUState" (FMI 3.0) */
    int has_time;               /* value reference EPS_N_VARIABLES is time, the independent variable */
    const char *failed;         /* the failed phase in words, with what may follow */
} EpsApi;

typedef struct EpsInstance EpsInstance;

/* Pass a finished message (no format) to the host's logger. */
typedef void (*EpsLogger)(const EpsInstance *inst, int status, const char *category, const char *text);

struct EpsInstance {
    const EpsApi *api;
    EpsLogger logger;
    void (*host_logger)(void); /* the host's callback, as the layer casts it back */
    void *host_environment;
    char *instance_name;
    char *resource_path; /* or NULL */
    int phase;
    int logging_on;
    unsigned categories;
    double start_time;
    int have_last;
    double last_t, last_h;
    EpsCore core;
    EpsCore backup;
};

#define eps_live EPS_NAME(live)
#define eps_instance_new EPS_NAME(instance_new)
#define eps_instance_free EPS_NAME(instance_free)
#define eps_error EPS_NAME(error)
#define eps_info EPS_NAME(info)
#define eps_set_debug_logging EPS_NAME(set_debug_logging)
#define eps_set_start_time EPS_NAME(set_start_time)
#define eps_enter_initialization EPS_NAME(enter_initialization)
#define eps_exit_initialization EPS_NAME(exit_initialization)
#define eps_terminate EPS_NAME(terminate)
#define eps_reset EPS_NAME(reset)
#define eps_get_real EPS_NAME(get_real)
#define eps_get_integer EPS_NAME(get_integer)
#define eps_get_string EPS_NAME(get_string)
#define eps_check_type EPS_NAME(check_type)
#define eps_set_real EPS_NAME(set_real)
#define eps_set_integer EPS_NAME(set_integer)
#define eps_set_string EPS_NAME(set_string)
#define eps_do_step EPS_NAME(do_step)
#define eps_last_time EPS_NAME(last_time)
#define eps_get_state EPS_NAME(get_state)
#define eps_set_state EPS_NAME(set_state)
#define eps_free_state EPS_NAME(free_state)
#define eps_state_size EPS_NAME(state_size)
#define eps_serialize_state EPS_NAME(serialize_state)
#define eps_deserialize_state EPS_NAME(deserialize_state)

/* The instance behind a handle the host passes, or NULL if it is none this FMU made or it was freed. */
EpsInstance *eps_live(void *c);

/* A new instance with every variable at its start value, registered as live; NULL (with the reason
 * logged for `call`) when out of memory.  It takes `resource_path` (malloc'ed, or NULL). */
EpsInstance *eps_instance_new(const EpsApi *api, EpsLogger logger, void (*host_logger)(void), void *environment,
                              const char *name, char *resource_path, int logging_on, const char *call);

/* Free a live instance; nothing for NULL or one freed already. */
void eps_instance_free(void *c);

/* Log an error message (whatever loggingOn says) and return EPS_ERROR; nothing logged for NULL. */
int eps_error(const EpsInstance *inst, const char *fmt, ...);

/* Log an informative message (logging on, category logAll enabled). */
void eps_info(const EpsInstance *inst, const char *fmt, ...);

int eps_set_debug_logging(void *c, const char *call, int logging_on, size_t n, const char *const categories[]);

/* The start time, right after instantiation or a reset. */
int eps_set_start_time(void *c, const char *call, double start_time);
int eps_enter_initialization(void *c, const char *call);
int eps_exit_initialization(void *c, const char *call);
int eps_terminate(void *c, const char *call);
int eps_reset(void *c, const char *call);

int eps_get_real(void *c, const char *call, const unsigned int vr[], size_t nvr, double value[]);
int eps_get_integer(void *c, const char *call, const unsigned int vr[], size_t nvr, int value[]);
int eps_get_string(void *c, const char *call, const unsigned int vr[], size_t nvr, const char *value[]);
/* For a type this FMU has no variable of: EPS_OK for none, else the error for the first. */
int eps_check_type(void *c, const char *call, const unsigned int vr[], size_t nvr, const void *values,
                   const char *type_name);
/* A set is all or nothing. */
int eps_set_real(void *c, const char *call, const unsigned int vr[], size_t nvr, const double value[]);
int eps_set_integer(void *c, const char *call, const unsigned int vr[], size_t nvr, const int value[]);
int eps_set_string(void *c, const char *call, const unsigned int vr[], size_t nvr, const char *const value[]);

int eps_do_step(void *c, const char *call, double t, double h);
/* Where the last step ended (the start time before the first). */
double eps_last_time(const EpsInstance *inst);

/* FMU states: `*state` is NULL or one these returned (reused then). */
int eps_get_state(void *c, const char *call, void **state);
int eps_set_state(void *c, const char *call, const void *state);
int eps_free_state(void **state);
int eps_state_size(void *c, const char *call, const void *state, size_t *size);
int eps_serialize_state(void *c, const char *call, const void *state, unsigned char bytes[], size_t size);
int eps_deserialize_state(void *c, const char *call, const unsigned char bytes[], size_t size, void **state);

#endif
