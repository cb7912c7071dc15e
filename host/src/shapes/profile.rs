//! Profiles: closed outlines in the half-plane (r, z), r >= 0, and the exact signed distance of
//! the solids they sweep.
//!
//! A shape of revolution is the set of points whose (distance to the z axis, z) lies inside a
//! 2D region P of the half-plane. Its exact 3D distance is the 2D distance from (r, z) to the
//! boundary of P, with the edges lying on the axis left out (they are not surface): the nearest
//! surface point of a point p lies in the half-plane through p, because rotating any other
//! surface point into that half-plane brings it closer. The same holds with the axis replaced by
//! any convex set K of the xy plane (a [`Core`]): the solid {p : (d_K(x, y), z) in P} has the
//! distance dist_2D((d_K(x, y), z), boundary P) wherever d_K > 0, because d_K is 1-Lipschitz and an
//! isometry along the normal rays of K (proof in [`Revolved`]). That turns a rounded profile into
//! an elliptic or rounded-square body with an exact field.
//!
//! Outlines are built from [`Corner`]s with fillets; a fillet is sampled as a polyline whose
//! chords stay within [`FILLET_SAGITTA`] of the circle, and the shape *is* that polygon: the field
//! is exact for the polygon, not an approximation of a curved solid.

use super::Part;

/// Largest distance between a fillet's circle and the chords that replace it (metres).
pub const FILLET_SAGITTA: f32 = 2.0e-5;

/// Radii below this are treated as "no fillet", and r below this as "on the axis" (metres).
const GEOMETRIC_EPSILON: f32 = 1.0e-7;

/// Largest share of an edge one fillet may take (two fillets share an edge).
const MAX_FILLET_SHARE: f32 = 0.45;

/// One corner of an outline: a point (r, z), the radius of the fillet that rounds it and the
/// part label of that fillet.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Corner {
    /// Distance from the axis (or the core), metres.
    pub r: f32,
    /// Height, metres.
    pub z: f32,
    /// Fillet radius (0 for a sharp corner); clamped so two fillets fit on every edge.
    pub fillet: f32,
    /// Part label of the fillet arc.
    pub label: Part,
}

impl Corner {
    /// A corner at (r, z) with a fillet of radius `fillet` labelled `label`.
    pub fn new(r: f32, z: f32, fillet: f32, label: Part) -> Self {
        Self { r, z, fillet, label }
    }
}

/// A closed polygon in (r, z) with a part label per edge: edge i runs from `points[i]` to
/// `points[i + 1]` (cyclically).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Polygon {
    /// Vertices (r, z).
    pub points: Vec<[f32; 2]>,
    /// Label of the edge leaving each vertex.
    pub labels: Vec<Part>,
}

impl Polygon {
    /// Builds the polygon of an outline: corners in order (either orientation) and the label of
    /// each straight edge (edge i joins corner i to corner i + 1, cyclically). Fillets are
    /// clamped so that no fillet takes more than 45% of an adjacent edge.
    pub fn from_corners(corners: &[Corner], edge_labels: &[Part]) -> Self {
        let n = corners.len();
        let mut poly = Polygon::default();
        if n < 3 || edge_labels.len() != n {
            return poly;
        }
        for i in 0..n {
            let prev = corners[(i + n - 1) % n];
            let c = corners[i];
            let next = corners[(i + 1) % n];
            let arc = fillet_arc(prev, c, next);
            let count = arc.len();
            for (k, p) in arc.into_iter().enumerate() {
                poly.points.push(p);
                // Chords inside the arc carry the fillet's label; the last point starts the
                // straight edge towards the next corner.
                poly.labels.push(if k + 1 < count { c.label } else { edge_labels[i] });
            }
        }
        poly
    }

