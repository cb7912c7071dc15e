//! Physics grasp trials: does a parallel-jaw grasp hold the object?
//!
//! A trial takes the object ([`PreparedObject`]: its mesh, convex decomposition and volume),
//! the gripper ([`GripperGeometry`]), a grasp ([`GraspPose`]: rotation, translation and width
//! in the object frame), a [`Protocol`] and a seed, and returns a [`TrialOutcome`]:
//!
//! 1. The seed's generator perturbs the grasp pose by at most [`PoseJitter`] (the execution
//!    error of an arm; zero for an exact replay) and picks the shake motions' signs.
//! 2. The fingers open to twice the grasp width (at least the width plus the gripper's
//!    approach clearance per finger) where the stroke allows, else fully; a grasp
//!    wider than the stroke is [`TrialReason::TooWide`]. If the palm or a finger box then
//!    overlaps the object (its convex parts when they are the collider, and its mesh), the trial stops:
//!    [`TrialReason::InitialCollision`].
//! 3. The scene (see `scene.rs`) is built with the object at rest; the finger motors close at
//!    [`PhysicsSettings::close_speed_mps`] with the gripper's force limit until the fingers
//!    stop. Unless both touch the object: [`TrialReason::NoContact`].
//! 4. The protocol runs (see [`protocol`]): the reference load test or the lift-shake test.
//!
//! A trial is deterministic: the same inputs and seed give the same outcome, bit for bit, on
//! one machine and build (rapier's single-threaded pipeline is deterministic; this crate does
//! not enable its `parallel` feature). [`run_batch`] runs many grasps on one object in
//! parallel with rayon, each with its own seed derived from the batch seed and its index, so a
//! batch's outcomes do not depend on the number of threads.
//!
//! Early exit ([`TrialSettings::early_exit`], on by default): the reference protocol stops with
//! a success once the object is at rest under load, provided that even creeping at 1 mm/s
//! for the rest of the load it could not reach half the failure displacement (a body at rest
//! under a constant load stays at rest); both protocols stop with a failure as soon as the
//! object is past recovery. The outcome says when it ended early
//! ([`TrialOutcome::ended_early`]). At rest means either of:
//!
//! - *still*: after 1 s of load, slower than 1 mm/s for 0.5 s;
//! - *chattering in place*: after 4.5 s of load, the means of its centre of mass over three
//!   consecutive 1.5 s blocks within 0.75 mm of each other (a mean drift under 0.25 mm/s). Stiff
//!   contacts on a thin rim chatter: a rim-held bowl shakes at 50-120 mm/s with a
//!   sub-millimetre amplitude, so the speed test never fires and every bowl trial ran the whole
//!   15 s. A chattering pinch can also work loose after standing still for a few seconds (the
//!   Franka mug's rim pinches: three 0.25 s blocks within 0.5 mm gave 10 false holds in
//!   1000), hence the long blocks; chosen on 2,200 recorded full-length trials
//!   (docs/MEASUREMENTS.md, issue 3).

mod collision;
pub mod outcome;
pub mod protocol;
mod scene;

use std::sync::{Arc, OnceLock};

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::{Mat3, Quat};
use rapier3d::math::{Pose, Vector};
use rapier3d::parry::mass_properties::MassProperties;
use rapier3d::parry::shape::{Cuboid, SharedShape, TriMeshFlags};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use transgrasp_protocol::gripper::GripperGeometry;

pub use outcome::{ContactInfo, TraceSample, TrialOutcome, TrialPhase, TrialReason};
pub use protocol::{LiftShakeProtocol, Protocol, ReferenceProtocol, ShakeKind, ShakeMotion};

use crate::SimError;
use crate::decompose::{CacheSource, ConvexDecomposition, DecompositionCache, VhacdSettings};
use crate::object::ObjectMesh;
use scene::Scene;

/// Largest deviation of `R^T R` from the identity accepted for a grasp rotation.
const ORTHONORMAL_TOLERANCE: f32 = 1e-3;
/// Finger speed below which the closing fingers count as stopped (m/s).
const CLOSE_STILL_SPEED: f32 = 0.005;
/// How long the fingers must be still to end the closing (s).
const CLOSE_STILL_TIME: f32 = 0.05;
/// Opening below which the fingers closed on nothing (m).
const CLOSED_EMPTY_OPENING: f32 = 2e-4;
/// Early success, still: speed below which the object counts as at rest (m/s).
const QUIET_SPEED: f32 = 1e-3;
/// Early success, still: how long it must be slower than [`QUIET_SPEED`] (s).
const QUIET_TIME: f32 = 0.5;
/// Early success, chattering in place: the block over which the centre of mass is averaged (s).
const CHATTER_BLOCK: f32 = 1.5;
/// Early success, chattering in place: largest drift speed of the block means (m/s).
const CHATTER_DRIFT_SPEED: f32 = 2.5e-4;
/// Early success, chattering in place: load time before it may be declared (s).
const CHATTER_MIN_LOAD_TIME: f32 = 4.5;
/// Early success: load time before it may be declared (s).
const MIN_LOAD_TIME: f32 = 1.0;
/// Lift-shake: drift in the palm frame at which the object is gone for good (m).
const LOST_DRIFT: f32 = 0.25;

