/* One period of the figure-8 experiment on an exported controller: the reference at time t and
 * the exported step (torchvm.export). Plain C99, no allocation: what the libfranka callback in
 * franka_vmc.cpp calls, and what tests/test_franka_example.py drives on a simulated plant. */
#ifndef VMC_TICK_H
#define VMC_TICK_H

#include "tvm_controller.h"

#ifdef __cplusplus
extern "C" {
#endif

/* The figure-8 reference displacement [0.02 sin t, 0.01 sin 2t, 0] m and its rate at t [s]. */
void vmc_reference(double t, double ref[TVM_NREF], double ref_rate[TVM_NREF]);

/* tau for the measured (q, dq) at time t since the start; returns tvm_step's fault code (on a
 * fault tau is the last torque sent: send it and stop). */
int vmc_tick(tvm_state *state, double t, const double *q, const double *dq, double *tau, double *work, size_t n_work);

#ifdef __cplusplus
}
#endif

#endif /* VMC_TICK_H */
