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

#[cfg(any(feature = "std", test))]
extern crate std;

mod bounds;
pub mod driver;
pub mod grasp;
pub mod gripper_points;
pub mod palm;
pub mod quant;
pub mod refine;
#[cfg(feature = "std")]
pub mod runner;
pub mod sdf;
pub mod service;
pub mod shapes;

pub use sdf::{Sdf, Vec3};