/// A grasp in the object frame: the gripper frame's pose and the grasp width.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GraspPose {
    /// Rotation, row-major (`rotation[i][j]` = R_ij): its columns are the gripper's x, y
    /// (closing) and z (approach) axes in the object frame.
    pub rotation: [[f32; 3]; 3],
    /// Position of the gripper frame's origin (the centre of the palm's mounting face) in
    /// the object frame (m).
    pub translation: [f32; 3],
    /// Distance between the two contacts (m).
    pub width: f32,
}

impl GraspPose {
    /// A grasp from its gripper axes (columns of R) in the object frame.
    pub fn from_axes(
        x: [f32; 3],
        y: [f32; 3],
        z: [f32; 3],
        translation: [f32; 3],
        width: f32,
    ) -> Self {
        let rotation = [[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]];
        Self { rotation, translation, width }
    }

    /// Checks finiteness, orthonormality (within 1e-3, determinant +1) and width > 0.
    pub fn validate(&self) -> Result<(), SimError> {
        let finite = self.rotation.iter().flatten().chain(&self.translation).all(|v| v.is_finite());
        if !finite || !self.width.is_finite() {
            return Err(SimError::InvalidGrasp("grasp has a non-finite value".to_string()));
        }
        if self.width <= 0.0 {
            return Err(SimError::InvalidGrasp(format!(
                "grasp width {} is not positive",
                self.width
            )));
        }
        let m = self.matrix();
        let gram = m.transpose() * m;
        let err =
            (gram - Mat3::IDENTITY).to_cols_array().iter().fold(0.0f32, |a, v| a.max(v.abs()));
        if err > ORTHONORMAL_TOLERANCE || m.determinant() <= 0.0 {
            return Err(SimError::InvalidGrasp(format!(
                "grasp rotation is not a rotation (|R^T R - I| = {err:.2e}, det = {:.3})",
                m.determinant()
            )));
        }
        Ok(())
    }

    fn matrix(&self) -> Mat3 {
        let r = &self.rotation;
        Mat3::from_cols(
            Vector::new(r[0][0], r[1][0], r[2][0]),
            Vector::new(r[0][1], r[1][1], r[2][1]),
            Vector::new(r[0][2], r[1][2], r[2][2]),
        )
    }

    /// The gripper frame's pose in the object frame.
    pub fn pose(&self) -> Pose {
        let [x, y, z] = self.translation;
        Pose::from_parts(Vector::new(x, y, z), Quat::from_mat3(&self.matrix()).normalize())
    }
}

/// The largest random perturbation of the grasp pose a trial applies (seeded).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseJitter {
    /// Largest translation (m), uniform in a ball. Default 0.5 mm.
    pub translation_m: f32,
    /// Largest rotation (rad) about a uniformly random axis through the gripper origin.
    /// Default 0.5 degrees.
    pub rotation_rad: f32,
}

impl Default for PoseJitter {
    fn default() -> Self {
        Self { translation_m: 5e-4, rotation_rad: 0.5f32.to_radians() }
    }
}

impl PoseJitter {
    /// No perturbation.
    pub const NONE: Self = Self { translation_m: 0.0, rotation_rad: 0.0 };

    fn apply(&self, pose: Pose, rng: &mut ChaCha8Rng) -> Pose {
        let dir = random_unit_vector(rng);
        let radius = self.translation_m * rng.random::<f32>().cbrt();
        let axis = random_unit_vector(rng);
        let angle = self.rotation_rad * rng.random::<f32>();
        let rotated = pose * Pose::from_rotation(Quat::from_axis_angle(axis, angle));
        Pose::from_parts(rotated.translation + dir * radius, rotated.rotation)
    }
}

fn random_unit_vector(rng: &mut ChaCha8Rng) -> Vector {
    // Marsaglia: uniform on the sphere, a fixed number of draws per accepted sample.
    loop {
        let v = Vector::new(
            rng.random_range(-1.0f32..1.0),
            rng.random_range(-1.0f32..1.0),
            rng.random_range(-1.0f32..1.0),
        );
        let n = v.length_squared();
        if n > 1e-4 && n <= 1.0 {
            return v / n.sqrt();
        }
    }
}

