//! Tests of the generators, their fields, meshes, semantics and determinism.

use super::check::{CheckOptions, check_shape};
use super::dataset::{self, DatasetSpec};
use super::*;
use crate::mesh::marching::topology;

/// Sizes (bounding-box diagonal, metres) every base shape of a category falls in; the table in
/// the module docs gives the parameters these follow from.
const MUG_SIZE: (f32, f32) = (0.13, 0.26);
const BOTTLE_SIZE: (f32, f32) = (0.13, 0.23);
const BOWL_SIZE: (f32, f32) = (0.17, 0.32);
/// Tolerance on |grad| = 1 where the field is exact.
const EIKONAL_TOLERANCE: f32 = 1.0e-4;
/// Finite-difference step and tolerance of the gradient check (metres, unitless).
const FD_STEP: f32 = 1.0e-4;
const FD_TOLERANCE: f32 = 2.0e-2;
/// Of 300 random points, at most this many may have a finite difference across the medial axis.
const MAX_KINKS: usize = 6;
/// Coarse resolution for the mesh tests (dev profile), enough to resolve the walls.
const TEST_RESOLUTION: usize = 100;
/// Sign agreement and near error required in the tests (issue 2's bounds).
const MIN_SIGN_AGREEMENT: f64 = 0.999;
const MAX_NEAR_ERROR: f32 = 0.005;
/// Tolerance of dimensions read back from a built shape (metres).
const DIMENSION_TOLERANCE: f32 = 1.0e-5;

fn v(x: f32, y: f32, z: f32) -> Vec3 {
    Vec3::new(x, y, z)
}

fn size_range(c: Category) -> (f32, f32) {
    match c {
        Category::Mug => MUG_SIZE,
        Category::Bottle => BOTTLE_SIZE,
        Category::Bowl => BOWL_SIZE,
    }
}

#[test]
fn category_names_round_trip_and_bad_names_are_errors() {
    for c in Category::ALL {
        assert_eq!(c.to_string().parse::<Category>().unwrap(), c);
        let json = serde_json::to_string(&c).unwrap();
        assert_eq!(json, format!("\"{c}\""));
    }
    assert_eq!("Mugs".parse::<Category>().unwrap(), Category::Mug);
    let err = "cup".parse::<Category>().unwrap_err();
    assert!(err.to_string().contains("mug, bottle, bowl"));
}

#[test]
fn sampled_shapes_validate_and_have_documented_sizes() {
    for c in Category::ALL {
        let (lo, hi) = size_range(c);
        for seed in 0..60 {
            let s = generate(c, seed).unwrap();
            let size = s.size();
            assert!(size >= lo && size <= hi, "{c} seed {seed}: size {size}");
            // The origin is the centre of the bounding box (for mugs: of the body).
            if c == Category::Mug {
                let (bl, bh) = s.sdf().component_bounds(0).unwrap();
                for k in 0..3 {
                    assert!((bl[k] + bh[k]).abs() < DIMENSION_TOLERANCE, "{c} {seed} axis {k}");
                }
            } else {
                let (l, h) = s.bounds();
                for k in 0..3 {
                    assert!((l[k] + h[k]).abs() < DIMENSION_TOLERANCE, "{c} {seed} axis {k}");
                }
            }
        }
    }
}

#[test]
fn parameters_round_trip_through_json_and_rebuild_the_same_field() {
    for c in Category::ALL {
        let s = generate(c, 11).unwrap();
        let json = serde_json::to_string(s.params()).unwrap();
        let back: ShapeParams = serde_json::from_str(&json).unwrap();
        assert_eq!(&back, s.params());
        let t = GeneratedShape::new(back, Augmentation::IDENTITY).unwrap();
        let p = v(0.01, 0.02, 0.003);
        assert_eq!(s.distance(&p), t.distance(&p));
    }
}

