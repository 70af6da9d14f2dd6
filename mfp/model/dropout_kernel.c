/* Dropout in one pass, its mask a hash of a seed and each element's index, alone, after a
 * residual branch, or fused with the GELU before it (mfp/model/dropout.py defines the
 * functions, mfp/model/native.py builds and loads them):
 *
 *     mfp_dropout:              out = (base ? base : 0) + x * factor
 *     mfp_gelu_dropout:         out = GELU(x) * factor
 *     mfp_gelu_dropout_backward: out = grad * factor * GELU'(x)
 *     factor[i] = 1 / (1 - p) where uniforms(seed, i) >= p, else 0   (kernel_vectors.h)
 *
 * GELU is the exact one, x Phi(x) with Phi the standard normal CDF (nn.GELU's default), its
 * derivative Phi(x) + x phi(x), both from one exponential (`normal_cdf`).
 *
 * Why: composed, a CPU dropout draws random words, turns them into a boolean mask, converts
 * the mask to a float factor and multiplies (five or six passes over the tensor, and a saved
 * mask of one byte per element); its backward converts the mask again. Here the mask is
 * recomputed wherever it is needed (16 hashes per vector, a few cycles each), so forward and
 * backward are each one read and one write, and nothing is saved for backward but the seed.
 * `base` folds the residual connection that follows every dropout of a transformer block,
 * x + dropout(branch), into the same pass, and the GELU forms fold the activation before the
 * FFN's dropout (its hidden tensor is the largest of the block) into it. The backward of
 * mfp_dropout is mfp_dropout on the incoming gradient with the same seed and no base.
 */
#include <stdint.h>
#include <string.h>

#include <omp.h>

#include "kernel_vectors.h"

/* below this many elements one thread does it all (a parallel region costs a few us) */
#define PARALLEL_MIN (1 << 15)

enum op { DROPOUT, GELU_DROPOUT, GELU_DROPOUT_BACKWARD };

/* 16 outputs of `op` from a[0 .. 15] and b[0 .. 15] (b: the base, or GELU's input in the
 * backward), the elements index .. index + 15 */
static inline vf block(enum op op, const float *a, const float *b, uint64_t index, float p,
                       float scale, uint64_t seed) {
    const vf factor = keep_where(splat(scale), uniforms(seed, index) >= p);
    const vf x = *(const vf_unaligned *)a;
    vf density;
    if (op == DROPOUT)
        return b ? *(const vf_unaligned *)b + x * factor : x * factor;
    if (op == GELU_DROPOUT)
        return x * normal_cdf(x, &density) * factor;
    const vf pre = *(const vf_unaligned *)b;  /* GELU_DROPOUT_BACKWARD: a is the gradient */
    const vf cdf = normal_cdf(pre, &density);
    return x * factor * (cdf + pre * density);
}

static int run(enum op op, const float *a, const float *b, float *out, int64_t n, float p,
               uint64_t seed, int threads) {
    if (n <= 0)
        return 0;
    const float scale = 1.0f / (1.0f - p);
    const int64_t blocks = n / LANES;
#pragma omp parallel for num_threads(threads) schedule(static) if (n >= PARALLEL_MIN)
    for (int64_t k = 0; k < blocks; ++k) {
        const uint64_t i = (uint64_t)k * LANES;
        *(vf_unaligned *)(out + i) = block(op, a + i, b ? b + i : NULL, i, p, scale, seed);
    }
    const int64_t rest = n - blocks * LANES;
    if (rest) {  /* the tail through a whole vector, with the same indices and hashes */
        float as[LANES] = {0}, bs[LANES] = {0}, os[LANES];
        const uint64_t i = (uint64_t)blocks * LANES;
        memcpy(as, a + i, rest * sizeof(float));
        if (b)
            memcpy(bs, b + i, rest * sizeof(float));
        *(vf_unaligned *)os = block(op, as, b ? bs : NULL, i, p, scale, seed);
        memcpy(out + i, os, rest * sizeof(float));
    }
    return 0;
}

int mfp_dropout(const float *x, const float *base, float *out, int64_t n, float p,
                uint64_t seed, int threads) {
    return run(DROPOUT, x, base, out, n, p, seed, threads);
}

int mfp_gelu_dropout(const float *x, float *out, int64_t n, float p, uint64_t seed,
                     int threads) {
    return run(GELU_DROPOUT, x, NULL, out, n, p, seed, threads);
}

int mfp_gelu_dropout_backward(const float *x, const float *grad, float *grad_x, int64_t n,
                              float p, uint64_t seed, int threads) {
    return run(GELU_DROPOUT_BACKWARD, grad, x, grad_x, n, p, seed, threads);
}
