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
    /// `colmap`: the room with SfM points, language features and labels; `blender`: the
    /// table and its objects in the NeRF-synthetic layout (RGBA, transforms_*.json, no
    /// points, no features; `--views` training views and a third as many test views).
    #[arg(long, value_enum, default_value_t = Layout::Colmap)]
    pub layout: Layout,
}

/// Scene layout written by `synth`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Layout {
    /// COLMAP model + LangSplat features + LERF labels (the default).
    Colmap,
    /// NeRF-synthetic ("Blender") layout.
    Blender,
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
    if a.layout == Layout::Blender {
        let s = crate::synth::blender::generate_blender(&cfg, &a.out)?;
        println!(
            "wrote {}: Blender layout, {} training and {} test views of {} objects",
            a.out.display(),
            s.train,
            s.test,
            s.objects
        );
        return Ok(());
    }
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
