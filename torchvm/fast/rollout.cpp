// The rollout driver of the fast path (torchvm.fast.kernel): a fixed-step Runge-Kutta integration
// of the augmented ODE of all scenarios over the time grid (tvm_forward), and either its discrete
// adjoint (tvm_backward) or, with TVM_SENSITIVITY, the integration of the forward sensitivities
// alongside the state (tvm_forward_sensitivity). LANES scenarios form a block, integrated in the SIMD
// lanes over the whole horizon; blocks run over OpenMP threads, each with its arrays on the heap.
//
// Spliced after the generated part, which defines
//   NX, NZ, NP, NS, NR: system states, augmented states, parameters, signal and per-scenario numbers;
//   NQ: the values that depend on the parameters alone (torchvm.codegen.hoist), computed once per block;
//   NC: conditions checked on every right-hand-side call (run-time checks, then the assumption
//       check of the folding, see torchvm.codegen.emit), NA the index of that last one (-1: none);
//   NSTAGE, CT, A, BW: the scheme's tableau; WS: the vectors of workspace the generated functions need;
//   pre(th, thu, pr, ok, ws): the NQ parameter-only values pr (and *ok: their assumptions held);
//   rhs(t, z, th, thu, pr, pru, sg, rc, out, ok, tp, ws), which also writes the NT costly values of its
//   evaluation that the vector-Jacobian product reads (the tape tp), and
//   rhs_vjp(t, z, th, thu, pr, pru, sg, rc, tp, lam, gz, gth, gsg, gp, df, ws), accumulating the cotangents
//   gp of pr, which pre_vjp(th, thu, gp, gth, ws) chains back into gth once per block; the ND outer
//   products x dᵀ that add into gth or gp (DF_T 0 / 1) at DF_O, m = DF_M, n = DF_N, it writes as factors
//   into its slot df (x at DF_B, d after it; NDF vectors a slot), and the driver sums a chunk of slots;
//   or with TVM_SENSITIVITY rhs_jvp(t, z, th, thu, pr, pru, sg, rc, S, out, Sdot, ok, ws) (NQ = 0);
//   thu (pru) is the parameter row (the parameter-only values) all lanes of the block share, or null
//   where they differ.

constexpr int NP1 = NP > 0 ? NP : 1, NQ1 = NQ > 0 ? NQ : 1, NT1 = NT > 0 ? NT : 1, NR1 = NR > 0 ? NR : 1, NC1 = NC > 0 ? NC : 1;

