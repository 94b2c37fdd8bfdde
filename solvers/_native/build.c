/* solvers._native._build: building the sparse matrices of a new operator fast (private; the
 * public API and its validation are in solvers/native.py).
 *
 * What a tracked display does for every new pupil, each in one or two passes over the entries:
 *
 * - pair_runs_once / gather_segments: the CSR of the "runs of equal pair keys" of two key
 *   tables. Row a * C + b (a < R, b < C) holds, for every distinct key k among the S sums
 *   row_keys[a, s] + col_keys[b, s] whose two parts are both >= 0, the entry (k, n_k / S) with
 *   n_k the number of s giving k, keys ascending: the rows of a separable ray trace (a
 *   retinal sample's S rays, binned by the pixel they land on). Each table row is ranked once
 *   (its distinct keys sorted, and per distinct key the mask of the rays that have it); the
 *   count of a pair of keys is then the popcount of the two masks' AND: per row a few
 *   popcounts instead of a sort of S keys. One pass writes every row into a provisional layout
 *   (room for all its pairs), a second moves the rows into place.
 * - compact_transpose: from a CSR matrix P (M, N), in one pass over its entries, the columns
 *   some entry reaches, P's column indices renumbered onto them, the CSR of P^T restricted to
 *   them (rows of P^T in ascending order of P's row) and the row and column sums in float32,
 *   summed the way NumPy's add.reduceat sums a segment of float32 (the first value plus
 *   NumPy's pairwise sum of the rest), so the sums are bit-identical to scipy's
 *   csr.sum(axis=1) of P and of P^T. Threads split the columns (each reads all entries and
 *   handles its columns'), so the result does not depend on their number.
 *
 * - reciprocal_weights: SART's row and column weights from those sums, in one pass.
 * - weighted_sum: a blend of a few panels in one pass (a bank's bilinear blend).
 * - move_rows: gather or scatter float32 rows by an index (restricting a panel-sized array to
 *   the kept columns, padded for the SART plan, and back).
 *
 * Buffers are allocated by the caller (native.py) and checked here for their lengths. Every pass
 * runs on OpenMP threads with each output written by one thread, so results do not depend on
 * the thread count.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <float.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#ifdef _OPENMP
#include <omp.h>
#endif

/* Below this many rays, waking the other threads costs more than they save. */
#define BUILD_MIN_PARALLEL_RAYS 65536

static int g_omp_used = 0; /* a multi-threaded region has run in this process (fork safety, native.py) */

static int get_buffer(PyObject *obj, Py_buffer *view, int writable, const char *what, Py_ssize_t need_bytes) {
    view->obj = NULL;
    if (PyObject_GetBuffer(obj, view, (writable ? PyBUF_WRITABLE : 0) | PyBUF_C_CONTIGUOUS) < 0) return -1;
    if (view->len < need_bytes) {
        PyErr_Format(PyExc_ValueError, "%s holds %zd bytes, %zd are needed", what, view->len, need_bytes);
        PyBuffer_Release(view);
        view->obj = NULL;
        return -1;
    }
    return 0;
}

static void release(Py_buffer *views, int count) {
    for (int i = 0; i < count; i++)
        if (views[i].obj) PyBuffer_Release(&views[i]);
}

/* ------------------------------------------------------------------------------ pair runs */

typedef struct {
    const int64_t *keys; /* (rows, S) */
    int64_t rows;
    int S;
    int64_t *uniq;  /* (rows, S): the distinct nonnegative keys of every row, ascending */
    int32_t *nuniq; /* (rows,) */
    int32_t *rank;  /* (rows, S): index of keys[t, s] in uniq[t], -1 for a negative key */
    int words;      /* 64-bit words of a ray mask: ceil(S / 64) */
    uint64_t *mask; /* (rows, S, words): bit s of mask[t, u] set when keys[t, s] == uniq[t, u] */
} ranked_table;

static void insertion_sort_i64(int64_t *a, int n) {
    for (int i = 1; i < n; i++) {
        const int64_t v = a[i];
        int j = i - 1;
        while (j >= 0 && a[j] > v) {
            a[j + 1] = a[j];
            j--;
        }
        a[j + 1] = v;
    }
}

