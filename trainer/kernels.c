/* Native kernels of the trainer (built on first use by trainer/native.py with the system C compiler).
 *
 * cso_update: the CSO loser update fused with its random numbers, so the 3 * losers * D uniforms of a
 *   generation are never written to memory. The random numbers are a counter-based hash of
 *   (generation key, loser slot, dimension), identical to trainer.native.loser_uniforms_torch,
 *   so the torch fallback reproduces this kernel bit for bit (compiled with -ffp-contract=off).
 * rollout_fused: the whole batched rollout (GRU step, point sampling, capsule ink, incremental input
 *   projection) per trajectory in thread-local memory; trainer/rollout.py holds the torch reference.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

static inline uint32_t fmix32(uint32_t h) {
    h ^= h >> 16;
    h *= 0x85ebca6bu;
    h ^= h >> 13;
    h *= 0xc2b2ae35u;
    h ^= h >> 16;
    return h;
}

/* One 32-bit hash of a counter under the generation's keys (murmur3 finaliser after a keyed odd multiply). */
static inline uint32_t hash32(uint32_t counter, uint32_t k1, uint32_t k2) {
    return fmix32((counter ^ k1) * 0x9E3779B9u + k2);
}

#define U21 (1.0f / 2097152.0f)

#define CHUNK 2048

/* For each loser slot j (0..nl-1) with rows losers[j], winners[j] (global slot slot0 + j, which keys its
 * random numbers):
 *   v = r1*v + r2*(xw - xl) + phi*r3*(mean - xl); xl = clamp(xl + v, lo, hi); moved += xl_new - xl_old
 * X, V are [N, D] row-major; `mean` is only read. Calling it on consecutive slices of the loser list gives
 * bit-identical X, V and `moved` to one call over the whole list (moved is accumulated in slot order). */
void cso_update(float *X, float *V, const float *mean, const int64_t *losers, const int64_t *winners, int64_t nl,
                int64_t slot0, int64_t D, float phi, const float *lo, const float *hi, uint32_t k1, uint32_t k2,
                float *moved, int threads) {
    int64_t nchunks = (D + CHUNK - 1) / CHUNK;
#pragma omp parallel for schedule(static) num_threads(threads)
    for (int64_t c = 0; c < nchunks; c++) {
        int64_t d0 = c * CHUNK, d1 = d0 + CHUNK < D ? d0 + CHUNK : D;
        float acc[CHUNK];
        for (int64_t d = d0; d < d1; d++) acc[d - d0] = moved[d];
        for (int64_t j = 0; j < nl; j++) {
            float *xl = X + losers[j] * D;
            float *vl = V + losers[j] * D;
            const float *xw = X + winners[j] * D;
            uint32_t base = (uint32_t)((slot0 + j) * D) * 2u;
            for (int64_t d = d0; d < d1; d++) {
                /* two hashes give 64 random bits -> three 21-bit uniforms r1, r2, r3 in [0, 1) */
                uint32_t ctr = base + (uint32_t)d * 2u;
                uint32_t h1 = hash32(ctr, k1, k2), h2 = hash32(ctr + 1u, k1, k2);
                float r1 = (float)(h1 >> 11) * U21;
                float r2 = (float)(((h1 & 0x7FFu) << 10) | (h2 >> 22)) * U21;
                float r3 = (float)((h2 >> 1) & 0x1FFFFFu) * U21;
                float x = xl[d];
                float a = r1 * vl[d];
                float b = r2 * (xw[d] - x);
                float m = (phi * r3) * (mean[d] - x);
                float v = (a + b) + m;
                float nx = x + v;
                nx = nx < lo[d] ? lo[d] : (nx > hi[d] ? hi[d] : nx);
                vl[d] = v;
                xl[d] = nx;
                acc[d - d0] += nx - x;
            }
        }
        for (int64_t d = d0; d < d1; d++) moved[d] = acc[d - d0];
    }
}