namespace {

// Scenario b0 + l in lane l; lanes past the last scenario repeat it.
inline void load(const double* src, int64_t B, int64_t b0, int n, V* dst) {
  for (int j = 0; j < n; j++)
    for (int l = 0; l < LANES; l++) {
      const int64_t b = b0 + l < B ? b0 + l : B - 1;
      dst[j][l] = src[b * n + j];
    }
}

inline void store(double* dst, int64_t B, int64_t b0, int n, const V* src) {
  for (int j = 0; j < n; j++)
    for (int l = 0; l < LANES && b0 + l < B; l++) dst[(b0 + l) * n + j] = src[j][l];
}

inline double stage_time(int i, double t0, double t1, double dt) {
  return CT[i] == 1.0 ? t1 : t0 + CT[i] * dt;
}

// y = z + dt * sum_m A[i][m] k[m] for the stage i (n entries per stage; k is [NSTAGE][n]).
inline void stage_input(int i, double dt, const V* z, const V* k, int n, V* y) {
  for (int j = 0; j < n; j++) {
    V acc = C(0.0);
    for (int m = 0; m < i; m++)
      if (A[i][m] != 0.0) acc += A[i][m] * k[m * n + j];
    y[j] = i ? z[j] + dt * acc : z[j];
  }
}

// z += dt * sum_i BW[i] k[i] (n entries per stage).
inline void step(double dt, const V* k, int n, V* z) {
  for (int j = 0; j < n; j++) {
    V acc = C(0.0);
    for (int i = 0; i < NSTAGE; i++)
      if (BW[i] != 0.0) acc += BW[i] * k[i * n + j];
    z[j] = z[j] + dt * acc;
  }
}

// Marks the lanes whose system state is non-finite or above the bound at step s; true if every
// lane of a scenario has failed.
inline bool check(const V* z, double bound, int64_t s, int64_t B, int64_t b0, int64_t* fail) {
  bool all = true;
  for (int l = 0; l < LANES && b0 + l < B; l++) {
    if (fail[l] < 0)
      for (int j = 0; j < NX; j++)
        if (!(std::fabs(z[j][l]) <= bound)) {
          fail[l] = s;
          break;
        }
    all = all && fail[l] >= 0;
  }
  return all;
}

// The step each scenario diverged at (-1: never) and the first condition it violated (-1: none).
inline void finish(int64_t B, int64_t b0, const int64_t* failv, const M* okacc, int64_t* fail, int64_t* bad) {
  for (int l = 0; l < LANES && b0 + l < B; l++) {
    fail[b0 + l] = failv[l];
    bad[b0 + l] = -1;
    for (int c = 0; c < NC; c++)
      if (!okacc[c][l]) {
        bad[b0 + l] = c;
        break;
      }
  }
}

// The parameter row shared by every scenario of the block, or null where they differ.
inline const double* uniform_row(const double* th, int64_t B, int64_t b0) {
  const int64_t last = (b0 + LANES < B ? b0 + LANES : B) - 1;
  for (int64_t b = b0 + 1; b <= last; b++)
    if (std::memcmp(th + b * NP, th + b0 * NP, sizeof(double) * NP) != 0) return nullptr;
  return th + b0 * NP;
}

// Loads a block's scenarios (initial states, parameters, signals, per-scenario rows) and clears its
// divergence steps and condition flags; returns the parameter row its scenarios share, or null.
inline const double* start_block(int64_t B, int64_t b0, const double* z0, const double* th, const double* sg,
                                 const double* rc, V* z, V* thv, V* sgv, V* rcv, int64_t* failv, M* okacc) {
  for (int l = 0; l < LANES; l++) failv[l] = -1;
  for (int c = 0; c < NC; c++) okacc[c] = MTRUE;
  load(z0, B, b0, NZ, z);
  load(th, B, b0, NP, thv);
  load(sg, B, b0, NS, sgv);
  load(rc, B, b0, NR, rcv);
  return uniform_row(th, B, b0);
}

// The block's parameter-only values (pr, and their uniform copy pru where the block shares its parameters:
// returned, else null); the lanes whose assumptions failed are marked in okacc.
inline const double* precompute(const V* thv, const double* thu, V* pr, double* pru, M* okacc, V* ws) {
  M okp = MTRUE;
  pre(thv, thu, pr, &okp, ws);
  if (NA >= 0) okacc[NA] &= okp;
  if (!thu) return nullptr;
  for (int k = 0; k < NQ; k++) pru[k] = pr[k][0];
  return pru;
}

// out[i n + j] += sum_c x_c[i] d_c[j] over `count` slots of NDF vectors (x at a, d at b in a slot): the
// deferred weight gradients of a chunk of stages as one product, in tiles of 2 x 4 register accumulators.
inline void outer_sum(const V* df, int count, int a, int b, int m, int n, V* out) {
  int i = 0;
  for (; i + 2 <= m; i += 2) {
    int j = 0;
    for (; j + 4 <= n; j += 4) {
      V s00 = C(0.0), s01 = C(0.0), s02 = C(0.0), s03 = C(0.0), s10 = C(0.0), s11 = C(0.0), s12 = C(0.0), s13 = C(0.0);
      for (int c = 0; c < count; c++) {
        const V* r = df + (size_t)c * NDF;
        const V x0 = r[a + i], x1 = r[a + i + 1], y0 = r[b + j], y1 = r[b + j + 1], y2 = r[b + j + 2], y3 = r[b + j + 3];
        s00 += x0 * y0; s01 += x0 * y1; s02 += x0 * y2; s03 += x0 * y3;
        s10 += x1 * y0; s11 += x1 * y1; s12 += x1 * y2; s13 += x1 * y3;
      }
      V* o0 = out + i * n + j;
      V* o1 = o0 + n;
      o0[0] += s00; o0[1] += s01; o0[2] += s02; o0[3] += s03;
      o1[0] += s10; o1[1] += s11; o1[2] += s12; o1[3] += s13;
    }
    for (; j < n; j++) {
      V s0 = C(0.0), s1 = C(0.0);
      for (int c = 0; c < count; c++) {
        const V* r = df + (size_t)c * NDF;
        s0 += r[a + i] * r[b + j];
        s1 += r[a + i + 1] * r[b + j];
      }
      out[i * n + j] += s0;
      out[(i + 1) * n + j] += s1;
    }
  }
  for (; i < m; i++)
    for (int j = 0; j < n; j++) {
      V s = C(0.0);
      for (int c = 0; c < count; c++) s += df[(size_t)c * NDF + a + i] * df[(size_t)c * NDF + b + j];
      out[i * n + j] += s;
    }
}

// The deferred outer products of `count` slots added into gth and gp.
inline void flush(const V* df, int count, V* gth, V* gp) {
  for (int p = 0; p < ND; p++)
    outer_sum(df, count, DF_B[p], DF_B[p] + DF_M[p], DF_M[p], DF_N[p], (DF_T[p] ? gp : gth) + DF_O[p]);
}

// Stage calls whose deferred outer products are summed together (a chunk: 8 keeps the slots of a
// 64-wide layer in the L1 cache; 16 was 9 % slower on the MLP cart).
constexpr int CHUNK = 8;

// Consecutive arrays carved out of one heap allocation.
struct Arena {
  std::vector<V> mem;
  size_t used = 0;
  explicit Arena(size_t n) : mem(n) {}
  V* take(size_t n) {
    V* p = mem.data() + used;
    used += n;
    return p;
  }
};

}  // namespace

