/*
 * FMI 3.0 co-simulation interface of an eps-cosim native FMU: a thin layer over eps_instance.c,
 * which is the same for FMI 2.0 (eps_fmi2.c).  What is FMI 3.0's own is here: the function
 * names and types, the instantiation token, the resource path, the logMessage callback, nValues,
 * the out-arguments of fmi3DoStep, and the functions of what the FMU does not have (model
 * exchange, event mode, clocks, other types), each of which refuses with a message.
 *
 * Build (any C99 compiler; the FMI 3.0 headers of the standard on the include path):
 *     cc -std=c99 -O2 -fPIC -shared -fvisibility=hidden -ffp-contract=off -I<fmi3 headers> -Isources
 *        sources/eps_*.c -o <modelIdentifier>.so -lm   (all the .c files)
 * (see eps_fmi2.c for why -ffp-contract=off).  With -DFMI3_FUNCTION_PREFIX=<prefix>_ the FMI
 * functions are named <prefix>_fmi3...; every other name is static or carries the model's prefix
 * (eps_prefix.h), so that several FMUs' sources link into one program.
 */
#include <stdlib.h>
#include <string.h>

#include "fmi3Functions.h"

#include "eps_instance.h"

static const EpsApi api = {
    "fmi3", {"Float64", "Int32", "Boolean", "String"}, "fmi3InstantiateCoSimulation",
    "fmi3EnterInitializationMode", "fmi3EnterInitializationMode and fmi3ExitInitializationMode",
    "fmi3SerializedFMUStateSize", "FMUState", 1,
    "failed (exitInitializationMode refused the parameters; fmi3Reset or fmi3FreeInstance)"};

static void log_fmi3(const EpsInstance *inst, int status, const char *category, const char *text)
{
    fmi3LogMessageCallback log = (fmi3LogMessageCallback)inst->host_logger;
    if (log != NULL)
        log(inst->host_environment, (fmi3Status)status, category, text);
}

/* The FMU has no variable of these types, and no clocks, events, model exchange or derivatives:
 * each such call is an error with a message. */
static fmi3Status unsupported(fmi3Instance instance, const char *call, const char *why)
{
    return (fmi3Status)eps_error(eps_live(instance), "%s: not supported (%s)", call, why);
}

/* Every variable is a scalar: nValues must equal nValueReferences. */
#define SCALARS(instance, call, nvr, nValues)                                                              \
    do {                                                                                                   \
        if ((nValues) != (nvr))                                                                            \
            return (fmi3Status)eps_error(eps_live(instance), "%s: nValues is %u but there are %u value "   \
                                         "references, of scalar variables (one value each)", (call),       \
                                         (unsigned)(nValues), (unsigned)(nvr));                            \
    } while (0)

/* ---- creation and destruction -------------------------------------------------- */

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[])
{
    return (fmi3Status)eps_set_debug_logging(instance, "fmi3SetDebugLogging", loggingOn, nCategories, categories);
}

