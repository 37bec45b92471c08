/*
 * FMI 2.0 co-simulation interface of an eps-cosim native FMU: a thin layer over eps_instance.c,
 * which is the same for FMI 3.0 (eps_fmi3.c).  What is FMI 2.0's own is here: the function
 * names and types, the GUID and fmuType checks, the resource URI, the printf-style logger.
 *
 * Build (any C99 compiler; the FMI 2.0 headers of the standard on the include path):
 *     cc -std=c99 -O2 -fPIC -shared -fvisibility=hidden -ffp-contract=off -I<fmi2 headers> -Isources
 *        sources/eps_*.c -o <modelIdentifier>.so -lm   (all the .c files)
 * -ffp-contract=off is required (GCC fuses a*b + c into one rounding on targets
 * with FMA, and ignores #pragma STDC FP_CONTRACT), and -ffast-math must not be
 * used: the results are meant to equal the Python cores' bit for bit.  fmi2Functions.h exports
 * the fmi2 functions whatever -fvisibility says; FMI2_FUNCTION_PREFIX is ignored by it (FMI 2.0
 * source FMUs are linked one per binary), but every other name is static or carries the model's
 * prefix (eps_prefix.h).
 */
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

#include "eps_instance.h"

static const EpsApi api = {
    "fmi2", {"Real", "Integer", "Boolean", "String"}, "fmi2Instantiate", "fmi2SetupExperiment",
    "fmi2SetupExperiment, fmi2EnterInitializationMode and fmi2ExitInitializationMode", "fmi2SerializedFMUstateSize",
    "FMUstate", 0,
    "failed (exitInitializationMode refused the parameters; fmi2Reset or fmi2FreeInstance)"};

/* The FMI 2.0 logger takes the message as a printf format: '%' is escaped. */
static void log_fmi2(const EpsInstance *inst, int status, const char *category, const char *text)
{
    char escaped[2 * EPS_MESSAGE_SIZE];
    fmi2CallbackLogger logger = (fmi2CallbackLogger)inst->host_logger;
    size_t i, j;
    if (logger == NULL)
        return;
    for (i = 0, j = 0; text[i] != '\0' && j + 2 < sizeof escaped; i++) {
        if (text[i] == '%')
            escaped[j++] = '%';
        escaped[j++] = text[i];
    }
    escaped[j] = '\0';
    logger(inst->host_environment, inst->instance_name, (fmi2Status)status, category, escaped);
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
    EpsInstance probe;
    const char *why = NULL;
    char *resources = NULL;
    (void)visible;
    if (functions == NULL)
        return NULL;
    memset(&probe, 0, sizeof probe);
    probe.api = &api;
    probe.logger = log_fmi2;
    probe.host_logger = (void (*)(void))functions->logger;
    probe.host_environment = functions->componentEnvironment;
    probe.instance_name = (char *)(instanceName != NULL ? instanceName : "");
    if (fmuType != fmi2CoSimulation) {
        eps_error(&probe, "fmi2Instantiate: %s is a co-simulation FMU only; it cannot be instantiated for "
                  "model exchange", EPS_MODEL_NAME);
        return NULL;
    }
    if (fmuGUID == NULL || strcmp(fmuGUID, EPS_GUID) != 0) {
        eps_error(&probe, "fmi2Instantiate: GUID %s does not match this FMU's %s: the modelDescription.xml and "
                  "the binary are from different builds", fmuGUID != NULL ? fmuGUID : "(NULL)", EPS_GUID);
        return NULL;
    }
    if (fmuResourceLocation != NULL && fmuResourceLocation[0] != '\0') {
        resources = decode_file_uri(fmuResourceLocation, &why);
        if (resources == NULL) {
            eps_error(&probe, "fmi2Instantiate: the resource location '%s' cannot be used: %s", fmuResourceLocation,
                      why);
            return NULL;
        }
    }
    return eps_instance_new(&api, log_fmi2, probe.host_logger, probe.host_environment, probe.instance_name,
                            resources, loggingOn, "fmi2Instantiate");
}

void fmi2FreeInstance(fmi2Component c) { eps_instance_free(c); }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[])
{
    return (fmi2Status)eps_set_debug_logging(c, "fmi2SetDebugLogging", loggingOn, nCategories, categories);
}

