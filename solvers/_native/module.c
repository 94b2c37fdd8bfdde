/* solvers._native._kernels: the CPython face of the native sparse kernels.
 *
 * Private: solvers/native.py validates shapes, dtypes and indices and is the public API. This
 * module checks only what memory safety needs (buffer lengths against the sizes it is told).
 *
 * Parallelism: every pass splits its rows into fixed blocks of NATIVE_BLOCK rows; threads take
 * blocks (OpenMP, dynamic schedule) and each block's float64 partial sum lands in its own slot,
 * summed in block order afterwards, so results are bit-identical for every thread count. With
 * one thread no OpenMP region is entered at all (which also keeps a forked child safe, see
 * native.py). The GIL is released while a pass runs.
 *
 * ISA: a table of function pointers per instruction set (kernels_baseline.c, kernels_avx2.c),
 * chosen at import by CPU detection and switchable with set_isa().
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#ifdef _OPENMP
#include <omp.h>
#endif

/* Subnormal floats: a converging iterate next to a bound, and its residual, pick up values below
 * FLT_MIN, and on x86 every arithmetic operation on one costs a microcode assist (a POGM step on
 * the 1-pupil prototype took 5.2 ms instead of 3.9 with a few thousand of them in x and the
 * residual). Each thread of a pass flushes them to zero (MXCSR's FTZ and DAZ bits) and restores
 * its own mode afterwards, so the caller's floating-point environment is unchanged. */
#if defined(__x86_64__) || defined(_M_X64) || (defined(__i386__) && defined(__SSE__))
#include <xmmintrin.h>
static unsigned flush_subnormals(void) {
    const unsigned mode = _mm_getcsr();
    _mm_setcsr(mode | 0x8040u); /* FTZ (bit 15) | DAZ (bit 6) */
    return mode;
}
static void restore_subnormals(unsigned mode) { _mm_setcsr(mode); }
#else
static unsigned flush_subnormals(void) { return 0u; }
static void restore_subnormals(unsigned mode) { (void)mode; }
#endif

#include "kernels.h"

#define NATIVE_BLOCK 256
/* Below this many stored entries in one call, waking the other threads costs more than they
 * save (measured: a 300 x 200 SART step took 4x longer on 2 threads than on 1 on a loaded
 * machine): run on one thread. Results do not depend on it (fixed blocks, see drive()). */
#define NATIVE_MIN_PARALLEL_NNZ 65536

static const native_isa_table *g_table = &native_table_baseline;
static int g_threads = 1;
static int g_omp_used = 0; /* a multi-threaded region has run in this process */

static int isa_supported(const char *name) {
    if (strcmp(name, "baseline") == 0) return 1;
#ifdef SOLVERS_NATIVE_HAVE_AVX2
    if (strcmp(name, "avx2") == 0) {
#if defined(__GNUC__)
        __builtin_cpu_init();
        return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
#else
        return 0;
#endif
    }
#endif
    return 0;
}

static const native_isa_table *isa_table(const char *name) {
#ifdef SOLVERS_NATIVE_HAVE_AVX2
    if (strcmp(name, "avx2") == 0) return &native_table_avx2;
#endif
    (void)name;
    return &native_table_baseline;
}

/* ------------------------------------------------------------------------------ buffers */

/* Get a C-contiguous buffer of at least need_bytes (None -> NULL when optional). */
static int get_buffer(PyObject *obj, Py_buffer *view, int writable, int optional, const char *what,
                      Py_ssize_t need_bytes) {
    view->obj = NULL;
    view->buf = NULL;
    if (obj == Py_None) {
        if (optional) return 0;
        PyErr_Format(PyExc_TypeError, "%s must not be None", what);
        return -1;
    }
    if (PyObject_GetBuffer(obj, view, (writable ? PyBUF_WRITABLE : 0) | PyBUF_C_CONTIGUOUS) < 0) return -1;
    if (view->len < need_bytes) {
        PyErr_Format(PyExc_ValueError, "%s holds %zd bytes, the kernel needs %zd", what, view->len,
                     need_bytes);
        PyBuffer_Release(view);
        view->obj = NULL;
        view->buf = NULL;
        return -1;
    }
    return 0;
}

