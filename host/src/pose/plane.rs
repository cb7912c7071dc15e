//! The table plane of a scene cloud by RANSAC (seeded), oriented towards the camera.

use nalgebra::Vector3;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A plane `n . p + d = 0` with unit `n` pointing towards the camera (the camera centre, the
/// origin of the camera frame, has positive signed distance).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    /// Unit normal (towards the camera side: "up" for a table).
    pub normal: Vector3<f32>,
    /// Offset.
    pub offset: f32,
}

impl Plane {
    /// Signed distance of `p` (positive on the camera's side).
    pub fn distance(&self, p: &Vector3<f32>) -> f32 {
        self.normal.dot(p) + self.offset
    }
}

/// RANSAC settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RansacOptions {
    /// Hypotheses drawn.
    pub iterations: usize,
    /// Inlier distance (metres).
    pub threshold: f32,
    /// Smallest share of the points that must be inliers for a table.
    pub min_inlier_share: f32,
    /// Largest angle between the plane normal and the camera's up (-y) for a table (degrees).
    pub max_tilt_deg: f32,
    /// Seed.
    pub seed: u64,
}

impl Default for RansacOptions {
    fn default() -> Self {
        Self {
            iterations: 300,
            threshold: 0.004,
            min_inlier_share: 0.2,
            max_tilt_deg: 80.0,
            seed: 0,
        }
    }
}

/// The table found in a cloud: its plane and which points are on it.
#[derive(Debug, Clone, PartialEq)]
pub struct TableFit {
    /// The plane (least-squares refit on the inliers).
    pub plane: Plane,
    /// For each point, whether it lies on the table.
    pub inlier: Vec<bool>,
    /// Number of inliers.
    pub inliers: usize,
}

/// How far above the table plane a point must be to count as the object's (m): the depth
/// noise of the table's own points near the object.
pub const ABOVE_TABLE_M: f32 = 0.004;

impl TableFit {
    /// The object's points: of `points` (the cloud the fit was made on), those that are not on
    /// the table and lie more than [`ABOVE_TABLE_M`] above it, then of those the largest
    /// connected cluster ([`largest_cluster`] at [`CLUSTER_LINK_M`]), which drops the table's
    /// stray edge and noise points (measured in the demo scene: 527 points above the plane, of
    /// which the scattered ones made a 0.18 m mug look 2.08 m wide to the pose search).
    pub fn points_above(&self, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
        let above: Vec<[f32; 3]> = points
            .iter()
            .zip(&self.inlier)
            .filter(|(p, inl)| {
                !**inl && self.plane.distance(&Vector3::new(p[0], p[1], p[2])) > ABOVE_TABLE_M
            })
            .map(|(p, _)| *p)
            .collect();
        largest_cluster(&above, CLUSTER_LINK_M)
    }
}

/// Link distance of the object cluster (m): points in touching cells of this size are
/// connected. 15 mm joins a subsampled object view (~5-10 mm spacing) and keeps objects a few
/// centimetres apart separate.
pub const CLUSTER_LINK_M: f32 = 0.015;

/// The largest connected cluster of `points`: points are binned in cubic cells of side `link`
/// and cells that touch (26-neighbourhood) are connected. Ties go to the cluster met first; the
/// order of the points is kept.
pub fn largest_cluster(points: &[[f32; 3]], link: f32) -> Vec<[f32; 3]> {
    use std::collections::HashMap;
    if points.is_empty() || link.is_nan() || link <= 0.0 {
        return points.to_vec();
    }
    let cell = |p: &[f32; 3]| p.map(|c| (c / link).floor() as i64);
    let mut index: HashMap<[i64; 3], usize> = HashMap::new();
    let cells: Vec<usize> = points
        .iter()
        .map(|p| {
            let n = index.len();
            *index.entry(cell(p)).or_insert(n)
        })
        .collect();
    // Union-find over the occupied cells.
    let mut parent: Vec<usize> = (0..index.len()).collect();
    fn root(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    let occupied: Vec<([i64; 3], usize)> = index.iter().map(|(k, v)| (*k, *v)).collect();
    for (key, id) in &occupied {
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    let nb = [key[0] + dx, key[1] + dy, key[2] + dz];
                    if let Some(&other) = index.get(&nb) {
                        let (a, b) = (root(&mut parent, *id), root(&mut parent, other));
                        if a != b {
                            parent[a.max(b)] = a.min(b);
                        }
                    }
                }
            }
        }
    }
    let mut size = vec![0usize; parent.len()];
    let roots: Vec<usize> = cells.iter().map(|&c| root(&mut parent, c)).collect();
    for &r in &roots {
        size[r] += 1;
    }
    let best = roots.iter().copied().max_by_key(|&r| (size[r], std::cmp::Reverse(r)));
    points.iter().zip(&roots).filter(|(_, r)| Some(**r) == best).map(|(p, _)| *p).collect()
}

