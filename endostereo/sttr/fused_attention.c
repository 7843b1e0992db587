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
 * Plain C with GCC vector extensions and OpenMP, compiled for AVX2 + FMA at first use
 * (endostereo/sttr/fused_attention.py); no libc: buffers come from the caller.
 */

typedef long long i64;
typedef float v8 __attribute__((vector_size(32)));
typedef float v8u __attribute__((vector_size(32), aligned(4)));
typedef int v8i __attribute__((vector_size(32)));

/* QB: queries per block (the key run is loaded once for all of them); fused_attention.py passes
 * it (-DQB=QUERY_BLOCK) and sizes the scratch with the same number. */
#ifndef QB
#error "build with -DQB=N (fused_attention.py's QUERY_BLOCK)"
#endif

static inline v8 splat(float x) { return (v8){x, x, x, x, x, x, x, x}; }
static inline v8 loadu(const float *p) { return *(const v8u *)p; }
static inline void storeu(float *p, v8 x) { *(v8u *)p = x; }
/* mask ? a : b, lane by lane (C has no vector ?:) */
static inline v8 select(v8i mask, v8 a, v8 b) { return (v8)((mask & (v8i)a) | (~mask & (v8i)b)); }

/* exp(x) for x <= 0 (softmax arguments), relative error below 2e-7: x = n ln2 + r with
 * |r| <= ln2 / 2, a degree-6 polynomial for exp(r), 2^n put into the exponent bits. */
static inline v8 exp_nonpositive(v8 x) {
    const v8 lo = splat(-87.0f);
    x = select(x < lo, lo, x);
    v8 n = x * splat(1.44269504088896341f);
    n = __builtin_convertvector(__builtin_convertvector(n + select(n < splat(0.0f), splat(-0.5f), splat(0.5f)), v8i), v8);
    v8 r = x - n * splat(0.693359375f) - n * splat(-2.12194440e-4f);
    v8 p = splat(1.9875691500e-4f);
    p = p * r + splat(1.3981999507e-3f);
    p = p * r + splat(8.3334519073e-3f);
    p = p * r + splat(4.1665795894e-2f);
    p = p * r + splat(1.6666665459e-1f);
    p = p * r + splat(5.0000001201e-1f);
    p = p * r * r + r + splat(1.0f);
    v8i bits = (__builtin_convertvector(n, v8i) + 127) << 23;
    v8 scale;
    __builtin_memcpy(&scale, &bits, sizeof(scale));
    return p * scale;
}

static inline float hmax(v8 x) {
    float m = x[0];
    for (int t = 1; t < 8; t++) m = x[t] > m ? x[t] : m;
    return m;
}

static inline float hsum(v8 x) {
    return ((x[0] + x[4]) + (x[1] + x[5])) + ((x[2] + x[6]) + (x[3] + x[7]));
}

/* Logits of QB queries qi[0..QB-1] of one line and head against all keys (paper Eq. 1), each
 * row written to dst[t] (Wp floats; keys past W get -inf) and its maximum to mx[t].
 *   qh: the line's queries of this head, position rows qs floats apart, multiplied by scale;
 *   kt: d x Wp keys, channel-major, zero past W; k_r_t, q_r_t: this head's d x T tables. */
static inline void logit_rows(const float *qh, i64 qs, float scale, const i64 *qi, const float *kt,
                              const float *k_r_t, const float *q_r_t, i64 W, i64 Wp, i64 d, i64 T,
                              float **dst, v8 *mx) {
    const float neg_inf = -__builtin_inff();
    const v8i lane = {0, 1, 2, 3, 4, 5, 6, 7};
    const float *krq[QB], *qrq[QB];
    for (int t = 0; t < QB; t++) {
        krq[t] = k_r_t + (W - 1 - qi[t]);
        qrq[t] = q_r_t + (W - 1 - qi[t]);
        mx[t] = splat(neg_inf);
    }
    for (i64 j = 0; j < Wp; j += 16) {
        v8 a[QB], b[QB]; /* logits at keys j ... j+7 and j+8 ... j+15 */
        for (int t = 0; t < QB; t++) a[t] = b[t] = splat(0.0f);
        for (i64 c = 0; c < d; c++) {
            const v8 k0 = loadu(kt + c * Wp + j), k1 = loadu(kt + c * Wp + j + 8);
            for (int t = 0; t < QB; t++) {
                /* query i reads table rows W - 1 - i + j ...: contiguous in j */
                const float *kr = krq[t] + c * T + j, *qr = qrq[t] + c * T + j;
                const v8 qq = splat(qh[qi[t] * qs + c] * scale);
                a[t] += qq * (k0 + loadu(kr)) + k0 * loadu(qr);
                b[t] += qq * (k1 + loadu(kr + 8)) + k1 * loadu(qr + 8);
            }
        }
        /* keys past W (vector padding) get -inf: probability 0 */
        const v8i valid_a = (lane + (int)j) < (int)W, valid_b = (lane + (int)(j + 8)) < (int)W;
        for (int t = 0; t < QB; t++) {
            a[t] = select(valid_a, a[t], splat(neg_inf));
            b[t] = select(valid_b, b[t], splat(neg_inf));
            mx[t] = select(a[t] > mx[t], a[t], mx[t]);
            mx[t] = select(b[t] > mx[t], b[t], mx[t]);
            storeu(dst[t] + j, a[t]);
            storeu(dst[t] + j + 8, b[t]);
        }
    }
}

