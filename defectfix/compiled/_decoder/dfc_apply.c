/* dfc-apply: the reference decoder as a command, for trying a table without Python.
 *
 *   cc -std=c99 -O2 dfc_apply.c dfc.c -lzstd -lm -o dfc-apply
 *   ./dfc-apply panel.dfc frame.raw corrected.raw
 *
 * frame.raw: the panel's 3 W H sub-pixel codes as little-endian uint16, row-major RGB (value =
 * code / 65535); corrected.raw: the fixed-point apply of docs/firmware-format.md, same layout.
 * Exit code 0, or 2 with one line on stderr. */
#include <stdio.h>
#include <stdlib.h>

#include "dfc.h"

static int fail(const char *message, const char *detail) {
    fprintf(stderr, "dfc-apply: error: %s%s\n", message, detail);
    return 2;
}

int main(int argc, char **argv) {
    if (argc != 4) return fail("usage: dfc-apply TABLE.dfc FRAME.raw OUT.raw", "");
    dfc_table table;
    char error[DFC_ERROR_BYTES];
    if (dfc_load_file(argv[1], &table, error)) {
        fprintf(stderr, "dfc-apply: error: %s: %s\n", argv[1], error);
        return 2;
    }
    size_t n = (size_t)table.width * table.height * 3;
    uint8_t *bytes = malloc(2 * n + 1);
    uint16_t *in = malloc(n * sizeof *in), *out = malloc(n * sizeof *out);
    int status = 0;
    FILE *f = fopen(argv[2], "rb");
    if (!bytes || !in || !out) status = fail("out of memory", "");
    else if (!f) status = fail("cannot open ", argv[2]);
    else if (fread(bytes, 1, 2 * n + 1, f) != 2 * n) status = fail("the frame must hold 3 W H uint16 codes: ", argv[2]);
    if (f) fclose(f);
    if (!status) {
        for (size_t i = 0; i < n; i++) in[i] = (uint16_t)(bytes[2 * i] | bytes[2 * i + 1] << 8);
        dfc_apply_fixed(&table, in, out);
        for (size_t i = 0; i < n; i++) {
            bytes[2 * i] = (uint8_t)(out[i] & 0xFF);
            bytes[2 * i + 1] = (uint8_t)(out[i] >> 8);
        }
        f = fopen(argv[3], "wb");
        if (!f || fwrite(bytes, 1, 2 * n, f) != 2 * n) status = fail("cannot write ", argv[3]);
        if (f && fclose(f)) status = fail("cannot write ", argv[3]);
    }
    free(bytes);
    free(in);
    free(out);
    dfc_free(&table);
    return status;
}
