//! Ray casting a depth image: one ray per pixel through parry's BVH of the mesh, rows in
//! parallel (rayon), and optionally an analytic table plane under the object.
//!
//! Only the pixels inside the projection of the mesh's bounding box cast rays against the mesh
//! (the object covers a small part of a 640x480 image at 0.6-1.1 m), the table is a ray-plane
//! intersection per pixel. Ray directions are not normalised (z = 1 in the camera frame), so a
//! ray's time of impact is the depth itself.

use parry3d::math::Vector;
use parry3d::query::{Ray, RayCast};
use parry3d::shape::TriMesh as ParryMesh;
use rayon::prelude::*;

use super::camera::{CameraPose, Intrinsics};
use crate::mesh::{MeshError, TriMesh};

/// What a pixel saw.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum PixelLabel {
    /// Nothing (no return).
    Empty = 0,
    /// The object.
    Object = 1,
    /// The table.
    Table = 2,
}

/// A depth image with per-pixel ground-truth labels, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Depth (camera z, metres), 0 where there is no return.
    pub depth: Vec<f32>,
    /// What each pixel saw.
    pub label: Vec<PixelLabel>,
}

/// A square table top, horizontal, in the object frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Table {
    /// Height of the table top (object frame z; the bottom of the object stands on it).
    pub z: f32,
    /// Half the side of the table top (metres), centred under the object.
    pub half_size: f32,
}

/// What is rendered: a mesh in the object frame, optionally on a table.
pub struct Scene {
    mesh: ParryMesh,
    lo: [f32; 3],
    hi: [f32; 3],
    /// The table, if any.
    pub table: Option<Table>,
}

impl Scene {
    /// A scene of `mesh` (object frame) without a table.
    pub fn new(mesh: &TriMesh) -> Result<Self, MeshError> {
        mesh.validate("mesh")?;
        let (lo, hi) = mesh.bounding_box().ok_or(MeshError::Empty { path: "mesh".into() })?;
        let vertices = mesh.vertices.iter().map(|v| Vector::new(v[0], v[1], v[2])).collect();
        let parry = ParryMesh::new(vertices, mesh.triangles.clone())
            .map_err(|_| MeshError::Empty { path: "mesh".into() })?;
        Ok(Scene { mesh: parry, lo, hi, table: None })
    }

    /// Adds a table under the object: its top at the lowest point of the mesh, `half_size`
    /// metres to each side.
    pub fn with_table(mut self, half_size: f32) -> Self {
        self.table = Some(Table { z: self.lo[2], half_size });
        self
    }

    /// The pixel rectangle `[u0, u1) x [v0, v1)` the mesh's bounding box projects into (the
    /// whole image when a corner is behind the camera).
    fn object_window(&self, k: &Intrinsics, pose: &CameraPose) -> (u32, u32, u32, u32) {
        let (w, h) = (k.width, k.height);
        let (mut u_lo, mut u_hi, mut v_lo, mut v_hi) =
            (f32::INFINITY, f32::NEG_INFINITY, f32::INFINITY, f32::NEG_INFINITY);
        for i in 0..8 {
            let corner = [0, 1, 2].map(|a| if i & (1 << a) != 0 { self.hi[a] } else { self.lo[a] });
            let Some([u, v]) =
                k.project(pose.to_camera(corner)).filter(|_| pose.to_camera(corner)[2] > 1e-3)
            else {
                return (0, w, 0, h);
            };
            u_lo = u_lo.min(u);
            u_hi = u_hi.max(u);
            v_lo = v_lo.min(v);
            v_hi = v_hi.max(v);
        }
        let clamp = |x: f32, n: u32| x.clamp(0.0, n as f32) as u32;
        (
            clamp(u_lo.floor() - 1.0, w),
            clamp(u_hi.ceil() + 2.0, w),
            clamp(v_lo.floor() - 1.0, h),
            clamp(v_hi.ceil() + 2.0, h),
        )
    }

    /// Renders the depth image seen by a camera with intrinsics `k` at `pose`. Deterministic.
    pub fn render(&self, k: &Intrinsics, pose: &CameraPose) -> DepthImage {
        let (w, h) = (k.width as usize, k.height as usize);
        let mut depth = vec![0.0f32; w * h];
        let mut label = vec![PixelLabel::Empty; w * h];
        let (u0, u1, v0, v1) = self.object_window(k, pose);
        let eye = pose.eye();
        let origin = Vector::new(eye[0], eye[1], eye[2]);
        depth.par_chunks_mut(w).zip(label.par_chunks_mut(w)).enumerate().for_each(
            |(v, (drow, lrow))| {
                for u in 0..w {
                    let d = pose.direction_to_object(k.ray(u as f32, v as f32));
                    let mut best = f32::INFINITY;
                    let mut what = PixelLabel::Empty;
                    if let Some(t) = self.table.and_then(|table| hit_table(&table, eye, d)) {
                        best = t;
                        what = PixelLabel::Table;
                    }
                    let in_window = (u0 as usize..u1 as usize).contains(&u)
                        && (v0 as usize..v1 as usize).contains(&v);
                    if in_window {
                        let ray = Ray::new(origin, Vector::new(d[0], d[1], d[2]));
                        if let Some(t) = self.mesh.cast_local_ray(&ray, best, false)
                            && t < best
                        {
                            best = t;
                            what = PixelLabel::Object;
                        }
                    }
                    if what != PixelLabel::Empty {
                        drow[u] = best;
                        lrow[u] = what;
                    }
                }
            },
        );
        DepthImage { width: k.width, height: k.height, depth, label }
    }
}

