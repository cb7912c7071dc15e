//! Labelling one source instance: antipodal grasp sampling, gripper collision rejection and
//! physics verification (what `transgrasp label` runs).
//!
//! 1. **Antipodal sampling.** A surface point `p` is drawn area-weighted from the mesh
//!    triangles, with its outward normal `n_p`. A direction `d` is drawn in the friction cone
//!    around `-n_p` (half-angle `atan(mu_cone)`, [`LabelSettings::cone_friction`]): uniform in
//!    azimuth, its tilt from the normal `atan(mu_cone) u^2` for uniform `u` (most near the normal).
//!    A ray from just inside `p` along `d` (parry) finds where it leaves the material: `q`, with
//!    normal `n_q`; for half of the pairs ([`LabelSettings::outer_fraction`]) `q` is instead the
//!    line's outermost exit within the stroke, so that hollow bodies are grasped around, not
//!    only across one wall. The pair is antipodal when `d` is also inside the friction cone at `q`
//!    (`d . n_q >= cos atan(mu_cone)`) and the width `|q - p|` fits the stroke. `p1 = p` (the
//!    `-y` finger), `p2 = q`.
//! 2. **Approach and collision rejection.** [`LabelSettings::approach_tries`] approaches `v`
//!    evenly spaced around the grasp axis (the angle about `p2 - p1`) from a random phase are
//!    tried in turn, each with a depth `d` (gripper origin to the contact line along `v`) drawn
//!    uniformly in the middle of the finger ([`LabelSettings::depth_range`]). Algorithm 2 turns
//!    `(p1, p2, d, v)` into the pose, so both representations agree by construction. The
//!    gripper's palm and finger boxes, opened as the trial opens them, are tested against the
//!    mesh and its convex decomposition with parry
//!    ([`transgrasp_sim::trial::gripper_overlaps_within`]), grown by the farthest the trials'
//!    placement jitter can move them ([`LabelSettings::jitter_clearance`]), so that a kept
//!    grasp starts free in every trial; the first free approach is the candidate, and a pair
//!    with none is dropped.
//!    With a support ([`LabelSettings::support_clearance`], the default), the source stands
//!    on a table through its lowest point, as every object of a tabletop category does: an
//!    approach whose palm or fingers reach below `support + clearance` is not free either, so
//!    the budget goes to grasps a robot can execute (tilted side grasps instead of grasps
//!    from below).
//! 3. **Physics verification.** Each remaining candidate runs [`LabelSettings::verify_seeds`]
//!    trials of the reference protocol (each with its own seeded pose jitter), in parallel
//!    (rayon); only candidates that hold in every trial are kept.
//! 4. **Robustness score.** Each kept grasp runs [`LabelSettings::score_trials`] trials of the
//!    stricter protocol a real arm sees (lift and shake under gravity, by default) with a pose
//!    jitter of the size of a transfer's pose and shape error
//!    ([`LabelSettings::score_jitter`]); the fraction that held is its `score`. Every kept grasp
//!    is a label; the score is what the selection prefers among transferred grasps (measured:
//!    the onboard rule alone picks thin rim pinches that hold under the reference load and
//!    drop under lift-and-shake).
//!
//! Candidate `i` draws from its own generator seeded by `trial_seed(seed, i)`; candidates are
//! processed in chunks in index order and the first `count` verified ones are kept, so the
//! result depends on the seed only, not on the number of threads.

use std::path::Path;
use std::time::{Duration, Instant};

use parry3d::math::Vector;
use parry3d::query::{Ray, RayCast};
use parry3d::shape::TriMesh as ParryMesh;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;
use transgrasp_onboard::Vec3;
use transgrasp_onboard::grasp::{GraspPoints, GraspPose as OnboardPose};
use transgrasp_protocol::gripper::Finger;
use transgrasp_protocol::gripper::GripperGeometry;
use transgrasp_sim::trial::trial_seed;
use transgrasp_sim::{
    GraspPose as SimPose, ObjectMesh, PoseJitter, PreparedObject, Protocol, SimError,
    TrialSettings, run_trial,
};

use crate::mesh::{ObjectFrame, TriMesh, UpAxis, clean_mesh, load_mesh, to_object_frame};

/// How far inside the surface the ray to the opposite contact starts (m).
const RAY_START_OFFSET: f32 = 1e-5;
/// Nearest opposite contact accepted along the ray (m): closer hits are the start triangle's
/// neighbours at a sharp edge.
const MIN_RAY_HIT: f32 = 1e-4;
/// Largest ray length (m).
const MAX_RAY_LENGTH: f32 = 1.0;
/// Salt separating the verification trials' seeds from the candidates' seeds.
const VERIFY_SALT: u64 = 0xC0FF_EE00_0000_0001;
/// Salt of the robustness-score trials' seeds.
const SCORE_SALT: u64 = 0x5C0E_0000_0000_0002;

