/* Attention along epipolar lines with STTR's relative position terms, fused in one pass.
 *
 * For one line b and head h, with query i, key j and table row m = W - 1 - i + j:
 *
 *     logit[i, j] = sum_c q[i, c] * (k[j, c] + k_r[m, c]) + k[j, c] * q_r[m, c]
 *     out[i, :]   = softmax_j(logit[i, :]) @ v
 *
 * (paper Eq. 1; q arrives scaled, q_r too). With the key features and both tables stored
 * channel-major, every term is a contiguous run over j, so one loop over the channels builds a
 * row of logits in registers: no heads x W x W bias is written, read back and added the way
 * torch's operators need it, and the row stays in L1 for the softmax and the value product.
 *
 * Plain C with GCC vector extensions and OpenMP, compiled at first use in two widths
 * (endostereo/sttr/kernel_build.py): VL = 8 lanes for AVX2 + FMA and, where the CPU has it,
 * VL = 16 for AVX-512 (which also uses a GCC builtin for valignd; where the compiler lacks it, the
 * 8-lane build runs). No libc: buffers come from the caller.
 */

typedef long long i64;
typedef float v8 __attribute__((vector_size(32)));
typedef float v8u __attribute__((vector_size(32), aligned(4)));

/* VL: float lanes of the forward pass's vectors, 8 (AVX2) or 16 (AVX-512); kernel_build.py
 * builds one library per width. The forward kernels below run on vf (VL lanes), the backward
 * on v8. Keys are taken KB at a time (two vectors at 8 lanes, for two independent sums per
 * query; one at 16, whose blocks of 16 queries fill the registers), and rows of logits are
 * padded to a multiple of KB. */
#ifndef VL
#define VL 8
#endif
#if VL == 16
#define KB VL
#else
#define KB (2 * VL)
#endif
typedef float vf __attribute__((vector_size(4 * VL)));
typedef float vfu __attribute__((vector_size(4 * VL), aligned(4)));
typedef int vfi __attribute__((vector_size(4 * VL)));
static inline i64 padded_width(i64 W) { return (W + KB - 1) & ~(i64)(KB - 1); }

/* QB: queries per block (the key run is loaded once for all of them); kernel_build.py passes
 * it per build (-DQB=N, WIDTHS) and sizes the scratch with the same number. */
#ifndef QB
#error "build with -DQB=N (kernel_build.py, WIDTHS)"
#endif

static inline v8 splat(float x) { return (v8){x, x, x, x, x, x, x, x}; }
static inline v8 loadu(const float *p) { return *(const v8u *)p; }
static inline void storeu(float *p, v8 x) { *(v8u *)p = x; }
static inline vf splatf(float x) { return __builtin_shuffle((vf){x}, (vfi){0}); }
static inline vf loadf(const float *p) { return *(const vfu *)p; }
static inline void storef(float *p, vf x) { *(vfu *)p = x; }
/* mask ? a : b, lane by lane (C has no vector ?:) */
static inline vf selectf(vfi mask, vf a, vf b) { return (vf)((mask & (vfi)a) | (~mask & (vfi)b)); }

/* exp(x) for x <= 0 (softmax arguments), relative error below 2e-7: x = n ln2 + r with
 * |r| <= ln2 / 2, a degree-6 polynomial for exp(r), times 2^n. The 16-lane build rounds and
 * scales with one AVX-512 instruction each (vrndscaleps, vscalefps); the 8-lane one clamps at
 * -87, rounds by conversion and puts n into the exponent bits. */
