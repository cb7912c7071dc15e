//! Throughput of the quantized decoder: SDF + gradient (and SDF alone) per point, for block
//! sizes 1 / 4 / 8 / 16, at the default 64-wide nets and the paper's 128-wide nets; and, in
//! the same run, a plain per-point f32 forward over the same (dequantized) weights, the
//! host-reference style of evaluation, for the speed ratio.
//!
//! Run: `cargo bench -p transgrasp-onboard --bench decoder`. Models: `quant::synth` random
//! SIREN models (latent 32, three hidden layers per net).

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use std::hint::black_box;
use transgrasp_onboard::quant::synth::{SplitMix64, SynthShape, random_latent, random_model};
use transgrasp_onboard::quant::{Decoder, Model};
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
    nets: [Vec<(usize, usize, Vec<f32>, Vec<f32>)>; 2],
}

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

    fn run(net: &[(usize, usize, Vec<f32>, Vec<f32>)], x: &[[f32; 4]]) -> Vec<[f32; 4]> {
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
    for width in [64usize, 128] {
        let bytes = random_model(width as u64, &SynthShape::siren(width, LATENT)).expect("model");
        let model = Model::parse(&bytes).expect("parse");
        let z = random_latent(3, LATENT);
        let dec = Decoder::new(model, &z).expect("setup");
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
        g.bench_function("quant_batch_api", |b| {
            let mut d = vec![0.0; POINTS];
            let mut gr = vec![Vec3::zeros(); POINTS];
            b.iter(|| {
                dec.distance_gradient_batch(black_box(&pts), &mut d, &mut gr);
                d[0]
            })
        });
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
        g.finish();
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20).warm_up_time(std::time::Duration::from_millis(500)).measurement_time(std::time::Duration::from_secs(2));
    targets = bench
}
criterion_main!(benches);
