/* The belt tracker's per-frame work in C (runtime/native.py loads it through ctypes).
 *
 * It does exactly what runtime/tracker.py's numpy path does, in the same order and with the
 * same floating-point operations, so both give the same tracks bit for bit (the tests run
 * whole streams through both). Tables are the tracker's own numpy arrays, row-major:
 *   F (cap, 9)  double  SX SY SH SR LX LY LH LR LT   (sums, last sighting, travel at it)
 *   I (cap, 7)  int64   ID NHIT CONF FFRAME MISS LFRAME LENC
 *   V (cap, nc + 1) int32 class votes, the last column counts unknown codes
 * Detections D (m, 4): xi, y, height, radius (material coordinates, mm).
 *
 * trk_gate  finishes D (xi = x - T) and the class columns, gates every track/detection pair by position
 *           (constant or travel-dependent gate) and by height/radius, and says whether the
 *           pairs are ambiguous (a track or a detection in two pairs);
 * trk_apply folds the (now one-to-one) pairs in, counts misses, confirms, suppresses
 *           unassigned detections inside confirmed lumps and appends the new tracks.
 * Build: gcc -O2 (no -ffast-math: IEEE arithmetic as numpy's).
 */
#include <math.h>
#include <stdint.h>

enum { SX, SY, SH, SR, LX, LY, LH, LR, LT, NF };
enum { ID, NHIT, CONF, FFRAME, MISS, LFRAME, LENC, NI };

/* double parameters */
enum { P_T, P_GMIN, P_GMAX, P_K, P_SIG2, P_SREL, P_TOL_ABS_H, P_TOL_ABS_R, P_TOL_REL_H,
       P_TOL_REL_R, P_MID, P_HALF, P_SUPPRESS, NP };
/* integer parameters (in), counts (out) */
enum { Q_N, Q_M, Q_FRAME, Q_ENCODER, Q_MIN_HITS, Q_NC, Q_GATE_CONST, Q_NEXT_ID, Q_PAIR_CAP,
       Q_PREPARED, Q_NPAIRS, Q_AMBIGUOUS, Q_NEW, Q_NCONF, Q_SUPPRESSED, Q_MISSED, NQ };
enum { MISSED = 2 };   /* seen[t] of a track that counted a miss this frame */
/* slots of the pointer table both entry points take (one argument: a cheap call) */
enum { A_F, A_I, A_V, A_P, A_Q, A_D, A_CLS, A_CCOL, A_TI, A_DI, A_DP, A_G, A_DCOUNT, A_DET,
       A_CONF, A_B, A_ZT, A_SEEN, A_ASSIGNED, NA };

/* Gate. In: D (m,4) with the detections' belt x (not yet xi), y, height, radius; cls (m,).
 * Out: D's first column as xi = x - T and ccol (m,), once per frame (Q_PREPARED); pairs ti,
 * di, dp (distance), g (gate), at most Q_PAIR_CAP of them written; Q_NPAIRS = the number of
 * pairs (when it exceeds the capacity the caller grows the buffers and calls again);
 * Q_AMBIGUOUS; dcount (m,) scratch. */
