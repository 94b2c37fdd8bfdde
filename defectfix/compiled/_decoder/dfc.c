/* Reference decoder and apply step of the defectfix firmware table (docs/firmware-format.md).
 * C99, the C standard library and libzstd only. */
#include "dfc.h"

#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <zstd.h>

#define N_STREAMS 9
#define HEADER_BYTES (96 + 8 * N_STREAMS)
#define ACCUMULATOR_BITS 16
#define CODE_MAX 65535
#define MIN_EXPONENT 17
#define MAX_EXPONENT 62

enum { S_DEFECT_GAPS, S_STUCK, S_COUNTS, S_POSITIONS, S_VALUES, S_MANTISSAS, S_EXPONENTS, S_BOUNDS, S_META };
static const char *const STREAM_NAMES[N_STREAMS] = {
    "defect_gaps", "stuck_codes", "counts", "positions", "values", "mantissas", "exponents",
    "column_bounds", "metadata"};
static const uint8_t MAGIC[8] = {0x89, 'D', 'F', 'C', '\r', '\n', 0x1a, '\n'};

static int fail(char *error, const char *format, ...) {
    va_list args;
    va_start(args, format);
    vsnprintf(error, DFC_ERROR_BYTES, format, args);
    va_end(args);
    return -1;
}

static uint32_t le16(const uint8_t *p) { return (uint32_t)p[0] | (uint32_t)p[1] << 8; }
static uint32_t le32(const uint8_t *p) { return le16(p) | le16(p + 2) << 16; }

/* CRC-32 (IEEE 802.3, reflected 0xEDB88320, as zlib's crc32). */
static uint32_t crc32_of(const uint8_t *data, size_t size) {
    static uint32_t table[256];
    static int ready = 0;
    if (!ready) {
        for (uint32_t n = 0; n < 256; n++) {
            uint32_t c = n;
            for (int k = 0; k < 8; k++) c = c & 1 ? 0xEDB88320u ^ (c >> 1) : c >> 1;
            table[n] = c;
        }
        ready = 1;
    }
    uint32_t c = 0xFFFFFFFFu;
    for (size_t i = 0; i < size; i++) c = table[(c ^ data[i]) & 0xFF] ^ (c >> 8);
    return c ^ 0xFFFFFFFFu;
}

/* floor(t / 2^s) for s in [0, 63]: an arithmetic right shift. C99 leaves >> of a negative value
 * to the compiler; every one this builds with (GCC, Clang, MSVC) shifts arithmetically, and the
 * array below fails to compile where -1 >> 1 is not -1. */
typedef char dfc_arithmetic_shift_check[((-1) >> 1) == -1 ? 1 : -1];
static inline int64_t floor_shift(int64_t t, unsigned s) { return t >> s; }

typedef struct {
    const uint8_t *p, *end;
} cursor;

/* One LEB128 integer; -1 when the stream ends inside it or it is longer than 9 bytes. */
static int read_varint(cursor *c, uint64_t *value) {
    uint64_t v = 0;
    for (unsigned k = 0; k < 9 && c->p < c->end; k++) {
        uint8_t b = *c->p++;
        v |= (uint64_t)(b & 0x7F) << (7 * k);
        if (b < 0x80) {
            *value = v;
            return 0;
        }
    }
    return -1;
}

static void *alloc(size_t count, size_t size) { return calloc(count ? count : 1, size); }

void dfc_free(dfc_table *t) {
    free(t->defect_index);
    free(t->stuck);
    free(t->error);
    free(t->errorf);
    free(t->row_start);
    free(t->entry_column);
    free(t->entry_coef);
    free(t->entry_shift);
    free(t->entry_value);
    free(t->rows);
    memset(t, 0, sizeof *t);
}

static int decode_streams(const uint8_t *data, size_t size, uint8_t *raw[N_STREAMS],
                          size_t raw_size[N_STREAMS], char *error) {
    size_t offset = HEADER_BYTES;
    for (int k = 0; k < N_STREAMS; k++) {
        size_t stored = le32(data + 96 + 8 * k), expected = le32(data + 100 + 8 * k);
        if (stored > size - 4 - offset) return fail(error, "the %s stream runs past the end of the file", STREAM_NAMES[k]);
        raw[k] = alloc(expected, 1);
        if (!raw[k]) return fail(error, "out of memory");
        size_t got = ZSTD_decompress(raw[k], expected, data + offset, stored);
        if (ZSTD_isError(got)) return fail(error, "the %s stream is damaged: %s", STREAM_NAMES[k], ZSTD_getErrorName(got));
        if (got != expected) return fail(error, "the %s stream holds %zu bytes, not %zu", STREAM_NAMES[k], got, expected);
        raw_size[k] = expected;
        offset += stored;
    }
    if (offset != size - 4) return fail(error, "the stream sizes disagree with the file size");
    return 0;
}

