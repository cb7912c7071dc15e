//! Throughput of the quantized decoder: SDF + gradient (and SDF alone) per point, for block
//! sizes 1 / 4 / 8 / 16, at the default 64-wide nets and the paper's 128-wide nets; and, in
//! the same run, a plain per-point f32 forward over the same (dequantized) weights, the
//! host-reference style of evaluation, for the speed ratio.
//!
//! Run: `cargo bench -p transgrasp-onboard --bench decoder`. Models: `quant::synth` random
//! SIREN models (latent 32, three hidden layers per net).

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group};
use std::hint::black_box;
use transgrasp_onboard::quant::synth::{SplitMix64, SynthShape, random_latent, random_model};
use transgrasp_onboard::quant::{Decoder, Model, kernels};
use transgrasp_onboard::{Sdf, Vec3};

const POINTS: usize = 1024;
const LATENT: usize = 32;

fn points(seed: u64) -> Vec<Vec3> {
    let mut rng = SplitMix64::new(seed);
    (0..POINTS).map(|_| Vec3::new(rng.uniform(0.5), rng.uniform(0.5), rng.uniform(0.5))).collect()
}

/// A plain f32 MLP over dequantized weights: per point, matrix-vector products, three
/// forward-mode tangents, `f32::sin_cos`. The host's reference forward does the same.
struct FloatReference {
    nets: [Vec<RefLayer>; 2],
}

/// (in, out, weights `[out][in]`, bias).
type RefLayer = (usize, usize, Vec<f32>, Vec<f32>);

impl FloatReference {
    fn new(model: &Model<'_>, z: &[f32]) -> Self {
        let net = |n: &transgrasp_onboard::quant::NetView<'_>, deform: bool| {
            n.layers()
                .iter()
                .enumerate()
                .map(|(i, l)| {
                    let mut bias: Vec<f32> = l.biases().collect();
                    let w: Vec<f32> = if i == 0 {
                        if deform {
                            for ((b, row), s) in bias.iter_mut().zip(l.rows()).zip(l.row_scales()) {
                                *b += s * row
                                    .iter()
                                    .zip(z)
                                    .map(|(&q, zz)| f32::from(q as i8) * zz)
                                    .sum::<f32>();
                            }
                        }
                        l.point_rows().flatten().collect()
                    } else {
                        l.rows()
                            .zip(l.row_scales())
                            .flat_map(|(row, s)| {
                                row[..l.in_dim].iter().map(move |&q| f32::from(q as i8) * s)
                            })
                            .collect()
                    };
                    let in_dim = if i == 0 { 3 } else { l.in_dim };
                    (in_dim, l.out_dim, w, bias)
                })
                .collect()
        };
        Self { nets: [net(model.deform(), true), net(model.template(), false)] }
    }

    fn run(net: &[RefLayer], x: &[[f32; 4]]) -> Vec<[f32; 4]> {
        let mut cur = x.to_vec();
        for (i, (in_dim, _out, w, b)) in net.iter().enumerate() {
            let mut next: Vec<[f32; 4]> = w
                .chunks_exact(*in_dim)
                .zip(b)
                .map(|(row, bias)| {
                    let mut h = [*bias, 0.0, 0.0, 0.0];
                    for (wj, a) in row.iter().zip(&cur) {
                        for c in 0..4 {
                            h[c] += wj * a[c];
                        }
                    }
                    h
                })
                .collect();
            if i + 1 < net.len() {
                for h in &mut next {
                    let (s, c) = h[0].sin_cos();
                    *h = [s, h[1] * c, h[2] * c, h[3] * c];
                }
            }
            cur = next;
        }
        cur
    }

    fn sdf_gradient(&self, p: &Vec3) -> (f32, Vec3) {
        let x = [[p.x, 1.0, 0.0, 0.0], [p.y, 0.0, 1.0, 0.0], [p.z, 0.0, 0.0, 1.0]];
        let d = Self::run(&self.nets[0], &x);
        let y: Vec<[f32; 4]> = x
            .iter()
            .zip(&d)
            .map(|(a, b)| [a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3]])
            .collect();
        let t = Self::run(&self.nets[1], &y);
        (t[0][0], Vec3::new(t[0][1], t[0][2], t[0][3]))
    }
}

