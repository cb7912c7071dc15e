//! The per-object quantized decoder: setup from a latent code, then SDF and input gradient at
//! blocks of points, and the [`Sdf`] implementation.
//!
//! Panic contract: never panics, never allocates; every call does a fixed amount of work for
//! a given model and block size (no data-dependent loops). Stack use per call is two activation
//! buffers of `MAX_WIDTH * P * C * 4` bytes (16 KiB each for the gradient of an 8-point block).

use core::fmt;

use super::format::{DEFORM_OUT, MAX_WIDTH, Model, NetView, POINT_DIM};
use super::kernels::{Lanes, activate, add_bias, dense_i8, point_layer};
use crate::sdf::{Sdf, Vec3};

/// Points per block in the batched [`Sdf`] methods (a measured choice: see
/// docs/MEASUREMENTS.md).
pub const BLOCK: usize = 8;

/// Why a latent code was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum SetupError {
    /// The latent code's length is not the model's latent size.
    LatentLength {
        /// The model's latent size.
        expected: usize,
        /// Length given.
        got: usize,
    },
    /// The latent code holds a NaN or an infinity.
    NonFiniteLatent,
}

impl fmt::Display for SetupError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            SetupError::LatentLength { expected, got } => {
                write!(f, "latent code has {got} values, the model takes {expected}")
            }
            SetupError::NonFiniteLatent => f.write_str("latent code is not finite"),
        }
    }
}

impl core::error::Error for SetupError {}

/// A quantized DIF-Decoder set up for one object: sdf(x) = T(x + D(z, x)) in shape space.
///
/// [`Decoder::new`] folds the latent code into the Deform-Net's first-layer bias once
/// (b0 + W0[:, 3..] z), so every query pays only for the point columns.
#[derive(Debug, Clone)]
pub struct Decoder<'a> {
    model: Model<'a>,
    deform_bias0: [f32; MAX_WIDTH],
}

impl<'a> Decoder<'a> {
    /// Sets up the decoder for the object with latent code `latent`.
    pub fn new(model: Model<'a>, latent: &[f32]) -> Result<Self, SetupError> {
        let mut decoder = Decoder { model, deform_bias0: [0.0; MAX_WIDTH] };
        decoder.set_latent(latent)?;
        Ok(decoder)
    }

    /// Switches to another object of the same category (no allocation, O(width * latent)).
    /// On error the decoder keeps its previous latent.
    pub fn set_latent(&mut self, latent: &[f32]) -> Result<(), SetupError> {
        let expected = self.model.latent_dim();
        if latent.len() != expected {
            return Err(SetupError::LatentLength { expected, got: latent.len() });
        }
        if !latent.iter().all(|z| z.is_finite()) {
            return Err(SetupError::NonFiniteLatent);
        }
        let Some(layer) = self.model.deform().layers().first() else { return Ok(()) };
        let mut bias = [0.0f32; MAX_WIDTH];
        let rows = layer.rows().chain(core::iter::repeat(&[][..]));
        for (((b, b0), scale), row) in
            bias.iter_mut().zip(layer.biases()).zip(layer.row_scales()).zip(rows)
        {
            let dot: f32 = row.iter().zip(latent).map(|(&q, &z)| f32::from(q as i8) * z).sum();
            *b = b0 + scale * dot;
        }
        self.deform_bias0 = bias;
        Ok(())
    }

    /// The model.
    pub fn model(&self) -> &Model<'a> {
        &self.model
    }

    /// Signed distances at a block of `P` points.
    pub fn distance_block<const P: usize>(&self, points: &[Vec3; P]) -> [f32; P] {
        let [sdf, ..] = self.forward::<P, 1>(points);
        let [value] = sdf;
        value
    }

    /// Signed distances and gradients (d sdf / dx, through both nets) at a block of `P`
    /// points.
    pub fn distance_gradient_block<const P: usize>(
        &self,
        points: &[Vec3; P],
    ) -> ([f32; P], [Vec3; P]) {
        let [sdf, ..] = self.forward::<P, 4>(points);
        let [value, gx, gy, gz] = sdf;
        let mut grads = [Vec3::zeros(); P];
        for (((g, x), y), z) in grads.iter_mut().zip(gx).zip(gy).zip(gz) {
            *g = Vec3::new(x, y, z);
        }
        (value, grads)
    }

    /// The forward pass with `C - 1` tangents; returns the Template-Net's output channel (the
    /// SDF in column 0 and its derivatives in columns 1..4). Points with a non-finite
    /// coordinate get NaN in every column.
    fn forward<const P: usize, const C: usize>(&self, points: &[Vec3; P]) -> [Lanes<P, C>; 3] {
        let mut a = [[[0.0f32; P]; C]; MAX_WIDTH];
        let mut b = [[[0.0f32; P]; C]; MAX_WIDTH];

        // Input lanes: the point and the identity tangents.
        let mut x = [[[0.0f32; P]; C]; POINT_DIM];
        for (k, lanes) in x.iter_mut().enumerate() {
            if let Some(values) = lanes.first_mut() {
                for (v, p) in values.iter_mut().zip(points) {
                    *v = p.get(k).copied().unwrap_or(f32::NAN);
                }
            }
            if let Some(t) = lanes.get_mut(k + 1) {
                *t = [1.0; P];
            }
        }

        let d = run_net(self.model.deform(), Some(&self.deform_bias0), &x, &mut a, &mut b);
        // y = x + D(z, x); dy/dx = I + dD/dx: columns add.
        let mut y = x;
        for (yc, dc) in y.iter_mut().zip(d.iter().take(DEFORM_OUT)) {
            for (yv, dv) in yc.iter_mut().zip(dc) {
                for (a, b) in yv.iter_mut().zip(dv) {
                    *a += b;
                }
            }
        }
        let mut out = run_net(self.model.template(), None, &y, &mut a, &mut b);

        for (p, point) in points.iter().enumerate() {
            if !point.iter().all(|c| c.is_finite()) {
                for col in out.iter_mut().flat_map(|ch| ch.iter_mut()) {
                    if let Some(v) = col.get_mut(p) {
                        *v = f32::NAN;
                    }
                }
            }
        }
        out
    }
}