#[test]
fn invalid_parameters_are_errors_not_panics() {
    let mut m = MugParams::typical();
    m.wall = f32::NAN;
    assert!(matches!(
        GeneratedShape::new(ShapeParams::Mug(m), Augmentation::IDENTITY),
        Err(ShapeError::InvalidParameter { name: "mug.wall", .. })
    ));
    let mut b = BottleParams::typical();
    b.body_fraction = 0.72;
    b.shoulder_fraction = 0.22;
    assert!(GeneratedShape::new(ShapeParams::Bottle(b), Augmentation::IDENTITY).is_err());
    let bottle = ShapeParams::Bottle(BottleParams::typical());
    let mouth = Augmentation { height: 1.0, mouth: 1.2 };
    assert!(matches!(
        GeneratedShape::new(bottle.clone(), mouth),
        Err(ShapeError::InvalidAugmentation { .. })
    ));
    let zero = Augmentation { height: 0.0, mouth: 1.0 };
    assert!(GeneratedShape::new(bottle, zero).is_err());
}

#[test]
fn mug_field_has_the_right_signs_and_semantics() {
    let p = MugParams::typical();
    let s = GeneratedShape::new(ShapeParams::Mug(p), Augmentation::IDENTITY).unwrap();
    let half = 0.5 * p.height;
    let r_mid = p.rim_radius * (1.0 + p.taper) / 2.0;
    // Cavity centre: outside the solid (in the air of the cup), at about the inner radius.
    let d = s.distance(&v(0.0, 0.0, 0.0));
    assert!(d > 0.0, "{d}");
    // Inside the wall at mid height, on the side away from the handle.
    assert!(s.distance(&v(-(r_mid - 0.5 * p.wall), 0.0, 0.0)) < 0.0);
    // Outer wall at mid height, opposite the handle: outer wall, angle pi.
    let (part, cc) = s.semantics(&v(-r_mid, 0.0, 0.0));
    assert_eq!(part, Part::OuterWall);
    assert!((cc.angle.abs() - std::f32::consts::PI).abs() < 1.0e-5);
    assert!((cc.height - 0.5).abs() < 1.0e-3);
    // Just inside the cavity wall, on the floor, on the rim, under the bottom.
    assert_eq!(s.semantics(&v(0.0, -(r_mid - p.wall), 0.0)).0, Part::InnerWall);
    assert_eq!(s.semantics(&v(0.0, 0.0, -half + p.bottom)).0, Part::InnerWall);
    assert_eq!(s.semantics(&v(0.0, -(p.rim_radius - 0.5 * p.wall), half)).0, Part::Rim);
    assert_eq!(s.semantics(&v(0.0, 0.0, -half)).0, Part::Bottom);
    // The handle's outermost point along +x, at mid attachment height.
    let (lo, hi) = s.bounds();
    let z_mid = -half + 0.5 * (p.handle.upper + p.handle.lower) * p.height;
    let (part, cc) = s.semantics(&v(hi[0], 0.0, z_mid));
    assert_eq!(part, Part::Handle);
    assert!(cc.along_handle.is_some_and(|a| a > 0.2 && a < 0.8), "{cc:?}");
    // The handle reaches as far as its parameter says, and the body is centred.
    let reach = hi[0] - r_mid;
    assert!((reach - p.handle.reach).abs() < 0.1 * p.handle.reach, "reach {reach}");
    // The fillet at the rim takes a little of the radius (less than the wall).
    let r_max = p.rim_radius.max(p.rim_radius * p.taper);
    assert!((lo[0] + r_max).abs() < p.wall, "{} vs {r_max}", lo[0]);
}

