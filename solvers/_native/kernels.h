/* Shared declarations of the native sparse kernels (see kernels_impl.h for the code).
 *
 * A CSR matrix is (indptr int64 or int32, indices int32, data float32). Dense blocks are row-major with
 * a leading dimension ``ld`` (floats between consecutive rows) and ``nc`` <= 4 used lanes per
 * row. Every kernel works on a range of rows [r0, r1) and is serial: the OpenMP drivers in
 * module.c split the rows into fixed blocks, so results do not depend on the thread count.
 */
#ifndef SOLVERS_NATIVE_KERNELS_H
#define SOLVERS_NATIVE_KERNELS_H

#include <stdint.h>

typedef struct {
    const int64_t *indptr;   /* the row pointers: int64, or (when NULL) indptr32 */
    const int32_t *indices;
    const float *data;
    const int32_t *indptr32; /* int32 row pointers as scipy keeps them (no int64 copy) */
} native_csr;

/* Row pointer i of A: `wide` says which width A holds (A->indptr != NULL); the kernels pass it
 * as a compile-time constant, so their loops carry no test of it. */
#define NATIVE_ROW_PTR(A, i, wide) ((wide) ? (A)->indptr[i] : (int64_t)(A)->indptr32[i])

/* Row pass: t = A x (lanes < nc); if r: t -= r; if res: res = t; if y: y = w o t (w per row
 * when wmode == 1, per lane with leading dimension ldw when wmode == 2, none when 0).
 * Returns the float64 sum of t^2 over the rows and lanes (0 when want_sq is 0). */
typedef double (*native_rowpass_fn)(const native_csr *A, int64_t r0, int64_t r1, int nc,
                                    const float *x, int64_t ldx,
                                    const float *r, int64_t ldr,
                                    float *res, int64_t ldres,
                                    const float *w, int wmode, int64_t ldw,
                                    float *y, int64_t ldy, int want_sq);

/* The momentum of an accelerated projected-gradient step, taken inside the column pass. Buffers
 * a and b have x's leading dimension and are updated in place.
 * NATIVE_FISTA (a = x_prev, b = g_prev): the step starts from y = x + beta (x - x_prev) with the
 *   gradient there taken as g + beta (g - g_prev) (P^T is linear and the row pass's output is
 *   the residual of x), then x_prev <- x, g_prev <- g; sums[2] += <beta (x - x_prev), x_new - x>.
 * NATIVE_POGM (a = u_prev, b = z_prev; Kim & Fessler's proximal optimized gradient method with
 *   per-column steps s): u = x - s g, z = u + beta (u - u_prev) + gamma (u - x)
 *   - beta inv_c_prev (x - z_prev), x_new = fix(clip(z)), then u_prev <- u, z_prev <- z;
 *   sums[2] += <y - x, y - y_prev> / s over columns with s > 0 (the gradient-restart test, y =
 *   u + inv_c (x_new - z) and y_prev = u_prev + inv_c_prev (x - z_prev) its primary iterates). */
#define NATIVE_FISTA 1
#define NATIVE_POGM 2
typedef struct {
    int mode;
    float *a;
    float *b;
    float beta, gamma, inv_c_prev, inv_c;
} native_momentum;

/* Column pass of SART on A = P^T: g = A y; x_new = clip(x - step o g, lower, upper), then the
 * fixed lanes (bit c of fixed_lanes[n]) reset to fixed_values; x is updated in place.
 * sums[0] += ||x_new - x||^2, sums[1] += ||x||^2 (float64). lower / upper are arrays with their
 * leading dimension when non-NULL, else the scalars lo / hi. With mom (NULL: none) the step is
 * an accelerated projected-gradient step instead, see native_momentum. */
typedef void (*native_colpass_fn)(const native_csr *A, int64_t r0, int64_t r1, int nc,
                                  const float *y, int64_t ldy,
                                  float *x, int64_t ldx,
                                  const float *step,
                                  float lo, const float *lower, int64_t ldlo,
                                  float hi, const float *upper, int64_t ldhi,
                                  const uint8_t *fixed_lanes, const float *fixed_values,
                                  int64_t ldfv, const native_momentum *mom, double *sums);

typedef struct {
    const char *name;
    native_rowpass_fn rowpass;
    native_colpass_fn colpass;
} native_isa_table;

extern const native_isa_table native_table_baseline;
/* x86 builds carry an AVX2 + FMA copy (SOLVERS_NATIVE_NO_AVX2 leaves it out, as on other CPUs) */
#if (defined(__x86_64__) || defined(__i386__)) && !defined(SOLVERS_NATIVE_NO_AVX2)
#define SOLVERS_NATIVE_HAVE_AVX2 1
extern const native_isa_table native_table_avx2;
#endif

#endif
