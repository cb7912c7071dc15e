//! The object of a grasp trial: a triangle mesh in the object frame, and its mass properties.
//!
//! Units and frame (ARCHITECTURE.md): metres, object frame z up (gravity is `-z`). The mesh is
//! expected to be closed and outward-oriented so that its signed volume is the volume of the
//! material (for a mug: the ceramic shell, not the cavity); a mesh with the opposite
//! orientation is accepted (the volume's sign is dropped). The analytic constructors
//! ([`ObjectMesh::cuboid`], [`ObjectMesh::cylinder`]) serve tests, benches and examples.

use rapier3d::math::Vector;
use rapier3d::parry::mass_properties::MassProperties;

use crate::SimError;

/// Density of glazed ceramic (stoneware/porcelain mugs), kg/m^3; the lift-shake default.
pub const CERAMIC_DENSITY: f32 = 2400.0;

/// A triangle mesh in the object frame (metres, z up).
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectMesh {
    /// Vertex positions (m).
    pub vertices: Vec<[f32; 3]>,
    /// Triangles as indices into `vertices`, counter-clockwise seen from outside.
    pub triangles: Vec<[u32; 3]>,
}

impl ObjectMesh {
    /// A mesh from vertices and triangles, checked (see [`ObjectMesh::validate`]).
    pub fn new(vertices: Vec<[f32; 3]>, triangles: Vec<[u32; 3]>) -> Result<Self, SimError> {
        let mesh = Self { vertices, triangles };
        mesh.validate()?;
        Ok(mesh)
    }

    /// Checks that the mesh has triangles, finite vertices, indices in range and a volume.
    pub fn validate(&self) -> Result<(), SimError> {
        if self.vertices.len() < 4 || self.triangles.len() < 4 {
            return Err(SimError::InvalidMesh(format!(
                "a closed mesh needs at least 4 vertices and 4 triangles, got {} and {}",
                self.vertices.len(),
                self.triangles.len()
            )));
        }
        if let Some(i) = self.vertices.iter().position(|v| v.iter().any(|c| !c.is_finite())) {
            return Err(SimError::InvalidMesh(format!("vertex {i} is not finite")));
        }
        let n = self.vertices.len();
        if let Some(i) = self.triangles.iter().position(|t| t.iter().any(|&k| k as usize >= n)) {
            return Err(SimError::InvalidMesh(format!(
                "triangle {i} indexes a vertex past the {n} vertices"
            )));
        }
        let volume = self.volume();
        if volume.is_nan() || volume <= 0.0 {
            return Err(SimError::InvalidMesh(
                "the mesh encloses no volume (is it closed?)".to_string(),
            ));
        }
        Ok(())
    }

    /// Vertices as parry vectors.
    pub fn parry_vertices(&self) -> Vec<Vector> {
        self.vertices.iter().map(|v| Vector::new(v[0], v[1], v[2])).collect()
    }

    /// Enclosed volume (m^3), from the divergence theorem (absolute value of the signed volume).
    pub fn volume(&self) -> f32 {
        let mut six_v = 0.0f64;
        for t in &self.triangles {
            let [a, b, c] = t.map(|k| self.vertices.get(k as usize).copied().unwrap_or([0.0; 3]));
            let (a, b, c) = (a.map(f64::from), b.map(f64::from), c.map(f64::from));
            six_v += a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
                + a[2] * (b[0] * c[1] - b[1] * c[0]);
        }
        (six_v / 6.0).abs() as f32
    }

    /// Axis-aligned bounds `(min, max)` of the vertices.
    pub fn bounds(&self) -> ([f32; 3], [f32; 3]) {
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for v in &self.vertices {
            for k in 0..3 {
                lo[k] = lo[k].min(v[k]);
                hi[k] = hi[k].max(v[k]);
            }
        }
        (lo, hi)
    }

    /// Mass properties of the solid at `density` (kg/m^3): mass = density x volume, centre of
    /// mass and inertia of the mesh's volume.
    pub fn mass_properties(&self, density: f32) -> MassProperties {
        MassProperties::from_trimesh(density, &self.parry_vertices(), &self.triangles)
    }

    /// Mass properties of the solid scaled to a total `mass` (kg), its shape's inertia kept.
    pub fn mass_properties_with_mass(&self, mass: f32) -> MassProperties {
        let mut props = self.mass_properties(1.0);
        props.set_mass(mass, true);
        props
    }

