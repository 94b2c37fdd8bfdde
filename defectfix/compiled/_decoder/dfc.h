/* Reference decoder and apply step of the defectfix firmware table (.dfc), layout version 1.
 *
 * The byte layout and the apply step are specified in docs/firmware-format.md; this file and
 * dfc.c implement them with nothing but the C standard library and libzstd, as a display
 * driver would: decode the table once (dfc_decode / dfc_load_file), then per frame call
 * dfc_apply_fixed (16-bit codes, integer arithmetic, bit for bit the specification) or
 * dfc_apply_float (float32 frames in [0, 1]).
 */
#ifndef DFC_H
#define DFC_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define DFC_VERSION 1
#define DFC_ERROR_BYTES 160

/* A decoded table: the entries grouped by the sub-pixel they change (row), each with its column. */
typedef struct {
    uint32_t width, height;         /* panel size in pixels; 3 sub-pixels per pixel */
    uint32_t n_defects;             /* L */
    uint32_t nnz;                   /* stored entries */
    uint32_t n_rows;                /* distinct sub-pixels the entries change */
    uint32_t bits, block, hops;     /* quantization and the compiled SART iterations */
    uint8_t geometry_digest[16], pupil_digest[16], operator_digest[16];
    uint32_t *defect_index;         /* [L] flat sub-pixel index (y W + x) 3 + c, increasing */
    uint16_t *stuck;                /* [L] stuck values as 16-bit codes */
    uint32_t *rows;                 /* [n_rows] flat sub-pixel index of each changed sub-pixel, increasing */
    uint32_t *row_start;            /* [n_rows + 1] entries of row r: row_start[r] .. row_start[r+1]-1 */
    uint32_t *entry_column;         /* [nnz] the entry's column (defect), increasing within a row */
    int32_t *entry_coef;            /* [nnz] q * M */
    uint8_t *entry_shift;           /* [nnz] E - 16 (>= 1) */
    float *entry_value;             /* [nnz] q * M * 2^-E rounded once to float */
    int64_t *error;                 /* [L] scratch of dfc_apply_fixed: e_j */
    float *errorf;                  /* [L] scratch of dfc_apply_float */
} dfc_table;

/* Decode `size` bytes into `table` (zeroed first). Returns 0, or -1 with a one-line reason in
 * `error` (DFC_ERROR_BYTES); on failure nothing needs freeing. */
int dfc_decode(const uint8_t *data, size_t size, dfc_table *table, char *error);

/* Read and decode a file. Same return convention as dfc_decode. */
int dfc_load_file(const char *path, dfc_table *table, char *error);

/* Release what dfc_decode allocated (safe on a zeroed table). */
void dfc_free(dfc_table *table);

/* Corrected frame of `in` (3 W H codes, row-major RGB) into `out` (may not alias `in`). */
void dfc_apply_fixed(dfc_table *table, const uint16_t *in, uint16_t *out);

/* The same in float32 on values in [0, 1] (clamped). */
void dfc_apply_float(dfc_table *table, const float *in, float *out);

#ifdef __cplusplus
}
#endif

#endif /* DFC_H */
