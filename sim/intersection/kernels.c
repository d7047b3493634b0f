/* C kernels of the intersection: the range sensor's table lookup (sim/intersection/raycast.py
 * for the method and why it is exact) and the footprint-versus-off-road test.
 *
 * Build: no -ffast-math and -ffp-contract=off, so every product, difference and quotient is
 * rounded exactly as numpy rounds it (no fused multiply-add, no reassociation).
 */
#include <math.h>
#include <stdint.h>

/* One candidate of a (cell, sector) list: a lower bound (m) on the segment's distance from the
 * cell, rounded down to float, and the segment's index; side by side, so a ray's list is
 * read in one pass. Matches raycast.ENTRY. */
typedef struct {
    float bound;
    int32_t item;
} entry_t;

/* One ray against one segment, as the numpy reference computes it: ax, ay = segment start
 * minus origin; den = dx*ey - dy*ex; t = (ax*ey - ay*ex)/den; u = (ax*dy - ay*dx)/den; a hit
 * needs |den| > 1e-12, t >= 0 and 0 <= u <= 1. Returns t if it is a hit nearer than best, else
 * best: the same expressions with the same rounding, so the same float the reference finds.
 * Written without branches (the compiler selects instead of jumping): which candidates hit is
 * data-dependent, and mispredicted jumps cost more than the two divisions. */
static inline double nearer_hit(const double *s, double x, double y, double dx, double dy,
                                double best) {
    double ax = s[0] - x, ay = s[1] - y, ex = s[2], ey = s[3];
    double den = dx * ey - dy * ex;
    double t = (ax * ey - ay * ex) / den;
    double u = (ax * dy - ay * dx) / den;
    int hit = (fabs(den) > 1e-12) & (t >= 0.0) & (u >= 0.0) & (u <= 1.0) & (t < best);
    return hit ? t : best;
}

/* One ray: the segments of its (cell, sector) list, nearest bound first, until a bound exceeds
 * the nearest hit found (bounds are lower bounds on any hit's distance, less margin). Starting
 * from best = max_range returns min(nearest hit, max_range), as the reference's final cap. */
static double cast_one(double x, double y, double th, double dx, double dy, const double *seg,
                       const int32_t *start, const entry_t *entries,
                       int64_t nx, int64_t ny, int64_t sectors, double gx0, double gy0,
                       double inv_h, double max_range, double margin) {
    /* the cell and the sector: their rounding is covered by the table's widening */
    double fx = (x - gx0) * inv_h, fy = (y - gy0) * inv_h;
    /* outside the grid (or NaN): every segment is farther than max_range */
    if (!(fx >= 0.0 && fx < (double)nx && fy >= 0.0 && fy < (double)ny)) return max_range;
    if (!(isfinite(dx) && isfinite(dy))) return max_range;
    /* th / 2π, shifted positive; far from 0 the angle of (dx, dy) itself, which th rounds to */
    double turns = fabs(th) < 1e4 ? th * 0.15915494309189535 + 1e4
                                   : atan2(dy, dx) * 0.15915494309189535 + 1.0;
    int64_t k = (int64_t)((turns - (double)(int64_t)turns) * (double)sectors);
    if (k < 0) k = 0;
    if (k >= sectors) k = sectors - 1;
    int64_t list = (((int64_t)fy * nx) + (int64_t)fx) * sectors + k;
    double best = max_range;
    for (int32_t j = start[list]; j < start[list + 1]; ++j) {
        if ((double)entries[j].bound > best + margin) break;
        best = nearer_hit(seg + 4 * (int64_t)entries[j].item, x, y, dx, dy, best);
    }
    return best;
}

/* out[i*r + j]: distance from (x[i], y[i]) along the ray of angle th[i*r + j], direction
 * (dx, dy)[i*r + j], to the nearest segment, capped at max_range. seg: (S, 4) start x, start
 * y, end - start (x, y); list l = (iy*nx + ix)*sectors + k is entries[start[l] ..
 * start[l+1]), nearest bound first. */
void disco_cast_rays(int64_t n, int64_t r, const double *x, const double *y, const double *th,
                     const double *dx, const double *dy, const double *seg,
                     const int32_t *start, const entry_t *entries,
                     int64_t nx, int64_t ny, int64_t sectors, double gx0, double gy0, double h,
                     double max_range, double margin, double *out) {
    for (int64_t i = 0; i < n; ++i)
        for (int64_t j = 0; j < r; ++j) {
            int64_t k = i * r + j;
            out[k] = cast_one(x[i], y[i], th[k], dx[k], dy[k], seg, start, entries, nx,
                              ny, sectors, gx0, gy0, 1.0 / h, max_range, margin);
        }
}