static void release(Py_buffer *views, int count) {
    for (int i = 0; i < count; i++)
        if (views[i].obj) PyBuffer_Release(&views[i]);
}

/* Bytes a block of `rows` rows with leading dimension ld and nc used lanes spans; wide loads
 * (ld >= 4) read 4 floats of every row. */
static Py_ssize_t block_bytes(int64_t rows, int64_t ld, int nc, int wide_reads) {
    if (rows <= 0) return 0;
    const int64_t last = wide_reads && ld >= 4 ? 4 : nc;
    return (Py_ssize_t)(((rows - 1) * ld + last) * (int64_t)sizeof(float));
}

/* Check the CSR arrays: int64 or int32 row pointers (itemsize 8 or 4), rows + 1 of them from 0,
 * and indices / data holding the last one. Monotonicity and column indices are checked by
 * native.py, once, when the matrix is built. */
static int check_csr(Py_buffer *indptr, Py_buffer *indices, Py_buffer *data, int64_t rows) {
    const Py_ssize_t width = indptr->itemsize;
    if (width != 8 && width != 4) {
        PyErr_Format(PyExc_ValueError, "indptr must be int64 or int32, got items of %zd bytes", width);
        return -1;
    }
    if (indptr->len < (Py_ssize_t)(rows + 1) * width) {
        PyErr_Format(PyExc_ValueError, "indptr holds %zd bytes, %lld rows need %lld", indptr->len,
                     (long long)rows, (long long)((rows + 1) * width));
        return -1;
    }
    const int64_t first = width == 8 ? ((const int64_t *)indptr->buf)[0] : ((const int32_t *)indptr->buf)[0];
    const int64_t nnz = width == 8 ? ((const int64_t *)indptr->buf)[rows] : ((const int32_t *)indptr->buf)[rows];
    if (first != 0 || nnz < 0 || indices->len < (Py_ssize_t)(nnz * sizeof(int32_t)) ||
        data->len < (Py_ssize_t)(nnz * sizeof(float))) {
        PyErr_SetString(PyExc_ValueError, "indptr does not match indices / data");
        return -1;
    }
    return 0;
}

/* The matrix of buffers v[0..2] (indptr, indices, data), checked by check_csr. */
static native_csr csr_of(const Py_buffer v[3]) {
    const int wide = v[0].itemsize == 8;
    const native_csr A = {wide ? (const int64_t *)v[0].buf : NULL, (const int32_t *)v[1].buf,
                          (const float *)v[2].buf, wide ? NULL : (const int32_t *)v[0].buf};
    return A;
}

/* ------------------------------------------------------------------------------ drivers */

typedef struct {
    const native_isa_table *table;
    native_csr A;
    int64_t rows;
    int nc;
    const float *x;
    int64_t ldx;
    const float *r;
    int64_t ldr;
    float *res;
    int64_t ldres;
    const float *w;
    int wmode;
    int64_t ldw;
    float *y;
    int64_t ldy;
    int want_sq;
} rowpass_args;

typedef struct {
    const native_isa_table *table;
    native_csr A;
    int64_t rows;
    int nc;
    const float *y;
    int64_t ldy;
    float *x;
    int64_t ldx;
    const float *step;
    float lo;
    const float *lower;
    int64_t ldlo;
    float hi;
    const float *upper;
    int64_t ldhi;
    const uint8_t *fixed_lanes;
    const float *fixed_values;
    int64_t ldfv;
    native_momentum mom; /* the projected gradient's momentum (mode 0: none), see kernels.h */
} colpass_args;

static int64_t n_blocks(int64_t rows) { return (rows + NATIVE_BLOCK - 1) / NATIVE_BLOCK; }

