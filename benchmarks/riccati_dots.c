/* The two per-step products of vicjax's fused Riccati recursion, Q_t = F_t' (V F_t), in
 * hand-vectorised C: the hardware floor that `bench_cpu_limits.py` compares the pure-JAX
 * backward pass with. Not part of the package.
 *
 * Sizes as the fused pass has them (homogeneous coordinates): V [n, n], F_t [n, m] with
 * n = dX + 1 = 33 and m = dX + 1 + dU = 39 (dU = 6) or 40 (dU = 7); n, m <= 40. Each step
 * does W = V F_t (n x n x m) and Q = F_t' W (m x n x m) with AVX2 FMA micro-kernels that
 * keep a 4 x 40 block of the result in 20 registers (register blocking, as BLAS kernels
 * do), then V = Q[:n, :n] * s with s = 1 / (1 + |Q[0, 0]|), the same scaling as the JAX
 * floor in the script (it keeps V bounded and makes every step depend on the last).
 * `symmetric != 0` computes only the blocks of Q on or above the diagonal (Q is
 * symmetric), the saving a native kernel could add.
 *
 * Build: cc -O3 -mavx2 -mfma -shared -fPIC riccati_dots.c -o riccati_dots.so
 */
#include <immintrin.h>
#include <math.h>
#include <string.h>

#define MP 40 /* padded row length: 5 AVX vectors of 8 floats */

/* One 4-row block of C = A @ B, vectors j0..4 of each row (j0 a compile-time constant
 * at every call site, so the loops unroll and the 4 x (5 - j0) accumulators stay in
 * registers). A(i, k) = a[i * sai + k * sak], B [K x MP]. */
static inline __attribute__((always_inline)) void block4(int K, const float *restrict a, int sai, int sak,
                                                         const float *restrict b, float *restrict c, const int j0) {
  __m256 acc[4][5];
  for (int r = 0; r < 4; r++)
    for (int j = j0; j < 5; j++) acc[r][j] = _mm256_setzero_ps();
  for (int k = 0; k < K; k++) {
    const float *bk = b + k * MP;
    __m256 s0 = _mm256_broadcast_ss(a + k * sak);
    __m256 s1 = _mm256_broadcast_ss(a + sai + k * sak);
    __m256 s2 = _mm256_broadcast_ss(a + 2 * sai + k * sak);
    __m256 s3 = _mm256_broadcast_ss(a + 3 * sai + k * sak);
    for (int j = j0; j < 5; j++) {
      __m256 bv = _mm256_load_ps(bk + 8 * j);
      acc[0][j] = _mm256_fmadd_ps(s0, bv, acc[0][j]);
      acc[1][j] = _mm256_fmadd_ps(s1, bv, acc[1][j]);
      acc[2][j] = _mm256_fmadd_ps(s2, bv, acc[2][j]);
      acc[3][j] = _mm256_fmadd_ps(s3, bv, acc[3][j]);
    }
  }
  for (int r = 0; r < 4; r++)
    for (int j = j0; j < 5; j++) _mm256_store_ps(c + r * MP + 8 * j, acc[r][j]);
}

static inline __attribute__((always_inline)) void row1(int K, const float *restrict a, int sak,
                                                       const float *restrict b, float *restrict c, const int j0) {
  __m256 acc[5];
  for (int j = j0; j < 5; j++) acc[j] = _mm256_setzero_ps();
  for (int k = 0; k < K; k++) {
    __m256 s = _mm256_broadcast_ss(a + k * sak);
    for (int j = j0; j < 5; j++) acc[j] = _mm256_fmadd_ps(s, _mm256_load_ps(b + k * MP + 8 * j), acc[j]);
  }
  for (int j = j0; j < 5; j++) _mm256_store_ps(c + 8 * j, acc[j]);
}

/* C[R x MP] = A @ B; with `upper`, only the vectors on or above the diagonal block. */
static void mm(int R, int K, const float *restrict a, int sai, int sak, const float *restrict b,
               float *restrict c, int upper) {
  int i = 0;
  for (; i + 4 <= R; i += 4) {
    const float *ai = a + i * sai;
    float *ci = c + i * MP;
    switch (upper ? i / 8 : 0) {
      case 0: block4(K, ai, sai, sak, b, ci, 0); break;
      case 1: block4(K, ai, sai, sak, b, ci, 1); break;
      case 2: block4(K, ai, sai, sak, b, ci, 2); break;
      case 3: block4(K, ai, sai, sak, b, ci, 3); break;
      default: block4(K, ai, sai, sak, b, ci, 4); break;
    }
  }
  for (; i < R; i++) {
    const float *ai = a + i * sai;
    float *ci = c + i * MP;
    switch (upper ? i / 8 : 0) {
      case 0: row1(K, ai, sak, b, ci, 0); break;
      case 1: row1(K, ai, sak, b, ci, 1); break;
      case 2: row1(K, ai, sak, b, ci, 2); break;
      case 3: row1(K, ai, sak, b, ci, 3); break;
      default: row1(K, ai, sak, b, ci, 4); break;
    }
  }
}

/* F: [T, n, m] row-major float32; V0, out: [n, n]. Returns 0, or -1 for bad sizes. */
int riccati_dots(int T, int n, int m, const float *F, const float *V0, float *out, int symmetric) {
  if (n < 1 || m < n || m > MP || T < 1) return -1;
  float V[MP * MP] __attribute__((aligned(32)));
  float Fp[MP * MP] __attribute__((aligned(32)));
  float W[MP * MP] __attribute__((aligned(32)));
  float Q[MP * MP] __attribute__((aligned(32)));
  memset(V, 0, sizeof V);
  memset(Fp, 0, sizeof Fp);
  memset(Q, 0, sizeof Q);
  for (int i = 0; i < n; i++)
    for (int j = 0; j < n; j++) V[i * MP + j] = V0[i * n + j];
  for (int t = T - 1; t >= 0; t--) {
    const float *Ft = F + (size_t)t * n * m;
    for (int i = 0; i < n; i++) memcpy(Fp + i * MP, Ft + i * m, sizeof(float) * m);
    mm(n, n, V, MP, 1, Fp, W, 0);          /* W = V F */
    mm(m, n, Fp, 1, MP, W, Q, symmetric);  /* Q = F' W (its upper blocks if symmetric) */
    float s = 1.0f / (1.0f + fabsf(Q[0]));
    for (int i = 0; i < n; i++)
      for (int j = 0; j < n; j++) {
        float q = (symmetric && j < i) ? Q[j * MP + i] : Q[i * MP + j];
        V[i * MP + j] = q * s;
      }
  }
  for (int i = 0; i < n; i++)
    for (int j = 0; j < n; j++) out[i * n + j] = V[i * MP + j];
  return 0;
}