extern "C" void tvm_forward(int64_t B, int64_t N, const double* grid, const double* z0, const double* th,
                            const double* sg, const double* rc, double bound, double* zT, double* states,
                            int64_t* fail, int64_t* bad, int threads) {
  const int64_t nblk = (B + LANES - 1) / LANES;
  #pragma omp parallel num_threads(threads)
  {
    Arena arena(NZ + NP1 + NQ1 + NS + NR1 + NSTAGE * NZ + NZ + NT1 + WS + 1);
    V *z = arena.take(NZ), *thv = arena.take(NP1), *prv = arena.take(NQ1), *sgv = arena.take(NS), *rcv = arena.take(NR1);
    V *k = arena.take(NSTAGE * NZ), *y = arena.take(NZ), *tp = arena.take(NT1), *ws = arena.take(WS + 1);
    std::vector<M> ok(NC1), okacc(NC1);
    std::vector<double> pruv(NQ1);
    #pragma omp for schedule(dynamic, 1)
    for (int64_t blk = 0; blk < nblk; blk++) {
      const int64_t b0 = blk * LANES;
      int64_t failv[LANES];
      const double* thu = start_block(B, b0, z0, th, sg, rc, z, thv, sgv, rcv, failv, okacc.data());
      const double* pru = precompute(thv, thu, prv, pruv.data(), okacc.data(), ws);
      for (int64_t s = 0; s <= N; s++) {
        if (states) std::memcpy(states + (s * nblk + blk) * NZ * LANES, z, sizeof(V) * NZ);
        if (check(z, bound, s, B, b0, failv) || s == N) break;
        const double t0 = grid[s], t1 = grid[s + 1], dt = t1 - t0;
        for (int i = 0; i < NSTAGE; i++) {
          stage_input(i, dt, z, k, NZ, y);
          rhs(stage_time(i, t0, t1, dt), y, thv, thu, prv, pru, sgv, rcv, k + i * NZ, ok.data(), tp, ws);
          for (int c = 0; c < NC; c++) okacc[c] &= ok[c];
        }
        step(dt, k, NZ, z);
      }
      store(zT, B, b0, NZ, z);
      finish(B, b0, failv, okacc.data(), fail, bad);
    }
  }
}

#ifndef TVM_SENSITIVITY

