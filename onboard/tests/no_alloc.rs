//! The onboard core allocates nothing: setup and decoder queries run under a counting global
//! allocator and must not touch it. (Its own test binary: the allocator is process-wide.)
//!
//! The counter is per thread, so the test harness's own threads cannot disturb it: each
//! measurement counts the allocations made on the thread that runs the measured code.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use transgrasp_onboard::grasp::GraspPoints;
use transgrasp_onboard::quant::synth::{SynthShape, random_latent, random_model};
use transgrasp_onboard::quant::{Activation, Decoder, Model};
use transgrasp_onboard::refine::{
    Culling, NormalDerivative, RefineConfig, RefinedGrasp, refine_batch, refine_batch_with,
    select_grasp,
};
use transgrasp_onboard::shapes::Scaled;
use transgrasp_onboard::{Sdf, Vec3};
use transgrasp_protocol::gripper::GripperGeometry;

struct CountingAllocator;

thread_local! {
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
}

fn bump() {
    // `try_with`: the thread-local may already be gone while a thread shuts down.
    let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
}

// The workspace denies unsafe code; a global allocator is an unsafe trait, so this test file
// (std only, never part of the onboard library) opts out for these two impls alone.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        bump();
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System.alloc` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        bump();
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        bump();
        // SAFETY: forwarded unchanged; `ptr` and `layout` come from this allocator.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

/// Allocations made on this thread while `f` runs.
fn allocations_during<R>(f: impl FnOnce() -> R) -> (usize, R) {
    let before = ALLOCATIONS.with(Cell::get);
    let r = f();
    (ALLOCATIONS.with(Cell::get) - before, r)
}

#[test]
fn the_counter_sees_allocations() {
    let (n, v) = allocations_during(|| vec![1u8; 100]);
    assert!(n >= 1, "a Vec must be counted");
    assert_eq!(v.len(), 100);
}

#[test]
fn decoder_setup_and_queries_allocate_nothing() {
    // 64 wide: the blocked kernels; 32 wide: the point-major ones (with AVX2, x86-64).
    let cases = [(1, Activation::Sine, 64), (2, Activation::Softplus { beta: 100.0 }, 64)];
    for (seed, act, width) in cases.into_iter().chain([(3, Activation::Sine, 32)]) {
        let shape = SynthShape { activation: act, ..SynthShape::siren(width, 32) };
        // Building the image and the inputs may allocate (host side); what follows may not.
        let image = random_model(seed, &shape).expect("model");
        let latent = random_latent(seed, 32);
        let other = random_latent(seed + 10, 32);
        let points: Vec<Vec3> = (0..37)
            .map(|i| Vec3::new(0.01 * i as f32 - 0.2, 0.3 - 0.013 * i as f32, 0.05))
            .collect();
        let mut distances = vec![0.0f32; points.len()];
        let mut gradients = vec![Vec3::zeros(); points.len()];

        let (count, checksum) = allocations_during(|| {
            let model = Model::parse(&image).expect("parse");
            let mut decoder = Decoder::new(model, &latent).expect("setup");
            let mut sum = decoder.distance(&points[0]) + decoder.distance_gradient(&points[1]).1.x;
            decoder.distance_batch(&points, &mut distances);
            decoder.distance_gradient_batch(&points, &mut distances, &mut gradients);
            decoder.set_latent(&other).expect("second object");
            let block: [Vec3; 8] = core::array::from_fn(|i| points[i]);
            let (d, g) = decoder.distance_gradient_block(&block);
            sum += d[7] + g[0].y + decoder.distance_block(&block)[3];
            // Malformed input and errors allocate nothing either.
            assert!(Model::parse(&image[..image.len() / 2]).is_err());
            assert!(decoder.set_latent(&[f32::NAN; 32]).is_err());
            sum
        });
        assert_eq!(count, 0, "{act:?}, {width} wide: the decoder allocated {count} times");
        assert!(checksum.is_finite());
        assert!(distances.iter().all(|d| d.is_finite()));
    }
}

#[test]
fn setup_and_refinement_of_a_batch_allocate_nothing() {
    let image = random_model(3, &SynthShape::siren(32, 16)).expect("model");
    let latent = random_latent(3, 16);
    // Grasps across the synthetic object (and one invalid), made before the measurement.
    let mut grasps: Vec<GraspPoints> = (0..6)
        .map(|i| {
            let a = i as f32 * 0.5;
            let y = Vec3::new(a.cos(), a.sin(), 0.1);
            GraspPoints { p1: -y * 0.03, p2: y * 0.03, depth: 0.09, approach: Vec3::z() }
        })
        .collect();
    grasps.push(GraspPoints { p1: Vec3::new(f32::NAN, 0.0, 0.0), ..grasps[0] });
    let mut out = vec![RefinedGrasp::default(); grasps.len()];
    let config = RefineConfig { steps: 4, ..RefineConfig::default() };
    let constant = RefineConfig { normal_derivative: NormalDerivative::ConstantNormal, ..config };

    let (count, selected) = allocations_during(|| {
        let model = Model::parse(&image).expect("parse");
        let field = Scaled { inner: Decoder::new(model, &latent).expect("setup"), scale: 0.15 };
        let gripper = GripperGeometry::FRANKA;
        refine_batch(&field, &gripper, &grasps, &config, &mut out).expect("refine");
        refine_batch_with(&field, &gripper, &grasps, &constant, Culling::Off, &mut out)
            .expect("refine, all points");
        select_grasp(&out, &config.weights)
    });
    assert_eq!(count, 0, "refinement allocated {count} times");
    assert!(out.iter().take(6).any(RefinedGrasp::is_valid), "{out:?}");
    assert!(!out[6].is_valid());
    assert!(selected.is_some());
}