static inline vf exp_nonpositive(vf x) {
#if VL == 16
    vf n = (vf)__builtin_ia32_rndscaleps_mask(x * splatf(1.44269504088896341f), 0, splatf(0.0f), (unsigned short)0xffff, 4);
#else
    const vf lo = splatf(-87.0f);
    x = selectf(x < lo, lo, x);
    vf n = x * splatf(1.44269504088896341f);
    n = __builtin_convertvector(__builtin_convertvector(n + selectf(n < splatf(0.0f), splatf(-0.5f), splatf(0.5f)), vfi), vf);
#endif
    vf r = x - n * splatf(0.693359375f) - n * splatf(-2.12194440e-4f);
    vf p = splatf(1.9875691500e-4f);
    p = p * r + splatf(1.3981999507e-3f);
    p = p * r + splatf(8.3334519073e-3f);
    p = p * r + splatf(4.1665795894e-2f);
    p = p * r + splatf(1.6666665459e-1f);
    p = p * r + splatf(5.0000001201e-1f);
    p = p * r * r + r + splatf(1.0f);
#if VL == 16
    return (vf)__builtin_ia32_scalefps512_mask(p, n, splatf(0.0f), (unsigned short)0xffff, 4);
#else
    vfi bits = (__builtin_convertvector(n, vfi) + 127) << 23;
    vf scale;
    __builtin_memcpy(&scale, &bits, sizeof(scale));
    return p * scale;
#endif
}

static inline float hmax(vf x) {
    float m = x[0];
    for (int t = 1; t < VL; t++) m = x[t] > m ? x[t] : m;
    return m;
}

static inline float hsum(v8 x) {
    return ((x[0] + x[4]) + (x[1] + x[5])) + ((x[2] + x[6]) + (x[3] + x[7]));
}

static inline float hsumf(vf x) {
    v8 h;
    for (int t = 0; t < 8; t++) h[t] = VL == 8 ? x[t] : x[t] + x[(t + 8) % VL];
    return hsum(h);
}

/* Each channel's table rows start table_front(W) floats into its run of T (a multiple of 16
 * floats; channel_major_table pads with zeros): 16 to 31 zeros, so that a block's last queries
 * may read up to QB - 1 rows before row 0, and row W - 1 (query 0's first key) sits at 15 mod 16.
 * The 16-lane build's blocks of 16 queries then all start their table runs at 15 mod 16. */
static inline i64 table_front(i64 W) { return 16 + ((16 - W) & 15); }
#if QB > 16
#error "QB must not exceed the table's 16 leading zeros"
#endif

/* Logits a of the QB queries at keys j ... j+VL-1 into their rows, keys past W (vector padding)
 * as -inf (probability 0), and into the rows' maxima. */
static inline void store_run(vf *a, i64 j, i64 W, i64 Wp, float *dst, vf *mx) {
    vfi lane;
    for (int t = 0; t < VL; t++) lane[t] = t;
    const vfi valid = (lane + (int)j) < (int)W;
    for (int t = 0; t < QB; t++) {
        a[t] = selectf(valid, a[t], splatf(-__builtin_inff()));
        mx[t] = selectf(a[t] > mx[t], a[t], mx[t]);
        storef(dst + t * Wp + j, a[t]);
    }
}

#if VL == 16
#if QB != 16
#error "the 16-lane build takes blocks of 16 queries"
#endif
/* lanes s ... s+15 of the 32 floats lo, hi: one valignd (s a constant; GCC writes a generic
 * shuffle as vpermt2ps, which needs an index register per shift and measured slower) */
#define SHIFTED(lo, hi, s) \
    ((vf)__builtin_ia32_alignd512_mask((vfi)(hi), (vfi)(lo), (s), (vfi){0}, (unsigned short)0xffff))
#endif

/* Logits of the QB queries i0 ... i0+QB-1 of one line and head against all keys (paper Eq. 1),
 * row t written to dst + t * Wp (Wp floats; keys past W get -inf) and its maximum to mx[t].
 *   qb: the block's queries, channel-major (d x QB, qb[c * QB + t]), scaled, zero past W;
 *   kt: d x Wp keys, channel-major, zero past W; k_r_t, q_r_t: this head's d x T tables.
 * Query t reads the table rows W - 1 - (i0 + t) + j, one row before query t - 1's: the same
 * run less t, and every key vector serves the QB queries.
 * The 16-lane build's blocks of 16 queries start their runs at 15 mod 16 (table_front): query
 * t's runs start 15 - t into an aligned vector, so each channel loads two aligned vectors of
 * each table for all 16 queries and shifts them in registers, instead of 32 loads that
 * straddle cache lines. */
