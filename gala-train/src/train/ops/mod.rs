//! GPU ops of the stage-1 (Scaffold-GS) trainer: fused MLP layers with their backward,
//! Adam, row gathers and the learning-rate schedule. Every kernel has a CPU twin in
//! [`reference`] (`tests/train_ops.rs` compares them; the MLP backward is also checked by
//! finite differences on the f64 twin).
//!
//! # Shapes and layouts
//! * Activations are row-major f32: `x [B][in]`, `y [B][out]`, one row per anchor (or
//!   anchor × view); buffers may be longer than `B` rows (grow-only), `B` is passed.
//! * **One flat parameter buffer** holds the weights of every MLP (several MLPs may share
//!   it): layer `l` has `W_l [out][in]` at float offset `w_off`, then `b_l [out]` at
//!   `b_off = w_off + out·in`; an [`mlp::Mlp`] lays its layers out contiguously from its
//!   `offset` (`W0, b0, W1, b1, …`), and [`mlp::Mlp::end`] is where the next one may start.
//!   The flat gradient buffer and Adam's `m`, `v` have the same layout.
//! * Per-row parameters (anchors: `[N][width]`) live in their own buffers; densification
//!   resizes them and their Adam state with [`adam::record_gather_rows`] /
//!   [`adam::AdamState::remap_rows`] (`keep[r]` = old row of new row `r`, `u32::MAX` = zero).
//!
//! # Overwritten vs accumulated
//! * Forward writes (overwrites) `y`.
//! * Backward takes `accumulate`: `false` overwrites `dW`, `db` (in the flat gradient buffer
//!   at the layer's offsets) and `dx`; `true` adds to them (an input feeding several MLPs,
//!   gradients of several batches). Hidden-layer gradients inside an [`mlp::MlpWorkspace`]
//!   are always overwritten. With `B = 0`, overwrite zeroes `dW`, `db`; nothing else runs.
//! * Adam updates `params`, `m`, `v` of its group in place; gradients are only read.
//!
//! # Performance choices
//! * Forward and `dx`: one invocation per row and block of 16 outputs (inputs for `dx`),
//!   the block in `workgroup_id.z`, so every weight load is the same address across the
//!   workgroup (scalar/broadcast loads) and each row element loaded feeds 16 FMAs. No
//!   shared-memory tiles (slow on lavapipe, DESIGN §7). This blocking halved lavapipe's
//!   time against one invocation per element (B = 100k, 20→16→16 fwd+bwd: 480 → 222 ms;
//!   the f32 twin on one core: 99 ms).
//! * `dW`, `db`: deterministic two-pass reduction without float atomics — per chunk of
//!   `max(64, ⌈B/1024⌉)` rows one invocation per (chunk, output, 16 columns) sums its
//!   chunk into `scratch [chunks][out][in + 1]`, then one invocation per weight sums ≤ 1024
//!   chunk partials in chunk order. `dz = dy ⊙ act'(y)` is recomputed
//!   where needed (a multiply) instead of stored.
//! * Activations are recomputed in backward from the saved output `y` (no pre-activation
//!   buffer).
//! * Adam: one element per invocation, bias corrections folded on the host in f64.
//! * Every kernel uses 64-lane workgroups on a 2-D grid ([`crate::gpu::groups_for`]; the
//!   linear kernels add column blocks in z), no
//!   subgroup operations, no shared memory.

pub mod adam;
pub mod bench;
pub mod mlp;
pub mod reference;
pub mod schedule;

pub use adam::{record_gather_rows, AdamConfig, AdamState};
pub use mlp::{
    record_linear_backward, record_linear_forward, Activation, Linear, LinearBackward,
    LinearKernels, Mlp, MlpWorkspace,
};
pub use schedule::expon_lr;