/// Finds the dominant plane of `points` (camera frame) that looks like a table: enough inliers
/// and a normal within `max_tilt_deg` of the camera's up. `None` when there is none.
pub fn find_table(points: &[[f32; 3]], opts: &RansacOptions) -> Option<TableFit> {
    let n = points.len();
    if n < 3 {
        return None;
    }
    let pts: Vec<Vector3<f32>> = points.iter().map(|p| Vector3::new(p[0], p[1], p[2])).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    // Score on a subsample for speed; final inliers on all points.
    let sub: Vec<usize> = if n > 4000 {
        (0..4000).map(|_| rng.random_range(0..n)).collect()
    } else {
        (0..n).collect()
    };
    let cos_tilt = opts.max_tilt_deg.to_radians().cos();
    let camera_up = Vector3::new(0.0, -1.0, 0.0);
    let mut best: Option<(usize, Plane)> = None;
    for _ in 0..opts.iterations {
        let (a, b, c) = (rng.random_range(0..n), rng.random_range(0..n), rng.random_range(0..n));
        let nrm = (pts[b] - pts[a]).cross(&(pts[c] - pts[a]));
        let len = nrm.norm();
        if len.is_nan() || len <= 1e-9 {
            continue;
        }
        let mut normal = nrm / len;
        let mut offset = -normal.dot(&pts[a]);
        if offset < 0.0 {
            normal = -normal;
            offset = -offset;
        }
        if normal.dot(&camera_up) < cos_tilt {
            continue;
        }
        let plane = Plane { normal, offset };
        let count = sub.iter().filter(|&&i| plane.distance(&pts[i]).abs() < opts.threshold).count();
        if best.is_none_or(|(c0, _)| count > c0) {
            best = Some((count, plane));
        }
    }
    let (count, plane) = best?;
    if (count as f32) < opts.min_inlier_share * sub.len() as f32 {
        return None;
    }
    // Least-squares refit on the inliers (smallest eigenvector of their covariance).
    let inl: Vec<&Vector3<f32>> =
        pts.iter().filter(|p| plane.distance(p).abs() < opts.threshold).collect();
    let c = inl.iter().fold(Vector3::zeros(), |a, p| a + **p) / inl.len().max(1) as f32;
    let mut cov = nalgebra::Matrix3::<f32>::zeros();
    for p in &inl {
        let d = **p - c;
        cov += d * d.transpose();
    }
    let eig = cov.symmetric_eigen();
    let k = eig.eigenvalues.imin();
    let mut normal: Vector3<f32> = eig.eigenvectors.column(k).into_owned();
    if normal.dot(&plane.normal) < 0.0 {
        normal = -normal;
    }
    let refit = Plane { normal, offset: -normal.dot(&c) };
    let refit = if refit.offset < 0.0 { plane } else { refit };
    let inlier: Vec<bool> = pts.iter().map(|p| refit.distance(p).abs() < opts.threshold).collect();
    let inliers = inlier.iter().filter(|b| **b).count();
    Some(TableFit { plane: refit, inlier, inliers })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_a_tilted_table_under_a_box_and_none_without() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        // Table: y = 0.2 + 0.3 z (camera y down), seen from above.
        let mut pts = Vec::new();
        for _ in 0..3000 {
            let x: f32 = rng.random_range(-0.3..0.3);
            let z: f32 = rng.random_range(0.5..1.0);
            pts.push([x, 0.2 - 0.3 * (z - 0.75), z]);
        }
        for _ in 0..1000 {
            pts.push([rng.random_range(-0.05..0.05), rng.random_range(0.0..0.15), 0.75]);
        }
        let fit = find_table(&pts, &RansacOptions::default()).unwrap();
        assert!(fit.inliers >= 2900 && fit.inliers < 3300, "{}", fit.inliers);
        assert!(fit.plane.normal.y < -0.9, "normal points up (camera -y)");
        let only_box: Vec<[f32; 3]> = pts[3000..].to_vec();
        let r = find_table(&only_box, &RansacOptions::default());
        assert!(r.is_none_or(|f| f.plane.normal.y.abs() < 0.9));
    }

    #[test]
    fn largest_cluster_drops_scattered_points() {
        let mut points = Vec::new();
        for i in 0..10 {
            for j in 0..10 {
                points.push([0.005 * i as f32, 0.005 * j as f32, 0.5]);
            }
        }
        let object = points.clone();
        for k in 0..20 {
            points.push([1.0 + 0.1 * k as f32, -0.5, 1.5]);
        }
        assert_eq!(largest_cluster(&points, CLUSTER_LINK_M), object);
        assert!(largest_cluster(&[], CLUSTER_LINK_M).is_empty());
    }
}