static inline void logit_rows(const float *qb, i64 i0, const float *kt, const float *k_r_t,
                              const float *q_r_t, i64 W, i64 Wp, i64 d, i64 T, float *dst, vf *mx) {
    const i64 start = table_front(W) + (W - 1 - i0);
    for (int t = 0; t < QB; t++) mx[t] = splatf(-__builtin_inff());
#if VL == 16
    const float *kr0 = k_r_t + start - 15, *qr0 = q_r_t + start - 15; /* 64-byte aligned */
    for (i64 j = 0; j < Wp; j += KB) {
        vf a[QB]; /* logits at keys j ... j+15 */
        for (int t = 0; t < QB; t++) a[t] = splatf(0.0f);
        for (i64 c = 0; c < d; c++) {
            const vf k0 = loadf(kt + c * Wp + j);
            const float *kr = kr0 + c * T + j, *qr = qr0 + c * T + j;
            const vf r0 = loadf(kr), r1 = loadf(kr + VL), s0 = loadf(qr), s1 = loadf(qr + VL);
#pragma GCC unroll 16
            for (int t = 0; t < QB; t++) {
                const vf qq = splatf(qb[c * QB + t]);
                /* two multiply-adds (a + x*y + z*w would round x*y + z*w first) */
                a[t] += qq * (k0 + SHIFTED(r0, r1, 15 - t));
                a[t] += k0 * SHIFTED(s0, s1, 15 - t);
            }
        }
        store_run(a, j, W, Wp, dst, mx);
    }
#else
    const float *kr0 = k_r_t + start, *qr0 = q_r_t + start;
    for (i64 j = 0; j < Wp; j += KB) {
        vf a[QB], b[QB]; /* logits at keys j ... j+VL-1 and j+VL ... j+KB-1 */
        for (int t = 0; t < QB; t++) a[t] = b[t] = splatf(0.0f);
        for (i64 c = 0; c < d; c++) {
            const vf k0 = loadf(kt + c * Wp + j), k1 = loadf(kt + c * Wp + j + VL);
            const float *kr = kr0 + c * T + j, *qr = qr0 + c * T + j, *qc = qb + c * QB;
#pragma GCC unroll 16
            for (int t = 0; t < QB; t++) {
                const vf qq = splatf(qc[t]);
                a[t] += qq * (k0 + loadf(kr - t));
                a[t] += k0 * loadf(qr - t);
                b[t] += qq * (k1 + loadf(kr - t + VL));
                b[t] += k1 * loadf(qr - t + VL);
            }
        }
        store_run(a, j, W, Wp, dst, mx);
        store_run(b, j + VL, W, Wp, dst, mx);
    }
#endif
}

/* The block of queries i0 ... i0+QB-1 (rows qs floats apart) channel-major into qb (d x QB),
 * times scale, zero past W (those rows' logits are computed and never used); returns how many
 * are real. */
static inline int query_block(const float *qh, i64 qs, float scale, i64 i0, i64 W, i64 d, float *qb) {
    const int nq = W - i0 < QB ? (int)(W - i0) : QB;
    for (i64 c = 0; c < d; c++)
        for (int t = 0; t < QB; t++) qb[c * QB + t] = t < nq ? qh[(i0 + t) * qs + c] * scale : 0.0f;
    return nq;
}

#if VL == 16
/* The 16 x 16 block of rows src + r * ss (16 floats each) into rows dst + c * ds: four rounds of
 * two-source shuffles (elements, pairs, 128-bit and 256-bit blocks), after which row i holds
 * column (i with bits 0 and 1 swapped). */
