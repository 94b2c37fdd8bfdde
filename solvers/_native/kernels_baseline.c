/* The kernels for the compiler's default target (x86-64 baseline: SSE2; any other CPU). */
#define NATIVE_TABLE native_table_baseline
#define NATIVE_ISA_NAME "baseline"
#include "kernels_impl.h"
