/* The score map of mfp's selective attention in one pass, for CPU inference
 * (mfp/model/native.py compiles and calls it; mfp/model/attention.py defines the function).
 *
 * For every scene row b, query a and head h, with S = scale * q k^T + bias (bias 0 where the
 * key is allowed, -inf where it is masked):
 *     A[a, k] = w[a, k] softmax(S[a, :])[k] + (1 - w[a, k]) ReLU(S[a, k])^2
 *     out[b, a, h * d : (h + 1) * d] = sum_k A[a, k] v[k]
 * where w is the pair gate sigmoid(c + sum_j w2_j ReLU(u[a, j] + g[k, j])) (mode 0,
 * "selective"), one constant (mode 1, "weighted") or 0 (mode 2, "sparse": no softmax at all).
 *
 * Why: composed, the same maths is ~15 tensor operators per layer (scores, softmax, ReLU,
 * square, lerp, the gate's [B, L_q, L_k, H] hidden tensor and its matvec, sigmoid, the value
 * product, the head split and merge copies), each a dispatch and a pass over a score-sized
 * tensor. Here one scene's keys, gate halves and values are copied once into a small aligned
 * scratch buffer (keys transposed, keys padded to whole vectors of 16 lanes), and each query
 * row is a few dozen vector operations on registers: 16 keys per vector for the scores, the
 * gate and the softmax, 16 channels per vector for the value product. Nothing of score size
 * leaves the cache. Each sum runs on four accumulators, so that consecutive fused multiply-adds do
 * not wait for each other. (Loops over a key axis of ~20 left to the auto-vectoriser spend more
 * on loop overhead than on arithmetic at these sizes.)
 *
 * Inputs are read in place from the projections' outputs: q and the gate half u from the
 * query-side tensor, k, v and the gate half g from the context-side one (the same tensor for
 * self-attention), each [B, L, C] with unit stride along C and the given batch and row strides
 * and column offsets. The output is [B, L_q, heads * d], contiguous, heads merged.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* 16 fp32 lanes: one AVX-512 register (gcc splits it on narrower vector units) */
#define LANES 16
typedef float vf __attribute__((vector_size(4 * LANES)));
typedef int32_t vi __attribute__((vector_size(4 * LANES)));

static inline vf splat(float x) { return (vf){0} + x; }

static inline vf keep_where(vf x, vi mask) { return (vf)((vi)x & mask); }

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

static inline int64_t whole(int64_t n) { return (n + LANES - 1) / LANES * LANES; }

