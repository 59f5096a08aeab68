/* Native kernels of the trainer (built on first use by trainer/native.py with the system C compiler).
 *
 * cso_update: the CSO loser update fused with its random numbers, so the 3 * losers * D uniforms of a
 *   generation are never written to memory. The random numbers are a counter-based hash of
 *   (generation key, loser slot, dimension, component), identical to trainer.native.hash_uniform_torch,
 *   so the torch fallback reproduces this kernel bit for bit (compiled with -ffp-contract=off).
 * draw_project: ink one capsule per trajectory into its sub-pixel canvas (bounding box only), update
 *   the 28x28 image, and add W_ih @ (image change) to the trajectory's input projection gi.
 */
#include <math.h>
#include <stdint.h>

static inline uint32_t fmix32(uint32_t h) {
    h ^= h >> 16;
    h *= 0x85ebca6bu;
    h ^= h >> 13;
    h *= 0xc2b2ae35u;
    h ^= h >> 16;
    return h;
}

static inline float uniform(uint32_t counter, uint32_t k1, uint32_t k2) {
    uint32_t h = fmix32(fmix32(counter ^ k1) + k2);
    return (float)(h >> 8) * (1.0f / 16777216.0f);
}

#define CHUNK 2048

/* For each loser slot j (0..nl-1) with rows losers[j], winners[j]:
 *   v = r1*v + r2*(xw - xl) + phi*r3*(mean - xl); xl = clamp(xl + v, lo, hi)
 * then mean += (sum of the losers' position changes) / n_total. X, V are [N, D] row-major. */
void cso_update(float *X, float *V, float *mean, const int64_t *losers, const int64_t *winners, int64_t nl,
                int64_t D, int64_t n_total, float phi, const float *lo, const float *hi, uint32_t k1, uint32_t k2,
                int threads) {
    int64_t nchunks = (D + CHUNK - 1) / CHUNK;
    float inv_n = 1.0f / (float)n_total;
#pragma omp parallel for schedule(static) num_threads(threads)
    for (int64_t c = 0; c < nchunks; c++) {
        int64_t d0 = c * CHUNK, d1 = d0 + CHUNK < D ? d0 + CHUNK : D;
        float acc[CHUNK];
        for (int64_t d = d0; d < d1; d++) acc[d - d0] = 0.0f;
        for (int64_t j = 0; j < nl; j++) {
            float *xl = X + losers[j] * D;
            float *vl = V + losers[j] * D;
            const float *xw = X + winners[j] * D;
            uint32_t base = (uint32_t)(j * D) * 3u;
            for (int64_t d = d0; d < d1; d++) {
                uint32_t ctr = base + (uint32_t)d * 3u;
                float r1 = uniform(ctr, k1, k2), r2 = uniform(ctr + 1u, k1, k2), r3 = uniform(ctr + 2u, k1, k2);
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
        for (int64_t d = d0; d < d1; d++) mean[d] += acc[d - d0] * inv_n;
    }
}

/* B trajectories; sub [B, 28s, 28s], img [B, 784]; gi [B, 84]; W_ih of trajectory b at
 * swarm + owner[b] * D (pixel-major [784, 84]). Segment (ax, ay) -> (bx, by), radius r (0 = no ink). */
void draw_project(float *sub, float *img, float *gi, const float *swarm, int64_t D, const int64_t *owner,
                  int64_t B, int s, const float *ax, const float *ay, const float *bx, const float *by,
                  const float *r, int project, int threads) {
    const int W = 28 * s;
    const float inv_s = 1.0f / (float)s, inv_ss = 1.0f / (float)(s * s);
#pragma omp parallel for schedule(dynamic, 16) num_threads(threads)
    for (int64_t b = 0; b < B; b++) {
        float rad = r[b];
        if (!(rad > 0.0f)) continue;
        float x0 = ax[b], y0 = ay[b], x1 = bx[b], y1 = by[b];
        float dx = x1 - x0, dy = y1 - y0;
        float l2 = dx * dx + dy * dy;
        float inv_l2 = 1.0f / (l2 > 1e-12f ? l2 : 1e-12f);
        float reach = rad + inv_s;  /* coverage is 0 beyond rad + 1/(2s) */
        int c0 = (int)floorf(fminf(x0, x1) - reach), c1 = (int)floorf(fmaxf(x0, x1) + reach);
        int r0 = (int)floorf(fminf(y0, y1) - reach), r1 = (int)floorf(fmaxf(y0, y1) + reach);
        if (c0 < 0) c0 = 0;
        if (r0 < 0) r0 = 0;
        if (c1 > 27) c1 = 27;
        if (r1 > 27) r1 = 27;
        if (c0 > c1 || r0 > r1) continue;
        float *sb = sub + b * (int64_t)W * W;
        float len = sqrtf(l2);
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
            for (int sx = sx0; sx < sx1; sx++) {
                float px = ((float)sx + 0.5f) * inv_s - x0;
                float t = (px * dx + py * dy) * inv_l2;
                t = t < 0.0f ? 0.0f : (t > 1.0f ? 1.0f : t);
                float ex = px - t * dx, ey = py - t * dy;
                float d = sqrtf(ex * ex + ey * ey);
                float cov = (rad - d) * (float)s + 0.5f;
                cov = cov < 0.0f ? 0.0f : (cov > 1.0f ? 1.0f : cov);
                float *p = sb + (int64_t)sy * W + sx;
                if (cov > *p) *p = cov;
            }
        }
        float *ib = img + b * 784;
        float *g = gi + b * 84;
        const float *w = swarm + owner[b] * D;
        for (int row = r0; row <= r1; row++) {
            for (int col = c0; col <= c1; col++) {
                float acc = 0.0f;
                for (int j = 0; j < s; j++)
                    for (int i = 0; i < s; i++) acc += sb[(int64_t)(row * s + j) * W + col * s + i];
                float nv = acc * inv_ss;
                float delta = nv - ib[row * 28 + col];
                if (delta != 0.0f) {
                    ib[row * 28 + col] = nv;
                    if (project) {
                        const float *wr = w + (int64_t)(row * 28 + col) * 84;
                        for (int q = 0; q < 84; q++) g[q] += wr[q] * delta;
                    }
                }
            }
        }
    }
}
