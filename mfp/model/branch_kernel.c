/* MFPNet's attention stacks and per-agent encoder, one call each, for eager CPU inference
 * (mfp/model/native.py builds and calls them; the modules they replace define the function):
 *   - a temporal branch of TSAM (temporal.py, TemporalBranch.forward): position embeddings, the
 *     appended summary token, the stack of pre-norm attention blocks (the last one for the
 *     summary query only) and the closing LayerNorm, agent by agent;
 *   - the social stack (spatial.py, SocialEncoder) and the mode-query stack (ModeQueryDecoder,
 *     cross-attention to the agent nodes), scene by scene (`kind`, below);
 *   - MFPNet.encode_agents (network.py): fill, embedding, MoE filter, both branches, the trend
 *     windows and the fusion MLP, agent by agent (`mfp_encode_agents`);
 *   - MFPNet.forward: the encoder, the type embeddings, both spatial stacks, the head and the
 *     constant-velocity anchor (`mfp_trunk_forward`, at the end).
 * Everything one agent or scene touches stays in cache between the steps; a batch-1 forward is
 * one call of this file in place of the composed modules' ~220 tensor operators.
 *
 * What makes one pass per agent exact for a branch: its output is the summary token's state,
 * and every block masks the same keys (the unobserved steps). A masked step is never read as a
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
 * The GEMMs compute 4 rows x 64 columns per register tile (the weights' vectors held in
 * registers across the rows) from weights laid out [in][out]: the weights (PyTorch's
 * [out][in]) are transposed in 16 x 16 register blocks, split over the threads, into a buffer
 * the caller keeps per set of weights, and reused while a hash of their contents matches
 * (`pack_or_reuse` below: weight averaging swaps parameters through `.data`, which no version
 * counter sees, so only the contents can tell). Rows are padded to a
 * multiple of 4 in the scratch, so a tile never needs a remainder path. Widths (D, the
 * feed-forward width, the head width and the gate's hidden width) must be multiples of 16
 * lanes; native.py checks this and otherwise the composed operators run.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include <omp.h>

#include "kernel_vectors.h"

/* One attention block's parameters, as native._BranchBlock passes them (field for field).
 * Weights are PyTorch's [out][in], contiguous; the kernel packs them. */
typedef struct {
    const float *norm_q_w, *norm_q_b;
    const float *proj_w[4], *proj_b[4];  /* the projection's layers in column order (below),
                                          * [rows][D] and [rows] each; a NULL bias is zero */
    const float *gate_w, *gate_b;      /* [H], [1] (selective) */
    const float *mix;                  /* [2]: the mix logits (weighted; w_1 = their softmax's
                                        * first entry) */
    const float *out_w, *out_b;        /* [D][D], [D] */
    const float *norm_ff_w, *norm_ff_b;
    const float *up_w, *up_b;          /* [F][D], [F] */
    const float *down_w, *down_b;      /* [D][F], [D] */
    const float *norm_kv_w, *norm_kv_b;  /* the context's LayerNorm (cross-attention) */
} Block;

/* A block's weights packed [in][out]: the projection [D][P] (its layers side by side) and its
 * bias [P], the output projection [D][D], the feed-forward's [D][F] and [F][D]. */
typedef struct {
    float *proj, *proj_b, *out, *up, *down;
} Packed;

/* The rows of the projection's layers, in column order: [gate_q | q | k v | gate_k] (H, D,
 * 2D, H rows) for the selective mode, [q | k v] for the others (0: no layer). */
static void projection_rows(int32_t mode, int64_t dim, int64_t hidden, int64_t rows[4]) {
    const int selective = mode == 0;
    rows[0] = selective ? hidden : dim;
    rows[1] = selective ? dim : 2 * dim;
    rows[2] = selective ? 2 * dim : 0;
    rows[3] = selective ? hidden : 0;
}

/* The branch, as native._Branch passes it: shapes, the mode, the projection's column layout,
 * the inputs (tokens [N][L][D] and their validity [N][L] with the given strides), the
 * position embeddings [L][D], the summary token [D], the closing norm and the blocks.
 *
 * `kind` SOCIAL runs SocialEncoder's stack instead (mfp/model/spatial.py): one scene per row
 * of the batch, its agents the tokens; no position embeddings, no summary token, no causal
 * mask: every agent is a query of every block, the valid agents are the keys, and every
 * agent's closing LayerNorm is output ([N][L][D]). `kind` CROSS runs ModeQueryDecoder's stack:
 * the tokens are the scene's L mode queries (all of them queries, none a key), the keys and
 * values come from the agent nodes in `context` (each block normalises them with its own
 * LayerNorm, the valid agents `valid` [N][context_len] are the keys), and every query's closing
 * LayerNorm is output ([N][L][D]). */
typedef struct {
    int64_t count, length, dim, heads, head_dim, gate_hidden, ffn, layers;
    int64_t proj_width, u_col, q_col, k_col, v_col, g_col;
    int32_t mode;  /* 0 selective, 1 weighted, 2 sparse, 3 dense */
    int32_t kind;  /* 0 a temporal branch, 1 a social stack, 2 a mode-query stack (below) */
    float scale, eps_q, eps_ff, eps_out;
    const float *tokens;
    int64_t t_batch, t_row;
    const uint8_t *valid;
    int64_t v_batch, v_row;
    const float *pos, *summary, *norm_w, *norm_b;
    const Block *blocks;
    const float *context;  /* mode queries: the agent nodes [N][context_len][D] */
    int64_t c_batch, c_row, context_len;
} Branch;

enum { BRANCH = 0, SOCIAL = 1, CROSS = 2 };

static inline int64_t whole(int64_t n, int64_t unit) { return (n + unit - 1) / unit * unit; }

/* exact GELU, x Phi(x) (`normal_cdf`, the formula of the training kernels' GELU) */
static inline vf vgelu(vf x) {
    vf density;
    return x * normal_cdf(x, &density);
}

enum { PLAIN = 0, GELU = 1, ADD = 2, RELU = 4 };

/* y[r][c] (=, or += with ADD) act(sum_k x[r][k] w[k][c] + b[c]) for R rows and C vectors of
 * columns: the accumulators stay in registers for the whole k loop. */
static inline __attribute__((always_inline)) void tile(
        const int R, const int C, const float *x, int64_t ldx, const float *w, int64_t ldw,
        const float *b, float *y, int64_t ldy, int64_t depth, int flags) {
    vf acc[4][4];
#pragma GCC unroll 4
    for (int r = 0; r < R; ++r)
#pragma GCC unroll 4
        for (int c = 0; c < C; ++c) acc[r][c] = *(const vf_unaligned *)(b + c * LANES);
    for (int64_t k = 0; k < depth; ++k) {
        vf wk[4];
#pragma GCC unroll 4
        for (int c = 0; c < C; ++c) {
            wk[c] = *(const vf_unaligned *)(w + k * ldw + c * LANES);
            /* keep the weights in a register: folded into each row's FMA as a memory operand,
             * they would be loaded once per row (16 loads per 12 FMAs, load-bound) */
            __asm__("" : "+v"(wk[c]));
        }
#pragma GCC unroll 4
        for (int r = 0; r < R; ++r) {
            const vf s = splat(x[r * ldx + k]);
#pragma GCC unroll 4
            for (int c = 0; c < C; ++c) acc[r][c] += s * wk[c];
        }
    }
#pragma GCC unroll 4
    for (int r = 0; r < R; ++r)
#pragma GCC unroll 4
        for (int c = 0; c < C; ++c) {
            vf v = acc[r][c];
            if (flags & GELU) v = vgelu(v);
            if (flags & RELU) v = keep_where(v, v > 0.0f);
            vf_unaligned *dst = (vf_unaligned *)(y + r * ldy + c * LANES);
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
        for (; c + 4 * LANES <= cols; c += 4 * LANES)
            tile(4, 4, xr, ldx, w + c, ldw, b + c, yr + c, ldy, depth, flags);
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
        for (int64_t c = 0; c < chunks; ++c) sum += *(const vf_unaligned *)(xr + c * LANES);
        const float mean = lane_sum(sum) / (float)dim;
        vf sq = {0};
        for (int64_t c = 0; c < chunks; ++c) {
            vf d = *(const vf_unaligned *)(xr + c * LANES) - mean;
            sq += d * d;
        }
        const float inv = 1.0f / sqrtf(lane_sum(sq) / (float)dim + eps);
        for (int64_t c = 0; c < chunks; ++c)
            *(vf_unaligned *)(yr + c * LANES) = (*(const vf_unaligned *)(xr + c * LANES) - mean) * inv
                                      * *(const vf_unaligned *)(w + c * LANES)
                                      + *(const vf_unaligned *)(b + c * LANES);
    }
}

