//! GALA host library: scene IO, Vulkan compute, the rasterizer, training, export, query,
//! evaluation, and the `gala-train` CLI (a thin layer over these modules).
#![deny(missing_docs)]

pub mod camera;
pub mod cli;
pub mod data;
pub mod error;
pub mod eval;
pub mod gaussians;
pub mod gpu;
pub mod model;
pub mod raster;
pub mod synth;

pub use camera::Camera;
pub use error::{Error, Result};
pub use gaussians::Gaussians;
