//! `gala-train synth`.

use std::path::PathBuf;

use crate::synth::{generate, SynthConfig};

/// Flags of `gala-train synth`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Output scene directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Seed (same seed and sizes → same bytes).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Image width in pixels.
    #[arg(long, default_value_t = 160)]
    pub width: u32,
    /// Image height in pixels.
    #[arg(long, default_value_t = 120)]
    pub height: u32,
    /// Number of views.
    #[arg(long, default_value_t = 24)]
    pub views: u32,
    /// Also write the COLMAP model as text.
    #[arg(long)]
    pub text: bool,
}

/// Runs `gala-train synth`.
pub fn run(a: Args) -> crate::Result<()> {
    let cfg = SynthConfig {
        seed: a.seed,
        width: a.width,
        height: a.height,
        views: a.views,
        text: a.text,
        ..Default::default()
    };
    let s = generate(&cfg, &a.out, true)?;
    println!(
        "wrote {}: {} views, {} objects ({}), {} SfM points, {} labelled frames",
        a.out.display(),
        s.views,
        s.objects,
        s.categories.join(", "),
        s.points,
        s.label_frames
    );
    Ok(())
}
