//! Depth noise of a stereo depth camera (RealSense D400 style).
//!
//! - Axial noise: Gaussian with standard deviation growing with the square of depth, Intel's
//!   stereo RMS-error formula `sigma(z) = z^2 * subpixel / (f * baseline)` (Intel, "Tuning depth
//!   cameras for best performance", D400 series), with the D435's 50 mm baseline, a subpixel
//!   accuracy of 0.08 and the focal length of the image in pixels: 2.6 mm at 1 m for 640x480.
//! - Dropout near silhouette edges: stereo matching fails where a pixel's window straddles a
//!   depth jump, so pixels within `edge_radius` pixels of a depth discontinuity (a neighbour
//!   without depth, or more than `edge_jump` metres nearer or farther) lose their depth with
//!   probability `edge_dropout`.
//! - Flying pixels (`flying_pixels`, 0 by default): a pixel on a depth edge whose window mixes
//!   the two surfaces takes a depth between its own and its neighbour's across the jump
//!   (`z + u (z_n - z)`, `u` uniform), so that a streak of points hangs between an object's
//!   silhouette and the table behind it, the D400's best-known artefact where the left-right
//!   check lets mixed matches through.
//! - Random dropout of isolated pixels (`random_dropout`), and quantisation to the depth unit
//!   (1 mm, the D400 default).
//!
//! All draws come from the caller's seeded generator in row-major pixel order: same seed, same
//! image.

use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use super::depth::{DepthImage, PixelLabel};

/// Parameters of the RealSense-like noise model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RealSenseNoise {
    /// Stereo baseline (metres): 0.050 for the D435.
    pub baseline: f32,
    /// Subpixel disparity accuracy (pixels): 0.08 is Intel's typical figure.
    pub subpixel: f32,
    /// Pixels within this many pixels of a depth edge may drop out.
    pub edge_radius: u32,
    /// A depth difference to a neighbour above this (metres) is an edge.
    pub edge_jump: f32,
    /// Probability an edge pixel loses its depth.
    pub edge_dropout: f32,
    /// Probability any pixel loses its depth.
    pub random_dropout: f32,
    /// Depth quantum (metres), 0 for none.
    pub depth_unit: f32,
    /// Probability that a pixel on a depth edge (a 4-neighbour with depth more than
    /// `edge_jump` away) that kept its depth takes a mixed one, uniformly between its own and
    /// that neighbour's (the farthest such neighbour's jump); 0: none (the default, so that
    /// the figures measured before it stand).
    #[serde(default)]
    pub flying_pixels: f32,
}

impl Default for RealSenseNoise {
    fn default() -> Self {
        RealSenseNoise {
            baseline: 0.050,
            subpixel: 0.08,
            edge_radius: 2,
            edge_jump: 0.02,
            edge_dropout: 0.5,
            random_dropout: 0.002,
            depth_unit: 0.001,
            flying_pixels: 0.0,
        }
    }
}

/// The depth noise applied to a rendered image.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NoiseModel {
    /// Exact depth.
    #[default]
    None,
    /// [`RealSenseNoise`].
    RealSense(RealSenseNoise),
}

impl NoiseModel {
    /// The model of a command's `--noise NAME` (`none` or `realsense`) and `--flying-pixels P`
    /// flags; an error naming the fix for flying pixels without the RealSense model.
    pub fn from_flags(name: &str, flying_pixels: f32) -> Result<Self, String> {
        match name {
            "realsense" => Ok(NoiseModel::RealSense(RealSenseNoise {
                flying_pixels,
                ..RealSenseNoise::default()
            })),
            _ if flying_pixels > 0.0 => {
                Err("--flying-pixels is part of the RealSense noise: add --noise realsense".into())
            }
            _ => Ok(NoiseModel::None),
        }
    }
}

impl RealSenseNoise {
    /// Standard deviation of the depth at `z` metres for focal length `f` pixels.
    pub fn sigma(&self, z: f32, f: f32) -> f32 {
        z * z * self.subpixel / (f * self.baseline)
    }
}

