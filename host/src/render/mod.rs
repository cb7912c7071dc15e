//! Partial views: a pinhole depth camera ray-casting a mesh, the reference's view sampling, a
//! RealSense-like noise model, an optional table, and the segmented object cloud in the camera
//! frame with its ground truth.
//!
//! - [`camera`]: intrinsics (D435 at 640x480, the paper's 192x192 at 20 degrees) and poses;
//! - [`depth`]: the ray caster (parry's BVH, rows in parallel) and the table plane;
//! - [`noise`]: axial Gaussian noise growing with z^2 and dropout near silhouette edges;
//! - [`views`]: distance, elevation and azimuth of the camera around the object.
//!
//! [`Renderer::render_view`] ties them together: view `i` of seed `s` draws from the generator
//! `ChaCha8(s)` on stream `i`, so a view does not depend on how many others are rendered, and the
//! same seed gives the same bytes.

pub mod camera;
pub mod depth;
pub mod noise;
pub mod views;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

pub use camera::{CameraPose, Intrinsics};
pub use depth::{DepthImage, PixelLabel, Scene};
pub use noise::{NoiseModel, RealSenseNoise};
pub use views::{View, ViewSampler};

use crate::cloud::PointCloud;
use crate::mesh::{MeshError, TriMesh};

/// Half the side of the rendered table top (metres).
pub const TABLE_HALF_SIZE: f32 = 0.5;

/// How views are rendered.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderOptions {
    /// Camera intrinsics.
    pub intrinsics: Intrinsics,
    /// A name for the camera, written to the view's JSON ("d435", "paper").
    pub camera_name: String,
    /// Depth noise.
    pub noise: NoiseModel,
    /// Render a table under the object.
    pub table: bool,
    /// Keep the table's points in the cloud (otherwise they are segmented out by their label).
    pub keep_table: bool,
    /// Where cameras are placed.
    pub views: ViewSampler,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions {
            intrinsics: Intrinsics::d435(),
            camera_name: "d435".into(),
            noise: NoiseModel::None,
            table: false,
            keep_table: false,
            views: ViewSampler::default(),
        }
    }
}

/// The ground truth of one view, written beside its cloud as JSON.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViewMeta {
    /// View index.
    pub view: usize,
    /// The seed the views were rendered with.
    pub seed: u64,
    /// Camera name.
    pub camera: String,
    /// Intrinsics.
    pub intrinsics: Intrinsics,
    /// Noise model.
    pub noise: NoiseModel,
    /// Whether a table was rendered.
    pub table: bool,
    /// Whether the table's points are in the cloud.
    pub table_in_cloud: bool,
    /// The object's pose: object frame -> camera frame (OpenCV camera: x right, y down, z forward).
    pub object_to_camera: CameraPose,
    /// Object size (bounding-box diagonal, metres): divide the object frame by it for shape space.
    pub size: f32,
    /// Where the camera was.
    pub camera_placement: View,
    /// Points in the cloud.
    pub points: usize,
}

/// One rendered view.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderedView {
    /// The segmented cloud, camera frame, row-major pixel order.
    pub cloud: PointCloud,
    /// Its ground truth.
    pub meta: ViewMeta,
    /// The noisy depth image with labels.
    pub image: DepthImage,
}

impl RenderedView {
    /// The cloud's points on the object (the table's, when the cloud keeps them, left out).
    pub fn object_points(&self) -> Vec<[f32; 3]> {
        let kept = self.image.label.iter().filter(|l| match l {
            PixelLabel::Object => true,
            PixelLabel::Table => self.meta.table_in_cloud,
            PixelLabel::Empty => false,
        });
        kept.zip(&self.cloud.points)
            .filter(|(l, _)| **l == PixelLabel::Object)
            .map(|(_, p)| *p)
            .collect()
    }
}

/// Renders views of one object.
pub struct Renderer {
    scene: Scene,
    size: f32,
    options: RenderOptions,
}

