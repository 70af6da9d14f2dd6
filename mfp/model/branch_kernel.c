/* One temporal branch of TSAM (mfp/model/temporal.py, TemporalBranch.forward) in one call, for
 * eager CPU inference: position embeddings, the appended summary token, the stack of pre-norm
 * attention blocks (the last one for the summary query only) and the closing LayerNorm, agent
 * by agent with everything an agent touches in cache.
 *
 * What makes one pass per agent exact: the branch's output is the summary token's state, and
 * every block masks the same keys (the unobserved steps). A masked step is never read as a
 * key, so its state never reaches a valid token; the states that matter are those of the valid
 * steps and of the summary token. The kernel therefore keeps only those, in time order (the
 * summary last), each with its own position embedding, and runs plain causal attention over
 * that shorter sequence: the same function of the same inputs as the masked stack over all
 * steps (the tests compare the two), at the cost of the valid steps only.
 *
 * Per agent and block, on the n kept tokens x [n, D]:
 *     s = LN_q(x); p = s W_p^T + b_p              p = [gate_q | q | k | v | gate_k] (selective)
 *                                                       or [q | k | v] (other modes)
 *     per head: S = scale q k^T over the keys b <= a; A = w softmax(S) + (1 - w) ReLU(S)^2,
 *               w the pair gate sigmoid(c + sum_j w2_j ReLU(u_a,j + g_b,j)) (selective), the
 *               constant w_1 (weighted), 0 (sparse) or 1 (dense)
 *     x += (A V, heads merged) W_o^T + b_o
 *     x += GELU(LN_ff(x) W_1^T + b_1) W_2^T + b_2  (GELU exact, erf form)
 * and the last block computes the queries, the attention row, the output projection and the
 * feed-forward for the summary token alone (keys and values from every kept token). The
 * output is LN(x_summary).
 *
 * The GEMMs compute 4 rows x 48 columns per register tile from weights laid out [in][out]:
 * each call first transposes the blocks' weights (PyTorch's [out][in]) into one buffer, split
 * over the threads (about 0.4 MB per branch of two blocks). Packing per call rather than
 * caching the packed copy means nothing can go stale: weight averaging swaps parameters
 * through `.data`, which no version counter sees. Rows are padded to a multiple of 4 in the
 * scratch, so a tile never needs a remainder path. Widths (D, the feed-forward width, the head
 * width and the gate's hidden width) must be multiples of 16 lanes; native.py checks this and
 * otherwise the composed operators run.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include <omp.h>

#include "kernel_vectors.h"

typedef float vf_load __attribute__((vector_size(4 * LANES), aligned(4)));

/* One attention block's parameters, as native._BranchBlock passes them (field for field).
 * Weights are PyTorch's [out][in], contiguous; the kernel packs them. */
typedef struct {
    const float *norm_q_w, *norm_q_b;
    const float *proj_w, *proj_b;      /* [P][D], [P] */
    const float *gate_w, *gate_b;      /* [H], [1] (selective) */
    const float *mix;                  /* [2]: w_1, w_2 (weighted) */
    const float *out_w, *out_b;        /* [D][D], [D] */
    const float *norm_ff_w, *norm_ff_b;
    const float *up_w, *up_b;          /* [F][D], [F] */
    const float *down_w, *down_b;      /* [D][F], [D] */
} Block;

/* A block's weights packed [in][out]: the projection [D][P], the output projection [D][D], the
 * feed-forward's [D][F] and [F][D]. */
typedef struct {
    float *proj, *out, *up, *down;
} Packed;

/* The branch, as native._Branch passes it: shapes, the mode, the projection's column layout,
 * the inputs (tokens [N][L][D] and their validity [N][L] with the given strides), the
 * position embeddings [L][D], the summary token [D], the closing norm and the blocks.
 *
 * `social` = 1 runs SocialEncoder's stack instead (mfp/model/spatial.py): one scene per row of
 * the batch, its agents the tokens; no position embeddings, no summary token, no causal mask:
 * every agent is a query of every block, the valid agents are the keys, and every agent's
 * closing LayerNorm is output ([N][L][D]). */