/// Time of impact of the ray `eye + t d` on the table top, if it hits from above.
#[inline]
fn hit_table(table: &Table, eye: [f32; 3], d: [f32; 3]) -> Option<f32> {
    if d[2] >= 0.0 || eye[2] <= table.z {
        return None;
    }
    let t = (table.z - eye[2]) / d[2];
    let x = eye[0] + t * d[0];
    let y = eye[1] + t * d[1];
    (t > 0.0 && x.abs() <= table.half_size && y.abs() <= table.half_size).then_some(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Depth error allowed against the analytic plane (f32 ray casting).
    const PLANE_DEPTH_TOLERANCE: f32 = 1e-5;
    /// Depth error allowed against the analytic sphere: the facets of a 96x192 UV sphere of
    /// radius 0.1 m (edge e = pi r / 96) lie up to e^2 / (4 r) = 27 micrometres inside it, seen
    /// along the ray divided by cos(incidence) >= 0.71 within 0.7 of the disc radius: 38 um, plus f32.
    const SPHERE_DEPTH_TOLERANCE: f32 = 6e-5;

    #[test]
    fn a_plane_facing_the_camera_has_the_analytic_depth() {
        // A thin box whose front face is the plane z_obj = 0.0 seen from 0.8 m above.
        let m = TriMesh::cuboid([0.0, 0.0, -0.005], [0.3, 0.3, 0.005]);
        let scene = Scene::new(&m).unwrap();
        let k = Intrinsics::paper();
        // Camera above, looking down, image up = object +y.
        let pose = CameraPose::look_at([0.0, 0.0, 0.8], [0.0; 3], [0.0, 1.0, 0.0]);
        let img = scene.render(&k, &pose);
        // The plane z_obj = 0 is perpendicular to the optical axis: depth 0.8 everywhere it is seen.
        let mut seen = 0;
        for (d, l) in img.depth.iter().zip(&img.label) {
            if *l == PixelLabel::Object {
                assert!((d - 0.8).abs() < PLANE_DEPTH_TOLERANCE, "{d}");
                seen += 1;
            }
        }
        // The 0.6 m square at 0.8 m spans 2 atan(0.3/0.8) = 41 deg > 20 deg: it fills the image.
        assert_eq!(seen, 192 * 192);
    }

    #[test]
    fn a_sphere_has_the_analytic_depth_and_silhouette() {
        let r = 0.1f32;
        let m = TriMesh::uv_sphere([0.0; 3], r, 96, 192);
        let scene = Scene::new(&m).unwrap();
        let k = Intrinsics::d435();
        let dist = 0.7f32;
        let pose = CameraPose::look_at([dist, 0.0, 0.0], [0.0; 3], [0.0, 0.0, 1.0]);
        let img = scene.render(&k, &pose);
        let (mut hits, mut checked) = (0, 0);
        for v in 0..k.height {
            for u in 0..k.width {
                let i = (v * k.width + u) as usize;
                // Analytic: ray o + t d (camera frame, centre at (0, 0, dist)), |o + t d - c| = r.
                let d = k.ray(u as f32, v as f32);
                let dd = d[0] * d[0] + d[1] * d[1] + 1.0;
                let b = -2.0 * dist;
                let c = dist * dist - r * r;
                let disc = b * b - 4.0 * dd * c;
                // Check well inside the silhouette (within 0.7 of the disc radius, where the
                // grazing angle keeps the facet error small); near it facets and sphere disagree.
                let rp = 615.0 * r / (dist * dist - r * r).sqrt();
                let inner = (u as f32 - k.cx).hypot(v as f32 - k.cy) < 0.7 * rp;
                if disc > 0.0 && inner {
                    let t = (-b - disc.sqrt()) / (2.0 * dd);
                    assert_eq!(img.label[i], PixelLabel::Object);
                    assert!(
                        (img.depth[i] - t).abs() < SPHERE_DEPTH_TOLERANCE,
                        "({u},{v}) {} vs {t}",
                        img.depth[i]
                    );
                    checked += 1;
                } else if disc < -1e-3 {
                    assert_eq!(img.label[i], PixelLabel::Empty);
                }
                hits += usize::from(img.label[i] == PixelLabel::Object);
            }
        }
        assert!(checked > 1000, "{checked}");
        // Disc area: radius in pixels ~ fx r / sqrt(dist^2 - r^2).
        let rp = 615.0 * r / (dist * dist - r * r).sqrt();
        let area = std::f32::consts::PI * rp * rp;
        assert!((hits as f32 - area).abs() < 0.02 * area, "{hits} vs {area}");
    }

    #[test]
    fn the_table_is_seen_around_the_object() {
        let m = TriMesh::cuboid([0.0; 3], [0.05; 3]);
        let scene = Scene::new(&m).unwrap().with_table(0.5);
        let k = Intrinsics::paper();
        let pose = CameraPose::look_at([0.6, 0.0, 0.4], [0.0; 3], [0.0, 0.0, 1.0]);
        let img = scene.render(&k, &pose);
        let count = |l| img.label.iter().filter(|&&x| x == l).count();
        assert!(count(PixelLabel::Object) > 100);
        assert!(count(PixelLabel::Table) > 1000);
    }
}