static EpsInstance probe_of(const char *name, fmi3InstanceEnvironment environment, fmi3LogMessageCallback log)
{
    EpsInstance probe;
    memset(&probe, 0, sizeof probe);
    probe.api = &api;
    probe.logger = log_fmi3;
    probe.host_logger = (void (*)(void))log;
    probe.host_environment = environment;
    probe.instance_name = (char *)(name != NULL ? name : "");
    return probe;
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                         fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate)
{
    EpsInstance probe = probe_of(instanceName, instanceEnvironment, logMessage);
    char *resources = NULL;
    (void)visible, (void)earlyReturnAllowed, (void)requiredIntermediateVariables, (void)intermediateUpdate;
    if (instantiationToken == NULL || strcmp(instantiationToken, EPS_GUID) != 0) {
        eps_error(&probe, "fmi3InstantiateCoSimulation: instantiation token %s does not match this FMU's %s: the "
                  "modelDescription.xml and the binary are from different builds",
                  instantiationToken != NULL ? instantiationToken : "(NULL)", EPS_GUID);
        return NULL;
    }
    if (eventModeUsed) {
        eps_error(&probe, "fmi3InstantiateCoSimulation: %s has no event mode (hasEventMode=\"false\"): "
                  "instantiate it with eventModeUsed = fmi3False", EPS_MODEL_NAME);
        return NULL;
    }
    if (nRequiredIntermediateVariables > 0) {
        eps_error(&probe, "fmi3InstantiateCoSimulation: %s provides no intermediate update "
                  "(providesIntermediateUpdate=\"false\"): %u required intermediate variables cannot be served",
                  EPS_MODEL_NAME, (unsigned)nRequiredIntermediateVariables);
        return NULL;
    }
    if (resourcePath != NULL && resourcePath[0] != '\0') {
        size_t n = strlen(resourcePath) + 1;
        if ((resources = (char *)malloc(n)) == NULL) {
            eps_error(&probe, "fmi3InstantiateCoSimulation: out of memory");
            return NULL;
        }
        memcpy(resources, resourcePath, n);
    }
    return eps_instance_new(&api, log_fmi3, probe.host_logger, instanceEnvironment, probe.instance_name, resources,
                            loggingOn, "fmi3InstantiateCoSimulation");
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage)
{
    EpsInstance probe = probe_of(instanceName, instanceEnvironment, logMessage);
    (void)instantiationToken, (void)resourcePath, (void)visible, (void)loggingOn;
    eps_error(&probe, "fmi3InstantiateModelExchange: %s is a co-simulation FMU only; it cannot be instantiated "
              "for model exchange", EPS_MODEL_NAME);
    return NULL;
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String instantiationToken,
                                               fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                               fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage, fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption,
                                               fmi3UnlockPreemptionCallback unlockPreemption)
{
    EpsInstance probe = probe_of(instanceName, instanceEnvironment, logMessage);
    (void)instantiationToken, (void)resourcePath, (void)visible, (void)loggingOn, (void)clockUpdate;
    (void)lockPreemption, (void)unlockPreemption;
    eps_error(&probe, "fmi3InstantiateScheduledExecution: %s is a co-simulation FMU only; it cannot be "
              "instantiated for scheduled execution", EPS_MODEL_NAME);
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance) { eps_instance_free(instance); }

/* ---- initialisation ---------------------------------------------------------- */

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined, fmi3Float64 tolerance,
                                       fmi3Float64 startTime, fmi3Boolean stopTimeDefined, fmi3Float64 stopTime)
{
    int status = eps_enter_initialization(instance, "fmi3EnterInitializationMode");
    (void)toleranceDefined, (void)tolerance, (void)stopTimeDefined, (void)stopTime;
    if (status == EPS_OK)
        eps_live(instance)->start_time = startTime;
    return (fmi3Status)status;
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance)
{
    return (fmi3Status)eps_exit_initialization(instance, "fmi3ExitInitializationMode");
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance)
{
    return unsupported(instance, "fmi3EnterEventMode", "hasEventMode=\"false\"");
}

fmi3Status fmi3Terminate(fmi3Instance instance) { return (fmi3Status)eps_terminate(instance, "fmi3Terminate"); }

fmi3Status fmi3Reset(fmi3Instance instance) { return (fmi3Status)eps_reset(instance, "fmi3Reset"); }

/* ---- getting and setting values ---------------------------------------------- */

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          fmi3Float64 values[], size_t nValues)
{
    SCALARS(instance, "fmi3GetFloat64", nValueReferences, nValues);
    return (fmi3Status)eps_get_real(instance, "fmi3GetFloat64", valueReferences, nValueReferences, values);
}

fmi3Status fmi3GetInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        fmi3Int32 values[], size_t nValues)
{
    SCALARS(instance, "fmi3GetInt32", nValueReferences, nValues);
    return (fmi3Status)eps_get_integer(instance, "fmi3GetInt32", valueReferences, nValueReferences, values);
}

fmi3Status fmi3GetString(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                         fmi3String values[], size_t nValues)
{
    SCALARS(instance, "fmi3GetString", nValueReferences, nValues);
    return (fmi3Status)eps_get_string(instance, "fmi3GetString", valueReferences, nValueReferences, values);
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          const fmi3Float64 values[], size_t nValues)
{
    SCALARS(instance, "fmi3SetFloat64", nValueReferences, nValues);
    return (fmi3Status)eps_set_real(instance, "fmi3SetFloat64", valueReferences, nValueReferences, values);
}

fmi3Status fmi3SetInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        const fmi3Int32 values[], size_t nValues)
{
    SCALARS(instance, "fmi3SetInt32", nValueReferences, nValues);
    return (fmi3Status)eps_set_integer(instance, "fmi3SetInt32", valueReferences, nValueReferences, values);
}