    /// The mesh simplified by edge collapses (meshoptimizer, topology kept) until the next
    /// collapse's estimated error exceeds `max_error` (m; a quadric estimate: the largest
    /// vertex deviation on a 256-sided cylinder was 2.2x it), with unused vertices
    /// dropped: the physics' copy of a dense mesh (contacts cost per triangle near a finger).
    /// The mesh itself is returned when nothing can be collapsed or the result is degenerate.
    pub fn simplified(&self, max_error: f32) -> ObjectMesh {
        let indices: Vec<u32> = self.triangles.iter().flatten().copied().collect();
        let bytes = meshopt::typed_to_bytes(&self.vertices);
        let Ok(adapter) = meshopt::VertexDataAdapter::new(bytes, 12, 0) else {
            return self.clone();
        };
        let kept = meshopt::simplify(
            &indices,
            &adapter,
            0,
            max_error,
            meshopt::SimplifyOptions::ErrorAbsolute | meshopt::SimplifyOptions::LockBorder,
            None,
        );
        let mut remap = vec![u32::MAX; self.vertices.len()];
        let mut vertices = Vec::new();
        let mut triangles = Vec::with_capacity(kept.len() / 3);
        for t in kept.chunks_exact(3) {
            let mut tri = [0u32; 3];
            for (slot, &k) in tri.iter_mut().zip(t) {
                let Some(r) = remap.get_mut(k as usize) else { return self.clone() };
                if *r == u32::MAX {
                    *r = vertices.len() as u32;
                    vertices.push(self.vertices.get(k as usize).copied().unwrap_or_default());
                }
                *slot = *r;
            }
            triangles.push(tri);
        }
        let simplified = ObjectMesh { vertices, triangles };
        if simplified.validate().is_ok() { simplified } else { self.clone() }
    }

