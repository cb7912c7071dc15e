#![doc = include_str!("../README.md")]

pub mod cli;
pub mod cloud;
pub mod config;
pub mod export;
pub mod grasps_file;
pub mod gripper;
pub mod label;
pub mod link;
pub mod mesh;
pub mod nn;
pub mod pose;
pub mod render;
pub mod samples;
pub mod shapes;
pub mod transfer;
pub mod viz;
