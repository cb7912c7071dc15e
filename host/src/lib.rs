#![doc = include_str!("../README.md")]

pub mod cli;
pub mod mesh;
pub mod nn;
pub mod samples;
