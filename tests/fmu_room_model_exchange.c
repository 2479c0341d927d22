/* One room as an FMI 2.0 model-exchange FMU for tests/test_fmu_plant.py: C dT/dt = UA (T_out - T) + Q + Q_in,
   Q the heat of a water convector (effectiveness form) while the heater is enabled, its flow the mass
   flow input plus the valve position times VALVE_NOMINAL_KG_S; Q_in an electric heater's input, W, plus its
   local thermostat's heat, LOCAL_GAIN_W_K (T_set - T) within [0, LOCAL_MAX_W] (T_set 0: off). A time
   event at VENT_OPEN_S (a window opened) doubles UA: the FMU announces it and switches in event mode only.
   T_out is its own weather (output weaBus_TDryBul), OWN_MEAN_K + OWN_SWING_K sin(2 pi t / 1 day), until the
   T_out input is first set: from then on the input's value. */
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include "fmi2Functions.h"

enum { T_ = 0, DER_T, M_FLOW, T_OUT, Q_CONV, P_ATM, Q_IN, VALVE, T_SET, T_DRY, N_REALS };
#define HEATER_ENABLED 0
static const double C_J_K = 2.0e6, UA_W_K = 100.0, T_SUPPLY_K = 323.15, UA_CONV_W_K = 40.0, CP = 4186.0, VENT_OPEN_S = 1350.0, VALVE_NOMINAL_KG_S = 0.05,
                    LOCAL_GAIN_W_K = 2000.0, LOCAL_MAX_W = 3000.0, OWN_MEAN_K = 268.15, OWN_SWING_K = 5.0;

typedef struct { double r[N_REALS]; fmi2Boolean enabled, vent_open, t_out_set; double time; } Room;

static double heat(const Room *s) {
    double m = s->r[M_FLOW] + s->r[VALVE] * VALVE_NOMINAL_KG_S;
    if (!s->enabled || m <= 0.0) return 0.0;
    return m * CP * (T_SUPPLY_K - s->r[T_]) * (1.0 - exp(-UA_CONV_W_K / (m * CP)));
}
static double local(const Room *s) {
    if (s->r[T_SET] <= 0.0) return 0.0;
    return fmin(fmax(LOCAL_GAIN_W_K * (s->r[T_SET] - s->r[T_]), 0.0), LOCAL_MAX_W);
}
static void update(Room *s) {
    s->r[T_DRY] = s->t_out_set ? s->r[T_OUT] : OWN_MEAN_K + OWN_SWING_K * sin(2.0 * M_PI * s->time / 86400.0);
    s->r[Q_CONV] = heat(s);
    s->r[DER_T] = ((s->vent_open ? 2.0 : 1.0) * UA_W_K * (s->r[T_DRY] - s->r[T_]) + s->r[Q_CONV] + s->r[Q_IN] + local(s)) / C_J_K;
}

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }
fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cats[]) { return fmi2OK; }
fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String res, const fmi2CallbackFunctions *f, fmi2Boolean vis, fmi2Boolean log) {
    if (type != fmi2ModelExchange) return NULL;
    Room *s = calloc(1, sizeof(Room));
    s->r[T_] = 293.15; s->r[T_OUT] = 273.15; s->r[P_ATM] = 101325.0;
    update(s);
    return s;
}
void fmi2FreeInstance(fmi2Component c) { free(c); }
fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tol, fmi2Real t, fmi2Real t0, fmi2Boolean stopDef, fmi2Real stop) { ((Room *)c)->time = t0; return fmi2OK; }
fmi2Status fmi2EnterInitializationMode(fmi2Component c) { return fmi2OK; }
fmi2Status fmi2ExitInitializationMode(fmi2Component c) { update(c); return fmi2OK; }
fmi2Status fmi2Terminate(fmi2Component c) { return fmi2OK; }
fmi2Status fmi2Reset(fmi2Component c) { return fmi2Error; }
fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]) {
    Room *s = c; update(s);
    for (size_t i = 0; i < n; i++) { if (vr[i] >= N_REALS) return fmi2Error; v[i] = s->r[vr[i]]; }
    return fmi2OK;
}
fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]) { return n ? fmi2Error : fmi2OK; }
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]) {
    for (size_t i = 0; i < n; i++) { if (vr[i] != HEATER_ENABLED) return fmi2Error; v[i] = ((Room *)c)->enabled; }
    return fmi2OK;
}
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]) { return n ? fmi2Error : fmi2OK; }
fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]) {
    Room *s = c;
    for (size_t i = 0; i < n; i++) {
        if (vr[i] != M_FLOW && vr[i] != T_OUT && vr[i] != Q_IN && vr[i] != VALVE && vr[i] != T_SET) return fmi2Error;
        s->r[vr[i]] = v[i];
        s->t_out_set |= vr[i] == T_OUT;
    }
    update(s);
    return fmi2OK;
}
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]) { return n ? fmi2Error : fmi2OK; }
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]) {
    for (size_t i = 0; i < n; i++) { if (vr[i] != HEATER_ENABLED) return fmi2Error; ((Room *)c)->enabled = v[i]; }
    update(c);
    return fmi2OK;
}
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[]) { return n ? fmi2Error : fmi2OK; }
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *st) { return fmi2Error; }
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate st) { return fmi2Error; }
fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *st) { return fmi2Error; }
fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate st, size_t *n) { return fmi2Error; }
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate st, fmi2Byte b[], size_t n) { return fmi2Error; }
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *st) { return fmi2Error; }
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[], size_t nu, const fmi2ValueReference z[], size_t nz, const fmi2Real dv[], fmi2Real dz[]) { return fmi2Error; }
fmi2Status fmi2EnterEventMode(fmi2Component c) { return fmi2OK; }
fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *e) {
    Room *s = c;
    memset(e, 0, sizeof(*e));
    if (!s->vent_open && s->time >= VENT_OPEN_S * (1.0 - 1e-12)) { s->vent_open = fmi2True; update(s); }
    if (!s->vent_open) { e->nextEventTimeDefined = fmi2True; e->nextEventTime = VENT_OPEN_S; }
    return fmi2OK;
}
fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) { return fmi2OK; }
fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSet, fmi2Boolean *enter, fmi2Boolean *term) { *enter = fmi2False; *term = fmi2False; return fmi2OK; }
fmi2Status fmi2SetTime(fmi2Component c, fmi2Real t) { ((Room *)c)->time = t; update(c); return fmi2OK; }
fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t n) { ((Room *)c)->r[T_] = x[0]; update(c); return fmi2OK; }
fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real dx[], size_t n) { update(c); dx[0] = ((Room *)c)->r[DER_T]; return fmi2OK; }
fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real z[], size_t n) { return fmi2OK; }
fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t n) { x[0] = ((Room *)c)->r[T_]; return fmi2OK; }
fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x[], size_t n) { x[0] = 300.0; return fmi2OK; }
/* co-simulation entry points the header declares: this FMU has none */
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer o[], const fmi2Real v[]) { return fmi2Error; }
fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer o[], fmi2Real v[]) { return fmi2Error; }
fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean b) { return fmi2Error; }
fmi2Status fmi2CancelStep(fmi2Component c) { return fmi2Error; }
fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind k, fmi2Status *v) { return fmi2Error; }
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind k, fmi2Real *v) { return fmi2Error; }
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind k, fmi2Integer *v) { return fmi2Error; }
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind k, fmi2Boolean *v) { return fmi2Error; }
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind k, fmi2String *v) { return fmi2Error; }
