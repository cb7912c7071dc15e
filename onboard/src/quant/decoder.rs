//! The per-object quantized decoder: setup from a latent code, then SDF and input gradient at
//! blocks of points, and the [`Sdf`] implementation.
//!
//! The input gradient is computed in reverse mode: one value-only forward pass through both
//! networks that records every activation's derivative (the tape), then one backward pass
//! (vector-Jacobian products, the transposed layers) from the SDF back to the point. Both
//! passes cost about one forward pass each, so the gradient costs 2 forward passes instead of
//! the 4 of forward-mode tangents (value plus three directional derivatives).
//!
//! Panic contract: never panics, never allocates; every call does a fixed amount of work for
//! a given model and block size (no data-dependent loops). Stack use of a gradient batch is
//! one [`GradientScratch`] (32 KiB for [`BLOCK`] = 8 points; a 4-point one more for a short
//! tail); a value block, two activation buffers of `MAX_WIDTH * P * 4` bytes.

use core::fmt;

use super::format::{Activation, DEFORM_OUT, MAX_LAYERS, MAX_WIDTH, Model, NetView, POINT_DIM};
use super::kernels::{
    Arithmetic, Lanes, activate, activate_taped, add_bias, dense_i8_backward, dense_i8_with,
    point_layer, point_layer_backward, scale_by_tape,
};
use super::phase::{INV_Q15, RowPhase, row_phase, sine_point_layer};
use crate::sdf::{Sdf, Vec3};

/// Points per block in the batched [`Sdf`] methods (a measured choice: see
/// docs/MEASUREMENTS.md).
pub const BLOCK: usize = 8;

/// Weight pair words ([`super::fixed::pair_word`]) a decoder keeps, made once at setup, for
/// the fixed-point layers: every dense layer after the first of both networks, while they fit
/// (the 32-wide shipped models' four 32 x 32 layers and two output layers need 2 112, the
/// 64-wide ones shipped before 2026-12-22 8 320; larger models pack what fits and make the
/// rest's words as they go, four rows at a time).
pub const PACKED_WORDS: usize = 8_448;

/// Hidden dense rows whose integer phase maps ([`super::phase::row_phase`]) a decoder keeps:
/// every hidden dense layer (layers 1 .. n-2) of both networks of any model the format
/// allows.
const PHASE_ROWS: usize = 2 * (MAX_LAYERS - 2) * MAX_WIDTH;

/// Points per block of [`Sdf::distance_batch`] (value-only blocks need no tape, so they can
/// be wider: each weight is then used on more points).
pub const VALUE_BLOCK: usize = 32;

/// Hidden activations (over both networks) whose derivatives the reverse-mode tape holds.
/// The shipped models have 3 x 32 per network (192; 3 x 64, 384, before 2026-12-22);
/// REFERENCE's widths (3 x 128 each) do not fit and take the forward-mode path.
pub const TAPE_NEURONS: usize = 512;

/// The smaller working memories a model may fit, channels and tape rows (three hidden layers
/// of that width per network): the 32-wide shipped models, and the 64-wide ones before them.
const NARROW_WIDTH: usize = 32;
const NARROW_TAPE: usize = 6 * NARROW_WIDTH;
const MEDIUM_WIDTH: usize = 64;
const MEDIUM_TAPE: usize = 6 * MEDIUM_WIDTH;

/// The working memory of a reverse-mode gradient block of `P` points: two activation buffers,
/// two gradient buffers and the tape (each hidden activation's derivative, the Deform-Net's
/// layers first). `(4 MAX_WIDTH + TAPE_NEURONS) * P * 4` bytes: 32 KiB for `P = 8`. Made once
/// per batch and reused by its blocks ([`Decoder::distance_gradient_block_with`]).
///
/// `W` channels per buffer and `T` tape rows (default: any model the format allows); a model
/// that does not fit a smaller scratch is given a full one by
/// [`Decoder::distance_gradient_block_with`]. The batch path sizes it to the model, since it
/// is zeroed per batch: for the 32-wide shipped models `(4 * 32 + 192) * 8 * 4` bytes, 10 KiB
/// instead of 32.
#[derive(Debug, Clone)]
pub struct GradientScratch<
    const P: usize,
    const W: usize = MAX_WIDTH,
    const T: usize = TAPE_NEURONS,