static inline void transpose16(const float *src, i64 ss, float *dst, i64 ds) {
    vf r[16], t[16];
    for (int i = 0; i < 16; i++) r[i] = loadf(src + i * ss);
    for (int i = 0; i < 16; i += 2) {
        t[i] = __builtin_shuffle(r[i], r[i + 1], (vfi){0, 16, 1, 17, 4, 20, 5, 21, 8, 24, 9, 25, 12, 28, 13, 29});
        t[i + 1] = __builtin_shuffle(r[i], r[i + 1], (vfi){2, 18, 3, 19, 6, 22, 7, 23, 10, 26, 11, 27, 14, 30, 15, 31});
    }
    for (int i = 0; i < 16; i += 4)
        for (int k = 0; k < 2; k++) {
            r[i + k] = __builtin_shuffle(t[i + k], t[i + k + 2], (vfi){0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24, 25, 12, 13, 28, 29});
            r[i + k + 2] = __builtin_shuffle(t[i + k], t[i + k + 2], (vfi){2, 3, 18, 19, 6, 7, 22, 23, 10, 11, 26, 27, 14, 15, 30, 31});
        }
    for (int i = 0; i < 16; i += 8)
        for (int k = 0; k < 4; k++) {
            t[i + k] = __builtin_shuffle(r[i + k], r[i + k + 4], (vfi){0, 1, 2, 3, 16, 17, 18, 19, 8, 9, 10, 11, 24, 25, 26, 27});
            t[i + k + 4] = __builtin_shuffle(r[i + k], r[i + k + 4], (vfi){4, 5, 6, 7, 20, 21, 22, 23, 12, 13, 14, 15, 28, 29, 30, 31});
        }
    for (int k = 0; k < 8; k++) {
        r[k] = __builtin_shuffle(t[k], t[k + 8], (vfi){0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23});
        r[k + 8] = __builtin_shuffle(t[k], t[k + 8], (vfi){8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31});
    }
    for (int i = 0; i < 16; i++) storef(dst + ((i & ~3) | ((i & 1) << 1) | ((i & 2) >> 1)) * ds, r[i]);
}
#endif

/* n rows of d channels (row stride rs floats) channel-major into dst: d rows of Wp floats, zero
 * past n. The 16-lane build moves whole 16 x 16 blocks in registers. */
static inline void channel_major(const float *rows, i64 rs, i64 n, i64 d, i64 Wp, float *dst) {
    i64 done = 0;
#if VL == 16
    done = n & ~(i64)15;
    for (i64 c0 = 0; c0 < d; c0 += 16)
        for (i64 j0 = 0; j0 < done; j0 += 16) transpose16(rows + j0 * rs + c0, rs, dst + c0 * Wp + j0, Wp);
#endif
    for (i64 c = 0; c < d; c++) {
        for (i64 j = done; j < n; j++) dst[c * Wp + j] = rows[j * rs + c];
        for (i64 j = n; j < Wp; j++) dst[c * Wp + j] = 0.0f;
    }
}

/* row[j] <- exp(row[j] - max) in place (0 where row[j] is -inf, the padding), max = hmax(mx);
 * returns 1 / sum_j row[j]: the softmax of the row is row * that. Wp: a multiple of KB. */
static inline float exp_row(float *row, i64 Wp, vf mx) {
    const float neg_inf = -__builtin_inff();
    const vf m = splatf(hmax(mx));
    vf s = splatf(0.0f);
    for (i64 j = 0; j < Wp; j += VL) {
        const vf x = loadf(row + j);
        const vf e = selectf(x == splatf(neg_inf), splatf(0.0f), exp_nonpositive(x - m));
        storef(row + j, e);
        s += e;
    }
    return 1.0f / hsumf(s);
}

