//! The quantized DIF-Decoder of the onboard core: sdf(x) = T(x + D(z, x)) with int8 weights,
//! evaluated with its input gradient on blocks of points, without allocation or panics.
//!
//! - [`format`]: the `.tgq` model image (spec: `onboard/FORMAT.md`), parsed zero-copy from a
//!   `&[u8]` ([`Model::parse`]) and written by [`emit`] (the host's `export-onboard` uses it).
//! - [`kernels`]: the blocked int8 x f32 kernels, the branchless sine, the activations.
//! - [`fixed`]: the int8 x int16 value layers.
//! - [`phase`]: integer phases and Q15 sines, the hidden layers of a SIREN's value blocks.
//! - `narrow` (feature `std`, x86-64 with AVX2): the same arithmetic point-major, one point's
//!   channels in the lanes, for models at most 32 wide (the shipped ones): the batched
//!   queries' default there.
//! - `isa` (feature `std`, x86-64): which compiled copy of the kernels this CPU runs.
//! - [`decoder`]: per-object setup ([`Decoder::new`] folds the latent code into the
//!   Deform-Net's first-layer bias once) and the [`crate::Sdf`] implementation.
//! - `synth` (feature `std`): random models in the trained models' regime, for tests/benches.
//!
//! # Number format: int8 weights; int16 activations in value blocks, f32 elsewhere (and why)
//!
//! Weights are int8 with one f32 scale per output channel. Layer 0 of each net (three point
//! inputs, SIREN's w0 = 30 folded in) keeps f32 weights: it is 3 MACs per neuron, and its
//! weights are 30x larger than the rest, so int8 there would put the largest phase error into
//! every sine that follows.
//!
//! Activations ([`Arithmetic`], per [`Decoder`]; [`Arithmetic::FixedPointValues`] by default):
//! - *value-only blocks* (every distance, and the forward pass of a reverse-mode gradient) go
//!   through the dense layers in integers. For a sine network (the shipped ones) the hidden
//!   layers never leave them ([`phase`]): Q15 activations times the int8 weights in pairs
//!   with i32 sums (`pmaddwd` on SSE2/AVX2, `vpdpwssd` with AVX-512 VNNI, `smull`+`addp` on
//!   NEON; on a Cortex-M4/M7 the pair layout is `SMLAD`'s), each row's sum mapped to its phase
//!   in Q32 turns by integer multiply-adds (whose wrap is the reduction modulo a turn), and a
//!   Q15 polynomial sine of the phase's high half, which is the next layer's input as it
//!   comes; layer 0 turns its f32 pre-activation into a phase, the output layer rescales its
//!   sums to f32. Other activations are quantized per point (each point's largest |a| to
//!   32 767) and go through their f32 activation ([`fixed`]);
//! - *gradient tangents* (forward mode) and the *backward pass* stay f32: their ranges change
//!   by ~w0 per layer and from block to block, so fixed point there would need a rescaling
//!   after every layer, and a refinement evaluates ~4 times more distances than gradients
//!   (most gripper points are outside the object and need no gradient). The backward pass
//!   reads the taped Q15 cosines as f32.
//!
//! Measured (docs/MEASUREMENTS.md, issue 5, "Integer phases"): against the float decoder the
//! SDF and normal errors of the integer hidden layers are those of the int8 weights (an
//! activation is within ~1e-4 of the float sine of the same pre-activation, the weights move
//! a phase by ~1%), and the refinement's instructions fell 19% (the sines' range reduction,
//! the per-point quantization and the rescale between layers are gone). With `std` on x86-64
//! the blocks run a copy compiled for AVX2 + FMA when the CPU has them (`isa`), and models at
//! most 32 wide take the point-major kernels (`narrow`: one point's channels in the lanes);
//! every level and layout gives the same bits.
//!
//! # Non-finite and out-of-range input
//!
//! A point with a NaN or infinite coordinate gets a NaN distance and a NaN gradient; the
//! other points of its block are unaffected (lanes are independent). Finite points always get
//! an answer after the same amount of work; a layer-0 sine pre-activation beyond
//! [`kernels::MAX_SINE_ARG`] (a point thousands of shape units away) yields NaN rather than a
//! wrong number (the integer hidden phases are exact modulo a turn for any input; the float
//! arithmetic range-checks every sine). The decoder works in shape space (points in [-0.5, 0.5]^3 for the object).

