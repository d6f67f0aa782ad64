#include "vmc_tick.h"

#include <math.h>

void vmc_reference(double t, double ref[TVM_NREF], double ref_rate[TVM_NREF]) {
  ref[0] = 0.02 * sin(t);
  ref[1] = 0.01 * sin(2.0 * t);
  ref[2] = 0.0;
  ref_rate[0] = 0.02 * cos(t);
  ref_rate[1] = 0.02 * cos(2.0 * t);
  ref_rate[2] = 0.0;
}

int vmc_tick(tvm_state *state, double t, const double *q, const double *dq, double *tau, double *work, size_t n_work) {
  double ref[TVM_NREF], ref_rate[TVM_NREF];
  vmc_reference(t, ref, ref_rate);
  return tvm_step(state, TVM_NQ, q, dq, ref, ref_rate, tau, work, n_work);
}