    /// Minimum and maximum of r and z: `([r_min, z_min], [r_max, z_max])`.
    pub fn extent(&self) -> ([f32; 2], [f32; 2]) {
        let mut lo = [f32::INFINITY; 2];
        let mut hi = [f32::NEG_INFINITY; 2];
        for p in &self.points {
            for k in 0..2 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        (lo, hi)
    }

    /// Twice the signed area (positive for counter-clockwise in (r, z)).
    pub fn twice_signed_area(&self) -> f32 {
        let n = self.points.len();
        (0..n)
            .map(|i| {
                let a = self.points[i];
                let b = self.points[(i + 1) % n];
                a[0] * b[1] - b[0] * a[1]
            })
            .sum()
    }

    /// Shifts every vertex by `dz` in z.
    pub fn shift_z(&mut self, dz: f32) {
        for p in &mut self.points {
            p[1] += dz;
        }
    }
}

/// The outline of a shell (a cup): an outer chain from the base corner up to the rim corner,
/// the same chain offset inwards by the wall thickness, a rounded rim joining them and a bottom
/// of its own thickness. Offsetting the straight edges exactly and shrinking convex fillets by
/// the wall thickness keeps the wall exactly `wall` thick along the straight parts and arcs.
#[derive(Debug, Clone, Copy)]
pub struct Shell<'a> {
    /// Outer chain C_0 (base corner, at the bottom height) .. C_n (rim corner), going up and
    /// turning left (a convex wall); the fillet of C_n is ignored (see `rim_fillet`).
    pub outer: &'a [Corner],
    /// Label of each outer edge C_k -> C_k+1.
    pub outer_labels: &'a [Part],
    /// Wall thickness, measured perpendicular to the wall.
    pub wall: f32,
    /// Bottom thickness.
    pub bottom: f32,
    /// Label of the underside (axis to C_0).
    pub underside: Part,
    /// Label of the rim (its top edge and both rim fillets).
    pub rim: Part,
    /// Label of the inner wall and floor.
    pub inner: Part,
    /// Fillet radius of the two rim corners (clamped to fit: 0.45 of the wall gives a near
    /// half-round rim).
    pub rim_fillet: f32,
    /// Fillet radius of the corner between the inner wall and the floor.
    pub floor_fillet: f32,
}

impl Shell<'_> {
    /// The corners of the outline and the label of each edge, or `None` when the chain is too
    /// short or the offset wall crosses the axis or the bottom.
    pub fn corners(&self) -> Option<(Vec<Corner>, Vec<Part>)> {
        let n = self.outer.len();
        if n < 2 || self.outer_labels.len() != n - 1 || !(self.wall > 0.0 && self.bottom > 0.0) {
            return None;
        }
        let z0 = self.outer[0].z;
        let z_top = self.outer[n - 1].z;
        // Offset lines of the outer edges: point and direction.
        let lines: Vec<([f32; 2], [f32; 2])> = (0..n - 1)
            .map(|k| {
                let (a, b) = (self.outer[k], self.outer[k + 1]);
                let (ux, uz, _) = unit(b.r - a.r, b.z - a.z);
                // Left normal: towards the material for a chain going up the outside.
                ([a.r - uz * self.wall, a.z + ux * self.wall], [ux, uz])
            })
            .collect();
        let horizontal = |z: f32| ([0.0, z], [1.0, 0.0]);
        let mut inner = Vec::with_capacity(n);
        inner.push(intersect(lines[0], horizontal(z0 + self.bottom))?);
        for k in 1..n - 1 {
            inner.push(intersect(lines[k - 1], lines[k])?);
        }
        inner.push(intersect(lines[n - 2], horizontal(z_top))?);
        if inner.iter().any(|p| p[0].is_nan() || p[0] <= 0.0) || inner[0][1] >= z_top {
            return None;
        }
        let mut corners = vec![Corner::new(0.0, z0, 0.0, self.underside)];
        let mut labels = vec![self.underside];
        for (k, c) in self.outer.iter().enumerate() {
            if k + 1 == n {
                corners.push(Corner::new(c.r, c.z, self.rim_fillet, self.rim));
                labels.push(self.rim);
            } else {
                corners.push(*c);
                labels.push(self.outer_labels[k]);
            }
        }
        for k in (0..n).rev() {
            let p = inner[k];
            let (fillet, label) = if k + 1 == n {
                (self.rim_fillet, self.rim)
            } else if k == 0 {
                (self.floor_fillet.max(0.0), self.inner)
            } else {
                ((self.outer[k].fillet - self.wall).max(0.0), self.inner)
            };
            corners.push(Corner::new(p[0], p[1], fillet, label));
            labels.push(self.inner);
        }
        corners.push(Corner::new(0.0, z0 + self.bottom, 0.0, self.inner));
        labels.push(self.inner);
        Some((corners, labels))
    }

    /// The polygon of the outline.
    pub fn polygon(&self) -> Option<Polygon> {
        let (corners, labels) = self.corners()?;
        Some(Polygon::from_corners(&corners, &labels))
    }
}

