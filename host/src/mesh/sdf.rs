//! [`MeshSdf`]: the signed distance of an arbitrary triangle mesh, possibly slightly open.
//!
//! - Distance: the closest point on the mesh from parry's BVH (`TriMesh` built without
//!   pseudo-normals, so parry answers the unsigned distance only).
//! - Sign: the fast generalised winding number ([`super::winding`]): inside where w >= 1/2. It
//!   stays right next to small holes, where pseudo-normal signs (parry's `ORIENTED` flag) and ray
//!   parity fail, and it does not need an edge-manifold mesh.
//! - Gradient: the unit vector from the closest point to the query, times the sign; on the
//!   surface itself (distance below [`ON_SURFACE`]) the normal of the closest triangle.
//!
//! The result is an exact distance (|grad| = 1) wherever the sign is right. Its sign follows the
//! mesh's orientation: an inside-out mesh gives an inside-out field (see [`super::MeshReport`]).

use parry3d::math::Vector;
use parry3d::query::PointQuery;
use parry3d::shape::TriMesh as ParryMesh;
use transgrasp_onboard::sdf::{Sdf, Vec3};

use super::winding::WindingNumber;
use super::{MeshError, TriMesh};

/// Below this distance (metres or shape units) a query is on the surface, and the gradient is the
/// closest triangle's normal.
pub const ON_SURFACE: f32 = 1e-7;

/// Signed distance of a triangle mesh.
pub struct MeshSdf {
    mesh: ParryMesh,
    winding: WindingNumber,
    normals: Vec<[f32; 3]>,
}

impl std::fmt::Debug for MeshSdf {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MeshSdf").field("triangles", &self.normals.len()).finish()
    }
}

impl MeshSdf {
    /// Builds the distance and winding-number hierarchies of `mesh`.
    pub fn new(mesh: &TriMesh) -> Result<Self, MeshError> {
        mesh.validate("mesh")?;
        if mesh.area() <= 0.0 {
            return Err(MeshError::ZeroArea {
                path: "mesh".into(),
                triangles: mesh.triangles.len(),
            });
        }
        let vertices = mesh.vertices.iter().map(|v| Vector::new(v[0], v[1], v[2])).collect();
        let parry = ParryMesh::new(vertices, mesh.triangles.clone())
            .map_err(|_| MeshError::Empty { path: "mesh".into() })?;
        Ok(MeshSdf {
            mesh: parry,
            winding: WindingNumber::new(mesh),
            normals: mesh.triangle_normals(),
        })
    }

    /// The closest point on the surface and the index of its triangle.
    pub fn closest_point(&self, p: [f32; 3]) -> ([f32; 3], u32) {
        let (proj, _) =
            self.mesh.project_local_point_and_get_feature(Vector::new(p[0], p[1], p[2]));
        (proj.point.to_array(), proj.subshape)
    }

    /// The generalised winding number at `p` (about 1 inside, 0 outside).
    pub fn winding_number(&self, p: [f32; 3]) -> f32 {
        self.winding.at(p)
    }

    /// Whether `p` is inside (winding number at least 1/2).
    pub fn is_inside(&self, p: [f32; 3]) -> bool {
        self.winding.at(p) >= 0.5
    }

    /// The underlying parry mesh (for ray casts).
    pub fn parry_mesh(&self) -> &ParryMesh {
        &self.mesh
    }

    fn signed(&self, p: [f32; 3]) -> (f32, [f32; 3], [f32; 3]) {
        let (c, tri) = self.closest_point(p);
        let d = super::sub(p, c);
        let dist = super::norm(d);
        let sign = if self.is_inside(p) { -1.0 } else { 1.0 };
        let grad = if dist > ON_SURFACE {
            super::scale(d, sign / dist)
        } else {
            self.normals.get(tri as usize).copied().unwrap_or([0.0, 0.0, 1.0])
        };
        (sign * dist, grad, c)
    }
}

impl Sdf for MeshSdf {
    fn distance(&self, p: &Vec3) -> f32 {
        self.signed([p.x, p.y, p.z]).0
    }

    fn distance_gradient(&self, p: &Vec3) -> (f32, Vec3) {
        let (d, g, _) = self.signed([p.x, p.y, p.z]);
        (d, Vec3::new(g[0], g[1], g[2]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::inside_ray_parity::RayParity;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use transgrasp_onboard::sdf::Sphere;

    /// Distance error of a 64x128 UV sphere against the true sphere (chord sag of the facets).
    const SPHERE_FACET_ERROR: f32 = 2e-3;
    /// Unit-gradient tolerance.
    const UNIT_TOLERANCE: f32 = 1e-4;

    #[test]
    fn box_distances_are_exact() {
        let m = TriMesh::cuboid([0.0; 3], [0.5, 0.3, 0.2]);
        let s = MeshSdf::new(&m).unwrap();
        let cases = [
            ([0.0, 0.0, 0.0], -0.2),
            ([1.0, 0.0, 0.0], 0.5),
            ([0.0, 0.0, 0.25], 0.05),
            ([0.45, 0.0, 0.0], -0.05),
        ];
        for (p, expected) in cases {
            let d = s.distance(&Vec3::new(p[0], p[1], p[2]));
            assert!((d - expected).abs() < 1e-6, "{p:?}: {d} vs {expected}");
        }
        let (_, g) = s.distance_gradient(&Vec3::new(0.45, 0.0, 0.0));
        assert!((g - Vec3::x()).norm() < UNIT_TOLERANCE, "inside gradient points out: {g:?}");
    }

    #[test]
    fn sphere_mesh_matches_the_analytic_sphere_and_is_eikonal() {
        let m = TriMesh::uv_sphere([0.0; 3], 0.5, 64, 128);
        let s = MeshSdf::new(&m).unwrap();
        let exact = Sphere { center: Vec3::zeros(), radius: 0.5 };
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..500 {
            let p = Vec3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            );
            let (d, g) = s.distance_gradient(&p);
            assert!((d - exact.distance(&p)).abs() < SPHERE_FACET_ERROR, "{p:?}");
            assert!((g.norm() - 1.0).abs() < UNIT_TOLERANCE);
        }
    }

    #[test]
    fn sign_agrees_with_ray_parity_on_an_open_mesh() {
        let mut m = TriMesh::uv_sphere([0.0; 3], 0.5, 32, 64);
        m.triangles.drain(0..4); // a small hole at the pole
        let s = MeshSdf::new(&m).unwrap();
        let parity = RayParity::new(&m, 7, 11).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let n = 2000;
        let agree = (0..n)
            .filter(|_| {
                let p = [0, 1, 2].map(|_| rng.random_range(-0.6f32..0.6));
                s.is_inside(p) == parity.is_inside(p)
            })
            .count();
        assert!(agree as f64 >= 0.99 * n as f64, "{agree}/{n}");
    }

    #[test]
    fn zero_area_and_empty_meshes_are_errors() {
        assert!(MeshSdf::new(&TriMesh::default()).is_err());
        let line = TriMesh::new(vec![[0.0; 3], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], vec![[0, 1, 2]]);
        assert!(matches!(MeshSdf::new(&line), Err(MeshError::ZeroArea { .. })));
    }
}