/* The entries column by column (column-major temporaries): sub-pixel, column, q M, E - 16, checked. */
typedef struct {
    uint32_t *row, *column;
    int32_t *coef;
    uint8_t *shift;
} entries;

static int decode_entries(dfc_table *t, uint8_t *raw[N_STREAMS], size_t raw_size[N_STREAMS],
                          uint32_t n_blocks, entries *cm, char *error) {
    const uint64_t panel = (uint64_t)t->width * t->height;
    cursor counts = {raw[S_COUNTS], raw[S_COUNTS] + raw_size[S_COUNTS]};
    cursor positions = {raw[S_POSITIONS], raw[S_POSITIONS] + raw_size[S_POSITIONS]};
    const unsigned width = t->bits <= 8 ? 1 : 2;
    const int32_t qmax = (1 << (t->bits - 1)) - 1;
    uint64_t entry = 0, block = 0;
    for (uint32_t j = 0; j < t->n_defects; j++) {
        uint64_t count, gap;
        if (read_varint(&counts, &count) || count > t->nnz - entry)
            return fail(error, "the counts stream disagrees with the header's %u entries", t->nnz);
        int64_t pixel = 0;
        for (uint64_t k = 0; k < count; k++, entry++) {
            if (read_varint(&positions, &gap)) return fail(error, "the positions stream ends early");
            if (k == 0) /* zigzag offset from the defect's own pixel */
                pixel = (int64_t)(t->defect_index[j] / 3) + (int64_t)(gap >> 1) * ((gap & 1) ? -1 : 1) - (int64_t)(gap & 1);
            else
                pixel += (int64_t)gap + 1;
            if (pixel < 0 || (uint64_t)pixel >= panel) return fail(error, "an entry lies outside the %u x %u panel", t->width, t->height);
            cm->row[entry] = (uint32_t)(3 * pixel + t->defect_index[j] % 3);
            cm->column[entry] = j;
            if (k == 0 || (t->block && k % t->block == 0)) block++;
            if (block > n_blocks) return fail(error, "the columns make more blocks than the header's %u", n_blocks);
            uint32_t mantissa = le16(raw[S_MANTISSAS] + 2 * (block - 1));
            uint32_t exponent = raw[S_EXPONENTS][block - 1];
            const uint8_t *v = raw[S_VALUES] + width * entry;
            int32_t q = width == 1 ? (int8_t)v[0] : (int16_t)(uint16_t)le16(v);
            if (q > qmax || q < -qmax) return fail(error, "a value leaves the %u-bit range", t->bits);
            if (mantissa < 1 || exponent < MIN_EXPONENT || exponent > MAX_EXPONENT)
                return fail(error, "a block scale is out of range");
            cm->coef[entry] = q * (int32_t)mantissa;
            cm->shift[entry] = (uint8_t)(exponent - ACCUMULATOR_BITS);
        }
    }
    if (entry != t->nnz || counts.p != counts.end || positions.p != positions.end)
        return fail(error, "the counts or positions stream disagrees with the header");
    if (block != n_blocks) return fail(error, "the columns make %llu blocks, the header says %u", (unsigned long long)block, n_blocks);
    return 0;
}

/* Rows: the distinct entry rows in increasing order, and the entries regrouped by row (a stable
 * counting sort, so each row keeps its entries in column order): a frame then reads the
 * per-defect errors and writes every changed sub-pixel once. */