static int rank_table(ranked_table *t) {
    const int S = t->S;
    t->uniq = (int64_t *)malloc(sizeof(int64_t) * (size_t)(t->rows * S + 1));
    t->nuniq = (int32_t *)malloc(sizeof(int32_t) * (size_t)(t->rows + 1));
    t->rank = (int32_t *)malloc(sizeof(int32_t) * (size_t)(t->rows * S + 1));
    t->words = (S + 63) / 64;
    t->mask = (uint64_t *)calloc((size_t)(t->rows * S * t->words + 1), sizeof(uint64_t));
    if (!t->uniq || !t->nuniq || !t->rank || !t->mask) return -1;
    for (int64_t r = 0; r < t->rows; r++) {
        const int64_t *k = t->keys + r * S;
        int64_t *u = t->uniq + r * S;
        int n = 0;
        for (int s = 0; s < S; s++)
            if (k[s] >= 0) u[n++] = k[s];
        insertion_sort_i64(u, n);
        int m = 0;
        for (int i = 0; i < n; i++)
            if (m == 0 || u[m - 1] != u[i]) u[m++] = u[i];
        t->nuniq[r] = m;
        for (int s = 0; s < S; s++) {
            int32_t found = -1;
            if (k[s] >= 0) {
                int lo = 0, hi = m - 1;
                while (lo <= hi) {
                    const int mid = (lo + hi) / 2;
                    if (u[mid] < k[s]) lo = mid + 1;
                    else if (u[mid] > k[s]) hi = mid - 1;
                    else {
                        found = mid;
                        break;
                    }
                }
            }
            t->rank[r * S + s] = found;
            if (found >= 0) t->mask[((int64_t)r * S + found) * t->words + s / 64] |= (uint64_t)1 << (s % 64);
        }
    }
    return 0;
}

static void free_table(ranked_table *t) {
    free(t->uniq);
    free(t->nuniq);
    free(t->rank);
    free(t->mask);
}

/* x86-64 baseline has no popcount instruction: GCC compiles a second copy of sample_runs
 * for CPUs with POPCNT and picks one at load time (an ifunc; no -m flag on the command line). */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
#define BUILD_POPCNT_CLONES __attribute__((target_clones("popcnt", "default"), noinline))
#else
#define BUILD_POPCNT_CLONES
#endif

/* The distinct keys of sample (a, b) and their counts into keys / counts (ascending); returns
 * how many. The count of a pair (row rank u, column rank v) is the number of rays in both
 * masks: a popcount per pair instead of a pass over the S rays. */
BUILD_POPCNT_CLONES static int sample_runs(const ranked_table *ta, const ranked_table *tb, int64_t a, int64_t b,
                                           int64_t *keys, int32_t *counts) {
    const int S = ta->S, W = ta->words;
    const int na = ta->nuniq[a], nb = tb->nuniq[b];
    const int64_t *ua = ta->uniq + a * S, *ub = tb->uniq + b * S;
    int n = 0, ordered = 1;
    for (int u = 0; u < na; u++) {
        const uint64_t *ma = ta->mask + (a * S + u) * W;
        for (int v = 0; v < nb; v++) {
            const uint64_t *mb = tb->mask + (b * S + v) * W;
            int32_t count = 0;
            for (int w = 0; w < W; w++) count += __builtin_popcountll(ma[w] & mb[w]);
            /* branch-free append; a zero count is overwritten by the next pair */
            const int64_t key = ua[u] + ub[v];
            keys[n] = key;
            counts[n] = count;
            ordered &= n == 0 || count == 0 || keys[n - 1] < key;
            n += count != 0;
        }
    }
    if (ordered) return n; /* tables like P's, whose row keys are multiples of the column range */
    /* any other tables: sort by key (insertion: a sample has few pairs) and merge equal keys */
    for (int i = 1; i < n; i++) {
        const int64_t k = keys[i];
        const int32_t c = counts[i];
        int j = i - 1;
        while (j >= 0 && keys[j] > k) {
            keys[j + 1] = keys[j];
            counts[j + 1] = counts[j];
            j--;
        }
        keys[j + 1] = k;
        counts[j + 1] = c;
    }
    int m = 0;
    for (int i = 0; i < n; i++) {
        if (m > 0 && keys[m - 1] == keys[i]) {
            counts[m - 1] += counts[i];
        } else {
            keys[m] = keys[i];
            counts[m] = counts[i];
            m++;
        }
    }
    return m;
}

/* One pass over the samples: counts[row] = the entries of row a * C + b, written at offsets[row]
 * (a provisional offset with room for nuniq_a * nuniq_b entries, see pair_runs_once). Returns -1
 * when out of memory. */
