//! Grasp pose refinement (the paper's Sec. 3.3) and selection, generic over [`Sdf`], so the
//! same code runs on the host's float decoder, the onboard quantized decoder and analytic shapes.
//!
//! # Parameters and losses
//! Per grasp, offsets `dp1, dp2` (3 each), `dd` (1) and `dv` (3) start at zero and are refined
//! jointly by Adam. With `p1 = p1_0 + dp1` etc. and `n = grad sdf / |grad sdf|` the outward
//! normal:
//!
//! - `L_anti = 2 - n1 . unit(p1 - p2) - n2 . unit(p2 - p1)`. **Sign:** the paper's Eq. (2) asks
//!   `cos<p2 - p1, n1> = 1`, which holds for the *inward* normal; with the outward normal of the
//!   SDF (negative inside) a perfect antipodal grasp has `n1 = unit(p1 - p2)` and
//!   `n2 = unit(p2 - p1)`, so `L_anti = 0` exactly there, and `L_anti = 4` at the worst.
//!   (The paper's Eq. (3) taken literally with outward normals would be *minimised* by pushing
//!   the normals inwards: the reference implementation uses the form above.)
//! - `L_touch = |sdf(p1)| + |sdf(p2)|`.
//! - `L_collision = mean_k max(0, m - sdf(q_k))` with `m` = [`RefineConfig::collision_margin`]
//!   (0 by default: the paper's Eq. (5); the sum, as in the
//!   reference, is an option: [`CollisionReduction`]) over the gripper's surface points `q_k`, posed by
//!   Algorithm 2 from the current `g`, with the fingers opened to the *initial* width plus
//!   [`RefineConfig::opening_margin`], or to the gripper's approach opening (twice the width, at least the width plus
//!   the approach clearance per finger: `GripperGeometry::approach_opening`) when that is wider (held fixed while refining). The points are sampled once per
//!   grasp from [`RefineConfig::seed`] by default ([`PointSchedule::Fixed`]: the loss is then one
//!   deterministic function, so the best evaluated state is chosen on a consistent scale);
//!   [`PointSchedule::ResampleEveryStep`] reproduces the reference's resampling.
//! - `L_reg = |dp1| + |dp2| + |dd| + |dv|` (Euclidean norms), or the squared norms as an option
//!   ([`RegNorm`]): with the paper's weights the Euclidean regulariser's constant pull (200 per
//!   unit offset) outweighs `L_touch` (20) and the mean `L_collision` (at most 10), so only
//!   `L_anti` can move a grasp; the tests show it.
//! - `L = 100 L_anti + 10 L_collision + 20 L_touch + 200 L_reg` ([`LossWeights::PAPER`]).
//!
//! # Gradients
//! All analytic, by hand. `L_collision` is differentiated through Algorithm 2 (the posed points
//! depend on `p1, p2, d, v` through `R` and `t`). `L_anti` depends on the normals, whose exact
//! derivative needs the SDF's Hessian `H`. The chain rule only needs one Hessian-vector product
//! per contact, `dL_anti/dp1 |_n = -H1 t1 / |grad sdf(p1)|` with `t1 = u - n1 (n1 . u)` (and the
//! mirror for `p2`), so [`NormalDerivative::FiniteDifferenceHessian`] takes the central
//! difference of the gradient *along `t`*: `H t ~ |t| (grad(p + h t^) - grad(p - h t^)) / 2h`,
//! 4 extra gradient evaluations per grasp and step (the full 3x3 Hessian by central differences
//! would take 12, for the same product); the default,
//! [`NormalDerivative::ForwardDifferenceHessian`], takes the forward difference from the
//! contact's own gradient, `H t ~ |t| (grad(p + h t^) - grad(p)) / h`: 2 extra evaluations, the
//! same refined success within a third of a point (Table 1, two seeds; MEASUREMENTS issue 5).
//! [`NormalDerivative::ConstantNormal`] treats `n` as
//! constant (the cheaper approximation: no extra evaluations, but no gradient from the normals,
//! which on a sphere removes the antipodal gradient entirely). A test checks the analytic
//! gradient against finite differences of the total loss.
//!
//! # Culling gripper points
//! Only gripper points inside the object, or within the margin of it (`sdf < m`), contribute to
//! `L_collision`. By default
//! ([`Culling::DEFAULT`]) the field is evaluated once, distances only, at every gripper point of
//! the initial pose (the *anchors* `s0_k` at `q0_k`); at later states a point is skipped when
//! `s0_k - lambda |q_k - q0_k| > m`, which proves `sdf(q_k) > m` for any field with gradient
//! norm at most `lambda` ([`Culling::Lipschitz`]). The losses and gradients are then exactly
//! those of the unculled objective; only the cost changes (most of the 150 points are
//! centimetres from the surface and a refinement moves them by millimetres).
//! [`Culling::Off`] evaluates every point at every step (the reference's cost).
//! Of the points evaluated, only those found inside get a gradient (distances first, then one
//! gradient batch of the penetrating points: a gradient costs two distances), again without
//! changing the losses or their gradients.
//!
//! # Selection and the best state
//! Each grasp's loss is evaluated at the initial state and after every Adam step (the state
//! after the last step is evaluated once more, without a gradient), and the grasp keeps its
//! lowest-total *evaluated* state: the returned offsets are always the ones whose losses are
//! reported (the reference keeps the state one step past the loss it evaluated). [`select_grasp`]
//! then picks, among grasps with `L_collision = 0`, the smallest `100 L_anti + 20 L_touch`, or,
//! if none is collision-free, the smallest total.
//!
//! # Capacity, allocation, panics
//! At most [`MAX_GRASPS_PER_BATCH`] grasps per call and [`MAX_GRIPPER_POINTS`] gripper points;
//! results go into a caller-provided slice. Per grasp and step, at most [`MAX_QUERY_POINTS`]
//! points are evaluated: the contacts with [`Sdf::distance_gradient_batch`], the gripper points
//! with [`Sdf::distance_batch`] and again, where inside, with the gradient; a refinement keeps
//! those batches' buffers (about 12 KB with `MAX_GRIPPER_POINTS` = 160) in its own stack frame
//! and reuses them across its evaluations. No allocation, no panic on any input: a non-finite
//! grasp or field value marks the grasp invalid ([`GraspStatus`]) instead of propagating NaN.

use core::fmt;

use transgrasp_protocol::gripper::{GripperError, GripperGeometry};

use crate::bounds::KnownDistances;
use crate::grasp::{Algorithm2, GraspPoints, GraspPose};
use crate::gripper_points::{
    GripperPoints, MAX_GRIPPER_POINTS, PointCounts, SampleError, SurfaceSample,
};
use crate::sdf::{Sdf, Vec3};
use wide::f32x4;

/// Every this many gripper points one is measured first when the culling's anchors are set
/// (`GraspObjective::set_anchors`); the others are measured only where those do not prove
/// them outside.
pub const ANCHOR_PIVOT_STRIDE: usize = 4;

/// Largest batch [`refine_batch`] accepts.
pub const MAX_GRASPS_PER_BATCH: usize = 256;

/// Number of refined parameters per grasp: `dp1` (3), `dp2` (3), `dd` (1), `dv` (3).
pub const PARAMS: usize = 10;

/// Most points evaluated per grasp and step: `p1`, `p2`, the gripper points (one batch), then
/// the 4 Hessian-vector probes (a second batch).
pub const MAX_QUERY_POINTS: usize = 2 + MAX_GRIPPER_POINTS;

/// Finite-difference probes per grasp and step of [`NormalDerivative::FiniteDifferenceHessian`]:
/// `p1 +- h t1^`, `p2 +- h t2^`.
pub const HESSIAN_PROBES: usize = 4;

/// Gradient-norm bound of [`Culling::DEFAULT`]: twice a true distance's 1, the margin the
/// trained decoders are measured against (docs/MEASUREMENTS.md, issue 5).
pub const DEFAULT_CULL_LIPSCHITZ: f32 = 2.0;

/// Largest [`RefineConfig::collision_margin`] accepted (m).
pub const MAX_COLLISION_MARGIN: f32 = 0.05;

/// Smallest gradient norm at a grasp point for which the normal is defined.
const MIN_GRADIENT_NORM: f32 = 1e-8;

/// Weights of the four losses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossWeights {
    /// Weight of `L_anti` (paper: 100).
    pub anti: f32,
    /// Weight of `L_collision` (paper: 10).
    pub collision: f32,
    /// Weight of `L_touch` (paper: 20).
    pub touch: f32,
    /// Weight of `L_reg` (paper: 200).
    pub reg: f32,
}

impl LossWeights {
    /// The paper's weights: 100 / 10 / 20 / 200.
    pub const PAPER: LossWeights =
        LossWeights { anti: 100.0, collision: 10.0, touch: 20.0, reg: 200.0 };
}

/// How the derivative of the normal in `L_anti` is obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NormalDerivative {
    /// The exact chain rule, with the Hessian-vector product it needs from central differences
    /// of the gradient along that vector (step [`RefineConfig::hessian_step`]):
    /// [`HESSIAN_PROBES`] extra gradient evaluations per grasp and step.
    FiniteDifferenceHessian,
    /// The same chain rule with a forward difference from the contact's own gradient, `H t ~
    /// |t| (grad(p + h t^) - grad(p)) / h` (step [`RefineConfig::hessian_step`]): half the
    /// probes ([`HESSIAN_PROBES`] / 2), an error of order `h` instead of `h^2`.
    ForwardDifferenceHessian,
    /// Treat the normals as constants: only the direction `unit(p1 - p2)` carries the gradient.
    ConstantNormal,
}

/// The norm of the offsets in `L_reg`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RegNorm {
    /// `|dp1| + |dp2| + |dd| + |dv|` (Euclidean norms): the paper's Eq. (6) and the reference.
    /// Its gradient has magnitude `w_reg` (200) per offset at any distance from the start,
    /// more than `L_touch` (20) or a mean `L_collision` (at most 10) can pull against: with the
    /// paper's weights only `L_anti` moves a grasp.
    Euclidean,
    /// `|dp1|^2 + |dp2|^2 + dd^2 + |dv|^2`: a regulariser whose pull vanishes near the start,
    /// so `L_touch` and `L_collision` can move the grasp (an alternative to measure).
    Squared,
}

/// How `L_collision` aggregates the gripper points' penetrations.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CollisionReduction {
    /// The mean over the points: the paper's Eq. (5).
    Mean,
    /// The sum over the points: the reference implementation (REFERENCE.md); `N` times the
    /// mean, so `L_collision` can outweigh the other terms.
    Sum,
}

/// When the gripper's surface points are sampled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PointSchedule {
    /// Once per grasp (from [`RefineConfig::seed`], the same for every grasp of the batch).
    Fixed,
    /// Anew at every step (seed mixed with the step index), as in the reference.
    ResampleEveryStep,
}