/// Parameters of the labelling.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LabelSettings {
    /// Verified grasps wanted.
    pub count: usize,
    /// Seed of every random choice (candidates and trial jitter).
    pub seed: u64,
    /// Friction coefficient of the antipodal cone test (half-angle `atan(mu)`). Default 0.5,
    /// below the fingers' 1.0 so that kept grasps have a margin.
    pub cone_friction: f32,
    /// Narrowest grasp (m). Default 2 mm.
    pub min_width: f32,
    /// Room left in the stroke (m): the widest grasp is `stroke - stroke_margin`. Default 4 mm.
    pub stroke_margin: f32,
    /// The contact line's position along the fingers, as fractions of the finger length from
    /// its base: the depth is drawn uniformly in `[base + a L, base + b L]`. Default (0.2, 0.8).
    pub depth_range: (f32, f32),
    /// Approach directions tried per antipodal pair (evenly spaced around the grasp axis from a
    /// random phase, each at its own random depth); the first collision-free one is kept.
    /// Default 16: on thin-walled mugs and bowls only approaches near the wall's plane clear the
    /// rim, and a single random approach wasted 85-89% of the pairs.
    pub approach_tries: u32,
    /// Physics trials each candidate must hold (each with its own jitter seed). Default 2.
    pub verify_seeds: u32,
    /// The collision test covers the trials' pose jitter: an approach is free only when the
    /// gripper is free at every pose within [`TrialSettings::jitter`] of it
    /// ([`transgrasp_sim::trial::gripper_overlaps_within`]), so no kept grasp can start in
    /// collision in a later trial with another seed. Default true. (Measured on the bowl: 4.8%
    /// of the rim pinches verified in 4 trials started in the rim in a fifth.)
    pub jitter_clearance: bool,
    /// Largest share of the `count` grasps that may be single-wall grasps (the closing line
    /// crosses the material once: pinches across a mug's or a bowl's wall, and grasps across a
    /// solid part); further ones are skipped. `None`: no cap (the default). Measured on the KG-2
    /// mug: pinch-heavy label sets transfer worse (Table 1 79.5% -> 69.9% at 45% pinches).
    pub max_single_wall_share: Option<f32>,
    /// Fraction of the antipodal pairs whose second contact is the outermost exit of the
    /// closing line within the stroke (around a hollow body: the far wall's outer face)
    /// instead of its first exit (across the near wall). Default 0.5: both kinds of grasp.
    pub outer_fraction: f32,
    /// The source stands on a support plane through its lowest vertex (object frame, z up):
    /// an approach whose opened palm or fingers reach lower than this above it (m) is
    /// rejected. `None`: a free-floating object (every approach). Default 5 mm.
    pub support_clearance: Option<f32>,
    /// Robustness trials per kept grasp (0: no score, every score 1.0). Default 8.
    pub score_trials: u32,
    /// The pose jitter of the robustness trials. Default 4 mm and 4 degrees (about the pose
    /// and shape error of a transfer to an unseen instance).
    #[serde(skip)]
    pub score_jitter: PoseJitter,
    /// The robustness trials' protocol. Default: lift and shake.
    #[serde(skip)]
    pub score_protocol: Protocol,
    /// Largest number of candidates drawn before giving up. Default 200 x `count`.
    pub max_candidates: usize,
    /// Candidates per chunk (drawn, filtered and verified together). Default 512.
    pub chunk: usize,
    /// The verification protocol. Default: the reference protocol.
    #[serde(skip)]
    pub protocol: Protocol,
    /// Trial settings. Default: [`TrialSettings::default`] (with pose jitter).
    #[serde(skip)]
    pub trial: TrialSettings,
}

impl LabelSettings {
    /// Defaults for `count` grasps with `seed`.
    pub fn new(count: usize, seed: u64) -> Self {
        Self {
            count,
            seed,
            cone_friction: 0.5,
            min_width: 0.002,
            stroke_margin: 0.004,
            depth_range: (0.2, 0.8),
            approach_tries: 16,
            verify_seeds: 2,
            jitter_clearance: true,
            max_single_wall_share: None,
            outer_fraction: 0.5,
            support_clearance: Some(0.005),
            score_trials: 8,
            score_jitter: PoseJitter { translation_m: 0.004, rotation_rad: 4f32.to_radians() },
            score_protocol: Protocol::lift_shake(),
            max_candidates: count.saturating_mul(200).max(1000),
            chunk: 512,
            protocol: Protocol::reference(),
            trial: TrialSettings::default(),
        }
    }

