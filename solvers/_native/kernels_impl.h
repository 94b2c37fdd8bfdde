/* The kernels themselves, compiled once per instruction set: kernels_baseline.c includes this
 * file as it is, kernels_avx2.c after ``#pragma GCC target("avx2,fma")``. NATIVE_TABLE names the
 * table of function pointers that module.c dispatches through.
 *
 * Layout: a pixel (a row of x) is ``nc`` <= 4 floats with leading dimension ``ld``. When
 * ld >= 4 (RGB padded to 4 floats, RGBA) each nonzero of the gather is one 16-byte load and one
 * multiply-add of a 4-float vector (GCC vector extensions: SSE on baseline x86-64, FMA on the
 * AVX2 build, NEON or scalar elsewhere); otherwise the lanes are gathered one by one.
 * Two accumulators per row halve the dependency chain of the multiply-adds.
 */
#include <stdint.h>
#include <string.h>

#include "kernels.h"

#ifndef NATIVE_TABLE
#error "define NATIVE_TABLE and NATIVE_ISA_NAME before including kernels_impl.h"
#endif

#if defined(__GNUC__)
#define NATIVE_INLINE static inline __attribute__((always_inline))
#else
#define NATIVE_INLINE static inline
#endif

typedef float native_v4 __attribute__((vector_size(16)));
typedef double native_d4 __attribute__((vector_size(32)));

NATIVE_INLINE native_v4 load4(const float *p) {
    native_v4 v;
    memcpy(&v, p, sizeof v); /* an unaligned 16-byte load; no aliasing assumptions */
    return v;
}

/* acc = row i of A times x. kind 4: x rows are 4 floats (ld 4: RGB padded, RGBA), one 16-byte
 * load and one multiply-add per nonzero; kind 1-3: x rows are `kind` floats, lane by lane. The
 * row stride is a compile-time constant in both, so an index costs a shift, not a multiply. */
NATIVE_INLINE native_v4 gather4(const native_csr *A, int64_t i, const float *x, const int wide) {
    const int32_t *idx = A->indices;
    const float *d = A->data;
    int64_t k = NATIVE_ROW_PTR(A, i, wide);
    const int64_t e = NATIVE_ROW_PTR(A, i + 1, wide);
    native_v4 a0 = {0.0f, 0.0f, 0.0f, 0.0f}, a1 = {0.0f, 0.0f, 0.0f, 0.0f};
    for (; k + 4 <= e; k += 4) {
        a0 += d[k] * load4(x + 4 * (int64_t)idx[k]);
        a1 += d[k + 1] * load4(x + 4 * (int64_t)idx[k + 1]);
        a0 += d[k + 2] * load4(x + 4 * (int64_t)idx[k + 2]);
        a1 += d[k + 3] * load4(x + 4 * (int64_t)idx[k + 3]);
    }
    for (; k < e; k++) a0 += d[k] * load4(x + 4 * (int64_t)idx[k]);
    return a0 + a1;
}

NATIVE_INLINE void gather_lanes(const native_csr *A, int64_t i, const float *x, const int kind, float acc[4],
                                const int wide) {
    const int32_t *idx = A->indices;
    const float *d = A->data;
    int64_t k = NATIVE_ROW_PTR(A, i, wide);
    const int64_t e = NATIVE_ROW_PTR(A, i + 1, wide);
    float a[4] = {0.0f, 0.0f, 0.0f, 0.0f}, b[4] = {0.0f, 0.0f, 0.0f, 0.0f};
    for (; k + 2 <= e; k += 2) {
        const float *x0 = x + kind * (int64_t)idx[k], *x1 = x + kind * (int64_t)idx[k + 1];
        for (int c = 0; c < kind; c++) {
            a[c] += d[k] * x0[c];
            b[c] += d[k + 1] * x1[c];
        }
    }
    if (k < e) {
        const float *x0 = x + kind * (int64_t)idx[k];
        for (int c = 0; c < kind; c++) a[c] += d[k] * x0[c];
    }
    for (int c = 0; c < 4; c++) acc[c] = a[c] + b[c];
}

/* r's row i: 4 floats (ldr 4), or 3 (ldr 3: an RGB target used as its caller stores it, with no
 * padded copy) and a zero fourth lane. */
NATIVE_INLINE native_v4 load_target(const float *r, int64_t i, const int ldr) {
    if (ldr == 4) return load4(r + 4 * i);
    const float *ri = r + 3 * i; /* three scalar loads (a 12-byte memcpy costs a store-forward stall) */
    const native_v4 v = {ri[0], ri[1], ri[2], 0.0f};
    return v;
}