/* row[j] <- exp(row[j] - max) in place (0 where row[j] is -inf, the padding), max = hmax(mx);
 * returns 1 / sum_j row[j]: the softmax of the row is row * that. */
static inline float exp_row(float *row, i64 Wp, v8 mx) {
    const float neg_inf = -__builtin_inff();
    const v8 m = splat(hmax(mx));
    v8 s = splat(0.0f);
    for (i64 j = 0; j < Wp; j += 8) {
        const v8 x = loadu(row + j);
        const v8 e = select(x == splat(neg_inf), splat(0.0f), exp_nonpositive(x - m));
        storeu(row + j, e);
        s += e;
    }
    return 1.0f / hsum(s);
}

/* Work items [item_begin, item_end) of heads x lines, item = head * lines + line: consecutive items
 * read the same head's two tables, which stay in cache.
 *
 *   q, k, v: lines x W positions of E channels (E = heads * d; head h owns channels h*d ...
 *       h*d+d-1), position rows qs (q) and ks (k, v) floats apart: q, k and v may be column
 *       blocks of one projection. q is multiplied by scale.
 *   out: lines x W x E, row-major.
 *   k_r_t, q_r_t: heads x d x T channel-major tables (2W - 1 rows, zero up to T >= 2W + 14:
 *       vector loads of the last key block read past row 2W - 2; those logits are masked).
 *   scratch: d * Wp + W * d + QB * Wp floats, Wp = W rounded up to 16.
 */
