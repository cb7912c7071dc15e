//! Training samples of one shape, in shape space (object frame / size, inside [-0.5, 0.5]^3).

/// The per-shape samples the DIF-Decoder trains on (REFERENCE: 4000 surface points with normals,
/// 2000 uniform points in the box, 2000 near-surface points with ground-truth SDF per step).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ShapeSamples {
    /// Points on the surface.
    pub surface: Vec<[f32; 3]>,
    /// Outward unit normals at `surface`.
    pub normals: Vec<[f32; 3]>,
    /// Points near the surface (surface points plus Gaussian noise at two scales).
    pub near: Vec<[f32; 3]>,
    /// Ground-truth signed distance at `near`.
    pub near_sdf: Vec<f32>,
    /// Points uniform in the box [-0.5, 0.5]^3.
    pub uniform: Vec<[f32; 3]>,
    /// Ground-truth signed distance at `uniform`.
    pub uniform_sdf: Vec<f32>,
}