/* Work items [item_begin, item_end) of heads x lines, item = head * lines + line: consecutive items
 * read the same head's two tables, which stay in cache.
 *
 *   q, k, v: lines x W positions of E channels (E = heads * d; head h owns channels h*d ...
 *       h*d+d-1), position rows qs (q) and ks (k, v) floats apart: q, k and v may be column
 *       blocks of one projection. q is multiplied by scale.
 *   out: lines x W x E, row-major.
 *   k_r_t, q_r_t: heads x d x T channel-major tables, T a multiple of 16: per channel
 *       table_front(W) zeros, the 2W - 1 rows, zeros up to T >= table_front(W) + W + Wp + 32
 *       (vector loads of the last key block read past row 2W - 2; those logits are masked), the
 *       tables 64-byte aligned.
 *   scratch: d * Wp + W * d + QB * Wp + d * QB floats, Wp = padded_width(W).
 * d: a multiple of VL.
 */
static void attend(const float *q, const float *k, const float *v, const float *k_r_t,
                   const float *q_r_t, float *out, i64 W, i64 E, i64 heads, i64 lines, i64 T,
                   i64 qs, i64 ks, float scale, i64 item_begin, i64 item_end, float *scratch) {
    const i64 d = E / heads;
    const i64 Wp = padded_width(W);
    float *kt = scratch;             /* d x Wp: this line's keys of this head, channel-major */
    float *vh = kt + d * Wp;         /* W x d: its values, contiguous (the rows of v are ks apart) */
    float *rows = vh + W * d;        /* QB x Wp logits, then unnormalised probabilities */
    float *qb = rows + QB * Wp;      /* d x QB: the block's queries, channel-major */

    for (i64 item = item_begin; item < item_end; item++) {
        const i64 h = item / lines, line = item % lines;
        const float *qh = q + line * W * qs + h * d;
        const float *kh = k + line * W * ks + h * d;
        const float *vl = v + line * W * ks + h * d;
        float *oh = out + line * W * E + h * d;
        channel_major(kh, ks, W, d, Wp, kt);
        for (i64 j = 0; j < W; j++)
            for (i64 c = 0; c < d; c++) vh[j * d + c] = vl[j * ks + c];

        /* Blocks of QB consecutive queries: their table runs start one row apart, so the QB
         * share the cache lines they read, and each key run serves all of them. */
        for (i64 i0 = 0; i0 < W; i0 += QB) {
            const int nq = query_block(qh, qs, scale, i0, W, d, qb);
            vf mx[QB];
            logit_rows(qb, i0, kt, k_r_t + h * d * T, q_r_t + h * d * T, W, Wp, d, T, rows, mx);
            float inv[QB];
            for (int t = 0; t < QB; t++) inv[t] = exp_row(rows + t * Wp, Wp, mx[t]);
            /* out[i, c0 ... c0+VL-1] = sum_j p[i, j] v[j, c0 ... c0+VL-1] for the QB queries at
             * once: each value run is loaded once for all of them. The 8-lane build keeps two
             * sums per query (even and odd keys) to have 8 independent ones in flight. */
            for (i64 c0 = 0; c0 < d; c0 += VL) {
                vf a[QB], b[QB];
                for (int t = 0; t < QB; t++) a[t] = b[t] = splatf(0.0f);
                i64 j = 0;
#if VL == 16
                for (; j < W; j++) {
                    const vf v0 = loadf(vh + j * d + c0);
                    for (int t = 0; t < QB; t++) a[t] += splatf(rows[t * Wp + j]) * v0;
                }
#else
                for (; j + 1 < W; j += 2) {
                    const vf v0 = loadf(vh + j * d + c0), v1 = loadf(vh + (j + 1) * d + c0);
                    for (int t = 0; t < QB; t++) {
                        a[t] += splatf(rows[t * Wp + j]) * v0;
                        b[t] += splatf(rows[t * Wp + j + 1]) * v1;
                    }
                }
                if (j < W) {
                    const vf v0 = loadf(vh + j * d + c0);
                    for (int t = 0; t < QB; t++) a[t] += splatf(rows[t * Wp + j]) * v0;
                }
#endif
                for (int t = 0; t < nq; t++) storef(oh + (i0 + t) * E + c0, (a[t] + b[t]) * splatf(inv[t]));
            }
        }
    }
}