/// Which gripper points the collision loss evaluates (see the module docs). A cost option:
/// where its bound holds, the losses and gradients do not depend on it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Culling {
    /// Every gripper point at every step.
    Off,
    /// Skip a point whose anchor distance `s0` (distance at the initial pose) exceeds
    /// `constant` times how far the point has moved since: exact for fields whose gradient
    /// norm is at most `constant` (1 for a true distance).
    Lipschitz {
        /// The assumed bound on the field's gradient norm (> 0, finite).
        constant: f32,
    },
}

impl Culling {
    /// What [`refine_batch`] and [`refine_grasp`] use: [`Culling::Lipschitz`] with
    /// [`DEFAULT_CULL_LIPSCHITZ`].
    pub const DEFAULT: Culling = Culling::Lipschitz { constant: DEFAULT_CULL_LIPSCHITZ };

    fn validate(&self) -> Result<(), RefineError> {
        match *self {
            Culling::Off => Ok(()),
            Culling::Lipschitz { constant } if constant.is_finite() && constant > 0.0 => Ok(()),
            Culling::Lipschitz { .. } => {
                Err(RefineError::InvalidConfig("culling constant must be finite and > 0"))
            }
        }
    }
}

impl Default for Culling {
    fn default() -> Self {
        Culling::DEFAULT
    }
}

/// Everything refinement can be told.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefineConfig {
    /// Loss weights.
    pub weights: LossWeights,
    /// Adam learning rate (paper: 1e-3).
    pub learning_rate: f32,
    /// Adam steps (paper: 10).
    pub steps: u32,
    /// Adam first-moment decay.
    pub beta1: f32,
    /// Adam second-moment decay.
    pub beta2: f32,
    /// Adam denominator epsilon.
    pub epsilon: f32,
    /// Normal derivative option of `L_anti`.
    pub normal_derivative: NormalDerivative,
    /// Norm of the offsets in `L_reg`.
    pub reg_norm: RegNorm,
    /// Aggregation of `L_collision` over the gripper points.
    pub collision_reduction: CollisionReduction,
    /// Step of the central finite differences of the Hessian (units of the frame).
    pub hessian_step: f32,
    /// Finger opening of the collision points: initial grasp width + this margin (clamped to
    /// the stroke), or the approach opening when that is wider.
    pub opening_margin: f32,
    /// Clearance `m` the gripper points are asked for: `L_collision` counts `max(0, m - sdf)`,
    /// so a point nearer the surface than `m` already pays (m; 0: the paper's loss, which lets
    /// a refined finger end on the reconstructed surface, where shape error or the execution's
    /// jitter put it in the object). The selection's collision-free grasps are then those
    /// clear by `m`.
    pub collision_margin: f32,
    /// Gripper points on the palm and on each finger.
    pub point_counts: PointCounts,
    /// When the gripper points are sampled.
    pub point_schedule: PointSchedule,
    /// Seed of the gripper point sampling.
    pub seed: u64,
    /// After the last step, back the gripper off along its approach when its palm's face comes
    /// nearer the field than [`RefineConfig::palm_trigger`], until it clears it by this much
    /// (m; [`crate::palm::clear_palm_within`]), then take the losses there; 0 turns it off (the
    /// paper has no such step). Default 5 mm. Measured with `transgrasp eval --objects 10 --seed
    /// 0 --refine-config F` (`[refine] palm_clearance`), KG-2, transfer + refine, with a trigger
    /// of 0 (palms inside only, the 12-18 default): bottles 91.2 -> 92.6% (the refinement had
    /// put palms back into the bottle), mugs 87.7 and bowls 74.8 unchanged, Table 2 unchanged.
    pub palm_clearance: f32,
    /// How near the field the palm's face may come before the back-off moves it (m; 0 moves
    /// only palms that start inside, [`crate::palm::clear_palm_within`]'s trigger; one larger
    /// than `palm_clearance` acts as `palm_clearance`). Default 5 mm, the clearance: every palm nearer than 5 mm is backed off
    /// to 5 mm. Against a trigger of 0 (`eval --refine-config F`, KG-2, 2026-12-22): Table 1
    /// transfer + refine mug / bottle / bowl 87.6 / 92.5 / 73.9 -> 88.6 / 95.2 / 74.2 (mean
    /// 84.7 -> 86.0), direct + refine 70.2 -> 72.3, real bottle 99.0 -> 100, Table 2 unchanged
    /// on 210 views (seeds 0-3) and the real scans. (On 12-18 the same trigger had cost the
    /// bowls' Table 2 two views of ten; the pose fit's support term has since moved them.)
    ///
    /// With the back-off on, a refined grasp's reported loss (taken where the back-off left
    /// it) may exceed its initial loss: the depth offset adds to `L_reg`. Without it the
    /// optimiser's best state never loses to the start (`onboard/tests/refine_fuzz.rs`).
    pub palm_trigger: f32,
}

impl RefineConfig {
    /// The paper's settings, the exact normal derivative with a forward-difference Hessian
    /// product (2026-12-22: the central one's refined success at half its probes), fixed
    /// points, a 1 cm opening margin and a 0.1 mm Hessian step (object frame in metres), and a
    /// palm nearer the object than 5 mm after the last step backed off to 5 mm.
    pub const DEFAULT: RefineConfig = RefineConfig {
        weights: LossWeights::PAPER,
        learning_rate: 1e-3,
        steps: 10,
        beta1: 0.9,
        beta2: 0.999,
        epsilon: 1e-8,
        normal_derivative: NormalDerivative::ForwardDifferenceHessian,
        reg_norm: RegNorm::Euclidean,
        collision_reduction: CollisionReduction::Mean,
        hessian_step: 1e-4,
        opening_margin: 0.01,
        collision_margin: 0.0,
        point_counts: PointCounts::PAPER,
        point_schedule: PointSchedule::Fixed,
        seed: 0,
        palm_clearance: 0.005,
        palm_trigger: 0.005,
    };
}

impl Default for RefineConfig {
    /// [`RefineConfig::DEFAULT`].
    fn default() -> Self {
        RefineConfig::DEFAULT
    }
}

/// The four losses and their weighted total, for one grasp state.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LossTerms {
    /// `L_anti` (0 for a perfect antipodal grasp, at most 4).
    pub anti: f32,
    /// `L_touch` (units of the frame).
    pub touch: f32,
    /// `L_collision` (mean penetration of the gripper points, units of the frame).
    pub collision: f32,
    /// `L_reg` (units of the frame).
    pub reg: f32,
    /// The weighted total.
    pub total: f32,
}

impl LossTerms {
    /// `w_anti L_anti + w_touch L_touch`: the selection score of collision-free grasps.
    pub fn grasp_quality(&self, w: &LossWeights) -> f32 {
        w.anti * self.anti + w.touch * self.touch
    }
}

/// Why a grasp could not be refined.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum InvalidReason {
    /// The input grasp has a non-finite number.
    NonFiniteGrasp,
    /// Algorithm 2 failed (coincident points or approach parallel to the closing line).
    Degenerate,
    /// The field returned a non-finite distance or gradient.
    NonFiniteField,
    /// The field's gradient vanished at a grasp point: no normal.
    ZeroGradient,
}

impl fmt::Display for InvalidReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            InvalidReason::NonFiniteGrasp => write!(f, "the grasp has a non-finite number"),
            InvalidReason::Degenerate => {
                write!(f, "the grasp is degenerate (coincident points or approach along p2 - p1)")
            }
            InvalidReason::NonFiniteField => write!(f, "the field returned a non-finite value"),
            InvalidReason::ZeroGradient => {
                write!(f, "the field's gradient vanished at a grasp point")
            }
        }
    }
}

/// Outcome of one grasp's refinement.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GraspStatus {
    /// The grasp was refined (possibly stopping early at a non-finite state, keeping the best
    /// state evaluated before it).
    Refined,
    /// The initial grasp could not be evaluated; the output echoes the input.
    Invalid(InvalidReason),
}

/// One refined grasp.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefinedGrasp {
    /// The best evaluated state.
    pub grasp: GraspPoints,
    /// Its pose by Algorithm 2 (`None` when invalid).
    pub pose: Option<GraspPose>,
    /// Its losses.
    pub loss: LossTerms,
    /// The losses of the input grasp.
    pub initial_loss: LossTerms,
    /// Index of the evaluated state kept (0 = the input, `steps` = after the last step): the
    /// lowest loss among the states no wider than the stroke (among all when none is).
    pub best_step: u32,
    /// Refined or invalid.
    pub status: GraspStatus,
}

impl Default for RefinedGrasp {
    fn default() -> Self {
        RefinedGrasp {
            grasp: GraspPoints {
                p1: Vec3::zeros(),
                p2: Vec3::zeros(),
                depth: 0.0,
                approach: Vec3::z(),
            },
            pose: None,
            loss: LossTerms::default(),
            initial_loss: LossTerms::default(),
            best_step: 0,
            status: GraspStatus::Invalid(InvalidReason::NonFiniteGrasp),
        }
    }
}

impl RefinedGrasp {
    /// True when refined.
    pub fn is_valid(&self) -> bool {
        self.status == GraspStatus::Refined
    }
}

/// Why a whole batch was refused.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum RefineError {
    /// More grasps than [`MAX_GRASPS_PER_BATCH`].
    BatchTooLarge {
        /// Grasps given.
        len: usize,
    },
    /// The output slice is shorter than the input.
    OutputTooSmall {
        /// Grasps given.
        needed: usize,
        /// Output slots.
        got: usize,
    },
    /// A configuration value is unusable (named).
    InvalidConfig(&'static str),
    /// The gripper geometry is invalid.
    Gripper(GripperError),
    /// Gripper point sampling failed (too many points for [`MAX_GRIPPER_POINTS`]).
    Points(SampleError),
}

impl fmt::Display for RefineError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RefineError::BatchTooLarge { len } => {
                write!(f, "{len} grasps given, at most {MAX_GRASPS_PER_BATCH} per batch")
            }
            RefineError::OutputTooSmall { needed, got } => {
                write!(f, "{needed} grasps but only {got} output slots")
            }
            RefineError::InvalidConfig(what) => write!(f, "invalid refinement config: {what}"),
            RefineError::Gripper(e) => write!(f, "invalid gripper: {e}"),
            RefineError::Points(e) => write!(f, "gripper points: {e}"),
        }
    }
}

impl core::error::Error for RefineError {}

