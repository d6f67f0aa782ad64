// The head of every generated kernel (torchvm.codegen.emit): the SIMD vector types and the vector
// math functions. Before it, the generated part defines TVM_LANES (doubles per vector) and, where
// glibc's libmvec has the vector functions, TVM_MVEC_PREFIX (their name prefix, e.g. _ZGVdN4v_).
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#define LANES TVM_LANES
typedef double V __attribute__((vector_size(LANES * 8)));  // one double per scenario of a block
typedef long long M __attribute__((vector_size(LANES * 8)));  // a condition per scenario: -1 true, 0 false
// C(x): x in every lane (a plain broadcast, one instruction: x + 0 would turn -0.0 into +0.0)
static inline V tvm_splat(double x) {
#if LANES == 8
  return (V){x, x, x, x, x, x, x, x};
#elif LANES == 4
  return (V){x, x, x, x};
#else
  return (V){x, x};
#endif
}
#define C(x) tvm_splat(x)
#define MTRUE ((M){} - 1)
#define MFALSE ((M){})

#define TVM_CAT2(a, b) a##b
#define TVM_CAT(a, b) TVM_CAT2(a, b)
#ifdef TVM_MVEC_PREFIX
#define TVM_VMATH(f) \
  extern "C" V TVM_CAT(TVM_MVEC_PREFIX, f)(V); \
  static inline V v_##f(V x) { return TVM_CAT(TVM_MVEC_PREFIX, f)(x); }
// tanh x = e / (e + 2) with e = expm1(2x) (within 3 ulp; about half the cost of libmvec's tanh); above
// x = 20 it is 1 to the last bit, so x is taken as 20 there (expm1 would overflow)
#define TVM_VMATH_TANH \
  extern "C" V TVM_CAT(TVM_MVEC_PREFIX, expm1)(V); \
  static inline __attribute__((always_inline)) V v_tanh(V x) { \
    const V e = TVM_CAT(TVM_MVEC_PREFIX, expm1)(C(2.0) * (x > C(20.0) ? C(20.0) : x)); \
    return e / (e + C(2.0)); }
#else
#define TVM_VMATH(f) \
  static inline V v_##f(V x) { V r; for (int i = 0; i < LANES; i++) r[i] = std::f(x[i]); return r; }
#define TVM_VMATH_TANH TVM_VMATH(tanh)
#endif

static inline V v_sqrt(V x) { V r; for (int i = 0; i < LANES; i++) r[i] = __builtin_sqrt(x[i]); return r; }