> {
    a: [Lanes<P, 1>; W],
    b: [Lanes<P, 1>; W],
    g: [[f32; P]; W],
    h: [[f32; P]; W],
    tape: [[f32; P]; T],
}

impl<const P: usize, const W: usize, const T: usize> GradientScratch<P, W, T> {
    /// Zeroed working memory.
    pub fn new() -> Self {
        Self {
            a: [[[0.0; P]; 1]; W],
            b: [[[0.0; P]; 1]; W],
            g: [[0.0; P]; W],
            h: [[0.0; P]; W],
            tape: [[0.0; P]; T],
        }
    }
}

impl<const P: usize, const W: usize, const T: usize> Default for GradientScratch<P, W, T> {
    fn default() -> Self {
        Self::new()
    }
}

/// Hidden activations of a network (every layer's output but the last).
#[inline(always)]
fn hidden_neurons(net: &NetView<'_>) -> usize {
    let layers = net.layers();
    layers.iter().take(layers.len().saturating_sub(1)).map(|l| l.out_dim).sum()
}

/// Activates a hidden layer's output (float or per-point fixed-point arithmetic) and, with
/// `tape`, records the derivatives there.
#[inline(always)]
fn activate_hidden<const P: usize, const C: usize>(
    act: Activation,
    out: &mut [Lanes<P, C>],
    tape: Option<&mut [[f32; P]]>,
) {
    match tape {
        Some(rows) => activate_taped(act, out, rows),
        None => activate(act, out),
    }
}

/// A dense layer after layer 0 of a sine network's value block in integers: its Q15 inputs
/// back to integers, then, for a hidden layer, the integer phases and Q15 sines (and
/// cosines onto `tape`), or, for the output layer, the sums rescaled to f32 and the bias.
#[inline(always)]
fn integer_layer<const P: usize, const C: usize>(
    layer: &super::format::LayerView<'_>,
    words: Option<&[u32]>,
    phases: &[Option<RowPhase>],
    hidden_layer: bool,
    input: &[Lanes<P, C>],
    out: &mut [Lanes<P, C>],
    tape: Option<&mut [[f32; P]]>,
) {
    super::fixed::with_pairs(input.len(), |pairs| {
        let poison = super::fixed::quantize_q15(input, pairs);
        let (w, stride, n) = (layer.weights, layer.stride, layer.in_dim);
        if hidden_layer {
            super::fixed::dense_sine(w, stride, words, n, pairs, phases, &poison, out, tape);
        } else {
            let scale = poison.map(|p| INV_Q15 + p);
            super::fixed::dense(w, stride, layer.scales, words, n, pairs, &scale, out);
            add_bias(out, layer.biases());
        }
    });
}

/// What [`Decoder::run_net`] does after each hidden layer: activate, or activate and record the
/// derivatives on a tape (value blocks of a reverse-mode gradient).
enum Hidden<'t, const P: usize> {
    Activate,
    Record(&'t mut [[f32; P]]),
}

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
    arithmetic: Arithmetic,
    packed: Packed,
    phases: Phases,
    /// The widest layer input or output of both networks (how many channels a block's
    /// buffers need).
    widest: usize,
    /// Hidden activations of both networks (the reverse-mode tape's rows).
    hidden: usize,
    /// The point-major tables of a model at most 32 wide ([`super::narrow`]), which the
    /// batched queries use with AVX2 unless [`Decoder::set_point_major`] turned them off.
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    narrow: Option<super::narrow::Narrow>,
    point_major: bool,
}

/// The packed weight pair words and where each layer's are (`(start, len)`, len 0: not
/// packed), Deform-Net first.
#[derive(Clone)]
struct Packed {
    words: [u32; PACKED_WORDS],
    spans: [[(usize, usize); MAX_LAYERS]; 2],
}

impl Packed {
    fn new(model: &Model<'_>) -> Self {
        let mut packed = Packed { words: [0; PACKED_WORDS], spans: [[(0, 0); MAX_LAYERS]; 2] };
        let mut at = 0;
        for (spans, net) in packed.spans.iter_mut().zip([model.deform(), model.template()]) {
            for (span, layer) in spans.iter_mut().zip(net.layers()).skip(1) {
                let Some(out) = packed.words.get_mut(at..) else { break };
                let n = super::fixed::pack_rows(layer.weights, layer.stride, layer.in_dim, out);
                *span = (at, n);
                at += n;
            }
        }
        packed
    }