int mfp_selective_attention(
    int64_t batch, int64_t len_q, int64_t len_k, int64_t heads, int64_t head_dim,
    int64_t gate_hidden,
    const float *query, int64_t q_batch, int64_t q_row, int64_t q_col, int64_t u_col,
    const float *context, int64_t c_batch, int64_t c_row, int64_t k_col, int64_t v_col,
    int64_t g_col,
    const float *bias, int64_t m_batch, int64_t m_row, int64_t m_key,
    int mode, float scale, const float *gate_w, const float *gate_b, const float *mix,
    float *out, int threads)
{
    const int64_t kp = whole(len_k), chunks = kp / LANES;   /* keys, padded to whole vectors */
    const int64_t dp = whole(head_dim), dchunks = dp / LANES; /* channels, likewise */
    const int64_t width = heads * head_dim;
    /* per thread: keys^T [heads][d][kp], gate^T [H][kp], values [heads][L_k][dp],
     * gate [L_q][kp], one row of scores and of weights [kp], one output row [dp] */
    const int64_t scratch = heads * head_dim * kp + gate_hidden * kp + heads * len_k * dp
                            + len_q * kp + 2 * kp + dp;
    int failed = 0;
    #pragma omp parallel num_threads(threads) reduction(|:failed)
    {
        /* every thread reaches the loop (its barrier), with or without its buffer */
        float *buf = aligned_alloc(4 * LANES, sizeof(float) * (size_t)whole(scratch));
        float *keys_t = buf;
        float *gate_t = keys_t + heads * head_dim * kp;
        float *values = gate_t + gate_hidden * kp;
        float *gate = values + heads * len_k * dp;
        float *scores = gate + len_q * kp;
        float *weights = scores + kp;
        float *row = weights + kp;
        const float constant = mode == 1 ? mix[0] : 0.0f;
        if (buf != NULL)
            for (int64_t k = len_k; k < kp; ++k) scores[k] = -INFINITY;  /* padded keys */
        #pragma omp for schedule(static)
        for (int64_t b = 0; b < batch; ++b) {
            if (buf == NULL) {
                failed = 1;
                continue;
            }
            const float *ctx = context + b * c_batch;
            const float *qry = query + b * q_batch;
            /* this scene's keys (transposed), gate halves (transposed) and values, padded */
            memset(buf, 0, sizeof(float) * (size_t)(gate - buf));
            for (int64_t k = 0; k < len_k; ++k) {
                const float *src = ctx + k * c_row;
                for (int64_t c = 0; c < width; ++c) keys_t[c * kp + k] = src[k_col + c];
                for (int64_t h = 0; h < heads; ++h)
                    memcpy(values + (h * len_k + k) * dp, src + v_col + h * head_dim,
                           sizeof(float) * (size_t)head_dim);
                if (mode == 0)
                    for (int64_t j = 0; j < gate_hidden; ++j) gate_t[j * kp + k] = src[g_col + j];
            }
            if (mode == 0) {  /* the pair gate, every query against every key */
                for (int64_t a = 0; a < len_q; ++a) {
                    const float *u = qry + a * q_row + u_col;
                    for (int64_t ch = 0; ch < chunks; ++ch) {
                        vf z[4] = {{0}};
                        for (int64_t j = 0; j < gate_hidden; ++j) {
                            vf t = splat(u[j]) + *(const vf *)(gate_t + j * kp + ch * LANES);
                            z[j & 3] += gate_w[j] * keep_where(t, t > 0.0f);
                        }
                        vf logit = (z[0] + z[1]) + (z[2] + z[3]) + gate_b[0];
                        *(vf *)(gate + a * kp + ch * LANES) = 1.0f / (1.0f + vexp(-logit));
                    }
                }
            }
            for (int64_t h = 0; h < heads; ++h) {
                const float *kt = keys_t + h * head_dim * kp;
                const float *vals = values + h * len_k * dp;
                for (int64_t a = 0; a < len_q; ++a) {
                    const float *q = qry + a * q_row + q_col + h * head_dim;
                    const float *m = bias + b * m_batch + a * m_row;
                    if (m_key == 1)  /* the padded keys stay masked (set below) */
                        memcpy(scores, m, sizeof(float) * (size_t)len_k);
                    else
                        for (int64_t k = 0; k < len_k; ++k) scores[k] = m[k * m_key];
                    vf tops = splat(-INFINITY);
                    for (int64_t ch = 0; ch < chunks; ++ch) {
                        vf part[4] = {{0}};
                        for (int64_t c = 0; c < head_dim; ++c)
                            part[c & 3] += q[c] * *(const vf *)(kt + c * kp + ch * LANES);
                        vf s = ((part[0] + part[1]) + (part[2] + part[3])) * scale
                               + *(vf *)(scores + ch * LANES);
                        *(vf *)(scores + ch * LANES) = s;
                        tops = vmax(tops, s);
                    }
                    const float top = lane_max(tops);
                    float total = 0.0f;
                    if (mode != 2) {  /* the softmax's numerators; a masked key weighs 0 */
                        vf totals = {0};
                        for (int64_t ch = 0; ch < chunks; ++ch) {
                            vf s = *(vf *)(scores + ch * LANES);
                            vf e = keep_where(vexp(s - top), s > -INFINITY);
                            *(vf *)(weights + ch * LANES) = e;
                            totals += e;
                        }
                        total = lane_sum(totals);
                    }
                    const float inv = mode != 2 ? 1.0f / total : 0.0f;
                    for (int64_t ch = 0; ch < chunks; ++ch) {
                        vf s = *(vf *)(scores + ch * LANES);
                        vf relu = keep_where(s, s > 0.0f);
                        vf sparse = relu * relu;
                        vf w = mode == 0 ? *(vf *)(gate + a * kp + ch * LANES) : splat(constant);
                        vf mixed = mode == 2 ? sparse
                            : sparse + w * (*(vf *)(weights + ch * LANES) * inv - sparse);
                        *(vf *)(weights + ch * LANES) = mixed;
                    }
                    for (int64_t dc = 0; dc < dchunks; ++dc) {
                        vf o[4] = {{0}};
                        for (int64_t k = 0; k < len_k; ++k)
                            o[k & 3] += weights[k] * *(const vf *)(vals + k * dp + dc * LANES);
                        *(vf *)(row + dc * LANES) = (o[0] + o[1]) + (o[2] + o[3]);
                    }
                    float *dst = out + (b * len_q + a) * width + h * head_dim;
                    if (head_dim == LANES)
                        memcpy(dst, row, sizeof(float) * LANES);  /* one unaligned store */
                    else
                        memcpy(dst, row, sizeof(float) * (size_t)head_dim);
                }
            }
        }
        free(buf);
    }
    return failed;
}