/* Row pass with x rows of 4 floats and every other block of leading dimension 4 (r: 4 or 3).
 * All four lanes are computed and stored: padding lanes of x, r and w are zero (native.py keeps
 * them so), so they stay zero and add nothing to the sum of squares. */
NATIVE_INLINE double rowpass4_impl(const native_csr *A, int64_t r0, int64_t r1, const float *x, const float *r,
                                   float *res, const float *w, int wmode, float *y, int want_sq, const int ldr,
                                   const int wide) {
    double sq = 0.0;
    for (int64_t i = r0; i < r1; i++) {
        native_v4 t = gather4(A, i, x, wide);
        if (r) t -= load_target(r, i, ldr);
        if (res) memcpy(res + 4 * i, &t, sizeof t);
        if (want_sq)
            for (int c = 0; c < 4; c++) sq += (double)t[c] * (double)t[c];
        if (y) {
            native_v4 o = t;
            if (wmode == 1) o = w[i] * t;
            else if (wmode == 2) o = load4(w + 4 * i) * t;
            memcpy(y + 4 * i, &o, sizeof o);
        }
    }
    return sq;
}

NATIVE_INLINE double rowpass4(const native_csr *A, int64_t r0, int64_t r1, const float *x, const float *r,
                              int64_t ldr, float *res, const float *w, int wmode, float *y, int want_sq,
                              const int wide) {
    if (r && ldr == 3) return rowpass4_impl(A, r0, r1, x, r, res, w, wmode, y, want_sq, 3, wide);
    return rowpass4_impl(A, r0, r1, x, r, res, w, wmode, y, want_sq, 4, wide);
}

NATIVE_INLINE double rowpass_lanes(const native_csr *A, int64_t r0, int64_t r1, int nc, const float *x,
                                   int64_t ldx, const float *r, int64_t ldr, float *res, int64_t ldres,
                                   const float *w, int wmode, int64_t ldw, float *y, int64_t ldy,
                                   int want_sq, const int kind, const int wide) {
    double sq = 0.0;
    (void)ldx;
    for (int64_t i = r0; i < r1; i++) {
        float t[4];
        gather_lanes(A, i, x, kind, t, wide);
        if (r) {
            const float *ri = r + i * ldr;
            for (int c = 0; c < nc; c++) t[c] -= ri[c];
        }
        if (res) {
            float *oi = res + i * ldres;
            for (int c = 0; c < nc; c++) oi[c] = t[c];
        }
        if (want_sq)
            for (int c = 0; c < nc; c++) sq += (double)t[c] * (double)t[c];
        if (y) {
            float *yi = y + i * ldy;
            if (wmode == 1) {
                const float wi = w[i];
                for (int c = 0; c < nc; c++) yi[c] = wi * t[c];
            } else if (wmode == 2) {
                const float *wi = w + i * ldw;
                for (int c = 0; c < nc; c++) yi[c] = wi[c] * t[c];
            } else {
                for (int c = 0; c < nc; c++) yi[c] = t[c];
            }
        }
    }
    return sq;
}

NATIVE_INLINE double rowpass_wide(const native_csr *A, int64_t r0, int64_t r1, int nc, const float *x, int64_t ldx,
                                  const float *r, int64_t ldr, float *res, int64_t ldres, const float *w, int wmode,
                                  int64_t ldw, float *y, int64_t ldy, int want_sq, const int wide) {
    const int all4 = ldx == 4 && (!r || ldr == 4 || (ldr == 3 && nc == 3)) && (!res || ldres == 4) &&
                     (!y || ldy == 4) && (wmode != 2 || ldw == 4);
    if (all4) return rowpass4(A, r0, r1, x, r, ldr, res, w, wmode, y, want_sq, wide);
    if (ldx != nc) return -1.0; /* module.c only passes ld == 4 or ld == nc */
    switch (nc) {
    case 1:
        return rowpass_lanes(A, r0, r1, nc, x, ldx, r, ldr, res, ldres, w, wmode, ldw, y, ldy, want_sq, 1, wide);
    case 2:
        return rowpass_lanes(A, r0, r1, nc, x, ldx, r, ldr, res, ldres, w, wmode, ldw, y, ldy, want_sq, 2, wide);
    case 3:
        return rowpass_lanes(A, r0, r1, nc, x, ldx, r, ldr, res, ldres, w, wmode, ldw, y, ldy, want_sq, 3, wide);
    default:
        return rowpass_lanes(A, r0, r1, nc, x, ldx, r, ldr, res, ldres, w, wmode, ldw, y, ldy, want_sq, 4, wide);
    }
}

