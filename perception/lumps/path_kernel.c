/* The contact path's dynamic programme (perception/lumps/path_search.py), compiled: the same
   double arithmetic as its numpy path, in the same order, so the same path bit for bit.

   cost (t, m) row-major; start (m) 0/1; pen (2k + 1): the cost of each sideways shift
   -k..k; acc ((t, m + 2k), scratch); back ((t - 1, m), scratch). On return path (t) holds
   the column of the best path in each row. Returns 0, or -1 when a step would leave the
   columns (numpy's path is then used: it never happens on a finite cost). */
#include <math.h>
#include <stdint.h>

int64_t contact_dp(const double *cost, const uint8_t *start, int64_t t, int64_t m, int64_t k,
                   const double *pen, double *acc, int64_t *back, int64_t *path)
{
    const int64_t w = m + 2 * k, ns = 2 * k + 1;
    for (int64_t i = 0; i < t * w; i++)
        acc[i] = INFINITY;
    for (int64_t j = 0; j < m; j++)
        acc[k + j] = start[j] ? cost[j] : INFINITY;
    for (int64_t i = 1; i < t; i++) {
        const double *before = acc + (i - 1) * w;   /* before[j + s]: column j shifted by s - k */
        double *row = acc + i * w + k;
        int64_t *from = back + (i - 1) * m;
        for (int64_t j = 0; j < m; j++) {
            double best = before[j] + pen[0];
            int64_t at = 0;
            for (int64_t s = 1; s < ns; s++) {
                double v = before[j + s] + pen[s];
                if (v < best) { best = v; at = s; }      /* the first least, as argmin */
            }
            row[j] = best + cost[i * m + j];
            from[j] = j + at - k;
        }
    }
    const double *last = acc + (t - 1) * w + k;
    int64_t j = 0;
    double least = start[0] ? last[0] : INFINITY;
    for (int64_t c = 1; c < m; c++) {
        double v = start[c] ? last[c] : INFINITY;
        if (v < least) { least = v; j = c; }
    }
    for (int64_t i = t - 1; i > 0; i--) {
        path[i] = j;
        j = back[(i - 1) * m + j];
        if (j < 0 || j >= m)
            return -1;
    }
    path[0] = j;
    return 0;
}