/// Simulation parameters shared by the protocols.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PhysicsSettings {
    /// Time step (s). Default 1/240.
    pub dt: f32,
    /// rapier's length unit (m): scales its tolerances (allowed penetration 0.005 x this,
    /// contact prediction 0.02 x this). Default 0.1, for objects of about 0.1-0.3 m.
    pub length_unit: f32,
    /// Solver iterations per step. Default 4.
    pub solver_iterations: usize,
    /// Contact stiffness as a natural frequency (Hz). Default 1000: rapier's 30 Hz lets a
    /// 20 N finger sink ~13 mm into the object; the stiffness it stands for scales with the
    /// finger's mass, and with 15 g Franka fingers at 70 N, 300 Hz still let each sink 0.65 mm,
    /// 1000 Hz 0.05 mm (measured on the closed opening).
    pub contact_natural_frequency_hz: f32,
    /// Closing speed of each finger (m/s). Default 0.25: fast enough that the first finger
    /// to touch does not push the free object out of the hand.
    pub close_speed_mps: f32,
    /// Longest closing phase (s). Default 1.0.
    pub close_timeout_s: f32,
    /// Mass added to each finger body for its drive (kg): the reflected inertia of the motor
    /// and gearing that move it, which a real finger drags along (a geared drive reflects far
    /// more than this). Default 0.5. Measured with the trace example (`cargo run --release -p
    /// transgrasp-sim --example trace -- 1000 11`, antipodal Franka grasps across the x faces
    /// of boxes, `BOX=hx,hy,hz`): with the 15 g finger alone the fingers and the 0.1 kg object
    /// chattered against the 1000 Hz contacts at up to 2 m/s: of the simulated grasps 0 of 125
    /// held on a 4 mm plate, 0 of 111 on a 10 mm plate and 83 of 186 on a 50 mm box (most of
    /// the rest pushed out while closing). With 0.05 kg added, 6, 21 and 186 held; with 0.5 kg
    /// all (125, 111, 186) at the same cost.
    #[serde(default = "default_drive_mass")]
    pub drive_mass_kg: f32,
    /// rapier's CCD substeps per step (`IntegrationParameters::max_ccd_substeps`). Default 0
    /// (off): with it on (rapier's default, 1), a fast dynamic body sweeps the other
    /// colliders, recomputing the mass properties of every convex part of the object's
    /// decomposition each step; measured with `transgrasp trial --ccd-substeps 1` against 0
    /// (seed 7, same grasps): the Franka mug's 200 first labels (thin-wall pinches, reference
    /// protocol) 9.4 -> 62.5 trials/s, the bottle's 150 first under lift-and-shake 1.3 -> 25.0
    /// trials/s, the JACO2 mug's 500 under lift-and-shake 42.5 -> 36.6 s, and not one of the 850
    /// outcomes changed (the fingers close at 0.25 m/s, 1 mm a step at 1/240 s, against 4 mm walls).
    #[serde(default = "default_ccd_substeps")]
    pub ccd_substeps: usize,
    /// Stabilization iterations inside each solver iteration (rapier's
    /// `IntegrationParameters::num_internal_stabilization_iterations`, whose default is 1): the
    /// passes that remove the remaining penetration without adding velocity. Default 4. With
    /// rapier's 1, a bowl pinched across its 4 mm rim chattered against the stiff contacts (at
    /// 50-120 mm/s, sub-millimetre amplitude) for the whole load, so its trials could not end
    /// early; with 4 it comes to rest. Measured on the shipped KG-2 labels, reference protocol,
    /// seed 7 (`transgrasp trial --mesh M --grasps G --seed 7 --stabilization-iterations N
    /// --json`, with and without `--full-length`): the bowl's 800 labels 5.5 -> 31.7 trials/s
    /// (796 -> 800 held; mean simulated time 9.5 -> 1.3 s), the same outcomes with the early exit
    /// as over the full load on every set compared (docs/MEASUREMENTS.md, issue 3).
    #[serde(default = "default_stabilization_iterations")]
    pub stabilization_iterations: usize,
}

fn default_ccd_substeps() -> usize {
    0
}

fn default_stabilization_iterations() -> usize {
    4
}

fn default_drive_mass() -> f32 {
    0.5
}

impl Default for PhysicsSettings {
    fn default() -> Self {
        Self {
            dt: 1.0 / 240.0,
            length_unit: 0.1,
            solver_iterations: 4,
            contact_natural_frequency_hz: 1000.0,
            close_speed_mps: 0.25,
            close_timeout_s: 1.0,
            drive_mass_kg: default_drive_mass(),
            ccd_substeps: default_ccd_substeps(),
            stabilization_iterations: default_stabilization_iterations(),
        }
    }
}

/// Everything about a trial besides its object, gripper, grasp, protocol and seed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrialSettings {
    /// Simulation parameters.
    pub physics: PhysicsSettings,
    /// Seeded perturbation of the grasp pose.
    pub jitter: PoseJitter,
    /// Whether a trial may stop once its result is settled (see the module docs).
    #[serde(default = "default_true")]
    pub early_exit: bool,
}

fn default_true() -> bool {
    true
}

impl Default for TrialSettings {
    fn default() -> Self {
        Self {
            physics: PhysicsSettings::default(),
            jitter: PoseJitter::default(),
            early_exit: true,
        }
    }
}

impl TrialSettings {
    /// The defaults without the pose jitter (an exact replay of the grasp).
    pub fn exact() -> Self {
        Self { jitter: PoseJitter::NONE, ..Self::default() }
    }

    fn validate(&self) -> Result<(), SimError> {
        let p = &self.physics;
        let checks = [
            ("dt", p.dt, p.dt > 0.0 && p.dt <= 0.05),
            ("length_unit", p.length_unit, p.length_unit > 0.0),
            (
                "contact_natural_frequency_hz",
                p.contact_natural_frequency_hz,
                p.contact_natural_frequency_hz > 0.0,
            ),
            ("close_speed_mps", p.close_speed_mps, p.close_speed_mps > 0.0),
            ("close_timeout_s", p.close_timeout_s, p.close_timeout_s > 0.0),
            ("drive_mass_kg", p.drive_mass_kg, p.drive_mass_kg >= 0.0),
            ("jitter translation_m", self.jitter.translation_m, self.jitter.translation_m >= 0.0),
            ("jitter rotation_rad", self.jitter.rotation_rad, self.jitter.rotation_rad >= 0.0),
        ];
        for (name, value, ok) in checks {
            if !(value.is_finite() && ok) {
                return Err(SimError::InvalidSettings(format!("{name} = {value} is out of range")));
            }
        }
        if p.solver_iterations == 0 {
            return Err(SimError::InvalidSettings("solver_iterations must be >= 1".to_string()));
        }
        if p.stabilization_iterations == 0 {
            return Err(SimError::InvalidSettings(
                "stabilization_iterations must be >= 1".to_string(),
            ));
        }
        Ok(())
    }
}

