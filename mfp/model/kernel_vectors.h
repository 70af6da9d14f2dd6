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

static inline vf splat(float x) { return (vf){0} + x; }

static inline vf keep_where(vf x, vi mask) { return (vf)((vi)x & mask); }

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
