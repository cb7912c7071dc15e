//! What a trial reports.

use serde::{Deserialize, Serialize};

/// Why a trial ended the way it did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrialReason {
    /// The object stayed in the hand: success.
    Held,
    /// The object stayed touching a finger but moved past the protocol's limit.
    Slipped,
    /// The object left the fingers.
    Dropped,
    /// The gripper, opened for the trial, already overlapped the object: not simulated.
    InitialCollision,
    /// The grasp is wider than the gripper's stroke: not simulated.
    TooWide,
    /// The fingers closed without both touching the object.
    NoContact,
    /// The simulation produced a non-finite state (reported, never silently counted).
    Unstable,
}

impl TrialReason {
    /// Whether the reason is a success.
    pub fn is_success(self) -> bool {
        self == Self::Held
    }

    /// A short name (the JSON spelling).
    pub fn name(self) -> &'static str {
        match self {
            Self::Held => "held",
            Self::Slipped => "slipped",
            Self::Dropped => "dropped",
            Self::InitialCollision => "initial-collision",
            Self::TooWide => "too-wide",
            Self::NoContact => "no-contact",
            Self::Unstable => "unstable",
        }
    }
}

impl std::fmt::Display for TrialReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Finger-object contact during the trial.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ContactInfo {
    /// Opening the fingers started at (m).
    pub initial_opening_m: f32,
    /// Opening between the fingers' inner faces once they stopped closing (m).
    pub closed_opening_m: f32,
    /// Whether each finger (`-y`, `+y`) touched the object once closed.
    pub touching_after_close: [bool; 2],
    /// Normal force of each finger on the object once closed (N).
    pub grip_force_n: [f32; 2],
    /// Whether each finger touched the object at the end.
    pub touching_at_end: [bool; 2],
    /// Deepest finger-object penetration seen (m, >= 0).
    pub max_penetration_m: f32,
}

/// The result of one trial.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrialOutcome {
    /// Whether the grasp held.
    pub success: bool,
    /// Why.
    pub reason: TrialReason,
    /// The protocol's measure (m): the reference protocol's displacement of the object's
    /// centre of mass under load; lift-shake's drift of the centre of mass in the palm frame.
    pub displacement_m: f32,
    /// Displacement of the object's centre of mass from its start, in the object frame (m).
    pub displacement_from_start_m: f32,
    /// Simulated time (s), closing included; zero when not simulated.
    pub simulated_time_s: f32,
    /// Physics steps taken.
    pub steps: u32,
    /// Whether the trial stopped before the protocol's full duration because its result was
    /// settled (the object at rest under load, or gone).
    pub ended_early: bool,
    /// Finger-object contact.
    pub contact: ContactInfo,
}

impl TrialOutcome {
    pub(crate) fn not_simulated(reason: TrialReason, initial_opening_m: f32) -> Self {
        Self {
            success: false,
            reason,
            displacement_m: 0.0,
            displacement_from_start_m: 0.0,
            simulated_time_s: 0.0,
            steps: 0,
            ended_early: false,
            contact: ContactInfo { initial_opening_m, ..ContactInfo::default() },
        }
    }
}

/// The phase of a trial a [`TraceSample`] was taken in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrialPhase {
    /// The fingers are closing on the object.
    Closing,
    /// The reference protocol's load acts on the object.
    Load,
    /// Lift-shake: gravity on, the palm settles, lifts and shakes.
    LiftShake,
}

/// The state of a trial after one physics step (see [`crate::trial::run_trial_traced`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TraceSample {
    /// Simulated time since the trial started (s).
    pub time_s: f32,
    /// The phase the step belongs to.
    pub phase: TrialPhase,
    /// The object's centre of mass in the object frame (m).
    pub object_com: [f32; 3],
    /// The object's linear velocity (m/s).
    pub object_velocity: [f32; 3],
    /// Opening between the fingers' inner faces (m).
    pub opening_m: f32,
    /// Whether each finger (`-y`, `+y`) touches the object.
    pub touching: [bool; 2],
    /// Normal force of each finger on the object (N).
    pub finger_force_n: [f32; 2],
}