    fn validate(&self, gripper: &GripperGeometry) -> Result<(), LabelError> {
        let bad = |m: String| Err(LabelError::Settings(m));
        if self.count == 0 {
            return bad("count must be at least 1".into());
        }
        if !(self.cone_friction.is_finite() && self.cone_friction > 0.0) {
            return bad(format!("cone friction {} must be positive", self.cone_friction));
        }
        let widest = gripper.stroke - self.stroke_margin;
        if !(self.min_width > 0.0 && self.min_width < widest) {
            return bad(format!(
                "min width {} must be positive and below the stroke minus its margin ({widest})",
                self.min_width
            ));
        }
        let (a, b) = self.depth_range;
        if !(0.0..=1.0).contains(&a) || !(0.0..=1.0).contains(&b) || a > b {
            return bad(format!("depth range ({a}, {b}) must satisfy 0 <= a <= b <= 1"));
        }
        if self.verify_seeds == 0 || self.chunk == 0 || self.max_candidates == 0 {
            return bad("verify_seeds, chunk and max_candidates must be at least 1".into());
        }
        if let Some(share) = self.max_single_wall_share
            && !(0.0..=1.0).contains(&share)
        {
            return bad(format!("single-wall share {share} must be in [0, 1]"));
        }
        if !(0.0..=1.0).contains(&self.outer_fraction) {
            return bad(format!("outer fraction {} must be in [0, 1]", self.outer_fraction));
        }
        if let Some(c) = self.support_clearance
            && !c.is_finite()
        {
            return bad(format!("support clearance {c} must be finite"));
        }
        Ok(())
    }
}

/// Why labelling could not run.
#[derive(Debug, thiserror::Error)]
pub enum LabelError {
    /// A setting is out of range.
    #[error("invalid labelling settings: {0}")]
    Settings(String),
    /// The mesh has no triangle with an area.
    #[error("the source mesh has no triangle with an area")]
    EmptySurface,
    /// The simulator rejected the object, gripper or a grasp.
    #[error(transparent)]
    Sim(#[from] SimError),
}

/// The surface of the source mesh for sampling: area-weighted triangles and a ray-cast BVH.
pub struct Surface {
    vertices: Vec<[f32; 3]>,
    triangles: Vec<[u32; 3]>,
    normals: Vec<[f32; 3]>,
    cumulative_area: Vec<f64>,
    parry: ParryMesh,
}

impl std::fmt::Debug for Surface {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Surface").field("triangles", &self.triangles.len()).finish()
    }
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn v3(a: [f32; 3]) -> Vec3 {
    Vec3::new(a[0], a[1], a[2])
}

impl Surface {
    /// The surface of `mesh` (closed, outward-oriented).
    pub fn new(mesh: &ObjectMesh) -> Result<Self, LabelError> {
        let mut normals = Vec::with_capacity(mesh.triangles.len());
        let mut cumulative_area = Vec::with_capacity(mesh.triangles.len());
        let mut total = 0.0f64;
        for t in &mesh.triangles {
            let [a, b, c] = t.map(|k| mesh.vertices[k as usize]);
            let n = cross(sub(b, a), sub(c, a));
            let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            total += 0.5 * f64::from(len);
            cumulative_area.push(total);
            normals.push(if len > 0.0 { n.map(|x| x / len) } else { [0.0; 3] });
        }
        if total <= 0.0 {
            return Err(LabelError::EmptySurface);
        }
        let parry = ParryMesh::new(mesh.parry_vertices(), mesh.triangles.clone())
            .map_err(|e| SimError::InvalidMesh(format!("parry rejected the mesh: {e}")))?;
        Ok(Self {
            vertices: mesh.vertices.clone(),
            triangles: mesh.triangles.clone(),
            normals,
            cumulative_area,
            parry,
        })
    }

    /// An area-weighted random surface point and its outward normal.
    fn sample_point(&self, rng: &mut ChaCha8Rng) -> (Vec3, Vec3) {
        let total = self.cumulative_area.last().copied().unwrap_or(0.0);
        let u = rng.random::<f64>() * total;
        let t = self.cumulative_area.partition_point(|&c| c <= u).min(self.triangles.len() - 1);
        let [a, b, c] = self.triangles[t].map(|k| v3(self.vertices[k as usize]));
        let (mut r1, mut r2) = (rng.random::<f32>(), rng.random::<f32>());
        if r1 + r2 > 1.0 {
            (r1, r2) = (1.0 - r1, 1.0 - r2);
        }
        (a + (b - a) * r1 + (c - a) * r2, v3(self.normals[t]))
    }