static int pair_runs(const ranked_table *ta, const ranked_table *tb, int64_t *counts, const int64_t *offsets,
                     int32_t *indices, float *data, int threads) {
    const int S = ta->S;
    const double inv = 1.0 / (double)S;
    int failed = 0;
    if ((int64_t)ta->rows * tb->rows * S < BUILD_MIN_PARALLEL_RAYS) threads = 1;
#ifdef _OPENMP
    if (threads > 1) g_omp_used = 1;
#endif
#ifdef _OPENMP
#pragma omp parallel num_threads(threads > 1 ? threads : 1) if (threads > 1)
#endif
    {
        /* a sample has at most nuniq_a * nuniq_b <= S * S pairs */
        int64_t *keys = (int64_t *)malloc(sizeof(int64_t) * ((size_t)S * (size_t)S + 1));
        int32_t *cnt = (int32_t *)malloc(sizeof(int32_t) * ((size_t)S * (size_t)S + 1));
        if (!keys || !cnt) {
#ifdef _OPENMP
#pragma omp atomic write
#endif
            failed = 1;
        }
#ifdef _OPENMP
#pragma omp for schedule(dynamic, 1)
#endif
        for (int64_t a = 0; a < ta->rows; a++) {
            if (!keys || !cnt) continue;
            for (int64_t b = 0; b < tb->rows; b++) {
                const int64_t row = a * tb->rows + b;
                const int n = sample_runs(ta, tb, a, b, keys, cnt);
                counts[row] = n;
                const int64_t at = offsets[row];
                for (int i = 0; i < n; i++) {
                    indices[at + i] = (int32_t)keys[i];
                    data[at + i] = (float)((double)cnt[i] * inv);
                }
            }
        }
        free(keys);
        free(cnt);
    }
    return failed ? -1 : 0;
}

/* Parse the two key tables (int64, (R, S) and (C, S)) and rank them. */
static int parse_tables(PyObject *o_a, PyObject *o_b, long long R, long long C, int S, Py_buffer *v,
                        ranked_table *ta, ranked_table *tb) {
    memset(ta, 0, sizeof *ta);
    memset(tb, 0, sizeof *tb);
    if (R < 0 || C < 0 || S < 1) {
        PyErr_SetString(PyExc_ValueError, "need R, C >= 0 and S >= 1");
        return -1;
    }
    if (get_buffer(o_a, &v[0], 0, "row_keys", (Py_ssize_t)(R * S * 8)) < 0 ||
        get_buffer(o_b, &v[1], 0, "col_keys", (Py_ssize_t)(C * S * 8)) < 0)
        return -1;
    ta->keys = (const int64_t *)v[0].buf;
    ta->rows = R;
    ta->S = S;
    tb->keys = (const int64_t *)v[1].buf;
    tb->rows = C;
    tb->S = S;
    if (rank_table(ta) < 0 || rank_table(tb) < 0) {
        PyErr_NoMemory();
        return -1;
    }
    return 0;
}

PyDoc_STRVAR(pair_runs_once_doc,
             "pair_runs_once(row_keys, col_keys, R, C, S, scratch_indices, scratch_data, offsets, counts, threads) "
             "-> room\n\n"
             "One pass of the pair runs into a provisional layout: row a * C + b at offsets[row] (int64, R * C), "
             "with room for nuniq_a * nuniq_b entries, its count in counts (int64, R * C). Returns the room the "
             "scratch arrays need; when they hold less nothing is written (call again with larger ones).");

static PyObject *py_pair_runs_once(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o_a, *o_b, *o_si, *o_sd, *o_off, *o_counts;
    long long R, C;
    int S, threads;
    if (!PyArg_ParseTuple(args, "OOLLiOOOOi", &o_a, &o_b, &R, &C, &S, &o_si, &o_sd, &o_off, &o_counts, &threads))
        return NULL;
    Py_buffer v[6];
    memset(v, 0, sizeof v);
    ranked_table ta, tb;
    if (parse_tables(o_a, o_b, R, C, S, v, &ta, &tb) < 0 ||
        get_buffer(o_off, &v[2], 1, "offsets", (Py_ssize_t)(R * C * 8)) < 0 ||
        get_buffer(o_counts, &v[3], 1, "counts", (Py_ssize_t)(R * C * 8)) < 0 ||
        get_buffer(o_si, &v[4], 1, "scratch_indices", 0) < 0 || get_buffer(o_sd, &v[5], 1, "scratch_data", 0) < 0) {
        free_table(&ta);
        free_table(&tb);
        release(v, 6);
        return NULL;
    }
    /* row (a, b) gets nuniq_a * nuniq_b slots: offsets from the prefix sums of both tables */
    int64_t total_b = 0;
    for (long long b = 0; b < C; b++) total_b += tb.nuniq[b];
    int64_t *offsets = (int64_t *)v[2].buf;
    int64_t room = 0;
    for (long long a = 0; a < R; a++) {
        int64_t within = 0;
        for (long long b = 0; b < C; b++) {
            offsets[a * C + b] = room + within;
            within += (int64_t)ta.nuniq[a] * tb.nuniq[b];
        }
        room += (int64_t)ta.nuniq[a] * total_b;
    }
    int rc = 0;
    if (v[4].len >= (Py_ssize_t)(room * 4) && v[5].len >= (Py_ssize_t)(room * 4)) {
        Py_BEGIN_ALLOW_THREADS
        rc = pair_runs(&ta, &tb, (int64_t *)v[3].buf, offsets, (int32_t *)v[4].buf, (float *)v[5].buf, threads);
        Py_END_ALLOW_THREADS
    }
    free_table(&ta);
    free_table(&tb);
    release(v, 6);
    if (rc < 0) return PyErr_NoMemory();
    return PyLong_FromLongLong(room);
}

