//! `gala-train demo`: the embedded default job (see `crate::demo`).

use crate::demo::{run_demo, DemoOptions};
use std::path::PathBuf;

/// Flags of `gala-train demo`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Output directory.
    #[arg(long, default_value = "demo-out")]
    pub out: PathBuf,
    /// Scene and training seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Stage-1 steps (Scaffold-GS + instance field, one view each).
    #[arg(long, default_value_t = DemoOptions::default().stage1_steps)]
    pub stage1_steps: u32,
    /// Stage-2 steps.
    #[arg(long, default_value_t = DemoOptions::default().stage2_steps)]
    pub stage2_steps: u32,
    /// Stage-2 pixels per step.
    #[arg(long, default_value_t = DemoOptions::default().stage2_batch)]
    pub stage2_batch: u32,
}

/// Runs `gala-train demo`.
pub fn run(args: Args) -> crate::Result<()> {
    let opts = DemoOptions {
        out: args.out,
        seed: args.seed,
        stage1_steps: args.stage1_steps,
        stage2_steps: args.stage2_steps,
        stage2_batch: args.stage2_batch,
        ..Default::default()
    };
    let r = run_demo(&opts, crate::gpu::Context::new()?)?;
    println!(
        "demo on {}: {} Gaussians, {} training / {} held-out views",
        r.device, r.gaussians, r.views.0, r.views.1
    );
    println!(
        "instance loss {:.3} -> {:.3}; stage-2 loss {:.4} -> {:.4}",
        r.instance_loss.0, r.instance_loss.1, r.stage2_loss.0, r.stage2_loss.1
    );
    println!(
        "LERF-OVS 2D on held-out views: mIoU {:.3}, mAcc {:.3} (f32 model, {} bytes); int8: mIoU {:.3}, mAcc {:.3} ({} bytes)",
        r.miou, r.macc, r.model_bytes.0, r.miou_int8, r.macc_int8, r.model_bytes.1
    );
    println!(
        "LERF-OVS 3D (Gaussians selected by their own relevancy): mIoU {:.3}, Acc@0.25 {:.3}",
        r.miou_3d, r.acc25_3d
    );
    println!(
        "codebook mode ({} codes used): mIoU {:.3}, mAcc {:.3}; top query agrees with exact mode on {:.1}% of pixels",
        r.codes_used,
        r.miou_codebook,
        r.macc_codebook,
        100.0 * r.codebook_agreement
    );
    let t = r.seconds;
    println!(
        "time: synth {:.1} s, stage 1 {:.1} s, stage 2 {:.1} s, export+query+eval {:.1} s",
        t[0], t[1], t[2], t[3]
    );
    println!("results in {}", opts.out.display());
    Ok(())
}