typedef struct {
    int64_t count, length, dim, heads, head_dim, gate_hidden, ffn, layers;
    int64_t proj_width, u_col, q_col, k_col, v_col, g_col;
    int32_t mode;  /* 0 selective, 1 weighted, 2 sparse, 3 dense */
    int32_t social;  /* 1: a social stack (see below) */
    float scale, eps_q, eps_ff, eps_out;
    const float *tokens;
    int64_t t_batch, t_row;
    const uint8_t *valid;
    int64_t v_batch, v_row;
    const float *pos, *summary, *norm_w, *norm_b;
    const Block *blocks;
} Branch;

static inline int64_t whole(int64_t n, int64_t unit) { return (n + unit - 1) / unit * unit; }

static inline float lane_sum(vf x) {
    float s = 0.0f;
    for (int i = 0; i < LANES; ++i) s += x[i];
    return s;
}

/* erf lane by lane: Abramowitz and Stegun 7.1.26 (absolute error below 1.5e-7), the formula
 * ATen's vectorised CPU erf uses. */
static inline vf verf(vf x) {
    const vi sign_bit = (vi){0} + (int32_t)0x80000000u;  /* (splat(-0.0f) would be +0.0f) */
    const vi sign = (vi)x & sign_bit;
    const vf ax = (vf)((vi)x & ~sign_bit);
    const vf t = 1.0f / (0.3275911f * ax + 1.0f);
    vf r = 1.061405429f * t - 1.453152027f;
    r = r * t + 1.421413741f;
    r = r * t - 0.284496736f;
    r = r * t + 0.254829592f;
    const vf y = 1.0f - r * t * vexp(-ax * ax);
    return (vf)((vi)y | sign);
}

static inline vf vgelu(vf x) { return 0.5f * x * (1.0f + verf(x * 0.70710678118654752f)); }

enum { PLAIN = 0, GELU = 1, ADD = 2 };

/* y[r][c] (=, or += with ADD) act(sum_k x[r][k] w[k][c] + b[c]) for R rows and C vectors of
 * columns: the accumulators stay in registers for the whole k loop. */
static inline __attribute__((always_inline)) void tile(
        const int R, const int C, const float *x, int64_t ldx, const float *w, int64_t ldw,
        const float *b, float *y, int64_t ldy, int64_t depth, int flags) {
    vf acc[4][3];
#pragma GCC unroll 4
    for (int r = 0; r < R; ++r)
#pragma GCC unroll 3
        for (int c = 0; c < C; ++c) acc[r][c] = *(const vf_load *)(b + c * LANES);
    for (int64_t k = 0; k < depth; ++k) {
        vf wk[3];
#pragma GCC unroll 3
        for (int c = 0; c < C; ++c) wk[c] = *(const vf_load *)(w + k * ldw + c * LANES);
#pragma GCC unroll 4
        for (int r = 0; r < R; ++r) {
            const vf s = splat(x[r * ldx + k]);
#pragma GCC unroll 3
            for (int c = 0; c < C; ++c) acc[r][c] += s * wk[c];
        }
    }
#pragma GCC unroll 4
    for (int r = 0; r < R; ++r)
#pragma GCC unroll 3
        for (int c = 0; c < C; ++c) {
            vf v = acc[r][c];
            if (flags & GELU) v = vgelu(v);
            vf_load *dst = (vf_load *)(y + r * ldy + c * LANES);
            *dst = (flags & ADD) ? *dst + v : v;
        }
}

/* y[rows][cols] (=, or +=) act(x[rows][depth] w[depth][cols] + b): `w` points at the first
 * column of a packed [depth][ldw] weight; rows a multiple of 4 (or exactly 1), cols of 16. */