PyDoc_STRVAR(gather_segments_doc,
             "gather_segments(src_indices, src_data, offsets, counts, rows, indptr, indices, data, threads)\n\n"
             "Row i's counts[i] entries from offsets[i] of the provisional arrays to indptr[i] (int64, rows + 1) of "
             "the final ones.");

static PyObject *py_gather_segments(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o[7];
    long long rows;
    int threads;
    if (!PyArg_ParseTuple(args, "OOOOLOOOi", &o[0], &o[1], &o[2], &o[3], &rows, &o[4], &o[5], &o[6], &threads))
        return NULL;
    Py_buffer v[7];
    memset(v, 0, sizeof v);
    if (rows < 0 || get_buffer(o[0], &v[0], 0, "src_indices", 0) < 0 || get_buffer(o[1], &v[1], 0, "src_data", 0) < 0 ||
        get_buffer(o[2], &v[2], 0, "offsets", (Py_ssize_t)(rows * 8)) < 0 ||
        get_buffer(o[3], &v[3], 0, "counts", (Py_ssize_t)(rows * 8)) < 0 ||
        get_buffer(o[4], &v[4], 0, "indptr", (Py_ssize_t)((rows + 1) * 8)) < 0 ||
        get_buffer(o[5], &v[5], 1, "indices", 0) < 0 || get_buffer(o[6], &v[6], 1, "data", 0) < 0) {
        if (rows < 0) PyErr_SetString(PyExc_ValueError, "negative rows");
        release(v, 7);
        return NULL;
    }
    const int64_t *off = (const int64_t *)v[2].buf, *cnt = (const int64_t *)v[3].buf, *ip = (const int64_t *)v[4].buf;
    const int64_t src_n = (int64_t)(v[0].len / 4 < v[1].len / 4 ? v[0].len / 4 : v[1].len / 4);
    const int64_t dst_n = (int64_t)(v[5].len / 4 < v[6].len / 4 ? v[5].len / 4 : v[6].len / 4);
    int bad = ip[0] != 0;
    for (long long i = 0; !bad && i < rows; i++)
        bad = cnt[i] < 0 || ip[i + 1] - ip[i] != cnt[i] || off[i] < 0 || off[i] + cnt[i] > src_n;
    bad = bad || ip[rows] > dst_n;
    if (bad) {
        release(v, 7);
        PyErr_SetString(PyExc_ValueError, "gather_segments: offsets, counts and indptr do not fit the arrays");
        return NULL;
    }
    const int32_t *si = (const int32_t *)v[0].buf;
    const float *sd = (const float *)v[1].buf;
    int32_t *di = (int32_t *)v[5].buf;
    float *dd = (float *)v[6].buf;
    if (ip[rows] < BUILD_MIN_PARALLEL_RAYS) threads = 1;
    Py_BEGIN_ALLOW_THREADS
#ifdef _OPENMP
    if (threads > 1) g_omp_used = 1;
#pragma omp parallel for schedule(static) num_threads(threads > 1 ? threads : 1) if (threads > 1)
#endif
    for (long long i = 0; i < rows; i++) {
        memcpy(di + ip[i], si + off[i], sizeof(int32_t) * (size_t)cnt[i]);
        memcpy(dd + ip[i], sd + off[i], sizeof(float) * (size_t)cnt[i]);
    }
    Py_END_ALLOW_THREADS
    release(v, 7);
    Py_RETURN_NONE;
}

/* ------------------------------------------------------------------------------ compaction */

#define PW_BLOCKSIZE 128

/* NumPy's pairwise sum of float32 (numpy/_core/src/umath/loops_utils.h.src), term for term. */
static float pairwise_sum_f32(const float *a, int64_t n) {
    if (n < 8) {
        float res = 0.0f;
        for (int64_t i = 0; i < n; i++) res += a[i];
        return res;
    }
    if (n <= PW_BLOCKSIZE) {
        float r[8];
        for (int j = 0; j < 8; j++) r[j] = a[j];
        int64_t i;
        for (i = 8; i < n - (n % 8); i += 8)
            for (int j = 0; j < 8; j++) r[j] += a[i + j];
        float res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for (; i < n; i++) res += a[i];
        return res;
    }
    int64_t n2 = n / 2;
    n2 -= n2 % 8;
    return pairwise_sum_f32(a, n2) + pairwise_sum_f32(a + n2, n - n2);
}

