/* The score map of mfp's selective attention in one pass, for CPU inference and training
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
 *
 * Training: `mfp_selective_attention_forward` applies dropout to A (each kept
 * weight scaled by 1 / (1 - p); the keep decision is a hash of a seed and the weight's index,
 * so backward and a checkpoint's recompute draw the same mask) and keeps each row's softmax
 * maximum and normaliser. `mfp_selective_attention_backward` recomputes the rest from the
 * inputs (nothing of score size is saved between the two) and accumulates the gradients of
 * q, k, v and both gate halves into zeroed buffers of the inputs' layout, and those of the
 * gate's output layer (or of the weighted mode's w_1) into per-thread partial sums.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include <omp.h>

#include "kernel_vectors.h"

static inline int64_t whole(int64_t n) { return (n + LANES - 1) / LANES * LANES; }


/* The problem, as native._Problem passes it (field for field): shapes, both inputs' layouts
 * (batch and row strides, column offsets), the mask's strides, the mode and its parameters,
 * the dropout and its seed; the last five fields are derived here (`derive`). */
typedef struct {
    int64_t batch, len_q, len_k, heads, head_dim, gate_hidden;
    const float *query;
    int64_t q_batch, q_row, q_col, u_col;
    const float *context;
    int64_t c_batch, c_row, k_col, v_col, g_col;
    const float *bias;
    int64_t m_batch, m_row, m_key;
    int32_t mode;
    float scale;
    const float *gate_w, *gate_b, *mix;
    float dropout;
    uint64_t seed;
    int64_t kp, chunks, dp, dchunks, width;
} Problem;

static Problem derive(const Problem *in) {
    Problem P = *in;
    P.kp = whole(P.len_k);          /* keys, padded to whole vectors */
    P.chunks = P.kp / LANES;
    P.dp = whole(P.head_dim);       /* channels, likewise */
    P.dchunks = P.dp / LANES;
    P.width = P.heads * P.head_dim;
    return P;
}

/* One thread's scratch: one scene's keys^T [heads][d][kp], keys and values [heads][L_k][dp],
 * values^T [heads][d][kp], the gate's key halves^T [H][kp] and as rows [L_k][hp] with their
 * gradient, the gate and its gradient [L_q][kp], the gate's parameter gradients (its weight
 * [hp], bias and w_1 [LANES] each), and one row each of scores, softmax, ReLU, weights, mix
 * weights, dropout factors and score gradients [kp] (hp: H padded to whole vectors). */
typedef struct {
    float *keys_t, *keys, *values, *values_t, *gate_t, *gate_rows, *dgate_rows, *gate, *dgate;
    float *dparams, *scores, *dense, *relu, *weights, *w, *factor, *dscores, *row, *urow;
} Scratch;

/* Lays the scratch out from `buf` (NULL: only counts) and returns its size in floats; every
 * region starts on a whole vector. The forward's regions come first, zeroed per scene as one
 * block, then what only the backward reads. */
static int64_t carve(float *buf, const Problem *P, Scratch *S) {
    const int64_t kp = P->kp, dp = P->dp, hp = whole(P->gate_hidden);
    int64_t at = 0;
#define TAKE(field, n) (S->field = buf != NULL ? buf + at : NULL, at += whole(n))
    TAKE(keys_t, P->width * kp);
    TAKE(values, P->heads * P->len_k * dp);
    TAKE(gate_t, P->gate_hidden * kp);
    TAKE(keys, P->heads * P->len_k * dp);
    TAKE(values_t, P->width * kp);
    TAKE(gate_rows, P->len_k * hp);
    TAKE(dgate_rows, P->len_k * hp);
    TAKE(gate, P->len_q * kp);
    TAKE(dgate, P->len_q * kp);
    TAKE(dparams, 2 * hp + 2 * LANES);
    TAKE(urow, hp);
    TAKE(scores, kp);
    TAKE(dense, kp);
    TAKE(relu, kp);
    TAKE(weights, kp);
    TAKE(w, kp);
    TAKE(factor, kp);
    TAKE(dscores, kp);
    TAKE(row, dp);
#undef TAKE
    return at;
}

/* One thread's scratch buffer (NULL if it cannot be had), laid out in S. */
static float *scratch(const Problem *P, Scratch *S) {
    float *buf = aligned_alloc(4 * LANES, sizeof(float) * (size_t)carve(NULL, P, S));
    carve(buf, P, S);
    return buf;
}

/* Scene b's keys (transposed; also as rows and the values transposed for backward), values and
 * gate halves (transposed) into the scratch, zero-padded; then the pair gate of every query
 * against every key. */
