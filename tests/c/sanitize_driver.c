/*
 * Drives a generated fjm-codegen controller over states read from a file, for
 * builds with -fsanitize=address,undefined.
 *
 * Usage: driver STATES OUT. STATES holds records of NX + 1 native doubles
 * (t, x[0..NX-1]); OUT receives, per record, the status as a double followed
 * by u[0..N-1]. Every call gets exactly sized heap buffers so that AddressSanitizer
 * catches any read or write past them. Exit code 0 means every record was
 * evaluated; the invariants on the outputs are checked by the caller.
 *
 * Build: -include fjm_TASK.h -DFJM_CONTROL=fjm_TASK_control -DFJM_NX=... -DFJM_N=...
 *   [-DFJM_REAL=float]
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#ifndef FJM_REAL
#define FJM_REAL double
#endif

typedef FJM_REAL real_t;

int main(int argc, char **argv)
{
    FILE *in, *out;
    double record[FJM_NX + 1], result[FJM_N + 1];
    long count = 0;
    int i;

    if (argc != 3) {
        fprintf(stderr, "usage: %s STATES OUT\n", argv[0]);
        return 64;
    }
    in = fopen(argv[1], "rb");
    out = fopen(argv[2], "wb");
    if (!in || !out) {
        perror("fopen");
        return 66;
    }
    while (fread(record, sizeof record, 1, in) == 1) {
        real_t *x = malloc(FJM_NX * sizeof *x);
        real_t *u = malloc(FJM_N * sizeof *u);
        if (!x || !u) {
            return 70;
        }
        for (i = 0; i < FJM_NX; ++i) {
            x[i] = (real_t)record[i + 1];
        }
        for (i = 0; i < FJM_N; ++i) {
            u[i] = (real_t)12345; /* the controller must overwrite every entry */
        }
        result[0] = (double)FJM_CONTROL((real_t)record[0], x, u);
        for (i = 0; i < FJM_N; ++i) {
            result[i + 1] = (double)u[i];
        }
        if (fwrite(result, sizeof result, 1, out) != 1) {
            perror("fwrite");
            return 74;
        }
        free(x);
        free(u);
        ++count;
    }
    fclose(in);
    if (fclose(out) != 0) {
        return 74;
    }
    fprintf(stdout, "%ld\n", count);
    return 0;
}
