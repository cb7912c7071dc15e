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
    /// The table's own depth noise, per range bin ([`NOISE_BIN_M`] wide, by the point's
    /// distance from the camera): how far above the plane a point must lie there to count as
    /// the object's ([`TableFit::above_threshold`]).
    pub noise: Vec<f32>,
}

/// Width (m) of the range bins of [`TableFit::noise`].
pub const NOISE_BIN_M: f32 = 0.1;
/// How far below the plane (m) a point still counts as the table's noise.
const NOISE_BAND_M: f32 = 0.05;
/// Farthest range (m) whose points measure the noise: no depth camera sees a table beyond it,
/// and a stray point far along the plane must not size the bins (beyond it,
/// [`TableFit::above_threshold`] takes the last bin's figure).
const NOISE_MAX_RANGE_M: f32 = 20.0;
/// Fewest below-plane points for a bin to have its own noise figure (others take the nearest
/// bin's that has one).
const NOISE_MIN_POINTS: usize = 20;
/// The share of the table's noise a bin's threshold leaves above it (one-sided): the
/// threshold is the depth below the plane that this share of the bin's below-plane points
/// exceeds, mirrored.
const NOISE_TAIL: f32 = 0.005;

/// How far above the table plane a point must be to count as the object's (m): the depth
/// noise of the table's own points near the object.
pub const ABOVE_TABLE_M: f32 = 0.004;

impl TableFit {
    /// How far above the plane a point at `p` must lie to count as the object's: the table's
    /// measured noise at the point's range ([`TableFit::noise`]), at least [`ABOVE_TABLE_M`].
    pub fn above_threshold(&self, p: &Vector3<f32>) -> f32 {
        let bin = (p.norm() / NOISE_BIN_M) as usize;
        let t = self.noise.get(bin).or(self.noise.last()).copied().unwrap_or(ABOVE_TABLE_M);
        t.max(ABOVE_TABLE_M)
    }