static void gemm(const float *x, int64_t ldx, int64_t rows, int64_t depth, const float *w,
                 int64_t ldw, const float *b, int64_t cols, float *y, int64_t ldy, int flags) {
    for (int64_t r = 0; r < rows; r += 4) {
        const float *xr = x + r * ldx;
        float *yr = y + r * ldy;
        int64_t c = 0;
        if (rows == 1) {
            for (; c + 3 * LANES <= cols; c += 3 * LANES)
                tile(1, 3, xr, ldx, w + c, ldw, b + c, yr + c, ldy, depth, flags);
            for (; c < cols; c += LANES)
                tile(1, 1, xr, ldx, w + c, ldw, b + c, yr + c, ldy, depth, flags);
            return;
        }
        for (; c + 3 * LANES <= cols; c += 3 * LANES)
            tile(4, 3, xr, ldx, w + c, ldw, b + c, yr + c, ldy, depth, flags);
        for (; c + 2 * LANES <= cols; c += 2 * LANES)
            tile(4, 2, xr, ldx, w + c, ldw, b + c, yr + c, ldy, depth, flags);
        for (; c < cols; c += LANES)
            tile(4, 1, xr, ldx, w + c, ldw, b + c, yr + c, ldy, depth, flags);
    }
}

/* LayerNorm of `rows` rows of width `dim` (a multiple of 16): two passes, biased variance. */
static void layer_norm(const float *x, float *y, int64_t rows, int64_t dim, const float *w,
                       const float *b, float eps) {
    const int64_t chunks = dim / LANES;
    for (int64_t r = 0; r < rows; ++r) {
        const float *xr = x + r * dim;
        float *yr = y + r * dim;
        vf sum = {0};
        for (int64_t c = 0; c < chunks; ++c) sum += *(const vf_load *)(xr + c * LANES);
        const float mean = lane_sum(sum) / (float)dim;
        vf sq = {0};
        for (int64_t c = 0; c < chunks; ++c) {
            vf d = *(const vf_load *)(xr + c * LANES) - mean;
            sq += d * d;
        }
        const float inv = 1.0f / sqrtf(lane_sum(sq) / (float)dim + eps);
        for (int64_t c = 0; c < chunks; ++c)
            *(vf_load *)(yr + c * LANES) = (*(const vf_load *)(xr + c * LANES) - mean) * inv
                                      * *(const vf_load *)(w + c * LANES)
                                      + *(const vf_load *)(b + c * LANES);
    }
}

/* One thread's scratch for an agent of at most `rows` (padded) kept tokens. */
typedef struct {
    float *x, *s, *proj, *heads, *hidden, *keys_t, *gate_t, *scores, *weights, *gate, *key_bias;
    int64_t rows, kp;
} Scratch;

static float *scratch(const Branch *B, Scratch *S) {
    const int64_t rows = whole(B->length + 1, 4), kp = whole(B->length + 1, LANES);
    const int64_t sizes[] = {rows * B->dim, rows * B->dim, rows * B->proj_width, rows * B->dim,
                             rows * B->ffn, B->dim * kp, whole(B->gate_hidden, 1) * kp, kp, kp,
                             kp, kp};
    int64_t total = 0;
    for (size_t i = 0; i < sizeof sizes / sizeof *sizes; ++i) total += whole(sizes[i], LANES);
    float *buf = aligned_alloc(4 * LANES, sizeof(float) * (size_t)total);
    if (buf == NULL) return NULL;
    memset(buf, 0, sizeof(float) * (size_t)total);
    float **fields[] = {&S->x, &S->s, &S->proj, &S->heads, &S->hidden, &S->keys_t, &S->gate_t,
                        &S->scores, &S->weights, &S->gate, &S->key_bias};
    int64_t at = 0;
    for (size_t i = 0; i < sizeof sizes / sizeof *sizes; ++i) {
        *fields[i] = buf + at;
        at += whole(sizes[i], LANES);
    }
    S->rows = rows;
    S->kp = kp;
    return buf;
}