static int index_rows(dfc_table *t, const entries *cm, char *error) {
    const size_t size = (size_t)t->width * t->height * 3;
    uint32_t *marker = alloc(size, sizeof *marker); /* 0 free, 1 changed, 2 defect; then slot + 3 */
    if (!marker) return fail(error, "out of memory");
    for (uint32_t j = 0; j < t->n_defects; j++) marker[t->defect_index[j]] = 2;
    for (uint32_t k = 0; k < t->nnz; k++) {
        if (marker[cm->row[k]] == 2) {
            free(marker);
            return fail(error, "an entry changes a defective sub-pixel");
        }
        marker[cm->row[k]] = 1;
    }
    uint32_t n = 0;
    for (size_t r = 0; r < size; r++) n += marker[r] == 1;
    t->n_rows = n;
    t->rows = alloc(n, sizeof *t->rows);
    t->row_start = alloc((size_t)n + 1, sizeof *t->row_start);
    if (!t->rows || !t->row_start) {
        free(marker);
        return fail(error, "out of memory");
    }
    n = 0;
    for (size_t r = 0; r < size; r++)
        if (marker[r] == 1) {
            t->rows[n] = (uint32_t)r;
            marker[r] = 3 + n++;
        }
    for (uint32_t k = 0; k < t->nnz; k++) t->row_start[marker[cm->row[k]] - 3 + 1]++;
    for (uint32_t r = 0; r < n; r++) t->row_start[r + 1] += t->row_start[r];
    for (uint32_t k = 0; k < t->nnz; k++) { /* row_start[r] walks row r's free places, then is restored */
        uint32_t at = t->row_start[marker[cm->row[k]] - 3]++;
        t->entry_column[at] = cm->column[k];
        t->entry_coef[at] = cm->coef[k];
        t->entry_shift[at] = cm->shift[k];
        t->entry_value[at] = (float)ldexp((double)cm->coef[k], -(int)(cm->shift[k] + ACCUMULATOR_BITS));
    }
    for (uint32_t r = n; r > 0; r--) t->row_start[r] = t->row_start[r - 1];
    t->row_start[0] = 0;
    free(marker);
    return 0;
}

static int decode_body(const uint8_t *data, size_t size, dfc_table *t, uint8_t *raw[N_STREAMS],
                       size_t raw_size[N_STREAMS], char *error) {
    if (size < 8 || memcmp(data, MAGIC, 8) != 0) return fail(error, "not a defectfix firmware table (no DFC signature)");
    if (size < HEADER_BYTES + 4) return fail(error, "truncated: %zu bytes, shorter than the header", size);
    uint32_t version = le16(data + 8), header_bytes = le16(data + 10), total = le32(data + 12);
    if (version != DFC_VERSION) return fail(error, "format version %u; this decoder reads version %d", version, DFC_VERSION);
    if (size != total) return fail(error, "truncated or padded: %zu bytes, the header says %u", size, total);
    if (crc32_of(data, size - 4) != le32(data + size - 4)) return fail(error, "checksum mismatch: the file is damaged");
    t->width = le32(data + 16);
    t->height = le32(data + 20);
    t->n_defects = le32(data + 24);
    t->nnz = le32(data + 28);
    uint32_t n_blocks = le32(data + 32);
    t->block = le32(data + 36);
    t->bits = data[40];
    uint32_t coder = data[41];
    t->hops = le32(data + 44);
    memcpy(t->geometry_digest, data + 48, 16);
    memcpy(t->pupil_digest, data + 64, 16);
    memcpy(t->operator_digest, data + 80, 16);
    if (header_bytes != HEADER_BYTES || coder != 1 || t->bits < 2 || t->bits > 16 || !t->width || !t->height
        || (uint64_t)t->width * t->height * 3 > UINT32_MAX)
        return fail(error, "unsupported header (header size %u, coder %u, %u bits, panel %u x %u)",
                    header_bytes, coder, t->bits, t->width, t->height);
    if (decode_streams(data, size, raw, raw_size, error)) return -1;
    const uint64_t L = t->n_defects, width = t->bits <= 8 ? 1 : 2;
    const int sized[5] = {S_STUCK, S_VALUES, S_MANTISSAS, S_EXPONENTS, S_BOUNDS};
    const uint64_t want[5] = {2 * L, width * t->nnz, 2 * (uint64_t)n_blocks, n_blocks, 4 * L};
    for (int k = 0; k < 5; k++)
        if (raw_size[sized[k]] != want[k])
            return fail(error, "the %s stream holds %zu bytes, not %llu", STREAM_NAMES[sized[k]], raw_size[sized[k]],
                        (unsigned long long)want[k]);
    t->defect_index = alloc(L, sizeof *t->defect_index);
    t->stuck = alloc(L, sizeof *t->stuck);
    t->error = alloc(L, sizeof *t->error);
    t->errorf = alloc(L, sizeof *t->errorf);
    t->entry_column = alloc(t->nnz, sizeof *t->entry_column);
    t->entry_coef = alloc(t->nnz, sizeof *t->entry_coef);
    t->entry_shift = alloc(t->nnz, 1);
    t->entry_value = alloc(t->nnz, sizeof *t->entry_value);
    if (!t->defect_index || !t->stuck || !t->error || !t->errorf || !t->entry_column || !t->entry_coef
        || !t->entry_shift || !t->entry_value)
        return fail(error, "out of memory");
    cursor gaps = {raw[S_DEFECT_GAPS], raw[S_DEFECT_GAPS] + raw_size[S_DEFECT_GAPS]};
    int64_t index = -1;
    const uint64_t subpixels = (uint64_t)t->width * t->height * 3;
    for (uint32_t j = 0; j < L; j++) {
        uint64_t gap;
        if (read_varint(&gaps, &gap)) return fail(error, "the defect_gaps stream ends early");
        if (gap >= subpixels || (uint64_t)(index + 1) + gap >= subpixels)
            return fail(error, "a defect lies outside the %u x %u panel", t->width, t->height);
        index += (int64_t)gap + 1;
        t->defect_index[j] = (uint32_t)index;
        t->stuck[j] = (uint16_t)le16(raw[S_STUCK] + 2 * j);
    }
    if (gaps.p != gaps.end) return fail(error, "the defect_gaps stream holds more than %u defects", t->n_defects);
    entries cm = {alloc(t->nnz, sizeof *cm.row), alloc(t->nnz, sizeof *cm.column), alloc(t->nnz, sizeof *cm.coef),
                  alloc(t->nnz, 1)};
    int status = cm.row && cm.column && cm.coef && cm.shift ? 0 : fail(error, "out of memory");
    if (!status) status = decode_entries(t, raw, raw_size, n_blocks, &cm, error);
    if (!status) status = index_rows(t, &cm, error);
    free(cm.row);
    free(cm.column);
    free(cm.coef);
    free(cm.shift);
    return status;
}

