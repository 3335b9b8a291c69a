/*
 * libFuzzer target for a generated fjm-codegen controller.
 *
 * The input bytes are read as doubles: t first, then x[0..NX-1] (missing
 * bytes are zero). Whatever the bytes, the controller must return a defined
 * status, zero torques on any error, finite torques within the limit, and the
 * same answer twice (no hidden state). A violation aborts, which libFuzzer
 * reports as a crash.
 *
 * Build (clang): -fsanitize=fuzzer,address,undefined -include fjm_TASK.h
 *   -DFJM_CONTROL=fjm_TASK_control -DFJM_NX=... -DFJM_N=... -DFJM_LIMIT=...
 *   [-DFJM_REAL=float]
 */
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#ifndef FJM_REAL
#define FJM_REAL double
#endif

typedef FJM_REAL real_t;

static void fail(const char *what, int status, const real_t *x, real_t t)
{
    int i;
    fprintf(stderr, "fjm fuzz: %s (status %d) at t=%.17g x=[", what, status, (double)t);
    for (i = 0; i < FJM_NX; ++i) {
        fprintf(stderr, "%s%.17g", i ? ", " : "", (double)x[i]);
    }
    fprintf(stderr, "]\n");
    abort();
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    real_t values[FJM_NX + 1];
    real_t *x, *u, *again, t;
    size_t used = size < sizeof values ? size : sizeof values;
    int i, status, status2, nonfinite = 0;

    memset(values, 0, sizeof values);
    memcpy(values, data, used); /* memcpy: the bytes need not be aligned */
    t = values[0];
    /* exactly sized heap buffers, so that ASan sees any access past the ends */
    x = malloc(FJM_NX * sizeof *x);
    u = malloc(FJM_N * sizeof *u);
    again = malloc(FJM_N * sizeof *again);
    if (!x || !u || !again) {
        abort();
    }
    memcpy(x, values + 1, FJM_NX * sizeof *x);
    nonfinite = !isfinite(t);
    for (i = 0; i < FJM_NX; ++i) {
        nonfinite |= !isfinite(x[i]);
    }
    status = FJM_CONTROL(t, x, u);
    if (status != 0 && status != 1 && status != 2) {
        fail("undefined status code", status, x, t);
    }
    if (nonfinite != (status == 1)) {
        fail("non-finite input not reported as status 1, or reported without cause", status, x, t);
    }
    for (i = 0; i < FJM_N; ++i) {
        if (!isfinite(u[i])) {
            fail("non-finite torque", status, x, t);
        }
        if (fabs((double)u[i]) > (double)(FJM_LIMIT)) {
            fail("torque beyond the limit", status, x, t);
        }
        if (status != 0 && u[i] != 0) {
            fail("non-zero torque with an error status", status, x, t);
        }
    }
    status2 = FJM_CONTROL(t, x, again);
    if (status2 != status || memcmp(u, again, FJM_N * sizeof *u) != 0) {
        fail("a second call gave a different answer", status2, x, t);
    }
    free(x);
    free(u);
    free(again);
    return 0;
}