impl RefineConfig {
    /// Checks every value; `Ok(())` means refinement can run.
    pub fn validate(&self) -> Result<(), RefineError> {
        let w = &self.weights;
        let weights = [w.anti, w.collision, w.touch, w.reg];
        if weights.iter().any(|x| !(x.is_finite() && *x >= 0.0)) {
            return Err(RefineError::InvalidConfig("weights must be finite and >= 0"));
        }
        if !(self.learning_rate.is_finite() && self.learning_rate >= 0.0) {
            return Err(RefineError::InvalidConfig("learning_rate must be finite and >= 0"));
        }
        if !(self.beta1 >= 0.0 && self.beta1 < 1.0 && self.beta2 >= 0.0 && self.beta2 < 1.0) {
            return Err(RefineError::InvalidConfig("beta1 and beta2 must be in [0, 1)"));
        }
        if !(self.palm_clearance.is_finite() && self.palm_clearance >= 0.0) {
            return Err(RefineError::InvalidConfig("palm_clearance must be finite and >= 0"));
        }
        if !(self.palm_trigger.is_finite() && self.palm_trigger >= 0.0) {
            return Err(RefineError::InvalidConfig("palm_trigger must be finite and >= 0"));
        }
        if !(self.epsilon.is_finite() && self.epsilon > 0.0) {
            return Err(RefineError::InvalidConfig("epsilon must be finite and > 0"));
        }
        if !(self.hessian_step.is_finite() && self.hessian_step > 0.0) {
            return Err(RefineError::InvalidConfig("hessian_step must be finite and > 0"));
        }
        if !(self.opening_margin.is_finite() && self.opening_margin >= 0.0) {
            return Err(RefineError::InvalidConfig("opening_margin must be finite and >= 0"));
        }
        if !(self.collision_margin.is_finite()
            && (0.0..=MAX_COLLISION_MARGIN).contains(&self.collision_margin))
        {
            return Err(RefineError::InvalidConfig("collision_margin must be in 0..=0.05 m"));
        }
        if self.point_counts.total() > MAX_GRIPPER_POINTS {
            return Err(RefineError::Points(SampleError::TooManyPoints {
                requested: self.point_counts.total(),
                capacity: MAX_GRIPPER_POINTS,
            }));
        }
        Ok(())
    }
}

/// `x / |x|`, or zero at zero: the subgradient of `|x|` used by `L_reg`.
fn unit_or_zero(x: &Vec3) -> Vec3 {
    let n = x.norm();
    if n > 0.0 { x / n } else { Vec3::zeros() }
}

fn sign_or_zero(x: f32) -> f32 {
    if x > 0.0 {
        1.0
    } else if x < 0.0 {
        -1.0
    } else {
        0.0
    }
}

fn finite3(v: &Vec3) -> bool {
    v.iter().all(|c| c.is_finite())
}

/// Reads three consecutive parameters.
fn vec_at(params: &[f32; PARAMS], start: usize) -> Vec3 {
    let get = |i: usize| params.get(start + i).copied().unwrap_or(0.0);
    Vec3::new(get(0), get(1), get(2))
}

fn set_vec(params: &mut [f32; PARAMS], start: usize, v: &Vec3) {
    for (i, c) in v.iter().enumerate() {
        if let Some(slot) = params.get_mut(start + i) {
            *slot = *c;
        }
    }
}

/// A grasp's state after applying `params` to `initial`.
pub fn apply_offsets(initial: &GraspPoints, params: &[f32; PARAMS]) -> GraspPoints {
    GraspPoints {
        p1: initial.p1 + vec_at(params, 0),
        p2: initial.p2 + vec_at(params, 3),
        depth: initial.depth + params.get(6).copied().unwrap_or(0.0),
        approach: initial.approach + vec_at(params, 7),
    }
}

/// The refinement objective of one grasp: its losses and their analytic gradient as functions
/// of the offsets. Public so that hosts can inspect losses and tests can check gradients.
#[derive(Debug, Clone)]
pub struct GraspObjective<'a, S: ?Sized> {
    sdf: &'a S,
    config: RefineConfig,
    culling: Culling,
    initial: GraspPoints,
    points: GripperPoints<MAX_GRIPPER_POINTS>,
    /// `points` by coordinate (zero beyond them), for the posing and culling in lanes.
    lanes: Lanes,
    /// The culling bound's measured pairs, one per gripper point.
    anchors: Anchors,
}

/// Points by coordinate: four-lane chunks of the evaluation's posing and culling loop read
/// them so.
#[derive(Debug, Clone)]
struct Lanes {
    x: [f32; MAX_GRIPPER_POINTS],
    y: [f32; MAX_GRIPPER_POINTS],
    z: [f32; MAX_GRIPPER_POINTS],
}

impl Lanes {
    const ZERO: Lanes = Lanes {
        x: [0.0; MAX_GRIPPER_POINTS],
        y: [0.0; MAX_GRIPPER_POINTS],
        z: [0.0; MAX_GRIPPER_POINTS],
    };

    fn of(points: &[Vec3]) -> Lanes {
        let mut lanes = Lanes::ZERO;
        for (k, q) in points.iter().enumerate() {
            lanes.set(k, q);
        }
        lanes
    }

    fn set(&mut self, k: usize, q: &Vec3) {
        if let (Some(x), Some(y), Some(z)) =
            (self.x.get_mut(k), self.y.get_mut(k), self.z.get_mut(k))
        {
            (*x, *y, *z) = (q.x, q.y, q.z);
        }
    }

    fn get(&self, k: usize) -> Option<Vec3> {
        Some(Vec3::new(*self.x.get(k)?, *self.y.get(k)?, *self.z.get(k)?))
    }

    /// Points `4 c .. 4 c + 4` as lanes `[x, y, z]` (zero beyond the capacity).
    #[inline(always)]
    fn chunk(&self, c: usize) -> [f32x4; 3] {
        [lanes4(&self.x, c, 0.0), lanes4(&self.y, c, 0.0), lanes4(&self.z, c, 0.0)]
    }
}

/// Gripper point `k`'s anchor of the culling bound: a point `point[k]` where the field was
/// measured `distance[k]` (NaN: none, the point is evaluated).
#[derive(Debug, Clone)]
struct Anchors {
    point: Lanes,
    distance: [f32; MAX_GRIPPER_POINTS],
}

impl Anchors {
    const NONE: Anchors = Anchors { point: Lanes::ZERO, distance: [f32::NAN; MAX_GRIPPER_POINTS] };

    fn set(&mut self, k: usize, q: &Vec3, d: f32) {
        if let Some(s) = self.distance.get_mut(k) {
            *s = d;
            self.point.set(k, q);
        }
    }

    #[inline(always)]
    fn distance_chunk(&self, c: usize) -> f32x4 {
        lanes4(&self.distance, c, f32::NAN)
    }
}

/// `v[4 c .. 4 c + 4]` as one vector (`fill` beyond the capacity).
#[inline(always)]
fn lanes4(v: &[f32; MAX_GRIPPER_POINTS], c: usize, fill: f32) -> f32x4 {
    f32x4::from(v.as_chunks::<4>().0.get(c).copied().unwrap_or([fill; 4]))
}

/// Lane-wise square root, correctly rounded like `libm::sqrtf` (the vector instruction where
/// the target has one).
#[inline]
fn sqrt4(v: f32x4) -> f32x4 {
    #[cfg(any(target_feature = "sse", all(target_feature = "neon", target_arch = "aarch64")))]
    {
        v.sqrt()
    }
    #[cfg(not(any(
        target_feature = "sse",
        all(target_feature = "neon", target_arch = "aarch64")
    )))]
    {
        f32x4::from(v.to_array().map(libm::sqrtf))
    }
}

impl<'a, S: Sdf + ?Sized> GraspObjective<'a, S> {
    /// The objective of `initial`, with gripper points sampled at the initial width plus the
    /// margin (from `config.seed`) and [`Culling::DEFAULT`].
    pub fn new(
        sdf: &'a S,
        gripper: &GripperGeometry,
        initial: &GraspPoints,
        config: &RefineConfig,
    ) -> Result<Self, RefineError> {
        Self::with_culling(sdf, gripper, initial, config, Culling::DEFAULT)
    }

    /// [`GraspObjective::new`] with a chosen [`Culling`]. With culling on, this evaluates the
    /// field's distance at every gripper point once (the anchors).
    pub fn with_culling(
        sdf: &'a S,
        gripper: &GripperGeometry,
        initial: &GraspPoints,
        config: &RefineConfig,
        culling: Culling,
    ) -> Result<Self, RefineError> {
        config.validate()?;
        culling.validate()?;
        gripper.validate().map_err(RefineError::Gripper)?;
        let sample = SurfaceSample::new(gripper, config.point_counts, config.seed)
            .map_err(RefineError::Points)?;
        Self::with_sample(sdf, gripper, initial, config, culling, &sample)
    }

    /// [`GraspObjective::with_culling`] with the gripper points of `sample` (drawn for
    /// `gripper` from `config`'s counts and seed: a batch draws them once), placed at this
    /// grasp's opening.
    fn with_sample(
        sdf: &'a S,
        gripper: &GripperGeometry,
        initial: &GraspPoints,
        config: &RefineConfig,
        culling: Culling,
        sample: &SurfaceSample<MAX_GRIPPER_POINTS>,
    ) -> Result<Self, RefineError> {
        let opening = Self::opening(gripper, initial, config);
        let points = sample.place(gripper, opening).map_err(RefineError::Points)?;
        let mut objective = GraspObjective {
            sdf,
            config: *config,
            culling,
            initial: *initial,
            lanes: Lanes::of(points.points()),
            points,
            anchors: Anchors::NONE,
        };
        objective.set_anchors();
        Ok(objective)
    }

    /// Sets the anchors of the culling bound at the initial pose; leaves them NaN (every point
    /// evaluated) without culling or for an initial grasp without a pose.
    ///
    /// Every [`ANCHOR_PIVOT_STRIDE`]-th gripper point (a *pivot*) is measured first; another
    /// point that a pivot's distance already proves outside (`s_j - lambda |q_k - q_j| > 0`)
    /// takes that pivot's pair as its anchor (the one with the most slack: any measured pair
    /// bounds the field everywhere), and only the rest are measured. Exact like the culling
    /// itself; most of the 150 points lie centimetres from the object, so two batches measure
    /// a fraction of them.
    fn set_anchors(&mut self) {
        self.anchors = Anchors::NONE;
        let Culling::Lipschitz { constant } = self.culling else { return };
        if !self.initial.is_finite() {
            return;
        }
        let Ok(frame) = Algorithm2::new(&self.initial) else { return };
        let pose = frame.pose(self.initial.depth);
        let n = self.points.len();
        let mut posed = [Vec3::zeros(); MAX_GRIPPER_POINTS];
        for (a, q) in posed.iter_mut().zip(self.points.points()) {
            *a = pose.transform_point(q);
        }
        let mut batch = [Vec3::zeros(); MAX_GRIPPER_POINTS];
        let mut which = [0usize; MAX_GRIPPER_POINTS];
        let mut measured = [0.0f32; MAX_GRIPPER_POINTS];
        // The pivots.
        let mut m = 0;
        for ((k, q), (b, w)) in posed
            .iter()
            .enumerate()
            .take(n)
            .step_by(ANCHOR_PIVOT_STRIDE)
            .zip(batch.iter_mut().zip(which.iter_mut()))
        {
            (*b, *w) = (*q, k);
            m += 1;
        }
        self.measure_anchors(&batch, &which, &mut measured, m);
        // Pairs that prove a point outside (the field > 0).
        let mut pivots = KnownDistances::<MAX_PIVOTS>::new(self.config.collision_margin, constant);
        for (q, &d) in batch.iter().zip(&measured).take(m) {
            pivots.push(q, d);
        }
        // The others: anchored to a pivot that proves them outside, else measured.
        let mut rest = 0;
        for k in (0..n).filter(|k| k % ANCHOR_PIVOT_STRIDE != 0) {
            let Some(&q) = posed.get(k) else { continue };
            match pivots.best(&q) {
                Some((p, d)) => self.anchors.set(k, &p, d),
                None => {
                    if let (Some(b), Some(w)) = (batch.get_mut(rest), which.get_mut(rest)) {
                        (*b, *w) = (q, k);
                        rest += 1;
                    }
                }
            }
        }
        self.measure_anchors(&batch, &which, &mut measured, rest);
    }