/// The fixed-point alternative to the f32-activation kernel, for the number-format choice:
/// int16 activations (per-block scale), int8 weights, i32 accumulators, then the requantization
/// every layer needs (to f32, scale, bias, activation, back to int16 with a fresh block scale).
/// `N` lanes = points x columns.
fn fixed_layer<const N: usize>(
    weights: &[u8],
    stride: usize,
    scales: &[f32],
    bias: &[f32],
    in_scale: f32,
    input: &[[i16; N]],
    out: &mut [[i16; N]],
) -> f32 {
    let mut wide = [[0.0f32; N]; 128];
    for (((o, row), s), b) in
        wide.iter_mut().zip(weights.chunks_exact(stride)).zip(scales).zip(bias)
    {
        let mut acc = [0i32; N];
        for (a, &q) in input.iter().zip(row) {
            let w = i32::from(q as i8);
            for (s, x) in acc.iter_mut().zip(a) {
                *s += w * i32::from(*x);
            }
        }
        for (ov, a) in o.iter_mut().zip(acc) {
            *ov = kernels::sincos(a as f32 * s * in_scale + b).0;
        }
    }
    let max = wide.iter().flatten().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-30);
    let inv = 32767.0 / max;
    for (o, w) in out.iter_mut().zip(&wide) {
        for (ov, v) in o.iter_mut().zip(w) {
            *ov = (v * inv).round() as i16;
        }
    }
    max / 32767.0
}

/// The same layer with the decoder's f32 kernel (int8 weights, f32 lanes).
fn float_layer<const P: usize, const C: usize>(
    weights: &[u8],
    stride: usize,
    scales: &[u8],
    bias: &[f32],
    input: &[[[f32; P]; C]],
    out: &mut [[[f32; P]; C]],
) {
    kernels::dense_i8(weights, stride, scales, input, out);
    kernels::add_bias(out, bias.iter().copied());
    kernels::activate(transgrasp_onboard::quant::Activation::Sine, out);
}

fn bench_number_format(c: &mut Criterion) {
    const W: usize = 64;
    let mut rng = SplitMix64::new(9);
    let weights: Vec<u8> = (0..W * W).map(|_| rng.uniform(127.0) as i8 as u8).collect();
    let scales: Vec<f32> = (0..W).map(|_| 0.3 / 127.0).collect();
    let scale_bytes: Vec<u8> = scales.iter().flat_map(|s| s.to_le_bytes()).collect();
    let bias: Vec<f32> = (0..W).map(|_| rng.uniform(1.0)).collect();
    let mut g = c.benchmark_group("layer64_number_format");
    // One 64x64 sine layer on an 8-point block with the 3 tangents (32 lanes per channel).
    g.throughput(Throughput::Elements((W * W * 32) as u64));
    let input_f = vec![[[0.1f32; 8]; 4]; W];
    let mut out_f = vec![[[0.0f32; 8]; 4]; W];
    g.bench_function("int8w_f32act_grad", |b| {
        b.iter(|| {
            float_layer::<8, 4>(&weights, W, &scale_bytes, &bias, black_box(&input_f), &mut out_f);
            out_f[3][1][2]
        })
    });
    let input_i = vec![[1000i16; 32]; W];
    let mut out_i = vec![[0i16; 32]; W];
    g.bench_function("int8w_int16act_grad", |b| {
        b.iter(|| {
            fixed_layer::<32>(&weights, W, &scales, &bias, 1e-4, black_box(&input_i), &mut out_i)
        })
    });
    g.finish();
}

fn blocks<const P: usize>(dec: &Decoder<'_>, pts: &[Vec3], grad: bool) -> f32 {
    let mut acc = 0.0;
    for c in pts.chunks_exact(P) {
        let block: [Vec3; P] = core::array::from_fn(|i| c[i]);
        if grad {
            let (d, g) = dec.distance_gradient_block(black_box(&block));
            acc += d[0] + g[P - 1].x;
        } else {
            acc += dec.distance_block(black_box(&block))[0];
        }
    }
    acc
}