static void load_scene(const Problem *P, const Scratch *S, int64_t b, int backward) {
    const int64_t kp = P->kp, dp = P->dp, d = P->head_dim;
    const float *ctx = P->context + b * P->c_batch;
    const float *qry = P->query + b * P->q_batch;
    memset(S->keys_t, 0, sizeof(float) * (size_t)((backward ? S->gate : S->keys) - S->keys_t));
    for (int64_t k = 0; k < P->len_k; ++k) {
        const float *src = ctx + k * P->c_row;
        for (int64_t c = 0; c < P->width; ++c) S->keys_t[c * kp + k] = src[P->k_col + c];
        for (int64_t h = 0; h < P->heads; ++h) {
            memcpy(S->values + (h * P->len_k + k) * dp, src + P->v_col + h * d,
                   sizeof(float) * (size_t)d);
            if (backward)
                memcpy(S->keys + (h * P->len_k + k) * dp, src + P->k_col + h * d,
                       sizeof(float) * (size_t)d);
        }
        if (backward)
            for (int64_t c = 0; c < P->width; ++c) S->values_t[c * kp + k] = src[P->v_col + c];
        if (P->mode == 0)
            for (int64_t j = 0; j < P->gate_hidden; ++j)
                S->gate_t[j * kp + k] = src[P->g_col + j];
        if (backward && P->mode == 0)
            memcpy(S->gate_rows + k * whole(P->gate_hidden), src + P->g_col,
                   sizeof(float) * (size_t)P->gate_hidden);
    }
    if (P->mode != 0) return;
    for (int64_t a = 0; a < P->len_q; ++a) {  /* the pair gate */
        const float *u = qry + a * P->q_row + P->u_col;
        for (int64_t ch = 0; ch < P->chunks; ++ch) {
            vf z[4] = {{0}};
            for (int64_t j = 0; j < P->gate_hidden; ++j) {
                vf t = splat(u[j]) + *(const vf *)(S->gate_t + j * kp + ch * LANES);
                z[j & 3] += P->gate_w[j] * keep_where(t, t > 0.0f);
            }
            vf logit = (z[0] + z[1]) + (z[2] + z[3]) + P->gate_b[0];
            *(vf *)(S->gate + a * kp + ch * LANES) = 1.0f / (1.0f + vexp(-logit));
        }
    }
}

/* Row (b, h, a): the masked, scaled scores into S->scores (padded keys -inf); the softmax
 * (S->dense, normalised by `total` when given, else computed and returned through it), ReLU
 * (S->relu), the mix weight (S->w) and the mixed weights A (S->weights), before dropout.
 * Returns the row's maximum score. */
static float row_weights(const Problem *P, const Scratch *S, int64_t b, int64_t h, int64_t a,
                         float *total) {
    const int64_t kp = P->kp, d = P->head_dim;
    const float *q = P->query + b * P->q_batch + a * P->q_row + P->q_col + h * d;
    const float *m = P->bias + b * P->m_batch + a * P->m_row;
    const float *kt = S->keys_t + h * d * kp;
    if (P->m_key == 1)  /* the padded keys stay masked (set once per thread) */
        memcpy(S->scores, m, sizeof(float) * (size_t)P->len_k);
    else
        for (int64_t k = 0; k < P->len_k; ++k) S->scores[k] = m[k * P->m_key];
    vf tops = splat(-INFINITY);
    for (int64_t ch = 0; ch < P->chunks; ++ch) {
        vf part[4] = {{0}};
        for (int64_t c = 0; c < d; ++c)
            part[c & 3] += q[c] * *(const vf *)(kt + c * kp + ch * LANES);
        vf s = ((part[0] + part[1]) + (part[2] + part[3])) * P->scale
               + *(vf *)(S->scores + ch * LANES);
        *(vf *)(S->scores + ch * LANES) = s;
        tops = vmax(tops, s);
    }
    const float top = lane_max(tops);
    if (P->mode != 2) {  /* the softmax; a masked key weighs exactly 0 */
        vf totals = {0};
        for (int64_t ch = 0; ch < P->chunks; ++ch) {
            vf s = *(vf *)(S->scores + ch * LANES);
            vf e = keep_where(vexp(s - top), s > -INFINITY);
            *(vf *)(S->dense + ch * LANES) = e;
            totals += e;
        }
        if (*total <= 0.0f) *total = lane_sum(totals);
        const float inv = 1.0f / *total;
        for (int64_t ch = 0; ch < P->chunks; ++ch) *(vf *)(S->dense + ch * LANES) *= inv;
    }
    const float constant = P->mode == 1 ? P->mix[0] : 0.0f;
    for (int64_t ch = 0; ch < P->chunks; ++ch) {
        vf s = *(vf *)(S->scores + ch * LANES);
        vf relu = keep_where(s, s > 0.0f);
        vf sparse = relu * relu;
        *(vf *)(S->relu + ch * LANES) = relu;
        if (P->mode == 2) {
            *(vf *)(S->weights + ch * LANES) = sparse;
            continue;
        }
        vf w = P->mode == 0 ? *(vf *)(S->gate + a * kp + ch * LANES) : splat(constant);
        *(vf *)(S->w + ch * LANES) = w;
        *(vf *)(S->weights + ch * LANES) =
            sparse + w * (*(vf *)(S->dense + ch * LANES) - sparse);
    }
    return top;
}