    /// Measures the first `m` points of `batch` and makes them the anchors of the gripper
    /// points `which`.
    fn measure_anchors(
        &mut self,
        batch: &[Vec3; MAX_GRIPPER_POINTS],
        which: &[usize; MAX_GRIPPER_POINTS],
        measured: &mut [f32; MAX_GRIPPER_POINTS],
        m: usize,
    ) {
        let (Some(pts), Some(out)) = (batch.get(..m), measured.get_mut(..m)) else { return };
        self.sdf.distance_batch(pts, out);
        for ((&k, q), &d) in which.iter().zip(pts).zip(out.iter()) {
            self.anchors.set(k, q, d);
        }
    }

    fn opening(gripper: &GripperGeometry, initial: &GraspPoints, config: &RefineConfig) -> f32 {
        let width = initial.width();
        let width = if width.is_finite() { width } else { gripper.stroke };
        // At least the opening the gripper approaches with (the execution's), so that
        // refinement clears the fingers where they will be, not where they close to.
        gripper.clamp_opening(width + config.opening_margin).max(gripper.approach_opening(width))
    }

    /// Resamples the gripper points from `seed` (same opening), and their anchors.
    fn resample(&mut self, gripper: &GripperGeometry, seed: u64) -> Result<(), RefineError> {
        let opening = Self::opening(gripper, &self.initial, &self.config);
        self.points = GripperPoints::sample(gripper, opening, self.config.point_counts, seed)
            .map_err(RefineError::Points)?;
        self.lanes = Lanes::of(self.points.points());
        self.set_anchors();
        Ok(())
    }

    /// The gripper points in use (gripper frame).
    pub fn gripper_points(&self) -> &GripperPoints<MAX_GRIPPER_POINTS> {
        &self.points
    }

    /// The culling in use.
    pub fn culling(&self) -> Culling {
        self.culling
    }

    /// Gripper points `4 c .. 4 c + 4` posed by `pose` (lanes `[x, y, z]`; per coordinate
    /// `((r0 qx + r1 qy) + r2 qz) + t`, [`GraspPose::transform_point`]'s operations: the same
    /// bits), and a mask of those the culling bound cannot prove outside the object (bit `l`
    /// for point `4 c + l`: not `s0 - lambda |p - q0| > margin` for its anchor `(q0, s0)`, the
    /// norm summed as nalgebra's, `(dx^2 + dy^2) + dz^2`). Points beyond the sample are in no
    /// mask.
    fn pose_and_cull(&self, pose: &GraspPose, c: usize) -> ([f32x4; 3], u32) {
        let [qx, qy, qz] = self.lanes.chunk(c);
        let (r, t) = (&pose.rotation, &pose.translation);
        let row = |[r0, r1, r2]: [f32; 3], t: f32| {
            let s = f32x4::splat;
            ((s(r0) * qx + s(r1) * qy) + s(r2) * qz) + s(t)
        };
        let posed = [
            row([r.m11, r.m12, r.m13], t.x),
            row([r.m21, r.m22, r.m23], t.y),
            row([r.m31, r.m32, r.m33], t.z),
        ];
        let n = self.points.len();
        let valid = if 4 * c + 4 <= n { 0b1111 } else { (1u32 << n.saturating_sub(4 * c)) - 1 };
        let Culling::Lipschitz { constant } = self.culling else { return (posed, valid) };
        let [ax, ay, az] = self.anchors.point.chunk(c);
        let [px, py, pz] = posed;
        let (dx, dy, dz) = (px - ax, py - ay, pz - az);
        let norm = sqrt4((dx * dx + dy * dy) + dz * dz);
        let slack = self.anchors.distance_chunk(c) - f32x4::splat(constant) * norm;
        // NaN (no anchor) compares false: the point is evaluated.
        let outside = slack.simd_gt(f32x4::splat(self.config.collision_margin)).to_bitmask();
        (posed, !outside & valid)
    }

    /// Losses at the offsets `params`; with `gradient`, also writes `dL/dparams` into it.
    pub fn evaluate(
        &self,
        params: &[f32; PARAMS],
        gradient: Option<&mut [f32; PARAMS]>,
    ) -> Result<LossTerms, InvalidReason> {
        self.evaluate_at(params, gradient, &mut Scratch::new())
    }

    /// [`GraspObjective::evaluate`], then the gripper points it evaluated become the culling
    /// bound's anchors (their distances where they are now). A refinement moves each point by
    /// a millimetre or so per step, so the bound from the last evaluated state rules out far
    /// more points than the one from the initial state; it is as exact (the same
    /// [`Culling::Lipschitz`] constant, measured distances), so the losses do not change.
    pub fn evaluate_and_reanchor(
        &mut self,
        params: &[f32; PARAMS],
        gradient: Option<&mut [f32; PARAMS]>,
    ) -> Result<LossTerms, InvalidReason> {
        self.evaluate_and_reanchor_with(params, gradient, &mut Scratch::new())
    }

    /// [`GraspObjective::evaluate_and_reanchor`] in `scratch`'s buffers (a refinement passes
    /// the same ones to each of its evaluations).
    fn evaluate_and_reanchor_with(
        &mut self,
        params: &[f32; PARAMS],
        gradient: Option<&mut [f32; PARAMS]>,
        scratch: &mut Scratch,
    ) -> Result<LossTerms, InvalidReason> {
        let terms = self.evaluate_at(params, gradient, scratch)?;
        if self.culling != Culling::Off {
            let posed = scratch.query.get(CONTACTS..scratch.n).unwrap_or(&[]);
            let measured = scratch.dist.get(CONTACTS..scratch.n).unwrap_or(&[]);
            for ((&k, q), &d) in scratch.which.iter().zip(posed).zip(measured) {
                self.anchors.set(k, q, d);
            }
        }
        Ok(terms)
    }