impl Renderer {
    /// A renderer of `mesh`, which must be in the object frame (see
    /// [`crate::mesh::to_object_frame`]); `size` is its bounding-box diagonal.
    pub fn new(mesh: &TriMesh, size: f32, options: RenderOptions) -> Result<Self, MeshError> {
        let mut scene = Scene::new(mesh)?;
        if options.table {
            scene = scene.with_table(TABLE_HALF_SIZE);
        }
        Ok(Renderer { scene, size, options })
    }

    /// Renders view `index` of `seed`.
    pub fn render_view(&self, index: usize, seed: u64) -> RenderedView {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(index as u64);
        let view = self.options.views.sample(&mut rng);
        let pose = view.pose();
        let k = &self.options.intrinsics;
        let mut image = self.scene.render(k, &pose);
        noise::apply_noise(&mut image, &self.options.noise, k.fx, &mut rng);
        let mut points = Vec::new();
        for v in 0..image.height {
            for u in 0..image.width {
                let i = (v * image.width + u) as usize;
                let keep = match image.label[i] {
                    PixelLabel::Object => true,
                    PixelLabel::Table => self.options.keep_table,
                    PixelLabel::Empty => false,
                };
                if keep {
                    points.push(k.back_project(u as f32, v as f32, image.depth[i]));
                }
            }
        }
        let meta = ViewMeta {
            view: index,
            seed,
            camera: self.options.camera_name.clone(),
            intrinsics: *k,
            noise: self.options.noise,
            table: self.options.table,
            table_in_cloud: self.options.table && self.options.keep_table,
            object_to_camera: pose,
            size: self.size,
            camera_placement: view,
            points: points.len(),
        };
        RenderedView { cloud: PointCloud::from_points(points), meta, image }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Distance of noise-free cloud points from the true sphere surface (facet sag plus f32).
    const SURFACE_TOLERANCE: f32 = 1e-4;

    #[test]
    fn clouds_lie_on_the_object_in_the_camera_frame_and_repeat_per_seed() {
        let r = 0.08;
        let m = TriMesh::uv_sphere([0.0; 3], r, 48, 96);
        let renderer = Renderer::new(&m, 2.0 * 3f32.sqrt() * r, RenderOptions::default()).unwrap();
        let a = renderer.render_view(3, 42);
        assert!(a.cloud.len() > 1000);
        let pose = a.meta.object_to_camera;
        let centre = pose.to_camera([0.0; 3]);
        for p in &a.cloud.points {
            let d = crate::mesh::norm(crate::mesh::sub(*p, centre));
            assert!((d - r).abs() < SURFACE_TOLERANCE, "{d}");
        }
        assert_eq!(renderer.render_view(3, 42), a);
        assert_ne!(renderer.render_view(4, 42).meta.camera_placement, a.meta.camera_placement);
    }

    #[test]
    fn the_table_is_segmented_out_unless_kept() {
        let m = TriMesh::cuboid([0.0; 3], [0.04, 0.04, 0.06]);
        let base = RenderOptions {
            table: true,
            noise: NoiseModel::RealSense(RealSenseNoise::default()),
            ..RenderOptions::default()
        };
        let without = Renderer::new(&m, 0.2, base.clone()).unwrap().render_view(0, 1);
        let with = Renderer::new(&m, 0.2, RenderOptions { keep_table: true, ..base })
            .unwrap()
            .render_view(0, 1);
        assert!(with.cloud.len() > 5 * without.cloud.len());
        // Segmented object points sit on the box (camera frame back to object frame).
        let pose = without.meta.object_to_camera;
        let r = pose.rotation;
        for p in &without.cloud.points {
            let q = crate::mesh::sub(*p, pose.translation);
            let o = [0, 1, 2].map(|j| r[0][j] * q[0] + r[1][j] * q[1] + r[2][j] * q[2]);
            assert!(o[2] > -0.06 - 0.02 && o[2] < 0.06 + 0.02, "{o:?}");
        }
    }
}