/* S->factor: each key's dropout factor in row (b, h, a): 0 (dropped, with probability p) or
 * 1 / (1 - p) from 24 uniform bits of a hash of the seed and the weight's index (1 without
 * dropout; 0 for padded keys), 16 keys per vector */
static void row_factors(const Problem *P, const Scratch *S, int64_t b, int64_t h, int64_t a) {
    const uint64_t first = (uint64_t)(((b * P->heads + h) * P->len_q + a) * P->len_k);
    const vu lane = LANE_INDEX;
    const float keep = P->dropout > 0.0f ? 1.0f / (1.0f - P->dropout) : 1.0f;
    for (int64_t ch = 0; ch < P->chunks; ++ch) {
        vi inside = (vi)(lane + (uint32_t)(ch * LANES)) < (int32_t)P->len_k;
        vf factor = splat(keep);
        if (P->dropout > 0.0f)
            factor = keep_where(factor,
                                uniforms(P->seed, first + (uint64_t)(ch * LANES)) >= P->dropout);
        *(vf *)(S->factor + ch * LANES) = keep_where(factor, inside);
    }
}

static int forward(const Problem *P, float *out, float *stats, int threads) {
    int failed = 0;
    #pragma omp parallel num_threads(threads) reduction(|:failed)
    {
        /* every thread reaches the loop (its barrier), with or without its buffer */
        Scratch S;
        float *buf = scratch(P, &S);
        if (buf != NULL)
            for (int64_t k = P->len_k; k < P->kp; ++k) S.scores[k] = -INFINITY;
        #pragma omp for schedule(static)
        for (int64_t b = 0; b < P->batch; ++b) {
            if (buf == NULL) {
                failed = 1;
                continue;
            }
            load_scene(P, &S, b, 0);
            for (int64_t h = 0; h < P->heads; ++h) {
                const float *vals = S.values + h * P->len_k * P->dp;
                for (int64_t a = 0; a < P->len_q; ++a) {
                    float total = 0.0f;
                    const float top = row_weights(P, &S, b, h, a, &total);
                    if (stats != NULL) {
                        float *st = stats + ((b * P->heads + h) * P->len_q + a) * 2;
                        st[0] = top;
                        st[1] = total;
                    }
                    if (P->dropout > 0.0f) {
                        row_factors(P, &S, b, h, a);
                        for (int64_t ch = 0; ch < P->chunks; ++ch)
                            *(vf *)(S.weights + ch * LANES) *= *(vf *)(S.factor + ch * LANES);
                    }
                    for (int64_t dc = 0; dc < P->dchunks; ++dc) {
                        vf o[4] = {{0}};
                        for (int64_t k = 0; k < P->len_k; ++k)
                            o[k & 3] += S.weights[k] * *(const vf *)(vals + k * P->dp + dc * LANES);
                        *(vf *)(S.row + dc * LANES) = (o[0] + o[1]) + (o[2] + o[3]);
                    }
                    float *dst = out + (b * P->len_q + a) * P->width + h * P->head_dim;
                    if (P->head_dim == LANES)
                        memcpy(dst, S.row, sizeof(float) * LANES);  /* one unaligned store */
                    else
                        memcpy(dst, S.row, sizeof(float) * (size_t)P->head_dim);
                }
            }
        }
        free(buf);
    }
    return failed;
}

/* The forward: out [B, L_q, heads * d]; dropout p (0 in inference) on the weights, seeded;
 * stats (NULL in inference) [B, heads, L_q, 2]: each row's maximum score and softmax
 * normaliser, for the backward. Returns nonzero if a thread could not allocate its scratch. */
int mfp_selective_attention_forward(const Problem *in, float *out, float *stats, int threads) {
    const Problem P = derive(in);
    return forward(&P, out, stats, threads);
}