fmi3Status fmi3SetString(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                         const fmi3String values[], size_t nValues)
{
    SCALARS(instance, "fmi3SetString", nValueReferences, nValues);
    return (fmi3Status)eps_set_string(instance, "fmi3SetString", valueReferences, nValueReferences, values);
}

/* The types this FMU has no variable of: an empty call is fmi3OK, any value reference an error. */
#define NO_SUCH_TYPE(function, type, ctype, qualifier)                                                          \
    fmi3Status function(fmi3Instance instance, const fmi3ValueReference valueReferences[],                      \
                        size_t nValueReferences, qualifier ctype values[], size_t nValues)                      \
    {                                                                                                           \
        SCALARS(instance, #function, nValueReferences, nValues);                                                \
        return (fmi3Status)eps_check_type(instance, #function, valueReferences, nValueReferences, values, type); \
    }

NO_SUCH_TYPE(fmi3GetFloat32, "Float32", fmi3Float32, )
NO_SUCH_TYPE(fmi3GetInt8, "Int8", fmi3Int8, )
NO_SUCH_TYPE(fmi3GetUInt8, "UInt8", fmi3UInt8, )
NO_SUCH_TYPE(fmi3GetInt16, "Int16", fmi3Int16, )
NO_SUCH_TYPE(fmi3GetUInt16, "UInt16", fmi3UInt16, )
NO_SUCH_TYPE(fmi3GetUInt32, "UInt32", fmi3UInt32, )
NO_SUCH_TYPE(fmi3GetInt64, "Int64", fmi3Int64, )
NO_SUCH_TYPE(fmi3GetUInt64, "UInt64", fmi3UInt64, )
NO_SUCH_TYPE(fmi3GetBoolean, "Boolean", fmi3Boolean, )
NO_SUCH_TYPE(fmi3SetFloat32, "Float32", fmi3Float32, const)
NO_SUCH_TYPE(fmi3SetInt8, "Int8", fmi3Int8, const)
NO_SUCH_TYPE(fmi3SetUInt8, "UInt8", fmi3UInt8, const)
NO_SUCH_TYPE(fmi3SetInt16, "Int16", fmi3Int16, const)
NO_SUCH_TYPE(fmi3SetUInt16, "UInt16", fmi3UInt16, const)
NO_SUCH_TYPE(fmi3SetUInt32, "UInt32", fmi3UInt32, const)
NO_SUCH_TYPE(fmi3SetInt64, "Int64", fmi3Int64, const)
NO_SUCH_TYPE(fmi3SetUInt64, "UInt64", fmi3UInt64, const)
NO_SUCH_TYPE(fmi3SetBoolean, "Boolean", fmi3Boolean, const)

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                         size_t valueSizes[], fmi3Binary values[], size_t nValues)
{
    (void)valueSizes;
    SCALARS(instance, "fmi3GetBinary", nValueReferences, nValues);
    return (fmi3Status)eps_check_type(instance, "fmi3GetBinary", valueReferences, nValueReferences, values, "Binary");
}

fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                         const size_t valueSizes[], const fmi3Binary values[], size_t nValues)
{
    (void)valueSizes;
    SCALARS(instance, "fmi3SetBinary", nValueReferences, nValues);
    return (fmi3Status)eps_check_type(instance, "fmi3SetBinary", valueReferences, nValueReferences, values, "Binary");
}

fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        fmi3Clock values[])
{
    return (fmi3Status)eps_check_type(instance, "fmi3GetClock", valueReferences, nValueReferences, values, "Clock");
}

fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        const fmi3Clock values[])
{
    return (fmi3Status)eps_check_type(instance, "fmi3SetClock", valueReferences, nValueReferences, values, "Clock");
}

/* ---- dependencies, derivatives, configuration, clocks, model exchange: none ------ */

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance, fmi3ValueReference valueReference,
                                               size_t *nDependencies)
{
    (void)valueReference, (void)nDependencies;
    return unsupported(instance, "fmi3GetNumberOfVariableDependencies", "the modelDescription's ModelStructure "
                       "states the dependencies");
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[], fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[], fmi3DependencyKind dependencyKinds[],
                                       size_t nDependencies)
{
    (void)dependent, (void)elementIndicesOfDependent, (void)independents, (void)elementIndicesOfIndependents;
    (void)dependencyKinds, (void)nDependencies;
    return unsupported(instance, "fmi3GetVariableDependencies", "the modelDescription's ModelStructure states the "
                       "dependencies");
}

fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                        const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                        size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity)
{
    (void)unknowns, (void)nUnknowns, (void)knowns, (void)nKnowns, (void)seed, (void)nSeed, (void)sensitivity;
    (void)nSensitivity;
    return unsupported(instance, "fmi3GetDirectionalDerivative", "providesDirectionalDerivatives=\"false\"");
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                    const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                    size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity)
{
    (void)unknowns, (void)nUnknowns, (void)knowns, (void)nKnowns, (void)seed, (void)nSeed, (void)sensitivity;
    (void)nSensitivity;
    return unsupported(instance, "fmi3GetAdjointDerivative", "providesAdjointDerivatives=\"false\"");
}

fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance)
{
    return unsupported(instance, "fmi3EnterConfigurationMode", "the FMU has no structural parameters");
}

fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance)
{
    return unsupported(instance, "fmi3ExitConfigurationMode", "the FMU has no structural parameters");
}

#define NO_CLOCKS "the FMU has no clocks"

fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, fmi3Float64 intervals[], fmi3IntervalQualifier qualifiers[])
{
    (void)valueReferences, (void)nValueReferences, (void)intervals, (void)qualifiers;
    return unsupported(instance, "fmi3GetIntervalDecimal", NO_CLOCKS);
}

fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[],
                                   fmi3IntervalQualifier qualifiers[])
{
    (void)valueReferences, (void)nValueReferences, (void)counters, (void)resolutions, (void)qualifiers;
    return unsupported(instance, "fmi3GetIntervalFraction", NO_CLOCKS);
}

fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, fmi3Float64 shifts[])
{
    (void)valueReferences, (void)nValueReferences, (void)shifts;
    return unsupported(instance, "fmi3GetShiftDecimal", NO_CLOCKS);
}

fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[])
{
    (void)valueReferences, (void)nValueReferences, (void)counters, (void)resolutions;
    return unsupported(instance, "fmi3GetShiftFraction", NO_CLOCKS);
}

fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, const fmi3Float64 intervals[])
{
    (void)valueReferences, (void)nValueReferences, (void)intervals;
    return unsupported(instance, "fmi3SetIntervalDecimal", NO_CLOCKS);
}

fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, const fmi3UInt64 counters[],
                                   const fmi3UInt64 resolutions[])
{
    (void)valueReferences, (void)nValueReferences, (void)counters, (void)resolutions;
    return unsupported(instance, "fmi3SetIntervalFraction", NO_CLOCKS);
}

fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, const fmi3Float64 shifts[])
{
    (void)valueReferences, (void)nValueReferences, (void)shifts;
    return unsupported(instance, "fmi3SetShiftDecimal", NO_CLOCKS);
}

fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, const fmi3UInt64 counters[], const fmi3UInt64 resolutions[])
{
    (void)valueReferences, (void)nValueReferences, (void)counters, (void)resolutions;
    return unsupported(instance, "fmi3SetShiftFraction", NO_CLOCKS);
}

fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance)
{
    return unsupported(instance, "fmi3EvaluateDiscreteStates", "hasEventMode=\"false\"");
}

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation, fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged, fmi3Boolean *nextEventTimeDefined,
                                    fmi3Float64 *nextEventTime)
{
    (void)discreteStatesNeedUpdate, (void)terminateSimulation, (void)nominalsOfContinuousStatesChanged;
    (void)valuesOfContinuousStatesChanged, (void)nextEventTimeDefined, (void)nextEventTime;
    return unsupported(instance, "fmi3UpdateDiscreteStates", "hasEventMode=\"false\"");
}

#define NO_MODEL_EXCHANGE "a co-simulation FMU only"

fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance)
{
    return unsupported(instance, "fmi3EnterContinuousTimeMode", NO_MODEL_EXCHANGE);
}

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation)
{
    (void)noSetFMUStatePriorToCurrentPoint, (void)enterEventMode, (void)terminateSimulation;
    return unsupported(instance, "fmi3CompletedIntegratorStep", NO_MODEL_EXCHANGE);
}

fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time)
{
    (void)time;
    return unsupported(instance, "fmi3SetTime", NO_MODEL_EXCHANGE);
}

fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 continuousStates[],
                                   size_t nContinuousStates)
{
    (void)continuousStates, (void)nContinuousStates;
    return unsupported(instance, "fmi3SetContinuousStates", NO_MODEL_EXCHANGE);
}

fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives[],
                                             size_t nContinuousStates)
{
    (void)derivatives, (void)nContinuousStates;
    return unsupported(instance, "fmi3GetContinuousStateDerivatives", NO_MODEL_EXCHANGE);
}

fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[], size_t nEventIndicators)
{
    (void)eventIndicators, (void)nEventIndicators;
    return unsupported(instance, "fmi3GetEventIndicators", NO_MODEL_EXCHANGE);
}

fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 continuousStates[], size_t nContinuousStates)
{
    (void)continuousStates, (void)nContinuousStates;
    return unsupported(instance, "fmi3GetContinuousStates", NO_MODEL_EXCHANGE);
}

fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[], size_t nContinuousStates)
{
    (void)nominals, (void)nContinuousStates;
    return unsupported(instance, "fmi3GetNominalsOfContinuousStates", NO_MODEL_EXCHANGE);
}

fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *nEventIndicators)
{
    (void)nEventIndicators;
    return unsupported(instance, "fmi3GetNumberOfEventIndicators", NO_MODEL_EXCHANGE);
}

fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *nContinuousStates)
{
    (void)nContinuousStates;
    return unsupported(instance, "fmi3GetNumberOfContinuousStates", NO_MODEL_EXCHANGE);
}

fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference,
                                      fmi3Float64 activationTime)
{
    (void)clockReference, (void)activationTime;
    return unsupported(instance, "fmi3ActivateModelPartition", "not a scheduled-execution FMU");
}

/* ---- stepping ---------------------------------------------------------------- */

fmi3Status fmi3EnterStepMode(fmi3Instance instance)
{
    return unsupported(instance, "fmi3EnterStepMode", "hasEventMode=\"false\": fmi3ExitInitializationMode enters "
                       "step mode");
}

fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                    size_t nValueReferences, const fmi3Int32 orders[], fmi3Float64 values[],
                                    size_t nValues)
{
    (void)valueReferences, (void)nValueReferences, (void)orders, (void)values, (void)nValues;
    return unsupported(instance, "fmi3GetOutputDerivatives", "maxOutputDerivativeOrder=0");
}

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint, fmi3Float64 communicationStepSize,
                      fmi3Boolean noSetFMUStatePriorToCurrentPoint, fmi3Boolean *eventHandlingNeeded,
                      fmi3Boolean *terminateSimulation, fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime)
{
    EpsInstance *inst = eps_live(instance);
    int status;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (inst == NULL)
        return fmi3Error;
    if (eventHandlingNeeded == NULL || terminateSimulation == NULL || earlyReturn == NULL ||
        lastSuccessfulTime == NULL)
        return (fmi3Status)eps_error(inst, "fmi3DoStep: eventHandlingNeeded, terminateSimulation, earlyReturn and "
                                     "lastSuccessfulTime must point to where their values go; one is NULL");
    status = eps_do_step(instance, "fmi3DoStep", currentCommunicationPoint, communicationStepSize);
    *eventHandlingNeeded = fmi3False;
    *terminateSimulation = fmi3False; /* the FMU never asks to end the simulation */
    *earlyReturn = fmi3False;
    *lastSuccessfulTime = eps_last_time(inst);
    return (fmi3Status)status;
}

/* ---- FMU state (eps_instance.c: a saved state is its serialised form) ---------- */

fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *FMUState)
{
    return (fmi3Status)eps_get_state(instance, "fmi3GetFMUState", FMUState);
}

fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState)
{
    return (fmi3Status)eps_set_state(instance, "fmi3SetFMUState", FMUState);
}

fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *FMUState)
{
    (void)instance;
    return (fmi3Status)eps_free_state(FMUState);
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t *size)
{
    return (fmi3Status)eps_state_size(instance, "fmi3SerializedFMUStateSize", FMUState, size);
}

fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState, fmi3Byte serializedState[],
                                 size_t size)
{
    return (fmi3Status)eps_serialize_state(instance, "fmi3SerializeFMUState", FMUState, serializedState, size);
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[], size_t size,
                                   fmi3FMUState *FMUState)
{
    return (fmi3Status)eps_deserialize_state(instance, "fmi3DeserializeFMUState", serializedState, size, FMUState);
}