/* add.reduceat of one nonempty float32 segment: its first value, then the pairwise sum of the rest.
 * Inline, with pairwise_sum_f32's short case (a plain sum from 0) written out: most of P's rows
 * and columns hold fewer than 9 entries, and a call per segment was a third of the sums' time. */
static inline float segment_sum_f32(const float *a, int64_t n) {
    if (n <= 0) return 0.0f;
    float out = a[0];
    if (n - 1 >= 8) {
        out += pairwise_sum_f32(a + 1, n - 1);
    } else if (n > 1) {
        float rest = 0.0f;
        for (int64_t i = 1; i < n; i++) rest += a[i];
        out += rest;
    }
    return out;
}

#define COMPACT_BUFFERS 12
#define COMPACT_MAX_THREADS 64

/* The work of thread t of T: the columns [N t / T, N (t + 1) / T). Every thread reads all of P's
 * column indices and handles the entries of its columns, so no two threads write one column's
 * counts, slots or transpose row, and every transpose row is filled in P's row order: the result
 * is the serial one for any T. Rows and kept columns are split for the sums. The fill cursors are
 * int32 (nnz <= 2^31 - 1, checked by the caller) in the first half of the caller's int64 buffer:
 * half the bytes touched by the scatter's random increments. */
static int compact_pass(const int64_t *indptr, const int32_t *indices, const float *data, int64_t M, int64_t N,
                        int32_t *colmap, int64_t *columns, int32_t *c_indices, int64_t *t_indptr, int32_t *t_indices,
                        float *t_data, float *row_sums, float *col_sums, int32_t *cursor, int T, int64_t *n_used_out) {
    const int64_t nnz = indptr[M];
    int64_t used_t[COMPACT_MAX_THREADS], entries_t[COMPACT_MAX_THREADS];
    int bad_t[COMPACT_MAX_THREADS];
    int64_t n_used = 0;
    int team = 1; /* the threads OpenMP gave the region (at most T) */
#ifdef _OPENMP
#pragma omp parallel num_threads(T) if (T > 1)
#endif
    {
#ifdef _OPENMP
        const int t = omp_get_thread_num(), nt = omp_get_num_threads();
#else
        const int t = 0, nt = 1;
#endif
        const int64_t lo = N * t / nt, hi = N * (t + 1) / nt;
        int bad = 0;
        if (t == 0) team = nt;
        memset(colmap + lo, 0, sizeof(int32_t) * (size_t)(hi - lo));
        for (int64_t k = 0; k < nnz; k++) {
            const int32_t c = indices[k];
            if (c >= lo && c < hi) colmap[c]++;
            else if (c < 0 || c >= N) bad = 1;
        }
        int64_t used = 0, entries = 0;
        if (nt > 1) /* one thread starts at 0: no need to know its totals first */
            for (int64_t c = lo; c < hi; c++) { /* branch-free: a fifth of the columns are used */
                used += colmap[c] > 0;
                entries += colmap[c];
            }
        used_t[t] = used;
        entries_t[t] = entries;
        bad_t[t] = bad;
#ifdef _OPENMP
#pragma omp barrier
#endif
        int64_t j = 0, e = 0;
        for (int i = 0; i < t; i++) {
            j += used_t[i];
            e += entries_t[i];
        }
        /* the used columns (a fifth, in runs: the part of each elemental image the pupil
         * sees) get their slot; blocks of 8 unused columns are skipped with one test. An
         * unused column's colmap entry stays 0: no entry of P reads it. */
        for (int64_t c0 = lo; c0 < hi; c0 += 8) {
            const int64_t c1 = c0 + 8 < hi ? c0 + 8 : hi;
            if (c1 - c0 == 8) {
                int32_t any = 0;
                for (int q = 0; q < 8; q++) any |= colmap[c0 + q];
                if (!any) continue;
            }
            for (int64_t c = c0; c < c1; c++) {
                const int32_t count = colmap[c];
                if (!count) continue;
                columns[j] = c;
                t_indptr[j] = e;
                cursor[j] = (int32_t)e;
                colmap[c] = (int32_t)j;
                e += count;
                j++;
            }
        }
        if (t == nt - 1) {
            t_indptr[j] = e;
            n_used = j;
        }
#ifdef _OPENMP
#pragma omp barrier
#endif
        for (int64_t i = 0; i < M; i++) {
            const int64_t end = indptr[i + 1];
            for (int64_t k = indptr[i]; k < end; k++) {
                const int32_t c = indices[k];
                if (c < lo || c >= hi) continue;
                const int32_t nc = colmap[c];
                c_indices[k] = nc;
                const int32_t at = cursor[nc]++;
                t_indices[at] = (int32_t)i;
                t_data[at] = data[k];
            }
        }
#ifdef _OPENMP
#pragma omp barrier
#pragma omp for schedule(static)
#endif
        for (int64_t i = 0; i < M; i++) row_sums[i] = segment_sum_f32(data + indptr[i], indptr[i + 1] - indptr[i]);
#ifdef _OPENMP
#pragma omp for schedule(static)
#endif
        for (int64_t q = 0; q < n_used; q++)
            col_sums[q] = segment_sum_f32(t_data + t_indptr[q], t_indptr[q + 1] - t_indptr[q]);
    }
    for (int i = 0; i < team; i++)
        if (bad_t[i]) return -2;
    *n_used_out = n_used;
    return 0;
}

