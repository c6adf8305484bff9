/* The damped Newton inverse of the lens (kinematics/camera.py: _newton and
 * _distortion_and_jacobian), point by point, for lenses without thin prism or tilt:
 * c = [k1, k2, p1, p2, k3, k4, k5, k6]. The same start (the distorted point), step halving,
 * stopping rule and "not inverted" tests; a point marked bad[i] = 1 is left to the numpy path
 * (its radial restart and NaN). Built by calib.native.build_shared, loaded by
 * kinematics/undistort_native.py. */
#include <math.h>
#include <stdint.h>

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

/* d = [xd (n) | yd (n)], out = [x (n) | y (n)] */
void und_newton(int64_t n, const double *d, const double *c, int64_t rational, double tol,
                int64_t max_iter, int64_t halvings, double max_residual, double *out, uint8_t *bad)
{
    const double *xd = d, *yd = d + n;
    double *xo = out, *yo = out + n;
    for (int64_t i = 0; i < n; i++) {
        double x = xd[i], y = yd[i], e[2], j[4], en[2], jn[4];
        residual(c, (int)rational, x, y, xd[i], yd[i], e, j);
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
                residual(c, (int)rational, xn, yn, xd[i], yd[i], en, jn);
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
        bad[i] = !(e2 <= max_residual * max_residual) || !(j[0] * j[3] - j[1] * j[2] > 0)
                 || !(x * xd[i] + y * yd[i] >= 0)                        /* flipped through the axis */
                 || !((j[0] * x + j[1] * y) * xd[i] + (j[2] * x + j[3] * y) * yd[i] >= 0);  /* |x''| falling */
        xo[i] = x;
        yo[i] = y;
    }
}