    /// Where a ray from `origin` along the unit `dir` first crosses the surface, and the
    /// surface normal there (oriented along the ray: the ray leaves the material).
    fn cast(&self, origin: &Vec3, dir: &Vec3) -> Option<(f32, Vec3)> {
        let ray =
            Ray::new(Vector::new(origin.x, origin.y, origin.z), Vector::new(dir.x, dir.y, dir.z));
        let hit = self.parry.cast_local_ray_and_get_normal(&ray, MAX_RAY_LENGTH, false)?;
        let n = Vec3::new(hit.normal.x, hit.normal.y, hit.normal.z);
        let n = if n.dot(dir) < 0.0 { -n } else { n };
        Some((hit.time_of_impact, n))
    }
}

/// A mesh file as the simulator sees it: read, welded and cleaned ([`clean_mesh`]) and rotated
/// so that `up` becomes +z, but not re-centred: the file's (rotated) coordinates are the object
/// frame of its grasps, so a label file and the mesh it was made on agree exactly. Also returns
/// the frame `transgrasp render` uses for the same file ([`to_object_frame`]: bounding box
/// centred), whose translation maps a render pose's object frame onto this one
/// (`p_here = p_render - frame.translation`). Errors name the file and the fix.
pub fn load_object_mesh(path: &Path, up: UpAxis) -> Result<(ObjectMesh, ObjectFrame), String> {
    let raw = load_mesh(path).map_err(|e| e.to_string())?;
    let (clean, _) = clean_mesh(&raw, path).map_err(|e| e.to_string())?;
    let (_, frame) = to_object_frame(&clean, up, path).map_err(|e| e.to_string())?;
    let r = frame.rotation;
    let rotated: TriMesh =
        clean.map_vertices(|p| [0, 1, 2].map(|i| r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2]));
    let mesh = ObjectMesh { vertices: rotated.vertices, triangles: rotated.triangles };
    mesh.validate().map_err(|e| {
        format!(
            "{}: {e}; the simulator needs a closed (watertight) mesh: repair it or pass another",
            path.display()
        )
    })?;
    Ok((mesh, frame))
}

/// Two unit vectors completing the unit `a` to an orthonormal basis.
fn basis(a: &Vec3) -> (Vec3, Vec3) {
    let helper = if a.x.abs() < 0.6 { Vec3::x() } else { Vec3::y() };
    let e1 = a.cross(&helper).normalize();
    let e2 = a.cross(&e1);
    (e1, e2)
}

/// Why a candidate was dropped before physics (for the statistics).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Rejection {
    /// The ray found no opposite surface, or the opposite normal is outside the cone.
    NotAntipodal,
    /// The width is outside `[min_width, stroke - margin]`.
    Width,
    /// The opened gripper overlaps the object.
    Collision,
}

/// One antipodal candidate drawn for index `index`, with the first of
/// [`LabelSettings::approach_tries`] approaches for which `collides` is false.
fn sample_candidate(
    surface: &Surface,
    gripper: &GripperGeometry,
    settings: &LabelSettings,
    index: u64,
    collides: &dyn Fn(&OnboardPose) -> bool,
) -> Candidate {
    let mut rng = ChaCha8Rng::seed_from_u64(trial_seed(settings.seed, index));
    let (p, n) = surface.sample_point(&mut rng);
    // A direction in the cone of half-angle atan(mu) around -n.
    let cos_max = 1.0 / (1.0 + settings.cone_friction * settings.cone_friction).sqrt();
    // The tilt from the normal is drawn as `atan(mu) u^2`, concentrated near the normal: across
    // a thin wall (a mug's or a bowl's, 4-5 mm), fingers opened to twice the width clear the
    // wall only when they close almost along its normal.
    let u = rng.random::<f32>();
    let tilt = settings.cone_friction.atan() * u * u;
    let (sin_t, cos_t) = tilt.sin_cos();
    let phi = std::f32::consts::TAU * rng.random::<f32>();
    let inward = -n;
    let (e1, e2) = basis(&inward);
    let d = (inward * cos_t + (e1 * phi.cos() + e2 * phi.sin()) * sin_t).normalize();
    let origin = p + d * RAY_START_OFFSET;
    let (toi, nq) = surface.cast(&origin, &d).ok_or(Rejection::NotAntipodal)?;
    if toi < MIN_RAY_HIT || d.dot(&nq) < cos_max {
        return Err(Rejection::NotAntipodal);
    }
    let mut q = origin + d * toi;
    let mut one_wall = true;
    if rng.random::<f32>() < settings.outer_fraction
        && let Some(outer) =
            outermost_exit(surface, &p, &q, &d, gripper.stroke - settings.stroke_margin, cos_max)
    {
        q = outer;
        one_wall = false;
    }
    let width = (q - p).norm();
    if width < settings.min_width || width > gripper.stroke - settings.stroke_margin {
        return Err(Rejection::Width);
    }
    // Approaches around the grasp axis, evenly spaced from a random phase, each with its own
    // random depth along the fingers; the first one whose gripper is free is the candidate.
    let (a1, a2) = basis(&d);
    let phase = std::f32::consts::TAU * rng.random::<f32>();
    let (lo, hi) = settings.depth_range;
    let tries = settings.approach_tries.max(1);
    for k in 0..tries {
        let theta = phase + std::f32::consts::TAU * k as f32 / tries as f32;
        let approach = a1 * theta.cos() + a2 * theta.sin();
        let frac = lo + (hi - lo) * rng.random::<f32>();
        let depth = gripper.finger_base_z + frac * gripper.finger_length();
        let points = GraspPoints { p1: p, p2: q, depth, approach };
        let Ok(pose) = points.to_pose() else { continue };
        if !collides(&pose) {
            return Ok((points, pose, one_wall));
        }
    }
    Err(Rejection::Collision)
}

