//! Measures the grasp-geometry conversions on analytic shapes (docs/MEASUREMENTS.md, issue 3):
//! - the g -> (R, t) -> g round trip (Algorithm 2 then Algorithm 1) on random antipodal grasps on
//!   spheres, boxes and cylinders (lying across the fingers and standing along the approach);
//! - the same with the paper's plain 100-step sweep (no bisection), for comparison.
//!
//! Each grasp is built so its contacts are what Algorithm 1 must find (antipodal through the
//! shape's centre or axis, approach perpendicular to the closing line, the contact band centred
//! on the contact line or covering the whole finger), so the error is Algorithm 1's recovery
//! error of known contacts. Deterministic (seeded SplitMix64).
//!
//! Run: `cargo run --release -p transgrasp-onboard --example grasp_geometry`.

use transgrasp_onboard::grasp::{ContactSearch, GraspPoints, grasp_points_from_pose};
use transgrasp_onboard::gripper_points::SplitMix64;
use transgrasp_onboard::sdf::Sphere;
use transgrasp_onboard::shapes::{Cuboid, Cylinder};
use transgrasp_onboard::{Sdf, Vec3};
use transgrasp_protocol::gripper::GripperGeometry;

const TRIALS: usize = 1000;

struct Stats {
    n: usize,
    failures: usize,
    max_point: f32,
    sum_point: f32,
    max_depth: f32,
    max_approach: f32,
}

impl Stats {
    fn new() -> Self {
        Stats {
            n: 0,
            failures: 0,
            max_point: 0.0,
            sum_point: 0.0,
            max_depth: 0.0,
            max_approach: 0.0,
        }
    }
}

fn unit(rng: &mut SplitMix64) -> Vec3 {
    loop {
        let v = Vec3::new(rng.next_f32() - 0.5, rng.next_f32() - 0.5, rng.next_f32() - 0.5);
        if v.norm() > 0.1 && v.norm() < 0.5 {
            return v.normalize();
        }
    }
}

fn perpendicular(rng: &mut SplitMix64, y: &Vec3) -> Vec3 {
    loop {
        let a = unit(rng);
        let v = a - y * a.dot(y);
        if v.norm() > 0.2 {
            return v.normalize();
        }
    }
}

fn uniform(rng: &mut SplitMix64, lo: f32, hi: f32) -> f32 {
    lo + (hi - lo) * rng.next_f32()
}

fn measure<S: Sdf + ?Sized>(
    sdf: &S,
    g: &GraspPoints,
    gripper: &GripperGeometry,
    search: &ContactSearch,
    s: &mut Stats,
) {
    s.n += 1;
    let Ok(pose) = g.to_pose() else {
        s.failures += 1;
        return;
    };
    match grasp_points_from_pose(sdf, gripper, &pose, search) {
        Ok(back) => {
            let e = (back.p1 - g.p1).norm().max((back.p2 - g.p2).norm());
            s.max_point = s.max_point.max(e);
            s.sum_point += e;
            s.max_depth = s.max_depth.max((back.depth - g.depth).abs());
            let cos = back.approach.normalize().dot(&g.approach.normalize()).clamp(-1.0, 1.0);
            s.max_approach = s.max_approach.max(cos.acos());
        }
        Err(_) => s.failures += 1,
    }
}

type Case = Box<dyn Fn(&mut SplitMix64, &GripperGeometry) -> (Box<dyn Sdf>, GraspPoints)>;