/* ---- initialisation ---------------------------------------------------------- */

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime)
{
    (void)toleranceDefined, (void)tolerance, (void)stopTimeDefined, (void)stopTime;
    return (fmi2Status)eps_set_start_time(c, "fmi2SetupExperiment", startTime);
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c)
{
    return (fmi2Status)eps_enter_initialization(c, "fmi2EnterInitializationMode");
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    return (fmi2Status)eps_exit_initialization(c, "fmi2ExitInitializationMode");
}

fmi2Status fmi2Terminate(fmi2Component c) { return (fmi2Status)eps_terminate(c, "fmi2Terminate"); }

fmi2Status fmi2Reset(fmi2Component c) { return (fmi2Status)eps_reset(c, "fmi2Reset"); }

/* ---- getting and setting values ---------------------------------------------- */

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[])
{
    return (fmi2Status)eps_get_real(c, "fmi2GetReal", vr, nvr, value);
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[])
{
    return (fmi2Status)eps_get_integer(c, "fmi2GetInteger", vr, nvr, value);
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[])
{
    return (fmi2Status)eps_check_type(c, "fmi2GetBoolean", vr, nvr, value, "Boolean");
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[])
{
    return (fmi2Status)eps_get_string(c, "fmi2GetString", vr, nvr, value);
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[])
{
    return (fmi2Status)eps_set_real(c, "fmi2SetReal", vr, nvr, value);
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[])
{
    return (fmi2Status)eps_set_integer(c, "fmi2SetInteger", vr, nvr, value);
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[])
{
    return (fmi2Status)eps_check_type(c, "fmi2SetBoolean", vr, nvr, value, "Boolean");
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[])
{
    return (fmi2Status)eps_set_string(c, "fmi2SetString", vr, nvr, value);
}

/* ---- stepping ---------------------------------------------------------------- */

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    (void)noSetFMUStatePriorToCurrentPoint;
    return (fmi2Status)eps_do_step(c, "fmi2DoStep", t, h);
}

fmi2Status fmi2CancelStep(fmi2Component c)
{
    return (fmi2Status)eps_error(eps_live(c), "fmi2CancelStep: this FMU does not step asynchronously");
}

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[])
{
    (void)vr, (void)nvr, (void)order, (void)value;
    return (fmi2Status)eps_error(eps_live(c), "fmi2SetRealInputDerivatives: not supported "
                                 "(canInterpolateInputs=\"false\")");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[])
{
    (void)vr, (void)nvr, (void)order, (void)value;
    return (fmi2Status)eps_error(eps_live(c), "fmi2GetRealOutputDerivatives: not supported "
                                 "(maxOutputDerivativeOrder=0)");
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[])
{
    (void)vUnknown_ref, (void)nUnknown, (void)vKnown_ref, (void)nKnown, (void)dvKnown, (void)dvUnknown;
    return (fmi2Status)eps_error(eps_live(c), "fmi2GetDirectionalDerivative: not supported "
                                 "(providesDirectionalDerivative=\"false\")");
}

static fmi2Status no_status(fmi2Component c, const char *call)
{
    return (fmi2Status)eps_error(eps_live(c), "%s: this FMU steps synchronously: there is no pending status to "
                                 "ask for", call);
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value)
{
    (void)s, (void)value;
    return no_status(c, "fmi2GetStatus");
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value)
{
    EpsInstance *inst = eps_live(c);
    if (inst != NULL && s == fmi2LastSuccessfulTime && value != NULL) {
        *value = eps_last_time(inst);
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
    if (eps_live(c) != NULL && s == fmi2Terminated && value != NULL) {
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

/* ---- FMU state (eps_instance.c: a saved state is its serialised form) ---------- */

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate)
{
    return (fmi2Status)eps_get_state(c, "fmi2GetFMUstate", FMUstate);
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate)
{
    return (fmi2Status)eps_set_state(c, "fmi2SetFMUstate", FMUstate);
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate)
{
    (void)c;
    return (fmi2Status)eps_free_state(FMUstate);
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size)
{
    return (fmi2Status)eps_state_size(c, "fmi2SerializedFMUstateSize", FMUstate, size);
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size)
{
    return (fmi2Status)eps_serialize_state(c, "fmi2SerializeFMUstate", FMUstate, (unsigned char *)serializedState,
                                           size);
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate)
{
    return (fmi2Status)eps_deserialize_state(c, "fmi2DeSerializeFMUstate", (const unsigned char *)serializedState,
                                             size, FMUstate);
}
