/* Winograd F(4 x 4, 3 x 3) for a 3 x 3 convolution (stride 1, zero padding 1) over
 * channels-last float32 maps: each 4 x 4 block of outputs comes from the 6 x 6 block of inputs
 * around it as
 *
 *     Y = A^T [ sum_c (G g_c G^T) * (B^T d_c B) ] A
 *
 * with 36 products per channel pair instead of 144. The sum over input channels is 36 matrix
 * products, one per position of the 6 x 6 transformed block. This file holds the two transforms
 * and the products; endostereo/sttr/winograd.py runs them strip by strip.
 *
 * Interpolation points 0, 1, -1, 1/2, -2 and infinity: in float32 they round less than the usual
 * 0, +-1, +-2 (docs/sttr.md); tests/test_sttr_winograd.py checks the matrices below together with
 * G in winograd.py.
 *
 * Plain C with GCC vector extensions and OpenMP, built like fused_attention.c
 * (endostereo/sttr/kernel_build.py), VL = 8 or 16 float lanes over the channels.
 */

typedef long long i64;
int omp_get_thread_num(void);
int omp_get_num_threads(void);
#ifndef VL
#define VL 8
#endif
typedef float vf __attribute__((vector_size(4 * VL)));
typedef float vfu __attribute__((vector_size(4 * VL), aligned(4)));
typedef int vfi __attribute__((vector_size(4 * VL)));
static inline vf loadf(const float *p) { return *(const vfu *)p; }
static inline void storef(float *p, vf x) { *(vfu *)p = x; }

/* B^T d for one line of six inputs (rows of B^T: 1 -3/2 -2 3/2 1 0 | 0 -1 1/2 5/2 1 0 |
 * 0 1 -5/2 1/2 1 0 | 0 -2 -1 2 1 0 | 0 1/2 -1 -1/2 1 0 | 0 1 -3/2 -2 3/2 1). */
static inline void input_line(const vf d0, const vf d1, const vf d2, const vf d3, const vf d4, const vf d5,
                              vf *o) {
    o[0] = d0 - 1.5f * d1 - 2.0f * d2 + 1.5f * d3 + d4;
    o[1] = -d1 + 0.5f * d2 + 2.5f * d3 + d4;
    o[2] = d1 - 2.5f * d2 + 0.5f * d3 + d4;
    o[3] = -2.0f * d1 - d2 + 2.0f * d3 + d4;
    o[4] = 0.5f * d1 - d2 - 0.5f * d3 + d4;
    o[5] = d1 - 1.5f * d2 - 2.0f * d3 + 1.5f * d4 + d5;
}

/* A^T m for one line of six products (rows of A^T: 1 1 1 1 1 0 | 0 1 -1 1/2 -2 0 |
 * 0 1 1 1/4 4 0 | 0 1 -1 1/8 -8 1). */
static inline void output_line(const vf m0, const vf m1, const vf m2, const vf m3, const vf m4, const vf m5,
                               vf *o) {
    const vf s = m1 + m2, t = m1 - m2;
    o[0] = m0 + s + m3 + m4;
    o[1] = t + 0.5f * m3 - 2.0f * m4;
    o[2] = s + 0.25f * m3 + 4.0f * m4;
    o[3] = t + 0.125f * m3 - 8.0f * m4 + m5;
}

/* Blocks handed out to a thread at a time, as threads free up: in the pipeline another stage
 * may hold one of the cores, and an even split would wait for it. */
#define TILES_PER_CHUNK 32

/* A vector of the `k` < VL floats at p, zeros above; and the first `k` lanes of x stored at p. */
static inline vf load_part(const float *p, i64 k) {
    vf v = {0};
    for (i64 i = 0; i < k; i++) v[i] = p[i];
    return v;
}
static inline void store_part(float *p, vf x, i64 k) {
    for (i64 i = 0; i < k; i++) p[i] = x[i];
}

/* The transformed input blocks of one strip of output rows [r0, r0 + 4 TR).
 *
 * x: N x H x W x C. Block (n, t, j) covers input rows r0 - 1 + 4t ... r0 + 4 + 4t and columns
 * 4j - 1 ... 4j + 4; rows and columns outside the map read as zeros, and row r0 - 1 is read from
 * `above` (N x W x C) instead of x when `above` is not null (x's row may already hold output
 * there; a null `above` reads x's row). With `scale` and `shift` (C floats each, or null) every
 * value read is relu(scale[c] x + shift[c]) instead of x.
 * V: (N TR TC) x 36 x C, block by block: a block's 36 transformed vectors are contiguous, and
 * position p = 6a + b of every block is one matrix of the products (rows 36 C apart). */