/* Gradients of the forward above: grad_out [B, L_q, heads * d] contiguous. grad_query and
 * grad_context (the same buffer for self-attention) are zeroed tensors of the inputs' layouts
 * (batch and row strides given; the columns are the inputs'), accumulated into at q and u, and
 * at k, v and g. grad_params [threads][H + 2]: per-thread sums of the gate output layer's
 * weight and bias gradients (selective) or of w_1's (weighted, at index H + 1). */
int mfp_selective_attention_backward(
    const Problem *in, const float *stats, const float *grad_out,
    float *grad_query, int64_t gq_batch, int64_t gq_row,
    float *grad_context, int64_t gc_batch, int64_t gc_row,
    float *grad_params, int threads)
{
    const Problem P = derive(in);
    const int64_t batch = P.batch, len_q = P.len_q, len_k = P.len_k, heads = P.heads;
    const float *query = P.query;
    const int64_t q_batch = P.q_batch, q_row = P.q_row, q_col = P.q_col, u_col = P.u_col;
    const int64_t k_col = P.k_col, v_col = P.v_col, g_col = P.g_col;
    const int mode = P.mode;
    const float scale = P.scale, *gate_w = P.gate_w;
    const int64_t kp = P.kp, dp = P.dp, d = P.head_dim, H = P.gate_hidden, chunks = P.chunks;
    int failed = 0;
    #pragma omp parallel num_threads(threads) reduction(|:failed)
    {
        Scratch S;
        float *buf = scratch(&P, &S);
        if (buf != NULL) {
            for (int64_t k = len_k; k < kp; ++k) S.scores[k] = -INFINITY;
            memset(S.dparams, 0, sizeof(float) * (size_t)(2 * whole(H) + 2 * LANES));
            memset(S.urow, 0, sizeof(float) * (size_t)whole(H));  /* its padding stays 0 */
        }
        #pragma omp for schedule(static)
        for (int64_t b = 0; b < batch; ++b) {
            if (buf == NULL) {
                failed = 1;
                continue;
            }
            load_scene(&P, &S, b, 1);
            memset(S.dgate, 0, sizeof(float) * (size_t)(len_q * kp));
            const float *qry = query + b * q_batch;
            float *gq = grad_query + b * gq_batch;
            float *gc = grad_context + b * gc_batch;
            vf *dmix = (vf *)(S.dparams + whole(H) + LANES);
            for (int64_t h = 0; h < heads; ++h) {
                const float *vt = S.values_t + h * d * kp;
                const float *keys = S.keys + h * len_k * dp;
                for (int64_t a = 0; a < len_q; ++a) {
                    const float *st = stats + ((b * heads + h) * len_q + a) * 2;
                    float total = mode != 2 ? st[1] : 0.0f;
                    row_weights(&P, &S, b, h, a, &total);
                    row_factors(&P, &S, b, h, a);
                    const float *dout = grad_out + (b * len_q + a) * P.width + h * d;
                    /* values: dV[k] += A'[k] dO; weights: dA = factor * (dO . v_k) */
                    for (int64_t k = 0; k < len_k; ++k) {
                        const float ak = S.weights[k] * S.factor[k];
                        if (ak == 0.0f) continue;
                        float *gv = gc + k * gc_row + v_col + h * d;
                        #pragma omp simd
                        for (int64_t c = 0; c < d; ++c) gv[c] += ak * dout[c];
                    }
                    vf dots = {0};
                    for (int64_t ch = 0; ch < chunks; ++ch) {
                        vf part[4] = {{0}};
                        for (int64_t c = 0; c < d; ++c)
                            part[c & 3] += dout[c] * *(const vf *)(vt + c * kp + ch * LANES);
                        vf da = ((part[0] + part[1]) + (part[2] + part[3]))
                                * *(vf *)(S.factor + ch * LANES);
                        vf relu = *(vf *)(S.relu + ch * LANES);
                        vf ds = 2.0f * da * relu;  /* the sparse branch, before its weight */
                        if (mode != 2) {
                            vf dense = *(vf *)(S.dense + ch * LANES);
                            vf w = *(vf *)(S.w + ch * LANES);
                            vf dw = da * (dense - relu * relu);
                            if (mode == 0) *(vf *)(S.dgate + a * kp + ch * LANES) += dw;
                            else *dmix += dw;
                            vf ddense = da * w;
                            ds = (1.0f - w) * ds;
                            *(vf *)(S.weights + ch * LANES) = ddense;  /* reused: dL/d dense */
                            dots += ddense * dense;
                        }
                        *(vf *)(S.dscores + ch * LANES) = ds;
                    }
                    if (mode != 2) {  /* the softmax's backward */
                        const float dot = lane_sum(dots);
                        for (int64_t ch = 0; ch < chunks; ++ch) {
                            vf dense = *(vf *)(S.dense + ch * LANES);
                            *(vf *)(S.dscores + ch * LANES) +=
                                dense * (*(vf *)(S.weights + ch * LANES) - dot);
                        }
                    }
                    /* scores: dQ = scale sum_k dS_k k_k, dK_k += scale dS_k q */
                    const float *q = qry + a * q_row + q_col + h * d;
                    for (int64_t dc = 0; dc < P.dchunks; ++dc) {
                        vf acc[4] = {{0}};
                        for (int64_t k = 0; k < len_k; ++k)
                            acc[k & 3] += S.dscores[k] * *(const vf *)(keys + k * dp + dc * LANES);
                        *(vf *)(S.row + dc * LANES) = ((acc[0] + acc[1]) + (acc[2] + acc[3])) * scale;
                    }
                    float *gqa = gq + a * gq_row + q_col + h * d;
                    #pragma omp simd
                    for (int64_t c = 0; c < d; ++c) gqa[c] += S.row[c];
                    for (int64_t k = 0; k < len_k; ++k) {
                        const float dsk = S.dscores[k] * scale;
                        if (dsk == 0.0f) continue;
                        float *gk = gc + k * gc_row + k_col + h * d;
                        #pragma omp simd
                        for (int64_t c = 0; c < d; ++c) gk[c] += dsk * q[c];
                    }
                }
            }
            if (mode == 0) {  /* the pair gate's backward, 16 hidden units per vector */
                const int64_t hp = whole(H);
                float *dw2 = S.dparams, *db2 = S.dparams + hp;
                float *dgr = S.dgate_rows;
                memset(dgr, 0, sizeof(float) * (size_t)(len_k * hp));
                for (int64_t a = 0; a < len_q; ++a) {
                    float *dz = S.dgate + a * kp;  /* dL/dG -> dL/dz, in place */
                    for (int64_t ch = 0; ch < chunks; ++ch) {
                        vf g = *(vf *)(S.gate + a * kp + ch * LANES);
                        vf z = *(vf *)(dz + ch * LANES) * g * (1.0f - g);
                        *(vf *)(dz + ch * LANES) = z;
                        *(vf *)db2 += z;
                    }
                    memcpy(S.urow, qry + a * q_row + u_col, sizeof(float) * (size_t)H);
                    float *gu = gq + a * gq_row + u_col;
                    for (int64_t hc = 0; hc < hp / LANES; ++hc) {
                        const vf u = *(vf *)(S.urow + hc * LANES);
                        vf w2 = {0};
                        memcpy(&w2, gate_w + hc * LANES,
                               sizeof(float) * (size_t)(H - hc * LANES < LANES ? H - hc * LANES
                                                                               : LANES));
                        vf du = {0}, dw = {0};
                        for (int64_t k = 0; k < len_k; ++k) {
                            const float zk = dz[k];
                            if (zk == 0.0f) continue;
                            vf t = u + *(const vf *)(S.gate_rows + k * hp + hc * LANES);
                            vi on = t > 0.0f;
                            dw += zk * keep_where(t, on);
                            vf d_on = keep_where(splat(zk), on) * w2;
                            du += d_on;
                            *(vf *)(dgr + k * hp + hc * LANES) += d_on;
                        }
                        *(vf *)(dw2 + hc * LANES) += dw;
                        const int64_t n = H - hc * LANES < LANES ? H - hc * LANES : LANES;
                        for (int64_t j = 0; j < n; ++j) gu[hc * LANES + j] += du[j];
                    }
                }
                for (int64_t k = 0; k < len_k; ++k) {
                    float *gg = gc + k * gc_row + g_col;
                    for (int64_t j = 0; j < H; ++j) gg[j] += dgr[k * hp + j];
                }
            }
        }
        if (buf != NULL) {  /* this thread's parameter gradients: w_2 [H], c_2, w_1 */
            const int64_t hp = whole(H);
            float *mine = grad_params + omp_get_thread_num() * (H + 2);
            for (int64_t j = 0; j < H; ++j) mine[j] = S.dparams[j];
            mine[H] = lane_sum(*(vf *)(S.dparams + hp));
            mine[H + 1] = lane_sum(*(vf *)(S.dparams + hp + LANES));
        }
        free(buf);
    }
    return failed;
}
