/* Dropout in one pass, its mask a hash of a seed and each element's index
 * (mfp/model/dropout.py defines the function, mfp/model/native.py builds and loads it):
 *
 *     out[i] = (base ? base[i] : 0) + x[i] * factor[i],
 *     factor[i] = 1 / (1 - p) where uniforms(seed, i) >= p, else 0   (kernel_vectors.h)
 *
 * Why: composed, a CPU dropout draws random words, turns them into a boolean mask, converts
 * the mask to a float factor and multiplies (five or six passes over the tensor, and a saved
 * mask of one byte per element); its backward converts the mask again. Here the mask is
 * recomputed wherever it is needed (16 hashes per vector, a few cycles each), so forward and
 * backward are each one read and one write, and nothing is saved for backward but the seed.
 * `base` folds the residual connection that follows every dropout of a transformer block,
 * x + dropout(branch), into the same pass. The backward is this function on the incoming
 * gradient with the same seed and no base.
 */
#include <stdint.h>
#include <string.h>

#include <omp.h>

#include "kernel_vectors.h"

/* below this many elements one thread does it all (a parallel region costs a few us) */
#define PARALLEL_MIN (1 << 15)

/* the 16 outputs from x[0 .. 15] (and base[0 .. 15]), the elements index .. index + 15 */
static inline vf block(const float *x, const float *base, uint64_t index, float p, float scale,
                       uint64_t seed) {
    vf factor = keep_where(splat(scale), uniforms(seed, index) >= p);
    vf r = *(const vf_unaligned *)x * factor;
    if (base)
        r += *(const vf_unaligned *)base;
    return r;
}

int mfp_dropout(const float *x, const float *base, float *out, int64_t n, float p,
                uint64_t seed, int threads) {
    if (n <= 0)
        return 0;
    const float scale = 1.0f / (1.0f - p);
    const int64_t blocks = n / LANES;
#pragma omp parallel for num_threads(threads) schedule(static) if (n >= PARALLEL_MIN)
    for (int64_t k = 0; k < blocks; ++k) {
        const uint64_t i = (uint64_t)k * LANES;
        *(vf_unaligned *)(out + i) = block(x + i, base ? base + i : NULL, i, p, scale, seed);
    }
    const int64_t rest = n - blocks * LANES;
    if (rest) {  /* the tail through a whole vector, with the same indices and hashes */
        float xs[LANES] = {0}, bs[LANES] = {0}, os[LANES];
        const uint64_t i = (uint64_t)blocks * LANES;
        memcpy(xs, x + i, rest * sizeof(float));
        if (base)
            memcpy(bs, base + i, rest * sizeof(float));
        *(vf_unaligned *)os = block(xs, base ? bs : NULL, i, p, scale, seed);
        memcpy(out + i, os, rest * sizeof(float));
    }
    return 0;
}