/* One thread's scratch for an agent of at most `rows` (padded) kept tokens. */
typedef struct {
    float *x, *s, *proj, *heads, *hidden, *keys_t, *gate_t, *scores, *weights, *gate, *key_bias;
    float *ctx, *cs, *cproj;  /* the context, normalised, projected (CROSS) */
    int64_t rows, kp;
} Scratch;

static float *scratch(const Branch *B, Scratch *S) {
    const int64_t most = B->length + 1 > B->context_len ? B->length + 1 : B->context_len;
    const int64_t rows = whole(most, 4), kp = whole(most, LANES);
    const int64_t ctx_rows = B->kind == CROSS ? rows : 0;
    const int64_t sizes[] = {rows * B->dim, rows * B->dim, rows * B->proj_width, rows * B->dim,
                             rows * B->ffn, B->dim * kp, B->gate_hidden * kp, kp, kp,
                             kp, kp, ctx_rows * B->dim, ctx_rows * B->dim,
                             ctx_rows * B->proj_width};
    int64_t total = 0;
    for (size_t i = 0; i < sizeof sizes / sizeof *sizes; ++i) total += whole(sizes[i], LANES);
    float *buf = aligned_alloc(4 * LANES, sizeof(float) * (size_t)total);
    if (buf == NULL) return NULL;
    memset(buf, 0, sizeof(float) * (size_t)total);
    float **fields[] = {&S->x, &S->s, &S->proj, &S->heads, &S->hidden, &S->keys_t, &S->gate_t,
                        &S->scores, &S->weights, &S->gate, &S->key_bias, &S->ctx, &S->cs,
                        &S->cproj};
    int64_t at = 0;
    for (size_t i = 0; i < sizeof sizes / sizeof *sizes; ++i) {
        *fields[i] = buf + at;
        at += whole(sizes[i], LANES);
    }
    S->rows = rows;
    S->kp = kp;
    return buf;
}

/* Attention of the queries `first` .. n_q - 1 (rows of `q_src`) over the keys b <= a (a
 * temporal branch) or over the keys whose S->key_bias is 0 (0 for valid agents, -inf for
 * padding), the n_k rows of `k_src`; both sources are projections, rows of proj_width. The
 * heads' merged values into S->heads (row a - first). */
static void attend(const Branch *B, const Block *K, const Scratch *S, const float *q_src,
                   int64_t n_q, int64_t first, const float *k_src, int64_t n_k) {
    const int64_t kp = S->kp, chunks = whole(n_k, LANES) / LANES, d = B->head_dim;
    const int64_t pw = B->proj_width, hd = B->gate_hidden;
    /* keys transposed per channel and the gate's key halves transposed */
    for (int64_t k = 0; k < n_k; ++k) {
        const float *src = k_src + k * pw;
        for (int64_t c = 0; c < B->dim; ++c) S->keys_t[c * kp + k] = src[B->k_col + c];
        if (B->mode == 0)
            for (int64_t j = 0; j < hd; ++j) S->gate_t[j * kp + k] = src[B->g_col + j];
    }
    const vi lane = LANE_INDEX;
    /* the weighted mode's w_1, softmax(mix logits)[0] */
    const float w1 = B->mode == 1 ? 1.0f / (1.0f + expf(K->mix[1] - K->mix[0])) : 0.0f;
    for (int64_t a = first; a < n_q; ++a) {
        const float *row = q_src + a * pw;
        if (B->mode == 0) {  /* the pair gate of query a against every key */
            for (int64_t ch = 0; ch < chunks; ++ch) {
                /* four accumulators in registers (hd is a multiple of 16) */
                vf z0 = {0}, z1 = {0}, z2 = {0}, z3 = {0};
                const float *u = row + B->u_col, *g = S->gate_t + ch * LANES;
                for (int64_t j = 0; j < hd; j += 4) {
                    vf t0 = splat(u[j]) + *(const vf *)(g + j * kp);
                    vf t1 = splat(u[j + 1]) + *(const vf *)(g + (j + 1) * kp);
                    vf t2 = splat(u[j + 2]) + *(const vf *)(g + (j + 2) * kp);
                    vf t3 = splat(u[j + 3]) + *(const vf *)(g + (j + 3) * kp);
                    z0 += K->gate_w[j] * keep_where(t0, t0 > 0.0f);
                    z1 += K->gate_w[j + 1] * keep_where(t1, t1 > 0.0f);
                    z2 += K->gate_w[j + 2] * keep_where(t2, t2 > 0.0f);
                    z3 += K->gate_w[j + 3] * keep_where(t3, t3 > 0.0f);
                }
                vf logit = (z0 + z1) + (z2 + z3) + K->gate_b[0];
                *(vf *)(S->gate + ch * LANES) = 1.0f / (1.0f + vexp(-logit));
            }
        }
        float *out = S->heads + (a - first) * B->dim;
        for (int64_t h = 0; h < B->heads; ++h) {
            const float *q = row + B->q_col + h * d;
            const float *kt = S->keys_t + h * d * kp;
            vf tops = splat(-INFINITY);
            for (int64_t ch = 0; ch < chunks; ++ch) {
                vf p0 = {0}, p1 = {0}, p2 = {0}, p3 = {0};  /* d is a multiple of 16 */
                const float *kc = kt + ch * LANES;
                for (int64_t c = 0; c < d; c += 4) {
                    p0 += q[c] * *(const vf *)(kc + c * kp);
                    p1 += q[c + 1] * *(const vf *)(kc + (c + 1) * kp);
                    p2 += q[c + 2] * *(const vf *)(kc + (c + 2) * kp);
                    p3 += q[c + 3] * *(const vf *)(kc + (c + 3) * kp);
                }
                vf s = ((p0 + p1) + (p2 + p3)) * B->scale;
                if (B->kind != BRANCH) {
                    s += *(const vf *)(S->key_bias + ch * LANES);
                } else {
                    vi allowed = (lane + (int32_t)(ch * LANES)) <= (int32_t)a;  /* causal */
                    s = keep_where(s, allowed) + keep_where(splat(-INFINITY), ~allowed);
                }
                *(vf *)(S->scores + ch * LANES) = s;
                tops = vmax(tops, s);
            }
            const float top = lane_max(tops);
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
                    mixed = sparse + w1 * (dense - sparse);
                else if (B->mode == 2)
                    mixed = sparse;
                else
                    mixed = dense;
                *(vf *)(S->weights + ch * LANES) = mixed;
            }
            /* the value product, 16 channels per vector (d is a multiple of 16), four key
             * accumulators in registers */
            const int64_t keys = B->kind != BRANCH ? n_k : a + 1;
            const float *vals = k_src + B->v_col + h * d, *wt = S->weights;
            for (int64_t dc = 0; dc < d; dc += LANES) {
                vf o0 = {0}, o1 = {0}, o2 = {0}, o3 = {0};
                int64_t k = 0;
                for (; k + 4 <= keys; k += 4) {
                    o0 += wt[k] * *(const vf_unaligned *)(vals + k * pw + dc);
                    o1 += wt[k + 1] * *(const vf_unaligned *)(vals + (k + 1) * pw + dc);
                    o2 += wt[k + 2] * *(const vf_unaligned *)(vals + (k + 2) * pw + dc);
                    o3 += wt[k + 3] * *(const vf_unaligned *)(vals + (k + 3) * pw + dc);
                }
                for (; k < keys; ++k) o0 += wt[k] * *(const vf_unaligned *)(vals + k * pw + dc);
                *(vf_unaligned *)(out + h * d + dc) = (o0 + o1) + (o2 + o3);
            }
        }
    }
}