PyDoc_STRVAR(compact_transpose_doc,
             "compact_transpose(indptr, indices, data, M, N, colmap, columns, c_indices, t_indptr, t_indices, "
             "t_data, row_sums, col_sums, cursor, threads) -> n_used\n\n"
             "The reached columns of a CSR matrix, its renumbered column indices, the CSR of its transpose on them "
             "and its row / column sums (float32, as scipy sums them); a malformed matrix raises ValueError. The "
             "same result for any thread count.");

static PyObject *py_compact_transpose(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o[COMPACT_BUFFERS];
    long long M, N;
    int threads;
    if (!PyArg_ParseTuple(args, "OOOLLOOOOOOOOOi", &o[0], &o[1], &o[2], &M, &N, &o[3], &o[4], &o[5], &o[6], &o[7],
                          &o[8], &o[9], &o[10], &o[11], &threads))
        return NULL;
    if (M < 0 || N < 0 || N > INT32_MAX || M > INT32_MAX) {
        PyErr_SetString(PyExc_ValueError, "need 0 <= M, N <= 2^31 - 1");
        return NULL;
    }
    Py_buffer v[COMPACT_BUFFERS];
    memset(v, 0, sizeof v);
    if (get_buffer(o[0], &v[0], 0, "indptr", (Py_ssize_t)((M + 1) * 8)) < 0) return NULL;
    const int64_t *indptr = (const int64_t *)v[0].buf;
    const int64_t nnz = indptr[M];
    int bad = indptr[0] != 0 || nnz < 0;
    for (long long i = 0; !bad && i < M; i++) bad = indptr[i] > indptr[i + 1];
    if (bad) {
        release(v, COMPACT_BUFFERS);
        PyErr_SetString(PyExc_ValueError, "malformed CSR matrix: row pointers are not monotone from 0 to nnz");
        return NULL;
    }
    if (get_buffer(o[1], &v[1], 0, "indices", (Py_ssize_t)(nnz * 4)) < 0 ||
        get_buffer(o[2], &v[2], 0, "data", (Py_ssize_t)(nnz * 4)) < 0 ||
        get_buffer(o[3], &v[3], 1, "colmap", (Py_ssize_t)(N * 4)) < 0 ||
        get_buffer(o[4], &v[4], 1, "columns", (Py_ssize_t)(N * 8)) < 0 ||
        get_buffer(o[5], &v[5], 1, "c_indices", (Py_ssize_t)(nnz * 4)) < 0 ||
        get_buffer(o[6], &v[6], 1, "t_indptr", (Py_ssize_t)((N + 1) * 8)) < 0 ||
        get_buffer(o[7], &v[7], 1, "t_indices", (Py_ssize_t)(nnz * 4)) < 0 ||
        get_buffer(o[8], &v[8], 1, "t_data", (Py_ssize_t)(nnz * 4)) < 0 ||
        get_buffer(o[9], &v[9], 1, "row_sums", (Py_ssize_t)(M * 4)) < 0 ||
        get_buffer(o[10], &v[10], 1, "col_sums", (Py_ssize_t)(N * 4)) < 0 ||
        get_buffer(o[11], &v[11], 1, "cursor", (Py_ssize_t)(N * 4)) < 0) {
        release(v, COMPACT_BUFFERS);
        return NULL;
    }
    int T = threads < 1 ? 1 : threads > COMPACT_MAX_THREADS ? COMPACT_MAX_THREADS : threads;
    if (nnz < BUILD_MIN_PARALLEL_RAYS) T = 1;
#ifdef _OPENMP
    if (T > 1) g_omp_used = 1;
#else
    T = 1;
#endif
    int64_t n_used = 0;
    int rc;
    Py_BEGIN_ALLOW_THREADS
    rc = compact_pass(indptr, (const int32_t *)v[1].buf, (const float *)v[2].buf, M, N, (int32_t *)v[3].buf,
                      (int64_t *)v[4].buf, (int32_t *)v[5].buf, (int64_t *)v[6].buf, (int32_t *)v[7].buf,
                      (float *)v[8].buf, (float *)v[9].buf, (float *)v[10].buf, (int32_t *)v[11].buf, T, &n_used);
    Py_END_ALLOW_THREADS
    release(v, COMPACT_BUFFERS);
    if (rc == -2) {
        PyErr_Format(PyExc_ValueError, "malformed CSR matrix: column indices outside [0, %lld)", N);
        return NULL;
    }
    return PyLong_FromLongLong(n_used);
}