    fn evaluate_at(
        &self,
        params: &[f32; PARAMS],
        gradient: Option<&mut [f32; PARAMS]>,
        scratch: &mut Scratch,
    ) -> Result<LossTerms, InvalidReason> {
        scratch.n = 0;
        if params.iter().any(|p| !p.is_finite()) {
            return Err(InvalidReason::NonFiniteGrasp);
        }
        let g = apply_offsets(&self.initial, params);
        if !g.is_finite() {
            return Err(InvalidReason::NonFiniteGrasp);
        }
        let frame = Algorithm2::new(&g).map_err(|_| InvalidReason::Degenerate)?;
        let pose = frame.pose(g.depth);
        let want_hessian =
            gradient.is_some() && self.config.normal_derivative != NormalDerivative::ConstantNormal;

        // One batch: p1, p2, the gripper points the culling bound cannot rule out.
        let Scratch { query, dist, grad, which, n: filled, batch } = scratch;
        let mut n = 0usize;
        let mut push = |q: Vec3, n: &mut usize| {
            if let Some(slot) = query.get_mut(*n) {
                *slot = q;
                *n += 1;
            }
        };
        push(g.p1, &mut n);
        push(g.p2, &mut n);
        // `CONTACTS` (both pushes land: the buffers hold `MAX_QUERY_POINTS`).
        let gripper_start = n;
        for c in 0..self.points.len().div_ceil(4).min(MAX_GRIPPER_POINTS / 4) {
            let ([px, py, pz], mut mask) = self.pose_and_cull(&pose, c);
            let (px, py, pz) = (px.to_array(), py.to_array(), pz.to_array());
            while mask != 0 {
                let l = mask.trailing_zeros() as usize;
                mask &= mask - 1;
                if let (Some(w), Some(&x), Some(&y), Some(&z)) =
                    (which.get_mut(n - gripper_start), px.get(l), py.get(l), pz.get(l))
                {
                    *w = 4 * c + l;
                    push(Vec3::new(x, y, z), &mut n);
                }
            }
        }
        let (Some(qs), Some(ds), Some(gs)) = (query.get(..n), dist.get_mut(..n), grad.get_mut(..n))
        else {
            return Err(InvalidReason::NonFiniteField);
        };
        // The buffers hold the last evaluation's values: what the field calls below do not
        // write reads as zero, as in fresh buffers.
        ds.fill(0.0);
        gs.fill(Vec3::zeros());
        *filled = n;
        // The contacts need their normals; the gripper points their distances, and their
        // gradients only where they are inside (L_collision's gradient is zero outside), so
        // the gradient pass (twice a distance's cost) runs on the penetrating points alone.
        let (contacts, points) = qs.split_at(gripper_start.min(qs.len()));
        let (contact_d, point_d) = ds.split_at_mut(gripper_start.min(ds.len()));
        let (contact_g, point_g) = gs.split_at_mut(gripper_start.min(gs.len()));
        self.sdf.distance_batch(points, point_d);
        let margin = self.config.collision_margin;
        let inside = if gradient.is_some() { Some((point_g, margin)) } else { None };
        contacts_and_inside(
            self.sdf, batch, contacts, contact_d, contact_g, points, point_d, inside,
        );
        if ds.iter().any(|d| !d.is_finite()) || gs.iter().any(|g| !finite3(g)) {
            return Err(InvalidReason::NonFiniteField);
        }
        let at = |i: usize| {
            (dist.get(i).copied().unwrap_or(0.0), grad.get(i).copied().unwrap_or_else(Vec3::zeros))
        };

        // L_anti.
        let (s1, g1) = at(0);
        let (s2, g2) = at(1);
        let (g1n, g2n) = (g1.norm(), g2.norm());
        if !(g1n > MIN_GRADIENT_NORM && g2n > MIN_GRADIENT_NORM) {
            return Err(InvalidReason::ZeroGradient);
        }
        let n1 = g1 / g1n;
        let n2 = g2 / g2n;
        let a = g.p1 - g.p2;
        let len = frame.width;
        let u = a / len;
        let w = n1 - n2;
        let anti = 2.0 - w.dot(&u);
        // L_touch.
        let touch = s1.abs() + s2.abs();
        // L_collision.
        let count = self.points.len();
        let inv_count = match self.config.collision_reduction {
            CollisionReduction::Mean if count > 0 => 1.0 / count as f32,
            CollisionReduction::Mean => 0.0,
            CollisionReduction::Sum => 1.0,
        };
        let mut collision = 0.0f32;
        for i in gripper_start..n {
            let (s, _) = at(i);
            if s < margin {
                collision += margin - s;
            }
        }
        collision *= inv_count;
        // L_reg.
        let dp1 = vec_at(params, 0);
        let dp2 = vec_at(params, 3);
        let dd = params.get(6).copied().unwrap_or(0.0);
        let dv = vec_at(params, 7);
        let reg = match self.config.reg_norm {
            RegNorm::Euclidean => dp1.norm() + dp2.norm() + dd.abs() + dv.norm(),
            RegNorm::Squared => {
                dp1.norm_squared() + dp2.norm_squared() + dd * dd + dv.norm_squared()
            }
        };

        let wts = &self.config.weights;
        let total = wts.anti * anti + wts.collision * collision + wts.touch * touch + wts.reg * reg;
        let terms = LossTerms { anti, touch, collision, reg, total };
        if !total.is_finite() {
            return Err(InvalidReason::NonFiniteField);
        }

        let Some(out) = gradient else {
            return Ok(terms);
        };

        // dL_anti / dp: through u = unit(p1 - p2) ...
        let pu_w = (w - u * u.dot(&w)) / len;
        let mut gp1 = -pu_w * wts.anti;
        let mut gp2 = pu_w * wts.anti;
        // ... and through the normals (Hessian option): dn/dp^T u = H (u - n (n . u)) / |grad|.
        if want_hessian {
            let t1 = u - n1 * n1.dot(&u);
            let t2 = u - n2 * n2.dot(&u);
            let [h1t1, h2t2] = self.hessian_products(&[(g.p1, t1, g1), (g.p2, t2, g2)])?;
            gp1 -= h1t1 * (wts.anti / g1n);
            gp2 += h2t2 * (wts.anti / g2n);
        }
        // dL_touch / dp.
        gp1 += g1 * (sign_or_zero(s1) * wts.touch);
        gp2 += g2 * (sign_or_zero(s2) * wts.touch);

        // dL_collision: upstream gradients on R's columns, the mid-point and the depth.
        let mut gx = Vec3::zeros();
        let mut gy = Vec3::zeros();
        let mut gz = Vec3::zeros();
        let mut gm = Vec3::zeros();
        for (slot, &k) in which.iter().enumerate().take(n - gripper_start) {
            let (s, gq) = at(gripper_start + slot);
            let Some(c) = self.points.points().get(k) else { continue };
            if s < margin {
                let dq = gq * (-inv_count * wts.collision);
                gx += dq * c.x;
                gy += dq * c.y;
                gz += dq * (c.z - g.depth);
                gm += dq;
            }
        }
        let g_depth_coll = -frame.z.dot(&gm);
        // Back through Algorithm 2: z = x cross y, x = unit(c), c = y cross v, y = unit(p2 - p1).
        gx += frame.y.cross(&gz);
        gy += gz.cross(&frame.x);
        let gc = (gx - frame.x * frame.x.dot(&gx)) / frame.cross_norm;
        gy += g.approach.cross(&gc);
        let gv = gc.cross(&frame.y);
        let ga = (gy - frame.y * frame.y.dot(&gy)) / len;
        gp2 += ga + gm * 0.5;
        gp1 += -ga + gm * 0.5;

        // dL_reg (Euclidean: subgradient 0 at 0).
        let (r1, r2, rd, rv) = match self.config.reg_norm {
            RegNorm::Euclidean => {
                (unit_or_zero(&dp1), unit_or_zero(&dp2), sign_or_zero(dd), unit_or_zero(&dv))
            }
            RegNorm::Squared => (dp1 * 2.0, dp2 * 2.0, 2.0 * dd, dv * 2.0),
        };
        gp1 += r1 * wts.reg;
        gp2 += r2 * wts.reg;
        let g_depth = g_depth_coll + rd * wts.reg;
        let gv = gv + rv * wts.reg;

        set_vec(out, 0, &gp1);
        set_vec(out, 3, &gp2);
        if let Some(slot) = out.get_mut(6) {
            *slot = g_depth;
        }
        set_vec(out, 7, &gv);
        if out.iter().any(|x| !x.is_finite()) {
            return Err(InvalidReason::NonFiniteField);
        }
        Ok(terms)
    }

    /// `H(p) t` for two `(p, t, grad(p))` triples by differences of the gradient along `t`, in
    /// one batch: central ([`HESSIAN_PROBES`] points) or forward from the given gradient (half
    /// as many), by [`RefineConfig::normal_derivative`] (`t = 0` gives 0).
    fn hessian_products(&self, at: &[(Vec3, Vec3, Vec3); 2]) -> Result<[Vec3; 2], InvalidReason> {
        let h = self.config.hessian_step;
        let central = self.config.normal_derivative == NormalDerivative::FiniteDifferenceHessian;
        // Per contact: `p + h t^`, and for the central difference `p - h t^` after it.
        let signs: &[f32] = if central { &[1.0, -1.0] } else { &[1.0] };
        let per_point = signs.len();
        let mut probes = [Vec3::zeros(); HESSIAN_PROBES];
        let mut lengths = [0.0f32; 2];
        for ((pair, (p, t, _)), len) in
            probes.chunks_exact_mut(per_point).zip(at).zip(lengths.iter_mut())
        {
            *len = t.norm();
            let dir = if *len > 0.0 { t / *len } else { Vec3::zeros() };
            for (probe, sign) in pair.iter_mut().zip(signs) {
                *probe = p + dir * (sign * h);
            }
        }
        let n = 2 * per_point;
        let mut dist = [0.0f32; HESSIAN_PROBES];
        let mut grad = [Vec3::zeros(); HESSIAN_PROBES];
        let (Some(pr), Some(d), Some(gr)) = (probes.get(..n), dist.get_mut(..n), grad.get_mut(..n))
        else {
            return Err(InvalidReason::NonFiniteField);
        };
        self.sdf.distance_gradient_batch(pr, d, gr);
        if gr.iter().any(|g| !finite3(g)) {
            return Err(InvalidReason::NonFiniteField);
        }
        let mut products = [Vec3::zeros(); 2];
        let pairs = gr.chunks_exact(per_point).zip(at).zip(lengths);
        for (prod, ((probed, (_, _, g0)), len)) in products.iter_mut().zip(pairs) {
            *prod = match probed {
                [plus, minus] => (plus - minus) * (len / (2.0 * h)),
                [plus] => (plus - g0) * (len / h),
                _ => Vec3::zeros(),
            };
        }
        Ok(products)
    }
}

/// Capacity of the pivots of `GraspObjective::set_anchors`.
const MAX_PIVOTS: usize = MAX_GRIPPER_POINTS / ANCHOR_PIVOT_STRIDE + 1;

/// The contacts `p1`, `p2`: the first queries of an evaluation's batch.
const CONTACTS: usize = 2;

// The posing and culling loop reads the gripper points in whole chunks of four.
const _: () = assert!(MAX_GRIPPER_POINTS.is_multiple_of(4));

/// The buffers of an evaluation, which a refinement reuses across its evaluations (filling
/// some 12 KB of fresh arrays each time was 3% of a refinement): the query batch (`p1`, `p2`,
/// then the gripper points the culling bound cannot rule out), its distances and gradients,
/// the gripper point of each slot after the contacts, and the gradient batch.
struct Scratch {
    query: [Vec3; MAX_QUERY_POINTS],
    dist: [f32; MAX_QUERY_POINTS],
    grad: [Vec3; MAX_QUERY_POINTS],
    which: [usize; MAX_GRIPPER_POINTS],
    /// Queries in the batch of the last evaluation that reached the field.
    n: usize,
    batch: GradientBatch,
}

impl Scratch {
    fn new() -> Self {
        Scratch {
            query: [Vec3::zeros(); MAX_QUERY_POINTS],
            dist: [0.0; MAX_QUERY_POINTS],
            grad: [Vec3::zeros(); MAX_QUERY_POINTS],
            which: [0; MAX_GRIPPER_POINTS],
            n: 0,
            batch: GradientBatch {
                query: [Vec3::zeros(); MAX_QUERY_POINTS],
                slot: [usize::MAX; MAX_QUERY_POINTS],
                d: [0.0; MAX_QUERY_POINTS],
                g: [Vec3::zeros(); MAX_QUERY_POINTS],
            },
        }
    }
}

/// [`contacts_and_inside`]'s batch: its points, the gripper slot of each after the contacts,
/// their distances and gradients.
struct GradientBatch {
    query: [Vec3; MAX_QUERY_POINTS],
    slot: [usize; MAX_QUERY_POINTS],
    d: [f32; MAX_QUERY_POINTS],
    g: [Vec3; MAX_QUERY_POINTS],
}

/// One gradient batch (so that its blocks are full): distances and gradients at the
/// `contacts`, and, with `inside_gradients` `(out, margin)`, the gradients of the gripper points
/// whose distance (in `distances`) is below `margin`; the other gripper points keep theirs,
/// and the gripper points' distances stay those given, so that the loss and its gradient count
/// the same points.
#[allow(clippy::too_many_arguments)]
fn contacts_and_inside<S: Sdf + ?Sized>(
    sdf: &S,
    batch: &mut GradientBatch,
    contacts: &[Vec3],
    contact_d: &mut [f32],
    contact_g: &mut [Vec3],
    points: &[Vec3],
    distances: &[f32],
    inside_gradients: Option<(&mut [Vec3], f32)>,
) {
    let GradientBatch { query, slot, d, g } = batch;
    let mut m = 0usize;
    let mut push = |q: Vec3, s: usize, m: &mut usize| {
        if let (Some(dst), Some(ds)) = (query.get_mut(*m), slot.get_mut(*m)) {
            *dst = q;
            *ds = s;
            *m += 1;
        }
    };
    for c in contacts {
        push(*c, usize::MAX, &mut m);
    }
    let first_point = m;
    if let Some(margin) = inside_gradients.as_ref().map(|(_, m)| *m) {
        for (i, (p, d)) in points.iter().zip(distances).enumerate() {
            if *d < margin {
                push(*p, i, &mut m);
            }
        }
    }
    let (Some(q), Some(dm), Some(gm)) = (query.get(..m), d.get_mut(..m), g.get_mut(..m)) else {
        return;
    };
    // Zero, as in fresh buffers, what the field call might not write.
    dm.fill(0.0);
    gm.fill(Vec3::zeros());
    sdf.distance_gradient_batch(q, dm, gm);
    for (((cd, cg), dv), gv) in contact_d.iter_mut().zip(contact_g.iter_mut()).zip(&*dm).zip(&*gm) {
        (*cd, *cg) = (*dv, *gv);
    }
    if let Some((out, _)) = inside_gradients {
        for (&i, gv) in slot.iter().zip(gm.iter()).take(m).skip(first_point) {
            if let Some(o) = out.get_mut(i) {
                *o = *gv;
            }
        }
    }
}

