/* The kernels again, for x86-64 CPUs with AVX2 and FMA (chosen at run time by module.c).
 *
 * The target pragma applies to every function below it, so the same source compiles to
 * 256-bit-capable code with fused multiply-adds without -mavx2 on the command line: the rest of
 * the extension stays baseline and runs on any x86-64 CPU. Elsewhere this file is empty.
 */
#include "kernels.h"
#ifdef SOLVERS_NATIVE_HAVE_AVX2
#include <stdint.h>
#include <string.h>
#if defined(__clang__)
#pragma clang attribute push(__attribute__((target("avx2,fma"))), apply_to = function)
#else
#pragma GCC target("avx2,fma")
#endif
#define NATIVE_TABLE native_table_avx2
#define NATIVE_ISA_NAME "avx2"
#include "kernels_impl.h"
#if defined(__clang__)
#pragma clang attribute pop
#endif
#else
typedef int native_avx2_unused; /* ISO C forbids an empty translation unit */
#endif