int dfc_decode(const uint8_t *data, size_t size, dfc_table *t, char *error) {
    uint8_t *raw[N_STREAMS] = {0};
    size_t raw_size[N_STREAMS] = {0};
    memset(t, 0, sizeof *t);
    int status = decode_body(data, size, t, raw, raw_size, error);
    for (int k = 0; k < N_STREAMS; k++) free(raw[k]);
    if (status) dfc_free(t);
    return status;
}

int dfc_load_file(const char *path, dfc_table *t, char *error) {
    memset(t, 0, sizeof *t);
    FILE *f = fopen(path, "rb");
    if (!f) return fail(error, "cannot open %s", path);
    uint8_t *data = NULL;
    size_t size = 0, capacity = 0, got;
    do { /* read to the end without trusting the file's size up front */
        if (size == capacity) {
            capacity = capacity ? 2 * capacity : 1 << 16;
            uint8_t *grown = realloc(data, capacity);
            if (!grown) {
                free(data);
                fclose(f);
                return fail(error, "out of memory");
            }
            data = grown;
        }
        got = fread(data + size, 1, capacity - size, f);
        size += got;
    } while (got);
    int bad = ferror(f);
    fclose(f);
    int status = bad ? fail(error, "cannot read %s", path) : dfc_decode(data, size, t, error);
    free(data);
    return status;
}

void dfc_apply_fixed(dfc_table *t, const uint16_t *in, uint16_t *out) {
    memcpy(out, in, (size_t)t->width * t->height * 3 * sizeof *out);
    for (uint32_t j = 0; j < t->n_defects; j++) t->error[j] = (int64_t)t->stuck[j] - in[t->defect_index[j]];
    for (uint32_t r = 0; r < t->n_rows; r++) {
        int64_t acc = 0;
        for (uint32_t k = t->row_start[r]; k < t->row_start[r + 1]; k++) {
            const unsigned s = t->entry_shift[k];
            acc += floor_shift((int64_t)t->entry_coef[k] * t->error[t->entry_column[k]] + ((int64_t)1 << (s - 1)), s);
        }
        int64_t v = in[t->rows[r]] + floor_shift(acc + ((int64_t)1 << (ACCUMULATOR_BITS - 1)), ACCUMULATOR_BITS);
        out[t->rows[r]] = (uint16_t)(v < 0 ? 0 : v > CODE_MAX ? CODE_MAX : v);
    }
    for (uint32_t j = 0; j < t->n_defects; j++) out[t->defect_index[j]] = t->stuck[j];
}

void dfc_apply_float(dfc_table *t, const float *in, float *out) {
    memcpy(out, in, (size_t)t->width * t->height * 3 * sizeof *out);
    for (uint32_t j = 0; j < t->n_defects; j++)
        t->errorf[j] = (float)(t->stuck[j] / (double)CODE_MAX) - in[t->defect_index[j]];
    for (uint32_t r = 0; r < t->n_rows; r++) {
        float acc = 0.0f;
        for (uint32_t k = t->row_start[r]; k < t->row_start[r + 1]; k++)
            acc += t->entry_value[k] * t->errorf[t->entry_column[k]];
        float v = in[t->rows[r]] + acc;
        out[t->rows[r]] = v < 0.0f ? 0.0f : v > 1.0f ? 1.0f : v;
    }
    for (uint32_t j = 0; j < t->n_defects; j++) out[t->defect_index[j]] = (float)(t->stuck[j] / (double)CODE_MAX);
}
