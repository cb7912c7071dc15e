//! An inside test independent of the winding number: cast rays from the point in several random
//! directions, count the surface crossings of each (parry's BVH and ray-triangle test), and call
//! the point inside when most rays cross an odd number of times.
//!
//! It exists to check [`super::MeshSdf`]'s sign: on a closed mesh every ray agrees, on a mesh
//! with a small hole only the rays through the hole are wrong, and the majority vote outvotes
//! them. It is slower than the winding number and not smooth, so it is a check, not the sign.

use parry3d::math::Vector;
use parry3d::query::{Ray, RayCast};
use parry3d::shape::TriMesh as ParryMesh;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::{MeshError, TriMesh};

/// Crossings closer than this fraction of the mesh diagonal along a ray are one crossing (a ray
/// through a shared edge or vertex hits every triangle around it).
const SAME_CROSSING_RELATIVE: f32 = 1e-6;

/// Ray-parity inside test of one mesh with fixed ray directions.
pub struct RayParity {
    mesh: ParryMesh,
    directions: Vec<Vector>,
    same_crossing: f32,
}

impl RayParity {
    /// Prepares the test with `rays` directions (an odd number avoids ties) drawn from `seed`.
    pub fn new(mesh: &TriMesh, rays: usize, seed: u64) -> Result<Self, MeshError> {
        mesh.validate("mesh")?;
        let vertices = mesh.vertices.iter().map(|v| Vector::new(v[0], v[1], v[2])).collect();
        let parry = ParryMesh::new(vertices, mesh.triangles.clone())
            .map_err(|_| MeshError::Empty { path: "mesh".into() })?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let directions = (0..rays.max(1))
            .map(|_| {
                loop {
                    let v = Vector::new(
                        StandardNormal.sample(&mut rng),
                        StandardNormal.sample(&mut rng),
                        StandardNormal.sample(&mut rng),
                    );
                    if v.length() > 1e-3 {
                        break v.normalize();
                    }
                }
            })
            .collect();
        Ok(RayParity {
            mesh: parry,
            directions,
            same_crossing: SAME_CROSSING_RELATIVE * mesh.diagonal(),
        })
    }

    /// Number of distinct surface crossings of the ray from `origin` along `dir`.
    pub fn crossings(&self, origin: [f32; 3], dir: Vector) -> usize {
        let ray = Ray::new(Vector::new(origin[0], origin[1], origin[2]), dir);
        let mut hits: Vec<f32> = self
            .mesh
            .bvh()
            .leaves(|node| node.cast_ray(&ray, f32::MAX) < f32::MAX)
            .filter_map(|leaf| self.mesh.triangle(leaf).cast_local_ray(&ray, f32::MAX, false))
            .collect();
        hits.sort_unstable_by(f32::total_cmp);
        let mut count = 0;
        let mut last = f32::NEG_INFINITY;
        for t in hits {
            if t - last > self.same_crossing {
                count += 1;
            }
            last = t;
        }
        count
    }

    /// Whether most rays from `p` cross the surface an odd number of times.
    pub fn is_inside(&self, p: [f32; 3]) -> bool {
        let odd = self.directions.iter().filter(|&&d| self.crossings(p, d) % 2 == 1).count();
        2 * odd > self.directions.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parity_tells_inside_from_outside() {
        let m = TriMesh::cuboid([0.0; 3], [0.5, 0.3, 0.2]);
        let t = RayParity::new(&m, 5, 7).unwrap();
        assert!(t.is_inside([0.1, 0.1, 0.1]));
        assert!(t.is_inside([-0.49, 0.0, 0.0]));
        assert!(!t.is_inside([0.6, 0.0, 0.0]));
        assert!(!t.is_inside([0.0, 0.0, -0.25]));
        assert_eq!(t.crossings([-1.0, 0.01, 0.02], Vector::X), 2);
    }
}
