//! The fast generalised winding number of a triangle mesh (Barill, Dickson, Schmidt, Levin and
//! Jacobson, "Fast Winding Numbers for Soups and Clouds", SIGGRAPH 2018).
//!
//! The winding number w(q) = (1 / 4 pi) sum over triangles of the solid angle they subtend at q
//! is 1 inside a closed outward mesh, 0 outside, and degrades gracefully where the mesh has small
//! holes (it varies smoothly across a hole instead of flipping), which is why it, and not ray
//! parity, gives the sign of [`super::MeshSdf`]. Exact evaluation is linear in the triangles;
//! here a bounding-volume tree stores per node the area-weighted normal sum (the dipole) and
//! the area-weighted centroid, and a node farther than `beta` times its radius is replaced by its
//! dipole term (the paper's first-order expansion), so a query costs about O(log n).

use super::{TriMesh, add, cross, dot, norm, scale, sub};

/// Default far-field ratio: a node is approximated when the query is farther than this many
/// node radii from its centroid (the paper's accuracy parameter, 2 there).
pub const DEFAULT_BETA: f32 = 2.0;

/// Triangles per leaf.
const LEAF_SIZE: usize = 8;

const INV_4PI: f32 = 1.0 / (4.0 * std::f32::consts::PI);

#[derive(Debug, Clone, Copy)]
struct Node {
    /// Area-weighted centroid of the node's triangles.
    center: [f32; 3],
    /// Sum of the area vectors (area times unit normal).
    area_normal: [f32; 3],
    /// Largest distance from `center` to a corner of the node's triangles.
    radius: f32,
    /// First triangle (leaves) or index of the right child (inner nodes; the left child is the
    /// next node).
    first_or_right: u32,
    /// Number of triangles for a leaf, 0 for an inner node.
    count: u32,
}

/// A hierarchy answering winding-number queries of one mesh.
#[derive(Debug, Clone)]
pub struct WindingNumber {
    nodes: Vec<Node>,
    /// Triangle corners, reordered so every leaf's triangles are contiguous.
    triangles: Vec<[[f32; 3]; 3]>,
    beta: f32,
}

impl WindingNumber {
    /// Builds the hierarchy with [`DEFAULT_BETA`]. The mesh's indices must be valid.
    pub fn new(mesh: &TriMesh) -> Self {
        Self::with_beta(mesh, DEFAULT_BETA)
    }

    /// Builds the hierarchy with a far-field ratio `beta` (larger is more exact and slower;
    /// `f32::INFINITY` evaluates every triangle exactly).
    pub fn with_beta(mesh: &TriMesh, beta: f32) -> Self {
        let tris: Vec<[[f32; 3]; 3]> = (0..mesh.triangles.len()).map(|t| mesh.corners(t)).collect();
        let centroids: Vec<[f32; 3]> =
            tris.iter().map(|t| scale(add(add(t[0], t[1]), t[2]), 1.0 / 3.0)).collect();
        let mut order: Vec<u32> = (0..tris.len() as u32).collect();
        let mut nodes = Vec::with_capacity(2 * tris.len() / LEAF_SIZE + 1);
        if !tris.is_empty() {
            build(&tris, &centroids, &mut order, 0, &mut nodes);
        }
        let triangles = order.iter().map(|&i| tris[i as usize]).collect();
        WindingNumber { nodes, triangles, beta }
    }

    /// The winding number at `q`: about 1 inside, 0 outside an outward-oriented closed mesh.
    pub fn at(&self, q: [f32; 3]) -> f32 {
        if self.nodes.is_empty() {
            return 0.0;
        }
        let beta2 = self.beta * self.beta;
        let mut w = 0.0f32;
        let mut stack: [u32; 64] = [0; 64];
        let mut top = 1usize;
        while top > 0 {
            top -= 1;
            let index = stack[top];
            let node = &self.nodes[index as usize];
            let d = sub(node.center, q);
            let dist2 = dot(d, d);
            if dist2 > beta2 * node.radius * node.radius {
                // Far field: the node as one dipole at its centroid.
                let dist = dist2.sqrt();
                w += dot(node.area_normal, d) * INV_4PI / (dist2 * dist);
            } else if node.count > 0 {
                let first = node.first_or_right as usize;
                for t in &self.triangles[first..first + node.count as usize] {
                    w += solid_angle(t, q) * INV_4PI;
                }
            } else if top + 2 <= stack.len() {
                stack[top] = node.first_or_right;
                // The left child follows its parent in the array.
                stack[top + 1] = index + 1;
                top += 2;
            }
        }
        w
    }
}