static double rowpass_block(const rowpass_args *a, int64_t b) {
    const int64_t r0 = b * NATIVE_BLOCK, r1 = r0 + NATIVE_BLOCK < a->rows ? r0 + NATIVE_BLOCK : a->rows;
    return a->table->rowpass(&a->A, r0, r1, a->nc, a->x, a->ldx, a->r, a->ldr, a->res, a->ldres, a->w, a->wmode,
                             a->ldw, a->y, a->ldy, a->want_sq);
}

static void colpass_block(const colpass_args *a, int64_t b, double *part) {
    const int64_t r0 = b * NATIVE_BLOCK, r1 = r0 + NATIVE_BLOCK < a->rows ? r0 + NATIVE_BLOCK : a->rows;
    a->table->colpass(&a->A, r0, r1, a->nc, a->y, a->ldy, a->x, a->ldx, a->step, a->lo, a->lower, a->ldlo, a->hi,
                      a->upper, a->ldhi, a->fixed_lanes, a->fixed_values, a->ldfv, a->mom.mode ? &a->mom : NULL,
                      part);
}

/* Run a column pass (cp, may be NULL) and then a row pass (rp, may be NULL) -- one SART step when
 * both are given -- in a single parallel region: the worker threads wake once per step, and the
 * implicit barrier of the first loop orders the passes. Each block's partial sums go to their own
 * slot and are added in block order: the result does not depend on the thread count.
 * out[0], out[1]: the column pass's sums; out[2]: the row pass's. Returns -1 when out of memory. */
static int drive(const colpass_args *cp, const rowpass_args *rp, int threads,
                 double out[4]) {
    const int64_t nc_blocks = cp ? n_blocks(cp->rows) : 0, nr_blocks = rp ? n_blocks(rp->rows) : 0;
    double *cpart = (double *)calloc((size_t)(3 * nc_blocks + nr_blocks + 1), sizeof(double));
    if (!cpart) return -1;
    double *rpart = cpart + 3 * nc_blocks;
    const int64_t work = (cp ? NATIVE_ROW_PTR(&cp->A, cp->rows, cp->A.indptr != NULL) : 0) +
                         (rp ? NATIVE_ROW_PTR(&rp->A, rp->rows, rp->A.indptr != NULL) : 0);
    if (work < NATIVE_MIN_PARALLEL_NNZ) threads = 1;
#ifdef _OPENMP
    if (threads > 1 && nc_blocks + nr_blocks > 1) {
        g_omp_used = 1;
#pragma omp parallel num_threads(threads)
        {
            const unsigned mode = flush_subnormals();
#pragma omp for schedule(dynamic, 4)
            for (int64_t b = 0; b < nc_blocks; b++) colpass_block(cp, b, cpart + 3 * b);
#pragma omp for schedule(dynamic, 4)
            for (int64_t b = 0; b < nr_blocks; b++) rpart[b] = rowpass_block(rp, b);
            restore_subnormals(mode);
        }
    } else
#endif
    {
        (void)threads; /* one thread: no OpenMP region at all (fork safety, see native.py) */
        const unsigned mode = flush_subnormals();
        for (int64_t b = 0; b < nc_blocks; b++) colpass_block(cp, b, cpart + 3 * b);
        for (int64_t b = 0; b < nr_blocks; b++) rpart[b] = rowpass_block(rp, b);
        restore_subnormals(mode);
    }
    out[0] = out[1] = out[2] = out[3] = 0.0;
    for (int64_t b = 0; b < nc_blocks; b++) {
        out[0] += cpart[3 * b];
        out[1] += cpart[3 * b + 1];
        out[3] += cpart[3 * b + 2];
    }
    for (int64_t b = 0; b < nr_blocks; b++) out[2] += rpart[b];
    free(cpart);
    return 0;
}

/* ------------------------------------------------------------------------------ Python API */

/* The kernels take rows of `nc` floats either packed (ld == nc) or padded to 4 (ld == 4), the
 * same layout for every block of one call. */