/// Mixes a step index into a seed (for [`PointSchedule::ResampleEveryStep`]).
fn step_seed(seed: u64, step: u32) -> u64 {
    let mut rng = crate::gripper_points::SplitMix64::new(seed ^ (u64::from(step) << 32));
    rng.next_u64()
}

/// Refines one grasp (with [`Culling::DEFAULT`]); never panics.
pub fn refine_grasp<S: Sdf + ?Sized>(
    sdf: &S,
    gripper: &GripperGeometry,
    initial: &GraspPoints,
    config: &RefineConfig,
) -> Result<RefinedGrasp, RefineError> {
    refine_grasp_with(sdf, gripper, initial, config, Culling::DEFAULT)
}

/// [`refine_grasp`] with a chosen [`Culling`].
pub fn refine_grasp_with<S: Sdf + ?Sized>(
    sdf: &S,
    gripper: &GripperGeometry,
    initial: &GraspPoints,
    config: &RefineConfig,
    culling: Culling,
) -> Result<RefinedGrasp, RefineError> {
    let objective = GraspObjective::with_culling(sdf, gripper, initial, config, culling)?;
    refine_objective(objective, gripper)
}

/// Adam on `objective` (made for `gripper`), from its initial grasp with its configuration;
/// the kept state and its result.
fn refine_objective<S: Sdf + ?Sized>(
    mut objective: GraspObjective<'_, S>,
    gripper: &GripperGeometry,
) -> Result<RefinedGrasp, RefineError> {
    // Copies: the objective is borrowed mutably below.
    let (initial, config) = (objective.initial, objective.config);
    let (initial, config) = (&initial, &config);
    let mut result = RefinedGrasp { grasp: *initial, ..RefinedGrasp::default() };
    let mut params = [0.0f32; PARAMS];
    let mut m = [0.0f32; PARAMS];
    let mut v = [0.0f32; PARAMS];
    let mut grad = [0.0f32; PARAMS];
    // The kept state: the lowest loss among the states the hand can open round (width within
    // the stroke), any state only when none is (the grasp is then as wide as it came).
    let mut best: Option<([f32; PARAMS], LossTerms, u32, bool)> = None;
    let (b1, b2) = (config.beta1, config.beta2);
    let (mut b1t, mut b2t) = (1.0f32, 1.0f32);
    let mut scratch = Scratch::new();
    for step in 0..=config.steps {
        if step > 0 && config.point_schedule == PointSchedule::ResampleEveryStep {
            objective.resample(gripper, step_seed(config.seed, step))?;
        }
        let last = step == config.steps;
        let evaluated = objective.evaluate_and_reanchor_with(
            &params,
            if last { None } else { Some(&mut grad) },
            &mut scratch,
        );
        let loss = match evaluated {
            Ok(loss) => loss,
            Err(reason) => {
                if step == 0 {
                    result.status = GraspStatus::Invalid(reason);
                    return Ok(result);
                }
                break;
            }
        };
        if step == 0 {
            result.initial_loss = loss;
        }
        let fits = apply_offsets(initial, &params).width() <= gripper.stroke;
        if best.as_ref().is_none_or(|&(_, b, _, b_fits)| {
            (fits && !b_fits) || (fits == b_fits && loss.total < b.total)
        }) {
            best = Some((params, loss, step, fits));
        }
        if last {
            break;
        }
        b1t *= b1;
        b2t *= b2;
        for (((p, mi), vi), gi) in
            params.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(grad.iter())
        {
            *mi = b1 * *mi + (1.0 - b1) * gi;
            *vi = b2 * *vi + (1.0 - b2) * gi * gi;
            let m_hat = *mi / (1.0 - b1t);
            let v_hat = *vi / (1.0 - b2t);
            *p -= config.learning_rate * m_hat / (libm::sqrtf(v_hat) + config.epsilon);
        }
    }
    if let Some((mut p, mut loss, step, _)) = best {
        let mut g = apply_offsets(initial, &p);
        // The anchors (every gripper point's last measured distance) clear most of the palm's
        // face without a query.
        let n = objective.points.len();
        let mut known = [Vec3::zeros(); MAX_GRIPPER_POINTS];
        for (k, q) in known.iter_mut().enumerate().take(n) {
            *q = objective.anchors.point.get(k).unwrap_or_else(Vec3::zeros);
        }
        let known_points = known.get(..n).unwrap_or(&[]);
        let known_distances = objective.anchors.distance.get(..n).unwrap_or(&[]);
        if crate::palm::clear_palm_known(
            objective.sdf,
            gripper,
            &mut g,
            config.palm_trigger,
            config.palm_clearance,
            known_points,
            known_distances,
        ) {
            if let Some(depth) = p.get_mut(6) {
                *depth = g.depth - initial.depth;
            }
            if let Ok(backed_off) = objective.evaluate_and_reanchor_with(&p, None, &mut scratch) {
                loss = backed_off;
            }
        }
        result.grasp = g;
        result.pose = g.to_pose().ok();
        result.loss = loss;
        result.best_step = step;
        result.status = if result.pose.is_some() {
            GraspStatus::Refined
        } else {
            GraspStatus::Invalid(InvalidReason::Degenerate)
        };
    }
    Ok(result)
}

/// Refines every grasp of `grasps` into `out` (same order, [`Culling::DEFAULT`]); returns the
/// number written.
///
/// Grasps are independent: a grasp's result does not depend on the others or on its position
/// in the batch. Fails as a whole only on a bad configuration, gripper or buffer size; bad
/// grasps are marked invalid in their slot.
pub fn refine_batch<S: Sdf + ?Sized>(
    sdf: &S,
    gripper: &GripperGeometry,
    grasps: &[GraspPoints],
    config: &RefineConfig,
    out: &mut [RefinedGrasp],
) -> Result<usize, RefineError> {
    refine_batch_with(sdf, gripper, grasps, config, Culling::DEFAULT, out)
}

/// [`refine_batch`] with a chosen [`Culling`].
pub fn refine_batch_with<S: Sdf + ?Sized>(
    sdf: &S,
    gripper: &GripperGeometry,
    grasps: &[GraspPoints],
    config: &RefineConfig,
    culling: Culling,
    out: &mut [RefinedGrasp],
) -> Result<usize, RefineError> {
    if grasps.len() > MAX_GRASPS_PER_BATCH {
        return Err(RefineError::BatchTooLarge { len: grasps.len() });
    }
    if out.len() < grasps.len() {
        return Err(RefineError::OutputTooSmall { needed: grasps.len(), got: out.len() });
    }
    config.validate()?;
    culling.validate()?;
    gripper.validate().map_err(RefineError::Gripper)?;
    // The gripper points are drawn once; each grasp places them at its own opening.
    let sample = SurfaceSample::new(gripper, config.point_counts, config.seed)
        .map_err(RefineError::Points)?;
    for (g, o) in grasps.iter().zip(out.iter_mut()) {
        let objective = GraspObjective::with_sample(sdf, gripper, g, config, culling, &sample)?;
        *o = refine_objective(objective, gripper)?;
    }
    Ok(grasps.len())
}

