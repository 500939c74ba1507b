/* The passive 2-link arm, B arms x T classical RK4 steps, written for the CPU's limit: structure
   of arrays, blocks of 64 arms kept in L1 across all steps, OpenMP threads over blocks, the inner
   loop over arms vectorized (glibc's vector sin/cos under -ffast-math). REAL is double unless
   compiled with -DREAL=float. Input (binary, REAL): 7B base parameters (a_1..a_7 per arm), then
   4B states (q1, q2, qd1, qd2 per arm); output: the 4B final states. Prints the seconds of the
   stepping loop alone.

   Build: gcc -O3 -march=native -ffast-math -fopenmp arm_rk4.c -o arm_rk4 -lm [-DREAL=float]
   Run:   arm_rk4 B T DT in.bin out.bin                                                        */
#include <math.h>
#include <tgmath.h> /* cos of a float is cosf (and its vector form) when REAL is float */
#include <omp.h>
#include <stdio.h>
#include <stdlib.h>
#ifndef REAL
#define REAL double
#endif
#define BLOCK 64

/* joint accelerations of the passive arm: M(q) qdd = -(h + D qd + g) solved by Cramer's rule.
   S2 is taken as cos(q2 - pi/2): gcc would fuse a sin and cos of one argument into sincos,
   which has no vector form. */
static inline void acc(REAL M12, REAL m11, REAL m22, REAL D1, REAL D2, REAL g1, REAL g2, REAL q1, REAL q2,
                       REAL w1, REAL w2, REAL *a1, REAL *a2) {
    REAL C2 = cos(q2), S2 = cos(q2 - (REAL)M_PI_2), C1 = cos(q1), C12 = cos(q1 + q2);
    REAL Ma = 2 * M12 * C2 + m11, Mb = M12 * C2 + m22;
    REAL r1 = M12 * S2 * (w2 * w2 + 2 * w1 * w2) - D1 * w1 - (g1 * C1 + g2 * C12);
    REAL r2 = -M12 * S2 * w1 * w1 - D2 * w2 - g2 * C12;
    REAL inv = 1 / (Ma * m22 - Mb * Mb);
    *a1 = (m22 * r1 - Mb * r2) * inv;
    *a2 = (Ma * r2 - Mb * r1) * inv;
}

int main(int argc, char **argv) {
    if (argc != 6) { fprintf(stderr, "usage: arm_rk4 B T DT in.bin out.bin\n"); return 2; }
    int B = atoi(argv[1]), T = atoi(argv[2]);
    REAL h = (REAL)atof(argv[3]);
    REAL *in = malloc(sizeof(REAL) * 11 * (size_t)B), *p[7], *x[4];
    FILE *f = fopen(argv[4], "rb");
    if (!f || fread(in, sizeof(REAL), 11 * (size_t)B, f) != 11 * (size_t)B) { fprintf(stderr, "cannot read %s\n", argv[4]); return 2; }
    fclose(f);
    for (int k = 0; k < 7; k++) p[k] = malloc(sizeof(REAL) * (size_t)B);
    for (int k = 0; k < 4; k++) x[k] = malloc(sizeof(REAL) * (size_t)B);
    for (int i = 0; i < B; i++) {
        for (int k = 0; k < 7; k++) p[k][i] = in[7 * (size_t)i + k];
        for (int k = 0; k < 4; k++) x[k][i] = in[7 * (size_t)B + 4 * (size_t)i + k];
    }
    double t0 = omp_get_wtime();
#pragma omp parallel for schedule(static)
    for (int b0 = 0; b0 < B; b0 += BLOCK) {
        int n = B - b0 < BLOCK ? B - b0 : BLOCK;
        REAL *restrict Q1 = x[0] + b0, *restrict Q2 = x[1] + b0, *restrict V1 = x[2] + b0, *restrict V2 = x[3] + b0;
        const REAL *restrict P0 = p[0] + b0, *restrict P1 = p[1] + b0, *restrict P2 = p[2] + b0, *restrict P3 = p[3] + b0,
                   *restrict P4 = p[4] + b0, *restrict P5 = p[5] + b0, *restrict P6 = p[6] + b0;
        for (int s = 0; s < T; s++) {
#pragma omp simd
            for (int i = 0; i < n; i++) {
                REAL a, b, c, d, e, g, k, l, x1 = Q1[i], x2 = Q2[i], y1 = V1[i], y2 = V2[i];
                REAL c0 = P0[i], c1 = P1[i], c2 = P2[i], c3 = P3[i], c4 = P4[i], c5 = P5[i], c6 = P6[i];
                acc(c0, c1, c2, c3, c4, c5, c6, x1, x2, y1, y2, &a, &b);
                REAL u1 = y1 + h / 2 * a, u2 = y2 + h / 2 * b;
                acc(c0, c1, c2, c3, c4, c5, c6, x1 + h / 2 * y1, x2 + h / 2 * y2, u1, u2, &c, &d);
                REAL v1 = y1 + h / 2 * c, v2 = y2 + h / 2 * d;
                acc(c0, c1, c2, c3, c4, c5, c6, x1 + h / 2 * u1, x2 + h / 2 * u2, v1, v2, &e, &g);
                REAL w1 = y1 + h * e, w2 = y2 + h * g;
                acc(c0, c1, c2, c3, c4, c5, c6, x1 + h * v1, x2 + h * v2, w1, w2, &k, &l);
                Q1[i] = x1 + h / 6 * (y1 + 2 * u1 + 2 * v1 + w1);
                Q2[i] = x2 + h / 6 * (y2 + 2 * u2 + 2 * v2 + w2);
                V1[i] = y1 + h / 6 * (a + 2 * c + 2 * e + k);
                V2[i] = y2 + h / 6 * (b + 2 * d + 2 * g + l);
            }
        }
    }
    double seconds = omp_get_wtime() - t0;
    f = fopen(argv[5], "wb");
    if (!f) { fprintf(stderr, "cannot write %s\n", argv[5]); return 2; }
    for (int i = 0; i < B; i++) for (int k = 0; k < 4; k++) fwrite(&x[k][i], sizeof(REAL), 1, f);
    fclose(f);
    printf("%.6f\n", seconds);
    return 0;
}
