//! A swept tube around a planar curve: the mug handle.
//!
//! The centreline is a polyline in the plane y = 0 (coordinates (x, z)). The solid is the set of
//! points within `radius` of the ribbon {(x, y, z) : (x, z) on the centreline, |y| <= half_width},
//! i.e. the Minkowski sum of that ribbon with a ball. Its cross-section is a stadium: a circle of
//! radius `radius` for `half_width = 0`, a flat band otherwise. The distance to the ribbon is
//! exact and closed-form: sqrt(d_2D(x, z)^2 + max(|y| - half_width, 0)^2); subtracting the radius
//! is exact outside the tube and inside it wherever the centreline's radius of curvature exceeds
//! `radius` (the generators keep it so).

/// A tube around a polyline centreline in the y = 0 plane.
#[derive(Debug, Clone, PartialEq)]
pub struct Tube {
    /// Centreline vertices (x, z).
    points: Vec<[f32; 2]>,
    /// Cumulative arc length at each vertex, normalised to [0, 1].
    arc: Vec<f32>,
    /// Radius of the cross-section's round ends (metres).
    radius: f32,
    /// Half-width of the cross-section's flat part along y (metres).
    half_width: f32,
}

/// The result of a tube query.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TubeHit {
    /// Signed distance (negative inside).
    pub distance: f32,
    /// Unit gradient.
    pub gradient: [f32; 3],
    /// Position of the nearest centreline point along the curve, 0 at the first vertex, 1 at
    /// the last.
    pub along: f32,
}

impl Tube {
    /// A tube around `points` (at least two) with the given cross-section. Returns `None` for
    /// fewer than two points or a non-positive radius.
    pub fn new(points: Vec<[f32; 2]>, radius: f32, half_width: f32) -> Option<Self> {
        if points.len() < 2 || radius.is_nan() || radius <= 0.0 || half_width.is_nan() {
            return None;
        }
        let mut arc = Vec::with_capacity(points.len());
        let mut total = 0.0f32;
        arc.push(0.0);
        for w in points.windows(2) {
            total += ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt();
            arc.push(total);
        }
        if total <= 0.0 {
            return None;
        }
        for a in &mut arc {
            *a /= total;
        }
        Some(Self { points, arc, radius, half_width: half_width.max(0.0) })
    }

    /// Centreline vertices (x, z).
    pub fn points(&self) -> &[[f32; 2]] {
        &self.points
    }

    /// Cross-section radius.
    pub fn radius(&self) -> f32 {
        self.radius
    }

    /// Cross-section half-width along y.
    pub fn half_width(&self) -> f32 {
        self.half_width
    }

    /// Bounding box `(min, max)` of the solid.
    pub fn bounds(&self) -> ([f32; 3], [f32; 3]) {
        let mut lo = [f32::INFINITY; 2];
        let mut hi = [f32::NEG_INFINITY; 2];
        for p in &self.points {
            for k in 0..2 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        let r = self.radius;
        let w = self.half_width + r;
        ([lo[0] - r, -w, lo[1] - r], [hi[0] + r, w, hi[1] + r])
    }

    /// Signed distance, gradient and curve position at p.
    #[inline]
    pub fn query(&self, p: [f32; 3]) -> TubeHit {
        let (x, z) = (p[0], p[2]);
        let mut best = f32::INFINITY;
        let mut best_i = 0usize;
        let mut best_t = 0.0f32;
        for (i, w) in self.points.windows(2).enumerate() {
            let (ax, az) = (w[0][0], w[0][1]);
            let (dx, dz) = (w[1][0] - ax, w[1][1] - az);
            let len2 = dx * dx + dz * dz;
            let t = if len2 > 0.0 {
                (((x - ax) * dx + (z - az) * dz) / len2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let ex = x - ax - dx * t;
            let ez = z - az - dz * t;
            let d2 = ex * ex + ez * ez;
            if d2 < best {
                best = d2;
                best_i = i;
                best_t = t;
            }
        }
        let a = self.points[best_i];
        let b = self.points[best_i + 1];
        let cx = a[0] + (b[0] - a[0]) * best_t;
        let cz = a[1] + (b[1] - a[1]) * best_t;
        let ey = (p[1].abs() - self.half_width).max(0.0).copysign(p[1]);
        let (ex, ez) = (x - cx, z - cz);
        let dist = (ex * ex + ey * ey + ez * ez).sqrt();
        let gradient = if dist > 1.0e-9 {
            [ex / dist, ey / dist, ez / dist]
        } else {
            // On the ribbon itself (deep inside): any direction perpendicular to the curve.
            let (tx, tz) = (b[0] - a[0], b[1] - a[1]);
            let n = (tx * tx + tz * tz).sqrt().max(1.0e-12);
            [-tz / n, 0.0, tx / n]
        };
        let along = self.arc[best_i] + (self.arc[best_i + 1] - self.arc[best_i]) * best_t;
        TubeHit { distance: dist - self.radius, gradient, along }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Float tolerance of closed-form distances (metres).
    const DISTANCE_TOLERANCE: f32 = 1.0e-6;

    #[test]
    fn straight_round_tube_is_a_capsule() {
        let t = Tube::new(vec![[0.0, 0.0], [0.0, 0.1]], 0.01, 0.0).unwrap();
        let h = t.query([0.03, 0.0, 0.05]);
        assert!((h.distance - 0.02).abs() < DISTANCE_TOLERANCE);
        assert!((h.gradient[0] - 1.0).abs() < DISTANCE_TOLERANCE);
        assert!((h.along - 0.5).abs() < DISTANCE_TOLERANCE);
        // Beyond the end: the round cap.
        let h = t.query([0.0, 0.0, 0.13]);
        assert!((h.distance - 0.02).abs() < DISTANCE_TOLERANCE);
    }

    #[test]
    fn flat_cross_section_extends_along_y() {
        let t = Tube::new(vec![[0.0, 0.0], [0.0, 0.1]], 0.004, 0.006).unwrap();
        // Inside the flat band, the distance is measured in x only.
        assert!((t.query([0.01, 0.005, 0.05]).distance - 0.006).abs() < DISTANCE_TOLERANCE);
        // Beyond the band along y.
        assert!((t.query([0.0, 0.02, 0.05]).distance - 0.010).abs() < DISTANCE_TOLERANCE);
        assert!(Tube::new(vec![[0.0, 0.0]], 0.01, 0.0).is_none());
    }
}
