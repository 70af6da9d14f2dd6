/* What mfp's C kernels share (mfp/model/native.py builds them into one library): the vector
 * types of gcc's vector extension, 16 fp32 lanes per vector (one AVX-512 register; gcc splits
 * it on narrower vector units), and the hashed uniforms their dropout masks are drawn from. */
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

#endif