static void attend(const float *q, const float *k, const float *v, const float *k_r_t,
                   const float *q_r_t, float *out, i64 W, i64 E, i64 heads, i64 lines, i64 T,
                   i64 qs, i64 ks, float scale, i64 item_begin, i64 item_end, float *scratch) {
    const i64 d = E / heads;
    const i64 Wp = (W + 15) & ~(i64)15;
    float *kt = scratch;             /* d x Wp: this line's keys of this head, channel-major */
    float *vh = kt + d * Wp;         /* W x d: its values, contiguous (the rows of v are ks apart) */
    float *rows = vh + W * d;        /* QB x Wp logits, then unnormalised probabilities */

    for (i64 item = item_begin; item < item_end; item++) {
        const i64 h = item / lines, line = item % lines;
        const float *qh = q + line * W * qs + h * d;
        const float *kh = k + line * W * ks + h * d;
        const float *vl = v + line * W * ks + h * d;
        float *oh = out + line * W * E + h * d;
        for (i64 c = 0; c < d; c++) {
            for (i64 j = 0; j < W; j++) kt[c * Wp + j] = kh[j * ks + c];
            for (i64 j = W; j < Wp; j++) kt[c * Wp + j] = 0.0f;
        }
        for (i64 j = 0; j < W; j++)
            for (i64 c = 0; c < d; c++) vh[j * d + c] = vl[j * ks + c];

        /* Blocks of QB consecutive queries: their table runs start one row apart, so the QB
         * share the cache lines they read, and each key run serves all of them. */
        for (i64 i0 = 0; i0 < W; i0 += QB) {
            const int nq = W - i0 < QB ? (int)(W - i0) : QB;
            i64 qi[QB];
            for (int t = 0; t < QB; t++) qi[t] = i0 + (t < nq ? t : nq - 1);
            float *dst[QB];
            for (int t = 0; t < QB; t++) dst[t] = rows + t * Wp;
            v8 mx[QB];
            logit_rows(qh, qs, scale, qi, kt, k_r_t + h * d * T, q_r_t + h * d * T, W, Wp, d, T, dst, mx);
            float inv[QB];
            for (int t = 0; t < QB; t++) inv[t] = exp_row(rows + t * Wp, Wp, mx[t]);
            /* out[i, c0 ... c0+7] = sum_j p[i, j] v[j, c0 ... c0+7] for the QB queries at once:
             * each value run is loaded once for all of them, and the 2 QB sums are independent. */
            for (i64 c0 = 0; c0 < d; c0 += 8) {
                v8 a[QB], b[QB];
                for (int t = 0; t < QB; t++) a[t] = b[t] = splat(0.0f);
                i64 j = 0;
                for (; j + 1 < W; j += 2) {
                    const v8 v0 = loadu(vh + j * d + c0), v1 = loadu(vh + (j + 1) * d + c0);
                    for (int t = 0; t < QB; t++) {
                        a[t] += splat(rows[t * Wp + j]) * v0;
                        b[t] += splat(rows[t * Wp + j + 1]) * v1;
                    }
                }
                if (j < W) {
                    const v8 v0 = loadu(vh + j * d + c0);
                    for (int t = 0; t < QB; t++) a[t] += splat(rows[t * Wp + j]) * v0;
                }
                for (int t = 0; t < nq; t++) storeu(oh + qi[t] * E + c0, (a[t] + b[t]) * splat(inv[t]));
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
 *   scratch: 2 d Wp + 2 W Wp + 2 W d floats.
 * d <= 64 (8 vectors of accumulators): fused_attention.py refuses wider heads before calling.
 */
static void attend_backward(const float *q, const float *k, const float *v, const float *dout,
                            const float *k_r_t, const float *q_r_t, const float *k_r, const float *q_r,
                            float *dq, float *dk, float *dv, float *dk_r, float *dq_r, i64 W, i64 E,
                            i64 heads, i64 lines, i64 T, i64 qs, i64 ks, i64 item_begin, i64 item_end,
                            float *scratch) {
    const i64 d = E / heads, nv = d / 8, R = 2 * W - 1;
    const i64 Wp = (W + 15) & ~(i64)15;
    float *kt = scratch;            /* d x Wp keys, channel-major */
    float *vt = kt + d * Wp;        /* d x Wp values, channel-major */
    float *P = vt + d * Wp;         /* W x Wp probabilities (zero past W) */
    float *dS = P + W * Wp;         /* W x Wp logit gradients (zero past W) */
    float *qh = dS + W * Wp;        /* W x d queries */
    float *kh = qh + W * d;         /* W x d keys */

    for (i64 item = item_begin; item < item_end; item++) {
        const i64 h = item / lines, line = item % lines;
        const float *qg = q + line * W * qs + h * d;
        const float *kg = k + line * W * ks + h * d;
        const float *vg = v + line * W * ks + h * d;
        const float *dog = dout + line * W * E + h * d;
        const float *krh = k_r + h * R * d, *qrh = q_r + h * R * d;
        float *dkrh = dk_r + h * R * d, *dqrh = dq_r + h * R * d;
        for (i64 c = 0; c < d; c++) {
            for (i64 j = 0; j < W; j++) {
                kt[c * Wp + j] = kg[j * ks + c];
                vt[c * Wp + j] = vg[j * ks + c];
            }
            for (i64 j = W; j < Wp; j++) kt[c * Wp + j] = vt[c * Wp + j] = 0.0f;
        }
        for (i64 j = 0; j < W; j++)
            for (i64 c = 0; c < d; c++) {
                qh[j * d + c] = qg[j * qs + c];
                kh[j * d + c] = kg[j * ks + c];
            }

        /* P and dS, QB queries at a time (the logits exactly as attend() builds them). */
        for (i64 i0 = 0; i0 < W; i0 += QB) {
            const int nq = W - i0 < QB ? (int)(W - i0) : QB;
            i64 qi[QB];
            for (int t = 0; t < QB; t++) qi[t] = i0 + (t < nq ? t : nq - 1);
            float *dst[QB];
            for (int t = 0; t < QB; t++) dst[t] = P + qi[t] * Wp;
            v8 mx[QB];
            logit_rows(qh, d, 1.0f, qi, kt, k_r_t + h * d * T, q_r_t + h * d * T, W, Wp, d, T, dst, mx);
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
int omp_get_num_threads(void);

/* All lines x heads items, split over the calling process's OpenMP threads (torch's own pool:
 * the library links the libgomp torch loaded, so no second set of threads competes for the
 * cores). scratch: threads x scratch_floats, threads >= torch.get_num_threads(). */
void relative_attention(const float *q, const float *k, const float *v, const float *k_r_t,
                        const float *q_r_t, float *out, i64 W, i64 E, i64 heads, i64 T,
                        i64 qs, i64 ks, float scale, i64 items, i64 threads, float *scratch,
                        i64 scratch_floats) {
#pragma omp parallel num_threads(threads)
    {
        const i64 t = omp_get_thread_num(), n = omp_get_num_threads();
        attend(q, k, v, k_r_t, q_r_t, out, W, E, heads, items / heads, T, qs, ks, scale, items * t / n, items * (t + 1) / n,
               scratch + t * scratch_floats);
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
