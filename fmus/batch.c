/*
 * batch.c -- the batched stepper: one call from Python serves every plant FMU of a phase.
 *
 * Python (bipform.orchestrator.plants.fmu.PlantBatch) fills one BatchPlant per FMU with the FMU's
 * own function pointers (taken from fmpy's loaded library), its instance, its value
 * references and its slices of two shared double buffers, then calls per lock step
 *
 *     bipform_batch_get      y, x -> o                         (fmi2GetReal / fmi3GetFloat64)
 *     bipform_batch_set      u -> FMU; y -> o if feedthrough   (fmi2SetReal / fmi3SetFloat64)
 *     bipform_batch_do_step  k*Ts -> (k+1)*Ts                  (fmi2DoStep / fmi3DoStep)
 *
 * on the plants [lo, hi), in order, making exactly the calls FmuPlant makes one plant at a
 * time. Each stops at the first plant whose status is above Warning, reports it in a
 * BatchFailure and returns 1 (0: every plant returned OK or Warning).
 * Compiled by bipform.fmus.builder.build_batch_library; the struct layout is mirrored by
 * ctypes in plants.py (bipform_batch_plant_size lets Python check it).
 */
#include <stddef.h>

#include "fmi2FunctionTypes.h"
#include "fmi3FunctionTypes.h"

#if defined(_WIN32)
#define BATCH_EXPORT __declspec(dllexport)
#else
#define BATCH_EXPORT __attribute__((visibility("default")))
#endif

/* a status above this fails the phase (fmi2Warning == fmi3Warning) */
#define BATCH_WARNING 1

/* what failed (BatchFailure.call) */
enum { BATCH_CALL_GET = 0, BATCH_CALL_SET = 1, BATCH_CALL_DO_STEP = 2 };

typedef struct {
    int fmi_version; /* 2 or 3 */
    int feedthrough; /* read y again after setting u */
    void *instance;  /* fmi2Component / fmi3Instance */
    union {
        fmi2GetRealTYPE *fmi2;
        fmi3GetFloat64TYPE *fmi3;
    } get;
    union {
        fmi2SetRealTYPE *fmi2;
        fmi3SetFloat64TYPE *fmi3;
    } set;
    union {
        fmi2DoStepTYPE *fmi2;
        fmi3DoStepTYPE *fmi3;
    } do_step;
    union {
        const fmi2ValueReference *fmi2;
        const fmi3ValueReference *fmi3;
    } u_vr;      /* inputs */
    size_t n_u_vr;
    size_t nu;   /* values behind u_vr */
    union {
        const fmi2ValueReference *fmi2;
        const fmi3ValueReference *fmi3;
    } o_vr;      /* outputs, then states */
    size_t n_o_vr;
    size_t no;   /* values behind o_vr */
    size_t n_y_vr; /* the outputs: the first n_y_vr of o_vr ... */
    size_t ny;     /* ... with ny values */
    const double *u; /* nu inputs */
    double *o;       /* no values: y then x */
    double Ts;       /* the communication step */
} BatchPlant;

typedef struct {
    size_t index; /* the failing plant */
    int call;     /* BATCH_CALL_* */
    int status;   /* its fmi2Status / fmi3Status */
} BatchFailure;

static int failed(BatchFailure *failure, size_t index, int call, int status) {
    failure->index = index;
    failure->call = call;
    failure->status = status;
    return 1;
}

/* the first n_vr value references of o_vr (n values) into o */
static int get_values(const BatchPlant *p, size_t n_vr, size_t n) {
    if (p->fmi_version == 3) {
        return (int)p->get.fmi3(p->instance, p->o_vr.fmi3, n_vr, p->o, n);
    }
    return (int)p->get.fmi2(p->instance, p->o_vr.fmi2, n_vr, p->o);
}

BATCH_EXPORT size_t bipform_batch_plant_size(void) { return sizeof(BatchPlant); }

BATCH_EXPORT int bipform_batch_get(const BatchPlant *plants, size_t lo, size_t hi,
                                   BatchFailure *failure) {
    for (size_t i = lo; i < hi; i++) {
        int status = get_values(&plants[i], plants[i].n_o_vr, plants[i].no);
        if (status > BATCH_WARNING) {
            return failed(failure, i, BATCH_CALL_GET, status);
        }
    }
    return 0;
}

BATCH_EXPORT int bipform_batch_set(const BatchPlant *plants, size_t lo, size_t hi,
                                   BatchFailure *failure) {
    for (size_t i = lo; i < hi; i++) {
        const BatchPlant *p = &plants[i];
        int status;
        if (p->nu) {
            if (p->fmi_version == 3) {
                status = (int)p->set.fmi3(p->instance, p->u_vr.fmi3, p->n_u_vr, p->u, p->nu);
            } else {
                status = (int)p->set.fmi2(p->instance, p->u_vr.fmi2, p->n_u_vr, p->u);
            }
            if (status > BATCH_WARNING) {
                return failed(failure, i, BATCH_CALL_SET, status);
            }
        }
        if (p->feedthrough) {
            status = get_values(p, p->n_y_vr, p->ny);
            if (status > BATCH_WARNING) {
                return failed(failure, i, BATCH_CALL_GET, status);
            }
        }
    }
    return 0;
}

BATCH_EXPORT int bipform_batch_do_step(const BatchPlant *plants, size_t lo, size_t hi,
                                       long long k, BatchFailure *failure) {
    for (size_t i = lo; i < hi; i++) {
        const BatchPlant *p = &plants[i];
        double t = (double)k * p->Ts; /* from k, never accumulated (as FmuPlant.do_step) */
        int status;
        if (p->fmi_version == 3) {
            fmi3Boolean event, terminate, early;
            fmi3Float64 last;
            status = (int)p->do_step.fmi3(p->instance, t, p->Ts, fmi3True, &event, &terminate,
                                          &early, &last);
        } else {
            status = (int)p->do_step.fmi2(p->instance, t, p->Ts, fmi2True);
        }
        if (status > BATCH_WARNING) {
            return failed(failure, i, BATCH_CALL_DO_STEP, status);
        }
    }
    return 0;
}