/* mean += moved / n_total (after all losers of a generation have moved). */
void cso_apply_mean(float *mean, const float *moved, int64_t D, int64_t n_total) {
    float inv_n = 1.0f / (float)n_total;
    for (int64_t d = 0; d < D; d++) mean[d] += moved[d] * inv_n;
}

/* Per-row sub-pixel column bands [lo, hi) touched since the last commit, and the paper-row range. */
typedef struct {
    int lo[28], hi[28];
    int r0, r1;
} Band;

static inline void band_reset(Band *bd, int s) {
    for (int row = 0; row < 28; row++) {
        bd->lo[row] = 28 * s;
        bd->hi[row] = 0;
    }
    bd->r0 = 28;
    bd->r1 = -1;
}

/* Ink one capsule (x0, y0) -> (x1, y1), radius rad, into one trajectory's sub-pixel canvas sb [28s x 28s]
 * (bounding box and per-row line band only), widening bd by what it touched. */
static void ink_capsule(float *sb, int s, float x0, float y0, float x1, float y1, float rad, Band *bd,
                        int *touched) {
    if (!(rad > 0.0f)) return;
    const int W = 28 * s;
    const float inv_s = 1.0f / (float)s;
    float dx = x1 - x0, dy = y1 - y0;
    float l2 = dx * dx + dy * dy;
    float inv_l2 = 1.0f / (l2 > 1e-12f ? l2 : 1e-12f);
    float reach = rad + inv_s; /* coverage is 0 beyond rad + 1/(2s) */
    int c0 = (int)floorf(fminf(x0, x1) - reach), c1 = (int)floorf(fmaxf(x0, x1) + reach);
    int r0 = (int)floorf(fminf(y0, y1) - reach), r1 = (int)floorf(fmaxf(y0, y1) + reach);
    if (c0 < 0) c0 = 0;
    if (r0 < 0) r0 = 0;
    if (c1 > 27) c1 = 27;
    if (r1 > 27) r1 = 27;
    if (c0 > c1 || r0 > r1) return;
    if (r0 < touched[0]) touched[0] = r0; /* paper rows of sb that hold ink (the caller clears only those) */
    if (r1 > touched[1]) touched[1] = r1;
    float len = sqrtf(l2);
    if (r0 < bd->r0) bd->r0 = r0;
    if (r1 > bd->r1) bd->r1 = r1;
    for (int sy = r0 * s; sy < (r1 + 1) * s; sy++) {
        float py = ((float)sy + 0.5f) * inv_s - y0;
        /* only sub-pixels within `reach` of the segment's line can be inked: |px*dy - py*dx| <= reach*len */
        int sx0 = c0 * s, sx1 = (c1 + 1) * s;
        if (fabsf(dy) > 1e-6f) {
            float ua = (py * dx - reach * len) / dy, ub = (py * dx + reach * len) / dy;
            float lo_x = fminf(ua, ub) + x0, hi_x = fmaxf(ua, ub) + x0;
            int a0 = (int)floorf(lo_x * (float)s - 1.0f), a1 = (int)ceilf(hi_x * (float)s + 1.0f);
            if (a0 > sx0) sx0 = a0;
            if (a1 < sx1) sx1 = a1;
        }
        if (sx0 >= sx1) continue;
        if (sx0 < bd->lo[sy / s]) bd->lo[sy / s] = sx0;
        if (sx1 > bd->hi[sy / s]) bd->hi[sy / s] = sx1;
        float *line = sb + (int64_t)sy * W;
        const float fs = (float)s, pyd = py * dy;
        for (int sx = sx0; sx < sx1; sx++) { /* branch-free so that the compiler vectorises it */
            float px = ((float)sx + 0.5f) * inv_s - x0;
            float t = (px * dx + pyd) * inv_l2;
            t = t < 0.0f ? 0.0f : t;
            t = t > 1.0f ? 1.0f : t;
            float ex = px - t * dx, ey = py - t * dy;
            float d = sqrtf(ex * ex + ey * ey);
            float cov = (rad - d) * fs + 0.5f;
            cov = cov < 0.0f ? 0.0f : cov;
            cov = cov > 1.0f ? 1.0f : cov;
            float old = line[sx];
            line[sx] = cov > old ? cov : old;
        }
    }
}