static int check_lanes(int nc, int64_t ld, const char *what) {
    if (nc < 1 || nc > 4 || (ld != nc && ld != 4)) {
        PyErr_Format(PyExc_ValueError, "%s: need 1 <= nc <= 4 and ld == nc or ld == 4, got nc=%d ld=%lld",
                     what, nc, (long long)ld);
        return -1;
    }
    return 0;
}

static int check_same_ld(int64_t ld, int64_t other, int present, const char *what) {
    if (present && other != ld) {
        PyErr_Format(PyExc_ValueError, "%s: leading dimension %lld differs from x's %lld", what, (long long)other,
                     (long long)ld);
        return -1;
    }
    return 0;
}

#define ROWPASS_BUFFERS 8
#define COLPASS_BUFFERS 12

/* Parse rowpass's argument tuple into `a`, holding its buffers in v (released by the caller,
 * also on error). */
static int parse_rowpass(PyObject *args, rowpass_args *a, Py_buffer v[ROWPASS_BUFFERS]) {
    PyObject *o_indptr, *o_indices, *o_data, *o_x, *o_r, *o_res, *o_w, *o_y;
    long long rows, n_x, ldx, ldr, ldres, ldw, ldy;
    int nc, wmode, want_sq;
    memset(v, 0, ROWPASS_BUFFERS * sizeof(Py_buffer));
    if (!PyArg_ParseTuple(args, "OOOLiOLLOLOLOiLOLp", &o_indptr, &o_indices, &o_data, &rows, &nc, &o_x, &n_x,
                          &ldx, &o_r, &ldr, &o_res, &ldres, &o_w, &wmode, &ldw, &o_y, &ldy, &want_sq))
        return -1;
    if (rows < 0 || n_x < 0) {
        PyErr_SetString(PyExc_ValueError, "negative size");
        return -1;
    }
    if (check_lanes(nc, ldx, "x") < 0) return -1;
    if (wmode < 0 || wmode > 2) {
        PyErr_Format(PyExc_ValueError, "wmode must be 0, 1 or 2, got %d", wmode);
        return -1;
    }
    /* r alone may also be unpadded RGB beside padded rows (ldr 3, ldx 4): a target as stored */
    const int r_unpadded = o_r != Py_None && ldx == 4 && nc == 3 && ldr == 3;
    if ((!r_unpadded && check_same_ld(ldx, ldr, o_r != Py_None, "r") < 0) ||
        check_same_ld(ldx, ldres, o_res != Py_None, "res") < 0 ||
        check_same_ld(ldx, ldy, o_y != Py_None, "y") < 0 ||
        check_same_ld(ldx, ldw, o_w != Py_None && wmode == 2, "w") < 0)
        return -1;
    if (get_buffer(o_indptr, &v[0], 0, 0, "indptr", 0) < 0 || get_buffer(o_indices, &v[1], 0, 0, "indices", 0) < 0 ||
        get_buffer(o_data, &v[2], 0, 0, "data", 0) < 0 ||
        get_buffer(o_x, &v[3], 0, 0, "x", block_bytes(n_x, ldx, nc, 1)) < 0 ||
        get_buffer(o_r, &v[4], 0, 1, "r", block_bytes(rows, ldr, nc, 0)) < 0 ||
        get_buffer(o_res, &v[5], 1, 1, "res", block_bytes(rows, ldres, nc, 0)) < 0 ||
        get_buffer(o_w, &v[6], 0, 1, "w", wmode == 2 ? block_bytes(rows, ldw, nc, 0) : (Py_ssize_t)(rows * 4)) < 0 ||
        get_buffer(o_y, &v[7], 1, 1, "y", block_bytes(rows, ldy, nc, 0)) < 0 ||
        check_csr(&v[0], &v[1], &v[2], rows) < 0)
        return -1;
    if (v[7].buf && wmode != 0 && !v[6].buf) {
        PyErr_Format(PyExc_ValueError, "wmode %d needs w", wmode);
        return -1;
    }
    rowpass_args parsed = {g_table,
                           csr_of(v),
                           rows, nc, (const float *)v[3].buf, ldx, (const float *)v[4].buf, ldr, (float *)v[5].buf,
                           ldres, (const float *)v[6].buf, v[6].buf ? wmode : 0, ldw, (float *)v[7].buf, ldy,
                           want_sq};
    *a = parsed;
    return 0;
}