void winograd_input(const float *x, const float *above, float *V, i64 N, i64 H, i64 W, i64 C, i64 r0,
                    i64 TR, i64 TC, const float *scale, const float *shift, i64 threads) {
    const i64 tiles = N * TR * TC;
    const vf zero = {0};
#pragma omp parallel for num_threads(threads) schedule(dynamic, TILES_PER_CHUNK)
    for (i64 tile = 0; tile < tiles; tile++) {
        const i64 n = tile / (TR * TC), t = tile / TC % TR, j = tile % TC;
        const float *rows[6];
        for (i64 a = 0; a < 6; a++) {
            const i64 r = r0 - 1 + 4 * t + a;
            rows[a] = r < 0 || r >= H ? 0
                      : (r == r0 - 1 && above) ? above + n * W * C
                                                : x + (n * H + r) * W * C;
        }
        for (i64 c = 0; c < C; c += VL) {
            const i64 k = C - c < VL ? C - c : VL;
            /* relu(scale x + shift) of the map inside it (a normalisation and ReLU folded into the
             * load); the zero padding outside stays zero */
            const vf a_c = scale ? (k == VL ? loadf(scale + c) : load_part(scale + c, k)) : zero;
            const vf b_c = scale ? (k == VL ? loadf(shift + c) : load_part(shift + c, k)) : zero;
            vf line[6][6];
            for (i64 a = 0; a < 6; a++) {
                vf d[6];
                for (i64 b = 0; b < 6; b++) {
                    const i64 col = 4 * j - 1 + b;
                    if (!rows[a] || col < 0 || col >= W) {
                        d[b] = zero;
                        continue;
                    }
                    d[b] = k == VL ? loadf(rows[a] + col * C + c) : load_part(rows[a] + col * C + c, k);
                    if (scale) {
                        const vf t = a_c * d[b] + b_c;
                        d[b] = (vf)((t > zero) & (vfi)t);
                    }
                }
                input_line(d[0], d[1], d[2], d[3], d[4], d[5], line[a]);
            }
            for (i64 b = 0; b < 6; b++) {
                vf o[6];
                input_line(line[0][b], line[1][b], line[2][b], line[3][b], line[4][b], line[5][b], o);
                for (i64 a = 0; a < 6; a++) {
                    float *dst = V + (tile * 36 + 6 * a + b) * C + c;
                    if (k == VL) storef(dst, o[a]); else store_part(dst, o[a], k);
                }
            }
        }
    }
}

/* The products of one strip: M[p] = V[p] U[p] for the 36 positions p, V T x 36 x C_in (as
 * winograd_input writes it), U 36 x C_in x C_out (the transformed weights), M T x 36 x C_out.
 * Blocks of RB tiles x CB vectors of outputs are summed in registers over the input channels;
 * a task is ROWS_PER_TASK tiles of one position, so its CB columns of U[p] stay in L1 while it
 * runs. C_out is a multiple of VL. */
#if VL == 16
#define RB 6
#define CB 4
#else
#define RB 6
#define CB 2
#endif
#define ROWS_PER_TASK 96

/* rows [t, t + R) x vectors [o, o + B VL) of one product, R <= RB, B <= CB */
static inline void product_block(const float *v, const float *u, float *m, i64 t, i64 R, i64 o, i64 B,
                                 i64 C_in, i64 C_out) {
    const i64 ldv = 36 * C_in, ldm = 36 * C_out;
    vf acc[RB][CB];
    for (i64 r = 0; r < RB; r++)
        for (i64 b = 0; b < CB; b++) acc[r][b] = (vf){0};
    for (i64 c = 0; c < C_in; c++) {
        vf w[CB];
        for (i64 b = 0; b < CB; b++) w[b] = b < B ? loadf(u + c * C_out + o + b * VL) : (vf){0};
        for (i64 r = 0; r < RB; r++) {
            const float s = r < R ? v[(t + r) * ldv + c] : 0.0f;
            for (i64 b = 0; b < CB; b++) acc[r][b] += s * w[b];
        }
    }
    for (i64 r = 0; r < R; r++)
        for (i64 b = 0; b < B; b++) storef(m + (t + r) * ldm + o + b * VL, acc[r][b]);
}