/// What the physics collides the object through.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ObjectCollider {
    /// The convex decomposition (robust, fast contacts). Its parts bridge concavities a
    /// little: the part covering a bowl's inside fills the cavity by up to 2 mm (28 parts) or
    /// 0.4 mm (136), enough to put the inner finger of every rim pinch in collision.
    #[default]
    Convex,
    /// The triangle mesh itself, one-sided with its internal edges fixed (parry's
    /// `FIX_INTERNAL_EDGES`): exact, for thin-walled open objects whose cavity the convex
    /// parts fill.
    Mesh,
}

impl ObjectCollider {
    /// The name used on command lines and in reports: `convex` or `mesh`.
    pub fn name(self) -> &'static str {
        match self {
            ObjectCollider::Convex => "convex",
            ObjectCollider::Mesh => "mesh",
        }
    }

    /// Parses [`ObjectCollider::name`].
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "convex" => Some(ObjectCollider::Convex),
            "mesh" => Some(ObjectCollider::Mesh),
            _ => None,
        }
    }
}

/// How far outside the surface (m) [`PreparedObject::convex_overfill`] probes.
pub const OVERFILL_PROBE_M: f32 = 0.003;
/// The share of probes inside a convex part above which [`PreparedObject::new`] collides
/// the object through its mesh ([`ObjectCollider::Mesh`]).
pub const OVERFILL_LIMIT: f32 = 0.10;

/// The error target (m) of the simplified mesh the physics collides with
/// ([`ObjectCollider::Mesh`]; [`ObjectMesh::simplified`], whose largest deviation can be about
/// twice it): a finger's contact costs per triangle it overlaps, and a generated mesh's 1 mm
/// triangles put hundreds under a finger.
pub const PHYSICS_MESH_ERROR_M: f32 = 0.0003;

/// The mesh as a parry triangle mesh, oriented (pseudo-normals for inside tests) with its
/// internal edges fixed; a mesh that is not manifold (some scans), which pseudo-normals need,
/// gets the plain triangle mesh (no inside test, no internal-edge fix).
fn oriented_trimesh(mesh: &ObjectMesh) -> Result<SharedShape, SimError> {
    SharedShape::trimesh_with_flags(
        mesh.parry_vertices(),
        mesh.triangles.clone(),
        TriMeshFlags::ORIENTED | TriMeshFlags::FIX_INTERNAL_EDGES,
    )
    .or_else(|_| SharedShape::trimesh(mesh.parry_vertices(), mesh.triangles.clone()))
    .map_err(|e| SimError::InvalidMesh(format!("parry rejected the mesh: {e}")))
}

/// An object ready for trials: its mesh, its convex decomposition and their parry shapes.
#[derive(Clone)]
pub struct PreparedObject {
    mesh: Arc<ObjectMesh>,
    decomposition: Arc<ConvexDecomposition>,
    compound: SharedShape,
    parts: Arc<Vec<collision::HullTest>>,
    /// The mesh, oriented (pseudo-normals for inside tests) with its internal edges fixed: the
    /// overlap test's.
    trimesh: SharedShape,
    /// The mesh simplified to [`PHYSICS_MESH_ERROR_M`]: the [`ObjectCollider::Mesh`] collider,
    /// made when first needed.
    physics_mesh: Arc<OnceLock<SharedShape>>,
    collider: ObjectCollider,
    overfill: f32,
    unit_density: MassProperties,
    volume: f32,
    source: CacheSource,
}

impl std::fmt::Debug for PreparedObject {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PreparedObject")
            .field("vertices", &self.mesh.vertices.len())
            .field("triangles", &self.mesh.triangles.len())
            .field("convex_parts", &self.decomposition.hulls.len())
            .field("collider", &self.collider)
            .field("overfill", &self.overfill)
            .field("volume", &self.volume)
            .field("source", &self.source)
            .finish()
    }
}

impl PreparedObject {
    /// Validates `mesh` and fetches (or computes) its decomposition through `cache`. The
    /// collider is chosen from the decomposition's fit: the mesh
    /// ([`ObjectCollider::Mesh`]) when more than [`OVERFILL_LIMIT`] of the points
    /// [`OVERFILL_PROBE_M`] outside the surface lie inside a convex part (a filled cavity),
    /// else the parts; [`PreparedObject::with_collider`] overrides it.
    pub fn new(
        mesh: ObjectMesh,
        vhacd: &VhacdSettings,
        cache: &DecompositionCache,
    ) -> Result<Self, SimError> {
        mesh.validate()?;
        let (decomposition, source) = cache.get_or_compute(&mesh, vhacd)?;
        let compound = decomposition.compound()?;
        let parts: Vec<collision::HullTest> =
            decomposition.hulls.iter().filter_map(collision::HullTest::new).collect();
        let trimesh = oriented_trimesh(&mesh)?;
        let overfill = collision::overfill(&mesh, &parts, OVERFILL_PROBE_M);
        let collider =
            if overfill > OVERFILL_LIMIT { ObjectCollider::Mesh } else { ObjectCollider::Convex };
        let unit_density = mesh.mass_properties(1.0);
        let volume = mesh.volume();
        Ok(Self {
            mesh: Arc::new(mesh),
            decomposition,
            compound,
            parts: Arc::new(parts),
            trimesh,
            physics_mesh: Arc::new(OnceLock::new()),
            collider,
            overfill,
            unit_density,
            volume,
            source,
        })
    }

