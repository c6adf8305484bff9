/* The damped Newton inverse of the lens (kinematics/camera.py: _newton and
 * _distortion_and_jacobian), point by point, for lenses without thin prism or tilt:
 * c = [k1, k2, p1, p2, k3, k4, k5, k6]. The same start (the distorted point), step halving,
 * stopping rule and "not inverted" tests; a point flagged F_NOT_INVERTED is left to the numpy
 * path (its radial restart and NaN). With P_PIXELS the input is pixels: K is inverted first
 * (kinematics.camera._pixels_to_normalized, the same operations) and a pixel beyond the valid
 * radius (Camera.within_valid_radius: hypot(u - cx, v - cy) <= radius) is flagged F_OUTSIDE
 * and NaN. Built by calib.native.build_shared, loaded by kinematics/undistort_native.py. */
#include <math.h>
#include <stdint.h>

/* the parameter block (kinematics/undistort_native.py: the same names) */
enum { P_PIXELS, P_FX, P_SKEW, P_CX, P_FY, P_CY, P_HAS_RADIUS, P_RADIUS, P_DISTORTED,
       P_RATIONAL, P_HALVINGS, P_MAX_RESIDUAL, P_C, NP = P_C + 8 };
enum { F_OK, F_NOT_INVERTED, F_OUTSIDE };

/* F(x, y) - (xd, yd) into e[2], its Jacobian into j[4] (j11, j12, j21, j22) */
static void residual(const double *c, int rational, double x, double y, double xd, double yd,
                     double *e, double *j)
{
    double s = x * x + y * y;
    double num = 1 + s * (c[0] + s * (c[1] + s * c[4]));
    double dnum = c[0] + s * (2 * c[1] + 3 * c[4] * s);
    double radial = num, drad = dnum;
    if (rational) {
        double den = 1 + s * (c[5] + s * (c[6] + s * c[7]));
        double dden = c[5] + s * (2 * c[6] + 3 * c[7] * s);
        radial = num / den;
        drad = (dnum * den - num * dden) / (den * den);
    }
    double p1x = 2 * c[2] * x, p1y = 2 * c[2] * y, p2x = 2 * c[3] * x, p2y = 2 * c[3] * y;
    double gx = 2 * x * drad, gy = 2 * y * drad;
    double cross = p1x + p2y + x * gy;
    e[0] = x * (radial + p1y + p2x) + c[3] * s - xd;
    e[1] = y * (radial + p1y + p2x) + c[2] * s - yd;
    j[0] = radial + x * gx + p1y + 3 * p2x;
    j[1] = cross;
    j[2] = cross;
    j[3] = radial + y * gy + 3 * p1y + p2x;
}

/* Newton from (xd, yd) to (*xo, *yo); 1 when not inverted */
static int newton(const double *p, double xd, double yd, double tol, int64_t max_iter,
                  double *xo, double *yo)
{
    const double *c = p + P_C;
    int rational = p[P_RATIONAL] != 0;
    int64_t halvings = (int64_t)p[P_HALVINGS];
    double x = xd, y = yd, e[2], j[4], en[2], jn[4];
    residual(c, rational, x, y, xd, yd, e, j);
    double e2 = e[0] * e[0] + e[1] * e[1];
    for (int64_t it = 0; it < max_iter; it++) {
        double det = j[0] * j[3] - j[1] * j[2];
        double sx = (j[3] * e[0] - j[1] * e[1]) / det, sy = (j[0] * e[1] - j[2] * e[0]) / det;
        if (!(fabs(sx) + fabs(sy) > tol))
            break;
        double t = 1.0, xn = x, yn = y, e2n = e2;
        for (int64_t h = 0; h < halvings; h++) {
            xn = x - t * sx;
            yn = y - t * sy;
            residual(c, rational, xn, yn, xd, yd, en, jn);
            e2n = en[0] * en[0] + en[1] * en[1];
            if (e2n <= e2 || e2 != e2)        /* not worse (a NaN residual never is) */
                break;
            t *= 0.5;
        }
        x = xn; y = yn; e2 = e2n;
        e[0] = en[0]; e[1] = en[1];
        for (int k = 0; k < 4; k++)
            j[k] = jn[k];
    }
    *xo = x;
    *yo = y;
    double max_residual = p[P_MAX_RESIDUAL];
    return !(e2 <= max_residual * max_residual) || !(j[0] * j[3] - j[1] * j[2] > 0)
           || !(x * xd + y * yd >= 0)                                   /* flipped through the axis */
           || !((j[0] * x + j[1] * y) * xd + (j[2] * x + j[3] * y) * yd >= 0);  /* |x''| falling */
}

/* d = [a (n) | b (n) | x (n) | y (n) | flag (n)]: a, b the distorted normalised point, or with
 * p[P_PIXELS] the pixel (u, v), overwritten by the distorted normalised point; the undistorted
 * point into x, y, F_* into flag. Returns the number of points flagged F_NOT_INVERTED. */
int64_t und_invert(int64_t n, double *d, const double *p, double tol, int64_t max_iter)
{
    double *a = d, *b = d + n, *xo = d + 2 * n, *yo = d + 3 * n, *flag = d + 4 * n;
    int pixels = p[P_PIXELS] != 0, has_radius = p[P_HAS_RADIUS] != 0;
    int distorted = p[P_DISTORTED] != 0;
    int64_t n_bad = 0;
    for (int64_t i = 0; i < n; i++) {
        if (pixels) {
            if (has_radius && !(hypot(a[i] - p[P_CX], b[i] - p[P_CY]) <= p[P_RADIUS])) {
                xo[i] = yo[i] = NAN;
                flag[i] = F_OUTSIDE;
                continue;
            }
            double yd = (b[i] - p[P_CY]) / p[P_FY];
            a[i] = (a[i] - p[P_CX] - p[P_SKEW] * yd) / p[P_FX];
            b[i] = yd;
        }
        if (!distorted) {
            xo[i] = a[i];
            yo[i] = b[i];
            flag[i] = F_OK;
            continue;
        }
        int bad = newton(p, a[i], b[i], tol, max_iter, xo + i, yo + i);
        flag[i] = bad ? F_NOT_INVERTED : F_OK;
        n_bad += bad;
    }
    return n_bad;
}
