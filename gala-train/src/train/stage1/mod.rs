//! Stage 1 of GALA: a Scaffold-GS reconstruction with an instance field, trained on Vulkan.
//!
//! Anchors (voxelised SfM points) carry a geometry feature `f_g`, a segmentation feature
//! `f_s`, a 6-d log-scaling and K offsets. Per view, small MLPs decode each anchor into K
//! neural Gaussians (opacity, colour, scale, rotation from `[f_g, view direction, distance]`;
//! a 16-d instance feature from `f_s`), which the differentiable rasterizer draws.
//!
//! * [`reference`]: CPU twin of the decoding glue kernels (generic over f32/f64).
//! * [`decode`]: the GPU kernels' wrappers.
//! * [`step_reference`]: CPU twin of a whole training step (no instance loss, no densification).

pub mod anchors;
pub mod bake;
pub mod checkpoint;
pub mod config;
pub mod decode;
pub mod densify;
pub mod reference;
pub mod step_reference;
pub mod trainer;
