/* What mfp's C kernels share (mfp/model/native.py builds them into one library): the vector
 * types of gcc's vector extension, 16 fp32 lanes per vector (one AVX-512 register; gcc splits
 * it on narrower vector units), lane reductions, e^x and the normal CDF of GELU, and the
 * hashed uniforms their dropout masks are drawn from. */
#ifndef MFP_KERNEL_VECTORS_H
#define MFP_KERNEL_VECTORS_H

#include <stdint.h>

#define LANES 16
typedef float vf __attribute__((vector_size(4 * LANES)));
typedef int32_t vi __attribute__((vector_size(4 * LANES)));
typedef uint32_t vu __attribute__((vector_size(4 * LANES)));
/* the same vector at any address (tensors' data need not be 64-byte aligned) */
typedef float vf_unaligned __attribute__((vector_size(4 * LANES), aligned(4)));

#define LANE_INDEX {0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15}

/* x in every lane: one broadcast (`(vf){0} + x` would add 0.0f first, which the compiler must
 * keep because it turns -0.0f into +0.0f) */
static inline vf splat(float x) { return (vf){x, x, x, x, x, x, x, x, x, x, x, x, x, x, x, x}; }

static inline vf keep_where(vf x, vi mask) { return (vf)((vi)x & mask); }

/* e^x lane by lane, x clamped to [-87.3, 88.3]: Cephes' single-precision polynomial (relative
 * error about 1e-7); n = round(x / ln 2) by the 1.5 * 2^23 trick, 2^n built in the exponent. */
static inline vf vexp(vf x) {
    const vf lo = splat(-87.3f), hi = splat(88.3f), magic = splat(12582912.0f);
    x = keep_where(x, x > lo) + keep_where(lo, x <= lo);
    x = keep_where(x, x < hi) + keep_where(hi, x >= hi);
    vf n = (x * 1.44269504088896341f + magic) - magic;
    vf r = x - n * 0.693359375f + n * 2.12194440e-4f;
    vf p = splat(1.9875691500e-4f);
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    p = p * r * r + r + 1.0f;
    vi bits = (__builtin_convertvector(n, vi) + 127) << 23;
    return p * (vf)bits;
}

/* a well-mixed 32-bit value per lane (the "lowbias32" integer hash) */
static inline vu hash32(vu x) {
    x ^= x >> 16;
    x *= 0x7feb352du;
    x ^= x >> 15;
    x *= 0x846ca68bu;
    x ^= x >> 16;
    return x;
}

/* Uniforms in [0, 1) on a grid of 2^-24 for the 16 indices start .. start + 15 under `seed`:
 * 24 bits of a hash of each index's low 32 bits and the seed, salted with the seed's and the
 * start's high 32 bits. A dropout mask keeps an element where its uniform is >= p, so the
 * same (seed, index) always gives the same decision: backward and a checkpoint's recompute
 * replay the forward's mask without storing it. */
static inline vf uniforms(uint64_t seed, uint64_t start) {
    const vu lane = LANE_INDEX;
    const uint32_t salt = (uint32_t)(seed >> 32) ^ (uint32_t)(start >> 32);
    vu bits = hash32(hash32((lane + (uint32_t)start) ^ (uint32_t)seed) + salt) >> 8;
    return __builtin_convertvector((vi)bits, vf) * 0x1p-24f;
}

static inline vf vmax(vf a, vf b) {
    vi greater = a > b;
    return (vf)(((vi)a & greater) | ((vi)b & ~greater));
}

/* the largest lane and the sum of the lanes, by halving (four shuffles, not 15 dependent
 * scalar steps) */
#define HALVES(x, op)                                                                     \
    x = op(x, __builtin_shuffle(x, (vi){8, 9, 10, 11, 12, 13, 14, 15, 0, 1, 2, 3, 4, 5, 6, 7})); \
    x = op(x, __builtin_shuffle(x, (vi){4, 5, 6, 7, 0, 1, 2, 3, 12, 13, 14, 15, 8, 9, 10, 11})); \
    x = op(x, __builtin_shuffle(x, (vi){2, 3, 0, 1, 6, 7, 4, 5, 10, 11, 8, 9, 14, 15, 12, 13})); \
    x = op(x, __builtin_shuffle(x, (vi){1, 0, 3, 2, 5, 4, 7, 6, 9, 8, 11, 10, 13, 12, 15, 14}))

static inline vf vadd(vf a, vf b) { return a + b; }

static inline float lane_max(vf x) {
    HALVES(x, vmax);
    return x[0];
}

static inline float lane_sum(vf x) {
    HALVES(x, vadd);
    return x[0];
}

static inline vf vabs(vf x) { return (vf)((vi)x & 0x7fffffff); }

/* GELU's normal CDF Phi(x) and density phi(x) from one exponential: for z = |x| / sqrt 2,
 * erfc(z) = t P(t) e^(-z^2) with t = 1 / (1 + 0.3275911 z) (Abramowitz & Stegun 7.1.26,
 * absolute error below 1.5e-7) and phi(x) = e^(-z^2) / sqrt(2 pi); Phi(x) is erfc(z) / 2 for
 * x <= 0 and 1 minus that for x > 0 (the tail is computed directly, not as 1 - 1 + tiny). */
static inline vf normal_cdf(vf x, vf *density) {
    const vf z = vabs(x) * 0.70710678118654752f;
    const vf t = 1.0f / (1.0f + 0.3275911f * z);
    vf poly = splat(1.061405429f);
    poly = poly * t - 1.453152027f;
    poly = poly * t + 1.421413741f;
    poly = poly * t - 0.284496736f;
    poly = poly * t + 0.254829592f;
    const vf gauss = vexp(-(z * z));
    const vf tail = 0.5f * t * poly * gauss;
    const vi positive = x > 0.0f;
    *density = gauss * 0.39894228040143268f;
    return keep_where(1.0f - tail, positive) + keep_where(tail, ~positive);
}

#endif