#[test]
fn bottle_and_bowl_semantics_follow_the_profile() {
    let p = BottleParams::typical();
    let s = GeneratedShape::new(ShapeParams::Bottle(p), Augmentation::IDENTITY).unwrap();
    let half = 0.5 * p.height;
    assert_eq!(s.semantics(&v(p.radius, 0.0, -half + 0.3 * p.height)).0, Part::Body);
    assert_eq!(s.semantics(&v(0.0, 0.0, half)).0, Part::Lip);
    let z_neck = half
        - p.lip_height
        - 0.3 * (p.height * (1.0 - p.body_fraction - p.shoulder_fraction) - p.lip_height);
    assert_eq!(s.semantics(&v(0.0, p.neck_ratio * p.radius, z_neck)).0, Part::Neck);
    let z_sh = -half + (p.body_fraction + 0.5 * p.shoulder_fraction) * p.height;
    assert_eq!(s.semantics(&v(0.0, 0.7 * p.radius, z_sh)).0, Part::Shoulder);
    assert!(s.distance(&v(0.0, 0.0, 0.0)) < -0.8 * p.radius);

    let b = BowlParams::typical();
    let s = GeneratedShape::new(ShapeParams::Bowl(b), Augmentation::IDENTITY).unwrap();
    let half = 0.5 * b.height;
    assert_eq!(s.semantics(&v(0.0, 0.0, half)).0, Part::InnerWall); // above the floor: nearest is the floor
    assert_eq!(s.semantics(&v(b.rim_radius - 0.5 * b.wall, 0.0, half)).0, Part::Rim);
    assert_eq!(s.semantics(&v(b.rim_radius * 0.98, 0.0, half - 0.01)).0, Part::OuterWall);
    let foot = b.foot.unwrap();
    // Under the foot ring: the ring's outer radius is a share of the flat base.
    let (part, _) = s.semantics(&v(0.0, 0.0, -half));
    assert_ne!(part, Part::Foot, "the base's centre is not on the ring");
    let ring_r = s.sdf().component_bounds(1).map(|(_, h)| h[0] - 0.5 * foot.width).unwrap();
    assert_eq!(s.semantics(&v(ring_r, 0.0, -half)).0, Part::Foot);
}