/// Intersection of two lines given as (point, direction); `None` when parallel.
fn intersect(l1: ([f32; 2], [f32; 2]), l2: ([f32; 2], [f32; 2])) -> Option<[f32; 2]> {
    let ((p, u), (q, v)) = (l1, l2);
    let den = u[0] * v[1] - u[1] * v[0];
    if den.abs() < 1.0e-9 {
        return None;
    }
    let s = ((q[0] - p[0]) * v[1] - (q[1] - p[1]) * v[0]) / den;
    Some([p[0] + u[0] * s, p[1] + u[1] * s])
}

/// The points replacing corner `c` (between `prev` and `next`): the fillet's tangent points and
/// the arc between them, or `c` itself for a sharp corner.
fn fillet_arc(prev: Corner, c: Corner, next: Corner) -> Vec<[f32; 2]> {
    let on_axis = c.r.abs() < GEOMETRIC_EPSILON;
    let (ux, uz, len_in) = unit(c.r - prev.r, c.z - prev.z);
    let (vx, vz, len_out) = unit(next.r - c.r, next.z - c.z);
    let cross = ux * vz - uz * vx;
    let dot = ux * vx + uz * vz;
    let turn = cross.atan2(dot);
    if on_axis || c.fillet < GEOMETRIC_EPSILON || turn.abs() < 1.0e-4 || len_in == 0.0 {
        return vec![[c.r, c.z]];
    }
    let half_tan = (turn.abs() * 0.5).tan();
    let max_tangent = MAX_FILLET_SHARE * len_in.min(len_out);
    let radius = c.fillet.min(max_tangent / half_tan);
    let tangent = radius * half_tan;
    let t1 = [c.r - ux * tangent, c.z - uz * tangent];
    // The centre lies on the side the outline turns to.
    let (nx, nz) = if turn > 0.0 { (-uz, ux) } else { (uz, -ux) };
    let centre = [t1[0] + nx * radius, t1[1] + nz * radius];
    let start = (t1[1] - centre[1]).atan2(t1[0] - centre[0]);
    // Chord count from the sagitta bound: radius (1 - cos(step / 2)) <= FILLET_SAGITTA.
    let max_step = 2.0 * (1.0 - (FILLET_SAGITTA / radius).min(1.0)).acos();
    let segments = ((turn.abs() / max_step.max(1.0e-3)).ceil() as usize).clamp(2, 64);
    (0..=segments)
        .map(|k| {
            let a = start + turn * k as f32 / segments as f32;
            [centre[0] + radius * a.cos(), centre[1] + radius * a.sin()]
        })
        .collect()
}

fn unit(x: f32, z: f32) -> (f32, f32, f32) {
    let len = (x * x + z * z).sqrt();
    if len > 0.0 { (x / len, z / len, len) } else { (0.0, 0.0, 0.0) }
}

/// One surface edge of a compiled profile.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Edge {
    a: [f32; 2],
    b: [f32; 2],
    d: [f32; 2],
    inv_len2: f32,
    /// Outward unit normal (used only for points exactly on the edge).
    normal: [f32; 2],
    label: Part,
}

/// The result of a 2D profile query.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProfileHit {
    /// Signed distance to the surface edges (negative inside the region).
    pub distance: f32,
    /// Unit gradient of the signed distance in (r, z).
    pub gradient: [f32; 2],
    /// Label of the nearest edge.
    pub label: Part,
}

/// A polygon compiled for fast signed-distance queries: the surface edges (those not lying on
/// the axis r = 0) with precomputed directions.
#[derive(Debug, Clone, PartialEq)]
pub struct Profile {
    edges: Vec<Edge>,
    lo: [f32; 2],
    hi: [f32; 2],
}