/// The farthest point from `p` along `d`, within `max_width`, where the line leaves the
/// material through a face the friction cone accepts, beyond the first exit `q`: across a
/// hollow body (a mug's or a bottle's walls around their cavity), the outer face of the far
/// wall, where a finger closing from outside touches. `None` when the line never re-enters
/// within reach.
fn outermost_exit(
    surface: &Surface,
    p: &Vec3,
    q: &Vec3,
    d: &Vec3,
    max_width: f32,
    cos_max: f32,
) -> Option<Vec3> {
    let mut best = None;
    let mut at = *q;
    // Crossings alternate: entering the far wall, leaving it; a few walls at most.
    for _ in 0..4 {
        let start = at + d * MIN_RAY_HIT;
        let Some((t_in, _)) = surface.cast(&start, d) else { break };
        let entry = start + d * t_in;
        let start = entry + d * MIN_RAY_HIT;
        let Some((t_out, n_out)) = surface.cast(&start, d) else { break };
        let exit = start + d * t_out;
        if (exit - p).norm() > max_width {
            break;
        }
        if d.dot(&n_out) >= cos_max {
            best = Some(exit);
        }
        at = exit;
    }
    best
}

/// The simulator's grasp of an onboard pose (both: columns of R are the gripper axes).
pub fn to_sim_pose(pose: &OnboardPose) -> SimPose {
    let r = &pose.rotation;
    let t = &pose.translation;
    SimPose {
        rotation: [0, 1, 2].map(|i| [r[(i, 0)], r[(i, 1)], r[(i, 2)]]),
        translation: [t.x, t.y, t.z],
        width: pose.width,
    }
}

/// One verified grasp.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LabelledGrasp {
    /// Index of the candidate it came from.
    pub candidate: u64,
    /// The contacts form.
    pub points: GraspPoints,
    /// Its pose (Algorithm 2 of `points`).
    pub pose: OnboardPose,
    /// Fraction of the robustness trials ([`LabelSettings::score_trials`]) that held; 1.0
    /// when none ran.
    pub score: f32,
}

/// Counts and timings of a labelling run.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct LabelStats {
    /// Candidates drawn.
    pub candidates: usize,
    /// Dropped: no antipodal opposite contact within the friction cone.
    pub not_antipodal: usize,
    /// Dropped: width outside the gripper's range.
    pub bad_width: usize,
    /// Dropped: every approach tried overlaps the object or reaches below the support.
    pub in_collision: usize,
    /// Candidates that went to physics.
    pub simulated: usize,
    /// Physics trials run.
    pub trials: usize,
    /// Candidates that held in every trial.
    pub verified: usize,
    /// Verified single-wall candidates skipped for [`LabelSettings::max_single_wall_share`].
    pub capped: usize,
    /// Wall time of sampling and collision checks (s).
    pub sampling_s: f64,
    /// Wall time of the physics trials (s).
    pub physics_s: f64,
    /// Robustness trials run.
    pub score_trials: usize,
    /// Wall time of the robustness trials (s).
    pub scoring_s: f64,
}