void trk_gate(void **a)
{
    const double *F = a[A_F], *P = a[A_P];
    int64_t *Q = a[A_Q], *ccol = a[A_CCOL], *ti = a[A_TI], *di = a[A_DI], *dcount = a[A_DCOUNT];
    const int64_t *cls = a[A_CLS];
    double *D = a[A_D], *dp = a[A_DP], *g = a[A_G];
    const int64_t n = Q[Q_N], m = Q[Q_M], nc = Q[Q_NC], cap = Q[Q_PAIR_CAP];
    const double T = P[P_T], gmin = P[P_GMIN];
    if (!Q[Q_PREPARED]) {
        for (int64_t j = 0; j < m; j++) {
            D[4 * j] = D[4 * j] - T;
            ccol[j] = (cls[j] >= 0 && cls[j] < nc) ? cls[j] : nc;
        }
        Q[Q_PREPARED] = 1;
    }
    for (int64_t j = 0; j < m; j++) dcount[j] = 0;
    int64_t k = 0;
    int ambiguous = 0;
    for (int64_t t = 0; t < n; t++) {
        const double *f = F + NF * t;
        double gate = gmin, prefilter = gmin + 1.0;
        if (!Q[Q_GATE_CONST]) {
            double s = P[P_SREL] * (T - f[LT]);
            gate = P[P_K] * sqrt(P[P_SIG2] + s * s);
            if (gate < gmin) gate = gmin;         /* np.clip */
            if (gate > P[P_GMAX]) gate = P[P_GMAX];
            prefilter = INFINITY;                 /* the numpy path computes every distance */
        }
        const double tol_h = fmax(P[P_TOL_ABS_H], P[P_TOL_REL_H] * f[LH]);
        const double tol_r = fmax(P[P_TOL_ABS_R], P[P_TOL_REL_R] * f[LR]);
        int64_t first = k;
        for (int64_t j = 0; j < m; j++) {
            const double *d = D + 4 * j;
            double dx = d[0] - f[LX];
            if (!(fabs(dx) <= prefilter)) continue;
            double dist = hypot(dx, d[1] - f[LY]);
            if (!(dist <= gate)) continue;
            if (!(fabs(d[2] - f[LH]) <= tol_h && fabs(d[3] - f[LR]) <= tol_r)) continue;
            if (k < cap) { ti[k] = t; di[k] = j; dp[k] = dist; g[k] = gate; }
            if (k > first || ++dcount[j] > 1) ambiguous = 1;   /* short-circuit: count once */
            k++;
        }
    }
    Q[Q_NPAIRS] = k;
    Q[Q_AMBIGUOUS] = ambiguous;
}

static void confirm_row(const double *F, const int64_t *I, const int32_t *V, int64_t nc,
                        int64_t row, double *B)
{
    const double *f = F + NF * row;
    const int64_t *it = I + NI * row;
    const int32_t *v = V + (nc + 1) * row;
    const double hits = (double)it[NHIT];
    int64_t best = -1;
    int32_t vmax = 0;
    for (int64_t c = 0; c < nc; c++)              /* argmax: the first largest; none → -1 */
        if (v[c] > vmax) { vmax = v[c]; best = c; }
    B[0] = (double)it[ID];
    B[1] = f[SX] / hits;
    B[2] = f[SY] / hits;
    B[3] = f[SH] / hits;
    B[4] = (double)best;
    B[5] = 0.0;
}

/* Apply. Pairs (ti, di) one-to-one, ti ascending; F, I, V have room for n + m rows.
 * Out: det (m,) track id or -1, conf_ids and B (k, 6) of the tracks confirmed this frame,
 * Q_NEW, Q_NCONF, Q_SUPPRESSED, Q_MISSED (tracks that counted a miss, marked MISSED in seen:
 * the caller re-tests them exactly). Scratch: zt (2n) doubles, seen (n), assigned (m). */