/* Ray angles and directions as numpy computes them in ray_directions: th = atan2(sin_yaw,
 * cos_yaw) + angle, then cos(th), sin(th) from the C library. Bit-identical to numpy only where
 * numpy's atan2 / cos / sin are the C library's: kernels.py checks that on a sample before
 * using it, and keeps numpy's otherwise. */
static inline void ray_direction(double c, double s, double angle, double *th, double *dx,
                                 double *dy) {
    double t = atan2(s, c) + angle;
    *th = t;
    *dx = cos(t);
    *dy = sin(t);
}

void disco_ray_directions(int64_t n, int64_t r, const double *cos_yaw, const double *sin_yaw,
                          const double *angles, double *th, double *dx, double *dy) {
    for (int64_t i = 0; i < n; ++i)
        for (int64_t j = 0; j < r; ++j)
            ray_direction(cos_yaw[i], sin_yaw[i], angles[j], th + i * r + j, dx + i * r + j,
                          dy + i * r + j);
}

/* The readings of one car: its R rays from the heading atan2(sin_yaw, cos_yaw). */
static void ranges_row(double x, double y, double cos_yaw, double sin_yaw, const double *angles,
                       int64_t r, const double *seg, const int32_t *start,
                       const entry_t *entries, int64_t nx, int64_t ny, int64_t sectors,
                       double gx0, double gy0, double h, double max_range, double margin,
                       double *out) {
    double yaw = atan2(sin_yaw, cos_yaw);
    for (int64_t j = 0; j < r; ++j) {
        double th = yaw + angles[j];
        out[j] = cast_one(x, y, th, cos(th), sin(th), seg, start, entries, nx, ny, sectors,
                          gx0, gy0, 1.0 / h, max_range, margin);
    }
}

/* disco_ray_directions then disco_cast_rays, without the intermediate arrays. */
void disco_ranges(int64_t n, int64_t r, const double *x, const double *y, const double *cos_yaw,
                  const double *sin_yaw, const double *angles, const double *seg,
                  const int32_t *start, const entry_t *entries, int64_t nx,
                  int64_t ny, int64_t sectors, double gx0, double gy0, double h,
                  double max_range, double margin, double *out) {
    for (int64_t i = 0; i < n; ++i)
        ranges_row(x[i], y[i], cos_yaw[i], sin_yaw[i], angles, r, seg, start, entries, nx,
                   ny, sectors, gx0, gy0, h, max_range, margin, out + i * r);
}

/* Whether a rectangle (centre, heading, half extents a, b) touches a box or a disc:
 * IntersectionGeometry.rectangle_hits, the same expressions in the same order (separating
 * axes against each box, the rectangle's distance to each disc centre). boxes: (m, 4) xmin,
 * xmax, ymin, ymax; discs: (k, 3) cx, cy, r. */
static int rectangle_hit(double cx, double cy, double cc, double ss, double a, double b,
                         const double *boxes, int64_t m, const double *discs, int64_t k) {
    double c = fabs(cc), s = fabs(ss);
    double ex = a * c + b * s, ey = a * s + b * c;
    for (int64_t j = 0; j < m; ++j) {
        const double *q = boxes + 4 * j;
        double hx = 0.5 * (q[1] - q[0]), hy = 0.5 * (q[3] - q[2]);
        double dx = 0.5 * (q[0] + q[1]) - cx, dy = 0.5 * (q[2] + q[3]) - cy;
        int sep = (fabs(dx) > ex + hx) || (fabs(dy) > ey + hy) ||
                  (fabs(dx * cc + dy * ss) > a + hx * c + hy * s) ||
                  (fabs(dy * cc - dx * ss) > b + hx * s + hy * c);
        if (!sep) return 1;
    }
    for (int64_t j = 0; j < k; ++j) {
        const double *d = discs + 3 * j;
        double px = d[0] - cx, py = d[1] - cy;
        double lon = px * cc + py * ss, lat = py * cc - px * ss;
        double qx = fabs(lon) - a, qy = fabs(lat) - b;
        /* numpy's maximum(q, 0) keeps a NaN */
        qx = (qx > 0.0 || qx != qx) ? qx : 0.0;
        qy = (qy > 0.0 || qy != qy) ? qy : 0.0;
        if (qx * qx + qy * qy < d[2] * d[2]) return 1;
    }
    return 0;
}

void disco_rectangle_hits(int64_t n, const double *cx, const double *cy, const double *cos_yaw,
                          const double *sin_yaw, double a, double b, const double *boxes,
                          int64_t m, const double *discs, int64_t k, uint8_t *out) {
    for (int64_t i = 0; i < n; ++i)
        out[i] = (uint8_t)rectangle_hit(cx[i], cy[i], cos_yaw[i], sin_yaw[i], a, b, boxes, m,
                                        discs, k);
}

/* Index of the first region (m, 4: xmin, xmax, ymin, ymax; closed) holding a point, -1 for
 * none: IntersectionGeometry.exit_reached. */