fn bench(c: &mut Criterion) {
    let pts = points(1);
    // 32: the shipped width (the point-major kernels, where the CPU has AVX2).
    for width in [32usize, 64, 128] {
        let bytes = random_model(width as u64, &SynthShape::siren(width, LATENT)).expect("model");
        let model = Model::parse(&bytes).expect("parse");
        let z = random_latent(3, LATENT);
        let dec = Decoder::new(model, &z).expect("setup");
        // The same decoder through the blocked kernels, where the point-major ones apply.
        let blocked = dec.point_major().then(|| {
            let mut d = dec.clone();
            d.set_point_major(false);
            d
        });
        let reference = FloatReference::new(&model, &z);

        let mut g = c.benchmark_group(format!("sdf_grad_w{width}"));
        g.throughput(Throughput::Elements(POINTS as u64));
        g.bench_function(BenchmarkId::new("quant_block", 1), |b| {
            b.iter(|| blocks::<1>(&dec, &pts, true))
        });
        g.bench_function(BenchmarkId::new("quant_block", 4), |b| {
            b.iter(|| blocks::<4>(&dec, &pts, true))
        });
        g.bench_function(BenchmarkId::new("quant_block", 8), |b| {
            b.iter(|| blocks::<8>(&dec, &pts, true))
        });
        g.bench_function(BenchmarkId::new("quant_block", 16), |b| {
            b.iter(|| blocks::<16>(&dec, &pts, true))
        });
        for (name, dec) in
            [("quant_batch_api", Some(&dec)), ("quant_batch_blocked", blocked.as_ref())]
        {
            let Some(dec) = dec else { continue };
            g.bench_function(name, |b| {
                let mut d = vec![0.0; POINTS];
                let mut gr = vec![Vec3::zeros(); POINTS];
                b.iter(|| {
                    dec.distance_gradient_batch(black_box(&pts), &mut d, &mut gr);
                    d[0]
                })
            });
        }
        g.bench_function("f32_reference", |b| {
            b.iter(|| pts.iter().map(|p| reference.sdf_gradient(black_box(p)).0).sum::<f32>())
        });
        g.finish();

        let mut g = c.benchmark_group(format!("sdf_w{width}"));
        g.throughput(Throughput::Elements(POINTS as u64));
        g.bench_function(BenchmarkId::new("quant_block", 1), |b| {
            b.iter(|| blocks::<1>(&dec, &pts, false))
        });
        g.bench_function(BenchmarkId::new("quant_block", 8), |b| {
            b.iter(|| blocks::<8>(&dec, &pts, false))
        });
        g.bench_function(BenchmarkId::new("quant_block", 16), |b| {
            b.iter(|| blocks::<16>(&dec, &pts, false))
        });
        for (name, dec) in
            [("quant_batch_api", Some(&dec)), ("quant_batch_blocked", blocked.as_ref())]
        {
            let Some(dec) = dec else { continue };
            g.bench_function(name, |b| {
                let mut d = vec![0.0; POINTS];
                b.iter(|| {
                    dec.distance_batch(black_box(&pts), &mut d);
                    d[0]
                })
            });
        }
        g.finish();
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20).warm_up_time(std::time::Duration::from_millis(500)).measurement_time(std::time::Duration::from_secs(2));
    targets = bench, bench_number_format
}
/// Instruction counting: `DECODER_CALLGRIND=<grad|sdf|ref>:<width>:<points>` runs exactly that
/// many SDF(+gradient) evaluations in 8-point blocks (or through the f32 reference) and exits,
/// so that `valgrind --tool=callgrind` totals at two point counts give instructions per point.
fn count_mode(spec: &str) -> Option<f32> {
    let mut it = spec.split(':');
    let (mode, width, n) =
        (it.next()?, it.next()?.parse::<usize>().ok()?, it.next()?.parse::<usize>().ok()?);
    let bytes = random_model(width as u64, &SynthShape::siren(width, LATENT)).ok()?;
    let model = Model::parse(&bytes).ok()?;
    let z = random_latent(3, LATENT);
    let dec = Decoder::new(model, &z).ok()?;
    let reference = FloatReference::new(&model, &z);
    let mut rng = SplitMix64::new(5);
    let pts: Vec<Vec3> =
        (0..n).map(|_| Vec3::new(rng.uniform(0.5), rng.uniform(0.5), rng.uniform(0.5))).collect();
    Some(match mode {
        "grad" => blocks::<8>(&dec, &pts, true),
        "sdf" => blocks::<8>(&dec, &pts, false),
        _ => pts.iter().map(|p| reference.sdf_gradient(black_box(p)).0).sum(),
    })
}

fn main() {
    if let Ok(spec) = std::env::var("DECODER_CALLGRIND") {
        println!("{spec}: checksum {:?}", count_mode(&spec));
        return;
    }
    benches();
    Criterion::default().configure_from_args().final_summary();
}