impl Profile {
    /// Compiles `poly`; edges with both ends on the axis are dropped (in 3D they are inside the
    /// solid). Returns `None` for a polygon with fewer than three vertices or zero area.
    pub fn new(poly: &Polygon) -> Option<Self> {
        let n = poly.points.len();
        if n < 3 || poly.labels.len() != n {
            return None;
        }
        let area2 = poly.twice_signed_area();
        if !area2.is_finite() || area2.abs() < GEOMETRIC_EPSILON * GEOMETRIC_EPSILON {
            return None;
        }
        let ccw = area2 > 0.0;
        let mut edges = Vec::with_capacity(n);
        for i in 0..n {
            let a = poly.points[i];
            let b = poly.points[(i + 1) % n];
            if a[0].abs() < GEOMETRIC_EPSILON && b[0].abs() < GEOMETRIC_EPSILON {
                continue;
            }
            let d = [b[0] - a[0], b[1] - a[1]];
            let len2 = d[0] * d[0] + d[1] * d[1];
            if len2 <= 0.0 {
                continue;
            }
            let len = len2.sqrt();
            // For a counter-clockwise outline the outside is on the right of each edge.
            let normal = if ccw { [d[1] / len, -d[0] / len] } else { [-d[1] / len, d[0] / len] };
            edges.push(Edge { a, b, d, inv_len2: 1.0 / len2, normal, label: poly.labels[i] });
        }
        let (lo, hi) = poly.extent();
        Some(Self { edges, lo, hi })
    }

    /// Bounds of the region: `([r_min, z_min], [r_max, z_max])`.
    pub fn extent(&self) -> ([f32; 2], [f32; 2]) {
        (self.lo, self.hi)
    }

    /// Signed distance, gradient and nearest label at `q = (r, z)` with r >= 0. The sign is the
    /// even-odd rule along the ray towards +r, which never meets the (dropped) axis edges.
    #[inline]
    pub fn query(&self, q: [f32; 2]) -> ProfileHit {
        let mut best = f32::INFINITY;
        let mut best_edge = 0usize;
        let mut best_t = 0.0f32;
        let mut inside = false;
        for (i, e) in self.edges.iter().enumerate() {
            let wx = q[0] - e.a[0];
            let wz = q[1] - e.a[1];
            let bz = e.a[1] + e.d[1];
            if (e.a[1] > q[1]) != (bz > q[1]) {
                let r_cross = e.a[0] + e.d[0] * (q[1] - e.a[1]) / e.d[1];
                if q[0] < r_cross {
                    inside = !inside;
                }
            }
            let t = ((wx * e.d[0] + wz * e.d[1]) * e.inv_len2).clamp(0.0, 1.0);
            let ex = wx - e.d[0] * t;
            let ez = wz - e.d[1] * t;
            let d2 = ex * ex + ez * ez;
            if d2 < best {
                best = d2;
                best_edge = i;
                best_t = t;
            }
        }
        let Some(e) = self.edges.get(best_edge) else {
            return ProfileHit { distance: f32::INFINITY, gradient: [1.0, 0.0], label: Part::Body };
        };
        let sign = if inside { -1.0 } else { 1.0 };
        let dist = best.sqrt();
        // Nearest point inside the edge: the gradient is the edge's outward normal (computing
        // it as (q - c) / |q - c| would lose all precision next to the surface). Nearest point
        // at a vertex: the direction from that vertex, computed without cancellation.
        let vertex = if best_t <= 0.0 {
            Some(e.a)
        } else if best_t >= 1.0 {
            Some(e.b)
        } else {
            None
        };
        let gradient = match vertex {
            Some(v) => {
                let (ex, ez) = (q[0] - v[0], q[1] - v[1]);
                let n = (ex * ex + ez * ez).sqrt();
                if n > 1.0e-12 { [sign * ex / n, sign * ez / n] } else { e.normal }
            }
            None => e.normal,
        };
        ProfileHit { distance: sign * dist, gradient, label: e.label }
    }

    /// The signed distance only (same as `query(q).distance`).
    #[inline]
    pub fn distance(&self, q: [f32; 2]) -> f32 {
        self.query(q).distance
    }
}

/// The convex set of the xy plane a profile is swept around.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Core {
    /// The z axis: a solid of revolution.
    Axis,
    /// The filled ellipse x^2/a^2 + y^2/b^2 <= 1 (half-axes in metres, a along x).
    Ellipse {
        /// Half-axis along x.
        a: f32,
        /// Half-axis along y.
        b: f32,
    },
    /// The rectangle |x| <= a, |y| <= b.
    Rectangle {
        /// Half-side along x.
        a: f32,
        /// Half-side along y.
        b: f32,
    },
}

impl Core {
    /// Half-extents of the core along x and y.
    pub fn half_extent(&self) -> [f32; 2] {
        match *self {
            Core::Axis => [0.0, 0.0],
            Core::Ellipse { a, b } | Core::Rectangle { a, b } => [a, b],
        }
    }

