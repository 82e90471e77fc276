//! The differentiable Gaussian rasterizer: projection, binning, sort, forward, backward; GPU kernels and their CPU twins.
pub mod sort;
