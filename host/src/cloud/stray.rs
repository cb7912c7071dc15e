//! Stray points of an object's cloud: flying pixels and other isolated returns.
//!
//! A stereo depth camera's pixels on a silhouette mix the object and what lies behind it, and
//! some of them keep a depth between the two: a sparse sheet of points hanging off the object
//! along the view rays (render::noise's `flying_pixels`). They join the object's cluster (they
//! touch its edge) and pull the pose fit and the size estimate. A point of a surface has its
//! neighbours at the cloud's sampling pitch; a flying point's neighbours are spread along the
//! rays, tens of pitches away. So, as PCL's statistical outlier removal does, each point's mean
//! distance to its [`NEIGHBOURS`] nearest is compared with the cloud's own: a point more than
//! [`FACTOR`] times the median of those means goes. The median, not the mean and deviation,
//! so that the threshold is the surface's pitch whatever share of the points stray.

use kiddo::{ImmutableKdTree, SquaredEuclidean};

/// Neighbours of a point whose mean distance measures its isolation.
pub const NEIGHBOURS: usize = 8;
/// A point whose neighbours are farther than this many times the cloud's median is stray.
/// Measured (docs/MEASUREMENTS.md, issue 6, "Flying pixels"): 3 also dropped 5-25 points of
/// clean noisy views and moved the demo's poses; 5 drops about one there and still the
/// flying ones.
pub const FACTOR: f32 = 5.0;

/// The points of `points` that are not stray, in their order, and how many were dropped.
/// Clouds of at most [`NEIGHBOURS`] points, or without a finite positive median spacing (all
/// points in one place), are returned whole.
pub fn drop_stray_points(points: &[[f32; 3]]) -> (Vec<[f32; 3]>, usize) {
    if points.len() <= NEIGHBOURS {
        return (points.to_vec(), 0);
    }
    let Ok(tree) = ImmutableKdTree::<f32, 3>::new_from_slice(points) else {
        return (points.to_vec(), 0);
    };
    let k = std::num::NonZeroUsize::new(NEIGHBOURS + 1).unwrap_or(std::num::NonZeroUsize::MIN);
    // The nearest is the point itself (distance 0): the mean is over the other NEIGHBOURS.
    let spread: Vec<f32> = points
        .iter()
        .map(|p| {
            let found = tree.query(p).nearest_n::<SquaredEuclidean<f32>>(k).execute();
            found.iter().map(|n| n.distance.sqrt()).sum::<f32>() / NEIGHBOURS as f32
        })
        .collect();
    let median = median_of(spread.clone());
    if !(median.is_finite() && median > 0.0) {
        return (points.to_vec(), 0);
    }
    let limit = FACTOR * median;
    let kept: Vec<[f32; 3]> =
        points.iter().zip(&spread).filter(|(_, s)| **s <= limit).map(|(p, _)| *p).collect();
    let dropped = points.len() - kept.len();
    (kept, dropped)
}

/// The element at the middle of `v` in order (the upper of the two middles of an even count),
/// NaN for an empty `v`.
pub(crate) fn median_of(mut v: Vec<f32>) -> f32 {
    let mid = v.len() / 2;
    if v.is_empty() {
        return f32::NAN;
    }
    *v.select_nth_unstable_by(mid, f32::total_cmp).1
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A 60 x 60 grid of 2 mm pitch on z = 0.8 m, jittered by 0.2 mm.
    fn surface(rng: &mut ChaCha8Rng) -> Vec<[f32; 3]> {
        let mut pts = Vec::new();
        for i in 0..60 {
            for j in 0..60 {
                let jitter = |rng: &mut ChaCha8Rng| (rng.random::<f32>() - 0.5) * 4e-4;
                pts.push([
                    i as f32 * 0.002 + jitter(rng),
                    j as f32 * 0.002 + jitter(rng),
                    0.8 + jitter(rng),
                ]);
            }
        }
        pts
    }

    #[test]
    fn flying_points_off_a_silhouette_go_and_the_surface_stays() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut pts = surface(&mut rng);
        let n_surface = pts.len();
        // A third of the edge x = 0.118's pixels fly along their rays (from the origin) up to
        // 0.2 m behind it, as far as a table behind a mug.
        let mut flying = 0;
        for j in 0..60 {
            if rng.random::<f32>() < 0.33 {
                let edge = [0.118f32, j as f32 * 0.002, 0.8];
                let t = 1.0 + 0.01 + rng.random::<f32>() * 0.24;
                pts.push(edge.map(|c| c * t));
                flying += 1;
            }
        }
        let (kept, dropped) = drop_stray_points(&pts);
        let surface_kept = kept.iter().filter(|p| (p[2] - 0.8).abs() < 1e-3).count();
        assert_eq!(surface_kept, n_surface, "every surface point stays");
        // Those within a few pitches of the edge may stay (they are within millimetres).
        let far_kept = kept.iter().filter(|p| p[2] > 0.8 + 0.02).count();
        assert_eq!(far_kept, 0, "no point 2 cm or more off the surface stays");
        assert!(dropped >= flying * 8 / 10, "{dropped} of {flying} flying points dropped");
    }

    #[test]
    fn a_clean_surface_and_tiny_clouds_are_kept_whole() {
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let pts = surface(&mut rng);
        assert_eq!(drop_stray_points(&pts), (pts.clone(), 0));
        let few = vec![[0.0, 0.0, 1.0], [5.0, 0.0, 1.0], [0.0, 9.0, 1.0]];
        assert_eq!(drop_stray_points(&few), (few.clone(), 0));
        let same = vec![[0.1, 0.2, 0.9]; 20];
        assert_eq!(drop_stray_points(&same), (same.clone(), 0));
    }
}