    /// The same object colliding through `collider`.
    pub fn with_collider(mut self, collider: ObjectCollider) -> Self {
        self.collider = collider;
        self
    }

    /// What the physics collides the object through.
    pub fn collider(&self) -> ObjectCollider {
        self.collider
    }

    /// The share of points [`OVERFILL_PROBE_M`] outside the surface (one per vertex, along its
    /// normal) that lie inside a convex part: how much the decomposition fills what is empty.
    pub fn convex_overfill(&self) -> f32 {
        self.overfill
    }

    /// [`PreparedObject::convex_overfill`] with points `probe` (m) outside the surface.
    pub fn convex_overfill_at(&self, probe: f32) -> f32 {
        collision::overfill(&self.mesh, &self.parts, probe)
    }

    /// The convex parts the overlap test uses: none when the mesh is the collider.
    fn collision_parts(&self) -> &[collision::HullTest] {
        match self.collider {
            ObjectCollider::Convex => &self.parts,
            ObjectCollider::Mesh => &[],
        }
    }

    fn physics_shape(&self) -> SharedShape {
        match self.collider {
            ObjectCollider::Convex => self.compound.clone(),
            ObjectCollider::Mesh => self
                .physics_mesh
                .get_or_init(|| {
                    oriented_trimesh(&self.mesh.simplified(PHYSICS_MESH_ERROR_M))
                        .unwrap_or_else(|_| self.trimesh.clone())
                })
                .clone(),
        }
    }

    /// The mesh.
    pub fn mesh(&self) -> &ObjectMesh {
        &self.mesh
    }

    /// The convex decomposition the physics collides with.
    pub fn decomposition(&self) -> &ConvexDecomposition {
        &self.decomposition
    }

    /// Where the decomposition came from.
    pub fn cache_source(&self) -> CacheSource {
        self.source
    }

    /// Volume of the mesh (m^3).
    pub fn volume(&self) -> f32 {
        self.volume
    }

    fn mass_properties(&self, mass: f32) -> MassProperties {
        let mut props = self.unit_density;
        props.set_mass(mass, true);
        props
    }
}

/// Checks that a gripper description can be simulated ([`GripperGeometry::validate`]).
pub fn validate_gripper(gripper: &GripperGeometry) -> Result<(), SimError> {
    gripper.validate().map_err(|e| SimError::InvalidGripper(e.to_string()))
}

/// Whether the gripper at `grasp`, opened as its trial opens it
/// ([`GripperGeometry::approach_opening`]), overlaps
/// the object: parry tests of the palm and finger boxes against the convex decomposition and
/// the mesh (the check that ends a trial with [`TrialReason::InitialCollision`]).
pub fn gripper_overlaps(
    object: &PreparedObject,
    gripper: &GripperGeometry,
    grasp: &GraspPose,
) -> Result<bool, SimError> {
    gripper_overlaps_within(object, gripper, grasp, &PoseJitter::NONE)
}

/// Whether the gripper could overlap the object at some pose within `jitter` of `grasp`
/// (opened as [`gripper_overlaps`] opens it): the same test with every box grown by the
/// farthest the jitter can move it (translation plus rotation times the box's farthest corner
/// from the gripper origin). Conservative: `false` proves that every jittered trial of the
/// grasp starts free, so a grasp labelled with the trials' jitter cannot fail a re-verification
/// by starting in collision. [`PoseJitter::NONE`] gives [`gripper_overlaps`].
pub fn gripper_overlaps_within(
    object: &PreparedObject,
    gripper: &GripperGeometry,
    grasp: &GraspPose,
    jitter: &PoseJitter,
) -> Result<bool, SimError> {
    let boxes = opened_boxes(gripper, grasp, jitter)?;
    collision::boxes_overlap(object.collision_parts(), &object.trimesh, boxes)
}

/// Which of the gripper's boxes overlap the object at `grasp`, opened as
/// [`gripper_overlaps`] opens it: `[palm, finger -y, finger +y]` (for diagnosing why grasps
/// start in collision).
pub fn overlapping_boxes(
    object: &PreparedObject,
    gripper: &GripperGeometry,
    grasp: &GraspPose,
) -> Result<[bool; 3], SimError> {
    let mut out = [false; 3];
    for (hit, b) in out.iter_mut().zip(opened_boxes(gripper, grasp, &PoseJitter::NONE)?) {
        *hit = collision::boxes_overlap(object.collision_parts(), &object.trimesh, [b])?;
    }
    Ok(out)
}

/// The validated gripper's boxes at `grasp`, opened to its approach opening and grown by the
/// reach of `jitter` (the inputs of the overlap tests above).
fn opened_boxes(
    gripper: &GripperGeometry,
    grasp: &GraspPose,
    jitter: &PoseJitter,
) -> Result<[(Pose, Cuboid); 3], SimError> {
    validate_gripper(gripper)?;
    grasp.validate()?;
    if !(jitter.translation_m.is_finite() && jitter.rotation_rad.is_finite()) {
        return Err(SimError::InvalidSettings(format!(
            "pose jitter ({} m, {} rad) must be finite",
            jitter.translation_m, jitter.rotation_rad
        )));
    }
    Ok(collision::inflated_gripper_boxes(
        gripper,
        &grasp.pose(),
        gripper.approach_opening(grasp.width),
        jitter.translation_m,
        jitter.rotation_rad,
    ))
}