/// The lowest z (m, the frame of `pose`) that the palm and the fingers, opened to `opening`,
/// reach at `pose`: the exact lowest corner of each box.
pub fn gripper_lowest_z(gripper: &GripperGeometry, pose: &OnboardPose, opening: f32) -> f32 {
    let boxes = [
        gripper.palm,
        gripper.finger_box(Finger::Negative, opening),
        gripper.finger_box(Finger::Positive, opening),
    ];
    let row = pose.rotation.row(2);
    boxes
        .iter()
        .map(|b| {
            let c = pose.transform_point(&v3(b.center));
            c.z - (0..3).map(|i| row[i].abs() * b.half_extents[i]).sum::<f32>()
        })
        .fold(f32::INFINITY, f32::min)
}

/// A sampled candidate: its two forms and whether its closing line crosses one wall only, or
/// why it was dropped.
type Candidate = Result<(GraspPoints, OnboardPose, bool), Rejection>;

/// Labels the object: the first `settings.count` verified grasps (fewer if
/// `settings.max_candidates` runs out). `progress(verified, candidates)` is called after each
/// chunk.
pub fn label(
    object: &PreparedObject,
    surface: &Surface,
    gripper: &GripperGeometry,
    settings: &LabelSettings,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<(Vec<LabelledGrasp>, LabelStats), LabelError> {
    settings.validate(gripper)?;
    transgrasp_sim::trial::validate_gripper(gripper)?;
    let mut stats = LabelStats::default();
    let mut kept: Vec<LabelledGrasp> = Vec::with_capacity(settings.count);
    let single_wall_cap = settings
        .max_single_wall_share
        .map_or(usize::MAX, |share| (share * settings.count as f32).floor() as usize);
    let mut single_wall = 0usize;
    let jitter = if settings.jitter_clearance { settings.trial.jitter } else { PoseJitter::NONE };
    let support_z = surface.vertices.iter().map(|v| v[2]).fold(f32::INFINITY, f32::min);
    let below_support = |pose: &OnboardPose| match settings.support_clearance {
        Some(c) => {
            gripper_lowest_z(gripper, pose, gripper.approach_opening(pose.width)) < support_z + c
        }
        None => false,
    };
    let mut next = 0usize;
    while kept.len() < settings.count && next < settings.max_candidates {
        let end = (next + settings.chunk).min(settings.max_candidates);
        let started = Instant::now();
        let drawn: Vec<(u64, Candidate)> = (next..end)
            .into_par_iter()
            .map(|i| {
                let i = i as u64;
                let collides = |pose: &OnboardPose| {
                    below_support(pose)
                        || !matches!(
                            transgrasp_sim::trial::gripper_overlaps_within(
                                object,
                                gripper,
                                &to_sim_pose(pose),
                                &jitter,
                            ),
                            Ok(false)
                        )
                };
                let result = sample_candidate(surface, gripper, settings, i, &collides);
                (i, result)
            })
            .collect();
        stats.sampling_s += started.elapsed().as_secs_f64();
        stats.candidates += drawn.len();
        let mut free = Vec::new();
        for (i, r) in drawn {
            match r {
                Ok(c) => free.push((i, c)),
                Err(Rejection::NotAntipodal) => stats.not_antipodal += 1,
                Err(Rejection::Width) => stats.bad_width += 1,
                Err(Rejection::Collision) => stats.in_collision += 1,
            }
        }
        let started = Instant::now();
        let seeds = settings.verify_seeds as usize;
        let jobs: Vec<(usize, u64)> =
            (0..free.len()).flat_map(|k| (0..seeds as u64).map(move |s| (k, s))).collect();
        let outcomes: Vec<Result<bool, SimError>> = jobs
            .par_iter()
            .map(|&(k, s)| {
                let (i, (_, pose, _)) = &free[k];
                let seed = trial_seed(settings.seed ^ VERIFY_SALT.wrapping_add(s), *i);
                run_trial(
                    object,
                    gripper,
                    &to_sim_pose(pose),
                    &settings.protocol,
                    &settings.trial,
                    seed,
                )
                .map(|o| o.success)
            })
            .collect();
        stats.physics_s += started.elapsed().as_secs_f64();
        stats.simulated += free.len();
        stats.trials += jobs.len();
        for (k, (i, (points, pose, one_wall))) in free.iter().enumerate() {
            let mut held = 0;
            for s in 0..seeds {
                if outcomes[k * seeds + s].as_ref().map_err(clone_sim_error)? == &true {
                    held += 1;
                }
            }
            if held == seeds && *one_wall && single_wall >= single_wall_cap {
                stats.capped += 1;
            } else if held == seeds && kept.len() < settings.count {
                single_wall += usize::from(*one_wall);
                kept.push(LabelledGrasp {
                    candidate: *i,
                    points: *points,
                    pose: *pose,
                    score: held as f32 / seeds as f32,
                });
            }
        }
        stats.verified = kept.len();
        next = end;
        progress(kept.len(), stats.candidates);
    }
    score(object, gripper, settings, &mut kept, &mut stats)?;
    Ok((kept, stats))
}

/// The robustness score of each kept grasp: the fraction of [`LabelSettings::score_trials`]
/// jittered trials of [`LabelSettings::score_protocol`] that held.
fn score(
    object: &PreparedObject,
    gripper: &GripperGeometry,
    settings: &LabelSettings,
    kept: &mut [LabelledGrasp],
    stats: &mut LabelStats,
) -> Result<(), LabelError> {
    let n = settings.score_trials as usize;
    if n == 0 {
        return Ok(());
    }
    let started = Instant::now();
    let trial = TrialSettings { jitter: settings.score_jitter, ..settings.trial };
    let jobs: Vec<(usize, u64)> =
        (0..kept.len()).flat_map(|k| (0..n as u64).map(move |s| (k, s))).collect();
    let held: Vec<Result<bool, SimError>> = jobs
        .par_iter()
        .map(|&(k, s)| {
            let g = &kept[k];
            let seed = trial_seed(settings.seed ^ SCORE_SALT.wrapping_add(s), g.candidate);
            run_trial(
                object,
                gripper,
                &to_sim_pose(&g.pose),
                &settings.score_protocol,
                &trial,
                seed,
            )
            .map(|o| o.success)
        })
        .collect();
    for (k, g) in kept.iter_mut().enumerate() {
        let mut ok = 0;
        for h in &held[k * n..(k + 1) * n] {
            if *h.as_ref().map_err(clone_sim_error)? {
                ok += 1;
            }
        }
        g.score = ok as f32 / n as f32;
    }
    stats.score_trials += jobs.len();
    stats.scoring_s += started.elapsed().as_secs_f64();
    Ok(())
}

fn clone_sim_error(e: &SimError) -> LabelError {
    LabelError::Sim(SimError::InvalidSettings(e.to_string()))
}

/// Time per verified grasp, for the report.
pub fn per_grasp(d: Duration, n: usize) -> Duration {
    if n == 0 { d } else { d / n as u32 }
}

#[cfg(test)]
mod tests {
    use super::*;
    use transgrasp_sim::{DecompositionCache, VhacdSettings};

    fn box_object() -> (PreparedObject, Surface) {
        let mesh = ObjectMesh::cuboid([0.025, 0.025, 0.04]);
        let surface = Surface::new(&mesh).unwrap();
        let object =
            PreparedObject::new(mesh, &VhacdSettings::default(), &DecompositionCache::in_memory())
                .unwrap();
        (object, surface)
    }

    #[test]
    fn candidates_are_antipodal_and_consistent() {
        let (_, surface) = box_object();
        let gripper = GripperGeometry::FRANKA;
        let settings = LabelSettings::new(10, 3);
        let cos_max = 1.0 / (1.0f32 + 0.25).sqrt();
        let mut found = 0;
        for i in 0..200 {
            let Ok((g, _, _)) = sample_candidate(&surface, &gripper, &settings, i, &|_| false)
            else {
                continue;
            };
            found += 1;
            // On a box, the contacts lie on opposite faces 50 mm apart (or 80 mm, too wide).
            let w = g.width();
            assert!(w <= gripper.stroke - settings.stroke_margin, "{w}");
            let pose = g.to_pose().unwrap();
            assert!(pose.is_rigid(1e-4));
            // The closing line is within the cone of the faces' normals (axis-aligned).
            let y = pose.closing_axis();
            let best = y.x.abs().max(y.y.abs()).max(y.z.abs());
            assert!(best >= cos_max - 1e-4, "{y:?}");
            // The approach is perpendicular to the closing axis.
            assert!(pose.approach().dot(&y).abs() < 1e-4);
        }
        assert!(found > 50, "{found}");
        // Same seed, same candidate.
        let a = sample_candidate(&surface, &gripper, &settings, 7, &|_| false);
        let b = sample_candidate(&surface, &gripper, &settings, 7, &|_| false);
        assert_eq!(a, b);
    }

    #[test]
    fn outer_exits_grasp_a_hollow_mug_around_its_body() {
        let shape = crate::shapes::GeneratedShape::sample(crate::shapes::Category::Mug, 2).unwrap();
        let mesh = shape.mesh(48).unwrap();
        let object = ObjectMesh::new(mesh.vertices, mesh.triangles).unwrap();
        let surface = Surface::new(&object).unwrap();
        let gripper = GripperGeometry::JACO2_2F;
        let sample = |outer: f32| {
            let mut settings = LabelSettings::new(10, 5);
            settings.outer_fraction = outer;
            (0..400)
                .filter_map(|i| sample_candidate(&surface, &gripper, &settings, i, &|_| false).ok())
                .map(|(g, _, one_wall)| (g.width(), one_wall))
                .collect::<Vec<(f32, bool)>>()
        };
        let widths = |s: &[(f32, bool)]| s.iter().map(|c| c.0).collect::<Vec<f32>>();
        // Across one wall only: pinches (the solid base and the handle give a few wide ones).
        let near_samples = sample(0.0);
        assert!(near_samples.iter().all(|c| c.1), "a first exit is a single-wall grasp");
        let near = widths(&near_samples);
        // Around the body: a good share as wide as the mug, and those cross two walls.
        let outer_samples = sample(1.0);
        assert!(outer_samples.iter().any(|c| c.0 > 0.05 && !c.1), "{outer_samples:?}");
        let outer = widths(&outer_samples);
        let wide = |w: &[f32]| w.iter().filter(|&&w| w > 0.05).count();
        assert!(wide(&outer) > 3 * wide(&near).max(5), "{} vs {}", wide(&outer), wide(&near));
        assert!(outer.iter().all(|&w| w <= gripper.stroke), "{outer:?}");
    }

    #[test]
    fn the_lowest_gripper_point_is_the_lowest_box_corner() {
        let gripper = GripperGeometry::FRANKA;
        let identity = OnboardPose {
            rotation: transgrasp_onboard::grasp::Mat3::identity(),
            translation: Vec3::new(0.0, 0.0, 1.0),
            width: 0.04,
        };
        // Approaching along +z (from below): the palm's bottom face is lowest.
        let low = gripper_lowest_z(&gripper, &identity, 0.08);
        assert!((low - (1.0 + gripper.palm.min()[2])).abs() < 1e-6, "{low}");
        // Upside down (approaching along -z, from above): the fingertips are lowest.
        let flipped = OnboardPose {
            rotation: transgrasp_onboard::grasp::Mat3::from_diagonal(&Vec3::new(1.0, -1.0, -1.0)),
            ..identity
        };
        let tip = gripper_lowest_z(&gripper, &flipped, 0.08);
        assert!((tip - (1.0 - gripper.finger_tip_z)).abs() < 1e-6, "{tip}");
    }

    #[test]
    fn a_zero_single_wall_share_keeps_no_grasp_across_a_solid_box() {
        let (object, surface) = box_object();
        let mut settings = LabelSettings::new(4, 11);
        settings.chunk = 64;
        settings.max_candidates = 128;
        settings.verify_seeds = 1;
        settings.score_trials = 0;
        settings.max_single_wall_share = Some(0.0);
        let (kept, stats) =
            label(&object, &surface, &GripperGeometry::FRANKA, &settings, &|_, _| {}).unwrap();
        // Every line across a solid box crosses one wall: all verified ones are over the cap.
        assert!(kept.is_empty(), "{kept:?}");
        assert!(stats.capped > 0, "{stats:?}");
        settings.max_single_wall_share = Some(1.5);
        assert!(label(&object, &surface, &GripperGeometry::FRANKA, &settings, &|_, _| {}).is_err());
    }

    #[test]
    fn labelling_a_box_keeps_only_verified_grasps() {
        let (object, surface) = box_object();
        let gripper = GripperGeometry::FRANKA;
        let mut settings = LabelSettings::new(6, 11);
        settings.chunk = 64;
        settings.verify_seeds = 1;
        settings.score_trials = 2;
        let (kept, stats) = label(&object, &surface, &gripper, &settings, &|_, _| {}).unwrap();
        assert_eq!(kept.len(), 6, "{stats:?}");
        assert_eq!(stats.score_trials, 12, "{stats:?}");
        for g in &kept {
            // The box stands on z = -0.04: no grasp reaches under it.
            let low = gripper_lowest_z(&gripper, &g.pose, gripper.approach_opening(g.pose.width));
            assert!(low >= -0.04 + 0.005, "{low} {g:?}");
            assert!(g.score == 0.0 || g.score == 0.5 || g.score == 1.0, "{}", g.score);
        }
        assert!(stats.in_collision + stats.not_antipodal + stats.bad_width > 0, "{stats:?}");
        for g in &kept {
            let out = run_trial(
                &object,
                &gripper,
                &to_sim_pose(&g.pose),
                &settings.protocol,
                &TrialSettings::exact(),
                1,
            )
            .unwrap();
            assert!(out.success, "{out:?}");
        }
    }
}
