#![doc = include_str!("../README.md")]
#![no_std]
#![warn(missing_docs)]
#![cfg_attr(
    not(test),
    deny(
        clippy::unwrap_used,
        clippy::expect_used,
        clippy::panic,
        clippy::indexing_slicing,
        clippy::std_instead_of_core,
        clippy::alloc_instead_of_core
    )
)]

#[cfg(any(test, feature = "std"))]
extern crate std;

mod wire_enum;

pub mod can;
pub mod cobs;
pub mod gripper;
pub mod jaco;
pub mod link;
pub mod types;

pub use gripper::{BoxShape, GripperGeometry};
pub use jaco::{ActuatorMessage, ActuatorRepr, Address, Command, FingerPosition, Payload};
pub use link::{LinkDecoder, MAX_FRAME_LEN, Message, PROTOCOL_VERSION, decode_frame, encode_frame};
pub use types::{
    CategoryId, GRASPS_PER_FRAME, Grasp, GraspPoints, MAX_FAULTS, MAX_FINGERS,
    MAX_GRASPS_PER_BATCH, MAX_LATENT, Pose, RefineLosses,
};