/// The seed of trial `index` of a batch seeded with `seed` (SplitMix64 of both).
pub fn trial_seed(seed: u64, index: u64) -> u64 {
    splitmix64(seed ^ splitmix64(index.wrapping_add(0x5851_F42D_4C95_7F2D)))
}

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Runs the trials of `grasps` on one object in parallel (rayon's current pool); trial `i`
/// uses [`trial_seed`]`(seed, i)`. The outcomes are in the order of `grasps`.
pub fn run_batch(
    object: &PreparedObject,
    gripper: &GripperGeometry,
    grasps: &[GraspPose],
    protocol: &Protocol,
    settings: &TrialSettings,
    seed: u64,
) -> Vec<Result<TrialOutcome, SimError>> {
    grasps
        .par_iter()
        .enumerate()
        .map(|(i, grasp)| {
            run_trial(object, gripper, grasp, protocol, settings, trial_seed(seed, i as u64))
        })
        .collect()
}

/// Runs one trial (see the module docs).
pub fn run_trial(
    object: &PreparedObject,
    gripper: &GripperGeometry,
    grasp: &GraspPose,
    protocol: &Protocol,
    settings: &TrialSettings,
    seed: u64,
) -> Result<TrialOutcome, SimError> {
    trial(object, gripper, grasp, protocol, settings, seed, None)
}

/// [`run_trial`], calling `trace` after every physics step with the state of the scene (for
/// diagnosing a grasp; see the `trace` example). The outcome is the same as `run_trial`'s.
pub fn run_trial_traced(
    object: &PreparedObject,
    gripper: &GripperGeometry,
    grasp: &GraspPose,
    protocol: &Protocol,
    settings: &TrialSettings,
    seed: u64,
    trace: &mut dyn FnMut(&TraceSample),
) -> Result<TrialOutcome, SimError> {
    trial(object, gripper, grasp, protocol, settings, seed, Some(trace))
}

/// One trial; the scene's state is sampled only when there is a `trace` to take it.
fn trial(
    object: &PreparedObject,
    gripper: &GripperGeometry,
    grasp: &GraspPose,
    protocol: &Protocol,
    settings: &TrialSettings,
    seed: u64,
    trace: Option<&mut dyn FnMut(&TraceSample)>,
) -> Result<TrialOutcome, SimError> {
    validate_gripper(gripper)?;
    grasp.validate()?;
    protocol.validate()?;
    settings.validate()?;

    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let pose = settings.jitter.apply(grasp.pose(), &mut rng);
    let shake_signs: Vec<f32> = match protocol {
        Protocol::LiftShake(p) => {
            p.shake.iter().map(|_| if rng.random::<bool>() { 1.0 } else { -1.0 }).collect()
        }
        Protocol::Reference(_) => Vec::new(),
    };

    if grasp.width > gripper.stroke {
        return Ok(TrialOutcome::not_simulated(TrialReason::TooWide, gripper.stroke));
    }
    let opening = gripper.approach_opening(grasp.width);
    if collision::gripper_overlaps(
        object.collision_parts(),
        &object.trimesh,
        gripper,
        &pose,
        opening,
    )? {
        return Ok(TrialOutcome::not_simulated(TrialReason::InitialCollision, opening));
    }

    let mass = match protocol {
        Protocol::Reference(p) => p.object_mass_kg,
        Protocol::LiftShake(p) => p.density_kg_m3 * object.volume,
    };
    let mut scene = Scene::new(
        object.physics_shape(),
        object.mass_properties(mass),
        gripper,
        pose,
        opening,
        &settings.physics,
    );
    let mut run = Run::new(&scene, settings, opening, trace);

    // Close.
    let dt = settings.physics.dt;
    let max_close_steps = (settings.physics.close_timeout_s / dt).ceil() as u32;
    let still_steps = ((CLOSE_STILL_TIME / dt).ceil() as u32).max(3);
    let mut still = 0;
    let mut previous = scene.opening();
    for _ in 0..max_close_steps {
        if !run.step(&mut scene) {
            return Ok(run.finish(&scene, TrialReason::Unstable, 0.0, false));
        }
        let now = scene.opening();
        if now <= CLOSED_EMPTY_OPENING {
            break;
        }
        still = if (previous - now).abs() < CLOSE_STILL_SPEED * dt { still + 1 } else { 0 };
        previous = now;
        if still >= still_steps {
            break;
        }
    }
    let (touching, force) = scene.finger_contacts();
    run.contact.closed_opening_m = scene.opening();
    run.contact.touching_after_close = touching;
    run.contact.grip_force_n = force;
    if !(touching[0] && touching[1]) {
        return Ok(run.finish(&scene, TrialReason::NoContact, 0.0, false));
    }

    match protocol {
        Protocol::Reference(p) => Ok(reference(&mut scene, run, p, settings)),
        Protocol::LiftShake(p) => Ok(lift_shake(&mut scene, run, p, settings, &shake_signs)),
    }
}

/// Book-keeping of a running trial.
struct Run<'t> {
    com_start: Vector,
    steps: u32,
    dt: f32,
    contact: ContactInfo,
    phase: TrialPhase,
    trace: Option<&'t mut dyn FnMut(&TraceSample)>,
}