static int parse_colpass(PyObject *args, colpass_args *a, Py_buffer v[COLPASS_BUFFERS]) {
    PyObject *o_indptr, *o_indices, *o_data, *o_y, *o_x, *o_step, *o_lower, *o_upper, *o_fl, *o_fv,
        *o_mom_a = Py_None, *o_mom_b = Py_None;
    long long rows, n_y, ldy, ldx, ldlo, ldhi, ldfv;
    int nc;
    double lo, hi, beta = 0.0, gamma = 0.0, inv_c_prev = 0.0, inv_c = 0.0;
    int mode = NATIVE_FISTA;
    memset(v, 0, COLPASS_BUFFERS * sizeof(Py_buffer));
    if (!PyArg_ParseTuple(args, "OOOLiOLLOLOdOLdOLOOL|OOdiddd", &o_indptr, &o_indices, &o_data, &rows, &nc, &o_y, &n_y,
                          &ldy, &o_x, &ldx, &o_step, &lo, &o_lower, &ldlo, &hi, &o_upper, &ldhi, &o_fl, &o_fv, &ldfv,
                          &o_mom_a, &o_mom_b, &beta, &mode, &gamma, &inv_c_prev, &inv_c))
        return -1;
    if (rows < 0 || n_y < 0) {
        PyErr_SetString(PyExc_ValueError, "negative size");
        return -1;
    }
    if (check_lanes(nc, ldy, "y") < 0 || check_same_ld(ldy, ldx, 1, "x") < 0 ||
        check_same_ld(ldy, ldlo, o_lower != Py_None, "lower") < 0 ||
        check_same_ld(ldy, ldhi, o_upper != Py_None, "upper") < 0 ||
        check_same_ld(ldy, ldfv, o_fl != Py_None, "fixed_values") < 0)
        return -1;
    if (get_buffer(o_indptr, &v[0], 0, 0, "indptr", 0) < 0 || get_buffer(o_indices, &v[1], 0, 0, "indices", 0) < 0 ||
        get_buffer(o_data, &v[2], 0, 0, "data", 0) < 0 ||
        get_buffer(o_y, &v[3], 0, 0, "y", block_bytes(n_y, ldy, nc, 1)) < 0 ||
        /* padded rows (ld 4) are read and written whole by POGM's vector path: 4 floats each */
        get_buffer(o_x, &v[4], 1, 0, "x", block_bytes(rows, ldx, nc, 1)) < 0 ||
        get_buffer(o_step, &v[5], 0, 0, "step", (Py_ssize_t)(rows * 4)) < 0 ||
        get_buffer(o_lower, &v[6], 0, 1, "lower", block_bytes(rows, ldlo, nc, 1)) < 0 ||
        get_buffer(o_upper, &v[7], 0, 1, "upper", block_bytes(rows, ldhi, nc, 1)) < 0 ||
        get_buffer(o_fl, &v[8], 0, 1, "fixed_lanes", (Py_ssize_t)rows) < 0 ||
        (v[8].buf && get_buffer(o_fv, &v[9], 0, 0, "fixed_values", block_bytes(rows, ldfv, nc, 1)) < 0) ||
        get_buffer(o_mom_a, &v[10], 1, 1, "momentum buffer a", block_bytes(rows, ldx, nc, 1)) < 0 ||
        get_buffer(o_mom_b, &v[11], 1, 1, "momentum buffer b", block_bytes(rows, ldx, nc, 1)) < 0 ||
        check_csr(&v[0], &v[1], &v[2], rows) < 0)
        return -1;
    if ((v[10].buf == NULL) != (v[11].buf == NULL) || (mode != NATIVE_FISTA && mode != NATIVE_POGM)) {
        PyErr_SetString(PyExc_ValueError, "colpass: the momentum needs both of its buffers and mode 1 or 2");
        return -1;
    }
    colpass_args parsed = {g_table,
                           csr_of(v),
                           rows, nc, (const float *)v[3].buf, ldy, (float *)v[4].buf, ldx, (const float *)v[5].buf,
                           (float)lo, (const float *)v[6].buf, ldlo, (float)hi, (const float *)v[7].buf, ldhi,
                           (const uint8_t *)v[8].buf, (const float *)v[9].buf, ldfv,
                           {v[10].buf ? mode : 0, (float *)v[10].buf, (float *)v[11].buf, (float)beta, (float)gamma,
                            (float)inv_c_prev, (float)inv_c}};
    *a = parsed;
    return 0;
}