pub mod decoder;
pub mod fixed;
pub mod format;
#[cfg(all(feature = "std", target_arch = "x86_64"))]
pub mod isa;
pub mod kernels;
#[cfg(all(feature = "std", target_arch = "x86_64"))]
pub mod narrow;
pub mod phase;
#[cfg(feature = "std")]
pub mod synth;

pub use decoder::{BLOCK, Decoder, GradientScratch, SetupError, TAPE_NEURONS, VALUE_BLOCK};
pub use format::{
    Activation, EmitError, FormatError, LayerSpec, LayerView, MAX_LATENT, MAX_LAYERS, MAX_WIDTH,
    Model, ModelSpec, NetKind, NetSpec, NetView, crc32, emit, encoded_len,
};
pub use kernels::Arithmetic;

#[cfg(test)]
mod tests {
    use super::synth::{SynthShape, random_latent, random_model};
    use super::*;
    use crate::sdf::{Sdf, Vec3};
    use proptest::prelude::*;
    use std::vec::Vec;

    /// Max |decoder - f64 reference on the same (dequantized) weights|, SDF.
    const KERNEL_SDF_TOL: f64 = 2e-4;
    /// Same, per gradient component, relative to the gradient's norm.
    const KERNEL_GRAD_TOL: f64 = 2e-3;
    /// |fixed-point value layers - f32 layers|, SDF (shape units): each activation is rounded
    /// to 1/65534 of its point's largest.
    const FIXED_SDF_TOL: f32 = 2e-5;
    /// Same, per gradient, relative to its norm.
    const FIXED_GRAD_TOL: f32 = 2e-4;
    /// Central finite-difference step (shape units) and agreement with the tangents.
    const FD_STEP: f32 = 1e-3;
    const FD_TOL: f32 = 2e-2;

    fn shape(act: Activation, width: usize, latent: usize) -> SynthShape {
        SynthShape {
            latent_dim: latent,
            template_hidden: std::vec![width, width],
            deform_hidden: std::vec![width, width - 3],
            activation: act,
        }
    }

    fn points(seed: u64, n: usize) -> Vec<Vec3> {
        let mut rng = synth::SplitMix64::new(seed);
        (0..n).map(|_| Vec3::new(rng.uniform(0.5), rng.uniform(0.5), rng.uniform(0.5))).collect()
    }