static double rowpass(const native_csr *A, int64_t r0, int64_t r1, int nc, const float *x, int64_t ldx,
                      const float *r, int64_t ldr, float *res, int64_t ldres, const float *w, int wmode,
                      int64_t ldw, float *y, int64_t ldy, int want_sq) {
    if (A->indptr)
        return rowpass_wide(A, r0, r1, nc, x, ldx, r, ldr, res, ldres, w, wmode, ldw, y, ldy, want_sq, 1);
    return rowpass_wide(A, r0, r1, nc, x, ldx, r, ldr, res, ldres, w, wmode, ldw, y, ldy, want_sq, 0);
}

typedef int32_t native_i4 __attribute__((vector_size(16)));

/* m ? a : b lane by lane (m's lanes all ones or all zeros, as a vector comparison gives) */
NATIVE_INLINE native_v4 select4(native_i4 m, native_v4 a, native_v4 b) {
    native_i4 ai, bi;
    memcpy(&ai, &a, sizeof ai);
    memcpy(&bi, &b, sizeof bi);
    const native_i4 r = (ai & m) | (bi & ~m);
    native_v4 out;
    memcpy(&out, &r, sizeof out);
    return out;
}

/* macros, not functions: a 32-byte vector passed by value is an ABI question on the baseline build */
#define NATIVE_WIDEN4(v) __builtin_convertvector((v), native_d4)
#define NATIVE_SUM4(v) (((v)[0] + (v)[1]) + ((v)[2] + (v)[3]))

/* One column of POGM's column pass with pixels of 4 floats (kind 4): native_momentum's update on
 * all four lanes at once (lanes >= nc are kept zero). Adds ||x_new - x||^2 and ||x||^2 lane by
 * lane to diff4 and old4 and returns the column's restart-test term <y - x, y - y_prev> / s. */
NATIVE_INLINE double pogm_column4(native_v4 g, float *xn, float *pa, float *pb, float s, native_v4 lo4,
                                  native_v4 hi4, unsigned fixed, const float *fv, native_i4 used,
                                  const native_momentum *mom, native_d4 *diff4, native_d4 *old4) {
    static const native_i4 lane_bits[16] = {
        {0, 0, 0, 0},   {-1, 0, 0, 0},   {0, -1, 0, 0},   {-1, -1, 0, 0},   {0, 0, -1, 0},   {-1, 0, -1, 0},
        {0, -1, -1, 0}, {-1, -1, -1, 0}, {0, 0, 0, -1},   {-1, 0, 0, -1},   {0, -1, 0, -1},  {-1, -1, 0, -1},
        {0, 0, -1, -1}, {-1, 0, -1, -1}, {0, -1, -1, -1}, {-1, -1, -1, -1}};
    const float beta = mom->beta, gamma = mom->gamma, inv_c_prev = mom->inv_c_prev, inv_c = mom->inv_c;
    const native_v4 x = load4(xn), u_prev = load4(pa), z_prev = load4(pb);
    const native_v4 u = x - s * g;
    const native_v4 z = u + beta * (u - u_prev) + gamma * (u - x) - (beta * inv_c_prev) * (x - z_prev);
    /* np.clip order (maximum with lower, then minimum with upper; NaN propagates), then fix */
    native_v4 v = select4(z < lo4, lo4, z);
    v = select4(v > hi4, hi4, v);
    if (fixed) v = select4(lane_bits[fixed & 15u], load4(fv), v);
    const native_v4 zero = {0.0f, 0.0f, 0.0f, 0.0f};
    v = select4(used, v, zero);
    const native_v4 y = u + inv_c * (v - z), y_prev = u_prev + inv_c_prev * (x - z_prev);
    memcpy(xn, &v, sizeof v);
    memcpy(pa, &u, sizeof u);
    memcpy(pb, &z, sizeof z);
    const native_d4 xd = NATIVE_WIDEN4(x), yd = NATIVE_WIDEN4(y), dv = NATIVE_WIDEN4(v) - xd;
    const native_d4 restart = (yd - xd) * (yd - NATIVE_WIDEN4(y_prev));
    *diff4 += dv * dv;
    *old4 += xd * xd;
    return s > 0.0f ? NATIVE_SUM4(restart) / (double)s : 0.0;
}