PyDoc_STRVAR(rowpass_doc,
             "rowpass(indptr, indices, data, rows, nc, x, n_x, ldx, r, ldr, res, ldres, w, wmode, ldw, y, ldy, "
             "want_sq) -> float\n\n"
             "t = A x (- r); res = t; y = w o t; returns sum(t**2) in float64 (0 unless want_sq).");

static PyObject *py_rowpass(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer v[ROWPASS_BUFFERS];
    rowpass_args a;
    if (parse_rowpass(args, &a, v) < 0) {
        release(v, ROWPASS_BUFFERS);
        return NULL;
    }
    const int threads = g_threads;
    double out[4];
    int rc;
    Py_BEGIN_ALLOW_THREADS
    rc = drive(NULL, &a, threads, out);
    Py_END_ALLOW_THREADS
    release(v, ROWPASS_BUFFERS);
    if (rc < 0) return PyErr_NoMemory();
    return PyFloat_FromDouble(out[2]);
}

PyDoc_STRVAR(colpass_doc,
             "colpass(indptr, indices, data, rows, nc, y, n_y, ldy, x, ldx, step, lo, lower, ldlo, hi, upper, ldhi, "
             "fixed_lanes, fixed_values, ldfv[, a, b, beta, mode, gamma, inv_c_prev, inv_c]) -> (diff_sq, old_sq[, dot])"
             "\n\nSART's second pass on A = P^T, in place on x; with buffers a and b, an accelerated projected-gradient "
             "step: mode 1 FISTA (a = x_prev, b = g_prev), 2 POGM (a = u_prev, b = z_prev), see kernels.h.");

static PyObject *py_colpass(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer v[COLPASS_BUFFERS];
    colpass_args a;
    if (parse_colpass(args, &a, v) < 0) {
        release(v, COLPASS_BUFFERS);
        return NULL;
    }
    const int threads = g_threads;
    double out[4];
    int rc;
    Py_BEGIN_ALLOW_THREADS
    rc = drive(&a, NULL, threads, out);
    Py_END_ALLOW_THREADS
    release(v, COLPASS_BUFFERS);
    if (rc < 0) return PyErr_NoMemory();
    if (a.mom.mode) return Py_BuildValue("(ddd)", out[0], out[1], out[3]);
    return Py_BuildValue("(dd)", out[0], out[1]);
}

PyDoc_STRVAR(sart_step_doc,
             "sart_step(colpass_args, rowpass_args) -> (diff_sq, old_sq, sq[, dot])\n\n"
             "colpass(*colpass_args) then rowpass(*rowpass_args) in one parallel region (one SART step).");

static PyObject *py_sart_step(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *c_args, *r_args;
    if (!PyArg_ParseTuple(args, "O!O!", &PyTuple_Type, &c_args, &PyTuple_Type, &r_args)) return NULL;
    Py_buffer cv[COLPASS_BUFFERS], rv[ROWPASS_BUFFERS];
    colpass_args ca;
    rowpass_args ra;
    memset(rv, 0, sizeof rv);
    if (parse_colpass(c_args, &ca, cv) < 0 || parse_rowpass(r_args, &ra, rv) < 0) {
        release(cv, COLPASS_BUFFERS);
        release(rv, ROWPASS_BUFFERS);
        return NULL;
    }
    const int threads = g_threads;
    double out[4];
    int rc;
    Py_BEGIN_ALLOW_THREADS
    rc = drive(&ca, &ra, threads, out);
    Py_END_ALLOW_THREADS
    release(cv, COLPASS_BUFFERS);
    release(rv, ROWPASS_BUFFERS);
    if (rc < 0) return PyErr_NoMemory();
    if (ca.mom.mode) return Py_BuildValue("(dddd)", out[0], out[1], out[2], out[3]);
    return Py_BuildValue("(ddd)", out[0], out[1], out[2]);
}

