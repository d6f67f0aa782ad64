/* Replays a recorded trajectory through the exported control step (torchvm.export).
 *
 *   tvm_replay TRAJECTORY OUT      one line per period in TRAJECTORY: q (TVM_NQ), qd (TVM_NQ), ref and
 *                                  ref_rate (TVM_NREF each); one line per period in OUT: the fault
 *                                  code, then tau (TVM_NQ), as %.17g (exact). The first line also
 *                                  resets the controller (a reset fault is printed, exit status 1).
 *   tvm_replay --bench N TRAJECTORY  N steps over the trajectory (cycled), each timed with the
 *                                  monotonic clock; prints median, p99.9 and max in microseconds. */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "tvm_controller.h"

#define TVM_ROW (2 * TVM_NQ + 2 * TVM_NREF)

static double *read_rows(const char *path, long *count) {
  FILE *f = fopen(path, "r");
  if (f == NULL) {
    fprintf(stderr, "tvm_replay: cannot open %s\n", path);
    return NULL;
  }
  long cap = 1024, n = 0;
  double *rows = malloc(sizeof(double) * TVM_ROW * cap);
  for (;;) {
    if (n == cap) {
      cap *= 2;
      rows = realloc(rows, sizeof(double) * TVM_ROW * cap);
    }
    int got = 0;
    for (int j = 0; j < TVM_ROW; j++) got += fscanf(f, "%lf", &rows[n * TVM_ROW + j]) == 1;
    if (got == 0) break;
    if (got != TVM_ROW) {
      fprintf(stderr, "tvm_replay: %s line %ld: expected %d numbers, got %d\n", path, n + 1, TVM_ROW, got);
      fclose(f);
      free(rows);
      return NULL;
    }
    n++;
  }
  fclose(f);
  *count = n;
  return rows;
}

static int compare(const void *a, const void *b) {
  const double x = *(const double *)a, y = *(const double *)b;
  return (x > y) - (x < y);
}

int main(int argc, char **argv) {
  const int bench = argc == 4 && strcmp(argv[1], "--bench") == 0;
  if (!bench && argc != 3) {
    fprintf(stderr, "usage: %s TRAJECTORY OUT | %s --bench N TRAJECTORY\n", argv[0], argv[0]);
    return 2;
  }
  long n = 0;
  double *rows = read_rows(argv[bench ? 3 : 1], &n);
  if (rows == NULL || n == 0) return 2;
  const size_t n_work = tvm_work_size();
  double *work = malloc(sizeof(double) * (n_work > 0 ? n_work : 1));
  tvm_state state;
  double tau[TVM_NQ];
  int code = tvm_reset(&state, TVM_NQ, rows, rows + TVM_NQ, NULL, NULL, NULL, work, n_work);
  if (code != TVM_OK) {
    fprintf(stderr, "tvm_replay: reset: fault %d (%s)\n", code, tvm_fault_name(code));
    return 1;
  }
  if (bench) {
    const long steps = atol(argv[2]);
    double *us = malloc(sizeof(double) * (steps > 0 ? steps : 1));
    long faults = 0;
    for (long k = 0; k < steps; k++) {
      const double *r = rows + (k % n) * TVM_ROW;
      struct timespec t0, t1;
      clock_gettime(CLOCK_MONOTONIC, &t0);
      code = tvm_step(&state, TVM_NQ, r, r + TVM_NQ, r + 2 * TVM_NQ, r + 2 * TVM_NQ + TVM_NREF, tau, work, n_work);
      clock_gettime(CLOCK_MONOTONIC, &t1);
      us[k] = 1e6 * (double)(t1.tv_sec - t0.tv_sec) + 1e-3 * (double)(t1.tv_nsec - t0.tv_nsec);
      faults += code != TVM_OK;
    }
    qsort(us, steps, sizeof(double), compare);
    printf("steps %ld median_us %.4f p999_us %.4f max_us %.4f faults %ld\n", steps, us[steps / 2],
           us[(long)(0.999 * (double)(steps - 1))], us[steps - 1], faults);
    free(us);
  } else {
    FILE *out = fopen(argv[2], "w");
    if (out == NULL) {
      fprintf(stderr, "tvm_replay: cannot write %s\n", argv[2]);
      return 2;
    }
    for (long k = 0; k < n; k++) {
      const double *r = rows + k * TVM_ROW;
      code = tvm_step(&state, TVM_NQ, r, r + TVM_NQ, r + 2 * TVM_NQ, r + 2 * TVM_NQ + TVM_NREF, tau, work, n_work);
      fprintf(out, "%d", code);
      for (int i = 0; i < TVM_NQ; i++) fprintf(out, " %.17g", tau[i]);
      fprintf(out, "\n");
    }
    fclose(out);
  }
  free(work);
  free(rows);
  return 0;
}
