//! Free-space consistency of a pose hypothesis with the view it was seen in.
//!
//! The SDF residual of the observed points only says that what was seen lies on the model's
//! surface; it cannot see a part of the model that sits where the camera saw nothing. A mug
//! whose handle is hidden behind its body fits the observed points equally well at every yaw
//! that keeps the handle out of the visible strip, and a yaw that puts the handle beside the
//! body, where the camera saw the table, fits them just as well. The camera rules those out: a
//! surface point of the model that faces the camera must be seen, so it must project onto the
//! observed silhouette, and no closer to the camera than what was observed there.
//!
//! [`ViewMap`] turns the segmented cloud (camera frame, camera at the origin) into a coarse
//! image in tangent coordinates about the cloud's mean view ray: per cell the nearest observed
//! depth, and a chamfer distance (in cells) to the nearest observed cell. A model surface point
//! facing the camera gets a residual in metres: its lateral distance to the silhouette when it
//! falls outside it (beyond one cell of slack for sampling holes), and optionally how far in
//! front of the observed surface it lies (beyond a depth margin) when inside.
//!
//! The estimator uses the silhouette test only: measured on 20 generated test mugs with the
//! shipped model, the depth test is dominated by the reconstruction's own errors (a handle a
//! few millimetres thicker than the real one lies "in front of" the body seen through the
//! handle's hole) and picked wrong yaws on 3 of 20 views (margins 5 to 40 mm), where the
//! silhouette alone picked 1 (`cargo run --release -p transgrasp --example pose_debug`).

use nalgebra::Vector3;

/// A surface sample of a shape model: position and outward unit normal (shape space).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfaceSample {
    /// Position (shape space).
    pub point: [f32; 3],
    /// Outward unit normal.
    pub normal: [f32; 3],
}

/// Cells of slack around the observed silhouette (sampling holes, mixed pixels).
const SLACK_CELLS: f32 = 1.0;
/// Cells of padding around the observed silhouette in the map (beyond, distance grows
/// linearly).
const PAD_CELLS: usize = 24;
/// Largest map side (cells).
const MAX_SIDE: usize = 160;
/// Points whose normal is within this cosine of perpendicular to the view ray are not
/// counted (grazing: the renderer or the sensor may drop them).
const FACING_COS: f32 = 0.2;

/// The observed view as a coarse depth image with a distance transform of its silhouette.
#[derive(Debug, Clone)]
pub struct ViewMap {
    axis: Vector3<f32>,
    a: Vector3<f32>,
    b: Vector3<f32>,
    /// Cell side in tangent units (radians, about).
    cell: f32,
    u0: f32,
    v0: f32,
    w: usize,
    h: usize,
    /// Nearest observed depth per cell (along `axis`), infinity where nothing was seen.
    depth: Vec<f32>,
    /// Chamfer distance (cells) to the nearest observed cell.
    dist: Vec<f32>,
}