    /// Layer `layer` of network `net` (0 Deform, 1 Template), if packed.
    fn rows(&self, net: usize, layer: usize) -> Option<&[u32]> {
        let &(start, len) = self.spans.get(net)?.get(layer)?;
        if len == 0 { None } else { self.words.get(start..start + len) }
    }
}

impl fmt::Debug for Packed {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Packed").field("spans", &self.spans).finish_non_exhaustive()
    }
}

/// The integer phase maps of every hidden dense row of the sine networks (`None`: a row whose
/// scale or bias the integers cannot carry, whose outputs are NaN), and where each layer's
/// are (`(start, len)`), Deform-Net first.
#[derive(Clone)]
struct Phases {
    rows: [Option<RowPhase>; PHASE_ROWS],
    spans: [[(usize, usize); MAX_LAYERS]; 2],
}

impl Phases {
    fn new(model: &Model<'_>) -> Self {
        let mut phases = Phases { rows: [None; PHASE_ROWS], spans: [[(0, 0); MAX_LAYERS]; 2] };
        let mut at = 0;
        for (spans, net) in phases.spans.iter_mut().zip([model.deform(), model.template()]) {
            if net.activation != Activation::Sine {
                continue;
            }
            let layers = net.layers();
            let hidden = layers.get(1..layers.len().saturating_sub(1)).unwrap_or(&[]);
            for (span, layer) in spans.iter_mut().skip(1).zip(hidden) {
                let Some(out) = phases.rows.get_mut(at..at + layer.out_dim) else { break };
                for (dst, (s, b)) in out.iter_mut().zip(layer.row_scales().zip(layer.biases())) {
                    *dst = row_phase(s, b);
                }
                *span = (at, layer.out_dim);
                at += layer.out_dim;
            }
        }
        phases
    }

    /// Hidden layer `layer` of network `net` (0 Deform, 1 Template).
    fn rows(&self, net: usize, layer: usize) -> &[Option<RowPhase>] {
        let span = self.spans.get(net).and_then(|s| s.get(layer)).copied();
        span.and_then(|(start, len)| self.rows.get(start..start + len)).unwrap_or(&[])
    }
}

impl fmt::Debug for Phases {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Phases").field("spans", &self.spans).finish_non_exhaustive()
    }
}

impl<'a> Decoder<'a> {
    /// Sets up the decoder for the object with latent code `latent`.
    pub fn new(model: Model<'a>, latent: &[f32]) -> Result<Self, SetupError> {
        let mut widest = POINT_DIM;
        for net in [model.deform(), model.template()] {
            for layer in net.layers() {
                widest = widest.max(layer.in_dim).max(layer.out_dim);
            }
        }
        let hidden = hidden_neurons(model.deform()) + hidden_neurons(model.template());
        let mut decoder = Decoder {
            model,
            deform_bias0: [0.0; MAX_WIDTH],
            arithmetic: Arithmetic::default(),
            packed: Packed::new(&model),
            phases: Phases::new(&model),
            widest,
            hidden,
            #[cfg(all(feature = "std", target_arch = "x86_64"))]
            narrow: None,
            point_major: true,
        };
        decoder.set_latent(latent)?;
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        {
            decoder.narrow = super::narrow::Narrow::new(&decoder.model, &decoder.deform_bias0);
        }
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
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if let Some(narrow) = &mut self.narrow {
            narrow.set_deform_bias(&self.deform_bias0);
        }
        Ok(())
    }

    /// Whether the batched queries ([`Sdf::distance_batch`], [`Sdf::distance_gradient_batch`]
    /// and the single-point ones) take the point-major kernels (`super::narrow`: a model
    /// at most 32 wide, fixed-point value layers, AVX2 on x86-64 with `std`, and neither
    /// [`Decoder::set_point_major`]`(false)` nor `TRANSGRASP_LAYOUT=blocked`); they give the
    /// blocked kernels' bits.
    pub fn point_major(&self) -> bool {
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        return self.point_major_tables().is_some();
        #[cfg(not(all(feature = "std", target_arch = "x86_64")))]
        false
    }