    /// The object's points: of `points` (the cloud the fit was made on), those that are not on
    /// the table and lie more than [`TableFit::above_threshold`] above it (a depth camera's
    /// noise grows with the square of the range, so the far table's points scatter farther
    /// off the plane than the near table's: with RealSense noise, a fixed 4 mm left enough of
    /// them to chain into a cluster larger than the object, 2-5x its size), then of those the largest
    /// connected cluster ([`largest_cluster`] at [`CLUSTER_LINK_M`]), which drops the table's
    /// stray edge and noise points (measured in the demo scene: 527 points above the plane, of
    /// which the scattered ones made a 0.18 m mug look 2.08 m wide to the pose search).
    pub fn points_above(&self, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
        let above: Vec<[f32; 3]> = points
            .iter()
            .zip(&self.inlier)
            .filter(|(p, inl)| {
                let p = Vector3::new(p[0], p[1], p[2]);
                !**inl && self.plane.distance(&p) > self.above_threshold(&p)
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
    let noise = table_noise(&pts, &refit);
    Some(TableFit { plane: refit, inlier, inliers, noise })
}

/// The table's depth noise per range bin, from the points just below `plane`: nothing stands
/// under a table, so every point there is the table's own noise, and (the noise being
/// symmetric about the surface) as many of the table's points scatter as far above it. Each
/// bin's figure is the depth below the plane that [`NOISE_TAIL`] of its below-plane points
/// exceed; a bin with fewer than [`NOISE_MIN_POINTS`] takes the nearest bin's with enough.
fn table_noise(pts: &[Vector3<f32>], plane: &Plane) -> Vec<f32> {
    let mut bins: Vec<Vec<f32>> = Vec::new();
    for p in pts {
        let (d, range) = (plane.distance(p), p.norm());
        if !(d < 0.0 && d > -NOISE_BAND_M && range < NOISE_MAX_RANGE_M) {
            continue;
        }
        let bin = (range / NOISE_BIN_M) as usize;
        if bin >= bins.len() {
            bins.resize(bin + 1, Vec::new());
        }
        bins[bin].push(-d);
    }
    let own: Vec<Option<f32>> = bins
        .iter_mut()
        .map(|b| {
            (b.len() >= NOISE_MIN_POINTS).then(|| {
                b.sort_by(f32::total_cmp);
                let k = ((1.0 - NOISE_TAIL) * (b.len() - 1) as f32).round() as usize;
                b[k.min(b.len() - 1)]
            })
        })
        .collect();
    (0..own.len())
        .map(|i| {
            (0..own.len())
                .filter_map(|j| own[j].map(|t| (i.abs_diff(j), t)))
                .min_by(|a, b| a.0.cmp(&b.0).then(b.1.total_cmp(&a.1)))
                .map_or(ABOVE_TABLE_M, |(_, t)| t)
        })
        .collect()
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
    fn the_far_tables_noise_stays_on_the_table_and_the_object_is_kept() {
        use rand_distr::{Distribution, StandardNormal};
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        // A level table 1 m below the camera (y down), 0.4 to 1.4 m ahead, as densely seen as
        // the pipeline's subsampled clouds, with a stereo camera's depth noise along the ray,
        // sigma_z = 0.0026 z^2 (the D435 model of render::RealSenseNoise): across the plane
        // 1.1 mm near, 3.5 mm far.
        let noisy = |rng: &mut ChaCha8Rng, p: [f32; 3]| {
            let n: f32 = StandardNormal.sample(rng);
            p.map(|c| c * (1.0 + 0.0026 * p[2] * n))
        };
        let mut pts = Vec::new();
        for _ in 0..20_000 {
            let p = [rng.random_range(-0.3..0.3), 1.0, rng.random_range(0.4..1.4)];
            pts.push(noisy(&mut rng, p));
        }
        let table = pts.clone();
        // A 6 cm box standing on it 0.87-0.93 m ahead: its top and the face towards the camera
        // (that face from 5 mm above the table), 1200 points as the table's 20 000.
        let mut object = Vec::new();
        for _ in 0..600 {
            let (u, v) = (rng.random_range(-0.03..0.03), rng.random_range(0.0..0.055));
            object.push(noisy(&mut rng, [u, 0.94, 0.87 + v]));
            object.push(noisy(&mut rng, [u, 0.995 - v, 0.87]));
        }
        pts.extend_from_slice(&object);
        let fit = find_table(&pts, &RansacOptions::default()).unwrap();
        let at = |z: f32| fit.above_threshold(&Vector3::new(0.0, 1.0, z));
        assert!(at(0.5) < 0.0045, "near: {}", at(0.5));
        assert!(at(1.3) > 0.007, "far: {}", at(1.3));
        // A fixed threshold at the near table's figure would count far table points as the
        // object's; the measured one keeps the object's points and no table point.
        let lifted = |p: &[f32; 3], t: f32| fit.plane.distance(&Vector3::new(p[0], p[1], p[2])) > t;
        assert!(table.iter().filter(|p| lifted(p, ABOVE_TABLE_M)).count() > 100);
        let kept = fit.points_above(&pts);
        let inside = |p: &[f32; 3]| p[0].abs() < 0.04 && p[2] > 0.85 && p[2] < 0.95;
        assert!(kept.iter().all(inside), "{:?}", kept.iter().find(|p| !inside(p)));
        assert!(kept.len() > object.len() * 9 / 10, "{} of {}", kept.len(), object.len());
    }

    #[test]
    fn a_stray_point_far_along_the_table_does_not_size_the_noise_bins() {
        // The level plane y = 0.5 (camera y down), a millimetre of noise under it nearby and
        // one stray point just under it 3e7 m away (3e8 bins of 10 cm without the range cap).
        let plane = Plane { normal: Vector3::new(0.0, -1.0, 0.0), offset: 0.5 };
        let mut pts: Vec<Vector3<f32>> =
            (0..100).map(|i| Vector3::new(0.0, 0.5 + 1e-5 * i as f32, 0.8)).collect();
        pts.push(Vector3::new(0.0, 0.501, 3e7));
        let noise = table_noise(&pts, &plane);
        assert_eq!(noise.len(), 10, "{noise:?}");
        assert!((noise[9] - 0.99e-3).abs() < 2e-5, "{noise:?}");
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
