/* The control step around the generated controller function (torchvm.export): the caller's state,
 * the guards, the limits. Spliced after the generated part, which defines tvm_kernel(in, out, fin,
 * ws) with inputs (q, qd, qc, qcd, ref, ref_rate) and outputs (tau, qc+, qcd+, energy), TVM_NI,
 * TVM_NO (the offsets of the input and output rows in the work buffer) and TVM_WS. */

static const double tvm_effort[TVM_NQ] = TVM_EFFORT;

size_t tvm_work_size(void) { return (size_t)(TVM_NI_TOTAL + TVM_NO_TOTAL + TVM_WS); }

const char *tvm_fault_name(int code) {
  switch (code) {
    case TVM_OK: return "ok";
    case TVM_FAULT_NONFINITE_INPUT: return "nonfinite_input";
    case TVM_FAULT_NONFINITE_OUTPUT: return "nonfinite_output";
    case TVM_FAULT_ENERGY: return "energy";
    case TVM_FAULT_STATE_SIZE: return "state_size";
    case TVM_FAULT_NOT_RESET: return "not_reset";
    case TVM_FAULT_WORK_SIZE: return "work_size";
    default: return "unknown";
  }
}

static int tvm_finite(const double *x, int n) {
  for (int i = 0; i < n; i++)
    if (!isfinite(x[i])) return 0;
  return 1;
}

/* Evaluate the controller in the work buffer; returns whether the values its program assumed
 * finite were finite. The outputs are at out[0..3]. */
static int tvm_evaluate(double *work, double **out, const double *q, const double *qd, const double *qc,
                        const double *qcd, const double *ref, const double *ref_rate) {
  static const int ni[6] = TVM_NI_SIZES;
  static const int no[4] = TVM_NO_SIZES;
  const double *src[6] = {q, qd, qc, qcd, ref, ref_rate};
  double *in[6];
  double *next = work;
  for (int a = 0; a < 6; a++) {
    in[a] = next;
    for (int j = 0; j < ni[a]; j++) next[j] = src[a] != NULL ? src[a][j] : 0.0;
    next += ni[a];
  }
  for (int a = 0; a < 4; a++) {
    out[a] = next;
    next += no[a];
  }
  M fin = MFALSE;
  tvm_kernel(in, out, &fin, next);
  return fin != MFALSE;
}

static int tvm_check_call(const tvm_state *state, int nq, const double *q, const double *qd, const double *work,
                          size_t n_work) {
  if (state == NULL || nq != TVM_NQ || q == NULL || qd == NULL) return TVM_FAULT_STATE_SIZE;
  if (work == NULL || n_work < tvm_work_size()) return TVM_FAULT_WORK_SIZE;
  return TVM_OK;
}

int tvm_reset(tvm_state *state, int nq, const double *q, const double *qd, const double *qc, const double *qcd,
              const double *tau, double *work, size_t n_work) {
  static const double qc0[TVM_NC_ALLOC] = TVM_QC0;
  static const double qcd0[TVM_NC_ALLOC] = TVM_QCD0;
  int code = tvm_check_call(state, nq, q, qd, work, n_work);
  if (code != TVM_OK) return code;
  state->magic = 0;
  const double *c = qc != NULL ? qc : qc0, *cd = qcd != NULL ? qcd : qcd0;
  if (!tvm_finite(q, TVM_NQ) || !tvm_finite(qd, TVM_NQ) || !tvm_finite(c, TVM_NC) || !tvm_finite(cd, TVM_NC) ||
      (tau != NULL && !tvm_finite(tau, TVM_NQ)))
    return TVM_FAULT_NONFINITE_INPUT;
  double *out[4];
  tvm_evaluate(work, out, q, qd, c, cd, NULL, NULL);
  if (!(out[3][0] <= TVM_MAX_ENERGY)) return TVM_FAULT_ENERGY;
  for (int i = 0; i < TVM_NC; i++) {
    state->qc[i] = c[i];
    state->qcd[i] = cd[i];
  }
  for (int i = 0; i < TVM_NQ; i++) state->tau[i] = tau != NULL ? tau[i] : 0.0;
  state->energy = out[3][0];
  state->steps = 0;
  state->clamped = state->rate_limited = 0;
  state->magic = TVM_MAGIC;
  return TVM_OK;
}

int tvm_step(tvm_state *state, int nq, const double *q, const double *qd, const double *ref, const double *ref_rate,
             double *tau, double *work, size_t n_work) {
  if (state == NULL || tau == NULL) return TVM_FAULT_STATE_SIZE;
  if (state->magic != TVM_MAGIC) return TVM_FAULT_NOT_RESET;
  for (int i = 0; i < TVM_NQ; i++) tau[i] = state->tau[i]; /* what a fault sends */
  int code = tvm_check_call(state, nq, q, qd, work, n_work);
  if (code != TVM_OK) return code;
  if (!tvm_finite(q, TVM_NQ) || !tvm_finite(qd, TVM_NQ) || (ref != NULL && !tvm_finite(ref, TVM_NREF)) ||
      (ref_rate != NULL && !tvm_finite(ref_rate, TVM_NREF)))
    return TVM_FAULT_NONFINITE_INPUT;
  double *out[4];
  const int fin = tvm_evaluate(work, out, q, qd, state->qc, state->qcd, ref, ref_rate);
  if (!fin || !tvm_finite(out[0], TVM_NQ) || !tvm_finite(out[1], TVM_NC) || !tvm_finite(out[2], TVM_NC))
    return TVM_FAULT_NONFINITE_OUTPUT;
  if (!(out[3][0] <= TVM_MAX_ENERGY)) return TVM_FAULT_ENERGY;
  int32_t clamped = 0, limited = 0;
  for (int i = 0; i < TVM_NQ; i++) {
    double v = out[0][i];
    if (v > tvm_effort[i] || v < -tvm_effort[i]) clamped |= (int32_t)1 << i;
    v = v > tvm_effort[i] ? tvm_effort[i] : (v < -tvm_effort[i] ? -tvm_effort[i] : v);
    const double lo = state->tau[i] - TVM_MAX_DTAU, hi = state->tau[i] + TVM_MAX_DTAU;
    if (v < lo || v > hi) limited |= (int32_t)1 << i;
    v = v < lo ? lo : (v > hi ? hi : v);
    tau[i] = v;
  }
  for (int i = 0; i < TVM_NC; i++) {
    state->qc[i] = out[1][i];
    state->qcd[i] = out[2][i];
  }
  for (int i = 0; i < TVM_NQ; i++) state->tau[i] = tau[i];
  state->energy = out[3][0];
  state->clamped = clamped;
  state->rate_limited = limited;
  state->steps += 1;
  return TVM_OK;
}