/* Attention of the kept tokens' queries `first` .. n - 1 over the keys b <= a (the causal
 * branch) or over the keys whose S->key_bias is 0 (social: 0 for valid agents, -inf for
 * padding), from the projections in S->proj; the heads' merged values into S->heads (row
 * a - first). */
static void attend(const Branch *B, const Block *K, const Scratch *S, int64_t n, int64_t first) {
    const int64_t kp = S->kp, chunks = whole(n, LANES) / LANES, d = B->head_dim;
    const int64_t pw = B->proj_width, hd = B->gate_hidden;
    /* keys transposed per channel and the gate's key halves transposed, padded keys zero */
    for (int64_t k = 0; k < n; ++k) {
        const float *src = S->proj + k * pw;
        for (int64_t c = 0; c < B->dim; ++c) S->keys_t[c * kp + k] = src[B->k_col + c];
        if (B->mode == 0)
            for (int64_t j = 0; j < hd; ++j) S->gate_t[j * kp + k] = src[B->g_col + j];
    }
    const vi lane = LANE_INDEX;
    for (int64_t a = first; a < n; ++a) {
        const float *row = S->proj + a * pw;
        if (B->mode == 0) {  /* the pair gate of query a against every key */
            for (int64_t ch = 0; ch < chunks; ++ch) {
                vf z[4] = {{0}};
                for (int64_t j = 0; j < hd; ++j) {
                    vf t = splat(row[B->u_col + j]) + *(const vf *)(S->gate_t + j * kp + ch * LANES);
                    z[j & 3] += K->gate_w[j] * keep_where(t, t > 0.0f);
                }
                vf logit = (z[0] + z[1]) + (z[2] + z[3]) + K->gate_b[0];
                *(vf *)(S->gate + ch * LANES) = 1.0f / (1.0f + vexp(-logit));
            }
        }
        float *out = S->heads + (a - first) * B->dim;
        for (int64_t h = 0; h < B->heads; ++h) {
            const float *q = row + B->q_col + h * d;
            const float *kt = S->keys_t + h * d * kp;
            vf tops = splat(-INFINITY);
            for (int64_t ch = 0; ch < chunks; ++ch) {
                vf part[4] = {{0}};
                for (int64_t c = 0; c < d; ++c)
                    part[c & 3] += q[c] * *(const vf *)(kt + c * kp + ch * LANES);
                vf s = ((part[0] + part[1]) + (part[2] + part[3])) * B->scale;
                if (B->social) {
                    s += *(const vf *)(S->key_bias + ch * LANES);
                } else {
                    vi allowed = (lane + (int32_t)(ch * LANES)) <= (int32_t)a;  /* causal */
                    s = keep_where(s, allowed) + keep_where(splat(-INFINITY), ~allowed);
                }
                *(vf *)(S->scores + ch * LANES) = s;
                vi greater = s > tops;
                tops = (vf)(((vi)s & greater) | ((vi)tops & ~greater));
            }
            float top = tops[0];
            for (int i = 1; i < LANES; ++i) top = tops[i] > top ? tops[i] : top;
            vf totals = {0};
            if (B->mode != 2) {
                for (int64_t ch = 0; ch < chunks; ++ch) {
                    vf s = *(vf *)(S->scores + ch * LANES);
                    vf e = keep_where(vexp(s - top), s > -INFINITY);
                    *(vf *)(S->weights + ch * LANES) = e;
                    totals += e;
                }
            }
            const float inv = B->mode != 2 ? 1.0f / lane_sum(totals) : 0.0f;
            for (int64_t ch = 0; ch < chunks; ++ch) {
                vf s = *(vf *)(S->scores + ch * LANES);
                vf relu = keep_where(s, s > 0.0f);
                vf sparse = relu * relu;
                vf dense = *(vf *)(S->weights + ch * LANES) * inv;
                vf mixed;
                if (B->mode == 0)
                    mixed = sparse + *(vf *)(S->gate + ch * LANES) * (dense - sparse);
                else if (B->mode == 1)
                    mixed = sparse + K->mix[0] * (dense - sparse);
                else if (B->mode == 2)
                    mixed = sparse;
                else
                    mixed = dense;
                *(vf *)(S->weights + ch * LANES) = mixed;
            }
            vf o[4] = {{0}};
            const int64_t keys = B->social ? n : a + 1;
            for (int64_t k = 0; k < keys; ++k)
                o[k & 3] += S->weights[k] * *(const vf_load *)(S->proj + k * pw + B->v_col + h * d);
            *(vf_load *)(out + h * d) = (o[0] + o[1]) + (o[2] + o[3]);
        }
    }
}