extern "C" void tvm_backward(int64_t B, int64_t N, const double* grid, const double* states, const double* th,
                             const double* sg, const double* rc, const double* lamT, double* lam0, double* gth,
                             double* gsg, int threads) {
  const int64_t nblk = (B + LANES - 1) / LANES;
  #pragma omp parallel num_threads(threads)
  {
    Arena arena(NZ + NP1 + 2 * NQ1 + NS + NR1 + 3 * NSTAGE * NZ + NP1 + NS + NZ + NSTAGE * NT1 + CHUNK * NDF + WS + 1);
    V *lam = arena.take(NZ), *thv = arena.take(NP1), *prv = arena.take(NQ1), *sgv = arena.take(NS), *rcv = arena.take(NR1);
    V *Y = arena.take(NSTAGE * NZ), *k = arena.take(NSTAGE * NZ), *kbar = arena.take(NSTAGE * NZ);
    V *gthv = arena.take(NP1), *gprv = arena.take(NQ1), *gsgv = arena.take(NS), *ybar = arena.take(NZ);
    V *tape = arena.take(NSTAGE * NT1), *df = arena.take(CHUNK * NDF), *ws = arena.take(WS + 1);
    std::vector<M> ok(NC1), okacc(NC1);
    std::vector<double> pruv(NQ1);
    #pragma omp for schedule(dynamic, 1)
    for (int64_t blk = 0; blk < nblk; blk++) {
      const int64_t b0 = blk * LANES;
      load(lamT, B, b0, NZ, lam);
      load(th, B, b0, NP, thv);
      load(sg, B, b0, NS, sgv);
      load(rc, B, b0, NR, rcv);
      const double* thu = uniform_row(th, B, b0);
      const double* pru = precompute(thv, thu, prv, pruv.data(), okacc.data(), ws);
      for (int j = 0; j < NP; j++) gthv[j] = C(0.0);
      for (int j = 0; j < NQ; j++) gprv[j] = C(0.0);
      for (int j = 0; j < NS; j++) gsgv[j] = C(0.0);
      int slots = 0;  // filled slots of df
      for (int64_t s = N - 1; s >= 0; s--) {
        const V* z = reinterpret_cast<const V*>(states + (s * nblk + blk) * NZ * LANES);
        const double t0 = grid[s], t1 = grid[s + 1], dt = t1 - t0;
        for (int i = 0; i < NSTAGE; i++) {  // the stages again, with their tapes (the last one's output is not needed)
          stage_input(i, dt, z, k, NZ, Y + i * NZ);
          if (i < NSTAGE - 1 || NT > 0)
            rhs(stage_time(i, t0, t1, dt), Y + i * NZ, thv, thu, prv, pru, sgv, rcv, k + i * NZ, ok.data(), tape + i * NT, ws);
        }
        for (int i = 0; i < NSTAGE; i++)
          for (int j = 0; j < NZ; j++) kbar[i * NZ + j] = (dt * BW[i]) * lam[j];
        for (int i = NSTAGE - 1; i >= 0; i--) {
          rhs_vjp(stage_time(i, t0, t1, dt), Y + i * NZ, thv, thu, prv, pru, sgv, rcv, tape + i * NT, kbar + i * NZ, ybar, gthv,
                  gsgv, gprv, df + (size_t)slots * NDF, ws);
          if (ND > 0 && ++slots == CHUNK) {
            flush(df, slots, gthv, gprv);
            slots = 0;
          }
          for (int j = 0; j < NZ; j++) {
            lam[j] += ybar[j];
            for (int m = 0; m < i; m++)
              if (A[i][m] != 0.0) kbar[m * NZ + j] += (dt * A[i][m]) * ybar[j];
          }
        }
      }
      if (ND > 0 && slots > 0) flush(df, slots, gthv, gprv);
      if (NQ > 0) pre_vjp(thv, thu, gprv, gthv, ws);
      store(lam0, B, b0, NZ, lam);
      store(gth, B, b0, NP, gthv);
      store(gsg, B, b0, NS, gsgv);
    }
  }
}

#else

extern "C" void tvm_forward_sensitivity(int64_t B, int64_t N, const double* grid, const double* z0, const double* th,
                                        const double* sg, const double* rc, double bound, double* zT, double* ST,
                                        int64_t* fail, int64_t* bad, int threads) {
  const int64_t nblk = (B + LANES - 1) / LANES;
  constexpr int NZP = NZ * NP;
  #pragma omp parallel num_threads(threads)
  {
    Arena arena(NZ + NP1 + NQ1 + NS + NR1 + NSTAGE * NZ + NZ + (NSTAGE + 2) * NZP + NT1 + WS + 1);
    V *z = arena.take(NZ), *thv = arena.take(NP1), *prv = arena.take(NQ1), *sgv = arena.take(NS), *rcv = arena.take(NR1);
    V *k = arena.take(NSTAGE * NZ), *y = arena.take(NZ), *S = arena.take(NZP), *kS = arena.take(NSTAGE * NZP);
    V *yS = arena.take(NZP), *ws = arena.take(WS + 1);
    std::vector<M> ok(NC1), okacc(NC1);
    #pragma omp for schedule(dynamic, 1)
    for (int64_t blk = 0; blk < nblk; blk++) {
      const int64_t b0 = blk * LANES;
      int64_t failv[LANES];
      const double* thu = start_block(B, b0, z0, th, sg, rc, z, thv, sgv, rcv, failv, okacc.data());
      for (int j = 0; j < NZP; j++) S[j] = C(0.0);
      for (int64_t s = 0; s <= N; s++) {
        if (check(z, bound, s, B, b0, failv) || s == N) break;
        const double t0 = grid[s], t1 = grid[s + 1], dt = t1 - t0;
        for (int i = 0; i < NSTAGE; i++) {
          stage_input(i, dt, z, k, NZ, y);
          stage_input(i, dt, S, kS, NZP, yS);
          rhs_jvp(stage_time(i, t0, t1, dt), y, thv, thu, prv, nullptr, sgv, rcv, yS, k + i * NZ, kS + i * NZP, ok.data(), ws);
          for (int c = 0; c < NC; c++) okacc[c] &= ok[c];
        }
        step(dt, k, NZ, z);
        step(dt, kS, NZP, S);
      }
      store(zT, B, b0, NZ, z);
      store(ST, B, b0, NZP, S);
      finish(B, b0, failv, okacc.data(), fail, bad);
    }
  }
}

#endif