void trk_apply(void **a)
{
    double *F = a[A_F], *B = a[A_B], *zt = a[A_ZT];
    int64_t *I = a[A_I], *Q = a[A_Q], *det = a[A_DET], *conf_ids = a[A_CONF];
    int32_t *V = a[A_V];
    const double *D = a[A_D], *P = a[A_P];
    const int64_t *ccol = a[A_CCOL], *ti = a[A_TI], *di = a[A_DI];
    uint8_t *seen = a[A_SEEN], *assigned = a[A_ASSIGNED];
    const int64_t n = Q[Q_N], m = Q[Q_M], nc = Q[Q_NC], np_ = Q[Q_NPAIRS];
    const int64_t frame = Q[Q_FRAME], encoder = Q[Q_ENCODER], min_hits = Q[Q_MIN_HITS];
    const double T = P[P_T];
    int64_t nconf = 0;
    for (int64_t t = 0; t < n; t++) {            /* last sightings before this frame */
        zt[2 * t] = F[NF * t + LX];
        zt[2 * t + 1] = F[NF * t + LY];
        seen[t] = 0;
    }
    for (int64_t j = 0; j < m; j++) { det[j] = -1; assigned[j] = 0; }
    for (int64_t p = 0; p < np_; p++) {          /* fuse */
        double *f = F + NF * ti[p];
        int64_t *it = I + NI * ti[p];
        const double *d = D + 4 * di[p];
        f[SX] += d[0]; f[SY] += d[1]; f[SH] += d[2]; f[SR] += d[3];
        f[LX] = d[0]; f[LY] = d[1]; f[LH] = d[2]; f[LR] = d[3];
        f[LT] = T;
        it[NHIT] += 1;
        it[MISS] = 0; it[LFRAME] = frame; it[LENC] = encoder;
        V[(nc + 1) * ti[p] + ccol[di[p]]] += 1;
        det[di[p]] = it[ID];
        assigned[di[p]] = 1;
        seen[ti[p]] = 1;
    }
    const double tm = T - P[P_MID];
    int64_t nmissed = 0;
    for (int64_t t = 0; t < n; t++)              /* expected (wholly inside the field), unseen */
        if (!seen[t] && fabs(F[NF * t + LX] + tm) + F[NF * t + LR] <= P[P_HALF]) {
            I[NI * t + MISS] += 1;
            seen[t] = MISSED;
            nmissed++;
        }
    for (int64_t p = 0; p < np_; p++) {          /* tentative tracks with enough sightings */
        int64_t *it = I + NI * ti[p];
        if (it[CONF] == 0 && it[NHIT] >= min_hits) {
            it[CONF] = 1;
            conf_ids[nconf] = it[ID];
            confirm_row(F, I, V, nc, ti[p], B + 6 * nconf);
            nconf++;
        }
    }
    int any_conf = 0;
    for (int64_t t = 0; t < n && !any_conf; t++) any_conf = I[NI * t + CONF] == 1;
    int64_t size = n, next_id = Q[Q_NEXT_ID], suppressed = 0, k = 0;
    for (int64_t j = 0; j < m; j++) {            /* new tracks from unassigned detections */
        if (assigned[j]) continue;
        const double *d = D + 4 * j;
        if (any_conf) {                          /* inside a confirmed lump: that lump */
            int close = 0;
            for (int64_t t = 0; t < n && !close; t++) {
                if (I[NI * t + CONF] != 1) continue;
                double dist = hypot(d[0] - zt[2 * t], d[1] - zt[2 * t + 1]);
                close = dist < P[P_SUPPRESS] * fmax(F[NF * t + LR], d[3]);
            }
            if (close) { suppressed++; continue; }
        }
        int64_t row = size + k;
        double *f = F + NF * row;
        int64_t *it = I + NI * row;
        int32_t *v = V + (nc + 1) * row;
        for (int c = 0; c < 4; c++) { f[c] = d[c]; f[4 + c] = d[c]; }
        f[LT] = T;
        for (int c = 0; c < NI; c++) it[c] = 0;
        it[ID] = next_id + k; it[NHIT] = 1; it[LFRAME] = frame; it[FFRAME] = frame;
        it[LENC] = encoder;
        for (int64_t c = 0; c <= nc; c++) v[c] = 0;
        v[ccol[j]] = 1;
        det[j] = it[ID];
        k++;
    }
    if (min_hits <= 1)                           /* every new track is a lump at once */
        for (int64_t i = 0; i < k; i++) {
            I[NI * (size + i) + CONF] = 1;
            conf_ids[nconf] = I[NI * (size + i) + ID];
            confirm_row(F, I, V, nc, size + i, B + 6 * nconf);
            nconf++;
        }
    Q[Q_NEW] = k;
    Q[Q_NCONF] = nconf;
    Q[Q_SUPPRESSED] = suppressed;
    Q[Q_MISSED] = nmissed;
}
