//! Helpers shared by the integration tests and examples of the simulated bus.

pub mod harness;