NATIVE_INLINE void colpass_impl(const native_csr *A, int64_t r0, int64_t r1, int nc, const float *y,
                                int64_t ldy, float *x, int64_t ldx, const float *step, float lo,
                                const float *lower, int64_t ldlo, float hi, const float *upper,
                                int64_t ldhi, const uint8_t *fixed_lanes, const float *fixed_values,
                                int64_t ldfv, const native_momentum *mom, double *sums, const int kind,
                                const int mode, const int wide) {
    (void)ldy; /* implied by kind: 4 (padded) or nc; mode: 0 (SART), NATIVE_FISTA or NATIVE_POGM,
                * compile-time so that SART's pass has no momentum work in its loop */
    const float beta = mode ? mom->beta : 0.0f, gamma = mode == NATIVE_POGM ? mom->gamma : 0.0f;
    const float inv_c_prev = mode == NATIVE_POGM ? mom->inv_c_prev : 0.0f;
    const float inv_c = mode == NATIVE_POGM ? mom->inv_c : 0.0f;
    double diff_sq = 0.0, old_sq = 0.0, dot = 0.0;
    if (mode == NATIVE_POGM && kind == 4) { /* the RGB(A) path: all lanes as one vector */
        native_d4 diff4 = {0.0, 0.0, 0.0, 0.0}, old4 = {0.0, 0.0, 0.0, 0.0};
        const native_i4 used = {-1, nc > 1 ? -1 : 0, nc > 2 ? -1 : 0, nc > 3 ? -1 : 0};
        const native_v4 lo4 = {lo, lo, lo, lo}, hi4 = {hi, hi, hi, hi};
        for (int64_t n = r0; n < r1; n++) {
            const native_v4 g = gather4(A, n, y, wide);
            const unsigned fixed = fixed_lanes ? fixed_lanes[n] : 0u;
            dot += pogm_column4(g, x + n * ldx, mom->a + n * ldx, mom->b + n * ldx, step[n],
                                lower ? load4(lower + n * ldlo) : lo4, upper ? load4(upper + n * ldhi) : hi4,
                                fixed, fixed ? fixed_values + n * ldfv : NULL, used, mom, &diff4, &old4);
        }
        sums[0] += NATIVE_SUM4(diff4);
        sums[1] += NATIVE_SUM4(old4);
        sums[2] += dot;
        return;
    }
    for (int64_t n = r0; n < r1; n++) {
        float g[4];
        if (kind == 4) {
            const native_v4 gv = gather4(A, n, y, wide);
            memcpy(g, &gv, sizeof g);
        } else {
            gather_lanes(A, n, y, kind, g, wide);
        }
        float *xn = x + n * ldx;
        const float s = step[n];
        const unsigned fixed = fixed_lanes ? fixed_lanes[n] : 0u;
        float *pa = mode ? mom->a + n * ldx : NULL, *pb = mode ? mom->b + n * ldx : NULL;
        double column_dot = 0.0; /* POGM's restart test of this column, divided by s once */
        for (int c = 0; c < nc; c++) {
            const float old = xn[c];
            float v, delta = 0.0f, u = 0.0f, z = 0.0f;
            if (mode == NATIVE_FISTA) {
                /* the extrapolated point, as NumPy's delta = beta (x - x_prev); x + delta, and
                 * its gradient from this one and the previous one (no residual momentum pass) */
                delta = beta * (old - pa[c]);
                const float gc = g[c] + beta * (g[c] - pb[c]);
                pb[c] = g[c];
                v = (old + delta) - s * gc;
            } else if (mode == NATIVE_POGM) {
                u = old - s * g[c];
                z = u + beta * (u - pa[c]) + gamma * (u - old) - beta * inv_c_prev * (old - pb[c]);
                v = z;
            } else {
                v = old - s * g[c];
            }
            /* np.clip order: maximum with lower, then minimum with upper; NaN propagates */
            const float l = lower ? lower[n * ldlo + c] : lo;
            const float h = upper ? upper[n * ldhi + c] : hi;
            v = v < l ? l : v;
            v = v > h ? h : v;
            if (fixed & (1u << c)) v = fixed_values[n * ldfv + c];
            if (mode == NATIVE_FISTA) {
                pa[c] = old;
            } else if (mode == NATIVE_POGM) {
                const float y_new = u + inv_c * (v - z);
                const float y_prev = pa[c] + inv_c_prev * (old - pb[c]);
                column_dot += ((double)y_new - (double)old) * ((double)y_new - (double)y_prev);
                pa[c] = u;
                pb[c] = z;
            }
            xn[c] = v;
            const double dv = (double)v - (double)old;
            diff_sq += dv * dv;
            old_sq += (double)old * (double)old;
            if (mode == NATIVE_FISTA) dot += (double)delta * dv;
        }
        if (mode == NATIVE_POGM && s > 0.0f) dot += column_dot / (double)s;
    }
    sums[0] += diff_sq;
    sums[1] += old_sq;
    sums[2] += dot;
}

