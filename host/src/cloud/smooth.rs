//! Range smoothing of an object's cloud along the view rays.
//!
//! A stereo camera's depth noise is along the rays and grows with the square of the range
//! (render::noise: 2.9 mm at 1 m, 12 mm at 2 m for the paper's camera), while its lateral
//! error stays a fraction of a pixel. So a point's neighbours by direction (the pixels around
//! it) see the same patch of surface at independent ranges, and the median of their ranges is
//! the patch's range: [`smooth_ranges`] moves each point along its ray to it, which keeps the
//! cloud's lateral sampling and its silhouettes and takes most of the axial noise out (the
//! median, not the mean, so that a neighbourhood straddling a depth edge, a handle before the
//! body, takes one side's range). What it buys: docs/MEASUREMENTS.md issue 6, "the camera's
//! distance and the range smoothing".

use kiddo::{ImmutableKdTree, SquaredEuclidean};

use super::stray::median_of;
/// Neighbours (by direction from the camera) whose ranges smooth a point's range (the point
/// itself is one more).
pub const SMOOTH_NEIGHBOURS: usize = 12;

/// Each point moved along its view ray (the camera at the origin) to the median range of its
/// [`SMOOTH_NEIGHBOURS`] nearest points by direction: a stereo camera's noise is along the
/// rays, so the median of a neighbourhood's ranges is the surface's range there. A cloud of
/// at most [`SMOOTH_NEIGHBOURS`] points, or with a point not in front of the camera (`z <= 0`:
/// not a camera-frame cloud), or whose noise is below [`MIN_NOISE_M`], is returned as it is.
pub fn smooth_ranges(points: &[[f32; 3]]) -> Vec<[f32; 3]> {
    smooth_ranges_with(points, true)
}

/// [`smooth_ranges`]; `probe`: whether a sample of the points estimates the noise first.
fn smooth_ranges_with(points: &[[f32; 3]], probe: bool) -> Vec<[f32; 3]> {
    if points.len() <= SMOOTH_NEIGHBOURS {
        return points.to_vec();
    }
    let dirs: Vec<[f32; 2]> = points
        .iter()
        .map(|p| if p[2] > 0.0 { [p[0] / p[2], p[1] / p[2]] } else { [f32::NAN; 2] })
        .collect();
    if dirs.iter().any(|d| !d[0].is_finite() || !d[1].is_finite()) {
        return points.to_vec();
    }
    let Ok(tree) = ImmutableKdTree::<f32, 2>::new_from_slice(&dirs) else {
        return points.to_vec();
    };
    let k =
        std::num::NonZeroUsize::new(SMOOTH_NEIGHBOURS + 1).unwrap_or(std::num::NonZeroUsize::MIN);
    let range = |p: &[f32; 3]| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
    let ranges: Vec<f32> = points.iter().map(range).collect();
    let median_at = |d: &[f32; 2]| {
        let found = tree.query(d).nearest_n::<SquaredEuclidean<f32>>(k).execute();
        median_of(found.iter().map(|n| ranges[n.item as usize]).collect())
    };
    // The noise of every PROBE_STRIDE-th point first: a cloud under half the floor there is
    // left as it is without the other neighbourhoods (most clouds within 1.2 m of a D435;
    // the full estimate below decides every other cloud, so the result is the same unless a
    // cloud's sample and its whole disagree by a factor of two).
    let probing = probe && points.len() >= PROBE_STRIDE * MIN_PROBE_POINTS;
    let mut medians = vec![f32::NAN; points.len()];
    if probing {
        for i in (0..points.len()).step_by(PROBE_STRIDE) {
            medians[i] = median_at(&dirs[i]);
        }
        let probe: Vec<f32> = (0..points.len())
            .step_by(PROBE_STRIDE)
            .map(|i| (ranges[i] - medians[i]).abs())
            .collect();
        let sigma = 1.4826 * median_of(probe);
        if sigma < 0.5 * MIN_NOISE_M {
            return points.to_vec();
        }
    }
    // The rest (the probe's own neighbourhoods are measured once).
    for (i, (m, d)) in medians.iter_mut().zip(&dirs).enumerate() {
        if !(probing && i % PROBE_STRIDE == 0) {
            *m = median_at(d);
        }
    }
    // The cloud's own axial noise, robustly: the median absolute offset from the
    // neighbourhoods' ranges. A point farther off than EDGE_SIGMAS of it sits on a depth edge
    // (its neighbourhood is mostly another surface, a rim's far side seen past its near one)
    // and keeps its range.
    let offsets: Vec<f32> = ranges.iter().zip(&medians).map(|(r, m)| (r - m).abs()).collect();
    let sigma = 1.4826 * median_of(offsets);
    if sigma.is_nan() || sigma < MIN_NOISE_M {
        return points.to_vec();
    }
    let limit = EDGE_SIGMAS * sigma;
    points
        .iter()
        .zip(ranges.iter().zip(&medians))
        .map(
            |(p, (&own, &med))| {
                if own > 0.0 && (own - med).abs() <= limit { p.map(|c| c * med / own) } else { *p }
            },
        )
        .collect()
}