/// Signed solid angle of triangle `t` seen from `q` (Van Oosterom and Strackee 1983): positive
/// when `q` is on the side the triangle's right-hand normal points away from.
#[inline]
pub fn solid_angle(t: &[[f32; 3]; 3], q: [f32; 3]) -> f32 {
    let a = sub(t[0], q);
    let b = sub(t[1], q);
    let c = sub(t[2], q);
    let (la, lb, lc) = (norm(a), norm(b), norm(c));
    let det = dot(a, cross(b, c));
    let den = la * lb * lc + dot(a, b) * lc + dot(b, c) * la + dot(c, a) * lb;
    2.0 * det.atan2(den)
}

fn build(
    tris: &[[[f32; 3]; 3]],
    centroids: &[[f32; 3]],
    order: &mut [u32],
    offset: usize,
    nodes: &mut Vec<Node>,
) -> u32 {
    let index = nodes.len() as u32;
    // Dipole data of this node.
    let mut area_sum = 0.0f32;
    let mut area_normal = [0.0f32; 3];
    let mut weighted = [0.0f32; 3];
    let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    for &i in order.iter() {
        let t = &tris[i as usize];
        let an = scale(cross(sub(t[1], t[0]), sub(t[2], t[0])), 0.5);
        let a = norm(an);
        area_sum += a;
        area_normal = add(area_normal, an);
        weighted = add(weighted, scale(centroids[i as usize], a));
        let c = centroids[i as usize];
        for k in 0..3 {
            lo[k] = lo[k].min(c[k]);
            hi[k] = hi[k].max(c[k]);
        }
    }
    let center =
        if area_sum > 0.0 { scale(weighted, 1.0 / area_sum) } else { scale(add(lo, hi), 0.5) };
    let radius = order
        .iter()
        .flat_map(|&i| tris[i as usize].iter())
        .map(|&p| norm(sub(p, center)))
        .fold(0.0f32, f32::max);
    nodes.push(Node {
        center,
        area_normal,
        radius,
        first_or_right: offset as u32,
        count: order.len() as u32,
    });
    if order.len() <= LEAF_SIZE {
        return index;
    }
    // Split at the median centroid along the longest axis of the centroid box.
    let ext = sub(hi, lo);
    let axis = if ext[0] >= ext[1] && ext[0] >= ext[2] {
        0
    } else if ext[1] >= ext[2] {
        1
    } else {
        2
    };
    let mid = order.len() / 2;
    order.select_nth_unstable_by(mid, |&a, &b| {
        centroids[a as usize][axis].total_cmp(&centroids[b as usize][axis])
    });
    let (left, right) = order.split_at_mut(mid);
    build(tris, centroids, left, offset, nodes);
    let right_index = build(tris, centroids, right, offset + mid, nodes);
    let node = &mut nodes[index as usize];
    node.count = 0;
    node.first_or_right = right_index;
    index
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Winding-number error allowed of the far-field approximation at points away from the surface.
    const WINDING_TOLERANCE: f32 = 0.05;

    #[test]
    fn one_inside_zero_outside_of_closed_meshes() {
        let sphere = TriMesh::uv_sphere([0.1, 0.0, 0.0], 0.5, 24, 48);
        let exact = WindingNumber::with_beta(&sphere, f32::INFINITY);
        let fast = WindingNumber::new(&sphere);
        for (q, expected) in [
            ([0.1, 0.0, 0.0], 1.0),
            ([0.3, 0.2, -0.1], 1.0),
            ([1.0, 0.0, 0.0], 0.0),
            ([0.0, 3.0, 1.0], 0.0),
        ] {
            assert!((exact.at(q) - expected).abs() < 1e-3, "exact at {q:?}: {}", exact.at(q));
            assert!(
                (fast.at(q) - expected).abs() < WINDING_TOLERANCE,
                "fast at {q:?}: {}",
                fast.at(q)
            );
        }
        assert!(
            (WindingNumber::new(&sphere.flipped()).at([0.1, 0.0, 0.0]) + 1.0).abs()
                < WINDING_TOLERANCE
        );
    }

    #[test]
    fn a_small_hole_keeps_the_inside_inside() {
        let mut sphere = TriMesh::uv_sphere([0.0; 3], 1.0, 32, 64);
        // Remove a few triangles near the north pole: a hole about 5% of the radius wide.
        sphere.triangles.drain(0..6);
        let w = WindingNumber::new(&sphere);
        assert!(w.at([0.0, 0.0, 0.0]) > 0.9);
        assert!(w.at([0.0, 0.0, 0.9]) > 0.5);
        assert!(w.at([0.0, 0.0, 1.2]) < 0.5);
    }
}