/* Refresh the 28x28 image ib inside the band bd (sub-pixel means), and when gi is not NULL add
 * W_ih @ (image change) to gi (wih: pixel-major [784, 84]). The changed pixels are found first and their
 * W_ih rows prefetched, then added in the same (row-major) order: the rows are scattered through the
 * particle's 263 KB W_ih, and waiting on them one at a time was most of the rollout. */
static void commit_band(const float *sb, float *ib, int s, const Band *bd, float *gi, const float *wih) {
    const int W = 28 * s;
    const float inv_ss = 1.0f / (float)(s * s);
    int px[784];
    float dl[784];
    int n = 0;
    for (int row = bd->r0; row <= bd->r1; row++) {
        if (bd->hi[row] <= bd->lo[row]) continue;
        int cc0 = bd->lo[row] / s, cc1 = (bd->hi[row] - 1) / s;
        for (int col = cc0; col <= cc1; col++) {
            float acc = 0.0f;
            if (s == 2) {
                const float *a = sb + (int64_t)(row * 2) * W + col * 2;
                acc = (a[0] + a[1]) + (a[W] + a[W + 1]);
            } else {
                for (int j = 0; j < s; j++)
                    for (int i = 0; i < s; i++) acc += sb[(int64_t)(row * s + j) * W + col * s + i];
            }
            float nv = acc * inv_ss;
            float delta = nv - ib[row * 28 + col];
            if (delta != 0.0f) {
                ib[row * 28 + col] = nv;
                if (gi) {
                    const char *wr = (const char *)(wih + (int64_t)(row * 28 + col) * 84);
                    for (int off = 0; off < 84 * 4; off += 64) __builtin_prefetch(wr + off);
                    px[n] = row * 28 + col;
                    dl[n++] = delta;
                }
            }
        }
    }
    for (int c = 0; c < n; c++) {
        const float *wr = wih + (int64_t)px[c] * 84;
        const float delta = dl[c];
        for (int q = 0; q < 84; q++) gi[q] += wr[q] * delta;
    }
}

/* |b - a| ** 0.5 with runtime/curve.py's EPS2 (centripetal knot interval). */
static inline float knot(float ax, float ay, float bx, float by) {
    float dx = bx - ax, dy = by - ay;
    return sqrtf(sqrtf(dx * dx + dy * dy + 1e-12f));
}

/* runtime/curve.py `spline` (Barry-Goldman pyramid) at u = j / m, j = 0..m: the same operations in float. */
static void spline_points(const float *p, int m, float *out) {
    float t1 = knot(p[0], p[1], p[2], p[3]);
    float t2 = t1 + knot(p[2], p[3], p[4], p[5]);
    float t3 = t2 + knot(p[4], p[5], p[6], p[7]);
    for (int j = 0; j <= m; j++) {
        float u = (float)j / (float)m;
        float t = t1 + (t2 - t1) * u;
        for (int c = 0; c < 2; c++) {
            float P0 = p[c], P1 = p[2 + c], P2 = p[4 + c], P3 = p[6 + c];
            float a1 = ((t1 - t) * P0 + t * P1) / t1;
            float a2 = ((t2 - t) * P1 + (t - t1) * P2) / (t2 - t1);
            float a3 = ((t3 - t) * P2 + (t - t2) * P3) / (t3 - t2);
            float b1 = ((t2 - t) * a1 + t * a2) / t2;
            float b2 = ((t3 - t) * a2 + (t - t1) * a3) / (t3 - t1);
            out[j * 2 + c] = ((t2 - t) * b1 + (t - t1) * b2) / (t2 - t1);
        }
    }
    out[0] = p[2]; out[1] = p[3]; /* the ends exactly */
    out[m * 2] = p[4]; out[m * 2 + 1] = p[5];
}