#[test]
fn fields_are_eikonal_outside_and_gradients_match_finite_differences() {
    use rand::{RngExt, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    for c in Category::ALL {
        for seed in 0..6 {
            let s = generate(c, seed).unwrap();
            let (lo, hi) = s.bounds();
            let (mut tested, mut kinks) = (0, 0);
            while tested < 300 {
                let p = Vec3::from_fn(|k, _| rng.random_range((lo[k] - 0.02)..(hi[k] + 0.02)));
                let (d, g) = s.distance_gradient(&p);
                if d < 2.0 * FD_STEP {
                    continue;
                }
                tested += 1;
                assert!(
                    (g.norm() - 1.0).abs() < EIKONAL_TOLERANCE,
                    "{c} {seed} {p:?} |g|={}",
                    g.norm()
                );
                let fd = Vec3::from_fn(|k, _| {
                    let mut e = Vec3::zeros();
                    e[k] = FD_STEP;
                    (s.distance(&(p + e)) - s.distance(&(p - e))) / (2.0 * FD_STEP)
                });
                // A difference straddling the medial axis (where the gradient jumps, e.g. on
                // the concave side of the handle polyline's vertices) is not a derivative; such
                // points must be rare.
                if (fd - g).norm() >= FD_TOLERANCE {
                    kinks += 1;
                }
            }
            assert!(kinks <= MAX_KINKS, "{c} {seed}: {kinks} of 300 points straddle a kink");
        }
    }
}

#[test]
fn gradients_point_outward_on_the_surface() {
    // On the mesh vertices (the zero set), the gradient is a unit outward normal.
    for c in Category::ALL {
        let s = generate(c, 5).unwrap();
        let mesh = s.mesh(48).unwrap();
        let mut bad = 0;
        for p in mesh.vertices.iter().step_by(7) {
            let (_, g) = s.distance_gradient(&v(p[0], p[1], p[2]));
            if (g.norm() - 1.0).abs() > 1.0e-3 {
                bad += 1;
            }
        }
        assert_eq!(bad, 0, "{c}: {bad} surface points without a unit gradient");
    }
}

#[test]
fn meshes_are_closed_manifolds_and_match_the_field() {
    let opts = CheckOptions { uniform_points: 3000, near_points: 3000, near_band: 0.005, seed: 1 };
    for c in Category::ALL {
        for seed in [0u64, 1] {
            let s = generate(c, seed).unwrap();
            let res = s.recommended_resolution(TEST_RESOLUTION);
            let mesh = s.mesh(res).unwrap();
            let t = topology(&mesh);
            assert!(t.is_closed_manifold(), "{c} {seed}: {t:?}");
            let r = check_shape(&s, &mesh, &opts).unwrap();
            let agree = r.sign_agree as f64 / r.sign_total as f64;
            assert!(agree >= MIN_SIGN_AGREEMENT, "{c} {seed}: {r:?}");
            assert!(r.near_max_error <= MAX_NEAR_ERROR, "{c} {seed}: {r:?}");
        }
    }
}

#[test]
fn non_round_and_augmented_shapes_mesh_and_match() {
    let opts = CheckOptions { uniform_points: 3000, near_points: 3000, near_band: 0.005, seed: 2 };
    let mut cases = Vec::new();
    for cs in [
        CrossSection::Elliptic { aspect: 0.5, corner: 0.5 },
        CrossSection::RoundedSquare { corner: 0.3 },
    ] {
        let mut b = BottleParams::typical();
        b.cross_section = cs;
        cases.push((ShapeParams::Bottle(b), Augmentation { height: 1.4, mouth: 1.0 }));
    }
    cases.push((ShapeParams::Mug(MugParams::typical()), Augmentation { height: 0.7, mouth: 0.7 }));
    cases.push((ShapeParams::Mug(MugParams::typical()), Augmentation { height: 1.0, mouth: 1.4 }));
    cases
        .push((ShapeParams::Bowl(BowlParams::typical()), Augmentation { height: 1.0, mouth: 0.7 }));
    for (params, aug) in cases {
        let s = GeneratedShape::new(params.clone(), aug).unwrap();
        let mesh = s.mesh(s.recommended_resolution(TEST_RESOLUTION)).unwrap();
        let t = topology(&mesh);
        assert!(t.is_closed_manifold(), "{params:?} {aug:?}: {t:?}");
        let r = check_shape(&s, &mesh, &opts).unwrap();
        assert!(
            r.sign_agree as f64 / r.sign_total as f64 >= MIN_SIGN_AGREEMENT
                && r.near_max_error <= MAX_NEAR_ERROR,
            "{params:?} {aug:?}: {r:?}"
        );
    }
}

#[test]
fn augmentation_scales_height_and_mouth() {
    let p = MugParams::typical();
    let base = GeneratedShape::new(ShapeParams::Mug(p), Augmentation::IDENTITY).unwrap();
    let tall =
        GeneratedShape::new(ShapeParams::Mug(p), Augmentation { height: 1.4, mouth: 1.0 }).unwrap();
    let wide =
        GeneratedShape::new(ShapeParams::Mug(p), Augmentation { height: 1.0, mouth: 1.2 }).unwrap();
    let body = |s: &GeneratedShape| s.sdf().component_bounds(0).unwrap();
    let (bl, bh) = body(&base);
    let (tl, th) = body(&tall);
    assert!(((th[2] - tl[2]) - 1.4 * (bh[2] - bl[2])).abs() < DIMENSION_TOLERANCE);
    // The rim (top) radius grows by the mouth factor, the bottom radius stays.
    let half = 0.5 * p.height;
    let rim_r = |s: &GeneratedShape| {
        // Outermost radius 1 mm below the top: scan inwards along -x in 0.01 mm steps.
        (0..20_000)
            .map(|k| 0.2 - k as f32 * 1.0e-5)
            .find(|&x| s.distance(&v(-x, 0.0, half - 0.001)) < 0.0)
            .unwrap_or(0.0)
    };
    let ratio = rim_r(&wide) / rim_r(&base);
    assert!((ratio - 1.2).abs() < 0.01, "{ratio}");
    assert!(
        (base.distance(&v(-p.rim_radius * p.taper, 0.0, -half + 0.02))
            - wide.distance(&v(-p.rim_radius * p.taper, 0.0, -half + 0.02)))
        .abs()
            < 0.002
    );
}

#[test]
fn dataset_plan_follows_the_reference_and_keeps_bases_out_of_both_splits() {
    for c in Category::ALL {
        let spec = DatasetSpec::reference(c, 9);
        let plan = dataset::plan(&spec);
        let (train, test) = dataset::reference_split(c);
        assert_eq!(plan.len(), train + test);
        assert_eq!(plan.iter().filter(|p| p.split == dataset::Split::Test).count(), test);
        let train_bases: std::collections::BTreeSet<_> =
            plan.iter().filter(|p| p.split == dataset::Split::Train).map(|p| p.base).collect();
        assert!(
            plan.iter()
                .filter(|p| p.split == dataset::Split::Test)
                .all(|p| !train_bases.contains(&p.base))
        );
        // Base shapes: 100 mugs, 218 bottles, 107 bowls as in REFERENCE's counts.
        let bases: std::collections::BTreeSet<_> = plan.iter().map(|p| p.base).collect();
        let expected = match c {
            Category::Mug => 100,
            Category::Bottle => 218,
            Category::Bowl => 107,
        };
        assert_eq!(bases.len(), expected);
    }
}

#[test]
fn test_objects_are_each_another_held_out_instance_with_the_variants_in_turn() {
    for c in Category::ALL {
        let spec = DatasetSpec {
            category: c,
            count: 240 + 3,
            test: 3,
            seed: 0,
            resolution: None,
            augment: true,
        };
        let objects = dataset::test_objects(&spec, 12);
        assert_eq!(objects.len(), 12);
        let bases: std::collections::BTreeSet<_> = objects.iter().map(|p| p.base).collect();
        assert_eq!(bases.len(), 12, "{c}: one object per base shape");
        let train_bases: std::collections::BTreeSet<_> = dataset::plan(&spec)
            .iter()
            .filter(|p| p.split == dataset::Split::Train)
            .map(|p| p.base)
            .collect();
        assert!(
            objects
                .iter()
                .all(|p| !train_bases.contains(&p.base) && p.split == dataset::Split::Test)
        );
        let variants = super::augment::Augmentation::variants(c);
        for (k, p) in objects.iter().enumerate() {
            assert_eq!(p.augmentation, variants[k % variants.len()], "{c} object {k}");
            assert_eq!(p.base_seed, dataset::base_seed(spec.seed, p.base));
        }
        assert!(objects[0].augmentation.is_identity());
        // A prefix does not depend on how many are asked for, nor on the spec's own test count.
        let fewer = dataset::test_objects(&DatasetSpec { count: 240 + 7, test: 7, ..spec }, 5);
        assert_eq!(fewer[..], objects[..5]);
    }
}

fn temp_dir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("transgrasp-shapes-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn same_seed_gives_the_same_bytes() {
    let spec = DatasetSpec {
        category: Category::Mug,
        count: 4,
        test: 1,
        seed: 42,
        resolution: Some(40),
        augment: true,
    };
    let (a, b) = (temp_dir("a"), temp_dir("b"));
    let ma = dataset::generate_dataset(&spec, &a, &|| {}).unwrap();
    let mb = dataset::generate_dataset(&spec, &b, &|| {}).unwrap();
    assert_eq!(ma, mb);
    let mut files: Vec<String> = ma.shapes.iter().map(|s| s.file.clone()).collect();
    files.push(dataset::MANIFEST_FILE.to_string());
    for f in &files {
        let (x, y) = (std::fs::read(a.join(f)).unwrap(), std::fs::read(b.join(f)).unwrap());
        assert!(!x.is_empty());
        assert_eq!(x, y, "{f} differs");
    }
    // A different seed gives different shapes.
    let other = dataset::plan(&DatasetSpec { seed: 43, ..spec });
    assert_ne!(other[0].base_seed, ma.shapes[0].base_seed);
    // The manifest parses back and rebuilds the shapes.
    let text = std::fs::read_to_string(a.join(dataset::MANIFEST_FILE)).unwrap();
    let parsed: dataset::Manifest = serde_json::from_str(&text).unwrap();
    assert_eq!(parsed.shapes[1].augmentation, Augmentation { height: 0.7, mouth: 1.0 });
    let rebuilt = generate(Category::Mug, parsed.shapes[0].base_seed).unwrap();
    assert_eq!(rebuilt.params(), &parsed.shapes[0].params);
    let _ = std::fs::remove_dir_all(&a);
    let _ = std::fs::remove_dir_all(&b);
}