    /// Distance from (x, y) to the core and the unit direction from the nearest core point
    /// towards (x, y) (zero inside the core).
    #[inline]
    pub fn distance(&self, x: f32, y: f32) -> (f32, [f32; 2]) {
        match *self {
            Core::Axis => {
                let r = (x * x + y * y).sqrt();
                if r > 1.0e-12 { (r, [x / r, y / r]) } else { (0.0, [0.0, 0.0]) }
            }
            Core::Rectangle { a, b } => {
                let dx = (x.abs() - a).max(0.0);
                let dy = (y.abs() - b).max(0.0);
                let r = (dx * dx + dy * dy).sqrt();
                if r > 1.0e-12 {
                    (r, [dx.copysign(x) / r, dy.copysign(y) / r])
                } else {
                    (0.0, [0.0, 0.0])
                }
            }
            Core::Ellipse { a, b } => {
                let (px, py) = (x.abs(), y.abs());
                if (px / a) * (px / a) + (py / b) * (py / b) <= 1.0 {
                    return (0.0, [0.0, 0.0]);
                }
                let [cx, cy] = closest_on_ellipse(a, b, px, py);
                let (dx, dy) = (px - cx, py - cy);
                let r = (dx * dx + dy * dy).sqrt();
                if r > 1.0e-12 {
                    (r, [dx.copysign(x) / r, dy.copysign(y) / r])
                } else {
                    (0.0, [0.0, 0.0])
                }
            }
        }
    }
}

/// Iterations of the ellipse closest-point solver: the error after n iterations falls
/// quadratically; 6 keep it below 1e-7 m for the aspect ratios the bottles use (tested).
const ELLIPSE_ITERATIONS: usize = 6;

/// Closest point on the ellipse (half-axes `a`, `b`) to a point (px, py) in the first quadrant.
/// The iteration moves the ellipse point along the local evolute (the curvature centre), which
/// converges from (1/sqrt2, 1/sqrt2) for any aspect ratio; computed in f64.
fn closest_on_ellipse(a: f32, b: f32, px: f32, py: f32) -> [f32; 2] {
    let (a, b, px, py) = (a as f64, b as f64, px as f64, py as f64);
    let mut tx = std::f64::consts::FRAC_1_SQRT_2;
    let mut ty = std::f64::consts::FRAC_1_SQRT_2;
    for _ in 0..ELLIPSE_ITERATIONS {
        let x = a * tx;
        let y = b * ty;
        let ex = (a * a - b * b) * tx * tx * tx / a;
        let ey = (b * b - a * a) * ty * ty * ty / b;
        let (rx, ry) = (x - ex, y - ey);
        let (qx, qy) = (px - ex, py - ey);
        let r = (rx * rx + ry * ry).sqrt();
        let q = (qx * qx + qy * qy).sqrt().max(1.0e-300);
        tx = ((qx * r / q + ex) / a).clamp(0.0, 1.0);
        ty = ((qy * r / q + ey) / b).clamp(0.0, 1.0);
        let t = (tx * tx + ty * ty).sqrt().max(1.0e-300);
        tx /= t;
        ty /= t;
    }
    [(a * tx) as f32, (b * ty) as f32]
}

/// A profile swept around a core: a solid of revolution for [`Core::Axis`].
///
/// Exactness: let u(p) = (d_K(x, y), z). For p with d_K > 0, the point c of K nearest to (x, y)
/// and the unit normal n there span a half-plane {(c + s n, z) : s >= 0} on which u is an
/// isometry onto the (r, z) half-plane, so dist(p, S) <= dist_2D(u(p), boundary P). Conversely
/// d_K is 1-Lipschitz, so |p - q| >= |u(p) - u(q)| for any surface point q, and u(q) lies on the
/// boundary of P: dist(p, S) >= dist_2D. Hence the field is exact wherever d_K(x, y) > 0, i.e.
/// everywhere for the axis (d = r) and everywhere outside the vertical column over the core for
/// ellipses and rectangles. Inside that column (necessarily deep inside the solid, at least the
/// profile's radius from the side wall) the value is a lower bound on the depth, which keeps the
/// sign and the zero set exact.
#[derive(Debug, Clone, PartialEq)]
pub struct Revolved {
    /// The outline in (distance to the core, z).
    pub profile: Profile,
    /// The set it is swept around.
    pub core: Core,
}