    /// Straightforward f64 evaluation of a parsed model: value and gradient (forward mode).
    fn reference(model: &Model<'_>, z: &[f32], p: &Vec3) -> (f64, [f64; 3]) {
        fn act(a: Activation, h: f64) -> (f64, f64) {
            match a {
                Activation::Sine => (h.sin(), h.cos()),
                Activation::Relu => {
                    if h > 0.0 {
                        (h, 1.0)
                    } else {
                        (0.0, 0.0)
                    }
                }
                Activation::Softplus { beta } => {
                    let b = f64::from(beta);
                    let bh = b * h;
                    let v = if bh > 20.0 { h } else { bh.exp().ln_1p() / b };
                    (v, 1.0 / (1.0 + (-bh).exp()))
                }
            }
        }
        fn net(n: &NetView<'_>, z: &[f32], x: &[[f64; 4]]) -> Vec<[f64; 4]> {
            let mut cur: Vec<[f64; 4]> = x.to_vec();
            let layers = n.layers();
            for (i, l) in layers.iter().enumerate() {
                let mut next = Vec::new();
                let biases: Vec<f32> = l.biases().collect();
                if i == 0 {
                    let scales: Vec<f32> = l.row_scales().collect();
                    let rows: Vec<&[u8]> = l.rows().collect();
                    for (r, w) in l.point_rows().enumerate() {
                        let mut h = [0.0f64; 4];
                        for k in 0..3 {
                            for c in 0..4 {
                                h[c] += f64::from(w[k]) * cur[k][c];
                            }
                        }
                        h[0] += f64::from(biases[r]);
                        if !scales.is_empty() {
                            let dot: f64 = rows[r]
                                .iter()
                                .zip(z)
                                .map(|(&q, &zz)| f64::from(q as i8) * f64::from(zz))
                                .sum();
                            h[0] += f64::from(scales[r]) * dot;
                        }
                        next.push(h);
                    }
                } else {
                    for ((row, s), b) in l.rows().zip(l.row_scales()).zip(&biases) {
                        let mut h = [0.0f64; 4];
                        for (j, &q) in row.iter().take(l.in_dim).enumerate() {
                            for c in 0..4 {
                                h[c] += f64::from(q as i8) * f64::from(s) * cur[j][c];
                            }
                        }
                        h[0] += f64::from(*b);
                        next.push(h);
                    }
                }
                if i + 1 < layers.len() {
                    for h in next.iter_mut() {
                        let (v, d) = act(n.activation, h[0]);
                        h[0] = v;
                        for t in h.iter_mut().skip(1) {
                            *t *= d;
                        }
                    }
                }
                cur = next;
            }
            cur
        }
        let x: Vec<[f64; 4]> = (0..3)
            .map(|k| {
                let mut v = [0.0; 4];
                v[0] = f64::from(p[k]);
                v[k + 1] = 1.0;
                v
            })
            .collect();
        let d = net(model.deform(), z, &x);
        let y: Vec<[f64; 4]> = x
            .iter()
            .zip(&d)
            .map(|(a, b)| [a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3]])
            .collect();
        let t = net(model.template(), z, &y);
        (t[0][0], [t[0][1], t[0][2], t[0][3]])
    }

    #[test]
    fn crc32_check_value() {
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
        assert_eq!(crc32(b""), 0);
    }

    #[test]
    fn emitted_model_parses_with_its_shapes() {
        let s = shape(Activation::Sine, 24, 5);
        let bytes = random_model(1, &s).expect("emit");
        assert_eq!(bytes.len() % 16, 4, "arrays end aligned, then the CRC");
        let m = Model::parse(&bytes).expect("parse");
        assert_eq!(m.latent_dim(), 5);
        let tdims: Vec<(usize, usize)> =
            m.template().layers().iter().map(|l| (l.in_dim, l.out_dim)).collect();
        assert_eq!(tdims, [(3, 24), (24, 24), (24, 1)]);
        let ddims: Vec<(usize, usize)> =
            m.deform().layers().iter().map(|l| (l.in_dim, l.out_dim)).collect();
        assert_eq!(ddims, [(8, 24), (24, 21), (21, 3)]);
        assert_eq!(m.macs_per_point(), 3 * 24 + 24 * 24 + 24 + 3 * 24 + 24 * 21 + 21 * 3);
        // A longer slice (a flash partition) parses to the same model.
        let mut padded = bytes.clone();
        padded.extend_from_slice(&[0xFF; 100]);
        assert_eq!(Model::parse(&padded).expect("padded").bytes(), m.bytes());
    }

    #[test]
    fn decoder_matches_f64_reference_for_every_activation() {
        for (seed, act) in [
            (2, Activation::Sine),
            (3, Activation::Relu),
            (4, Activation::Softplus { beta: 100.0 }),
        ] {
            let bytes = random_model(seed, &shape(act, 32, 7)).expect("emit");
            let model = Model::parse(&bytes).expect("parse");
            let z = random_latent(seed, 7);
            let dec = Decoder::new(model, &z).expect("setup");
            let pts = points(seed, 37);
            let mut d = std::vec![0.0; pts.len()];
            let mut g = std::vec![Vec3::zeros(); pts.len()];
            dec.distance_gradient_batch(&pts, &mut d, &mut g);
            let mut dv = std::vec![0.0; pts.len()];
            dec.distance_batch(&pts, &mut dv);
            for (i, p) in pts.iter().enumerate() {
                let (rv, rg) = reference(&model, &z, p);
                let gn = rg.iter().map(|x| x * x).sum::<f64>().sqrt().max(1.0);
                assert!(
                    (f64::from(d[i]) - rv).abs() < KERNEL_SDF_TOL,
                    "{act:?} sdf {} vs {rv}",
                    d[i]
                );
                assert!((f64::from(dv[i]) - rv).abs() < KERNEL_SDF_TOL, "{act:?} value path");
                for k in 0..3 {
                    assert!(
                        (f64::from(g[i][k]) - rg[k]).abs() / gn < KERNEL_GRAD_TOL,
                        "{act:?} grad {k}: {} vs {}",
                        g[i][k],
                        rg[k]
                    );
                }
            }
        }
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let bytes = random_model(5, &shape(Activation::Sine, 32, 4)).expect("emit");
        let dec = Decoder::new(Model::parse(&bytes).expect("parse"), &random_latent(5, 4))
            .expect("setup");
        for p in points(6, 10) {
            let (_, g) = dec.distance_gradient(&p);
            for k in 0..3 {
                let mut e = Vec3::zeros();
                e[k] = FD_STEP;
                let fd = (dec.distance(&(p + e)) - dec.distance(&(p - e))) / (2.0 * FD_STEP);
                assert!(
                    (fd - g[k]).abs() <= FD_TOL * g.norm().max(1.0),
                    "{k}: fd {fd} vs {}",
                    g[k]
                );
            }
        }
    }

    #[test]
    fn reverse_mode_gradient_equals_forward_mode_tangents() {
        // Widths 13 and 10: four-row groups and tails in both passes; three layers each.
        for (seed, act) in [(21, Activation::Sine), (22, Activation::Relu), (23, Activation::Sine)]
        {
            let spec = SynthShape {
                latent_dim: 5,
                template_hidden: std::vec![13, 10, 13],
                deform_hidden: std::vec![10, 13],
                activation: act,
            };
            let bytes = random_model(seed, &spec).expect("emit");
            let mut dec =
                Decoder::new(Model::parse(&bytes).expect("parse"), &random_latent(seed, 5))
                    .expect("setup");
            let pts = points(seed, 8);
            let block: [Vec3; 8] = core::array::from_fn(|i| pts[i]);
            assert!(dec.reverse_mode());
            // The same (f32) arithmetic in both modes: the algebra of the backward pass.
            dec.set_arithmetic(Arithmetic::Float);
            let (dr, gr) = dec.distance_gradient_block(&block);
            let (df, gf) = dec.distance_gradient_forward_mode(&block);
            for i in 0..8 {
                assert!((dr[i] - df[i]).abs() < 1e-6, "{act:?} value {} vs {}", dr[i], df[i]);
                let tol = 1e-5 * gf[i].norm().max(1.0);
                assert!((gr[i] - gf[i]).norm() < tol, "{act:?} {:?} vs {:?}", gr[i], gf[i]);
            }
            // Fixed-point value layers: the activations' rounding only.
            dec.set_arithmetic(Arithmetic::FixedPointValues);
            let (dq, gq) = dec.distance_gradient_block(&block);
            for i in 0..8 {
                assert!((dq[i] - df[i]).abs() < FIXED_SDF_TOL, "{act:?} {} vs {}", dq[i], df[i]);
                let tol = FIXED_GRAD_TOL * gf[i].norm().max(1.0);
                assert!((gq[i] - gf[i]).norm() < tol, "{act:?} {:?} vs {:?}", gq[i], gf[i]);
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn every_kernel_build_gives_the_same_bits() {
        if !(std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")) {
            std::eprintln!("no AVX2 + FMA on this CPU: nothing to compare");
            return;
        }
        let bytes = random_model(31, &SynthShape::siren(64, 6)).expect("emit");
        let mut dec = Decoder::new(Model::parse(&bytes).expect("parse"), &random_latent(31, 6))
            .expect("setup");
        let pts = points(31, 32);
        let block: [Vec3; 32] = core::array::from_fn(|i| pts[i]);
        let small: [Vec3; 8] = core::array::from_fn(|i| pts[i]);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<std::vec::Vec<_>>();
        for arithmetic in [Arithmetic::FixedPointValues, Arithmetic::Float] {
            dec.set_arithmetic(arithmetic);
            #[allow(unsafe_code)]
            // SAFETY: AVX2 and FMA were detected above.
            let (fast, (fast_d, fast_g)) = unsafe {
                (
                    dec.distance_block_avx2(&block),
                    dec.distance_gradient_block_avx2(&small, &mut GradientScratch::<8>::new()),
                )
            };
            let slow = dec.distance_block_portable(&block);
            let (slow_d, slow_g) =
                dec.distance_gradient_block_portable(&small, &mut GradientScratch::<8>::new());
            assert_eq!(bits(&fast), bits(&slow), "{arithmetic:?} distances");
            assert_eq!(bits(&fast_d), bits(&slow_d), "{arithmetic:?} gradient-block distances");
            let flat =
                |g: &[Vec3]| g.iter().flat_map(|v| v.iter().copied()).collect::<std::vec::Vec<_>>();
            assert_eq!(bits(&flat(&fast_g)), bits(&flat(&slow_g)), "{arithmetic:?} gradients");
        }
    }

    #[test]
    fn the_shipped_shape_of_model_is_packed_whole_and_a_wider_one_in_part() {
        let bytes = random_model(3, &SynthShape::siren(64, 32)).expect("emit");
        let dec = Decoder::new(Model::parse(&bytes).expect("parse"), &random_latent(3, 32))
            .expect("setup");
        assert_eq!(dec.packed_layers(), 6);
        let bytes = random_model(4, &SynthShape::siren(128, 4)).expect("emit");
        let mut dec = Decoder::new(Model::parse(&bytes).expect("parse"), &random_latent(4, 4))
            .expect("setup");
        assert!((1..6).contains(&dec.packed_layers()), "{}", dec.packed_layers());
        // Packed or not, the same sums: against the f32 layers within the rounding.
        let pts = points(4, 32);
        let block: [Vec3; 32] = core::array::from_fn(|i| pts[i]);
        let fixed = dec.distance_block(&block);
        dec.set_arithmetic(Arithmetic::Float);
        let float = dec.distance_block(&block);
        for (a, b) in fixed.iter().zip(&float) {
            assert!((a - b).abs() < FIXED_SDF_TOL * 4.0, "{a} vs {b}");
        }
    }

    #[test]
    fn models_too_wide_for_the_tape_take_forward_mode() {
        let wide = SynthShape {
            latent_dim: 4,
            template_hidden: std::vec![100, 100, 100],
            deform_hidden: std::vec![100, 100, 100],
            activation: Activation::Sine,
        };
        const { assert!(600 > TAPE_NEURONS) };
        let bytes = random_model(31, &wide).expect("emit");
        let model = Model::parse(&bytes).expect("parse");
        let z = random_latent(31, 4);
        let dec = Decoder::new(model, &z).expect("setup");
        assert!(!dec.reverse_mode());
        for p in points(32, 5) {
            let (d, g) = dec.distance_gradient(&p);
            let (rv, rg) = reference(&model, &z, &p);
            assert!((f64::from(d) - rv).abs() < KERNEL_SDF_TOL);
            let gn = rg.iter().map(|x| x * x).sum::<f64>().sqrt().max(1.0);
            for k in 0..3 {
                assert!((f64::from(g[k]) - rg[k]).abs() / gn < KERNEL_GRAD_TOL);
            }
        }
    }

    #[test]
    fn block_sizes_and_single_points_agree() {
        let bytes = random_model(7, &shape(Activation::Sine, 20, 3)).expect("emit");
        let dec = Decoder::new(Model::parse(&bytes).expect("parse"), &random_latent(7, 3))
            .expect("setup");
        let pts = points(8, 16);
        let block: [Vec3; 16] = core::array::from_fn(|i| pts[i]);
        let (d16, g16) = dec.distance_gradient_block(&block);
        let v16 = dec.distance_block(&block);
        for (i, p) in pts.iter().enumerate() {
            let (d1, g1) = dec.distance_gradient(p);
            assert!((d1 - d16[i]).abs() < 1e-5 && (g1 - g16[i]).norm() < 1e-4);
            assert!((dec.distance(p) - v16[i]).abs() < 1e-5);
        }
        // Batches shorter than their outputs write only their own entries.
        let mut out = [7.0f32; 5];
        dec.distance_batch(&pts[..3], &mut out);
        assert_eq!(out[3], 7.0);
        assert!((out[2] - d16[2]).abs() < 1e-5);
    }

    #[test]
    fn non_finite_points_give_nan_without_touching_neighbours() {
        let bytes = random_model(9, &shape(Activation::Relu, 16, 2)).expect("emit");
        let dec =
            Decoder::new(Model::parse(&bytes).expect("parse"), &[0.05, -0.02]).expect("setup");
        let good = Vec3::new(0.1, 0.2, -0.1);
        let (dg, gg) = dec.distance_gradient(&good);
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let mut block = [good; 8];
            block[3].y = bad;
            let (d, g) = dec.distance_gradient_block(&block);
            assert!(d[3].is_nan() && g[3].iter().all(|c| c.is_nan()));
            for i in [0, 1, 2, 4, 5, 6, 7] {
                assert!((d[i] - dg).abs() < 1e-6 && (g[i] - gg).norm() < 1e-5);
            }
        }
        // Far but finite points: an answer, not a panic.
        let far = Vec3::new(1e6, -1e6, 3e5);
        let _ = dec.distance_gradient(&far);
    }

    #[test]
    fn setup_rejects_bad_latents() {
        let bytes = random_model(10, &shape(Activation::Sine, 16, 3)).expect("emit");
        let model = Model::parse(&bytes).expect("parse");
        assert_eq!(
            Decoder::new(model, &[0.0; 2]).err(),
            Some(SetupError::LatentLength { expected: 3, got: 2 })
        );
        assert_eq!(
            Decoder::new(model, &[0.0, f32::NAN, 0.0]).err(),
            Some(SetupError::NonFiniteLatent)
        );
        let mut dec = Decoder::new(model, &[0.0; 3]).expect("setup");
        let before = dec.distance(&Vec3::zeros());
        assert!(dec.set_latent(&[1.0; 4]).is_err());
        assert_eq!(dec.distance(&Vec3::zeros()), before, "a refused latent changes nothing");
    }

    fn recrc(bytes: &mut [u8]) {
        let n = bytes.len() - 4;
        let crc = crc32(&bytes[..n]);
        bytes[n..].copy_from_slice(&crc.to_le_bytes());
    }

    #[test]
    fn a_hidden_row_beyond_the_integer_phases_gives_nan_not_a_panic() {
        let bytes = random_model(21, &SynthShape::siren(32, 8)).expect("emit");
        let z = random_latent(21, 8);
        let p = Vec3::new(0.1, -0.2, 0.05);
        let offset = {
            let model = Model::parse(&bytes).expect("parse");
            let layer = model.template().layers()[1];
            layer.scales.as_ptr() as usize - bytes.as_ptr() as usize
        };
        let fine = Decoder::new(Model::parse(&bytes).expect("parse"), &z).expect("setup");
        assert!(fine.distance(&p).is_finite());
        // A hidden row scale of 1e6 (the integer phases carry up to ~51 000): the image is
        // valid, the row has no phase map, and every answer is NaN.
        let mut bad = bytes.clone();
        bad[offset..offset + 4].copy_from_slice(&1.0e6f32.to_le_bytes());
        recrc(&mut bad);
        let model = Model::parse(&bad).expect("still a valid image");
        let d = Decoder::new(model, &z).expect("setup");
        assert!(!d.point_major(), "no point-major tables for a row the integers cannot carry");
        assert!(d.distance(&p).is_nan());
        let (v, g) = d.distance_gradient(&p);
        assert!(v.is_nan() && g.iter().all(|c| c.is_nan()));
        let mut out = [0.0f32; 5];
        d.distance_batch(&[p; 5], &mut out);
        assert!(out.iter().all(|v| v.is_nan()));
    }

    #[test]
    fn malformed_images_give_typed_errors() {
        let good = random_model(11, &shape(Activation::Sine, 16, 3)).expect("emit");
        assert!(matches!(Model::parse(&good[..10]), Err(FormatError::Truncated { .. })));
        assert!(matches!(
            Model::parse(&good[..good.len() - 1]),
            Err(FormatError::Truncated { .. })
        ));
        let mut b = good.clone();
        b[0] = b'X';
        assert_eq!(Model::parse(&b), Err(FormatError::BadMagic));
        let mut b = good.clone();
        b[4] = 2;
        assert_eq!(Model::parse(&b), Err(FormatError::UnsupportedVersion(2)));
        let mut b = good.clone();
        let last = b.len() - 10;
        b[last] ^= 1;
        assert!(matches!(Model::parse(&b), Err(FormatError::BadCrc { .. })));
        let mut b = good.clone();
        b[6..8].copy_from_slice(&(MAX_LATENT as u16 + 1).to_le_bytes());
        assert_eq!(Model::parse(&b), Err(FormatError::LatentTooLarge(MAX_LATENT + 1)));
        let mut b = good.clone();
        b[8] = MAX_LAYERS as u8 + 1;
        assert!(matches!(
            Model::parse(&b),
            Err(FormatError::BadLayerCount { net: NetKind::Template, .. })
        ));
        let mut b = good.clone();
        b[11] = 9;
        assert!(matches!(Model::parse(&b), Err(FormatError::UnknownActivation { code: 9, .. })));
        // A hidden width over capacity (template dims start at byte 24: 3, 16, 16, 1).
        let mut b = good.clone();
        b[26..28].copy_from_slice(&(MAX_WIDTH as u16 + 1).to_le_bytes());
        assert!(matches!(Model::parse(&b), Err(FormatError::BadWidth { width: 129, .. })));
        let mut b = good.clone();
        b[24..26].copy_from_slice(&4u16.to_le_bytes());
        assert_eq!(Model::parse(&b), Err(FormatError::BadInterface { net: NetKind::Template }));
        // A NaN point weight, with the CRC fixed up so that the finite check is what fires.
        let mut b = good.clone();
        b[48..52].copy_from_slice(&f32::NAN.to_le_bytes());
        recrc(&mut b);
        assert_eq!(
            Model::parse(&b),
            Err(FormatError::NonFinite { net: NetKind::Template, layer: 0 })
        );
        // Every error reads as a sentence.
        let msg = std::format!("{}", FormatError::BadCrc { stored: 1, computed: 2 });
        assert!(msg.contains("CRC"));
    }

    /// The worked example of onboard/FORMAT.md, byte for byte (header, offsets, CRC).
    #[test]
    fn worked_example_of_format_md() {
        let inv127 = (1.0f64 / 127.0) as f32;
        let t0 = LayerSpec {
            in_dim: 3,
            out_dim: 4,
            point_weights: &[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0],
            scales: &[],
            weights: &[],
            bias: &[0.0, 0.0, 0.0, 0.5],
        };
        let t1 = LayerSpec {
            in_dim: 4,
            out_dim: 1,
            point_weights: &[],
            scales: &[inv127],
            weights: &[64, -64, 32, 127],
            bias: &[-0.1],
        };
        let d0 = LayerSpec {
            in_dim: 5,
            out_dim: 4,
            point_weights: &[0.1, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0],
            scales: &[0.01; 4],
            weights: &[1, 2, 3, 4, 5, 6, 7, 8],
            bias: &[0.0; 4],
        };
        let d1 = LayerSpec {
            in_dim: 4,
            out_dim: 3,
            point_weights: &[],
            scales: &[0.001; 3],
            weights: &[1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0],
            bias: &[0.0; 3],
        };
        let spec = ModelSpec {
            latent_dim: 2,
            template: NetSpec { activation: Activation::Sine, layers: &[t0, t1] },
            deform: NetSpec { activation: Activation::Sine, layers: &[d0, d1] },
        };
        let mut buf = [0u8; 388];
        assert_eq!(encoded_len(&spec), Ok(388));
        assert_eq!(emit(&spec, &mut buf), Ok(388));
        assert_eq!(
            buf[..36],
            [
                0x54, 0x47, 0x51, 0x4d, 1, 0, 2, 0, 2, 0, 2, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x84, 1, 0,
                0, 3, 0, 4, 0, 1, 0, 5, 0, 4, 0, 3, 0
            ]
        );
        assert_eq!(buf[144..148], [0x40, 0xc0, 0x20, 0x7f]);
        assert_eq!(buf[240..244], [1, 2, 0, 0]);
        assert_eq!(buf[256..258], [3, 4]);
        assert_eq!(buf[384..], 0x9929_7E2Fu32.to_le_bytes());
        let m = Model::parse(&buf).expect("parse");
        let offsets = |l: &LayerView<'_>| {
            let base = buf.as_ptr() as usize;
            let at = |s: &[u8]| if s.is_empty() { None } else { Some(s.as_ptr() as usize - base) };
            (at(l.point_weights), at(l.bias), at(l.scales), at(l.weights))
        };
        let t = m.template().layers();
        let d = m.deform().layers();
        assert_eq!(offsets(&t[0]), (Some(48), Some(96), None, None));
        assert_eq!(offsets(&t[1]), (None, Some(128), Some(112), Some(144)));
        assert_eq!(offsets(&d[0]), (Some(160), Some(208), Some(224), Some(240)));
        assert_eq!(offsets(&d[1]), (None, Some(320), Some(304), Some(336)));
        // The per-object bias of the document's z = (1, -1).
        let mut dec = Decoder::new(m, &[1.0, -1.0]).expect("setup");
        // x = 0: D = 0.001 * sin(-0.01) per axis, y = D, T(y) = s . q . sin(P y + b) - 0.1.
        let dy = 0.001 * (-0.01f64).sin();
        let h = [dy.sin(), dy.sin(), dy.sin(), (3.0 * dy + 0.5).sin()];
        let expect =
            f64::from(inv127) * (64.0 * h[0] - 64.0 * h[1] + 32.0 * h[2] + 127.0 * h[3]) - 0.1;
        for (arithmetic, tol) in
            [(Arithmetic::Float, 1e-6), (Arithmetic::FixedPointValues, f64::from(FIXED_SDF_TOL))]
        {
            dec.set_arithmetic(arithmetic);
            let mut out = [0.0f32; 1];
            dec.distance_batch(&[Vec3::zeros()], &mut out);
            assert!(
                (f64::from(out[0]) - expect).abs() < tol,
                "{arithmetic:?}: {} vs {expect}",
                out[0]
            );
        }
    }

    #[test]
    fn emit_rejects_bad_specs() {
        let w = [0.0f32; 6];
        let bad = LayerSpec {
            in_dim: 3,
            out_dim: 2,
            point_weights: &w,
            scales: &[],
            weights: &[],
            bias: &[0.0; 3],
        };
        let out = LayerSpec {
            in_dim: 2,
            out_dim: 1,
            point_weights: &[],
            scales: &[1.0],
            weights: &[1, 2],
            bias: &[0.0],
        };
        let deform0 = LayerSpec {
            in_dim: 3,
            out_dim: 3,
            point_weights: &[0.0; 9],
            scales: &[1.0; 3],
            weights: &[],
            bias: &[0.0; 3],
        };
        let spec = ModelSpec {
            latent_dim: 0,
            template: NetSpec { activation: Activation::Sine, layers: &[bad, out] },
            deform: NetSpec { activation: Activation::Sine, layers: &[deform0] },
        };
        let mut buf = [0u8; 1024];
        assert_eq!(
            emit(&spec, &mut buf),
            Err(EmitError::ArrayLength { net: NetKind::Template, layer: 0 })
        );
        let good0 = LayerSpec { bias: &[0.0; 2], ..bad };
        let spec = ModelSpec {
            template: NetSpec { activation: Activation::Sine, layers: &[good0, out] },
            ..spec
        };
        let n = emit(&spec, &mut buf).expect("minimal model");
        assert!(Model::parse(&buf[..n]).is_ok());
        assert!(matches!(emit(&spec, &mut buf[..n - 1]), Err(EmitError::BufferTooSmall { .. })));
    }

    proptest! {
        #![proptest_config(ProptestConfig {
            cases: 2000,
            rng_seed: proptest::test_runner::RngSeed::Fixed(0x0074_6771),
            ..ProptestConfig::default()
        })]

        #[test]
        fn parse_never_panics_on_arbitrary_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..2048)) {
            let _ = Model::parse(&bytes);
        }

        #[test]
        fn any_single_byte_change_is_detected(at in 0usize..4096, flip in 1u8..=255) {
            let good = random_model(12, &shape(Activation::Sine, 16, 3)).expect("emit");
            let mut b = good.clone();
            let i = at % b.len();
            b[i] ^= flip;
            prop_assert!(Model::parse(&b).is_err());
        }

        #[test]
        fn mutated_images_with_fixed_crc_never_panic(
            edits in proptest::collection::vec((0usize..4096, any::<u8>()), 1..8),
            p in proptest::array::uniform3(-2.0f32..2.0),
        ) {
            let mut b = random_model(13, &shape(Activation::Softplus { beta: 50.0 }, 16, 3)).expect("emit");
            for (at, v) in edits {
                let i = at % (b.len() - 4);
                b[i] = v;
            }
            recrc(&mut b);
            if let Ok(model) = Model::parse(&b) {
                let z: Vec<f32> = (0..model.latent_dim()).map(|i| i as f32 * 0.01).collect();
                let dec = Decoder::new(model, &z).expect("latent of the right size");
                let _ = dec.distance_gradient(&Vec3::new(p[0], p[1], p[2]));
                let _ = dec.distance_block(&[Vec3::new(p[0], p[1], p[2]); 8]);
            }
        }
    }
}