impl ViewMap {
    /// The map of a segmented cloud (camera frame). `None` for fewer than 3 points in front
    /// of the camera.
    pub fn new(points: &[Vector3<f32>]) -> Option<Self> {
        let front: Vec<&Vector3<f32>> =
            points.iter().filter(|p| p.iter().all(|c| c.is_finite()) && p.norm() > 1e-6).collect();
        if front.len() < 3 {
            return None;
        }
        let mean = front.iter().fold(Vector3::zeros(), |s, p| s + p.normalize());
        let axis = mean.try_normalize(1e-6)?;
        let helper = if axis.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
        let a = axis.cross(&helper).normalize();
        let b = axis.cross(&a);
        let uv: Vec<(f32, f32, f32)> = front
            .iter()
            .filter_map(|p| {
                let d = p.dot(&axis);
                (d > 1e-6).then(|| (p.dot(&a) / d, p.dot(&b) / d, d))
            })
            .collect();
        if uv.len() < 3 {
            return None;
        }
        // Cell side: twice the median nearest-neighbour spacing of a subsample, so that the
        // observed cells of a dense view touch.
        let step = (uv.len() / 64).max(1);
        let mut nn: Vec<f32> = uv
            .iter()
            .step_by(step)
            .map(|&(u, v, _)| {
                uv.iter()
                    .map(|&(u2, v2, _)| (u2 - u).powi(2) + (v2 - v).powi(2))
                    .filter(|&d| d > 0.0)
                    .fold(f32::INFINITY, f32::min)
                    .sqrt()
            })
            .filter(|d| d.is_finite())
            .collect();
        if nn.is_empty() {
            return None;
        }
        nn.sort_by(f32::total_cmp);
        let (mut umin, mut umax, mut vmin, mut vmax) =
            (f32::INFINITY, f32::NEG_INFINITY, f32::INFINITY, f32::NEG_INFINITY);
        for &(u, v, _) in &uv {
            umin = umin.min(u);
            umax = umax.max(u);
            vmin = vmin.min(v);
            vmax = vmax.max(v);
        }
        let extent = (umax - umin).max(vmax - vmin).max(1e-6);
        let cell = (2.0 * nn[nn.len() / 2]).max(extent / (MAX_SIDE - 2 * PAD_CELLS) as f32);
        let pad = PAD_CELLS as f32 * cell;
        let (u0, v0) = (umin - pad, vmin - pad);
        let w = (((umax - umin + 2.0 * pad) / cell).ceil() as usize + 1).min(MAX_SIDE);
        let h = (((vmax - vmin + 2.0 * pad) / cell).ceil() as usize + 1).min(MAX_SIDE);
        let mut depth = vec![f32::INFINITY; w * h];
        for &(u, v, d) in &uv {
            let i = (((u - u0) / cell) as usize).min(w - 1);
            let j = (((v - v0) / cell) as usize).min(h - 1);
            let c = &mut depth[j * w + i];
            *c = c.min(d);
        }
        let dist = chamfer(&depth, w, h);
        Some(Self { axis, a, b, cell, u0, v0, w, h, depth, dist })
    }

    /// The free-space residual (m) of a model surface point `p` with outward normal `n`
    /// (camera frame), or `None` when the point does not face the camera. With a depth
    /// `margin`, a point inside the silhouette more than `margin` in front of the observed
    /// surface counts too (the depth test); without, only the silhouette does.
    pub fn residual(&self, p: &Vector3<f32>, n: &Vector3<f32>, margin: Option<f32>) -> Option<f32> {
        let r = p.norm();
        if r.is_nan() || r <= 1e-6 || n.dot(p) > -FACING_COS * r {
            return None;
        }
        let d = p.dot(&self.axis);
        if d.is_nan() || d <= 1e-6 {
            return None;
        }
        let fu = (p.dot(&self.a) / d - self.u0) / self.cell;
        let fv = (p.dot(&self.b) / d - self.v0) / self.cell;
        if !(fu.is_finite() && fv.is_finite()) {
            return None;
        }
        // Outside the map: the distance to its border plus the border's distance.
        let cu = fu.clamp(0.0, (self.w - 1) as f32);
        let cv = fv.clamp(0.0, (self.h - 1) as f32);
        let outside = ((fu - cu).powi(2) + (fv - cv).powi(2)).sqrt();
        let k = cv as usize * self.w + cu as usize;
        let cells = self.dist[k] + outside;
        if cells > SLACK_CELLS {
            return Some((cells - SLACK_CELLS) * self.cell * d);
        }
        if let Some(margin) = margin {
            let seen = self.depth[k];
            if seen.is_finite() {
                return Some((seen - d - margin).max(0.0));
            }
        }
        Some(0.0)
    }
}

impl ViewMap {
    /// The map as a binary PGM image (for diagnosis): observed cells grey, `marks` (camera
    /// frame points) white when they project inside the map.
    pub fn to_pgm(&self, marks: &[Vector3<f32>]) -> Vec<u8> {
        let mut img: Vec<u8> =
            self.depth.iter().map(|d| if d.is_finite() { 110 } else { 0 }).collect();
        for p in marks {
            let d = p.dot(&self.axis);
            if d > 1e-6 {
                let fu = (p.dot(&self.a) / d - self.u0) / self.cell;
                let fv = (p.dot(&self.b) / d - self.v0) / self.cell;
                if fu >= 0.0 && fv >= 0.0 && (fu as usize) < self.w && (fv as usize) < self.h {
                    img[fv as usize * self.w + fu as usize] = 255;
                }
            }
        }
        let mut out = format!("P5\n{} {}\n255\n", self.w, self.h).into_bytes();
        out.extend(img);
        out
    }
}

