//! Evaluation protocols of DESIGN §4.

pub mod cv;
pub mod lerf_ovs;