    /// Bytes that identify the mesh exactly (little-endian counts, coordinates and indices):
    /// the input of the decomposition cache's key.
    pub fn identity_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(16 + self.vertices.len() * 12 + self.triangles.len() * 12);
        out.extend_from_slice(&(self.vertices.len() as u64).to_le_bytes());
        for v in &self.vertices {
            for c in v {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
        out.extend_from_slice(&(self.triangles.len() as u64).to_le_bytes());
        for t in &self.triangles {
            for k in t {
                out.extend_from_slice(&k.to_le_bytes());
            }
        }
        out
    }

    /// A box centred on the origin with the given half extents (m).
    pub fn cuboid(half_extents: [f32; 3]) -> Self {
        let [hx, hy, hz] = half_extents;
        let vertices = vec![
            [-hx, -hy, -hz],
            [hx, -hy, -hz],
            [hx, hy, -hz],
            [-hx, hy, -hz],
            [-hx, -hy, hz],
            [hx, -hy, hz],
            [hx, hy, hz],
            [-hx, hy, hz],
        ];
        let triangles = vec![
            [0, 2, 1],
            [0, 3, 2],
            [4, 5, 6],
            [4, 6, 7],
            [0, 1, 5],
            [0, 5, 4],
            [1, 2, 6],
            [1, 6, 5],
            [2, 3, 7],
            [2, 7, 6],
            [3, 0, 4],
            [3, 4, 7],
        ];
        Self { vertices, triangles }
    }

    /// A closed cylinder about z, centred on the origin, with `segments` sides (at least 3).
    pub fn cylinder(radius: f32, half_height: f32, segments: u32) -> Self {
        let segments = segments.max(3);
        let mut vertices = Vec::with_capacity(2 * segments as usize + 2);
        for i in 0..segments {
            let a = std::f32::consts::TAU * i as f32 / segments as f32;
            let (s, c) = a.sin_cos();
            vertices.push([radius * c, radius * s, -half_height]);
            vertices.push([radius * c, radius * s, half_height]);
        }
        let bottom = 2 * segments;
        let top = bottom + 1;
        vertices.push([0.0, 0.0, -half_height]);
        vertices.push([0.0, 0.0, half_height]);
        let mut triangles = Vec::with_capacity(4 * segments as usize);
        for i in 0..segments {
            let j = (i + 1) % segments;
            let (b0, t0, b1, t1) = (2 * i, 2 * i + 1, 2 * j, 2 * j + 1);
            triangles.push([b0, b1, t1]);
            triangles.push([b0, t1, t0]);
            triangles.push([bottom, b1, b0]);
            triangles.push([top, t0, t1]);
        }
        Self { vertices, triangles }
    }

    /// An open cup about z (a mug body without its handle), centred on the origin: outer
    /// radius `radius`, height `2 * half_height`, side wall `wall` and floor `floor` thick,
    /// `segments` sides (at least 3). A concave, closed shell: its volume is the material's.
    pub fn cup(radius: f32, half_height: f32, wall: f32, floor: f32, segments: u32) -> Self {
        let n = segments.max(3);
        let inner = (radius - wall).max(radius * 0.05);
        let floor_z = -half_height + floor.min(2.0 * half_height * 0.95);
        // Profile in (r, z), walked so that the material's outside is on the right.
        let rings =
            [(radius, -half_height), (radius, half_height), (inner, half_height), (inner, floor_z)];
        let mut vertices = Vec::with_capacity(4 * n as usize + 2);
        for (r, z) in rings {
            for i in 0..n {
                let (s, c) = (std::f32::consts::TAU * i as f32 / n as f32).sin_cos();
                vertices.push([r * c, r * s, z]);
            }
        }
        let floor_centre = 4 * n;
        let bottom_centre = floor_centre + 1;
        vertices.push([0.0, 0.0, floor_z]);
        vertices.push([0.0, 0.0, -half_height]);
        let mut triangles = Vec::with_capacity(8 * n as usize);
        for i in 0..n {
            let j = (i + 1) % n;
            for ring in 0..3 {
                let (a, b) = (ring * n, (ring + 1) * n);
                triangles.push([a + i, a + j, b + j]);
                triangles.push([a + i, b + j, b + i]);
            }
            triangles.push([3 * n + i, 3 * n + j, floor_centre]);
            triangles.push([bottom_centre, j, i]);
        }
        Self { vertices, triangles }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const VOLUME_TOLERANCE: f32 = 1e-6;

    #[test]
    fn simplification_keeps_the_surface_within_its_error() {
        use rapier3d::parry::query::PointQuery;
        use rapier3d::parry::shape::TriMesh;
        let dense = ObjectMesh::cylinder(0.03, 0.05, 256);
        let max_error = 3e-4;
        let coarse = dense.simplified(max_error);
        coarse.validate().unwrap();
        // A 256-gon within 0.3 mm needs no more than ~24 sides.
        assert!(coarse.triangles.len() * 4 < dense.triangles.len(), "{}", coarse.triangles.len());
        assert!((coarse.volume() - dense.volume()).abs() < 0.02 * dense.volume());
        let surface = TriMesh::new(coarse.parry_vertices(), coarse.triangles.clone()).unwrap();
        let worst = dense
            .parry_vertices()
            .iter()
            .map(|&p| (surface.project_local_point(p, false).point - p).length())
            .fold(0.0f32, f32::max);
        // meshoptimizer's error is a quadric estimate, not a distance bound: measured 0.65 mm
        // here for 0.3 mm.
        assert!(worst <= 3.0 * max_error, "a vertex is {worst} m off the simplified surface");
    }

    #[test]
    fn cuboid_volume_and_mass() {
        let mesh = ObjectMesh::cuboid([0.02, 0.03, 0.05]);
        mesh.validate().unwrap();
        let expected = 0.04 * 0.06 * 0.1;
        assert!((mesh.volume() - expected).abs() < VOLUME_TOLERANCE);
        let props = mesh.mass_properties(1000.0);
        assert!((props.mass() - 1000.0 * expected).abs() < 1e-3);
        let scaled = mesh.mass_properties_with_mass(0.1);
        assert!((scaled.mass() - 0.1).abs() < 1e-5);
    }

    #[test]
    fn cylinder_volume_approaches_pi_r2_h() {
        let mesh = ObjectMesh::cylinder(0.03, 0.05, 64);
        mesh.validate().unwrap();
        let exact = std::f32::consts::PI * 0.03 * 0.03 * 0.1;
        // A 64-gon inscribed in the circle loses (1 - sin(2pi/64)/(2pi/64)) of the area.
        assert!((mesh.volume() - exact).abs() / exact < 2e-3);
    }

    #[test]
    fn cup_volume_is_the_shell() {
        let (r, h, wall, floor) = (0.04f32, 0.05f32, 0.004f32, 0.006f32);
        let mesh = ObjectMesh::cup(r, h, wall, floor, 256);
        mesh.validate().unwrap();
        let pi = std::f32::consts::PI;
        let shell = pi * r * r * 2.0 * h - pi * (r - wall) * (r - wall) * (2.0 * h - floor);
        assert!((mesh.volume() - shell).abs() / shell < 2e-3, "{} vs {shell}", mesh.volume());
    }

    #[test]
    fn bad_meshes_are_rejected() {
        let mut mesh = ObjectMesh::cuboid([0.01; 3]);
        mesh.triangles[3] = [0, 1, 99];
        assert!(matches!(mesh.validate(), Err(SimError::InvalidMesh(_))));
        let mut flat = ObjectMesh::cuboid([0.01; 3]);
        for v in &mut flat.vertices {
            v[2] = 0.0;
        }
        assert!(matches!(flat.validate(), Err(SimError::InvalidMesh(_))));
        let mut nan = ObjectMesh::cuboid([0.01; 3]);
        nan.vertices[0][1] = f32::NAN;
        assert!(matches!(nan.validate(), Err(SimError::InvalidMesh(_))));
    }
}