NATIVE_INLINE void colpass_kind(const native_csr *A, int64_t r0, int64_t r1, int nc, const float *y,
                                int64_t ldy, float *x, int64_t ldx, const float *step, float lo,
                                const float *lower, int64_t ldlo, float hi, const float *upper,
                                int64_t ldhi, const uint8_t *fixed_lanes, const float *fixed_values,
                                int64_t ldfv, const native_momentum *mom, double *sums, const int kind,
                                const int wide) {
    const int mode = mom ? mom->mode : 0;
    if (mode == NATIVE_FISTA)
        colpass_impl(A, r0, r1, nc, y, ldy, x, ldx, step, lo, lower, ldlo, hi, upper, ldhi, fixed_lanes,
                     fixed_values, ldfv, mom, sums, kind, NATIVE_FISTA, wide);
    else if (mode == NATIVE_POGM)
        colpass_impl(A, r0, r1, nc, y, ldy, x, ldx, step, lo, lower, ldlo, hi, upper, ldhi, fixed_lanes,
                     fixed_values, ldfv, mom, sums, kind, NATIVE_POGM, wide);
    else
        colpass_impl(A, r0, r1, nc, y, ldy, x, ldx, step, lo, lower, ldlo, hi, upper, ldhi, fixed_lanes,
                     fixed_values, ldfv, NULL, sums, kind, 0, wide);
}

NATIVE_INLINE void colpass_wide(const native_csr *A, int64_t r0, int64_t r1, int nc, const float *y, int64_t ldy,
                                float *x, int64_t ldx, const float *step, float lo, const float *lower, int64_t ldlo,
                                float hi, const float *upper, int64_t ldhi, const uint8_t *fixed_lanes,
                                const float *fixed_values, int64_t ldfv, const native_momentum *mom, double *sums,
                                const int wide) {
    switch (ldy == 4 ? 4 : nc) {
    case 1:
        colpass_kind(A, r0, r1, nc, y, ldy, x, ldx, step, lo, lower, ldlo, hi, upper, ldhi, fixed_lanes,
                     fixed_values, ldfv, mom, sums, 1, wide);
        break;
    case 2:
        colpass_kind(A, r0, r1, nc, y, ldy, x, ldx, step, lo, lower, ldlo, hi, upper, ldhi, fixed_lanes,
                     fixed_values, ldfv, mom, sums, 2, wide);
        break;
    case 3:
        colpass_kind(A, r0, r1, nc, y, ldy, x, ldx, step, lo, lower, ldlo, hi, upper, ldhi, fixed_lanes,
                     fixed_values, ldfv, mom, sums, 3, wide);
        break;
    default:
        colpass_kind(A, r0, r1, nc, y, ldy, x, ldx, step, lo, lower, ldlo, hi, upper, ldhi, fixed_lanes,
                     fixed_values, ldfv, mom, sums, 4, wide);
    }
}

static void colpass(const native_csr *A, int64_t r0, int64_t r1, int nc, const float *y, int64_t ldy,
                    float *x, int64_t ldx, const float *step, float lo, const float *lower, int64_t ldlo,
                    float hi, const float *upper, int64_t ldhi, const uint8_t *fixed_lanes,
                    const float *fixed_values, int64_t ldfv, const native_momentum *mom, double *sums) {
    if (A->indptr)
        colpass_wide(A, r0, r1, nc, y, ldy, x, ldx, step, lo, lower, ldlo, hi, upper, ldhi, fixed_lanes, fixed_values,
                     ldfv, mom, sums, 1);
    else
        colpass_wide(A, r0, r1, nc, y, ldy, x, ldx, step, lo, lower, ldlo, hi, upper, ldhi, fixed_lanes, fixed_values,
                     ldfv, mom, sums, 0);
}

const native_isa_table NATIVE_TABLE = {NATIVE_ISA_NAME, rowpass, colpass};