/* Gradients of attend() for work items [item_begin, item_end), q taken as already scaled
 * (scale 1 in the forward pass). With P = softmax(logits) and dO the gradient of out:
 *
 *     dv[j]  = sum_i P[i, j] dO[i]
 *     dS     = P * (dO v^T - rowsum(P * (dO v^T)))        (the softmax's backward)
 *     dq[i]  = sum_j dS[i, j] (k[j] + k_r[m])              m = W - 1 - i + j
 *     dk[j]  = sum_i dS[i, j] (q[i] + q_r[m])
 *     dk_r[m] += dS[i, j] q[i],   dq_r[m] += dS[i, j] k[j]
 *
 * The logits are recomputed as attend() builds them, so the forward pass keeps no W x W map;
 * one item's P and dS (W x Wp each) stay in this thread's scratch, in cache.
 *
 *   dout, dq, dk, dv: lines x W x E, row-major (dq, dk, dv written whole, head by head).
 *   k_r, q_r: heads x R x d row-major tables (R = 2W - 1), the rows of k_r_t / q_r_t.
 *   dk_r, dq_r: heads x R x d, this thread's own accumulators (zeroed by the caller).
 *   scratch: 2 d Wp + (Wq + W) Wp + 2 W d + d QB floats, Wq = W rounded up to QB.
 * d <= 64 (8 vectors of accumulators): fused_attention.py refuses wider heads before calling.
 */