static PyObject *py_set_threads(PyObject *self, PyObject *arg) {
    (void)self;
    long n = PyLong_AsLong(arg);
    if (n == -1 && PyErr_Occurred()) return NULL;
    if (n < 1) return PyErr_Format(PyExc_ValueError, "threads must be >= 1, got %ld", n);
#ifdef _OPENMP
    g_threads = (int)(n > 4096 ? 4096 : n);
#else
    g_threads = 1;
#endif
    return PyLong_FromLong(g_threads);
}

static PyObject *py_get_threads(PyObject *self, PyObject *unused) {
    (void)self;
    (void)unused;
    return PyLong_FromLong(g_threads);
}

static PyObject *py_set_isa(PyObject *self, PyObject *arg) {
    (void)self;
    const char *name = PyUnicode_AsUTF8(arg);
    if (!name) return NULL;
    if (!isa_supported(name)) return PyErr_Format(PyExc_ValueError, "instruction set %s is not available here", name);
    g_table = isa_table(name);
    return PyUnicode_FromString(g_table->name);
}

static PyObject *py_get_isa(PyObject *self, PyObject *unused) {
    (void)self;
    (void)unused;
    return PyUnicode_FromString(g_table->name);
}

static PyObject *py_isa_supported(PyObject *self, PyObject *arg) {
    (void)self;
    const char *name = PyUnicode_AsUTF8(arg);
    if (!name) return NULL;
    return PyBool_FromLong(isa_supported(name));
}

static PyObject *py_omp_used(PyObject *self, PyObject *unused) {
    (void)self;
    (void)unused;
    return PyBool_FromLong(g_omp_used);
}

static PyMethodDef methods[] = {
    {"rowpass", py_rowpass, METH_VARARGS, rowpass_doc},
    {"colpass", py_colpass, METH_VARARGS, colpass_doc},
    {"sart_step", py_sart_step, METH_VARARGS, sart_step_doc},
    {"set_threads", py_set_threads, METH_O, "set_threads(n) -> n in effect (1 without OpenMP)"},
    {"get_threads", py_get_threads, METH_NOARGS, "get_threads() -> threads of every pass"},
    {"set_isa", py_set_isa, METH_O, "set_isa(name) -> name; ValueError if this CPU lacks it"},
    {"get_isa", py_get_isa, METH_NOARGS, "get_isa() -> the instruction set in use"},
    {"isa_supported", py_isa_supported, METH_O, "isa_supported(name) -> bool"},
    {"omp_used", py_omp_used, METH_NOARGS, "omp_used() -> whether a multi-threaded pass has run"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_kernels", "Native CSR kernels of solvers (private; see solvers.native).", -1, methods,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__kernels(void) {
    PyObject *m = PyModule_Create(&module);
    if (!m) return NULL;
    g_table = isa_supported("avx2") ? isa_table("avx2") : &native_table_baseline;
#ifdef _OPENMP
    const int openmp = 1;
#else
    const int openmp = 0;
#endif
    if (PyModule_AddIntConstant(m, "OPENMP", openmp) < 0 || PyModule_AddIntConstant(m, "BLOCK_ROWS", NATIVE_BLOCK) < 0 ||
        PyModule_AddIntConstant(m, "HAVE_AVX2_BUILD",
#ifdef SOLVERS_NATIVE_HAVE_AVX2
                                1
#else
                                0
#endif
                                ) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