impl<'t> Run<'t> {
    fn new(
        scene: &Scene,
        settings: &TrialSettings,
        opening: f32,
        trace: Option<&'t mut dyn FnMut(&TraceSample)>,
    ) -> Self {
        Self {
            com_start: scene.object_com(),
            steps: 0,
            dt: settings.physics.dt,
            contact: ContactInfo { initial_opening_m: opening, ..ContactInfo::default() },
            phase: TrialPhase::Closing,
            trace,
        }
    }

    /// One physics step; false if the state became non-finite.
    fn step(&mut self, scene: &mut Scene) -> bool {
        scene.step();
        self.steps += 1;
        self.contact.max_penetration_m =
            self.contact.max_penetration_m.max(scene.max_penetration());
        if let Some(trace) = self.trace.as_mut() {
            let (touching, finger_force_n) = scene.finger_contacts();
            let com = scene.object_com();
            let velocity = scene.object_velocity();
            trace(&TraceSample {
                time_s: self.steps as f32 * self.dt,
                phase: self.phase,
                object_com: [com.x, com.y, com.z],
                object_velocity: [velocity.x, velocity.y, velocity.z],
                opening_m: scene.opening(),
                touching,
                finger_force_n,
            });
        }
        scene.object_is_finite()
    }

    fn finish(
        mut self,
        scene: &Scene,
        reason: TrialReason,
        displacement: f32,
        early: bool,
    ) -> TrialOutcome {
        self.contact.touching_at_end = scene.finger_contacts().0;
        let from_start = (scene.object_com() - self.com_start).length();
        TrialOutcome {
            success: reason.is_success(),
            reason,
            displacement_m: if displacement.is_finite() { displacement } else { f32::MAX },
            displacement_from_start_m: if from_start.is_finite() { from_start } else { f32::MAX },
            simulated_time_s: self.steps as f32 * self.dt,
            steps: self.steps,
            ended_early: early,
            contact: self.contact,
        }
    }
}

fn reference(
    scene: &mut Scene,
    mut run: Run<'_>,
    p: &ReferenceProtocol,
    settings: &TrialSettings,
) -> TrialOutcome {
    let dt = settings.physics.dt;
    run.phase = TrialPhase::Load;
    let com0 = scene.object_com();
    scene.add_object_force(Vector::new(0.0, 0.0, -p.load_n));
    let load_steps = (p.load_duration_s / dt).round() as u32;
    let min_steps = (MIN_LOAD_TIME / dt).ceil() as u32;
    let mut rest = RestDetector::new(dt, min_steps);
    let mut displacement = 0.0;
    for i in 1..=load_steps {
        if !run.step(scene) {
            return run.finish(scene, TrialReason::Unstable, f32::MAX, false);
        }
        displacement = (scene.object_com() - com0).length();
        if displacement >= p.max_displacement_m {
            let touching = scene.finger_contacts().0;
            let reason = if touching[0] || touching[1] {
                TrialReason::Slipped
            } else {
                TrialReason::Dropped
            };
            return run.finish(scene, reason, displacement, i < load_steps);
        }
        if settings.early_exit {
            let at_rest = rest.push(scene.object_com(), scene.object_velocity());
            let remaining = (load_steps - i) as f32 * dt;
            if at_rest && displacement + QUIET_SPEED * remaining < 0.5 * p.max_displacement_m {
                return run.finish(scene, TrialReason::Held, displacement, i < load_steps);
            }
        }
    }
    run.finish(scene, TrialReason::Held, displacement, false)
}

/// Whether the object under load is at rest: still, or chattering in place (see the module
/// docs), from one sample of its centre of mass and velocity per step.
struct RestDetector {
    dt: f32,
    steps: u32,
    min_steps: u32,
    quiet_steps: u32,
    quiet: u32,
    chatter_min_steps: u32,
    block_steps: u32,
    in_block: u32,
    sum: Vector,
    means: [Option<Vector>; 3],
}

impl RestDetector {
    fn new(dt: f32, min_steps: u32) -> Self {
        Self {
            dt,
            steps: 0,
            min_steps,
            quiet_steps: (QUIET_TIME / dt).ceil() as u32,
            quiet: 0,
            chatter_min_steps: (CHATTER_MIN_LOAD_TIME / dt).ceil() as u32,
            block_steps: (CHATTER_BLOCK / dt).round().max(1.0) as u32,
            in_block: 0,
            sum: Vector::ZERO,
            means: [None; 3],
        }
    }

    /// Adds one step; true when the object is at rest.
    fn push(&mut self, com: Vector, velocity: Vector) -> bool {
        self.steps += 1;
        self.quiet = if velocity.length() < QUIET_SPEED { self.quiet + 1 } else { 0 };
        let still = self.steps >= self.min_steps && self.quiet >= self.quiet_steps;
        still || self.chattering_in_place(com)
    }

    /// The block-mean test; decided only as a block closes.
    fn chattering_in_place(&mut self, com: Vector) -> bool {
        self.sum += com;
        self.in_block += 1;
        if self.in_block < self.block_steps {
            return false;
        }
        let mean = self.sum / self.block_steps as f32;
        self.sum = Vector::ZERO;
        self.in_block = 0;
        self.means = [self.means[1], self.means[2], Some(mean)];
        let [Some(a), Some(b), Some(c)] = self.means else {
            return false;
        };
        let reach = CHATTER_DRIFT_SPEED * 2.0 * self.block_steps as f32 * self.dt;
        self.steps >= self.chatter_min_steps
            && (a - b).length() < reach
            && (b - c).length() < reach
            && (a - c).length() < reach
    }
}