    /// The point-major tables when the queries take them ([`Decoder::point_major`]).
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    pub(crate) fn point_major_tables(
        &self,
    ) -> Option<(&super::narrow::Narrow, super::narrow::Kernels)> {
        let on = self.point_major
            && super::isa::point_major()
            && self.arithmetic == Arithmetic::FixedPointValues;
        if on { self.narrow.as_ref().zip(super::narrow::Kernels::detect()) } else { None }
    }

    /// Turns the point-major kernels off (`false`: every query through the blocked kernels,
    /// to measure one against the other) or back on where they apply (the default).
    pub fn set_point_major(&mut self, on: bool) {
        self.point_major = on;
    }

    /// Dense layers whose weight pair words were packed at setup ([`PACKED_WORDS`]).
    pub fn packed_layers(&self) -> usize {
        self.packed.spans.iter().flatten().filter(|&&(_, len)| len > 0).count()
    }

    /// Chooses how the dense layers multiply (default [`Arithmetic::FixedPointValues`]).
    pub fn set_arithmetic(&mut self, arithmetic: Arithmetic) {
        self.arithmetic = arithmetic;
    }

    /// How the dense layers multiply.
    pub fn arithmetic(&self) -> Arithmetic {
        self.arithmetic
    }

    /// The model.
    pub fn model(&self) -> &Model<'a> {
        &self.model
    }

    /// Signed distances at a block of `P` points.
    pub fn distance_block<const P: usize>(&self, points: &[Vec3; P]) -> [f32; P] {
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if super::isa::level() >= super::isa::Level::Avx2 {
            #[allow(unsafe_code)]
            // SAFETY: `isa::level` found AVX2 and FMA on this CPU at run time.
            return unsafe { self.distance_block_avx2(points) };
        }
        self.distance_block_portable(points)
    }

    /// [`Decoder::distance_block`] compiled for AVX2 + FMA (the same arithmetic: Rust does not
    /// contract `a * b + c` into an FMA, so the results are the same bits).
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) fn distance_block_avx2<const P: usize>(&self, points: &[Vec3; P]) -> [f32; P] {
        self.distance_block_portable(points)
    }

    #[inline(always)]
    pub(crate) fn distance_block_portable<const P: usize>(&self, points: &[Vec3; P]) -> [f32; P] {
        let [sdf, ..] = self.forward::<P, 1>(points);
        let [value] = sdf;
        value
    }

    /// The distances of up to `P` points into `out`, through one `P`-point block.
    fn distance_into<const P: usize>(&self, points: &[Vec3], out: &mut [f32]) {
        let (block, m) = fill_block::<P>(points);
        let d = self.distance_block(&block);
        for (o, v) in out.iter_mut().zip(d).take(m) {
            *o = v;
        }
    }

    /// Signed distances and gradients (d sdf / dx, through both nets) at a block of `P`
    /// points: reverse mode when the model's hidden layers fit the tape ([`TAPE_NEURONS`];
    /// every shipped model does), else forward-mode tangents. Sets up its own
    /// [`GradientScratch`], sized to the model; batches reuse one
    /// ([`Decoder::distance_gradient_block_with`]).
    pub fn distance_gradient_block<const P: usize>(
        &self,
        points: &[Vec3; P],
    ) -> ([f32; P], [Vec3; P]) {
        if self.fits(NARROW_WIDTH, NARROW_TAPE) {
            let mut scratch = GradientScratch::<P, NARROW_WIDTH, NARROW_TAPE>::new();
            self.distance_gradient_block_with(points, &mut scratch)
        } else if self.fits(MEDIUM_WIDTH, MEDIUM_TAPE) {
            let mut scratch = GradientScratch::<P, MEDIUM_WIDTH, MEDIUM_TAPE>::new();
            self.distance_gradient_block_with(points, &mut scratch)
        } else {
            self.distance_gradient_block_with(points, &mut GradientScratch::<P>::new())
        }
    }

    /// Whether gradients take the reverse-mode path (the model's hidden activations fit
    /// [`TAPE_NEURONS`]).
    pub fn reverse_mode(&self) -> bool {
        self.hidden <= TAPE_NEURONS
    }

    /// Whether the model's layers fit buffers of `width` channels and a tape of `tape` rows.
    fn fits(&self, width: usize, tape: usize) -> bool {
        self.widest <= width && self.hidden <= tape
    }

    /// [`Decoder::distance_gradient_block`] in the working memory `scratch` (whose contents
    /// on entry do not matter).
    pub fn distance_gradient_block_with<const P: usize, const W: usize, const T: usize>(
        &self,
        points: &[Vec3; P],
        scratch: &mut GradientScratch<P, W, T>,
    ) -> ([f32; P], [Vec3; P]) {
        if self.reverse_mode() && !self.fits(W, T) {
            return self.distance_gradient_block_with(points, &mut GradientScratch::<P>::new());
        }
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if super::isa::level() >= super::isa::Level::Avx2 {
            #[allow(unsafe_code)]
            // SAFETY: `isa::level` found AVX2 and FMA on this CPU at run time.
            return unsafe { self.distance_gradient_block_avx2(points, scratch) };
        }
        self.distance_gradient_block_portable(points, scratch)
    }

    /// [`Decoder::distance_gradient_block_with`] compiled for AVX2 + FMA (same bits).
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) fn distance_gradient_block_avx2<const P: usize, const W: usize, const T: usize>(
        &self,
        points: &[Vec3; P],
        scratch: &mut GradientScratch<P, W, T>,
    ) -> ([f32; P], [Vec3; P]) {
        self.distance_gradient_block_portable(points, scratch)
    }

    #[inline(always)]
    pub(crate) fn distance_gradient_block_portable<
        const P: usize,
        const W: usize,
        const T: usize,
    >(
        &self,
        points: &[Vec3; P],
        scratch: &mut GradientScratch<P, W, T>,
    ) -> ([f32; P], [Vec3; P]) {
        if !self.reverse_mode() {
            return self.distance_gradient_forward_mode(points);
        }
        let GradientScratch { a, b, g, h, tape } = scratch;
        let (deform, template) = (self.model.deform(), self.model.template());
        let (deform_tape, template_tape) = tape.split_at_mut(hidden_neurons(deform));

        let x = input_lanes::<P, 1>(points);
        let [[value], ..] =
            self.run_nets(x, a, b, [Hidden::Record(deform_tape), Hidden::Record(template_tape)]);

        // d sdf / dy through the Template-Net, then d sdf / dx = g_y + (dD/dx)^T g_y.
        let mut seed = [[0.0f32; P]; 3];
        seed[0] = [1.0; P];
        let g_y = backward_net(template, template_tape, &seed, g, h);
        let g_d = backward_net(deform, deform_tape, &g_y, g, h);

        let mut values = value;
        let mut grads = [Vec3::zeros(); P];
        for (k, (gy, gd)) in g_y.iter().zip(&g_d).enumerate() {
            for ((grad, a), b) in grads.iter_mut().zip(gy).zip(gd) {
                if let Some(c) = grad.get_mut(k) {
                    *c = a + b;
                }
            }
        }
        for ((v, grad), p) in values.iter_mut().zip(grads.iter_mut()).zip(points) {
            if !p.iter().all(|c| c.is_finite()) {
                *v = f32::NAN;
                *grad = Vec3::repeat(f32::NAN);
            }
        }
        (values, grads)
    }

    /// Both networks on a block: the Deform-Net on the points `x`, then the Template-Net on
    /// y = x + D(z, x); returns the Template-Net's first three output channels (only the first
    /// is meaningful). `hidden` says, per network, what happens to each hidden layer's output.
    #[inline(always)]
    fn run_nets<const P: usize, const C: usize>(
        &self,
        x: [Lanes<P, C>; POINT_DIM],
        a: &mut [Lanes<P, C>],
        b: &mut [Lanes<P, C>],
        [deform, template]: [Hidden<'_, P>; 2],
    ) -> [Lanes<P, C>; 3] {
        let d = self.run_net(0, &x, a, b, deform);
        let y = displaced(x, &d);
        self.run_net(1, &y, a, b, template)
    }

    /// Runs network `net_index` (0: the Deform-Net, whose layer 0 takes the per-object bias;
    /// 1: the Template-Net) on a block; `hidden` says what happens to each hidden layer's
    /// output (a tape is filled from its first row, the network's first hidden layer first).
    /// Returns the first three output channels.
    #[inline(always)]
    fn run_net<const P: usize, const C: usize>(
        &self,
        net_index: usize,
        input: &[Lanes<P, C>; POINT_DIM],
        a: &mut [Lanes<P, C>],
        b: &mut [Lanes<P, C>],
        mut hidden: Hidden<'_, P>,
    ) -> [Lanes<P, C>; 3] {
        const { assert!(MAX_WIDTH >= 3) };
        let (net, bias0) = match net_index {
            0 => (self.model.deform(), Some(&self.deform_bias0)),
            _ => (self.model.template(), None),
        };
        let mut at = 0;
        let nan = [[[f32::NAN; P]; C]; 3];
        let layers = net.layers();
        // Value blocks of a sine network run their hidden layers in integers
        // ([`super::phase`]): Q15 sines from integer phases, no float between the layers.
        let integer = C == 1
            && self.arithmetic == Arithmetic::FixedPointValues
            && net.activation == Activation::Sine;
        let (mut src, mut dst) = (a, b);
        for (i, layer) in layers.iter().enumerate() {
            let Some(out) = dst.get_mut(..layer.out_dim) else { return nan };
            let hidden_layer = i + 1 < layers.len();
            // The tape rows of this layer's derivatives, when it has them.
            let end = at + if hidden_layer { layer.out_dim } else { 0 };
            let tape = match &mut hidden {
                Hidden::Record(tape) if hidden_layer => match tape.get_mut(at..end) {
                    Some(rows) => Some(rows),
                    None => return nan,
                },
                _ => None,
            };
            at = end;
            if i == 0 {
                point_layer(layer.point_rows(), input, out);
                match bias0 {
                    Some(b) => add_bias(out, b.iter().copied()),
                    None => add_bias(out, layer.biases()),
                }
                if integer && hidden_layer {
                    sine_point_layer(out, tape);
                } else if hidden_layer {
                    activate_hidden(net.activation, out, tape);
                }
            } else {
                let Some(inp) = src.get(..layer.in_dim) else { return nan };
                let words = self.packed.rows(net_index, i);
                let (w, stride, scales) = (layer.weights, layer.stride, layer.scales);
                if integer {
                    let phases = self.phases.rows(net_index, i);
                    integer_layer(layer, words, phases, hidden_layer, inp, out, tape);
                } else {
                    dense_i8_with(self.arithmetic, w, stride, scales, words, inp, out);
                    add_bias(out, layer.biases());
                    if hidden_layer {
                        activate_hidden(net.activation, out, tape);
                    }
                }
            }
            core::mem::swap(&mut src, &mut dst);
        }
        let mut result = [[[0.0f32; P]; C]; 3];
        for (r, s) in result.iter_mut().zip(src.iter()) {
            *r = *s;
        }
        result
    }

    /// The forward pass with `C - 1` forward-mode tangents (the identity's columns); returns
    /// the Template-Net's output channel (the SDF in column 0 and, for `C = 4`, its
    /// derivatives in columns 1..4). Points with a non-finite coordinate get NaN in every
    /// column. The value path (`C = 1`) of [`Decoder::distance_block`]; `C = 4` is the
    /// forward-mode gradient the tests check the reverse mode against.
    ///
    /// The two activation buffers are zeroed per block, so they are sized to the model: 32 or
    /// 64 channels when its layers fit, else [`MAX_WIDTH`].
    #[inline(always)]
    fn forward<const P: usize, const C: usize>(&self, points: &[Vec3; P]) -> [Lanes<P, C>; 3] {
        if self.widest <= NARROW_WIDTH {
            self.forward_in::<P, C, NARROW_WIDTH>(points)
        } else if self.widest <= MEDIUM_WIDTH {
            self.forward_in::<P, C, MEDIUM_WIDTH>(points)
        } else {
            self.forward_in::<P, C, MAX_WIDTH>(points)
        }
    }

    /// [`Decoder::forward`] with activation buffers of `W` channels.
    #[inline(always)]
    fn forward_in<const P: usize, const C: usize, const W: usize>(
        &self,
        points: &[Vec3; P],
    ) -> [Lanes<P, C>; 3] {
        let mut a = [[[0.0f32; P]; C]; W];
        let mut b = [[[0.0f32; P]; C]; W];
        let x = input_lanes::<P, C>(points);
        let mut out = self.run_nets(x, &mut a, &mut b, [Hidden::Activate, Hidden::Activate]);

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

    /// Forward-mode gradient (three tangents through every layer): the path of models whose
    /// hidden layers do not fit the tape, and the reference the tests compare the reverse
    /// mode with.
    pub(crate) fn distance_gradient_forward_mode<const P: usize>(
        &self,
        points: &[Vec3; P],
    ) -> ([f32; P], [Vec3; P]) {
        let [[value, gx, gy, gz], ..] = self.forward::<P, 4>(points);
        let mut grads = [Vec3::zeros(); P];
        for (((g, x), y), z) in grads.iter_mut().zip(gx).zip(gy).zip(gz) {
            *g = Vec3::new(x, y, z);
        }
        (value, grads)
    }
}

/// A block's input lanes: the point coordinates in column 0 and, for `C = 4`, the identity's
/// tangents in columns 1..4.
#[inline(always)]
fn input_lanes<const P: usize, const C: usize>(points: &[Vec3; P]) -> [Lanes<P, C>; POINT_DIM] {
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
    x
}

/// The template-space point y = x + D(z, x) (all columns add: dy/dx = I + dD/dx).
#[inline(always)]
fn displaced<const P: usize, const C: usize>(
    x: [Lanes<P, C>; POINT_DIM],
    d: &[Lanes<P, C>; 3],
) -> [Lanes<P, C>; POINT_DIM] {
    let mut y = x;
    for (yc, dc) in y.iter_mut().zip(d.iter().take(DEFORM_OUT)) {
        for (yv, dv) in yc.iter_mut().zip(dc) {
            for (a, b) in yv.iter_mut().zip(dv) {
                *a += b;
            }
        }
    }
    y
}

/// The backward pass of one network at a block: from the gradient with respect to its first
/// three outputs (`grad_out`; the Template-Net uses the first only) to the gradient with
/// respect to its three point inputs, through the activation derivatives on `tape`. A model
/// whose widths do not fit the buffers (never for a parsed model) gives NaN.
#[inline(always)]
fn backward_net<const P: usize>(
    net: &NetView<'_>,
    tape: &[[f32; P]],
    grad_out: &[[f32; P]; 3],
    ga: &mut [[f32; P]],
    gb: &mut [[f32; P]],
) -> [[f32; P]; 3] {
    let nan = [[f32::NAN; P]; 3];
    let layers = net.layers();
    let Some(last) = layers.last() else { return nan };
    for (g, o) in ga.iter_mut().zip(grad_out).take(last.out_dim) {
        *g = *o;
    }
    let (mut g, mut h) = (ga, gb);
    let mut grad_in = [[0.0f32; P]; 3];
    // The tape rows of hidden layer i start after those of the layers before it.
    let mut end = hidden_neurons(net);
    for (i, layer) in layers.iter().enumerate().rev() {
        let Some(grad) = g.get_mut(..layer.out_dim) else { return nan };
        if i + 1 < layers.len() {
            let start = end.saturating_sub(layer.out_dim);
            let Some(derivs) = tape.get(start..end) else { return nan };
            scale_by_tape(grad, derivs);
            end = start;
        }
        if i == 0 {
            point_layer_backward(layer.point_rows(), grad, &mut grad_in);
        } else {
            let Some(prev) = h.get_mut(..layer.in_dim) else { return nan };
            dense_i8_backward(layer.weights, layer.stride, layer.scales, grad, prev);
            core::mem::swap(&mut g, &mut h);
        }
    }
    grad_in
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

impl Decoder<'_> {
    /// [`Sdf::distance_gradient_batch`] with `W`-channel buffers and a `T`-row tape.
    fn distance_gradient_batch_in<const W: usize, const T: usize>(
        &self,
        points: &[Vec3],
        distances: &mut [f32],
        gradients: &mut [Vec3],
    ) {
        let n = points.len().min(distances.len()).min(gradients.len());
        let points = points.get(..n).unwrap_or(&[]);
        let distances = distances.get_mut(..n).unwrap_or(&mut []);
        let gradients = gradients.get_mut(..n).unwrap_or(&mut []);
        let mut scratch: Option<GradientScratch<BLOCK, W, T>> = None;
        let mut small: Option<GradientScratch<SMALL_TAIL, W, T>> = None;
        for ((pc, dc), gc) in
            points.chunks(BLOCK).zip(distances.chunks_mut(BLOCK)).zip(gradients.chunks_mut(BLOCK))
        {
            if pc.len() > SMALL_TAIL {
                self.gradient_chunk(pc, dc, gc, &mut scratch);
            } else {
                self.gradient_chunk(pc, dc, gc, &mut small);
            }
        }
    }

    /// Distances and gradients of up to `N` points through one `N`-point block, in `scratch`
    /// (made on first use).
    fn gradient_chunk<const N: usize, const W: usize, const T: usize>(
        &self,
        points: &[Vec3],
        distances: &mut [f32],
        gradients: &mut [Vec3],
        scratch: &mut Option<GradientScratch<N, W, T>>,
    ) {
        let (block, m) = fill_block::<N>(points);
        let scratch = scratch.get_or_insert_with(GradientScratch::new);
        let (d, g) = self.distance_gradient_block_with(&block, scratch);
        for ((dst_d, dst_g), (v, gr)) in
            distances.iter_mut().zip(gradients.iter_mut()).zip(d.into_iter().zip(g)).take(m)
        {
            *dst_d = v;
            *dst_g = gr;
        }
    }
}

impl Sdf for Decoder<'_> {
    fn distance(&self, p: &Vec3) -> f32 {
        if self.point_major() {
            let mut d = [0.0];
            self.distance_batch(&[*p], &mut d);
            let [d] = d;
            return d;
        }
        let [d] = self.distance_block(&[*p]);
        d
    }

    fn distance_gradient(&self, p: &Vec3) -> (f32, Vec3) {
        if self.point_major() {
            let (mut d, mut g) = ([0.0], [Vec3::zeros()]);
            self.distance_gradient_batch(&[*p], &mut d, &mut g);
            let ([d], [g]) = (d, g);
            return (d, g);
        }
        let ([d], [g]) = self.distance_gradient_block(&[*p]);
        (d, g)
    }

    /// Two points at a time through the point-major kernels where they apply
    /// ([`Decoder::point_major`]); else blocks of [`VALUE_BLOCK`] points (16 in
    /// [`Arithmetic::Float`], whose f32 kernels run out of registers beyond; a tail in the
    /// smallest block of 4, 8, 16 or 32 points that holds it) through the blocked kernels.
    /// The same bits either way.
    fn distance_batch(&self, points: &[Vec3], out: &mut [f32]) {
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if let Some((narrow, kernels)) = self.point_major_tables() {
            kernels.distances(narrow, points, out);
            return;
        }
        let n = points.len().min(out.len());
        let (points, out) = (points.get(..n).unwrap_or(&[]), out.get_mut(..n).unwrap_or(&mut []));
        let block = if self.arithmetic == Arithmetic::Float { 16 } else { VALUE_BLOCK };
        for (pc, oc) in points.chunks(block).zip(out.chunks_mut(block)) {
            match pc.len() {
                0..=4 => self.distance_into::<4>(pc, oc),
                5..=8 => self.distance_into::<8>(pc, oc),
                9..=16 => self.distance_into::<16>(pc, oc),
                _ => self.distance_into::<VALUE_BLOCK>(pc, oc),
            }
        }
    }

    /// Two points at a time through the point-major kernels where they apply
    /// ([`Decoder::point_major`]); else blocks of [`BLOCK`] points through the blocked
    /// kernels, in a working memory sized to the model ([`GradientScratch`]) and made once per
    /// batch, when first needed (a batch of two contacts zeroes only the short tail's).
    fn distance_gradient_batch(
        &self,
        points: &[Vec3],
        distances: &mut [f32],
        gradients: &mut [Vec3],
    ) {
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if let Some((narrow, kernels)) = self.point_major_tables() {
            kernels.distances_gradients(narrow, points, distances, gradients);
            return;
        }
        if self.fits(NARROW_WIDTH, NARROW_TAPE) {
            self.distance_gradient_batch_in::<NARROW_WIDTH, NARROW_TAPE>(
                points, distances, gradients,
            );
        } else if self.fits(MEDIUM_WIDTH, MEDIUM_TAPE) {
            self.distance_gradient_batch_in::<MEDIUM_WIDTH, MEDIUM_TAPE>(
                points, distances, gradients,
            );
        } else {
            self.distance_gradient_batch_in::<MAX_WIDTH, TAPE_NEURONS>(
                points, distances, gradients,
            );
        }
    }
}
