// Maps a batch of rows through a generated row function (torchvm.codegen.rows): LANES rows per
// block in SIMD lanes, blocks over OpenMP threads.
//
// Spliced after the generated part, which defines NIN and NOUT (the number of input and output
// arrays), NI[NIN] and NO[NOUT] (their sizes per row), NI_TOTAL and NO_TOTAL (their sums), WS (the
// workspace of the row function) and
//   static void row(V* const* in, V* const* out, M* fin, V* ws);
// which sets fin to whether the values its folding assumed finite were finite.

extern "C" void tvm_rows(int64_t B, const double* const* ins, double* const* outs, int8_t* valid, int threads) {
  const int64_t nblk = (B + LANES - 1) / LANES;
  #pragma omp parallel num_threads(threads)
  {
    std::vector<V> mem(NI_TOTAL + NO_TOTAL + WS + 1);
    V* in[NIN];
    V* out[NOUT];
    V* next = mem.data();
    for (int a = 0; a < NIN; a++) { in[a] = next; next += NI[a]; }
    for (int a = 0; a < NOUT; a++) { out[a] = next; next += NO[a]; }
    V* ws = next;
    #pragma omp for schedule(static)
    for (int64_t blk = 0; blk < nblk; blk++) {
      const int64_t b0 = blk * LANES;
      for (int a = 0; a < NIN; a++)
        for (int j = 0; j < NI[a]; j++)
          for (int l = 0; l < LANES; l++) {
            const int64_t b = b0 + l < B ? b0 + l : B - 1;
            in[a][j][l] = ins[a][b * NI[a] + j];
          }
      M fin;
      row(in, out, &fin, ws);
      for (int a = 0; a < NOUT; a++)
        for (int j = 0; j < NO[a]; j++)
          for (int l = 0; l < LANES && b0 + l < B; l++) outs[a][(b0 + l) * NO[a] + j] = out[a][j][l];
      for (int l = 0; l < LANES && b0 + l < B; l++) valid[b0 + l] = fin[l] != 0;
    }
  }
}
