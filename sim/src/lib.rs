#![doc = include_str!("../README.md")]
#![warn(missing_docs)]

pub mod bus;
pub mod decompose;
pub mod metric;
pub mod object;
pub mod trial;

pub use decompose::{CacheSource, ConvexDecomposition, DecompositionCache, VhacdSettings};
pub use metric::{ObjectTally, transfer_success_rate};
pub use object::{CERAMIC_DENSITY, ObjectMesh};
pub use trial::{
    GraspPose, ObjectCollider, PhysicsSettings, PoseJitter, PreparedObject, Protocol, TrialOutcome,
    TrialReason, TrialSettings, run_batch, run_trial, run_trial_traced,
};

/// What can go wrong before or around a trial (a grasp that fails is an outcome, not an error).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SimError {
    /// The object mesh cannot be simulated (not closed, out-of-range indices, non-finite).
    #[error("invalid object mesh: {0}")]
    InvalidMesh(String),
    /// The gripper description cannot be simulated.
    #[error("invalid gripper: {0}")]
    InvalidGripper(String),
    /// The grasp is malformed (non-finite, not a rotation, width <= 0).
    #[error("invalid grasp: {0}")]
    InvalidGrasp(String),
    /// A protocol, physics or decomposition parameter is out of range.
    #[error("invalid settings: {0}")]
    InvalidSettings(String),
    /// The convex decomposition failed.
    #[error("convex decomposition failed: {0}")]
    Decomposition(String),
    /// A geometric query parry does not support.
    #[error("unsupported geometry: {0}")]
    Unsupported(&'static str),
    /// The success rate got no data or inconsistent counts.
    #[error("invalid tally: {0}")]
    InvalidTally(String),
}
