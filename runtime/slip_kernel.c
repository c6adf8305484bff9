/* The slip watch's travel error of one frame (runtime/slip.py, travel_error), compiled.
 *
 * The same arithmetic as the numpy path, operation for operation (built without fused
 * multiply-adds: calib/native.py), so the results are equal bit for bit: the pairs in row-major
 * order (lump, then detection), their errors sorted stably, the largest cluster, its median and
 * the parallax samples in sorted order. Returns 1 with a result, 0 for none, -1 when an error
 * is not finite (the caller then takes the numpy path, whose ordering of NaN is its own).
 *
 * One block of doubles in and out (runtime/slip_native.py lays it out):
 * p (NP): [search_mm, y_tol_mm, tol_abs_h, tol_abs_r, tol_rel_h, tol_rel_r, parallax_per_mm,
 *          cluster_mm, min_pairs, min_share, parallax_step_mm, parallax_height_mm];
 * the lumps (n): pxy (x, y rows), moved, phr (height, radius rows); the detections (m): dxy,
 * dhr; out: res [error, agreeing rows, samples], rows (n), samples (n*m). */
#include <math.h>
#include <stdlib.h>

enum { P_SEARCH, P_YTOL, P_TAH, P_TAR, P_TRH, P_TRR, P_PARALLAX, P_CLUSTER, P_MIN_PAIRS,
       P_MIN_SHARE, P_PSTEP, P_PHEIGHT, NP };

static double np_max(double a, double b) {      /* numpy's maximum: NaN when either is */
    if (a != a || b != b) return NAN;
    return a >= b ? a : b;
}

static void merge_sort(long *idx, long *tmp, long n, const double *key) {
    /* stable, ascending by key (all finite) */
    if (n < 2) return;
    long h = n / 2;
    merge_sort(idx, tmp, h, key);
    merge_sort(idx + h, tmp, n - h, key);
    long i = 0, j = h, k = 0;
    while (i < h && j < n) tmp[k++] = (key[idx[j]] < key[idx[i]]) ? idx[j++] : idx[i++];
    while (i < h) tmp[k++] = idx[i++];
    while (j < n) tmp[k++] = idx[j++];
    for (k = 0; k < n; k++) idx[k] = tmp[k];
}

static long pairs(const double *p, long n, long m, const double *pxy, const double *moved,
                  const double *phr, const double *dxy, const double *dhr, long *ti, long *di,
                  double *d, double *measured) {
    long c = 0;
    for (long i = 0; i < n; i++) {
        double ph = phr[2 * i], pr = phr[2 * i + 1];
        double lim_h = np_max(p[P_TAH], p[P_TRH] * ph);
        double lim_r = np_max(p[P_TAR], p[P_TRR] * pr);
        for (long j = 0; j < m; j++) {
            if (!(fabs(dxy[2 * j + 1] - pxy[2 * i + 1]) <= p[P_YTOL])) continue;  /* most */
            double x = dxy[2 * j] - pxy[2 * i];
            if (!(fabs(x) <= p[P_SEARCH])) continue;
            if (!(fabs(dhr[2 * j] - ph) <= lim_h) || !(fabs(dhr[2 * j + 1] - pr) <= lim_r))
                continue;
            ti[c] = i;
            di[c] = j;
            measured[c] = x + moved[i];
            d[c] = measured[c] / (1.0 - p[P_PARALLAX] * ph) - moved[i];
            c++;
        }
    }
    return c;
}

static void cluster(const double *d, const long *order, long c, double width, long *best,
                    long *count) {
    /* the first of the largest runs of sorted errors within width of their first */
    long hi = 0;
    *best = 0;
    *count = -1;
    for (long k = 0; k < c; k++) {
        double top = d[order[k]] + width;
        if (hi < k) hi = k;
        while (hi < c && d[order[hi]] <= top) hi++;
        if (hi - k > *count) { *count = hi - k; *best = k; }
    }
}

static int travel_error(const double *p, long n, long m, const double *pxy, const double *moved,
                        const double *phr, const double *dxy, const double *dhr, long *work,
                        double *dwork, double *res, double *rows, double *samples) {
    long cap = n * m, *ti = work, *di = work + cap, *order = work + 2 * cap;
    long *tmp = work + 3 * cap, *mark = work + 4 * cap;
    double *d = dwork, *measured = dwork + cap;
    long c = pairs(p, n, m, pxy, moved, phr, dxy, dhr, ti, di, d, measured);
    long lumps = 0;
    for (long k = 0; k < c; k++) {
        if (!isfinite(d[k])) return -1;
        if (k == 0 || ti[k] != ti[k - 1]) lumps++;      /* ti ascends */
    }
    if ((double)lumps < p[P_MIN_PAIRS]) return 0;
    for (long k = 0; k < c; k++) order[k] = k;
    merge_sort(order, tmp, c, d);
    long best, count;
    cluster(d, order, c, p[P_CLUSTER], &best, &count);
    for (long i = 0; i < n; i++) mark[i] = 0;
    long agree = 0, r = 0, s = 0;
    for (long k = best; k < best + count; k++) if (!mark[ti[order[k]]]++) agree++;
    if ((double)agree < p[P_MIN_PAIRS] || (double)agree < p[P_MIN_SHARE] * (double)lumps) return 0;
    for (long i = 0; i < n; i++) if (mark[i]) rows[r++] = (double)i;
    for (long k = best; k < best + count; k++) {
        long q = order[k];
        double mv = moved[ti[q]], h = phr[2 * ti[q]];
        if (fabs(mv) >= p[P_PSTEP] && h >= p[P_PHEIGHT]) samples[s++] = (1.0 - measured[q] / mv) / h;
    }
    long mid = best + count / 2;
    res[0] = (count % 2) ? d[order[mid]] : (d[order[mid - 1]] + d[order[mid]]) / 2.0;
    res[1] = (double)agree;
    res[2] = (double)s;
    return 1;
}

int slip_travel_error(double *blk, long n, long m) {
    const double *p = blk, *pxy = p + NP, *moved = pxy + 2 * n, *phr = moved + n;
    const double *dxy = phr + 2 * n, *dhr = dxy + 2 * m;
    double *res = blk + NP + 5 * n + 4 * m, *rows = res + 3, *samples = rows + n;
    long cap = n * m;
    long *work = malloc(((size_t)cap * 4 + (size_t)n + 1) * sizeof(long));
    double *dwork = malloc(((size_t)cap * 2 + 1) * sizeof(double));
    int status = (work && dwork) ? travel_error(p, n, m, pxy, moved, phr, dxy, dhr, work, dwork,
                                                res, rows, samples) : -1;
    free(work);
    free(dwork);
    return status;
}
