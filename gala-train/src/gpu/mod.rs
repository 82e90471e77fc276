//! Vulkan compute through ash: instance/device, memory, buffers, pipelines, submission.
//!
//! * [`Context`]: runtime-loaded Vulkan (no loader or driver → [`crate::Error::NoVulkan`]
//!   with what to install), device choice (discrete > integrated > CPU, or
//!   `GALA_VK_DEVICE=<name substring>`), feature checks, optional validation layer.
//! * [`Buffer<T>`]: typed storage buffers with `write`/`read`/`zero`/`fill_u32`.
//! * [`Kernel`]: a compute pipeline from embedded SPIR-V ([`shaders`]), storage buffers at
//!   `@group(0) @binding(0..n)`, push constants (`var<immediate>`) as a `bytemuck::Pod`
//!   struct; cached per context and in an on-disk pipeline cache.
//! * [`Recorder`]: many dispatches in one command buffer, barriers between them,
//!   timestamps, one submit + wait.
//!
//! # How to write a kernel wrapper
//!
//! 1. `shaders/scale.wgsl` (compiled by `build.rs`, embedded as [`shaders`]`::SCALE`):
//!
//! ```wgsl
//! struct Params { n: u32, factor: f32 }
//! var<immediate> pc: Params;
//! @group(0) @binding(0) var<storage, read> src: array<f32>;
//! @group(0) @binding(1) var<storage, read_write> dst: array<f32>;
//! @compute @workgroup_size(64)
//! fn main(@builtin(global_invocation_id) gid: vec3<u32>,
//!         @builtin(num_workgroups) nwg: vec3<u32>) {
//!     let i = gid.x + gid.y * nwg.x * 64u;   // 2-D grid from gpu::groups_for
//!     if i >= pc.n { return; }               // buffers may be longer than n
//!     dst[i] = src[i] * pc.factor;
//! }
//! ```
//!
//! 2. The Rust side: a `#[repr(C)]` Pod struct laid out exactly like `Params` (WGSL
//!    alignment rules: `vec3` takes 16 bytes; pad with explicit `u32`s), then:
//!
//! ```ignore
//! #[repr(C)]
//! #[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
//! struct Params { n: u32, factor: f32 }
//!
//! pub fn record_scale<'a>(rec: &mut gpu::Recorder<'a>, src: &'a gpu::Buffer<f32>,
//!                         dst: &'a gpu::Buffer<f32>, factor: f32) -> Result<()> {
//!     let k = rec.ctx().kernel::<Params>(gpu::shaders::SCALE, "main", 2)?;
//!     let n = src.len() as u32;
//!     rec.dispatch(&k, &[src.bind(), dst.bind()], &Params { n, factor },
//!                  gpu::groups_for(n, 64))
//! }
//! // caller: let mut rec = ctx.record()?; record_scale(&mut rec, &a, &b, 2.0)?;
//! //         rec.timestamp("scaled"); let t = rec.submit_wait()?; b.read(&ctx)?
//! ```
//!
//! Rules: never assume a subgroup size (read `@builtin(subgroup_size)`; [`DeviceInfo`]
//! reports it for choosing variants); use a 1-D workgroup when using
//! `subgroup_invocation_id`; `atomicAdd` on `atomic<f32>` only where
//! [`DeviceInfo::float_atomic_add`] (else a CAS-loop variant); workgroup memory is NOT
//! zero-initialised (polyfill off for speed); integer division by zero is undefined (the
//! checks are off); out-of-bounds accesses are undefined (no bounds checks): guard with
//! `n`. Every dispatch is ordered after the previous command by a full barrier.
//! Tests: use [`test_context`] and finish with [`assert_clean`].

pub mod budget;
mod buffer;
mod context;
mod kernel;
mod record;

pub use buffer::{Binding, Buffer};
pub use context::{Context, ContextOptions, DeviceInfo, DeviceKind};
pub use kernel::Kernel;
pub use record::{Recorder, Timings};

/// SPIR-V of every `shaders/*.wgsl` and every variant `build.rs` generates from
/// `shaders/templates/*.wgsl.in`, compiled with naga: one `pub const <STEM>: &[u32]` per
/// module, and `ALL` listing them.
pub mod shaders {
    include!(concat!(env!("OUT_DIR"), "/shaders.rs"));
}

/// Workgroup counts for `n` invocations in workgroups of `workgroup` lanes, as a 2-D grid
/// (`x ≤ 65535`) so large `n` stays within every device's limit. The kernel's linear
/// index is `gid.x + gid.y * num_workgroups.x * workgroup`; it must check `i < n`.
pub fn groups_for(n: u32, workgroup: u32) -> [u32; 3] {
    let total = n.div_ceil(workgroup.max(1));
    if total <= 65535 {
        [total, 1, 1]
    } else {
        let y = total.div_ceil(65535);
        [total.div_ceil(y), y, 1]
    }
}

/// A validating context for tests, or `None` (with a printed skip line) when this machine
/// has no Vulkan device. With `GALA_REQUIRE_VULKAN=1`, a missing device panics instead.
/// Sets `XDG_CACHE_HOME` to a temporary directory first so Mesa's shader cache and the
/// pipeline cache never touch the user's home.
pub fn test_context() -> Option<Context> {
    test_context_with(ContextOptions {
        validation: true,
        ..Default::default()
    })
}

/// [`test_context`] with explicit options (validation is forced on).
pub fn test_context_with(opts: ContextOptions) -> Option<Context> {
    static CACHE: std::sync::Once = std::sync::Once::new();
    CACHE.call_once(|| {
        let dir = std::env::temp_dir().join(format!("gala-vk-cache-{}", std::process::id()));
        let _ = std::fs::create_dir_all(&dir);
        // Set before any driver is loaded in this process, so no thread reads it yet.
        std::env::set_var("XDG_CACHE_HOME", &dir);
    });
    let require = std::env::var("GALA_REQUIRE_VULKAN").is_ok_and(|v| v == "1");
    match Context::with_options(&ContextOptions {
        validation: true,
        ..opts
    }) {
        Ok(ctx) => Some(ctx),
        Err(e) if require => panic!("GALA_REQUIRE_VULKAN=1 but: {e}"),
        Err(e) => {
            eprintln!("skipping Vulkan test: {e}");
            None
        }
    }
}

/// Panics when the validation layer reported anything on `ctx` (tests call it last).
pub fn assert_clean(ctx: &Context) {
    let msgs = ctx.take_validation_messages();
    assert!(
        msgs.is_empty(),
        "{} validation message(s):\n{}",
        msgs.len(),
        msgs.join("\n")
    );
}