/* One agent (or, social, one scene): its kept tokens into S->x, the blocks, the closing norm
 * into `dst` ([D], or [L][D] social). */
static void agent(const Branch *B, const Packed *W, const Scratch *S, int64_t i, float *dst) {
    const int64_t D = B->dim, L = B->length;
    const float *tok = B->tokens + i * B->t_batch;
    const uint8_t *ok = B->valid + i * B->v_batch;
    int64_t n = 0;
    if (B->social) {  /* every agent, in order; padding is masked as a key */
        for (int64_t t = 0; t < L; ++t) {
            memcpy(S->x + t * D, tok + t * B->t_row, sizeof(float) * (size_t)D);
            S->key_bias[t] = ok[t * B->v_row] ? 0.0f : -INFINITY;
        }
        for (int64_t t = L; t < S->kp; ++t) S->key_bias[t] = -INFINITY;
        n = L;
    } else {
        for (int64_t t = 0; t < L; ++t) {
            if (!ok[t * B->v_row]) continue;
            const float *src = tok + t * B->t_row;
            for (int64_t c = 0; c < D; ++c) S->x[n * D + c] = src[c] + B->pos[t * D + c];
            ++n;
        }
        memcpy(S->x + n * D, B->summary, sizeof(float) * (size_t)D);
        ++n;
    }
    const int64_t rows = whole(n, 4), last = n - 1;
    /* padded rows are zero (finite through LN and the GEMMs; never read as keys) */
    memset(S->x + n * D, 0, sizeof(float) * (size_t)((rows - n) * D));
    for (int64_t l = 0; l < B->layers; ++l) {
        const Block *K = B->blocks + l;
        const Packed *P = W + l;
        const int final = l == B->layers - 1 && !B->social;
        layer_norm(S->x, S->s, rows, D, K->norm_q_w, K->norm_q_b, B->eps_q);
        if (!final) {
            gemm(S->s, D, rows, D, P->proj, B->proj_width, K->proj_b, B->proj_width, S->proj,
                 B->proj_width, PLAIN);
            attend(B, K, S, n, 0);
            gemm(S->heads, D, rows, D, P->out, D, K->out_b, D, S->x, D, ADD);
            layer_norm(S->x, S->s, rows, D, K->norm_ff_w, K->norm_ff_b, B->eps_ff);
            gemm(S->s, D, rows, D, P->up, B->ffn, K->up_b, B->ffn, S->hidden, B->ffn, GELU);
            gemm(S->hidden, B->ffn, rows, B->ffn, P->down, D, K->down_b, D, S->x, D, ADD);
            continue;
        }
        /* the last block: keys, values (and gate key halves) of every kept token, the query
         * side of the summary token only */
        const int64_t kc = B->k_col, pw = B->proj_width;
        gemm(S->s, D, rows, D, P->proj + kc, pw, K->proj_b + kc, pw - kc, S->proj + kc, pw,
             PLAIN);
        gemm(S->s + last * D, D, 1, D, P->proj, pw, K->proj_b, kc, S->proj + last * pw, pw,
             PLAIN);
        attend(B, K, S, n, last);
        float *xs = S->x + last * D;
        gemm(S->heads, D, 1, D, P->out, D, K->out_b, D, xs, D, ADD);
        layer_norm(xs, S->s, 1, D, K->norm_ff_w, K->norm_ff_b, B->eps_ff);
        gemm(S->s, D, 1, D, P->up, B->ffn, K->up_b, B->ffn, S->hidden, B->ffn, GELU);
        gemm(S->hidden, B->ffn, 1, B->ffn, P->down, D, K->down_b, D, xs, D, ADD);
    }
    if (B->social)
        layer_norm(S->x, dst, n, D, B->norm_w, B->norm_b, B->eps_out);
    else
        layer_norm(S->x + last * D, dst, 1, D, B->norm_w, B->norm_b, B->eps_out);
}