/// Applies `model` to `img` in place; `focal` is the focal length in pixels.
pub fn apply_noise(img: &mut DepthImage, model: &NoiseModel, focal: f32, rng: &mut ChaCha8Rng) {
    let NoiseModel::RealSense(n) = model else {
        return;
    };
    let (w, h) = (img.width as usize, img.height as usize);
    // 1. Edges on the clean image, dilated by edge_radius; per jump pixel, the depth across
    // its largest jump to a neighbour with depth (the flying pixels' other surface).
    let mut edge = vec![false; w * h];
    let mut across = if n.flying_pixels > 0.0 { vec![f32::NAN; w * h] } else { Vec::new() };
    for v in 0..h {
        for u in 0..w {
            let i = v * w + u;
            if img.label[i] == PixelLabel::Empty {
                continue;
            }
            let z = img.depth[i];
            let jump = |j: usize| {
                img.label[j] == PixelLabel::Empty || (img.depth[j] - z).abs() > n.edge_jump
            };
            let is_edge = (u > 0 && jump(i - 1))
                || (u + 1 < w && jump(i + 1))
                || (v > 0 && jump(i - w))
                || (v + 1 < h && jump(i + w));
            edge[i] = is_edge;
            if is_edge && n.flying_pixels > 0.0 {
                let neighbours = [
                    (u > 0).then(|| i - 1),
                    (u + 1 < w).then(|| i + 1),
                    (v > 0).then(|| i - w),
                    (v + 1 < h).then(|| i + w),
                ];
                let mut best = 0.0f32;
                for j in neighbours.into_iter().flatten() {
                    let d = img.depth[j] - z;
                    if img.label[j] != PixelLabel::Empty && d.abs() > n.edge_jump.max(best.abs()) {
                        best = d;
                    }
                }
                if let Some(a) = across.get_mut(i).filter(|_| best != 0.0) {
                    *a = z + best;
                }
            }
        }
    }
    let r = n.edge_radius as usize;
    let near_edge = if r == 0 {
        edge
    } else {
        // Separable dilation: rows then columns.
        let mut rows = vec![false; w * h];
        for v in 0..h {
            for u in 0..w {
                let (a, b) = (u.saturating_sub(r), (u + r).min(w - 1));
                rows[v * w + u] = edge[v * w + a..=v * w + b].iter().any(|&e| e);
            }
        }
        let mut out = vec![false; w * h];
        for v in 0..h {
            let (a, b) = (v.saturating_sub(r), (v + r).min(h - 1));
            for u in 0..w {
                out[v * w + u] = (a..=b).any(|vv| rows[vv * w + u]);
            }
        }
        out
    };
    // 2. Dropout, Gaussian noise and quantisation, pixel by pixel in row-major order.
    for i in 0..w * h {
        if img.label[i] == PixelLabel::Empty {
            continue;
        }
        let drop_p = if near_edge[i] { n.edge_dropout } else { 0.0 } + n.random_dropout;
        if drop_p > 0.0 && rng.random::<f32>() < drop_p {
            img.depth[i] = 0.0;
            img.label[i] = PixelLabel::Empty;
            continue;
        }
        let mut z = img.depth[i];
        // Drawn only where a pixel can fly, so that `flying_pixels = 0` keeps every other
        // draw (and image) as it was.
        // (`across` is empty without flying pixels: no draw.)
        let other = across.get(i).copied().filter(|a| a.is_finite());
        if let Some(other) = other.filter(|_| rng.random::<f32>() < n.flying_pixels) {
            z += rng.random::<f32>() * (other - z);
        }
        let noise: f32 = StandardNormal.sample(rng);
        let mut zn = z + n.sigma(z, focal) * noise;
        if n.depth_unit > 0.0 {
            zn = (zn / n.depth_unit).round() * n.depth_unit;
        }
        if zn > 0.0 {
            img.depth[i] = zn;
        } else {
            img.depth[i] = 0.0;
            img.label[i] = PixelLabel::Empty;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn noise_grows_with_depth_and_edges_drop_out() {
        let n = RealSenseNoise::default();
        assert!((n.sigma(1.0, 615.0) - 0.0026).abs() < 1e-4, "2.6 mm at 1 m");
        assert!((n.sigma(2.0, 615.0) / n.sigma(1.0, 615.0) - 4.0).abs() < 1e-5);
        // A 64x64 image with a 32x32 square at 0.9 m, nothing behind it.
        let mut img = square_before(0.0, PixelLabel::Empty);
        let clean = img.clone();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let model = NoiseModel::RealSense(n);
        apply_noise(&mut img, &model, 615.0, &mut rng);
        let inner_kept = (24..40)
            .flat_map(|v| (24..40).map(move |u| v * 64 + u))
            .filter(|&i| img.label[i] == PixelLabel::Object)
            .count();
        let rim: Vec<usize> = (16..48).map(|u| 16 * 64 + u).collect();
        let rim_kept = rim.iter().filter(|&&i| img.label[i] == PixelLabel::Object).count();
        assert!(inner_kept > 250, "interior mostly kept: {inner_kept}/256");
        assert!(rim_kept < 26, "edges drop out: {rim_kept}/32");
        let changed = (0..64 * 64)
            .filter(|&i| img.label[i] == PixelLabel::Object && img.depth[i] != clean.depth[i])
            .count();
        assert!(changed > 100, "depth is perturbed");
        let mut again = clean.clone();
        apply_noise(&mut again, &model, 615.0, &mut ChaCha8Rng::seed_from_u64(1));
        assert_eq!(again, img, "same seed same image");
        let mut none = clean.clone();
        apply_noise(&mut none, &NoiseModel::None, 615.0, &mut rng);
        assert_eq!(none, clean);
    }

    /// A 64x64 image: a 32x32 square at 0.9 m in front of a background at `depth` (`label`).
    fn square_before(depth: f32, label: PixelLabel) -> DepthImage {
        let mut img = DepthImage {
            width: 64,
            height: 64,
            depth: vec![depth; 64 * 64],
            label: vec![label; 64 * 64],
        };
        for v in 16..48 {
            for u in 16..48 {
                img.depth[v * 64 + u] = 0.9;
                img.label[v * 64 + u] = PixelLabel::Object;
            }
        }
        img
    }

    #[test]
    fn flying_pixels_hang_between_the_surfaces_of_an_edge_and_nowhere_else() {
        let exact = RealSenseNoise {
            subpixel: 0.0,
            depth_unit: 0.0,
            edge_dropout: 0.0,
            random_dropout: 0.0,
            ..RealSenseNoise::default()
        };
        let mut img = square_before(1.2, PixelLabel::Table);
        let model = NoiseModel::RealSense(RealSenseNoise { flying_pixels: 1.0, ..exact });
        apply_noise(&mut img, &model, 615.0, &mut ChaCha8Rng::seed_from_u64(3));
        let between = |d: f32| d > 0.9 + 1e-4 && d < 1.2 - 1e-4;
        let edge = |u: usize, v: usize| {
            let inside = |u: usize, v: usize| (16..48).contains(&u) && (16..48).contains(&v);
            let i = inside(u, v);
            i != inside(u - 1, v)
                || i != inside(u + 1, v)
                || i != inside(u, v - 1)
                || i != inside(u, v + 1)
        };
        let (mut flying, mut edges) = (0, 0);
        for v in 1..63 {
            for u in 1..63 {
                let d = img.depth[v * 64 + u];
                if edge(u, v) {
                    edges += 1;
                    flying += usize::from(between(d));
                } else {
                    assert!(d == 0.9 || d == 1.2, "({u}, {v}) off an edge moved: {d}");
                }
            }
        }
        // Both sides of the silhouette (the square's rim, corners once, and the wall's ring
        // beside its sides), every one mixed but the few whose draw lands within 0.1 mm of an end.
        assert_eq!(edges, (4 * 32 - 4) + 4 * 32);
        assert!(flying > edges * 95 / 100, "{flying} of {edges} edge pixels fly");
        // Without them (the default) nothing on the edges leaves its surface.
        let mut plain = square_before(1.2, PixelLabel::Table);
        apply_noise(
            &mut plain,
            &NoiseModel::RealSense(exact),
            615.0,
            &mut ChaCha8Rng::seed_from_u64(3),
        );
        assert!(plain.depth.iter().all(|&d| !between(d)), "no flying pixel by default");
    }
}
