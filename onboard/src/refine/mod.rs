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

    /// The bound on the field's gradient norm the culling assumes (infinite without culling:
    /// no measurement proves anything).
    fn lipschitz(&self) -> f32 {
        match *self {
            Culling::Off => f32::INFINITY,
            Culling::Lipschitz { constant } => constant,
        }
    }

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

#[inline]
fn finite3(v: &Vec3) -> bool {
    v.x.is_finite() & v.y.is_finite() & v.z.is_finite()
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

mod lanes;
mod objective;

pub use objective::GraspObjective;
use objective::refine_objective;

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
mod tests;