/* dst[k][o] = w[o][k] for the 16 rows o0 .. o0 + 15 of w [out][in]: each step of k writes
 * one whole cache line of dst and reads the next element of 16 rows (16 sequential streams) */
static void transpose_rows(const float *w, int64_t out, int64_t in, int64_t o0, float *dst) {
    const float *rows = w + o0 * in;
    for (int64_t k = 0; k < in; ++k) {
        float *line = dst + k * out + o0;
        for (int64_t o = 0; o < LANES; ++o) line[o] = rows[o * in + k];
    }
}

/* The branch's summary states [count][D] (social: every token's state, [count][L][D]) into
 * `out`; nonzero if a buffer could not be had. */
int mfp_temporal_branch_forward(const Branch *B, float *out, int threads) {
    const int64_t D = B->dim, F = B->ffn, pw = B->proj_width, layers = B->layers;
    const int64_t per_block = whole(D * pw, LANES) + whole(D * D, LANES) + 2 * whole(D * F, LANES);
    float *packed = aligned_alloc(4 * LANES, sizeof(float) * (size_t)(per_block * layers));
    Packed *W = malloc(sizeof(Packed) * (size_t)layers);
    if (packed == NULL || W == NULL) {
        free(packed);
        free(W);
        return 1;
    }
    for (int64_t l = 0; l < layers; ++l) {
        float *at = packed + l * per_block;
        W[l].proj = at;
        W[l].out = at += whole(D * pw, LANES);
        W[l].up = at += whole(D * D, LANES);
        W[l].down = at + whole(D * F, LANES);
    }
    /* the packing jobs: (block, matrix, a range of 16 output rows) */
    const int64_t slices[4] = {pw / LANES, D / LANES, F / LANES, D / LANES};
    const int64_t per_layer = slices[0] + slices[1] + slices[2] + slices[3];
    int failed = 0;
#pragma omp parallel num_threads(threads) reduction(| : failed)
    {
#pragma omp for schedule(static)
        for (int64_t job = 0; job < layers * per_layer; ++job) {
            const Block *K = B->blocks + job / per_layer;
            const Packed *P = W + job / per_layer;
            int64_t j = job % per_layer, m = 0;
            while (j >= slices[m]) j -= slices[m++];
            const int64_t o0 = j * LANES;
            if (m == 0) transpose_rows(K->proj_w, pw, D, o0, P->proj);
            else if (m == 1) transpose_rows(K->out_w, D, D, o0, P->out);
            else if (m == 2) transpose_rows(K->up_w, F, D, o0, P->up);
            else transpose_rows(K->down_w, D, F, o0, P->down);
        }
        Scratch S;
        float *buf = scratch(B, &S);
#pragma omp for schedule(static)
        for (int64_t i = 0; i < B->count; ++i) {
            if (buf == NULL) {
                failed = 1;
                continue;
            }
            agent(B, W, &S, i, out + i * B->dim * (B->social ? B->length : 1));
        }
        free(buf);
    }
    free(packed);
    free(W);
    return failed;
}