/// Two-pass chamfer distance (cells; 1 and sqrt 2 steps) to the nearest finite cell.
fn chamfer(depth: &[f32], w: usize, h: usize) -> Vec<f32> {
    const DIAG: f32 = std::f32::consts::SQRT_2;
    let big = (w + h) as f32 * 2.0;
    let mut d: Vec<f32> = depth.iter().map(|v| if v.is_finite() { 0.0 } else { big }).collect();
    for j in 0..h {
        for i in 0..w {
            let mut m = d[j * w + i];
            if i > 0 {
                m = m.min(d[j * w + i - 1] + 1.0);
            }
            if j > 0 {
                m = m.min(d[(j - 1) * w + i] + 1.0);
                if i > 0 {
                    m = m.min(d[(j - 1) * w + i - 1] + DIAG);
                }
                if i + 1 < w {
                    m = m.min(d[(j - 1) * w + i + 1] + DIAG);
                }
            }
            d[j * w + i] = m;
        }
    }
    for j in (0..h).rev() {
        for i in (0..w).rev() {
            let mut m = d[j * w + i];
            if i + 1 < w {
                m = m.min(d[j * w + i + 1] + 1.0);
            }
            if j + 1 < h {
                m = m.min(d[(j + 1) * w + i] + 1.0);
                if i + 1 < w {
                    m = m.min(d[(j + 1) * w + i + 1] + DIAG);
                }
                if i > 0 {
                    m = m.min(d[(j + 1) * w + i - 1] + DIAG);
                }
            }
            d[j * w + i] = m;
        }
    }
    d
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A flat square patch 1 m in front of the camera, 0.1 m a side, 2 mm pitch.
    fn patch() -> Vec<Vector3<f32>> {
        let mut v = Vec::new();
        for i in 0..=50 {
            for j in 0..=50 {
                v.push(Vector3::new(-0.05 + 0.002 * i as f32, -0.05 + 0.002 * j as f32, 1.0));
            }
        }
        v
    }

    #[test]
    fn points_on_the_observed_surface_have_no_residual() {
        let map = ViewMap::new(&patch()).unwrap();
        let n = Vector3::new(0.0, 0.0, -1.0);
        let r = map.residual(&Vector3::new(0.01, 0.02, 1.0), &n, Some(0.005)).unwrap();
        assert!(r.abs() < 1e-6, "{r}");
        // Behind the surface: hidden, fine.
        let r = map.residual(&Vector3::new(0.01, 0.02, 1.2), &n, Some(0.005)).unwrap();
        assert!(r.abs() < 1e-6, "{r}");
    }

    #[test]
    fn a_point_beside_the_silhouette_costs_its_lateral_distance() {
        let map = ViewMap::new(&patch()).unwrap();
        let n = Vector3::new(0.0, 0.0, -1.0);
        let r = map.residual(&Vector3::new(0.08, 0.0, 1.0), &n, Some(0.005)).unwrap();
        // 3 cm outside, less the slack of one cell (4 mm here).
        assert!((0.02..0.032).contains(&r), "{r}");
        // Far outside the map too: it keeps growing.
        let r2 = map.residual(&Vector3::new(0.5, 0.0, 1.0), &n, Some(0.005)).unwrap();
        assert!(r2 > 0.4, "{r2}");
    }

    #[test]
    fn a_point_in_front_of_the_observed_surface_costs_its_depth_gap() {
        let map = ViewMap::new(&patch()).unwrap();
        let n = Vector3::new(0.0, 0.0, -1.0);
        let r = map.residual(&Vector3::new(0.0, 0.0, 0.95), &n, Some(0.005)).unwrap();
        assert!((r - 0.045).abs() < 2e-3, "{r}");
    }

    #[test]
    fn points_facing_away_are_not_counted() {
        let map = ViewMap::new(&patch()).unwrap();
        assert!(map.residual(&Vector3::new(0.3, 0.0, 1.0), &Vector3::z(), Some(0.005)).is_none());
    }
}