/* ------------------------------------------------------------------------------ weights */

PyDoc_STRVAR(reciprocal_weights_doc,
             "reciprocal_weights(sums, out, n, scale)\n\n"
             "SART's weights from float32 sums in one pass: out[i] = float32(1 / sums[i]) (the float64 quotient, "
             "rounded once) where sums[i] > 1 / FLT_MAX, else 0, times float32(scale) (a float32 product): "
             "solvers.sart.reciprocal_weights(sums, float32) * float32(scale) bit for bit, without its float64 "
             "temporaries.");

static PyObject *py_reciprocal_weights(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o_sums, *o_out;
    long long n;
    double scale;
    if (!PyArg_ParseTuple(args, "OOLd", &o_sums, &o_out, &n, &scale)) return NULL;
    if (n < 0) {
        PyErr_SetString(PyExc_ValueError, "negative length");
        return NULL;
    }
    Py_buffer v[2];
    memset(v, 0, sizeof v);
    if (get_buffer(o_sums, &v[0], 0, "sums", (Py_ssize_t)(n * 4)) < 0 ||
        get_buffer(o_out, &v[1], 1, "out", (Py_ssize_t)(n * 4)) < 0) {
        release(v, 2);
        return NULL;
    }
    const float *sums = (const float *)v[0].buf;
    float *out = (float *)v[1].buf;
    const double tiny = 1.0 / (double)FLT_MAX; /* NumPy's 1.0 / finfo(float32).max */
    const float f = (float)scale;
    Py_BEGIN_ALLOW_THREADS
    for (long long i = 0; i < n; i++) {
        const double s = (double)sums[i];
        const float r = s > tiny ? (float)(1.0 / s) : 0.0f;
        out[i] = r * f;
    }
    Py_END_ALLOW_THREADS
    release(v, 2);
    Py_RETURN_NONE;
}

/* ------------------------------------------------------------------------------ row moves */

PyDoc_STRVAR(move_rows_doc,
             "move_rows(src, src_rows, lds, dst, dst_rows, ldd, nc, index, gather)\n\n"
             "float32 rows of nc <= ld lanes: gather (dst[i] = src[index[i]]) or scatter (dst[index[i]] = src[i]); "
             "index (int64) is checked against the rows it points into.");

static PyObject *py_move_rows(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o_src, *o_dst, *o_index;
    long long src_rows, lds, dst_rows, ldd;
    int nc, gather;
    if (!PyArg_ParseTuple(args, "OLLOLLiOp", &o_src, &src_rows, &lds, &o_dst, &dst_rows, &ldd, &nc, &o_index,
                          &gather))
        return NULL;
    if (src_rows < 0 || dst_rows < 0 || nc < 1 || lds < nc || ldd < nc) {
        PyErr_SetString(PyExc_ValueError, "need rows >= 0 and 1 <= nc <= ld");
        return NULL;
    }
    Py_buffer v[3];
    memset(v, 0, sizeof v);
    const long long n = gather ? dst_rows : src_rows, target_rows = gather ? src_rows : dst_rows;
    if (get_buffer(o_src, &v[0], 0, "src", (Py_ssize_t)(src_rows * lds * 4)) < 0 ||
        get_buffer(o_dst, &v[1], 1, "dst", (Py_ssize_t)(dst_rows * ldd * 4)) < 0 ||
        get_buffer(o_index, &v[2], 0, "index", (Py_ssize_t)(n * 8)) < 0) {
        release(v, 3);
        return NULL;
    }
    const float *src = (const float *)v[0].buf;
    float *dst = (float *)v[1].buf;
    const int64_t *index = (const int64_t *)v[2].buf;
    int bad = 0;
    Py_BEGIN_ALLOW_THREADS
    for (long long i = 0; i < n; i++)
        if (index[i] < 0 || index[i] >= target_rows) {
            bad = 1;
            break;
        }
    if (!bad) {
        if (gather)
            for (long long i = 0; i < n; i++) {
                const float *a = src + index[i] * lds;
                float *b = dst + i * ldd;
                for (int c = 0; c < nc; c++) b[c] = a[c];
            }
        else
            for (long long i = 0; i < n; i++) {
                const float *a = src + i * lds;
                float *b = dst + index[i] * ldd;
                for (int c = 0; c < nc; c++) b[c] = a[c];
            }
    }
    Py_END_ALLOW_THREADS
    release(v, 3);
    if (bad) {
        PyErr_SetString(PyExc_ValueError, "move_rows: an index is outside the rows it points into");
        return NULL;
    }
    Py_RETURN_NONE;
}