/* For the tests: the spline points of p (p0..p3 as x, y pairs) at m sub-chords, into out [(m + 1) * 2]. */
void curve_path(const float *p, int m, float *out) { spline_points(p, m, out); }

/* Ink segment i (point i-1 -> i) of one trajectory (xs, ys drawn positions, ink[j]: segment j inks):
 * straight (m == 0) or the Catmull-Rom path of runtime/curve.py with m sub-chords; then commit. */
static void draw_segment(float *sb, float *ib, int s, const float *xs, const float *ys, const int *ink, int k,
                         int i, int m, float rad, float *gi, const float *wih, int *touched) {
    Band bd;
    band_reset(&bd, s);
    if (m == 0) {
        ink_capsule(sb, s, xs[i - 1], ys[i - 1], xs[i], ys[i], rad, &bd, touched);
    } else {
        float p[8], pts[2 * 65];
        p[2] = xs[i - 1]; p[3] = ys[i - 1]; p[4] = xs[i]; p[5] = ys[i];
        if (i >= 2 && ink[i - 1]) { p[0] = xs[i - 2]; p[1] = ys[i - 2]; }
        else { p[0] = 2.0f * p[2] - p[4]; p[1] = 2.0f * p[3] - p[5]; }
        if (i + 1 < k && ink[i + 1]) { p[6] = xs[i + 1]; p[7] = ys[i + 1]; }
        else { p[6] = 2.0f * p[4] - p[2]; p[7] = 2.0f * p[5] - p[3]; }
        spline_points(p, m, pts);
        for (int j = 0; j < m; j++)
            ink_capsule(sb, s, pts[2 * j], pts[2 * j + 1], pts[2 * j + 2], pts[2 * j + 3], rad, &bd, touched);
    }
    commit_band(sb, ib, s, &bd, gi, wih);
}

/* Offsets inside a particle (trainer/gru.py, Layout). */
#define O_WHH 65856
#define O_BIH 68208
#define O_BHH 68292
#define O_WFC 68376
#define O_BFC 68460

/* exp(x) branch-free so that gate loops vectorise (glibc's expf is a call per element): x = n ln2 + r,
 * |r| <= ln2/2, exp(r) by a degree-6 Taylor polynomial, 2^n through the exponent bits. Rel. error < 2e-7. */
static inline float exp_fast(float x) {
    x = x < -87.0f ? -87.0f : x;
    x = x > 87.0f ? 87.0f : x;
    float n = (x * 1.44269504f + 12582912.0f) - 12582912.0f; /* round to nearest (1.5 * 2^23 trick) */
    float r = x - n * 0.693145752f - n * 1.42860677e-6f;
    float p = 1.0f + r * (1.0f + r * (0.5f + r * (0.166666672f + r * (0.0416666679f + r * (0.00833333377f
              + r * 0.00138888892f)))));
    int32_t bits = ((int32_t)n + 127) << 23;
    float scale;
    __builtin_memcpy(&scale, &bits, 4);
    return p * scale;
}
static inline float sigm(float x) { return 1.0f / (1.0f + exp_fast(-x)); }
static inline float tanh_fast(float x) { return 2.0f / (1.0f + exp_fast(-2.0f * x)) - 1.0f; }

/* The whole rollout of n particles x R noise draws (b = p * R + r) in one call: GRU step, point
 * sampling, capsule ink and the incremental input projection, per trajectory in thread-local memory.
 * h0 [R, 28] (already h0_mean + h0_std * eps), point_eps [R, k, 3], width_scale [R] or NULL,
 * jitter [R, k, 2] or NULL; curve_m 0 = straight segments, else Catmull-Rom sub-chords per segment (k <= 32).
 * Outputs traj [B, k, 3], img [B, 784], frames [B, k, 784] or NULL. */
