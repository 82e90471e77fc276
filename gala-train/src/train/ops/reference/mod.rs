//! CPU twins of the training ops: [`linear_forward`] / [`linear_backward`] and the MLP
//! chains over [`crate::raster::reference::Real`] (`f32` twins the GPU kernels, `f64` is
//! checked by finite differences), and plain `f32` [`adam_step`] and [`gather_rows`].

mod adam;
mod mlp;

pub use adam::{adam_step, adam_step_masked, gather_rows};
pub use mlp::{
    activate, activate_grad, linear_backward, linear_forward, mlp_backward, mlp_forward,
};