fn main() {
    let gripper = GripperGeometry::FRANKA;
    let (base, tip) = (gripper.finger_base_z, gripper.finger_tip_z);
    let mid = 0.5 * (base + tip);
    let cases: Vec<(&str, Case)> = vec![
        (
            "sphere r 5-20 mm, random centre/closing/approach/depth",
            Box::new(move |rng, _| {
                let r = uniform(rng, 0.005, 0.02);
                let c = Vec3::new(
                    uniform(rng, -0.1, 0.1),
                    uniform(rng, -0.1, 0.1),
                    uniform(rng, -0.1, 0.1),
                );
                let y = unit(rng);
                let v = perpendicular(rng, &y);
                let depth = uniform(rng, base + r + 0.001, tip - r - 0.001);
                let g = GraspPoints { p1: c - y * r, p2: c + y * r, depth, approach: v };
                (Box::new(Sphere { center: c, radius: r }) as Box<dyn Sdf>, g)
            }),
        ),
        (
            "box faces 20-70 mm apart, approach in the face plane, whole finger touching",
            Box::new(move |rng, _| {
                let hy = uniform(rng, 0.01, 0.035);
                let b = Cuboid { center: Vec3::zeros(), half_extents: Vec3::new(0.1, hy, 0.1) };
                let theta = uniform(rng, 0.0, std::f32::consts::TAU);
                let v = Vec3::new(theta.cos(), 0.0, theta.sin());
                let (x, z) = (uniform(rng, -0.05, 0.05), uniform(rng, -0.05, 0.05));
                let g = GraspPoints {
                    p1: Vec3::new(x, -hy, z),
                    p2: Vec3::new(x, hy, z),
                    depth: mid,
                    approach: v,
                };
                (Box::new(b) as Box<dyn Sdf>, g)
            }),
        ),
        (
            "cylinder r 5-20 mm lying across the fingers (approach perpendicular to the axis)",
            Box::new(move |rng, _| {
                let r = uniform(rng, 0.005, 0.02);
                let axis = unit(rng);
                let c = Vec3::new(
                    uniform(rng, -0.1, 0.1),
                    uniform(rng, -0.1, 0.1),
                    uniform(rng, -0.1, 0.1),
                );
                let cyl = Cylinder { center: c, axis, radius: r, half_height: 0.2 };
                let y = perpendicular(rng, &axis);
                let v = axis.cross(&y).normalize();
                let along = uniform(rng, -0.05, 0.05);
                let depth = uniform(rng, base + r + 0.001, tip - r - 0.001);
                let o = c + axis * along;
                let g = GraspPoints { p1: o - y * r, p2: o + y * r, depth, approach: v };
                (Box::new(cyl) as Box<dyn Sdf>, g)
            }),
        ),
        (
            "cylinder r 10-35 mm standing along the approach, whole finger touching",
            Box::new(move |rng, _| {
                let r = uniform(rng, 0.01, 0.035);
                let axis = unit(rng);
                let c = Vec3::new(
                    uniform(rng, -0.1, 0.1),
                    uniform(rng, -0.1, 0.1),
                    uniform(rng, -0.1, 0.1),
                );
                let cyl = Cylinder { center: c, axis, radius: r, half_height: 0.1 };
                let y = perpendicular(rng, &axis);
                let sign = if rng.next_f32() < 0.5 { -1.0 } else { 1.0 };
                let o = c + axis * uniform(rng, -0.03, 0.03);
                let g =
                    GraspPoints { p1: o - y * r, p2: o + y * r, depth: mid, approach: axis * sign };
                (Box::new(cyl) as Box<dyn Sdf>, g)
            }),
        ),
    ];
    let searches = [
        ("sweep 100 steps + 30 bisections (default)", ContactSearch::default()),
        (
            "sweep 100 steps, no bisection (the paper)",
            ContactSearch { bisection_iterations: 0, ..ContactSearch::default() },
        ),
    ];
    println!("g -> (R, t) -> g round trip, Franka gripper, {TRIALS} grasps per shape");
    println!(
        "| shape | search | failures | max point error (m) | mean point error (m) | max depth error (m) | max approach error (rad) |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- |");
    for (name, make) in &cases {
        for (sname, search) in &searches {
            let mut rng = SplitMix64::new(2026);
            let mut s = Stats::new();
            for _ in 0..TRIALS {
                let (sdf, g) = make(&mut rng, &gripper);
                measure(&*sdf, &g, &gripper, search, &mut s);
            }
            let ok = (s.n - s.failures).max(1) as f32;
            println!(
                "| {name} | {sname} | {} / {} | {:.2e} | {:.2e} | {:.2e} | {:.2e} |",
                s.failures,
                s.n,
                s.max_point,
                s.sum_point / ok,
                s.max_depth,
                s.max_approach
            );
        }
    }
}