void rollout_fused(const float *swarm, int64_t D, const int64_t *idx, int64_t n, int R, int k, const float *h0,
                   const float *point_eps, const float *point_std, const float *T, const float *width_scale,
                   const float *jitter, float contact_z, float w_contact, float w_zero, int s, float *traj,
                   float *img, float *frames, int curve_m, int threads) {
    const int64_t B = n * (int64_t)R;
    const int W = 28 * s;
#pragma omp parallel num_threads(threads)
    {
        float *sub = (float *)calloc((size_t)W * W, sizeof(float));
#pragma omp for schedule(dynamic, 8)
        for (int64_t b = 0; b < B; b++) {
            int64_t p = b / R;
            int r = (int)(b % R);
            const float *w = swarm + idx[p] * D;
            const float *whh = w + O_WHH, *bih = w + O_BIH, *bhh = w + O_BHH, *wfc = w + O_WFC, *bfc = w + O_BFC;
            float gi[84], gh[84], h[28];
            float *ib = img + b * 784;
            for (int q = 0; q < 84; q++) gi[q] = bih[q];
            for (int j = 0; j < 28; j++) h[j] = h0[r * 28 + j];
            for (int q = 0; q < 784; q++) ib[q] = 0.0f;
            int touched[2] = {28, -1};
            float xs[32], ys[32], rads[32];
            int ink[32];
            for (int i = 0; i < k; i++) {
                for (int q = 0; q < 84; q++) gh[q] = bhh[q];
                for (int j = 0; j < 28; j++) {
                    const float hj = h[j], *row = whh + j * 84;
                    for (int q = 0; q < 84; q++) gh[q] += hj * row[q];
                }
                float rz[56], c[28];
                for (int j = 0; j < 56; j++) rz[j] = sigm(gi[j] + gh[j]);
                for (int j = 0; j < 28; j++) c[j] = tanh_fast(gi[56 + j] + rz[j] * gh[56 + j]);
                for (int j = 0; j < 28; j++) h[j] = c[j] + rz[28 + j] * (h[j] - c[j]);
                float q3[3];
                for (int m = 0; m < 3; m++) {
                    float a = bfc[m];
                    for (int j = 0; j < 28; j++) a += h[j] * wfc[j * 3 + m];
                    float u = sigm(a) + point_std[m] * point_eps[((int64_t)r * k + i) * 3 + m];
                    u = u < 0.0f ? 0.0f : (u > 1.0f ? 1.0f : u);
                    q3[m] = T[m] * u;
                    traj[(b * k + i) * 3 + m] = q3[m];
                }
                float x = q3[0], y = q3[1];
                if (jitter) {
                    x += jitter[((int64_t)r * k + i) * 2];
                    y += jitter[((int64_t)r * k + i) * 2 + 1];
                }
                xs[i] = x;
                ys[i] = y;
                ink[i] = i > 0 && q3[2] < contact_z;
                rads[i] = 0.0f;
                if (ink[i]) {
                    float z = q3[2] < 0.0f ? 0.0f : q3[2];
                    float wid = w_contact + (contact_z - z) / contact_z * (w_zero - w_contact);
                    if (width_scale) wid *= width_scale[r];
                    rads[i] = 0.5f * wid;
                }
                float *gnext = i < k - 1 ? gi : (float *)0; /* the last image feeds no further step */
                if (curve_m == 0) {
                    if (ink[i]) draw_segment(sub, ib, s, xs, ys, ink, k, i, 0, rads[i], gnext, w, touched);
                } else { /* lag 1 (runtime/curve.py): segment i-1 is inked once point i, its successor, is known */
                    if (i >= 2 && ink[i - 1])
                        draw_segment(sub, ib, s, xs, ys, ink, k, i - 1, curve_m, rads[i - 1], gnext, w, touched);
                    if (i == k - 1 && ink[i])
                        draw_segment(sub, ib, s, xs, ys, ink, k, i, curve_m, rads[i], (float *)0, w, touched);
                }
                if (frames)
                    for (int q = 0; q < 784; q++) frames[(b * k + i) * 784 + q] = ib[q];
            }
            for (int q = touched[0] * s * W; q < (touched[1] + 1) * s * W; q++) sub[q] = 0.0f;
        }
        free(sub);
    }
}