static void attend_backward(const float *q, const float *k, const float *v, const float *dout,
                            const float *k_r_t, const float *q_r_t, const float *k_r, const float *q_r,
                            float *dq, float *dk, float *dv, float *dk_r, float *dq_r, i64 W, i64 E,
                            i64 heads, i64 lines, i64 T, i64 qs, i64 ks, i64 item_begin, i64 item_end,
                            float *scratch) {
    const i64 d = E / heads, nv = d / 8, R = 2 * W - 1;
    const i64 Wp = padded_width(W);
    float *kt = scratch;            /* d x Wp keys, channel-major */
    float *vt = kt + d * Wp;        /* d x Wp values, channel-major */
    const i64 Wq = (W + QB - 1) / QB * QB;
    float *P = vt + d * Wp;         /* Wq x Wp probabilities (zero past W; rows past W unused) */
    float *dS = P + Wq * Wp;        /* W x Wp logit gradients (zero past W) */
    float *qh = dS + W * Wp;        /* W x d queries */
    float *kh = qh + W * d;         /* W x d keys */
    float *qb = kh + W * d;         /* d x QB: a block of queries, channel-major */

    for (i64 item = item_begin; item < item_end; item++) {
        const i64 h = item / lines, line = item % lines;
        const float *qg = q + line * W * qs + h * d;
        const float *kg = k + line * W * ks + h * d;
        const float *vg = v + line * W * ks + h * d;
        const float *dog = dout + line * W * E + h * d;
        const float *krh = k_r + h * R * d, *qrh = q_r + h * R * d;
        float *dkrh = dk_r + h * R * d, *dqrh = dq_r + h * R * d;
        channel_major(kg, ks, W, d, Wp, kt);
        channel_major(vg, ks, W, d, Wp, vt);
        for (i64 j = 0; j < W; j++)
            for (i64 c = 0; c < d; c++) {
                qh[j * d + c] = qg[j * qs + c];
                kh[j * d + c] = kg[j * ks + c];
            }

        /* P and dS, QB queries at a time (the logits exactly as attend() builds them). */
        for (i64 i0 = 0; i0 < W; i0 += QB) {
            const int nq = query_block(qh, d, 1.0f, i0, W, d, qb);
            vf mx[QB];
            logit_rows(qb, i0, kt, k_r_t + h * d * T, q_r_t + h * d * T, W, Wp, d, T, P + i0 * Wp, mx);
            for (int t = 0; t < nq; t++) {
                float *row = P + (i0 + t) * Wp;
                const v8 inv = splat(exp_row(row, Wp, mx[t]));
                for (i64 j = 0; j < Wp; j += 8) storeu(row + j, loadu(row + j) * inv);
            }
            /* dS[i, j] = P[i, j] (dO[i] . v[j] - D[i]), D[i] = sum_j P[i, j] dO[i] . v[j] */
            for (int t = 0; t < nq; t++) {
                const i64 i = i0 + t;
                const float *p = P + i * Wp, *g = dog + i * E;
                float *ds = dS + i * Wp;
                v8 dsum = splat(0.0f);
                for (i64 j = 0; j < Wp; j += 8) {
                    v8 acc = splat(0.0f);
                    for (i64 c = 0; c < d; c++) acc += splat(g[c]) * loadu(vt + c * Wp + j);
                    storeu(ds + j, acc);
                    dsum += acc * loadu(p + j);
                }
                const v8 D = splat(hsum(dsum));
                for (i64 j = 0; j < Wp; j += 8) storeu(ds + j, loadu(p + j) * (loadu(ds + j) - D));
            }
        }

        /* dv[j] = sum_i P[i, j] dO[i] */
        for (i64 j = 0; j < W; j++) {
            v8 acc[8];
            for (i64 u = 0; u < nv; u++) acc[u] = splat(0.0f);
            for (i64 i = 0; i < W; i++) {
                const v8 p = splat(P[i * Wp + j]);
                for (i64 u = 0; u < nv; u++) acc[u] += p * loadu(dog + i * E + 8 * u);
            }
            float *o = dv + line * W * E + j * E + h * d;
            for (i64 u = 0; u < nv; u++) storeu(o + 8 * u, acc[u]);
        }

        /* Each gradient summed in registers along its own direction through dS (m = W - 1 - i + j):
         * dq[i] = sum_j dS[i, j] (k[j] + k_r[m]) along row i, */
        for (i64 i = 0; i < W; i++) {
            v8 acc[8];
            for (i64 u = 0; u < nv; u++) acc[u] = splat(0.0f);
            const float *ds = dS + i * Wp, *kr = krh + (W - 1 - i) * d;
            for (i64 j = 0; j < W; j++) {
                const v8 s = splat(ds[j]);
                for (i64 u = 0; u < nv; u++) acc[u] += s * (loadu(kh + j * d + 8 * u) + loadu(kr + j * d + 8 * u));
            }
            float *o = dq + line * W * E + i * E + h * d;
            for (i64 u = 0; u < nv; u++) storeu(o + 8 * u, acc[u]);
        }
        /* dk[j] = sum_i dS[i, j] (q[i] + q_r[m]) down column j, */
        for (i64 j = 0; j < W; j++) {
            v8 acc[8];
            for (i64 u = 0; u < nv; u++) acc[u] = splat(0.0f);
            const float *qr = qrh + (W - 1 + j) * d;
            for (i64 i = 0; i < W; i++) {
                const v8 s = splat(dS[i * Wp + j]);
                for (i64 u = 0; u < nv; u++) acc[u] += s * (loadu(qh + i * d + 8 * u) + loadu(qr - i * d + 8 * u));
            }
            float *o = dk + line * W * E + j * E + h * d;
            for (i64 u = 0; u < nv; u++) storeu(o + 8 * u, acc[u]);
        }
        /* and dk_r[m] += sum dS[i, j] q[i], dq_r[m] += sum dS[i, j] k[j] along diagonal m. */
        for (i64 m = 0; m < R; m++) {
            v8 ak[8], aq[8];
            for (i64 u = 0; u < nv; u++) ak[u] = aq[u] = splat(0.0f);
            const i64 shift = m - (W - 1); /* j = i + shift */
            const i64 i_lo = shift < 0 ? -shift : 0, i_hi = shift > 0 ? W - shift : W;
            for (i64 i = i_lo; i < i_hi; i++) {
                const i64 j = i + shift;
                const v8 s = splat(dS[i * Wp + j]);
                for (i64 u = 0; u < nv; u++) {
                    ak[u] += s * loadu(qh + i * d + 8 * u);
                    aq[u] += s * loadu(kh + j * d + 8 * u);
                }
            }
            for (i64 u = 0; u < nv; u++) {
                storeu(dkrh + m * d + 8 * u, loadu(dkrh + m * d + 8 * u) + ak[u]);
                storeu(dqrh + m * d + 8 * u, loadu(dqrh + m * d + 8 * u) + aq[u]);
            }
        }
    }
}

