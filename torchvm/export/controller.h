/* The exported control step of a tuned torchvm run (see the generated constants above).
 *
 * C99, no allocation, no global state: the caller owns the state (tvm_state) and the work buffer
 * (tvm_work_size() doubles). One call of tvm_step per control period (1 / TVM_RATE_HZ s):
 *
 *   1. a non-finite q, qd, reference or reference rate is TVM_FAULT_NONFINITE_INPUT;
 *   2. the controller gives the torque, the next virtual-structure state (symplectic Euler) and the
 *      stored energy at the measured state; a non-finite result is TVM_FAULT_NONFINITE_OUTPUT, a
 *      stored energy above TVM_MAX_ENERGY is TVM_FAULT_ENERGY;
 *   3. the torque is clamped to TVM_EFFORT, then to the last torque +- TVM_MAX_DTAU (the torque
 *      rate limit times the period; none where TVM_MAX_DTAU is INFINITY).
 *
 * On a fault the state is left as it was and tau receives the last torque sent (tvm_state.tau);
 * the caller sends it or stops. TVM_GRAVITY_BY_ROBOT = 1: the torque leaves gravity out, for a
 * robot that adds its own gravity compensation (libfranka); 0: it includes it.
 * Build with -std=c99 -ffp-contract=off and without -ffast-math (the non-finite guards need IEEE
 * semantics); link libm. */
#ifndef TVM_CONTROLLER_H
#define TVM_CONTROLLER_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

enum tvm_fault {
  TVM_OK = 0,
  TVM_FAULT_NONFINITE_INPUT = 1,  /* a measured position/velocity or the reference is NaN or inf */
  TVM_FAULT_NONFINITE_OUTPUT = 2, /* the torque or the structure state would be NaN or inf */
  TVM_FAULT_ENERGY = 3,           /* the stored energy exceeds TVM_MAX_ENERGY */
  TVM_FAULT_STATE_SIZE = 4,       /* nq is not TVM_NQ, or a required pointer is NULL */
  TVM_FAULT_NOT_RESET = 5,        /* tvm_step on a state that tvm_reset did not start */
  TVM_FAULT_WORK_SIZE = 6         /* work is NULL or has fewer than tvm_work_size() doubles */
};

#define TVM_NC_ALLOC (TVM_NC > 0 ? TVM_NC : 1)

typedef struct {
  uint32_t magic;             /* TVM_MAGIC once reset */
  int64_t steps;              /* periods run since the reset */
  double qc[TVM_NC_ALLOC];    /* virtual-structure positions */
  double qcd[TVM_NC_ALLOC];   /* virtual-structure velocities */
  double tau[TVM_NQ];         /* the last torque sent (what a fault sends again) */
  double energy;              /* the stored energy at the last measured state [J] */
  int32_t clamped;            /* bit i: joint i was clamped to its effort in the last step */
  int32_t rate_limited;       /* bit i: joint i was rate-limited in the last step */
} tvm_state;

/* Doubles of work buffer that tvm_reset and tvm_step need. */
size_t tvm_work_size(void);

/* Start from the measured (q, qd) (nq = TVM_NQ values each), the virtual structure at (qc, qcd)
 * (NULL: its initial state) and tau as the last torque sent (NULL: zero). Faults: STATE_SIZE,
 * WORK_SIZE, NONFINITE_INPUT, ENERGY (the stored energy exceeds TVM_MAX_ENERGY); the state is then
 * not started. */
int tvm_reset(tvm_state *state, int nq, const double *q, const double *qd, const double *qc, const double *qcd,
              const double *tau, double *work, size_t n_work);

/* One control period: tau (TVM_NQ) for the measured (q, qd); ref and ref_rate (TVM_NREF each, NULL:
 * zero) are the reference displacement and its rate. Returns TVM_OK or a fault (see above). */
int tvm_step(tvm_state *state, int nq, const double *q, const double *qd, const double *ref, const double *ref_rate,
             double *tau, double *work, size_t n_work);

/* The name of a fault code ("ok", "nonfinite_input", ...; "unknown" for others). */
const char *tvm_fault_name(int code);

#ifdef __cplusplus
}
#endif

#endif /* TVM_CONTROLLER_H */