static int64_t exit_index(double x, double y, const double *bounds, int64_t m) {
    for (int64_t j = 0; j < m; ++j) {
        const double *b = bounds + 4 * j;
        if (x >= b[0] && x <= b[1] && y >= b[2] && y <= b[3]) return j;
    }
    return -1;
}

void disco_exit_reached(int64_t n, const double *x, const double *y, const double *bounds,
                        int64_t m, int64_t *out) {
    for (int64_t i = 0; i < n; ++i) out[i] = exit_index(x[i], y[i], bounds, m);
}

/* Everything a world step detects, per car, in one pass: whether the footprint (centred off
 * ahead of (x, y): x + off*cos_yaw, as numpy rounds it) touches off-road space, the exit
 * region reached, and the range readings. */
void disco_observe(int64_t n, const double *x, const double *y, const double *cos_yaw,
                   const double *sin_yaw, double off, double a, double b, const double *boxes,
                   int64_t m, const double *discs, int64_t k, const double *exits, int64_t g,
                   const double *angles, int64_t r, const double *seg, const int32_t *start,
                   const entry_t *entries, int64_t nx, int64_t ny,
                   int64_t sectors, double gx0, double gy0, double h, double max_range,
                   double margin, uint8_t *crash, int64_t *reached, double *ranges) {
    for (int64_t i = 0; i < n; ++i) {
        double c = cos_yaw[i], s = sin_yaw[i];
        crash[i] = (uint8_t)rectangle_hit(x[i] + off * c, y[i] + off * s, c, s, a, b, boxes, m,
                                          discs, k);
        reached[i] = exit_index(x[i], y[i], exits, g);
        ranges_row(x[i], y[i], c, s, angles, r, seg, start, entries, nx, ny, sectors, gx0,
                   gy0, h, max_range, margin, ranges + i * r);
    }
}

/* numpy's clip for floats: max then min, a NaN kept. */
static inline double np_clip(double v, double lo, double hi) {
    if (v != v) return v;
    v = v > lo ? v : lo;
    return v < hi ? v : hi;
}

/* numpy's float remainder (npy_divmod): fmod, moved into the divisor's sign, +0 for zero. */
static inline double np_remainder(double a, double b) {
    double mod = fmod(a, b);
    if (!b) return mod;
    if (mod) {
        if ((b < 0) != (mod < 0)) mod += b;
    } else {
        mod = copysign(0.0, b);
    }
    return mod;
}

/* One kinematic-bicycle step of every running car: IntersectionWorld's numpy expressions in
 * the same order (see world.py's _bicycle_numpy); cars not running keep their state. out:
 * (7, n) rows x, y, yaw, speed, steer and the cosine and sine of the new heading; rate < 0
 * means no steering rate limit (else the largest change of the wheel angle in one step). */
void disco_bicycle(int64_t n, const double *action, const uint8_t *running, const double *x,
                   const double *y, const double *yaw, const double *speed, const double *steer,
                   double max_steer, double rate, double max_accel, double max_brake,
                   double drag, double dt, double max_speed, double k_beta, double dt_over_lr,
                   double *out) {
    const double pi = 3.141592653589793, two_pi = 6.283185307179586;
    double *x_out = out, *y_out = out + n, *yaw_out = out + 2 * n, *speed_out = out + 3 * n;
    double *steer_out = out + 4 * n, *cos_out = out + 5 * n, *sin_out = out + 6 * n;
    for (int64_t i = 0; i < n; ++i) {
        double nx = x[i], ny = y[i], nyaw = yaw[i], nspeed = speed[i], nsteer = steer[i];
        if (running[i]) {
            double target = action[2 * i] * max_steer;
            nsteer = rate < 0 ? target : steer[i] + np_clip(target - steer[i], -rate, rate);
            double thr = action[2 * i + 1];
            double acc = (thr >= 0 ? thr * max_accel : thr * max_brake) - drag;
            nspeed = np_clip(speed[i] + acc * dt, 0.0, max_speed);
            double mean_v = 0.5 * (speed[i] + nspeed);
            double beta = atan(k_beta * tan(nsteer));
            double heading = yaw[i] + beta;
            nx = x[i] + mean_v * cos(heading) * dt;
            ny = y[i] + mean_v * sin(heading) * dt;
            nyaw = yaw[i] + mean_v * sin(beta) * dt_over_lr;
            nyaw = np_remainder(nyaw + pi, two_pi) - pi;
        }
        x_out[i] = nx;
        y_out[i] = ny;
        yaw_out[i] = nyaw;
        speed_out[i] = nspeed;
        steer_out[i] = nsteer;
        cos_out[i] = cos(nyaw);
        sin_out[i] = sin(nyaw);
    }
}