void winograd_products(const float *V, const float *U, float *M, i64 T, i64 C_in, i64 C_out, i64 threads) {
    const i64 tasks_per_p = (T + ROWS_PER_TASK - 1) / ROWS_PER_TASK;
#pragma omp parallel for num_threads(threads) schedule(dynamic, 1)
    for (i64 task = 0; task < 36 * tasks_per_p; task++) {
        const i64 p = task / tasks_per_p, t0 = task % tasks_per_p * ROWS_PER_TASK;
        const i64 t1 = t0 + ROWS_PER_TASK < T ? t0 + ROWS_PER_TASK : T;
        const float *v = V + p * C_in, *u = U + p * C_in * C_out;
        float *m = M + p * C_out;
        for (i64 o = 0; o < C_out; o += CB * VL) {
            const i64 B = (C_out - o) / VL < CB ? (C_out - o) / VL : CB;
            i64 t = t0;
            /* full blocks first: the compiler keeps their RB x CB sums in registers */
            if (B == CB)
                for (; t + RB <= t1; t += RB) product_block(v, u, m, t, RB, o, CB, C_in, C_out);
            for (; t < t1; t += RB) product_block(v, u, m, t, t1 - t < RB ? t1 - t : RB, o, B, C_in, C_out);
        }
    }
}

/* The outputs of one strip from its 36 product matrices.
 *
 * M: (N TR TC) x 36 x ldm, the products of every block at position p = 6a + b
 * (winograd_products); channels c0 ... c0 + C - 1 of its rows are written. Output (n, r, col, c)
 * of the convolution goes to y[offset + n sn + r sr + col sc + c] for rows r in [r_lo, r_hi) and
 * columns in [col_lo, col_hi) only (y may be the convolution's own input: the caller has transformed this strip already).
 * bias: C floats or null. With `accumulate` the value is added to what y holds; with `relu`
 * the sum is clamped at 0 before it is stored. C is a multiple of VL. */
void winograd_output(const float *M, i64 ldm, i64 c0, float *y, i64 offset, i64 sn, i64 sr, i64 sc,
                     const float *bias, i64 N, i64 C, i64 r0, i64 TR, i64 TC, i64 r_lo, i64 r_hi, i64 col_lo,
                     i64 col_hi, i64 accumulate, i64 relu, i64 threads) {
    const i64 tiles = N * TR * TC;
    const vf zero = {0};
#pragma omp parallel for num_threads(threads) schedule(dynamic, TILES_PER_CHUNK)
    for (i64 tile = 0; tile < tiles; tile++) {
        const i64 n = tile / (TR * TC), t = tile / TC % TR, j = tile % TC;
        for (i64 c = 0; c < C; c += VL) {
            vf line[6][4];
            for (i64 a = 0; a < 6; a++) {
                vf v[6];
                for (i64 b = 0; b < 6; b++) v[b] = loadf(M + (tile * 36 + 6 * a + b) * ldm + c0 + c);
                output_line(v[0], v[1], v[2], v[3], v[4], v[5], line[a]);
            }
            const vf add = bias ? loadf(bias + c) : zero;
            for (i64 b = 0; b < 4; b++) {
                vf o[4];
                output_line(line[0][b], line[1][b], line[2][b], line[3][b], line[4][b], line[5][b], o);
                const i64 col = 4 * j + b;
                if (col < col_lo || col >= col_hi) continue;
                for (i64 i = 0; i < 4; i++) {
                    const i64 r = r0 + 4 * t + i;
                    if (r < r_lo || r >= r_hi) continue;
                    float *dst = y + (offset + n * sn + r * sr + col * sc + c);
                    vf out = o[i] + add;
                    if (accumulate) out += loadf(dst);
                    if (relu) out = (vf)((out > zero) & (vfi)out);
                    storef(dst, out);
                }
            }
        }
    }
}

/* Per channel, the sum and the sum of squares of a rows x C channels-last map, in float64:
 * out[t][0][c], out[t][1][c] for thread t (threads x 2 x C doubles, summed by the caller), the
 * rows split evenly. C is a multiple of 8. */
typedef float f8 __attribute__((vector_size(32)));
typedef float f8u __attribute__((vector_size(32), aligned(4)));
typedef double d8 __attribute__((vector_size(64)));
typedef double d8u __attribute__((vector_size(64), aligned(8)));
void channel_moments(const float *x, i64 rows, i64 C, double *out, i64 threads) {
#pragma omp parallel num_threads(threads)
    {
        const i64 t = omp_get_thread_num(), n = omp_get_num_threads();
        double *sum = out + t * 2 * C, *sq = sum + C;
        for (i64 c = 0; c < 2 * C; c++) sum[c] = 0.0;
        for (i64 r = rows * t / n; r < rows * (t + 1) / n; r++)
            for (i64 c = 0; c < C; c += 8) {
                const d8 v = __builtin_convertvector(*(const f8u *)(x + r * C + c), d8);
                *(d8u *)(sum + c) += v;
                *(d8u *)(sq + c) += v * v;
            }
    }
}
