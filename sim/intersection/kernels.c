/* C kernels of the intersection: the range sensor's grid walk (see sim/intersection/raycast.py
 * for the method and why it is exact) and the footprint-versus-off-road test.
 *
 * Build: no -ffast-math and -ffp-contract=off, so every product, difference and quotient is
 * rounded exactly as numpy rounds it (no fused multiply-add, no reassociation).
 */
#include <math.h>
#include <stdint.h>

/* One ray against one segment, the same expressions in the same order as the numpy reference:
 * ax, ay: segment start minus origin; den = dx*ey - dy*ex; t = (ax*ey - ay*ex)/den;
 * u = (ax*dy - ay*dx)/den; a hit needs |den| > 1e-12, t >= 0 and 0 <= u <= 1.
 * Returns t if it is a hit nearer than best, else best. Before dividing, candidates that
 * certainly fail are dropped by division-free tests that are only necessary conditions:
 * a quotient of two numbers of opposite sign, the numerator above 1e-290 in size, is a normal
 * negative number (for any |den| below 1e17), so t >= 0 or u >= 0 fails; |num| > |den|*bound*(1 +
 * 1e-9) makes the exact quotient exceed bound by far more than rounding, so its rounded value
 * is >= bound (rounding is monotonic): u <= 1, or t < best, fails. */
static inline double nearer_hit(const double *s, double x, double y, double dx, double dy,
                                double best) {
    double ax = s[0] - x, ay = s[1] - y, ex = s[2], ey = s[3];
    double den = dx * ey - dy * ex;
    if (!(fabs(den) > 1e-12)) return best;
    double tn = ax * ey - ay * ex, un = ax * dy - ay * dx;
    if (den > 0.0 ? (tn < -1e-290 || un < -1e-290) : (tn > 1e-290 || un > 1e-290)) return best;
    double aden = fabs(den) * (1.0 + 1e-9);
    if (fabs(un) > aden || fabs(tn) > aden * best) return best;
    double t = tn / den, u = un / den;
    if (t >= 0.0 && u >= 0.0 && u <= 1.0 && t < best) return t;
    return best;
}

static double cast_one(double x, double y, double dx, double dy, const double *seg,
                       const int32_t *start, const int32_t *items, int64_t nx, int64_t ny,
                       double gx0, double gy0, double h, double max_range, double margin) {
    double fx = (x - gx0) / h, fy = (y - gy0) / h;
    /* outside the grid (or NaN): every segment is farther than max_range */
    if (!(fx >= 0.0 && fx < (double)nx && fy >= 0.0 && fy < (double)ny)) return max_range;
    if (!(isfinite(dx) && isfinite(dy))) return max_range;
    int64_t ix = (int64_t)fx, iy = (int64_t)fy;
    /* the walk (2-D DDA): tx, ty are where the ray crosses the next grid line of each axis;
     * its own rounding only decides which cells are visited, not any distance returned */
    int64_t sx = dx > 0.0 ? 1 : -1, sy = dy > 0.0 ? 1 : -1;
    double tx = INFINITY, ty = INFINITY, stepx = INFINITY, stepy = INFINITY;
    if (dx != 0.0) {
        stepx = h / fabs(dx);
        tx = (gx0 + (double)(ix + (dx > 0.0)) * h - x) / dx;
    }
    if (dy != 0.0) {
        stepy = h / fabs(dy);
        ty = (gy0 + (double)(iy + (dy > 0.0)) * h - y) / dy;
    }
    double best = INFINITY;
    for (;;) {
        int64_t c = iy * nx + ix;
        for (int32_t k = start[c]; k < start[c + 1]; ++k)
            best = nearer_hit(seg + 4 * (int64_t)items[k], x, y, dx, dy, best);
        double t_next = tx < ty ? tx : ty; /* where the ray enters the next cell */
        /* nothing in a later cell can be nearer than t_next (less the rounding margin) */
        if (best < t_next - margin || t_next > max_range + margin) break;
        if (tx < ty) {
            ix += sx;
            tx += stepx;
        } else {
            iy += sy;
            ty += stepy;
        }
        if (ix < 0 || ix >= nx || iy < 0 || iy >= ny) break; /* no segments out there */
    }
    return best < max_range ? best : max_range;
}

/* out[i*r + j]: distance from (x[i], y[i]) along (dx, dy)[i*r + j] to the nearest segment,
 * capped at max_range. seg: (S, 4) start x, start y, end - start (x, y); cell c of the
 * nx-by-ny grid (row-major, y outer) holds items[start[c] .. start[c+1]). */
void disco_cast_rays(int64_t n, int64_t r, const double *x, const double *y, const double *dx,
                     const double *dy, const double *seg, const int32_t *start,
                     const int32_t *items, int64_t nx, int64_t ny, double gx0, double gy0,
                     double h, double max_range, double margin, double *out) {
    for (int64_t i = 0; i < n; ++i)
        for (int64_t j = 0; j < r; ++j) {
            int64_t k = i * r + j;
            out[k] = cast_one(x[i], y[i], dx[k], dy[k], seg, start, items, nx, ny, gx0, gy0,
                              h, max_range, margin);
        }
}

/* Which rectangles touch a box or a disc: IntersectionGeometry.rectangle_hits, the same
 * expressions in the same order (separating axes against each box, the rectangle's distance
 * to each disc centre). boxes: (m, 4) xmin, xmax, ymin, ymax; discs: (k, 3) cx, cy, r. */
void disco_rectangle_hits(int64_t n, const double *cx, const double *cy, const double *cos_yaw,
                          const double *sin_yaw, double a, double b, const double *boxes,
                          int64_t m, const double *discs, int64_t k, uint8_t *out) {
    for (int64_t i = 0; i < n; ++i) {
        double cc = cos_yaw[i], ss = sin_yaw[i], c = fabs(cc), s = fabs(ss);
        double ex = a * c + b * s, ey = a * s + b * c;
        int hit = 0;
        for (int64_t j = 0; j < m && !hit; ++j) {
            const double *q = boxes + 4 * j;
            double hx = 0.5 * (q[1] - q[0]), hy = 0.5 * (q[3] - q[2]);
            double dx = 0.5 * (q[0] + q[1]) - cx[i], dy = 0.5 * (q[2] + q[3]) - cy[i];
            int sep = (fabs(dx) > ex + hx) || (fabs(dy) > ey + hy) ||
                      (fabs(dx * cc + dy * ss) > a + hx * c + hy * s) ||
                      (fabs(dy * cc - dx * ss) > b + hx * s + hy * c);
            hit = !sep;
        }
        for (int64_t j = 0; j < k && !hit; ++j) {
            const double *d = discs + 3 * j;
            double px = d[0] - cx[i], py = d[1] - cy[i];
            double lon = px * cc + py * ss, lat = py * cc - px * ss;
            double qx = fabs(lon) - a, qy = fabs(lat) - b;
            /* numpy's maximum(q, 0) keeps a NaN */
            qx = (qx > 0.0 || qx != qx) ? qx : 0.0;
            qy = (qy > 0.0 || qy != qy) ? qy : 0.0;
            hit = qx * qx + qy * qy < d[2] * d[2];
        }
        out[i] = (uint8_t)hit;
    }
}