/// The selection rule: among valid grasps with `L_collision = 0`, the one with the smallest
/// `w_anti L_anti + w_touch L_touch`; if none is collision-free, the valid grasp with the smallest
/// total. Ties go to the lowest index; `None` when no grasp is valid.
pub fn select_grasp(results: &[RefinedGrasp], weights: &LossWeights) -> Option<usize> {
    let valid = || results.iter().enumerate().filter(|(_, r)| r.is_valid());
    let argmin = |score: &dyn Fn(&RefinedGrasp) -> f32, free_only: bool| {
        let mut best: Option<(usize, f32)> = None;
        for (i, r) in valid() {
            if free_only && r.loss.collision != 0.0 {
                continue;
            }
            let s = score(r);
            if best.is_none_or(|(_, b)| s < b) {
                best = Some((i, s));
            }
        }
        best.map(|(i, _)| i)
    };
    argmin(&|r| r.loss.grasp_quality(weights), true).or_else(|| argmin(&|r| r.loss.total, false))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sdf::Sphere;
    use crate::shapes::{Cuboid, Cylinder};

    /// Relative tolerance of the analytic gradient against central differences of the loss.
    const GRADIENT_RELATIVE_TOLERANCE: f32 = 0.02;
    /// Step of the finite differences of the total loss.
    const LOSS_FD_STEP: f32 = 2e-4;

    fn franka() -> GripperGeometry {
        GripperGeometry::FRANKA
    }

    fn mid_depth() -> f32 {
        0.5 * (franka().finger_base_z + franka().finger_tip_z)
    }

    /// An antipodal grasp across `center` along `axis`, half width `r`, approaching along
    /// `approach`.
    fn antipodal(center: Vec3, axis: Vec3, r: f32, approach: Vec3, depth: f32) -> GraspPoints {
        let y = axis.normalize();
        GraspPoints {
            p1: center - y * r,
            p2: center + y * r,
            depth,
            approach: approach.normalize(),
        }
    }

    fn loss_at<S: Sdf>(obj: &GraspObjective<'_, S>, p: &[f32; PARAMS]) -> f32 {
        obj.evaluate(p, None).unwrap().total
    }

    fn gradient_check<S: Sdf>(sdf: &S, g: &GraspPoints, params: [f32; PARAMS]) {
        for mode in
            [NormalDerivative::FiniteDifferenceHessian, NormalDerivative::ForwardDifferenceHessian]
        {
            let config = RefineConfig { normal_derivative: mode, ..RefineConfig::default() };
            gradient_check_with(sdf, g, params, &config);
        }
    }

    fn gradient_check_with<S: Sdf>(
        sdf: &S,
        g: &GraspPoints,
        params: [f32; PARAMS],
        config: &RefineConfig,
    ) {
        let obj = GraspObjective::new(sdf, &franka(), g, config).unwrap();
        let mut grad = [0.0; PARAMS];
        let terms = obj.evaluate(&params, Some(&mut grad)).unwrap();
        assert!(terms.collision > 0.0, "the check must exercise the collision term: {terms:?}");
        assert!(terms.anti > 1e-3 && terms.touch > 1e-4 && terms.reg > 0.0, "{terms:?}");
        let mut fd = [0.0; PARAMS];
        for i in 0..PARAMS {
            let mut plus = params;
            let mut minus = params;
            plus[i] += LOSS_FD_STEP;
            minus[i] -= LOSS_FD_STEP;
            fd[i] = (loss_at(&obj, &plus) - loss_at(&obj, &minus)) / (2.0 * LOSS_FD_STEP);
        }
        let scale = fd.iter().map(|x| x * x).sum::<f32>().sqrt();
        for i in 0..PARAMS {
            assert!(
                (grad[i] - fd[i]).abs() <= GRADIENT_RELATIVE_TOLERANCE * scale,
                "param {i}: analytic {} vs finite difference {} (scale {scale})\n{grad:?}\n{fd:?}",
                grad[i],
                fd[i]
            );
        }
    }

    #[test]
    fn analytic_gradient_matches_finite_differences() {
        // Objects wider than the stroke, approached shallowly: the palm and both fingers dip
        // into them, so every term (and the chain rule through Algorithm 2) is active.
        let sphere = Sphere { center: Vec3::new(0.0, 0.0, 0.0), radius: 0.045 };
        let g = antipodal(
            sphere.center + Vec3::new(0.0, 0.0, 0.004),
            Vec3::new(0.1, 1.0, 0.05),
            0.046,
            Vec3::new(0.1, 0.0, -1.0),
            0.066 + 0.02,
        );
        let params = [0.002, -0.001, 0.003, -0.002, 0.001, 0.0015, 0.001, 0.02, -0.03, 0.01];
        gradient_check(&sphere, &g, params);

        // A lying cylinder (smooth away from its caps and axis), approached from above.
        let cylinder =
            Cylinder { center: Vec3::zeros(), axis: Vec3::x(), radius: 0.045, half_height: 0.3 };
        let g = antipodal(
            Vec3::new(0.01, 0.0, 0.003),
            Vec3::new(0.0, 1.0, 0.1),
            0.046,
            Vec3::new(0.0, 0.05, -1.0),
            0.066 + 0.025,
        );
        let params = [0.001, 0.002, -0.001, 0.0015, -0.002, 0.001, -0.001, -0.01, 0.02, 0.015];
        gradient_check(&cylinder, &g, params);
    }

    fn refine(sdf: &dyn Sdf, g: &GraspPoints, config: &RefineConfig) -> RefinedGrasp {
        let r = refine_grasp(sdf, &franka(), g, config).unwrap();
        assert!(r.is_valid(), "{r:?}");
        r
    }

    /// Depth that keeps the palm (top face at z = 0.066) 5 mm clear of objects reaching 0.03 m
    /// towards it, with the contacts inside the finger band.
    const CLEAR_DEPTH: f32 = 0.066 + 0.035;

    fn perturbed_shapes() -> (Sphere, Cuboid, Cylinder) {
        (
            Sphere { center: Vec3::zeros(), radius: 0.03 },
            Cuboid { center: Vec3::zeros(), half_extents: Vec3::new(0.02, 0.025, 0.05) },
            Cylinder { center: Vec3::zeros(), axis: Vec3::z(), radius: 0.025, half_height: 0.05 },
        )
    }

    /// Antipodal grasps across y, approached along -x, with both contacts pushed 2.5-3 mm off
    /// the surface and a little sideways.
    fn perturbed(r: f32) -> GraspPoints {
        let mut g = antipodal(Vec3::zeros(), Vec3::y(), r, -Vec3::x(), CLEAR_DEPTH);
        g.p1 += Vec3::new(0.001, -0.003, 0.0015);
        g.p2 += Vec3::new(-0.0005, 0.0025, -0.001);
        g
    }

    /// With the paper's weights refinement never returns a worse state than its input (the
    /// best evaluated state is kept), and strictly improves grasps whose contacts are pushed
    /// sideways along the surface (the antipodal term's gradient outweighs the regulariser's).
    #[test]
    fn refinement_lowers_the_loss_of_perturbed_grasps() {
        let (sphere, cube, cylinder) = perturbed_shapes();
        let shapes: [(&dyn Sdf, f32); 3] = [(&sphere, 0.03), (&cube, 0.025), (&cylinder, 0.025)];
        for (sdf, r) in shapes {
            let out = refine(sdf, &perturbed(r), &RefineConfig::default());
            assert!(out.loss.total <= out.initial_loss.total, "{out:?}");
            assert_eq!(out.loss.collision, 0.0);
        }
        // Sideways perturbations on the sphere and the cylinder (curved: the normals tilt).
        let curved: [(&dyn Sdf, f32); 2] = [(&sphere, 0.03), (&cylinder, 0.025)];
        for (sdf, r) in curved {
            let mut g = antipodal(Vec3::zeros(), Vec3::y(), r, -Vec3::x(), CLEAR_DEPTH);
            g.p1 = Vec3::new(0.0, -libm::sqrtf(r * r - 0.009 * 0.009), 0.009);
            let out = refine(sdf, &g, &RefineConfig::default());
            assert!(
                out.loss.total < out.initial_loss.total && out.loss.anti < out.initial_loss.anti,
                "{:?} -> {:?}",
                out.initial_loss,
                out.loss
            );
        }
    }

    /// With the paper's Euclidean regulariser, whose gradient (200 per unit offset) outweighs
    /// L_touch's (20), L_touch cannot pull a contact back along its normal (and L_anti does not
    /// see that motion): the kept state is the input. With the squared regulariser the contacts
    /// return to the surface.
    #[test]
    fn with_a_squared_regulariser_contacts_return_to_the_surface() {
        /// Within two Adam steps of this learning rate.
        const ON_SURFACE: f32 = 1e-3;
        let (sphere, cube, cylinder) = perturbed_shapes();
        let shapes: [(&dyn Sdf, f32); 3] = [(&sphere, 0.03), (&cube, 0.025), (&cylinder, 0.025)];
        let config = RefineConfig {
            reg_norm: RegNorm::Squared,
            learning_rate: 5e-4,
            steps: 30,
            ..RefineConfig::default()
        };
        for (sdf, r) in shapes {
            let paper = refine(sdf, &perturbed(r), &RefineConfig::default());
            assert_eq!(paper.best_step, 0, "paper weights keep the input: {paper:?}");
            let out = refine(sdf, &perturbed(r), &config);
            assert!(
                out.loss.touch < 0.5 * out.initial_loss.touch,
                "{:?} -> {:?}",
                out.initial_loss,
                out.loss
            );
            for p in [out.grasp.p1, out.grasp.p2] {
                let d = sdf.distance(&p);
                assert!(d.abs() < ON_SURFACE, "{p:?} is {d} from the surface");
            }
        }
    }

    #[test]
    fn a_grasp_in_collision_is_pushed_out() {
        // A block reaching x = 0.02 towards a gripper approaching along -x; the depth puts the
        // palm's top face (z = 0.066) 15 mm inside it.
        let block = Cuboid { center: Vec3::zeros(), half_extents: Vec3::new(0.02, 0.03, 0.1) };
        let g = antipodal(Vec3::zeros(), Vec3::y(), 0.03, -Vec3::x(), 0.066 + 0.005);
        let point_counts = PointCounts { palm: 100, per_finger: 30 };
        let paper = refine(&block, &g, &RefineConfig { point_counts, ..RefineConfig::default() });
        assert!(paper.initial_loss.collision > 0.0, "{:?}", paper.initial_loss);
        // The mean collision loss (weight 10, a few points inside) cannot pay for the
        // regulariser and the contacts' jitter that Adam's first step brings:
        assert_eq!(paper.best_step, 0, "{paper:?}");
        // Summed over the points with a squared regulariser, it pushes the gripper out.
        let config = RefineConfig {
            steps: 30,
            point_counts,
            reg_norm: RegNorm::Squared,
            collision_reduction: CollisionReduction::Sum,
            ..RefineConfig::default()
        };
        let r = refine(&block, &g, &config);
        assert!(
            r.loss.collision < 0.5 * r.initial_loss.collision,
            "{:?} -> {:?}",
            r.initial_loss,
            r.loss
        );
        assert!(r.grasp.depth > g.depth, "the gripper backs off: {} -> {}", g.depth, r.grasp.depth);
    }

    #[test]
    fn both_normal_derivatives_reduce_the_antipodal_loss() {
        // A cylinder lying along x, gripped across y by a chord that misses the axis and is
        // skewed along it: both the direction and the normals carry an antipodal gradient.
        let r = 0.025f32;
        let cylinder =
            Cylinder { center: Vec3::zeros(), axis: Vec3::x(), radius: r, half_height: 0.1 };
        let (o1, o2) = (0.008f32, -0.003f32);
        let g = GraspPoints {
            p1: Vec3::new(0.004, -libm::sqrtf(r * r - o1 * o1), o1),
            p2: Vec3::new(-0.003, libm::sqrtf(r * r - o2 * o2), o2),
            depth: CLEAR_DEPTH,
            approach: -Vec3::z(),
        };
        let mut refined = [0.0f32; 2];
        for (k, mode) in
            [NormalDerivative::FiniteDifferenceHessian, NormalDerivative::ConstantNormal]
                .into_iter()
                .enumerate()
        {
            // (the forward-difference Hessian follows the central one's path: the gradient check)
            let config = RefineConfig { normal_derivative: mode, ..RefineConfig::default() };
            let out = refine(&cylinder, &g, &config);
            assert!(
                out.loss.anti < out.initial_loss.anti,
                "{mode:?}: {:?} -> {:?}",
                out.initial_loss,
                out.loss
            );
            refined[k] = out.loss.anti;
        }
        assert_ne!(refined[0], refined[1], "the two options take different paths");
    }

    /// On a sphere `n1 - n2 = (p1 - p2) / r` is always parallel to `unit(p1 - p2)`: the
    /// constant-normal approximation has no antipodal gradient at all, only the Hessian option
    /// improves an off-centre chord.
    #[test]
    fn on_a_sphere_only_the_hessian_option_sees_an_off_centre_chord() {
        let r = 0.03f32;
        let sphere = Sphere { center: Vec3::zeros(), radius: r };
        let (o1, o2) = (0.008f32, -0.003f32);
        let g = GraspPoints {
            p1: Vec3::new(0.0, -libm::sqrtf(r * r - o1 * o1), o1),
            p2: Vec3::new(0.0, libm::sqrtf(r * r - o2 * o2), o2),
            depth: CLEAR_DEPTH,
            approach: -Vec3::x(),
        };
        let exact = refine(&sphere, &g, &RefineConfig::default());
        assert!(exact.loss.anti < exact.initial_loss.anti, "{exact:?}");
        let config = RefineConfig {
            normal_derivative: NormalDerivative::ConstantNormal,
            ..RefineConfig::default()
        };
        let approx = refine(&sphere, &g, &config);
        assert_eq!(approx.best_step, 0, "{approx:?}");
    }

    /// Culling changes the cost, not the result: refined grasps are identical with and without
    /// it, while far fewer points are evaluated.
    #[test]
    fn culling_gives_the_same_refinement_for_less_work() {
        let block = Cuboid { center: Vec3::zeros(), half_extents: Vec3::new(0.02, 0.03, 0.1) };
        let (sphere, _, cylinder) = perturbed_shapes();
        let colliding = antipodal(Vec3::zeros(), Vec3::y(), 0.03, -Vec3::x(), 0.066 + 0.005);
        let margin = RefineConfig { collision_margin: 0.004, ..RefineConfig::default() };
        let cases: [(&dyn Sdf, GraspPoints, RefineConfig); 5] = [
            (&sphere, perturbed(0.03), RefineConfig::default()),
            (&cylinder, perturbed(0.025), RefineConfig::default()),
            (&sphere, perturbed(0.03), margin),
            (&cylinder, perturbed(0.025), margin),
            (
                &block,
                colliding,
                RefineConfig {
                    steps: 30,
                    reg_norm: RegNorm::Squared,
                    collision_reduction: CollisionReduction::Sum,
                    ..RefineConfig::default()
                },
            ),
        ];
        for (case, (sdf, g, config)) in cases.into_iter().enumerate() {
            let count = |culling: Culling| {
                let field = crate::sdf::Counting::new(sdf);
                let r = refine_grasp_with(&field, &franka(), &g, &config, culling).unwrap();
                (r, field.points())
            };
            let (full, full_points) = count(Culling::Off);
            let (culled, culled_points) = count(Culling::DEFAULT);
            assert!(full.is_valid());
            assert_eq!(full, culled);
            // The 30-step case moves the gripper by centimetres: fewer points are culled.
            let factor = if case < 4 { 2 } else { 1 };
            assert!(
                culled_points * factor < full_points,
                "case {case}: culling evaluated {culled_points} of {full_points} points"
            );
        }
        let bad = Culling::Lipschitz { constant: f32::NAN };
        assert!(matches!(
            refine_grasp_with(&sphere, &franka(), &perturbed(0.03), &RefineConfig::default(), bad),
            Err(RefineError::InvalidConfig(_))
        ));
    }

    /// Reused buffers give what fresh ones do: the losses, gradients and anchors of a sequence
    /// of evaluations through one scratch equal those of fresh buffers each time, through
    /// states whose batches grow and shrink (so that stale slots would show).
    #[test]
    fn a_reused_scratch_gives_what_fresh_buffers_give() {
        let block = Cuboid { center: Vec3::zeros(), half_extents: Vec3::new(0.02, 0.03, 0.1) };
        let g = antipodal(Vec3::zeros(), Vec3::y(), 0.03, -Vec3::x(), 0.066 + 0.005);
        let config = RefineConfig::default();
        let mut reused = GraspObjective::new(&block, &franka(), &g, &config).unwrap();
        let mut fresh = reused.clone();
        let mut scratch = Scratch::new();
        let mut sizes = std::vec::Vec::new();
        for k in 0..12 {
            let mut params = [0.0f32; PARAMS];
            // The depth in and out: the palm in the block, then clear of it, then in again.
            params[6] = [0.0, 0.03, -0.01, 0.05, 0.0, 0.02][k % 6];
            params[0] = 0.001 * k as f32;
            let (mut ga, mut gb) = ([0.0f32; PARAMS], [0.0f32; PARAMS]);
            let with_gradient = k % 3 != 2;
            let a = reused.evaluate_and_reanchor_with(
                &params,
                with_gradient.then_some(&mut ga),
                &mut scratch,
            );
            let b = fresh.evaluate_and_reanchor(&params, with_gradient.then_some(&mut gb));
            assert_eq!(a, b, "evaluation {k}");
            assert_eq!(ga, gb, "evaluation {k}");
            assert_eq!(
                reused.anchors.distance.map(f32::to_bits),
                fresh.anchors.distance.map(f32::to_bits)
            );
            sizes.push(scratch.n);
        }
        assert!(sizes.iter().max() > sizes.iter().min(), "batches {sizes:?}");
    }

    #[test]
    fn invalid_grasps_are_marked_not_propagated() {
        let sphere = Sphere { center: Vec3::zeros(), radius: 0.03 };
        let good = antipodal(Vec3::zeros(), Vec3::y(), 0.03, -Vec3::x(), mid_depth());
        let mut nan = good;
        nan.p1.x = f32::NAN;
        let mut degenerate = good;
        degenerate.p2 = degenerate.p1;
        let mut parallel = good;
        parallel.approach = Vec3::y();
        let grasps = [nan, good, degenerate, parallel];
        let mut out = [RefinedGrasp::default(); 4];
        let n =
            refine_batch(&sphere, &franka(), &grasps, &RefineConfig::default(), &mut out).unwrap();
        assert_eq!(n, 4);
        assert_eq!(out[0].status, GraspStatus::Invalid(InvalidReason::NonFiniteGrasp));
        assert!(out[1].is_valid());
        assert_eq!(out[2].status, GraspStatus::Invalid(InvalidReason::Degenerate));
        assert_eq!(out[3].status, GraspStatus::Invalid(InvalidReason::Degenerate));
        assert_eq!(select_grasp(&out, &LossWeights::PAPER), Some(1));

        // A field that returns NaN everywhere.
        struct NanField;
        impl Sdf for NanField {
            fn distance(&self, _: &Vec3) -> f32 {
                f32::NAN
            }
            fn distance_gradient(&self, _: &Vec3) -> (f32, Vec3) {
                (f32::NAN, Vec3::zeros())
            }
        }
        let r = refine_grasp(&NanField, &franka(), &good, &RefineConfig::default()).unwrap();
        assert_eq!(r.status, GraspStatus::Invalid(InvalidReason::NonFiniteField));

        // Batch and buffer limits.
        let mut small = [RefinedGrasp::default(); 1];
        assert!(matches!(
            refine_batch(&sphere, &franka(), &grasps, &RefineConfig::default(), &mut small),
            Err(RefineError::OutputTooSmall { .. })
        ));
        let bad = RefineConfig { learning_rate: f32::NAN, ..RefineConfig::default() };
        assert!(matches!(
            refine_batch(&sphere, &franka(), &grasps, &bad, &mut out),
            Err(RefineError::InvalidConfig(_))
        ));
    }

    #[test]
    fn the_kept_state_is_the_one_whose_loss_was_evaluated() {
        let sphere = Sphere { center: Vec3::zeros(), radius: 0.03 };
        let mut g = antipodal(Vec3::zeros(), Vec3::y(), 0.03, -Vec3::x(), mid_depth());
        g.p1 += Vec3::new(0.0, -0.002, 0.001);
        let config = RefineConfig::default();
        let r = refine(&sphere, &g, &config);
        // Re-evaluating the returned grasp from scratch gives the reported losses (except the
        // regulariser, which is measured from the input).
        let obj = GraspObjective::new(&sphere, &franka(), &r.grasp, &config).unwrap();
        let fresh = obj.evaluate(&[0.0; PARAMS], None).unwrap();
        const SAME_LOSS: f32 = 1e-5;
        assert!((fresh.anti - r.loss.anti).abs() < SAME_LOSS);
        assert!((fresh.touch - r.loss.touch).abs() < SAME_LOSS);
        assert!((fresh.collision - r.loss.collision).abs() < SAME_LOSS);
        assert!(r.best_step <= config.steps);
    }

    #[test]
    fn selection_prefers_collision_free_then_quality() {
        let mk = |anti: f32, touch: f32, collision: f32, total: f32| RefinedGrasp {
            loss: LossTerms { anti, touch, collision, reg: 0.0, total },
            status: GraspStatus::Refined,
            ..RefinedGrasp::default()
        };
        let w = LossWeights::PAPER;
        let results =
            [mk(0.01, 0.0, 0.001, 1.0), mk(0.2, 0.0, 0.0, 30.0), mk(0.1, 0.001, 0.0, 20.0)];
        assert_eq!(select_grasp(&results, &w), Some(2));
        let colliding = [mk(0.01, 0.0, 0.01, 5.0), mk(0.0, 0.0, 0.02, 3.0)];
        assert_eq!(select_grasp(&colliding, &w), Some(1));
        assert_eq!(select_grasp(&[RefinedGrasp::default()], &w), None);
    }

    #[test]
    fn the_kept_state_is_one_the_hand_can_open_round() {
        // A sphere 1 mm wider than the Franka's 8 cm stroke, the contacts 3 mm inside it: with
        // the squared regulariser the contacts return to the surface (the test above), which
        // here is wider than the hand; the states on the way out are narrower and better.
        let stroke = franka().stroke;
        let sphere = Sphere { center: Vec3::zeros(), radius: 0.5 * stroke + 0.0005 };
        let g = antipodal(Vec3::zeros(), Vec3::y(), 0.5 * stroke - 0.0025, Vec3::z(), mid_depth());
        let config = RefineConfig {
            reg_norm: RegNorm::Squared,
            learning_rate: 5e-4,
            steps: 30,
            ..RefineConfig::default()
        };
        let r = refine(&sphere, &g, &config);
        assert!(r.grasp.width() <= stroke, "kept {} m, stroke {stroke} m: {r:?}", r.grasp.width());
        assert!(r.best_step > 0 && r.loss.total < r.initial_loss.total, "{r:?}");
    }

    #[test]
    fn a_collision_margin_makes_points_near_the_surface_pay() {
        // A block whose face is 1 mm outside the fingers' inner faces at the opening: clear for
        // the paper's loss, inside a 3 mm margin.
        let config = RefineConfig { collision_margin: 0.003, ..RefineConfig::default() };
        let g = antipodal(Vec3::zeros(), Vec3::y(), 0.03, -Vec3::x(), CLEAR_DEPTH);
        let opening = GraspObjective::<Cuboid>::opening(&franka(), &g, &config);
        let block = Cuboid {
            center: Vec3::zeros(),
            half_extents: Vec3::new(0.02, 0.5 * opening - 0.001, 0.1),
        };
        let terms = |c: &RefineConfig| {
            GraspObjective::new(&block, &franka(), &g, c)
                .unwrap()
                .evaluate(&[0.0; PARAMS], None)
                .unwrap()
        };
        assert_eq!(terms(&RefineConfig::default()).collision, 0.0);
        assert!(terms(&config).collision > 0.0, "{:?}", terms(&config));
        // A margin out of range is refused.
        let too_large = RefineConfig { collision_margin: 0.2, ..RefineConfig::default() };
        assert!(matches!(
            refine_grasp(&block, &franka(), &g, &too_large),
            Err(RefineError::InvalidConfig(_))
        ));
        let nan = RefineConfig { collision_margin: f32::NAN, ..RefineConfig::default() };
        assert!(matches!(
            refine_grasp(&block, &franka(), &g, &nan),
            Err(RefineError::InvalidConfig(_))
        ));
    }
}