/* ------------------------------------------------------------------------------ blends */

#define BLEND_MAX_TERMS 16
#define BLEND_CHUNK 16384

PyDoc_STRVAR(weighted_sum_doc,
             "weighted_sum(arrays, weights, out, n, threads)\n\n"
             "out[i] = ((0 + w0 a0[i]) + w1 a1[i]) + ... in float32, term by term as NumPy's out += w * a "
             "rounds (a product, then a sum: this file is compiled without FMA); one pass over the arrays.");

static PyObject *py_weighted_sum(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o_arrays, *o_weights, *o_out;
    long long n;
    int threads;
    if (!PyArg_ParseTuple(args, "O!OOLi", &PyTuple_Type, &o_arrays, &o_weights, &o_out, &n, &threads)) return NULL;
    const Py_ssize_t K = PyTuple_GET_SIZE(o_arrays);
    if (K < 1 || K > BLEND_MAX_TERMS || n < 0) {
        PyErr_Format(PyExc_ValueError, "weighted_sum takes 1 to %d arrays, got %zd", BLEND_MAX_TERMS, K);
        return NULL;
    }
    Py_buffer v[BLEND_MAX_TERMS + 2];
    memset(v, 0, sizeof v);
    int ok = get_buffer(o_weights, &v[0], 0, "weights", (Py_ssize_t)(K * 4)) == 0 &&
             get_buffer(o_out, &v[1], 1, "out", (Py_ssize_t)(n * 4)) == 0;
    for (Py_ssize_t k = 0; ok && k < K; k++)
        ok = get_buffer(PyTuple_GET_ITEM(o_arrays, k), &v[2 + k], 0, "arrays", (Py_ssize_t)(n * 4)) == 0;
    if (!ok) {
        release(v, (int)K + 2);
        return NULL;
    }
    const float *w = (const float *)v[0].buf;
    float *out = (float *)v[1].buf;
    const float *a[BLEND_MAX_TERMS];
    for (Py_ssize_t k = 0; k < K; k++) a[k] = (const float *)v[2 + k].buf;
    const int64_t chunks = (n + BLEND_CHUNK - 1) / BLEND_CHUNK;
    if (n < 4 * BLEND_CHUNK) threads = 1;
    Py_BEGIN_ALLOW_THREADS
#ifdef _OPENMP
    if (threads > 1) g_omp_used = 1;
#pragma omp parallel for schedule(static) num_threads(threads > 1 ? threads : 1) if (threads > 1)
#endif
    for (int64_t c = 0; c < chunks; c++) {
        const int64_t i0 = c * BLEND_CHUNK, i1 = i0 + BLEND_CHUNK < n ? i0 + BLEND_CHUNK : n;
        for (int64_t i = i0; i < i1; i++) {
            float acc = 0.0f;
            for (Py_ssize_t k = 0; k < K; k++) {
                const float term = w[k] * a[k][i];
                acc = acc + term;
            }
            out[i] = acc;
        }
    }
    Py_END_ALLOW_THREADS
    release(v, (int)K + 2);
    Py_RETURN_NONE;
}

static PyObject *py_omp_used(PyObject *self, PyObject *unused) {
    (void)self;
    (void)unused;
    return PyBool_FromLong(g_omp_used);
}

static PyMethodDef methods[] = {
    {"omp_used", py_omp_used, METH_NOARGS, "omp_used() -> whether a multi-threaded pass has run"},
    {"pair_runs_once", py_pair_runs_once, METH_VARARGS, pair_runs_once_doc},
    {"gather_segments", py_gather_segments, METH_VARARGS, gather_segments_doc},
    {"compact_transpose", py_compact_transpose, METH_VARARGS, compact_transpose_doc},
    {"move_rows", py_move_rows, METH_VARARGS, move_rows_doc},
    {"reciprocal_weights", py_reciprocal_weights, METH_VARARGS, reciprocal_weights_doc},
    {"weighted_sum", py_weighted_sum, METH_VARARGS, weighted_sum_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_build", "Sparse matrix construction kernels of solvers (private; see solvers.native).",
    -1, methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__build(void) { return PyModule_Create(&module); }