/// The palm's trajectory in lift-shake: pieces of `(duration, motion)` after the closing.
fn lift_shake_palm_pose(base: &Pose, p: &LiftShakeProtocol, signs: &[f32], t: f32) -> Pose {
    let mut t = t - p.settle_s;
    if t <= 0.0 {
        return *base;
    }
    let lift_fraction = (t / p.lift_duration_s).min(1.0);
    let s = lift_fraction
        * lift_fraction
        * lift_fraction
        * (10.0 - 15.0 * lift_fraction + 6.0 * lift_fraction * lift_fraction);
    let lifted = Pose::from_parts(
        base.translation + Vector::new(0.0, 0.0, p.lift_height_m * s),
        base.rotation,
    );
    t -= p.lift_duration_s;
    if t <= 0.0 {
        return lifted;
    }
    for (motion, sign) in p.shake.iter().zip(signs) {
        let duration = motion.duration_s();
        if t < duration {
            let phase = std::f32::consts::TAU * motion.frequency_hz * t;
            let amount = sign * motion.amplitude * 0.5 * (1.0 - phase.cos());
            let axis = Vector::new(motion.axis[0], motion.axis[1], motion.axis[2]).normalize();
            return match motion.kind {
                ShakeKind::Translate => {
                    Pose::from_parts(lifted.translation + axis * amount, lifted.rotation)
                }
                ShakeKind::Rotate => Pose::from_parts(
                    lifted.translation,
                    Quat::from_axis_angle(axis, amount) * lifted.rotation,
                ),
            };
        }
        t -= duration;
    }
    lifted
}

fn lift_shake(
    scene: &mut Scene,
    mut run: Run<'_>,
    p: &LiftShakeProtocol,
    settings: &TrialSettings,
    signs: &[f32],
) -> TrialOutcome {
    let dt = settings.physics.dt;
    let base = scene.palm_pose();
    let rel0 = base.inverse_transform_point(scene.object_com());
    run.phase = TrialPhase::LiftShake;
    scene.world.gravity = Vector::new(0.0, 0.0, -p.gravity_mps2);
    scene.set_object_gravity_scale(1.0);
    let total = p.settle_s
        + p.lift_duration_s
        + p.shake.iter().map(ShakeMotion::duration_s).sum::<f32>()
        + p.hold_s;
    let total_steps = (total / dt).round() as u32;
    let mut drift = 0.0;
    for i in 1..=total_steps {
        scene.set_palm_pose(lift_shake_palm_pose(&base, p, signs, i as f32 * dt));
        if !run.step(scene) {
            return run.finish(scene, TrialReason::Unstable, f32::MAX, false);
        }
        let rel = scene.palm_pose().inverse_transform_point(scene.object_com());
        drift = (rel - rel0).length();
        if settings.early_exit && drift >= LOST_DRIFT {
            return run.finish(scene, TrialReason::Dropped, drift, i < total_steps);
        }
    }
    let touching = scene.finger_contacts().0;
    let reason = if !(touching[0] || touching[1]) {
        TrialReason::Dropped
    } else if drift >= p.max_drift_m {
        TrialReason::Slipped
    } else {
        TrialReason::Held
    };
    run.finish(scene, reason, drift, false)
}

#[cfg(test)]
mod rest_tests {
    use super::*;

    const DT: f32 = 1.0 / 240.0;

    /// Feeds `seconds` of a centre of mass `f(t)` (velocity by finite differences) and returns
    /// the first time the detector called rest.
    fn rest_time(seconds: f32, f: impl Fn(f32) -> Vector) -> Option<f32> {
        let mut rest = RestDetector::new(DT, (MIN_LOAD_TIME / DT).ceil() as u32);
        (1..=(seconds / DT) as u32).find_map(|i| {
            let t = i as f32 * DT;
            let v = (f(t) - f(t - DT)) / DT;
            rest.push(f(t), v).then_some(t)
        })
    }

    /// 0.2 mm step-to-step chatter: 96 mm/s of instantaneous speed.
    fn chatter(t: f32) -> Vector {
        let k = (t / DT).round() as i32;
        Vector::new(if k % 2 == 0 { 2e-4 } else { -2e-4 }, 0.0, 0.0)
    }

    #[test]
    fn a_still_object_rests_after_the_minimum_load_time() {
        let t = rest_time(3.0, |_| Vector::ZERO).unwrap();
        assert!((MIN_LOAD_TIME..MIN_LOAD_TIME + 0.01).contains(&t), "{t}");
    }

    #[test]
    fn an_object_chattering_in_place_rests_only_after_three_long_blocks() {
        let t = rest_time(10.0, chatter).unwrap();
        assert!((CHATTER_MIN_LOAD_TIME..CHATTER_MIN_LOAD_TIME + 0.01).contains(&t), "{t}");
    }

    #[test]
    fn a_chattering_object_drifting_at_half_a_mm_per_s_never_rests() {
        assert_eq!(rest_time(15.0, |t| chatter(t) + Vector::new(5e-4 * t, 0.0, 0.0)), None);
    }
}