int omp_get_thread_num(void);
/* consecutive items of one chunk read the same head's tables */
#define ITEMS_PER_CHUNK 32
int omp_get_num_threads(void);

/* All lines x heads items, shared out over the calling process's OpenMP threads (torch's own pool:
 * the library links the libgomp torch loaded, so no second set of threads competes for the
 * cores). scratch: threads x scratch_floats, threads >= torch.get_num_threads(). */
void relative_attention(const float *q, const float *k, const float *v, const float *k_r_t,
                        const float *q_r_t, float *out, i64 W, i64 E, i64 heads, i64 T,
                        i64 qs, i64 ks, float scale, i64 items, i64 threads, float *scratch,
                        i64 scratch_floats) {
#pragma omp parallel num_threads(threads)
    {
        const i64 t = omp_get_thread_num();
        /* Chunks of ITEMS_PER_CHUNK items handed out as threads free up: cores that share a
         * machine do not run at one speed, and an even split waits for the slower one. */
#pragma omp for schedule(dynamic, 1)
        for (i64 c = 0; c < (items + ITEMS_PER_CHUNK - 1) / ITEMS_PER_CHUNK; c++) {
            const i64 end = (c + 1) * ITEMS_PER_CHUNK < items ? (c + 1) * ITEMS_PER_CHUNK : items;
            attend(q, k, v, k_r_t, q_r_t, out, W, E, heads, items / heads, T, qs, ks, scale, c * ITEMS_PER_CHUNK, end,
                   scratch + t * scratch_floats);
        }
    }
}

/* The gradients of relative_attention() (scale 1) over all items, split over the OpenMP
 * threads as the forward pass is. dk_r, dq_r: threads x heads x (2W - 1) x d, zeroed by the
 * caller; the caller sums them over threads. scratch: threads x scratch_floats. */
void relative_attention_backward(const float *q, const float *k, const float *v, const float *dout,
                                 const float *k_r_t, const float *q_r_t, const float *k_r, const float *q_r,
                                 float *dq, float *dk, float *dv, float *dk_r, float *dq_r, i64 W, i64 E,
                                 i64 heads, i64 T, i64 qs, i64 ks, i64 items, i64 threads, float *scratch,
                                 i64 scratch_floats) {
    const i64 table_floats = heads * (2 * W - 1) * (E / heads);
#pragma omp parallel num_threads(threads)
    {
        const i64 t = omp_get_thread_num(), n = omp_get_num_threads();
        attend_backward(q, k, v, dout, k_r_t, q_r_t, k_r, q_r, dq, dk, dv, dk_r + t * table_floats,
                        dq_r + t * table_floats, W, E, heads, items / heads, T, qs, ks, items * t / n,
                        items * (t + 1) / n, scratch + t * scratch_floats);
    }
}
