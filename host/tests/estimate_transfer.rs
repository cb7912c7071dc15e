//! Transfer of grasps between two generated instances with a known correspondence lands on the
//! same part: a mug and its height-augmented copy, whose exact correspondence is the map of each
//! bounding box onto the unit cube (height augmentation scales z from the bottom, x and y stay).

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use transgrasp::shapes::{Augmentation, Category, GeneratedShape, ShapeParams};
use transgrasp::transfer::{
    TargetSurface, TemplateMap, TransferOptions, direct_mapping, source_to_template, transfer,
};
use transgrasp_onboard::grasp::GraspPoints;
use transgrasp_onboard::{Sdf, Vec3};

/// Share of transferred contacts that must land on the source contact's part.
const MIN_SAME_PART: f32 = 0.9;
/// Mesh resolution of both instances (cells along the longest side).
const RESOLUTION: usize = 72;

/// Shape space (object frame / size) -> the unit cube of the instance's bounding box.
struct BoxMap {
    lo: [f32; 3],
    hi: [f32; 3],
    size: f32,
}

impl BoxMap {
    fn of(shape: &GeneratedShape) -> Self {
        let (lo, hi) = shape.bounds();
        Self { lo, hi, size: shape.size() }
    }
}

impl TemplateMap for BoxMap {
    fn to_template(&self, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
        points
            .iter()
            .map(|p| [0, 1, 2].map(|k| (p[k] * self.size - self.lo[k]) / (self.hi[k] - self.lo[k])))
            .collect()
    }
}

#[test]
fn transferred_grasps_land_on_the_same_part() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let params = ShapeParams::sample(Category::Mug, &mut rng);
    let source = GeneratedShape::new(params.clone(), Augmentation::IDENTITY).unwrap();
    let target = GeneratedShape::new(params, Augmentation { height: 1.3, mouth: 1.0 }).unwrap();
    let src_mesh = source.mesh(RESOLUTION).unwrap();
    let tgt_mesh = target.mesh(RESOLUTION).unwrap();
    // Source grasps: random pairs of source surface points (vertices), approach along x.
    let mut grasps = Vec::new();
    while grasps.len() < 200 {
        let a = src_mesh.vertices[rng.random_range(0..src_mesh.vertices.len())];
        let b = src_mesh.vertices[rng.random_range(0..src_mesh.vertices.len())];
        let g = GraspPoints {
            p1: Vec3::from(a),
            p2: Vec3::from(b),
            depth: 0.09,
            approach: Vec3::new(0.3, 0.2, -0.93).normalize(),
        };
        if g.width() > 0.01 && g.to_pose().is_ok() {
            grasps.push(g);
        }
    }
    let s_src = source.size();
    let s_tgt = target.size();
    let template = source_to_template(&BoxMap::of(&source), &grasps, s_src).unwrap();
    let tgt_pts: Vec<[f32; 3]> =
        tgt_mesh.vertices.iter().map(|v| [v[0] / s_tgt, v[1] / s_tgt, v[2] / s_tgt]).collect();
    let surface = TargetSurface::new(&BoxMap::of(&target), tgt_pts).unwrap();
    // The paper's transfer: each contact is the matched surface point itself (the default
    // keeps the template's closing direction through the pair's midpoint instead, which moves
    // these random, far from antipodal pairs off the surface).
    let matched = TransferOptions { keep_closing_direction: false, ..TransferOptions::default() };
    let out = transfer(&template, &surface, s_tgt, &matched).unwrap();
    assert!(out.grasps.len() >= 190, "kept {} of 200", out.grasps.len());
    let (mut same, mut total) = (0usize, 0usize);
    for (g, &i) in out.grasps.iter().zip(&out.source_index) {
        let src = grasps[i];
        for (p_t, p_s) in [(g.p1, src.p1), (g.p2, src.p2)] {
            let (part_t, _) = target.semantics(&p_t);
            let (part_s, _) = source.semantics(&p_s);
            same += usize::from(part_t == part_s);
            total += 1;
            // The contact sits on the target's surface.
            assert!(target.sdf().distance(&p_t).abs() < 0.003);
        }
        assert_eq!(g.depth, src.depth);
        assert_eq!(g.approach, src.approach);
    }
    let share = same as f32 / total as f32;
    assert!(share >= MIN_SAME_PART, "only {share} of the contacts kept their part");

    // Direct mapping scales by the size ratio: a point of the source's side wall does not land
    // on the taller target's surface in general, which is what transfer fixes.
    let direct = direct_mapping(&grasps, s_src, s_tgt, &TransferOptions::default()).unwrap();
    let off: f32 = direct.grasps.iter().map(|g| target.sdf().distance(&g.p1).abs()).sum::<f32>()
        / direct.grasps.len() as f32;
    let on: f32 = out.grasps.iter().map(|g| target.sdf().distance(&g.p1).abs()).sum::<f32>()
        / out.grasps.len() as f32;
    assert!(on < off, "transfer {on} m vs direct {off} m from the surface");
}