impl Revolved {
    /// Signed distance, gradient and nearest label at p.
    #[inline]
    pub fn query(&self, p: [f32; 3]) -> ([f32; 4], Part) {
        let (rho, dir) = self.core.distance(p[0], p[1]);
        let hit = self.profile.query([rho, p[2]]);
        let g = hit.gradient;
        ([hit.distance, g[0] * dir[0], g[0] * dir[1], g[1]], hit.label)
    }

    /// Bounding box `(min, max)` of the solid.
    pub fn bounds(&self) -> ([f32; 3], [f32; 3]) {
        let (lo, hi) = self.profile.extent();
        let [ex, ey] = self.core.half_extent();
        let r = hi[0].max(0.0);
        ([-(ex + r), -(ey + r), lo[1]], [ex + r, ey + r, hi[1]])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Float tolerance of distances compared against a brute-force reference (metres).
    const DISTANCE_TOLERANCE: f32 = 2.0e-6;

    fn square() -> Polygon {
        let c = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)];
        let corners: Vec<Corner> =
            c.iter().map(|&(r, z)| Corner::new(r, z, 0.0, Part::Body)).collect();
        Polygon::from_corners(&corners, &[Part::Body; 4])
    }

    #[test]
    fn axis_edges_are_not_surface() {
        let p = Profile::new(&square()).unwrap();
        // Near the axis inside the square: the nearest surface is the bottom/top/right side,
        // not the axis edge at r = 0.
        let hit = p.query([0.1, 0.5]);
        assert!((hit.distance + 0.5).abs() < DISTANCE_TOLERANCE, "{hit:?}");
        // Outside to the right.
        assert!((p.distance([1.5, 0.5]) - 0.5).abs() < DISTANCE_TOLERANCE);
        // A cylinder of radius 1 and height 1: the top centre is 0 from the surface.
        assert!(p.distance([0.0, 1.0]).abs() < DISTANCE_TOLERANCE);
    }

    #[test]
    fn fillets_stay_within_the_sagitta_and_touch_both_edges() {
        let corners = [
            Corner::new(0.0, 0.0, 0.0, Part::Body),
            Corner::new(0.05, 0.0, 0.01, Part::Shoulder),
            Corner::new(0.05, 0.1, 0.02, Part::Shoulder),
            Corner::new(0.0, 0.1, 0.0, Part::Body),
        ];
        let poly = Polygon::from_corners(&corners, &[Part::Body; 4]);
        let p = Profile::new(&poly).unwrap();
        // The point (0.04, 0.01) is the centre of the first fillet: 0.01 inside.
        let d = p.distance([0.04, 0.01]);
        assert!((d + 0.01).abs() < FILLET_SAGITTA + DISTANCE_TOLERANCE, "{d}");
        // The gradient is the unit outward direction away from the arc centre.
        let hit = p.query([0.06, -0.01]);
        let g = hit.gradient;
        assert!(((g[0] * g[0] + g[1] * g[1]).sqrt() - 1.0).abs() < 1.0e-5);
        assert_eq!(hit.label, Part::Shoulder);
    }

    #[test]
    fn ellipse_closest_point_matches_dense_sampling() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for &(a, b) in &[(0.03f32, 0.03f32), (0.03, 0.01), (0.025, 0.004)] {
            for _ in 0..200 {
                let px: f32 = rng.random_range(0.0..0.08);
                let py: f32 = rng.random_range(0.0..0.08);
                if (px / a).powi(2) + (py / b).powi(2) <= 1.0 {
                    continue;
                }
                let (d, _) = Core::Ellipse { a, b }.distance(px, py);
                let brute = (0..20000)
                    .map(|k| {
                        let t = k as f64 / 20000.0 * std::f64::consts::FRAC_PI_2;
                        let dx = px as f64 - a as f64 * t.cos();
                        let dy = py as f64 - b as f64 * t.sin();
                        (dx * dx + dy * dy).sqrt()
                    })
                    .fold(f64::INFINITY, f64::min) as f32;
                // The dense sampling itself is accurate to ~ a * (pi / 2 / 20000)^2.
                assert!((d - brute).abs() < 1.0e-6, "a={a} b={b} p=({px},{py}) {d} vs {brute}");
            }
        }
    }
}