/// Runs one network on a block; `bias0` replaces layer 0's bias (the Deform-Net's per-object
/// bias). Returns the first three output channels (only the first is meaningful for the
/// Template-Net).
#[inline(always)]
fn run_net<const P: usize, const C: usize>(
    net: &NetView<'_>,
    bias0: Option<&[f32; MAX_WIDTH]>,
    input: &[Lanes<P, C>; POINT_DIM],
    a: &mut [Lanes<P, C>; MAX_WIDTH],
    b: &mut [Lanes<P, C>; MAX_WIDTH],
) -> [Lanes<P, C>; 3] {
    const { assert!(MAX_WIDTH >= 3) };
    let nan = [[[f32::NAN; P]; C]; 3];
    let layers = net.layers();
    let (mut src, mut dst) = (a, b);
    for (i, layer) in layers.iter().enumerate() {
        let Some(out) = dst.get_mut(..layer.out_dim) else { return nan };
        if i == 0 {
            point_layer(layer.point_rows(), input, out);
            match bias0 {
                Some(b) => add_bias(out, b.iter().copied()),
                None => add_bias(out, layer.biases()),
            }
        } else {
            let Some(inp) = src.get(..layer.in_dim) else { return nan };
            dense_i8(layer.weights, layer.stride, layer.scales, inp, out);
            add_bias(out, layer.biases());
        }
        if i + 1 < layers.len() {
            activate(net.activation, out);
        }
        core::mem::swap(&mut src, &mut dst);
    }
    let mut result = [[[0.0f32; P]; C]; 3];
    for (r, s) in result.iter_mut().zip(src.iter()) {
        *r = *s;
    }
    result
}

/// Copies up to `N` points into a block (the rest zero) and returns how many were copied.
fn fill_block<const N: usize>(points: &[Vec3]) -> ([Vec3; N], usize) {
    let mut block = [Vec3::zeros(); N];
    let mut n = 0;
    for (b, p) in block.iter_mut().zip(points) {
        *b = *p;
        n += 1;
    }
    (block, n)
}

/// Points of a tail shorter than this go through 4-point blocks instead of a padded
/// [`BLOCK`]-point block.
const SMALL_TAIL: usize = 4;

impl Sdf for Decoder<'_> {
    fn distance(&self, p: &Vec3) -> f32 {
        let [d] = self.distance_block(&[*p]);
        d
    }

    fn distance_gradient(&self, p: &Vec3) -> (f32, Vec3) {
        let ([d], [g]) = self.distance_gradient_block(&[*p]);
        (d, g)
    }

    /// Blocks of [`BLOCK`] points through the blocked kernels.
    fn distance_batch(&self, points: &[Vec3], out: &mut [f32]) {
        let n = points.len().min(out.len());
        let (points, out) = (points.get(..n).unwrap_or(&[]), out.get_mut(..n).unwrap_or(&mut []));
        for (pc, oc) in points.chunks(BLOCK).zip(out.chunks_mut(BLOCK)) {
            if pc.len() > SMALL_TAIL {
                let (block, m) = fill_block::<BLOCK>(pc);
                let d = self.distance_block(&block);
                for (o, v) in oc.iter_mut().zip(d).take(m) {
                    *o = v;
                }
            } else {
                let (block, m) = fill_block::<SMALL_TAIL>(pc);
                let d = self.distance_block(&block);
                for (o, v) in oc.iter_mut().zip(d).take(m) {
                    *o = v;
                }
            }
        }
    }

    /// Blocks of [`BLOCK`] points through the blocked kernels.
    fn distance_gradient_batch(
        &self,
        points: &[Vec3],
        distances: &mut [f32],
        gradients: &mut [Vec3],
    ) {
        let n = points.len().min(distances.len()).min(gradients.len());
        let points = points.get(..n).unwrap_or(&[]);
        let distances = distances.get_mut(..n).unwrap_or(&mut []);
        let gradients = gradients.get_mut(..n).unwrap_or(&mut []);
        for ((pc, dc), gc) in
            points.chunks(BLOCK).zip(distances.chunks_mut(BLOCK)).zip(gradients.chunks_mut(BLOCK))
        {
            if pc.len() > SMALL_TAIL {
                let (block, m) = fill_block::<BLOCK>(pc);
                let (d, g) = self.distance_gradient_block(&block);
                for ((dst_d, dst_g), (v, gr)) in
                    dc.iter_mut().zip(gc.iter_mut()).zip(d.into_iter().zip(g)).take(m)
                {
                    *dst_d = v;
                    *dst_g = gr;
                }
            } else {
                let (block, m) = fill_block::<SMALL_TAIL>(pc);
                let (d, g) = self.distance_gradient_block(&block);
                for ((dst_d, dst_g), (v, gr)) in
                    dc.iter_mut().zip(gc.iter_mut()).zip(d.into_iter().zip(g)).take(m)
                {
                    *dst_d = v;
                    *dst_g = gr;
                }
            }
        }
    }
}