/* One agent (a temporal branch) or one scene (the other kinds): its tokens into S->x, the
 * blocks, the closing norm into `dst` ([D] for a branch's summary, else [L][D]). */
static void agent(const Branch *B, const Packed *W, const Scratch *S, int64_t i,
                  const float *tok, int64_t t_row, const uint8_t *ok, int64_t v_row,
                  float *dst) {
    const int64_t D = B->dim, L = B->length;
    int64_t n = 0;
    if (B->kind != BRANCH) {  /* every token, in order; padding agents are masked as keys */
        const int64_t keys = B->kind == CROSS ? B->context_len : L;
        for (int64_t t = 0; t < L; ++t)
            memcpy(S->x + t * D, tok + t * t_row, sizeof(float) * (size_t)D);
        for (int64_t t = 0; t < keys; ++t) S->key_bias[t] = ok[t * v_row] ? 0.0f : -INFINITY;
        for (int64_t t = keys; t < S->kp; ++t) S->key_bias[t] = -INFINITY;
        if (B->kind == CROSS) {
            const float *ctx = B->context + i * B->c_batch;
            for (int64_t t = 0; t < keys; ++t)
                memcpy(S->ctx + t * D, ctx + t * B->c_row, sizeof(float) * (size_t)D);
        }
        n = L;
    } else {
        for (int64_t t = 0; t < L; ++t) {
            if (!ok[t * v_row]) continue;
            const float *src = tok + t * t_row;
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
        const int final = l == B->layers - 1 && B->kind == BRANCH;
        layer_norm(S->x, S->s, rows, D, K->norm_q_w, K->norm_q_b, B->eps_q);
        if (B->kind == CROSS) {  /* queries from the modes, keys and values from the agents */
            const int64_t kc = B->k_col, pw = B->proj_width, nk = B->context_len;
            const int64_t ctx_rows = whole(nk, 4);
            layer_norm(S->ctx, S->cs, ctx_rows, D, K->norm_kv_w, K->norm_kv_b, B->eps_q);
            gemm(S->s, D, rows, D, P->proj, pw, P->proj_b, kc, S->proj, pw, PLAIN);
            gemm(S->cs, D, ctx_rows, D, P->proj + kc, pw, P->proj_b + kc, pw - kc,
                 S->cproj + kc, pw, PLAIN);
            attend(B, K, S, S->proj, n, 0, S->cproj, nk);
        } else if (!final) {
            gemm(S->s, D, rows, D, P->proj, B->proj_width, P->proj_b, B->proj_width, S->proj,
                 B->proj_width, PLAIN);
            attend(B, K, S, S->proj, n, 0, S->proj, n);
        }
        if (!final) {
            gemm(S->heads, D, rows, D, P->out, D, K->out_b, D, S->x, D, ADD);
            layer_norm(S->x, S->s, rows, D, K->norm_ff_w, K->norm_ff_b, B->eps_ff);
            gemm(S->s, D, rows, D, P->up, B->ffn, K->up_b, B->ffn, S->hidden, B->ffn, GELU);
            gemm(S->hidden, B->ffn, rows, B->ffn, P->down, D, K->down_b, D, S->x, D, ADD);
            continue;
        }
        /* the last block: keys, values (and gate key halves) of every kept token, the query
         * side of the summary token only */
        const int64_t kc = B->k_col, pw = B->proj_width;
        gemm(S->s, D, rows, D, P->proj + kc, pw, P->proj_b + kc, pw - kc, S->proj + kc, pw,
             PLAIN);
        gemm(S->s + last * D, D, 1, D, P->proj, pw, P->proj_b, kc, S->proj + last * pw, pw,
             PLAIN);
        attend(B, K, S, S->proj, n, last, S->proj, n);
        float *xs = S->x + last * D;
        gemm(S->heads, D, 1, D, P->out, D, K->out_b, D, xs, D, ADD);
        layer_norm(xs, S->s, 1, D, K->norm_ff_w, K->norm_ff_b, B->eps_ff);
        gemm(S->s, D, 1, D, P->up, B->ffn, K->up_b, B->ffn, S->hidden, B->ffn, GELU);
        gemm(S->hidden, B->ffn, 1, B->ffn, P->down, D, K->down_b, D, xs, D, ADD);
    }
    if (B->kind != BRANCH)
        layer_norm(S->x, dst, n, D, B->norm_w, B->norm_b, B->eps_out);
    else
        layer_norm(S->x + last * D, dst, 1, D, B->norm_w, B->norm_b, B->eps_out);
}

/* The 16 x 16 block at `src` (rows ld_src apart) transposed into `dst` (rows ld_dst apart):
 * four rounds of exchanging the off-diagonal sub-blocks of size 8, 4, 2 and 1 between row
 * pairs, two two-vector shuffles per pair and round, all in registers. */
static void transpose16(const float *src, int64_t ld_src, float *dst, int64_t ld_dst) {
    vf r[LANES];
    for (int i = 0; i < LANES; ++i) r[i] = *(const vf_unaligned *)(src + i * ld_src);
#define ROUND(s, lo, hi)                                                      \
    for (int i = 0; i < LANES; ++i)                                           \
        if (!(i & (s))) {                                                     \
            const vf a = r[i], b = r[i + (s)];                                \
            r[i] = __builtin_shuffle(a, b, (vi)lo);                           \
            r[i + (s)] = __builtin_shuffle(a, b, (vi)hi);                     \
        }
    ROUND(8, ((vi){0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23}),
          ((vi){8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31}))
    ROUND(4, ((vi){0, 1, 2, 3, 16, 17, 18, 19, 8, 9, 10, 11, 24, 25, 26, 27}),
          ((vi){4, 5, 6, 7, 20, 21, 22, 23, 12, 13, 14, 15, 28, 29, 30, 31}))
    ROUND(2, ((vi){0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24, 25, 12, 13, 28, 29}),
          ((vi){2, 3, 18, 19, 6, 7, 22, 23, 10, 11, 26, 27, 14, 15, 30, 31}))
    ROUND(1, ((vi){0, 16, 2, 18, 4, 20, 6, 22, 8, 24, 10, 26, 12, 28, 14, 30}),
          ((vi){1, 17, 3, 19, 5, 21, 7, 23, 9, 25, 11, 27, 13, 29, 15, 31}))
#undef ROUND
    for (int i = 0; i < LANES; ++i) *(vf_unaligned *)(dst + i * ld_dst) = r[i];
}

/* dst[k][o] = w[o][k] for the 16 rows o0 .. o0 + 15 of w [out][in] (in a multiple of 16),
 * dst rows `ld` apart */
static void transpose_rows(const float *w, int64_t in, int64_t ld, int64_t o0, float *dst) {
    for (int64_t k = 0; k < in; k += LANES) transpose16(w + o0 * in + k, in, dst + k * ld + o0, ld);
}

/* One matrix to pack: dst[k][o] = src[o][k] for src [out][in] (PyTorch's Linear weight; dst
 * rows `ld` apart, 0: `out`), or, with `copy`, dst = src [out][in] with `pad` zero rows
 * appended (a NULL src: zeros). */
typedef struct {
    const float *src;
    int64_t out, in, pad;
    float *dst;
    int copy;
    int64_t ld;
} Pack;

enum { PACKS_PER_BLOCK = 11 };  /* a block's packs: 4 projection layers, their 4 biases, 3 */

/* The slices of a pack the threads share: 16 output rows each where both sides are whole
 * vectors, else the whole matrix at once (small ones: the embedding's first layer). */
static int64_t pack_slices(const Pack *p) {
    return (!p->copy && p->out % LANES == 0 && p->in % LANES == 0) ? p->out / LANES : 1;
}

static void pack_slice(const Pack *p, int64_t slice) {
    const int64_t ld = p->ld != 0 ? p->ld : p->out;
    if (p->copy) {
        if (p->src != NULL)
            memcpy(p->dst, p->src, sizeof(float) * (size_t)(p->out * p->in));
        else
            memset(p->dst, 0, sizeof(float) * (size_t)(p->out * p->in));
        memset(p->dst + p->out * p->in, 0, sizeof(float) * (size_t)(p->pad * p->in));
    } else if (pack_slices(p) > 1) {
        transpose_rows(p->src, p->in, ld, slice * LANES, p->dst);
    } else {
        for (int64_t o = 0; o < p->out; ++o)
            for (int64_t k = 0; k < p->in; ++k) p->dst[k * ld + o] = p->src[o * p->in + k];
    }
}

/* Every slice of `packs`, shared by the threads of the enclosing parallel region. */
static void run_packs(const Pack *packs, int64_t n) {
    int64_t total = 0;
    for (int64_t j = 0; j < n; ++j) total += pack_slices(packs + j);
#pragma omp for schedule(static)
    for (int64_t job = 0; job < total; ++job) {
        int64_t j = 0, slice = job;
        while (slice >= pack_slices(packs + j)) slice -= pack_slices(packs + j++);
        pack_slice(packs + j, slice);
    }
}

/* The packed weights are kept between calls in a buffer the caller owns (one per module,
 * mfp/model/native.py), behind a header: a signature of the packs (where each source lives and
 * its shape) and a hash of the sources' contents. A call whose packs and contents hash as the
 * header says skips the packing. The content hash cannot be skipped: weight averaging swaps
 * parameters through `.data`, which no version counter sees. Each 32-bit word of every source
 * enters a polynomial hash (odd multipliers, so any single changed word always changes it;
 * several changes slip through with probability ~2^-64) in 64 independent lanes, so it runs at
 * about memory speed: a few microseconds where the packing took ~40-120. */
enum { HEADER_FLOATS = 64 };

static uint64_t pack_signature(const Pack *packs, int64_t n) {
    uint64_t h = 0x243f6a8885a308d3ull;
    for (int64_t j = 0; j < n; ++j) {
        const uint64_t fields[6] = {(uint64_t)(uintptr_t)packs[j].src, (uint64_t)packs[j].out,
                                    (uint64_t)packs[j].in, (uint64_t)packs[j].pad,
                                    (uint64_t)packs[j].copy, (uint64_t)packs[j].ld};
        for (int f = 0; f < 6; ++f) h = (h ^ fields[f]) * 0x100000001b3ull + (h >> 29);
    }
    return h;
}

/* The hash of pack j's source words, seeded by j (so the packs' hashes can be combined in any
 * order by XOR without two equal sources cancelling out). */
static uint64_t pack_hash(const Pack *p, int64_t j) {
    typedef uint32_t vu_load __attribute__((vector_size(4 * LANES), aligned(4)));
    vu a[4] = {{0}}, b[4] = {{0}};
    const uint32_t *w = (const uint32_t *)p->src;
    const int64_t count = p->src != NULL ? p->out * p->in : 0;
    int64_t i = 0;
    for (; i + 4 * LANES <= count; i += 4 * LANES)
        for (int u = 0; u < 4; ++u) {
            const vu x = *(const vu_load *)(w + i + u * LANES);
            a[u] = a[u] * 0x9e3779b1u + x;
            b[u] = (b[u] ^ x) * 0x85ebca77u + 0x27d4eb2fu;
        }
    for (; i < count; ++i) {
        a[0][0] = a[0][0] * 0x9e3779b1u + w[i];
        b[0][0] = (b[0][0] ^ w[i]) * 0x85ebca77u + 0x27d4eb2fu;
    }
    uint64_t h = 0x9e3779b97f4a7c15ull * (uint64_t)(j + 1);
    for (int u = 0; u < 4; ++u) {
        const vu m = hash32(a[u] ^ hash32(b[u] + (uint32_t)u));
        for (int l = 0; l < LANES; ++l) h = (h ^ m[l]) * 0x100000001b3ull + (h >> 31);
    }
    return h;
}

/* Inside a parallel region: the hash of every pack's source into *total (shared by the
 * region's threads, zero on entry), the packs shared by the threads. */
static void content_hash(const Pack *packs, int64_t n, uint64_t *total) {
    uint64_t mine = 0;
#pragma omp for schedule(dynamic, 1)
    for (int64_t j = 0; j < n; ++j) mine ^= pack_hash(packs + j, j);
#pragma omp atomic
    *total ^= mine;
#pragma omp barrier
}

/* The packed weights' place in the caller's cache (behind its header), NULL where `capacity`
 * is too small for `floats` of them. */
static float *packed_buffer(float *cache, int64_t capacity, int64_t floats) {
    return cache != NULL && capacity >= floats + HEADER_FLOATS ? cache + HEADER_FLOATS : NULL;
}

/* Inside a parallel region: whether the cache's header matches `packs` (then nothing needs
 * packing); `key` (shared by the region's threads, zero on entry) receives the header to write
 * once the packing is done. Every thread returns the same answer. */
static int cache_valid(const float *cache, const Pack *packs, int64_t n, uint64_t key[2]) {
    content_hash(packs, n, &key[1]);
#pragma omp single
    key[0] = pack_signature(packs, n);
    /* (the single's barrier publishes key[0]) */
    const uint64_t *header = (const uint64_t *)cache;
    return header[0] == key[0] && header[1] == key[1];
}

/* Inside a parallel region: the packs run unless the caller's cache already holds them;
 * *reused (shared) says whether it did. */
static void pack_or_reuse(const float *cache, const Pack *packs, int64_t n, uint64_t key[2],
                          int *reused) {
    const int ok = cache_valid(cache, packs, n, key);
    if (!ok) run_packs(packs, n);
#pragma omp master
    *reused = ok;
}

/* After a call that packed into the caller's cache: its header, so the next call can skip. */
static void cache_store(float *cache, const uint64_t key[2]) {
    ((uint64_t *)cache)[0] = key[0];
    ((uint64_t *)cache)[1] = key[1];
}

/* Lays out the packed weights of B's blocks from `at` (NULL: only counts) into W, appends
 * their packs to `packs` (NULL: only counts) and returns the floats they take. */
static int64_t branch_packs(const Branch *B, float *at, Packed *W, Pack *packs, int64_t *n) {
    const int64_t D = B->dim, F = B->ffn, pw = B->proj_width;
    const int64_t sizes[5] = {whole(D * pw, LANES), whole(pw, LANES), whole(D * D, LANES),
                              whole(D * F, LANES), whole(D * F, LANES)};
    int64_t rows[4], used = 0;
    projection_rows(B->mode, D, B->gate_hidden, rows);
    for (int64_t l = 0; l < B->layers; ++l) {
        const Block *K = B->blocks + l;
        float *dst[5];
        for (int m = 0; m < 5; ++m) {
            dst[m] = at != NULL ? at + used : NULL;
            used += sizes[m];
        }
        if (packs == NULL) continue;
        W[l] = (Packed){dst[0], dst[1], dst[2], dst[3], dst[4]};
        /* the projection's layers side by side in [D][P], their biases in [P] */
        for (int64_t j = 0, col = 0; j < 4 && rows[j] > 0; col += rows[j++]) {
            packs[(*n)++] = (Pack){K->proj_w[j], rows[j], D, 0, dst[0] + col, 0, pw};
            packs[(*n)++] = (Pack){K->proj_b[j], 1, rows[j], 0, dst[1] + col, 1, 0};
        }
        packs[(*n)++] = (Pack){K->out_w, D, D, 0, dst[2], 0, 0};
        packs[(*n)++] = (Pack){K->up_w, F, D, 0, dst[3], 0, 0};
        packs[(*n)++] = (Pack){K->down_w, D, F, 0, dst[4], 0, 0};
    }
    return used;
}

/* Floats of packed weights a branch call needs, for the caller's cache (plus its header). */
int64_t mfp_stack_cache_floats(const Branch *B) {
    return branch_packs(B, NULL, NULL, NULL, NULL) + HEADER_FLOATS;
}

/* The branch's summary states [count][D] (the other kinds: every token's state,
 * [count][L][D]) into `out`; `cache` [capacity] the caller's packed-weight cache, at least
 * mfp_stack_cache_floats. Nonzero if a buffer could not be had or the cache is too small. */
int mfp_temporal_branch_forward(const Branch *B, float *out, int threads, float *cache,
                                int64_t capacity) {
    float *packed = packed_buffer(cache, capacity, branch_packs(B, NULL, NULL, NULL, NULL));
    Packed *W = malloc(sizeof(Packed) * (size_t)B->layers);
    Pack *packs = malloc(sizeof(Pack) * (size_t)(PACKS_PER_BLOCK * B->layers));
    int64_t n_packs = 0;
    if (packed == NULL || W == NULL || packs == NULL) {
        free(W);
        free(packs);
        return 1;
    }
    branch_packs(B, packed, W, packs, &n_packs);
    uint64_t key[2] = {0, 0};
    int failed = 0, valid = 0;
#pragma omp parallel num_threads(threads) reduction(| : failed)
    {
        pack_or_reuse(cache, packs, n_packs, key, &valid);
        Scratch S;
        float *buf = scratch(B, &S);
#pragma omp for schedule(static)
        for (int64_t i = 0; i < B->count; ++i) {
            if (buf == NULL) {
                failed = 1;
                continue;
            }
            agent(B, W, &S, i, B->tokens + i * B->t_batch, B->t_row, B->valid + i * B->v_batch,
                  B->v_row, out + i * B->dim * (B->kind != BRANCH ? B->length : 1));
        }
        free(buf);
    }
    if (!valid) cache_store(cache, key);
    free(W);
    free(packs);
    return failed;
}

/* ---- the per-agent encoder: MFPNet.encode_agents in one call ------------------------------
 *
 * Per agent (mfp/model/network.py, frequency.py, trend.py, temporal.py):
 *     filled = the history with each unobserved step replaced by the last earlier observation
 *              (the first observation before it)                     fill_unobserved
 *     e = W_2 ReLU(W_1 filled + b_1) + b_2                [T][C]    HistoryEmbedding
 *     X = DFT e; gates = softmax(W_g |X_norm| + b_g);                MoEFrequencyFilter
 *     e_out = (P_dc + sum_n gates_n P_n) e                [T][C]    (skipped without a filter)
 *     z_p = the points branch on (e_out, observed)        [D]
 *     windows = the steps of each trend window, concatenated [N_p][P C]; valid if any is observed
 *     z_t = the trends branch on (W_4 ReLU(W_3 windows + b_3) + b_4, valid)   [D]
 *     node = W_6 ReLU(W_5 [z_p ; z_t] + b_5) + b_6         [D]       TemporalEncoder.fuse
 * with the branches of `Branch` (kind BRANCH) above. */

typedef struct {
    int64_t count, steps, features, channels, trend, bins, experts, patches, patch_len;
    const float *hist;
    int64_t h_batch, h_row;
    const uint8_t *valid;
    int64_t v_batch;
    const float *embed1_w, *embed1_b, *embed2_w, *embed2_b;  /* [C][F], [C], [C][C], [C] */
    const float *dft;          /* [2 bins][T], NULL without the filter */
    const float *parseval, *ac;  /* [bins] each */
    float filter_eps;
    const float *gate_w, *gate_b;          /* [experts][bins], [experts] */
    const float *mean_proj, *band_proj;    /* [T][T], [experts][T][T] */
    int64_t patch_stride;                  /* window p covers steps p * stride + j, clamped
                                              to the last step (TrendPatcher.window_steps) */
    const float *patch1_w, *patch1_b, *patch2_w, *patch2_b;  /* [D][P C], [D], [D][D], [D] */
    const float *fuse1_w, *fuse1_b, *fuse2_w, *fuse2_b;      /* [D][2D or D], [D], [D][D], [D] */
    const Branch *points, *trends;         /* trends NULL without the trend branch */
} Encoder;

/* The encoder's own packed weights and one thread's buffers (rows padded to 4). */
typedef struct {
    float *embed1, *embed2, *dft, *patch1, *patch2, *fuse1, *fuse2, *zeros;
} EncoderPacked;

typedef struct {
    float *filled, *hidden, *e, *spectrum, *mixing, *e_out, *windows, *patch_hidden, *tokens;
    float *z, *z_hidden;
    uint8_t *window_valid;
} EncoderScratch;

static int64_t encoder_packs(const Encoder *E, float *at, EncoderPacked *P, Pack *packs,
                             int64_t *n) {
    const int64_t C = E->channels, F = E->features, T = E->steps;
    const int64_t D = E->points->dim, PC = E->patch_len * C, Z = E->trend ? 2 * D : D;
    const int64_t rows_dft = whole(2 * E->bins, 4);
    const int64_t sizes[8] = {whole(F * C, LANES), whole(C * C, LANES),
                              E->dft != NULL ? whole(rows_dft * T, LANES) : 0,
                              E->trend ? whole(PC * D, LANES) : 0, E->trend ? whole(D * D, LANES) : 0,
                              whole(Z * D, LANES), whole(D * D, LANES), whole(C > D ? C : D, LANES)};
    float *dst[8];
    int64_t used = 0;
    for (int m = 0; m < 8; ++m) {
        dst[m] = at != NULL ? at + used : NULL;
        used += sizes[m];
    }
    if (packs == NULL) return used;
    *P = (EncoderPacked){dst[0], dst[1], dst[2], dst[3], dst[4], dst[5], dst[6], dst[7]};
    memset(P->zeros, 0, sizeof(float) * (size_t)sizes[7]);
    packs[(*n)++] = (Pack){E->embed1_w, C, F, 0, P->embed1, 0, 0};
    packs[(*n)++] = (Pack){E->embed2_w, C, C, 0, P->embed2, 0, 0};
    if (E->dft != NULL)
        packs[(*n)++] = (Pack){E->dft, 2 * E->bins, T, rows_dft - 2 * E->bins, P->dft, 1, 0};
    if (E->trend) {
        packs[(*n)++] = (Pack){E->patch1_w, D, PC, 0, P->patch1, 0, 0};
        packs[(*n)++] = (Pack){E->patch2_w, D, D, 0, P->patch2, 0, 0};
    }
    packs[(*n)++] = (Pack){E->fuse1_w, D, Z, 0, P->fuse1, 0, 0};
    packs[(*n)++] = (Pack){E->fuse2_w, D, D, 0, P->fuse2, 0, 0};
    return used;
}

static uint8_t *encoder_scratch(const Encoder *E, EncoderScratch *X) {
    const int64_t C = E->channels, T = E->steps, D = E->points->dim;
    const int64_t tr = whole(T, 4), pr = whole(E->patches, 4);
    const int64_t sizes[11] = {tr * E->features, tr * C, tr * C, whole(2 * E->bins, 4) * C,
                               tr * T, tr * C, pr * E->patch_len * C, pr * D, pr * D, 2 * D, D};
    int64_t total = 0;
    for (int m = 0; m < 11; ++m) total += whole(sizes[m], LANES);
    total += whole(E->patches, LANES);  /* the window validity bytes, as floats' room */
    float *buf = aligned_alloc(4 * LANES, sizeof(float) * (size_t)total);
    if (buf == NULL) return NULL;
    memset(buf, 0, sizeof(float) * (size_t)total);
    float **fields[11] = {&X->filled, &X->hidden, &X->e, &X->spectrum, &X->mixing, &X->e_out,
                          &X->windows, &X->patch_hidden, &X->tokens, &X->z, &X->z_hidden};
    int64_t at = 0;
    for (int m = 0; m < 11; ++m) {
        *fields[m] = buf + at;
        at += whole(sizes[m], LANES);
    }
    X->window_valid = (uint8_t *)(buf + at);
    return (uint8_t *)buf;
}

static void encode_agent(const Encoder *E, const EncoderPacked *P, const Packed *Wp,
                         const Packed *Wt, const Scratch *Sp, const Scratch *St,
                         const EncoderScratch *X, int64_t i, float *dst) {
    const int64_t T = E->steps, F = E->features, C = E->channels, D = E->points->dim;
    const int64_t tr = whole(T, 4);
    const float *hist = E->hist + i * E->h_batch;
    const uint8_t *ok = E->valid + i * E->v_batch;
    /* fill_unobserved: the source step of each step */
    int64_t first = 0;
    while (first < T && !ok[first]) ++first;
    if (first == T) first = 0;  /* never observed: step 0 everywhere */
    int64_t last = -1;
    for (int64_t t = 0; t < T; ++t) {
        if (ok[t]) last = t;
        const int64_t src = last > first ? last : first;
        memcpy(X->filled + t * F, hist + src * E->h_row, sizeof(float) * (size_t)F);
    }
    gemm(X->filled, F, tr, F, P->embed1, C, E->embed1_b, C, X->hidden, C, RELU);
    gemm(X->hidden, C, tr, C, P->embed2, C, E->embed2_b, C, X->e, C, PLAIN);
    const float *e_out = X->e;
    if (E->dft != NULL) {  /* the MoE frequency filter */
        const int64_t bins = E->bins;
        gemm(P->dft, T, whole(2 * bins, 4), T, X->e, C, P->zeros, C, X->spectrum, C, PLAIN);
        const float *re = X->spectrum, *im = X->spectrum + bins * C;
        float var[512], magnitude[64], logits[16];  /* C <= 512, bins <= 64, experts <= 16 */
        for (int64_t c = 0; c < C; ++c) var[c] = 0.0f;
        for (int64_t f = 0; f < bins; ++f)
            for (int64_t c = 0; c < C; ++c)
                var[c] += E->parseval[f] * (re[f * C + c] * re[f * C + c] + im[f * C + c] * im[f * C + c]);
        for (int64_t f = 0; f < bins; ++f) {
            float sum = 0.0f;
            for (int64_t c = 0; c < C; ++c) {
                const float power = re[f * C + c] * re[f * C + c] + im[f * C + c] * im[f * C + c];
                sum += sqrtf(power * E->ac[f] / (var[c] + E->filter_eps) + 1e-12f);
            }
            magnitude[f] = sum / (float)C;
        }
        float top = -INFINITY, total = 0.0f;
        for (int64_t n = 0; n < E->experts; ++n) {
            float z = E->gate_b[n];
            for (int64_t f = 0; f < bins; ++f) z += E->gate_w[n * bins + f] * magnitude[f];
            logits[n] = z;
            top = z > top ? z : top;
        }
        for (int64_t n = 0; n < E->experts; ++n) total += logits[n] = expf(logits[n] - top);
        for (int64_t k = 0; k < T * T; ++k) {
            float m = E->mean_proj[k];
            for (int64_t n = 0; n < E->experts; ++n)
                m += logits[n] / total * E->band_proj[n * T * T + k];
            X->mixing[k] = m;
        }
        gemm(X->mixing, T, tr, T, X->e, C, P->zeros, C, X->e_out, C, PLAIN);
        e_out = X->e_out;
    }
    agent(E->points, Wp, Sp, i, e_out, C, ok, 1, X->z);
    int64_t z_width = D;
    if (E->trend) {  /* windows of steps, their MLP, the trends branch */
        const int64_t P_len = E->patch_len, PC = P_len * C, pr = whole(E->patches, 4);
        for (int64_t p = 0; p < E->patches; ++p) {
            uint8_t any = 0;
            for (int64_t j = 0; j < P_len; ++j) {
                const int64_t at = p * E->patch_stride + j, t = at < T - 1 ? at : T - 1;
                memcpy(X->windows + p * PC + j * C, e_out + t * C, sizeof(float) * (size_t)C);
                any |= ok[t];
            }
            X->window_valid[p] = any;
        }
        gemm(X->windows, PC, pr, PC, P->patch1, D, E->patch1_b, D, X->patch_hidden, D, RELU);
        gemm(X->patch_hidden, D, pr, D, P->patch2, D, E->patch2_b, D, X->tokens, D, PLAIN);
        agent(E->trends, Wt, St, i, X->tokens, D, X->window_valid, 1, X->z + D);
        z_width = 2 * D;
    }
    gemm(X->z, z_width, 1, z_width, P->fuse1, D, E->fuse1_b, D, X->z_hidden, D, RELU);
    gemm(X->z_hidden, D, 1, D, P->fuse2, D, E->fuse2_b, D, dst, D, PLAIN);
}

enum { ENCODER_PACKS = 7, HEAD_PACKS = 4 };  /* the most packs of encoder_packs / head_packs */

static float *advance(float *at, int64_t floats) { return at != NULL ? at + floats : NULL; }

static int64_t encoder_layers(const Encoder *E) {
    return E->points->layers + (E->trends != NULL ? E->trends->layers : 0);
}

/* Lays out every packed weight of an encoder call from `at` (NULL: only counts): the points
 * branch's blocks into W, the trends branch's after them, the encoder's own into P; appends
 * their packs to `packs` (NULL: only counts). Returns the floats they take. */
static int64_t encoder_layout(const Encoder *E, float *at, Packed *W, EncoderPacked *P,
                              Pack *packs, int64_t *n) {
    const Branch *Bp = E->points, *Bt = E->trends;
    int64_t used = branch_packs(Bp, at, W, packs, n);
    if (Bt != NULL)
        used += branch_packs(Bt, advance(at, used), W != NULL ? W + Bp->layers : NULL, packs, n);
    return used + encoder_packs(E, advance(at, used), P, packs, n);
}

/* One thread's buffers for encode_agent; `ready` is 0 where one could not be had. */
typedef struct {
    Scratch points, trends;
    EncoderScratch X;
    float *bp, *bt;
    uint8_t *bx;
    int ready;
} EncoderThread;

static void encoder_thread(const Encoder *E, EncoderThread *T) {
    T->bp = scratch(E->points, &T->points);
    T->bt = E->trends != NULL ? scratch(E->trends, &T->trends) : NULL;
    T->bx = encoder_scratch(E, &T->X);
    T->ready = T->bp != NULL && T->bx != NULL && (E->trends == NULL || T->bt != NULL);
}

static void encoder_thread_free(EncoderThread *T) {
    free(T->bp);
    free(T->bt);
    free(T->bx);
}

/* Floats of the caller's cache for an encoder call (its packed weights and the header). */
int64_t mfp_encoder_cache_floats(const Encoder *E) {
    return encoder_layout(E, NULL, NULL, NULL, NULL, NULL) + HEADER_FLOATS;
}

/* Every agent's temporal node [count][D] into `out`; `cache` [capacity] the caller's
 * packed-weight cache, at least mfp_encoder_cache_floats. Nonzero if a buffer could not be had
 * or the cache is too small. */
int mfp_encode_agents(const Encoder *E, float *out, int threads, float *cache,
                      int64_t capacity) {
    const int64_t layers = encoder_layers(E);
    float *packed = packed_buffer(cache, capacity,
                                  encoder_layout(E, NULL, NULL, NULL, NULL, NULL));
    Packed *W = malloc(sizeof(Packed) * (size_t)layers);
    Pack *packs = malloc(sizeof(Pack) * (size_t)(PACKS_PER_BLOCK * layers + ENCODER_PACKS));
    if (packed == NULL || W == NULL || packs == NULL) {
        free(W);
        free(packs);
        return 1;
    }
    int64_t n_packs = 0;
    EncoderPacked P;
    encoder_layout(E, packed, W, &P, packs, &n_packs);
    uint64_t key[2] = {0, 0};
    int failed = 0, valid = 0;
#pragma omp parallel num_threads(threads) reduction(| : failed)
    {
        pack_or_reuse(cache, packs, n_packs, key, &valid);
        EncoderThread enc;
        encoder_thread(E, &enc);
#pragma omp for schedule(static)
        for (int64_t i = 0; i < E->count; ++i) {
            if (!enc.ready) {
                failed = 1;
                continue;
            }
            encode_agent(E, &P, W, W + E->points->layers, &enc.points, &enc.trends, &enc.X, i,
                         out + i * E->points->dim);
        }
        encoder_thread_free(&enc);
    }
    if (!valid) cache_store(cache, key);
    free(W);
    free(packs);
    return failed;
}

/* ---- the whole network: MFPNet.forward in one call ---------------------------------------
 *
 * Per batch (mfp/model/network.py, spatial.py, decoder.py), after the encoder above:
 *     nodes = encode_agents(...) + type_embed[agent_type]; nodes[b][0] += target_embed
 *     states = the social stack on (nodes, agent_mask)                          [B][A][D]
 *     q = queries + states[b][0]; E_a = the mode-query stack on (q, states)     [B][K][D]
 *     traj, vel, logits = the head's three MLPs (Linear -> ReLU -> Linear) of E_a
 *     traj += the shared offset MLP of states[b][0] (where the network has one)
 *     with the constant-velocity anchor v (the target's mean velocity feature over its last
 *     cv_window observed steps): traj, vel *= |v| + floor (where offsets are per m/s);
 *     traj += horizon v; vel += v
 * The head's first layers run as GEMMs on the packed weights; the second layers (widths 2 T_f
 * and 1, not whole vectors) as one dot product per output over PyTorch's own [out][in] rows. */

/* The network's weights and settings (native._TrunkPlan builds it once per set of weights;
 * a call never writes it, so concurrent calls can share it). */
typedef struct {
    const Encoder *encoder;            /* its batch fields (count, steps, hist, ...) unused */
    const Branch *social, *modes;      /* counts, lengths and context: set by the call */
    int64_t scenes, agents;            /* (set by the call) */
    int64_t num_modes, t_f, types;
    const int64_t *agent_type;         /* (set by the call) [B][A] */
    const uint8_t *agent_mask;         /* (set by the call) [B][A] */
    const float *hist;                 /* (set by the call) [B][A][T][F] as given */
    const uint8_t *hist_mask;          /* (set by the call) [B][A][T] */
    const float *type_embed, *target_embed, *queries, *horizon;  /* [types][D], [D], [K][D], [T_f] */
    const float *head1_w[3], *head1_b[3];  /* traj, vel, score first layers: [D][D], [D] */
    const float *head2_w[3], *head2_b[3];  /* second layers: [2 T_f][D] twice, [1][D] */
    const float *offset1_w, *offset1_b, *offset2_w, *offset2_b;  /* NULL: no shared offset */
    int64_t cv_window;                 /* 0: no constant-velocity anchor */
    int32_t speed_scaled;              /* offsets per m/s of the anchor's speed plus ... */
    float speed_floor;                 /* ... this floor */
} Trunk;

/* One call's batch: B scenes of A agents, T steps of F features. `feats` is what the
 * embedding reads, `hist` the raw history the anchor's velocity comes from (the same tensor
 * without input scaling); all contiguous. */
typedef struct {
    int64_t scenes, agents, steps, features;
    const float *feats, *hist;
    const uint8_t *hist_mask, *agent_mask;
    const int64_t *agent_type;
} TrunkBatch;

/* The call's own copies of the network's structures with the batch's fields set (the mode
 * stack's context, the social states, is set once they have a buffer). */
typedef struct {
    Trunk trunk;
    Encoder encoder;
    Branch points, social, modes;
} TrunkCall;

static void trunk_call(const Trunk *net, const TrunkBatch *in, TrunkCall *call) {
    call->points = *net->encoder->points;
    call->points.length = in->steps;
    call->encoder = *net->encoder;
    Encoder *E = &call->encoder;
    E->points = &call->points;
    E->count = in->scenes * in->agents;
    E->steps = in->steps;
    E->features = in->features;
    E->hist = in->feats;
    E->h_batch = in->steps * in->features;
    E->h_row = in->features;
    E->valid = in->hist_mask;
    E->v_batch = in->steps;
    call->trunk = *net;
    Trunk *T = &call->trunk;
    T->encoder = E;
    T->scenes = in->scenes;
    T->agents = in->agents;
    T->agent_type = in->agent_type;
    T->agent_mask = in->agent_mask;
    T->hist = in->hist;
    T->hist_mask = in->hist_mask;
    const int64_t D = call->points.dim;
    call->social = *net->social;
    call->social.count = in->scenes;
    call->social.length = in->agents;
    call->social.context = NULL;
    call->social.context_len = 0;
    call->modes = *net->modes;
    call->modes.count = in->scenes;
    call->modes.length = net->num_modes;
    call->modes.context = NULL;
    call->modes.c_batch = in->agents * D;
    call->modes.c_row = D;
    call->modes.context_len = in->agents;
}

/* y[o] = b[o] + sum_c x[c] w[o][c] for o < outs (w PyTorch's [out][in], in a multiple of 16) */
static void row_dots(const float *x, const float *w, const float *b, int64_t outs, int64_t in,
                     float *y) {
    for (int64_t o = 0; o < outs; ++o) {
        const float *row = w + o * in;
        vf acc = {0};
        for (int64_t c = 0; c < in; c += LANES)
            acc += *(const vf_unaligned *)(x + c) * *(const vf_unaligned *)(row + c);
        y[o] = b[o] + lane_sum(acc);
    }
}

/* The head's (and the shared offset's) first layers packed [D][D]: traj, vel, score, offset. */
static int64_t head_packs(const Trunk *T, int64_t D, float *at, float **dst, Pack *packs,
                          int64_t *n) {
    const int64_t size = whole(D * D, LANES), count = T->offset1_w != NULL ? 4 : 3;
    if (packs == NULL) return count * size;
    for (int64_t j = 0; j < count; ++j) {
        dst[j] = at + j * size;
        packs[(*n)++] = (Pack){j < 3 ? T->head1_w[j] : T->offset1_w, D, D, 0, dst[j], 0, 0};
    }
    return count * size;
}

/* One scene's decoder: E_a [K][D] (rows padded to 4, zero) -> its traj, vel [K][T_f][2] and
 * logits [K], then the shared offset and the anchor. `hidden` [3][Kp][D], `offset` [D + 2 T_f]
 * scratch; `state0` the target's social state. */
static void decode_scene(const Trunk *T, float *const *head_w, const float *ea, int64_t kp,
                         int64_t D, const float *state0, float *hidden, float *offset,
                         int64_t b, float *traj, float *vel, float *logits) {
    const int64_t K = T->num_modes, W = 2 * T->t_f, rows = K == 1 ? 1 : kp;
    float *outs[3] = {traj + b * K * W, vel + b * K * W, logits + b * K};
    const int64_t widths[3] = {W, W, 1};
    for (int j = 0; j < 3; ++j) {
        float *h = hidden + j * kp * D;
        gemm(ea, D, rows, D, head_w[j], D, T->head1_b[j], D, h, D, RELU);
        for (int64_t k = 0; k < K; ++k)
            row_dots(h + k * D, T->head2_w[j], T->head2_b[j], widths[j], D,
                     outs[j] + k * widths[j]);
    }
    float *tr = outs[0], *ve = outs[1];
    if (T->offset1_w != NULL) {  /* one offset for every mode, from the target's state */
        float *h = offset, *off = offset + D;
        gemm(state0, D, 1, D, head_w[3], D, T->offset1_b, D, h, D, RELU);
        row_dots(h, T->offset2_w, T->offset2_b, W, D, off);
        for (int64_t k = 0; k < K; ++k)
            for (int64_t o = 0; o < W; ++o) tr[k * W + o] += off[o];
    }
    if (T->cv_window <= 0) return;
    /* recent_velocity (baselines.py): the target's velocity feature over its last w steps */
    const Encoder *E = T->encoder;
    const int64_t steps = E->steps, F = E->features;
    const int64_t w = T->cv_window < steps ? T->cv_window : steps;
    const float *h0 = T->hist + b * T->agents * steps * F;
    const uint8_t *m0 = T->hist_mask + b * T->agents * steps;
    float vx = 0.0f, vy = 0.0f, seen = 0.0f;
    for (int64_t t = steps - w; t < steps; ++t) {
        const float m = m0[t] ? 1.0f : 0.0f;
        vx += h0[t * F + 2] * m;
        vy += h0[t * F + 3] * m;
        seen += m;
    }
    seen = seen > 1.0f ? seen : 1.0f;
    vx /= seen;
    vy /= seen;
    if (T->speed_scaled) {
        const float speed = sqrtf(vx * vx + vy * vy) + T->speed_floor;
        for (int64_t o = 0; o < K * W; ++o) {
            tr[o] *= speed;
            ve[o] *= speed;
        }
    }
    for (int64_t k = 0; k < K; ++k)
        for (int64_t t = 0; t < T->t_f; ++t) {
            const int64_t o = k * W + 2 * t;
            tr[o] += T->horizon[t] * vx;
            tr[o + 1] += T->horizon[t] * vy;
            ve[o] += vx;
            ve[o + 1] += vy;
        }
}

/* Lays out every packed weight of a trunk call from `at` (NULL: only counts): the encoder's
 * (`encoder_layout`, its blocks first in W), the social stack's, the mode stack's blocks after
 * them in W, the head's first layers into `head_w`; appends the packs (NULL: only counts).
 * Returns the floats they take. */
static int64_t trunk_layout(const TrunkCall *C, float *at, Packed *W, EncoderPacked *P,
                            float **head_w, Pack *packs, int64_t *n) {
    const int64_t enc = encoder_layers(&C->encoder);
    int64_t used = encoder_layout(&C->encoder, at, W, P, packs, n);
    used += branch_packs(&C->social, advance(at, used), W != NULL ? W + enc : NULL, packs, n);
    used += branch_packs(&C->modes, advance(at, used),
                         W != NULL ? W + enc + C->social.layers : NULL, packs, n);
    return used + head_packs(&C->trunk, C->points.dim, advance(at, used), head_w, packs, n);
}

/* Floats of the caller's cache for a trunk call on this batch's T and F (every packed weight
 * and the header). */
int64_t mfp_trunk_cache_floats(const Trunk *net, const TrunkBatch *in) {
    TrunkCall call;
    trunk_call(net, in, &call);
    return trunk_layout(&call, NULL, NULL, NULL, NULL, NULL, NULL) + HEADER_FLOATS;
}

/* MFPNet.forward for the batch: traj, vel [B][K][T_f][2] and logits [B][K] into the outputs;
 * `cache` [capacity] the caller's packed-weight cache, at least mfp_trunk_cache_floats.
 * 1 if a buffer could not be had or the cache is too small, 2 if an agent type is outside
 * [0, types). */
int mfp_trunk_forward(const Trunk *net, const TrunkBatch *in, float *traj, float *vel,
                      float *logits, int threads, float *cache, int64_t capacity) {
    TrunkCall call;
    trunk_call(net, in, &call);
    const Trunk *T = &call.trunk;
    const Encoder *E = &call.encoder;
    const Branch *social = &call.social, *modes = &call.modes;
    const int64_t D = call.points.dim, A = T->agents, K = T->num_modes, n = T->scenes * A;
    for (int64_t i = 0; i < n; ++i)
        if (T->agent_type[i] < 0 || T->agent_type[i] >= T->types) return 2;
    if (n == 0) return 0;  /* an empty batch: empty outputs (and no zero-size allocation) */
    float *nodes = aligned_alloc(4 * LANES, sizeof(float) * (size_t)whole(2 * n * D, LANES));
    float *states = nodes != NULL ? nodes + n * D : NULL;
    call.modes.context = states;
    float *packed = packed_buffer(cache, capacity,
                                  trunk_layout(&call, NULL, NULL, NULL, NULL, NULL, NULL));
    const int64_t layers = encoder_layers(E) + social->layers + modes->layers;
    Packed *W = malloc(sizeof(Packed) * (size_t)layers);
    Pack *packs = malloc(sizeof(Pack) * (size_t)(PACKS_PER_BLOCK * layers + ENCODER_PACKS
                                                 + HEAD_PACKS));
    if (nodes == NULL || packed == NULL || W == NULL || packs == NULL) {
        free(nodes);
        free(W);
        free(packs);
        return 1;
    }
    Packed *Wp = W, *Wt = W + E->points->layers, *Ws = W + encoder_layers(E);
    Packed *Wm = Ws + social->layers;
    int64_t n_packs = 0;
    EncoderPacked P;
    float *head_w[4] = {NULL, NULL, NULL, NULL};
    trunk_layout(&call, packed, W, &P, head_w, packs, &n_packs);
    uint64_t key[2] = {0, 0};
    int failed = 0, valid = 0;
    const int64_t kp = whole(K, 4), W2 = 2 * T->t_f;
#pragma omp parallel num_threads(threads) reduction(| : failed)
    {
        pack_or_reuse(cache, packs, n_packs, key, &valid);
        EncoderThread enc;
        encoder_thread(E, &enc);
        Scratch Ss, Sm;
        float *bs = scratch(social, &Ss), *bm = scratch(modes, &Sm);
        /* per thread: the mode queries, E_a (rows padded, zero), the head's hidden layers and
         * the shared offset's */
        float *dec = calloc((size_t)((2 + 3) * kp * D + D + W2 + 16), sizeof(float));
        const int ready = enc.ready && bs != NULL && bm != NULL && dec != NULL;
        if (!ready) failed = 1;  /* its share of every loop is skipped; the call fails */
#pragma omp for schedule(static)
        for (int64_t i = 0; i < n; ++i) {
            if (!ready) continue;
            float *node = nodes + i * D;
            encode_agent(E, &P, Wp, Wt, &enc.points, &enc.trends, &enc.X, i, node);
            const float *type = T->type_embed + T->agent_type[i] * D;
            for (int64_t c = 0; c < D; ++c) node[c] += type[c];
            if (i % A == 0)
                for (int64_t c = 0; c < D; ++c) node[c] += T->target_embed[c];
        }
#pragma omp for schedule(static)
        for (int64_t b = 0; b < T->scenes; ++b) {
            if (!ready) continue;
            agent(social, Ws, &Ss, b, nodes + b * A * D, D, T->agent_mask + b * A, 1,
                  states + b * A * D);
        }
#pragma omp for schedule(static)
        for (int64_t b = 0; b < T->scenes; ++b) {
            if (!ready) continue;
            float *q = dec, *ea = dec + kp * D, *hidden = dec + 2 * kp * D;
            const float *state0 = states + b * A * D;
            for (int64_t k = 0; k < K; ++k)
                for (int64_t c = 0; c < D; ++c) q[k * D + c] = T->queries[k * D + c] + state0[c];
            agent(modes, Wm, &Sm, b, q, D, T->agent_mask + b * A, 1, ea);
            decode_scene(T, head_w, ea, kp, D, state0, hidden, hidden + 3 * kp * D, b, traj, vel,
                         logits);
        }
        encoder_thread_free(&enc);
        free(bs);
        free(bm);
        free(dec);
    }
    if (!valid) cache_store(cache, key);
    free(nodes);
    free(W);
    free(packs);
    return failed;
}