/// Every this many points, one estimates the cloud's noise before the others are smoothed.
const PROBE_STRIDE: usize = 8;

/// The fewest points that estimate (fewer: every neighbourhood is measured).
const MIN_PROBE_POINTS: usize = 64;

/// A point whose range is more than this many of the cloud's noise deviations off its
/// neighbourhood's median is on a depth edge and is not moved.
pub const EDGE_SIGMAS: f32 = 3.0;

/// Below this axial noise (m, the cloud's own estimate) the cloud is left as it is: near the
/// camera the fit averages the noise out itself and the median's bias at silhouettes costs
/// more than it buys (measured: docs/MEASUREMENTS.md issue 6; a D435 passes it at about 1.2 m).
pub const MIN_NOISE_M: f32 = 0.004;

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    /// A 60 x 60 pixel patch (focal 544 px, the paper's camera) of the plane `z = 2 + 0.5 x`
    /// (2 m away, tilted 27 deg), each pixel's range perturbed along its ray by `sigma`.
    fn tilted_patch(sigma: f32, rng: &mut ChaCha8Rng) -> Vec<[f32; 3]> {
        let noise = Normal::new(0.0f32, sigma.max(1e-12)).unwrap();
        let mut pts = Vec::new();
        for v in 0..60 {
            for u in 0..60 {
                let (a, b) = ((u as f32 - 30.0) / 544.0, (v as f32 - 30.0) / 544.0);
                // The ray (a, b, 1) meets the plane at z = 2 / (1 - 0.5 a).
                let z = 2.0 / (1.0 - 0.5 * a);
                let p = [a * z, b * z, z];
                let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
                let scale = if sigma > 0.0 { (r + noise.sample(rng)) / r } else { 1.0 };
                pts.push(p.map(|c| c * scale));
            }
        }
        pts
    }

    /// Root mean square distance (m) of `pts` from the plane `z = 2 + 0.5 x`.
    fn off_plane(pts: &[[f32; 3]]) -> f32 {
        let n = (1.0f32 + 0.25).sqrt();
        let ss: f32 = pts.iter().map(|p| ((p[2] - 2.0 - 0.5 * p[0]) / n).powi(2)).sum();
        (ss / pts.len() as f32).sqrt()
    }

    #[test]
    fn axial_noise_shrinks_and_a_clean_or_near_cloud_stays_put() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let noisy = tilted_patch(0.012, &mut rng);
        let (before, after) = (off_plane(&noisy), off_plane(&smooth_ranges(&noisy)));
        assert!(after * 2.0 < before, "rms {before} -> {after}");
        // A clean plane (no noise to take out) is left as it is, and so is a cloud whose
        // noise is below MIN_NOISE_M (a camera near the object).
        let clean = tilted_patch(0.0, &mut rng);
        assert_eq!(smooth_ranges(&clean), clean);
        let near = tilted_patch(0.002, &mut rng);
        assert_eq!(smooth_ranges(&near), near);
    }

    #[test]
    fn the_noise_probe_changes_nothing_but_the_work() {
        // Below half the floor the probe returns early; above it the full estimate decides:
        // either way the cloud the full estimate alone gives.
        let mut rng = ChaCha8Rng::seed_from_u64(10);
        for sigma in [0.0005, 0.001, 0.0019, 0.0021, 0.003, 0.0039, 0.0041, 0.006, 0.012] {
            let pts = tilted_patch(sigma, &mut rng);
            assert_eq!(smooth_ranges(&pts), smooth_ranges_with(&pts, false), "sigma {sigma}");
        }
    }

    #[test]
    fn clouds_not_in_front_of_the_camera_and_tiny_ones_are_kept_as_they_are() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut pts = tilted_patch(0.01, &mut rng);
        pts.push([0.0, 0.0, -1.0]);
        assert_eq!(smooth_ranges(&pts), pts);
        let few = vec![[0.0, 0.0, 1.0], [0.1, 0.0, 1.5]];
        assert_eq!(smooth_ranges(&few), few);
    }
}
